//! MATLAB Level 5 MAT-files (what `save` writes up to `-v7`): reading and writing numeric
//! arrays, so calibrations and ground truth exchange with DiLiGenT / DiLiGenT-MV
//! (`Calib_Results.mat` from Bouguet's toolbox, `Normal_gt.mat`) and with MATLAB itself.
//!
//! Reading accepts both byte orders ("IM" and "MI"), miCOMPRESSED (zlib) variables, the small
//! data element format, every numeric class (double, single, int8…int64, uint8…uint64) stored
//! with any numeric mi type (MATLAB stores whole-valued doubles as miUINT8, for instance) and
//! logical arrays. Every value becomes an `f64`, kept in MATLAB's column-major order, with the
//! dimensions (any rank) and the name. Malformed or truncated input is an error, never a panic.
//!
//! Not supported, on purpose:
//! - non-numeric variables (char, cell, struct, sparse, function handles, objects) are skipped
//!   without failing the read, so [`find`] does not see them;
//! - complex arrays read as their real part; the imaginary part is checked for size, then dropped;
//! - the class and the logical flag are not kept, and int64/uint64 values beyond 2^53 lose
//!   precision in the conversion to `f64`;
//! - MAT v7.3 files are HDF5 and fail with [`MatError::Hdf5`]; Level 4 files fail too.
//!
//! Writing produces uncompressed little-endian mxDOUBLE arrays, which MATLAB (since v5), Octave
//! and SciPy all load.

use std::io::{self, Read};
use std::path::{Path, PathBuf};

use flate2::read::ZlibDecoder;
use nalgebra::DMatrix;
use thiserror::Error;

// Data types of element tags (MathWorks, "MAT-File Format", table 1-1).
const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;
const MI_UTF8: u32 = 16;

// Array classes, the low byte of the array flags.
const MX_CELL: u8 = 1;
const MX_SPARSE: u8 = 5;
const MX_DOUBLE: u8 = 6;
const MX_UINT64: u8 = 15;
const MX_FUNCTION: u8 = 16;
const MX_OPAQUE: u8 = 17;

const FLAG_COMPLEX: u32 = 0x0800;

/// Text, subsystem offset, version and endian indicator.
const HEADER_LEN: usize = 128;
/// Room for the descriptive text at the start of the header.
const HEADER_TEXT_LEN: usize = 116;
/// MATLAB's `namelengthmax`: longer names do not load.
const NAME_MAX: usize = 63;

/// What can go wrong reading or writing a MAT-file.
#[derive(Debug, Error)]
pub enum MatError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The path at fault.
        path: PathBuf,
        /// What the OS said.
        source: io::Error,
    },
    /// The file could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The path at fault.
        path: PathBuf,
        /// What the OS said.
        source: io::Error,
    },
    /// The contents of a file are at fault; `source` says where and how.
    #[error("{}: {source}", path.display())]
    File {
        /// The path at fault.
        path: PathBuf,
        /// The error in its contents.
        source: Box<MatError>,
    },
    /// The header is not that of a Level 5 MAT-file.
    #[error("not a MATLAB Level 5 MAT-file: {reason}")]
    NotMat5 {
        /// What the header holds instead.
        reason: String,
    },
    /// A MAT v7.3 file, which is HDF5 inside.
    #[error("MAT-file v7.3 (HDF5) is not supported; save it with -v7 instead")]
    Hdf5,
    /// The data ends before an element does.
    #[error("truncated at byte {offset}: {what} needs {needed} bytes, {available} left")]
    Truncated {
        /// Byte offset where the missing part starts.
        offset: usize,
        /// The part that is cut off.
        what: &'static str,
        /// Bytes it needs.
        needed: usize,
        /// Bytes there are.
        available: usize,
    },
    /// An element holds something the format does not allow.
    #[error("malformed data at byte {offset}: {reason}")]
    Malformed {
        /// Byte offset of the element at fault.
        offset: usize,
        /// What is wrong.
        reason: String,
    },
    /// A miCOMPRESSED element is not a valid zlib stream.
    #[error("cannot decompress the miCOMPRESSED element at byte {offset}: {source}")]
    Decompress {
        /// Byte offset of the element's tag in the file.
        offset: usize,
        /// What the decoder said.
        source: io::Error,
    },
    /// An error inside a miCOMPRESSED element; its offsets count in the decompressed data.
    #[error(
        "in the miCOMPRESSED element at byte {offset} (offsets below are in its decompressed data): {source}"
    )]
    InCompressed {
        /// Byte offset of the element's tag in the file.
        offset: usize,
        /// The error inside.
        source: Box<MatError>,
    },
    /// An error in the data of a named variable.
    #[error("variable `{name}`: {source}")]
    InVariable {
        /// The variable's name.
        name: String,
        /// The error in its data.
        source: Box<MatError>,
    },
    /// Dimensions and data of an array disagree.
    #[error("array `{name}`: dimensions {dims:?} do not hold {len} values")]
    Shape {
        /// The array's name.
        name: String,
        /// Its dimensions.
        dims: Vec<usize>,
        /// The number of values given.
        len: usize,
    },
    /// An array that a MAT-file cannot hold (bad name, too large).
    #[error("array `{name}` cannot be written: {reason}")]
    Unwritable {
        /// The array's name.
        name: String,
        /// Why not.
        reason: String,
    },
}

/// One numeric variable of a MAT-file.
#[derive(Debug, Clone, PartialEq)]
pub struct MatArray {
    /// The variable's name.
    pub name: String,
    /// Dimensions, MATLAB's `size`: at least two for arrays read from a file.
    pub dims: Vec<usize>,
    /// Values in MATLAB's column-major order (first index fastest); `dims` multiply to its length.
    pub data: Vec<f64>,
}

impl MatArray {
    /// An array, if `dims` multiply to the number of values.
    pub fn new(
        name: impl Into<String>,
        dims: Vec<usize>,
        data: Vec<f64>,
    ) -> Result<Self, MatError> {
        let name = name.into();
        if element_count(&dims) != Some(data.len()) {
            return Err(MatError::Shape {
                name,
                len: data.len(),
                dims,
            });
        }
        Ok(Self { name, dims, data })
    }

    /// The 2-D array holding `m`; both are column-major, so the values copy straight over.
    pub fn from_matrix(name: impl Into<String>, m: &DMatrix<f64>) -> Self {
        Self {
            name: name.into(),
            dims: vec![m.nrows(), m.ncols()],
            data: m.as_slice().to_vec(),
        }
    }

    /// The array as a matrix, if it is 2-D (trailing singleton dimensions allowed, as in
    /// MATLAB) and its data fits its dimensions.
    pub fn to_matrix(&self) -> Option<DMatrix<f64>> {
        let (rows, cols) = match self.dims.as_slice() {
            [rows, cols, rest @ ..] if rest.iter().all(|&d| d == 1) => (*rows, *cols),
            _ => return None,
        };
        if rows.checked_mul(cols)? != self.data.len() {
            return None;
        }
        Some(DMatrix::from_column_slice(rows, cols, &self.data))
    }

    /// The value at a zero-based N-d index, one entry per dimension; `None` when out of range.
    pub fn get(&self, index: &[usize]) -> Option<f64> {
        if index.len() != self.dims.len() {
            return None;
        }
        let mut linear = 0usize;
        let mut stride = 1usize;
        for (&i, &d) in index.iter().zip(&self.dims) {
            if i >= d {
                return None;
            }
            linear = linear.checked_add(i.checked_mul(stride)?)?;
            stride = stride.checked_mul(d)?;
        }
        self.data.get(linear).copied()
    }
}

/// The numeric variables of a MAT-file, in file order; non-numeric ones are skipped.
pub fn read_mat(bytes: &[u8]) -> Result<Vec<MatArray>, MatError> {
    let (endian, subsystem) = read_header(bytes)?;
    let file = Region {
        bytes,
        base: 0,
        endian,
    };
    let mut arrays = Vec::new();
    let mut pos = HEADER_LEN;
    while pos < bytes.len() {
        let start = pos;
        let element = file.element(&mut pos)?;
        // The subsystem data (what objects and function handles need) is stored as an unnamed
        // uint8 array; it is no variable.
        if subsystem == Some(start) {
            continue;
        }
        let array = match element.ty {
            MI_MATRIX => parse_matrix(element.data)?,
            MI_COMPRESSED => parse_compressed(&element)?,
            other => {
                return Err(MatError::Malformed {
                    offset: start,
                    reason: format!(
                        "expected a variable (miMATRIX or miCOMPRESSED), found {}",
                        mi_name(other)
                    ),
                });
            }
        };
        arrays.extend(array);
    }
    Ok(arrays)
}

/// [`read_mat`] on the contents of a file.
pub fn read_mat_file(path: &Path) -> Result<Vec<MatArray>, MatError> {
    let bytes = std::fs::read(path).map_err(|source| MatError::Read {
        path: path.to_owned(),
        source,
    })?;
    read_mat(&bytes).map_err(|e| MatError::File {
        path: path.to_owned(),
        source: Box::new(e),
    })
}

/// The first array called `name`.
pub fn find<'a>(arrays: &'a [MatArray], name: &str) -> Option<&'a MatArray> {
    arrays.iter().find(|a| a.name == name)
}

/// A MAT-file holding `arrays` as uncompressed doubles. Fails if a name is not a valid MATLAB
/// name (MATLAB would not load it), if dimensions and data disagree, or if an array exceeds
/// the format's 32-bit sizes.
pub fn write_mat(arrays: &[MatArray]) -> Result<Vec<u8>, MatError> {
    let capacity = arrays.iter().fold(HEADER_LEN, |n, a| {
        n.saturating_add(a.data.len().saturating_mul(8).saturating_add(64))
    });
    let mut out = Vec::with_capacity(capacity);
    out.extend_from_slice(&header());
    for array in arrays {
        write_array(&mut out, array)?;
    }
    Ok(out)
}

/// [`write_mat`] to a file.
pub fn write_mat_file(path: &Path, arrays: &[MatArray]) -> Result<(), MatError> {
    let bytes = write_mat(arrays).map_err(|e| MatError::File {
        path: path.to_owned(),
        source: Box::new(e),
    })?;
    std::fs::write(path, bytes).map_err(|source| MatError::Write {
        path: path.to_owned(),
        source,
    })
}

/// Byte order of a file, from its endian indicator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Endian {
    Little,
    Big,
}

impl Endian {
    fn u16(self, b: [u8; 2]) -> u16 {
        match self {
            Self::Little => u16::from_le_bytes(b),
            Self::Big => u16::from_be_bytes(b),
        }
    }

    fn u32(self, b: [u8; 4]) -> u32 {
        match self {
            Self::Little => u32::from_le_bytes(b),
            Self::Big => u32::from_be_bytes(b),
        }
    }

    fn u64(self, b: [u8; 8]) -> u64 {
        match self {
            Self::Little => u64::from_le_bytes(b),
            Self::Big => u64::from_be_bytes(b),
        }
    }
}

/// The first `N` bytes of `s` (zero-filled if shorter); callers pass slices already checked to
/// be long enough, this only keeps the conversion free of panics.
fn array<const N: usize>(s: &[u8]) -> [u8; N] {
    let mut a = [0; N];
    let n = s.len().min(N);
    a[..n].copy_from_slice(&s[..n]);
    a
}

/// The endianness and the subsystem data offset (if any) from the 128-byte header.
fn read_header(bytes: &[u8]) -> Result<(Endian, Option<usize>), MatError> {
    let Some(header) = bytes.get(..HEADER_LEN) else {
        return Err(MatError::Truncated {
            offset: 0,
            what: "the 128-byte header",
            needed: HEADER_LEN,
            available: bytes.len(),
        });
    };
    // v7.3 files are HDF5 with a MAT-style text in their user block; say so rather than
    // "no endian indicator".
    if header.starts_with(b"MATLAB 7.3") {
        return Err(MatError::Hdf5);
    }
    // Fixed offsets inside `header`, which is exactly HEADER_LEN (128) bytes long.
    let endian = match &header[126..128] {
        b"IM" => Endian::Little,
        b"MI" => Endian::Big,
        other => {
            return Err(MatError::NotMat5 {
                reason: format!(
                    "endian indicator at byte 126 is {:?}, not \"IM\" or \"MI\" (Level 4 files are not supported)",
                    String::from_utf8_lossy(other)
                ),
            });
        }
    };
    match endian.u16([header[124], header[125]]) {
        0x0100 => {}
        0x0200 => return Err(MatError::Hdf5),
        version => {
            return Err(MatError::NotMat5 {
                reason: format!("version {version:#06x} at byte 124, expected 0x0100"),
            });
        }
    }
    // Zero or all spaces: no subsystem data.
    let subsystem = match endian.u64(array(&header[HEADER_TEXT_LEN..124])) {
        0 | 0x2020_2020_2020_2020 => None,
        offset => usize::try_from(offset).ok(),
    };
    Ok((endian, subsystem))
}

/// Bytes of the file, or of one decompressed element, with where they start for messages.
#[derive(Debug, Clone, Copy)]
struct Region<'a> {
    bytes: &'a [u8],
    /// Offset of `bytes[0]` in the file (or in the decompressed element).
    base: usize,
    endian: Endian,
}

/// A data element: its type and its data, without tag or padding.
#[derive(Debug)]
struct Element<'a> {
    ty: u32,
    data: Region<'a>,
    /// Offset of the tag, for messages.
    offset: usize,
}

impl<'a> Region<'a> {
    /// `len` bytes at `pos`, or where they are cut off.
    fn take(&self, pos: usize, len: usize, what: &'static str) -> Result<&'a [u8], MatError> {
        pos.checked_add(len)
            .and_then(|end| self.bytes.get(pos..end))
            .ok_or(MatError::Truncated {
                offset: self.base.saturating_add(pos),
                what,
                needed: len,
                available: self.bytes.len().saturating_sub(pos),
            })
    }

    fn u32_at(&self, pos: usize, what: &'static str) -> Result<u32, MatError> {
        Ok(self.endian.u32(array(self.take(pos, 4, what)?)))
    }

    /// The element at `*pos`; moves `*pos` past it and its padding.
    fn element(&self, pos: &mut usize) -> Result<Element<'a>, MatError> {
        let offset = self.base.saturating_add(*pos);
        let first = self.u32_at(*pos, "a data element tag")?;
        let small_len = (first >> 16) as usize;
        if small_len != 0 {
            // Small data element: length and type share the first word, the data (up to 4
            // bytes) sits in the second.
            if small_len > 4 {
                return Err(MatError::Malformed {
                    offset,
                    reason: format!("small data element claims {small_len} bytes; at most 4 fit"),
                });
            }
            let data = self.take(*pos + 4, 4, "a small data element")?;
            *pos += 8;
            return Ok(Element {
                ty: first & 0xFFFF,
                data: Region {
                    bytes: &data[..small_len],
                    base: offset + 4,
                    endian: self.endian,
                },
                offset,
            });
        }
        let ty = first;
        let len = self.u32_at(*pos + 4, "a data element tag")? as usize;
        let data = self.take(*pos + 8, len, "a data element")?;
        // Elements are padded to 8 bytes, except miCOMPRESSED ones: MATLAB writes the next tag
        // right after the zlib stream. Padding missing at the very end is tolerated, as some
        // writers drop it and nothing follows.
        let padded = if ty == MI_COMPRESSED {
            len
        } else {
            len.next_multiple_of(8)
        };
        *pos = (*pos + 8 + padded).min(self.bytes.len());
        Ok(Element {
            ty,
            data: Region {
                bytes: data,
                base: offset + 8,
                endian: self.endian,
            },
            offset,
        })
    }
}

/// The most a deflate stream expands: 258 bytes from about 2 bits, rounded up.
const MAX_DEFLATE_RATIO: u64 = 1032;

/// The variable in a miCOMPRESSED element: a zlib stream holding one miMATRIX element.
fn parse_compressed(element: &Element) -> Result<Option<MatArray>, MatError> {
    let offset = element.offset;
    let endian = element.data.endian;
    let decompress = |source| MatError::Decompress { offset, source };
    let mut decoder = ZlibDecoder::new(element.data.bytes);
    let mut inner = Vec::new();
    (&mut decoder)
        .take(8)
        .read_to_end(&mut inner)
        .map_err(decompress)?;
    // Inflate only as much as the inner tag declares, so a corrupt stream cannot grow the
    // buffer past what it claims; a short stream then fails as truncated below.
    let declared = u64::from(endian.u32(array(inner.get(4..).unwrap_or_default())));
    // Deflate expands at most 1032:1, so a declared size beyond that is corrupt: refused before
    // inflating, so a small damaged file cannot claim gigabytes.
    let inflatable = (element.data.bytes.len() as u64).saturating_mul(MAX_DEFLATE_RATIO);
    if declared > inflatable {
        return Err(MatError::Malformed {
            offset,
            reason: format!(
                "compressed element of {} bytes declares {declared} bytes inside; deflate cannot expand past {inflatable}",
                element.data.bytes.len()
            ),
        });
    }
    (&mut decoder)
        .take(declared)
        .read_to_end(&mut inner)
        .map_err(decompress)?;
    // Drain the rest: the decoder checks the stream's Adler-32 only at its end.
    io::copy(&mut decoder, &mut io::sink()).map_err(decompress)?;

    let in_compressed = |e| MatError::InCompressed {
        offset,
        source: Box::new(e),
    };
    let region = Region {
        bytes: &inner,
        base: 0,
        endian,
    };
    let matrix = region.element(&mut 0).map_err(in_compressed)?;
    if matrix.ty != MI_MATRIX {
        return Err(in_compressed(MatError::Malformed {
            offset: 0,
            reason: format!("expected miMATRIX, found {}", mi_name(matrix.ty)),
        }));
    }
    parse_matrix(matrix.data).map_err(in_compressed)
}

/// The array in the data of a miMATRIX element; `None` for non-numeric classes.
fn parse_matrix(data: Region) -> Result<Option<MatArray>, MatError> {
    let mut pos = 0;
    let flags_element = data.element(&mut pos)?;
    if flags_element.ty != MI_UINT32 || flags_element.data.bytes.len() != 8 {
        return Err(MatError::Malformed {
            offset: flags_element.offset,
            reason: format!(
                "array flags must be 8 bytes of miUINT32, found {} bytes of {}",
                flags_element.data.bytes.len(),
                mi_name(flags_element.ty)
            ),
        });
    }
    let flags = data.endian.u32(array(flags_element.data.bytes));
    let class = (flags & 0xFF) as u8;
    match class {
        MX_DOUBLE..=MX_UINT64 => {}
        // Char, cell, struct, object, sparse, function handle, opaque: not numeric, skipped.
        // Their layouts differ after the flags, and the element length already bounds them.
        MX_CELL..=MX_SPARSE | MX_FUNCTION | MX_OPAQUE => return Ok(None),
        other => {
            return Err(MatError::Malformed {
                offset: flags_element.offset,
                reason: format!("unknown array class {other}"),
            });
        }
    }
    // Read the name before interpreting the dimensions, so that their errors can name it.
    let dims_element = data.element(&mut pos)?;
    let name_element = data.element(&mut pos)?;
    let name = parse_name(&name_element)?;
    match parse_numeric(data, &mut pos, &dims_element, flags) {
        Ok((dims, values)) => Ok(Some(MatArray {
            name,
            dims,
            data: values,
        })),
        Err(e) => Err(MatError::InVariable {
            name,
            source: Box::new(e),
        }),
    }
}

fn parse_name(element: &Element) -> Result<String, MatError> {
    if !matches!(element.ty, MI_INT8 | MI_UINT8 | MI_UTF8) {
        return Err(MatError::Malformed {
            offset: element.offset,
            reason: format!(
                "array name must be miINT8 text, found {}",
                mi_name(element.ty)
            ),
        });
    }
    // Some writers pad names with NULs inside the element.
    let bytes = element.data.bytes;
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    Ok(String::from_utf8_lossy(&bytes[..end]).into_owned())
}

/// Dimensions and values (the real part) of a numeric array, its name already read.
fn parse_numeric(
    data: Region,
    pos: &mut usize,
    dims_element: &Element,
    flags: u32,
) -> Result<(Vec<usize>, Vec<f64>), MatError> {
    let dims = parse_dims(dims_element)?;
    let count = element_count(&dims).ok_or_else(|| MatError::Malformed {
        offset: dims_element.offset,
        reason: format!("dimensions {dims:?} overflow"),
    })?;
    let real = data.element(pos)?;
    let values = numeric_values(&real, count, "real part")?;
    if flags & FLAG_COMPLEX != 0 {
        // Only the real part is returned, but a missing or mis-sized imaginary part still
        // means a corrupt file.
        let imaginary = data.element(pos)?;
        numeric_values(&imaginary, count, "imaginary part")?;
    }
    Ok((dims, values))
}

fn parse_dims(element: &Element) -> Result<Vec<usize>, MatError> {
    let bytes = element.data.bytes;
    if element.ty != MI_INT32 || bytes.is_empty() || !bytes.len().is_multiple_of(4) {
        return Err(MatError::Malformed {
            offset: element.offset,
            reason: format!(
                "dimensions must be miINT32 values, found {} bytes of {}",
                bytes.len(),
                mi_name(element.ty)
            ),
        });
    }
    bytes
        .chunks_exact(4)
        .map(|c| {
            let d = element.data.endian.u32(array(c)) as i32;
            usize::try_from(d).map_err(|_| MatError::Malformed {
                offset: element.offset,
                reason: format!("negative dimension {d}"),
            })
        })
        .collect()
}

/// Bytes per value of a numeric mi type.
fn numeric_size(ty: u32) -> Option<usize> {
    match ty {
        MI_INT8 | MI_UINT8 => Some(1),
        MI_INT16 | MI_UINT16 => Some(2),
        MI_INT32 | MI_UINT32 | MI_SINGLE => Some(4),
        MI_DOUBLE | MI_INT64 | MI_UINT64 => Some(8),
        _ => None,
    }
}

/// The `count` values of a numeric element, whatever mi type stores them, as f64.
fn numeric_values(element: &Element, count: usize, what: &str) -> Result<Vec<f64>, MatError> {
    let malformed = |reason| MatError::Malformed {
        offset: element.offset,
        reason,
    };
    let size = numeric_size(element.ty)
        .ok_or_else(|| malformed(format!("{what} is {}, not numeric", mi_name(element.ty))))?;
    let bytes = element.data.bytes;
    // Checked before anything is allocated, so a corrupt dimension cannot ask for memory the
    // file does not back.
    if !bytes.len().is_multiple_of(size) || bytes.len() / size != count {
        return Err(malformed(format!(
            "{what} holds {} bytes of {}, the dimensions call for {count} values",
            bytes.len(),
            mi_name(element.ty)
        )));
    }
    let e = element.data.endian;
    let values = match element.ty {
        MI_INT8 => bytes.iter().map(|&b| f64::from(b as i8)).collect(),
        MI_UINT8 => bytes.iter().map(|&b| f64::from(b)).collect(),
        MI_INT16 => bytes
            .chunks_exact(2)
            .map(|c| f64::from(e.u16(array(c)) as i16))
            .collect(),
        MI_UINT16 => bytes
            .chunks_exact(2)
            .map(|c| f64::from(e.u16(array(c))))
            .collect(),
        MI_INT32 => bytes
            .chunks_exact(4)
            .map(|c| f64::from(e.u32(array(c)) as i32))
            .collect(),
        MI_UINT32 => bytes
            .chunks_exact(4)
            .map(|c| f64::from(e.u32(array(c))))
            .collect(),
        MI_SINGLE => bytes
            .chunks_exact(4)
            .map(|c| f64::from(f32::from_bits(e.u32(array(c)))))
            .collect(),
        MI_INT64 => bytes
            .chunks_exact(8)
            .map(|c| e.u64(array(c)) as i64 as f64)
            .collect(),
        MI_UINT64 => bytes
            .chunks_exact(8)
            .map(|c| e.u64(array(c)) as f64)
            .collect(),
        // MI_DOUBLE, the only size-8 type left.
        _ => bytes
            .chunks_exact(8)
            .map(|c| f64::from_bits(e.u64(array(c))))
            .collect(),
    };
    Ok(values)
}

/// The number of values `dims` describe, if it fits a `usize`.
fn element_count(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}

fn mi_name(ty: u32) -> String {
    let name = match ty {
        MI_INT8 => "miINT8",
        MI_UINT8 => "miUINT8",
        MI_INT16 => "miINT16",
        MI_UINT16 => "miUINT16",
        MI_INT32 => "miINT32",
        MI_UINT32 => "miUINT32",
        MI_SINGLE => "miSINGLE",
        MI_DOUBLE => "miDOUBLE",
        MI_INT64 => "miINT64",
        MI_UINT64 => "miUINT64",
        MI_MATRIX => "miMATRIX",
        MI_COMPRESSED => "miCOMPRESSED",
        MI_UTF8 => "miUTF8",
        17 => "miUTF16",
        18 => "miUTF32",
        _ => return format!("unknown data type {ty}"),
    };
    name.to_owned()
}

fn header() -> [u8; HEADER_LEN] {
    let mut header = [b' '; HEADER_LEN];
    let text = format!(
        "MATLAB 5.0 MAT-file, Platform: {}-{}, Created by: mvps-rig",
        std::env::consts::OS,
        std::env::consts::ARCH
    );
    let n = text.len().min(HEADER_TEXT_LEN);
    header[..n].copy_from_slice(&text.as_bytes()[..n]);
    // No subsystem data.
    header[HEADER_TEXT_LEN..124].fill(0);
    header[124..126].copy_from_slice(&0x0100u16.to_le_bytes());
    header[126..128].copy_from_slice(b"IM");
    header
}

/// Whether MATLAB accepts `name` as a variable name.
fn valid_name(name: &str) -> bool {
    let mut chars = name.chars();
    name.len() <= NAME_MAX
        && chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

fn write_array(out: &mut Vec<u8>, array: &MatArray) -> Result<(), MatError> {
    let unwritable = |reason: String| MatError::Unwritable {
        name: array.name.clone(),
        reason,
    };
    if !valid_name(&array.name) {
        return Err(unwritable(format!(
            "MATLAB names are 1 to {NAME_MAX} ASCII letters, digits and underscores, starting with a letter"
        )));
    }
    if element_count(&array.dims) != Some(array.data.len()) {
        return Err(MatError::Shape {
            name: array.name.clone(),
            dims: array.dims.clone(),
            len: array.data.len(),
        });
    }
    // MATLAB arrays have at least two dimensions.
    let mut dims = array.dims.clone();
    dims.resize(dims.len().max(2), 1);
    let dims: Vec<i32> = dims
        .iter()
        .map(|&d| i32::try_from(d))
        .collect::<Result<_, _>>()
        .map_err(|_| unwritable(format!("dimensions {dims:?} exceed the format's 2^31 - 1")))?;
    let dim_bytes: Vec<u8> = dims.iter().flat_map(|d| d.to_le_bytes()).collect();
    // Every length below, the whole element's included, must fit a tag's u32; the 128 bytes
    // cover the tags, the flags and a name of at most NAME_MAX bytes, padded.
    let too_large = || unwritable("the data exceeds the format's 4 GiB per variable".into());
    let data_len = array.data.len().checked_mul(8);
    let body_len = data_len.and_then(|n| n.checked_add(dim_bytes.len())?.checked_add(128));
    let (Some(data_len), Some(body_len)) = (data_len, body_len) else {
        return Err(too_large());
    };
    if u32::try_from(body_len).is_err() {
        return Err(too_large());
    }

    let start = out.len();
    put_tag(out, MI_MATRIX, 0);
    let mut flags = Vec::with_capacity(8);
    flags.extend_from_slice(&u32::from(MX_DOUBLE).to_le_bytes());
    flags.extend_from_slice(&0u32.to_le_bytes());
    put_element(out, MI_UINT32, &flags);
    put_element(out, MI_INT32, &dim_bytes);
    put_element(out, MI_INT8, array.name.as_bytes());
    put_tag(out, MI_DOUBLE, data_len as u32);
    out.extend(array.data.iter().flat_map(|v| v.to_le_bytes()));

    let body = (out.len() - start - 8) as u32;
    out[start + 4..start + 8].copy_from_slice(&body.to_le_bytes());
    Ok(())
}

fn put_tag(out: &mut Vec<u8>, ty: u32, len: u32) {
    out.extend_from_slice(&ty.to_le_bytes());
    out.extend_from_slice(&len.to_le_bytes());
}

/// An element with its padding; `data` is short (flags, dimensions, name), its length checked
/// by the caller to fit a u32. Up to 4 bytes go in the small format, as MATLAB writes short names.
fn put_element(out: &mut Vec<u8>, ty: u32, data: &[u8]) {
    let len = data.len() as u32;
    if (1..=4).contains(&len) {
        out.extend_from_slice(&((len << 16) | ty).to_le_bytes());
        out.extend_from_slice(&array::<4>(data));
        return;
    }
    put_tag(out, ty, len);
    out.extend_from_slice(data);
    out.resize(out.len() + data.len().next_multiple_of(8) - data.len(), 0);
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use flate2::Compression;
    use flate2::write::ZlibEncoder;

    use super::*;

    const MX_CHAR: u8 = 4;
    const MX_INT16: u8 = 10;
    const MX_UINT8: u8 = 9;
    const MX_INT64: u8 = 14;
    const FLAG_LOGICAL: u32 = 0x0200;

    /// Hand-built MAT-file pieces in either byte order, independent of the writer under test.
    struct Fx(Endian);

    impl Fx {
        fn u16(&self, v: u16) -> [u8; 2] {
            match self.0 {
                Endian::Little => v.to_le_bytes(),
                Endian::Big => v.to_be_bytes(),
            }
        }

        fn u32(&self, v: u32) -> [u8; 4] {
            match self.0 {
                Endian::Little => v.to_le_bytes(),
                Endian::Big => v.to_be_bytes(),
            }
        }

        fn u64(&self, v: u64) -> [u8; 8] {
            match self.0 {
                Endian::Little => v.to_le_bytes(),
                Endian::Big => v.to_be_bytes(),
            }
        }

        fn header_with_subsystem(&self, subsystem: u64) -> Vec<u8> {
            let mut h = b"MATLAB 5.0 MAT-file, Platform: test, Created on: never".to_vec();
            h.resize(HEADER_TEXT_LEN, b' ');
            h.extend(self.u64(subsystem));
            h.extend(self.u16(0x0100));
            h.extend(match self.0 {
                Endian::Little => b"IM",
                Endian::Big => b"MI",
            });
            h
        }

        fn header(&self) -> Vec<u8> {
            self.header_with_subsystem(0)
        }

        fn element(&self, ty: u32, data: &[u8]) -> Vec<u8> {
            let mut v = self.u32(ty).to_vec();
            v.extend(self.u32(data.len() as u32));
            v.extend(data);
            v.resize(8 + data.len().next_multiple_of(8), 0);
            v
        }

        fn small(&self, ty: u32, data: &[u8]) -> Vec<u8> {
            assert!(data.len() <= 4);
            let mut v = self.u32(((data.len() as u32) << 16) | ty).to_vec();
            v.extend(data);
            v.resize(8, 0);
            v
        }

        fn flags(&self, class: u8, flags: u32) -> Vec<u8> {
            let mut data = self.u32(u32::from(class) | flags).to_vec();
            data.extend(self.u32(0));
            self.element(MI_UINT32, &data)
        }

        fn dims(&self, dims: &[i32]) -> Vec<u8> {
            let data: Vec<u8> = dims.iter().flat_map(|&d| self.u32(d as u32)).collect();
            self.element(MI_INT32, &data)
        }

        fn name(&self, name: &str) -> Vec<u8> {
            self.element(MI_INT8, name.as_bytes())
        }

        fn doubles(&self, values: &[f64]) -> Vec<u8> {
            let data: Vec<u8> = values.iter().flat_map(|v| self.u64(v.to_bits())).collect();
            self.element(MI_DOUBLE, &data)
        }

        fn matrix(&self, parts: &[Vec<u8>]) -> Vec<u8> {
            self.element(MI_MATRIX, &parts.concat())
        }

        /// A double array with the usual layout.
        fn double_matrix(&self, name: &str, dims: &[i32], values: &[f64]) -> Vec<u8> {
            self.matrix(&[
                self.flags(MX_DOUBLE, 0),
                self.dims(dims),
                self.name(name),
                self.doubles(values),
            ])
        }

        /// `element` (a whole miMATRIX, tag included) as miCOMPRESSED, unpadded as MATLAB does.
        fn compressed(&self, element: &[u8]) -> Vec<u8> {
            let mut encoder = ZlibEncoder::new(Vec::new(), Compression::default());
            encoder.write_all(element).unwrap();
            let stream = encoder.finish().unwrap();
            let mut v = self.u32(MI_COMPRESSED).to_vec();
            v.extend(self.u32(stream.len() as u32));
            v.extend(stream);
            v
        }
    }

    fn arr(name: &str, dims: Vec<usize>, data: Vec<f64>) -> MatArray {
        MatArray::new(name, dims, data).unwrap()
    }

    fn sample_arrays() -> Vec<MatArray> {
        vec![
            // Names of 2, 4 (both small format), 5, 8, 9 and 63 bytes exercise the padding.
            arr("KK", vec![3, 3], (1..=9).map(f64::from).collect()),
            arr(
                "Rc_1",
                vec![3, 3],
                vec![0.5, -0.25, 1e-300, 1e300, -0.0, 7.0, 8.0, 9.0, 1.0],
            ),
            arr("Tc_10", vec![3, 1], vec![-12.5, 3.0, f64::INFINITY]),
            arr(
                "abcdefgh",
                vec![2, 3, 2],
                (0..12).map(|i| f64::from(i) * 0.1).collect(),
            ),
            arr("abcdefghi", vec![0, 0], vec![]),
            arr(
                &format!("x{}", "y".repeat(62)),
                vec![1, 1],
                vec![f64::MIN_POSITIVE],
            ),
            arr(
                "Normal_gt",
                vec![4, 5, 3],
                (0..60).map(|i| f64::from(i).sin()).collect(),
            ),
        ]
    }

    /// Equality down to the bits, so -0.0 and infinities count.
    fn assert_same(read: &[MatArray], expected: &[MatArray]) {
        assert_eq!(read.len(), expected.len());
        for (r, e) in read.iter().zip(expected) {
            assert_eq!(r.name, e.name);
            assert_eq!(r.dims, e.dims, "{}", e.name);
            let bits = |a: &MatArray| a.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(r), bits(e), "{}", e.name);
        }
    }

    #[test]
    fn matlab_round_trip() {
        let arrays = sample_arrays();
        let bytes = write_mat(&arrays).unwrap();
        assert_eq!(bytes.len() % 8, 0);
        assert!(bytes.starts_with(b"MATLAB 5.0 MAT-file, Platform: "));
        let text = String::from_utf8_lossy(&bytes[..HEADER_TEXT_LEN]);
        assert!(text.contains(", Created by: mvps-rig"), "{text}");
        assert_eq!(&bytes[124..128], &[0x00, 0x01, b'I', b'M']);
        assert_same(&read_mat(&bytes).unwrap(), &arrays);
        assert!(read_mat(&write_mat(&[]).unwrap()).unwrap().is_empty());
    }

    #[test]
    fn matlab_writer_layout() {
        // A 1-D array gains its second dimension; a 2-byte name goes in the small format.
        let bytes = write_mat(&[arr("ab", vec![2], vec![1.0, 2.0])]).unwrap();
        let f = Fx(Endian::Little);
        let expected = f.matrix(&[
            f.flags(MX_DOUBLE, 0),
            f.dims(&[2, 1]),
            f.small(MI_INT8, b"ab"),
            f.doubles(&[1.0, 2.0]),
        ]);
        assert_eq!(&bytes[HEADER_LEN..], &expected[..]);
    }

    #[test]
    fn matlab_file_round_trip() {
        let dir = std::env::temp_dir().join(format!("mvps-matlab-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("Calib_Results.mat");
        let arrays = sample_arrays();
        write_mat_file(&path, &arrays).unwrap();
        assert_same(&read_mat_file(&path).unwrap(), &arrays);
        std::fs::remove_dir_all(&dir).unwrap();

        let missing = dir.join("missing.mat");
        let e = read_mat_file(&missing).unwrap_err();
        assert!(matches!(e, MatError::Read { .. }), "{e}");
        assert!(e.to_string().contains("missing.mat"), "{e}");
    }

    #[test]
    fn matlab_array_helpers() {
        let m = DMatrix::from_row_slice(2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let a = MatArray::from_matrix("M", &m);
        assert_eq!(a.dims, vec![2, 3]);
        assert_eq!(a.data, vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
        assert_eq!(a.get(&[1, 2]), Some(6.0));
        assert_eq!(a.get(&[0, 1]), Some(2.0));
        assert_eq!(a.get(&[2, 0]), None);
        assert_eq!(a.get(&[0]), None);
        assert_eq!(a.to_matrix(), Some(m));

        let cube = arr("c", vec![2, 3, 4], (0..24).map(f64::from).collect());
        assert_eq!(cube.get(&[1, 2, 3]), Some(23.0));
        assert_eq!(cube.get(&[1, 0, 2]), Some(13.0));
        assert_eq!(cube.to_matrix(), None);
        let flat = arr("f", vec![2, 2, 1], vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(flat.to_matrix().unwrap()[(1, 1)], 4.0);

        assert!(matches!(
            MatArray::new("bad", vec![2, 2], vec![1.0]),
            Err(MatError::Shape { .. })
        ));
        // Fields are public, so an inconsistent array can exist; it must not panic or write.
        let broken = MatArray {
            name: "broken".into(),
            dims: vec![3, 3],
            data: vec![1.0],
        };
        assert_eq!(broken.to_matrix(), None);
        assert_eq!(broken.get(&[2, 2]), None);
        assert!(matches!(write_mat(&[broken]), Err(MatError::Shape { .. })));

        let arrays = sample_arrays();
        assert_eq!(find(&arrays, "Tc_10").unwrap().dims, vec![3, 1]);
        assert!(find(&arrays, "Tc_1").is_none());
    }

    #[test]
    fn matlab_writer_rejects_bad_names() {
        for name in ["", "1abc", "a b", "née", &"a".repeat(64)] {
            let e = write_mat(&[arr(name, vec![1, 1], vec![0.0])]).unwrap_err();
            assert!(matches!(e, MatError::Unwritable { .. }), "{name}: {e}");
        }
    }

    #[test]
    fn matlab_big_endian() {
        let f = Fx(Endian::Big);
        let mut file = f.header();
        file.extend(f.double_matrix("KK", &[2, 2], &[1.5, -2.0, 3.25, 1e300]));
        let int16: Vec<u8> = [-3i16, 7].iter().flat_map(|v| v.to_be_bytes()).collect();
        file.extend(f.matrix(&[
            f.flags(MX_INT16, 0),
            f.dims(&[1, 2]),
            f.small(MI_INT8, b"i"),
            f.element(MI_INT16, &int16),
        ]));
        // A 1×1 single fits the small format.
        file.extend(f.matrix(&[
            f.flags(7, 0),
            f.dims(&[1, 1]),
            f.small(MI_INT8, b"s"),
            f.small(MI_SINGLE, &0.5f32.to_be_bytes()),
        ]));
        let arrays = read_mat(&file).unwrap();
        assert_same(
            &arrays,
            &[
                arr("KK", vec![2, 2], vec![1.5, -2.0, 3.25, 1e300]),
                arr("i", vec![1, 2], vec![-3.0, 7.0]),
                arr("s", vec![1, 1], vec![0.5]),
            ],
        );
    }

    #[test]
    fn matlab_compressed() {
        for endian in [Endian::Little, Endian::Big] {
            let f = Fx(endian);
            let mut file = f.header();
            file.extend(f.compressed(&f.double_matrix(
                "Normal_gt",
                &[2, 1, 2],
                &[0.0, 0.6, 0.8, 1.0],
            )));
            // The next element follows the zlib stream directly, unaligned.
            file.extend(f.double_matrix("after", &[1, 1], &[42.0]));
            file.extend(f.compressed(&f.double_matrix("last", &[1, 2], &[1.0, 2.0])));
            assert_same(
                &read_mat(&file).unwrap(),
                &[
                    arr("Normal_gt", vec![2, 1, 2], vec![0.0, 0.6, 0.8, 1.0]),
                    arr("after", vec![1, 1], vec![42.0]),
                    arr("last", vec![1, 2], vec![1.0, 2.0]),
                ],
            );
        }
    }

    #[test]
    fn matlab_compressed_errors() {
        let f = Fx(Endian::Little);
        // A corrupt checksum.
        let mut element = f.compressed(&f.double_matrix("x", &[1, 1], &[1.0]));
        let last = element.len() - 1;
        element[last] ^= 0xFF;
        let file = [f.header(), element].concat();
        assert!(matches!(read_mat(&file), Err(MatError::Decompress { .. })));
        // Something other than a matrix inside.
        let file = [f.header(), f.compressed(&f.doubles(&[1.0]))].concat();
        let e = read_mat(&file).unwrap_err();
        assert!(matches!(e, MatError::InCompressed { .. }), "{e}");
        // An inner tag that claims 4 GB from a few dozen compressed bytes.
        let mut claim = f.double_matrix("x", &[1, 1], &[1.0]);
        claim[4..8].copy_from_slice(&f.u32(u32::MAX));
        let file = [f.header(), f.compressed(&claim)].concat();
        let e = read_mat(&file).unwrap_err();
        assert!(e.to_string().contains("deflate cannot expand past"), "{e}");
    }

    #[test]
    fn matlab_other_storage_types() {
        let f = Fx(Endian::Little);
        let mut file = f.header();
        // MATLAB stores whole-valued doubles in the smallest type that holds them.
        file.extend(f.matrix(&[
            f.flags(MX_DOUBLE, 0),
            f.dims(&[1, 3]),
            f.name("as_uint8"),
            f.element(MI_UINT8, &[1, 2, 255]),
        ]));
        // And a 1×1 one in the small format.
        file.extend(f.matrix(&[
            f.flags(MX_DOUBLE, 0),
            f.dims(&[1, 1]),
            f.small(MI_INT8, b"one"),
            f.small(MI_INT8, &[0x80]),
        ]));
        file.extend(f.matrix(&[
            f.flags(MX_UINT8, FLAG_LOGICAL),
            f.dims(&[3, 1]),
            f.name("mask"),
            f.element(MI_UINT8, &[1, 0, 1]),
        ]));
        let int64: Vec<u8> = [-5i64, 1 << 40]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        file.extend(f.matrix(&[
            f.flags(MX_INT64, 0),
            f.dims(&[2, 1]),
            f.name("big"),
            f.element(MI_INT64, &int64),
        ]));
        let uint32: Vec<u8> = [u32::MAX, 0].iter().flat_map(|v| v.to_le_bytes()).collect();
        file.extend(f.matrix(&[
            f.flags(MX_DOUBLE, 0),
            f.dims(&[1, 2]),
            f.name("u32"),
            f.element(MI_UINT32, &uint32),
        ]));
        // Complex: the real part is returned.
        file.extend(f.matrix(&[
            f.flags(MX_DOUBLE, FLAG_COMPLEX),
            f.dims(&[1, 2]),
            f.name("z"),
            f.doubles(&[1.0, 2.0]),
            f.doubles(&[-1.0, -2.0]),
        ]));
        assert_same(
            &read_mat(&file).unwrap(),
            &[
                arr("as_uint8", vec![1, 3], vec![1.0, 2.0, 255.0]),
                arr("one", vec![1, 1], vec![-128.0]),
                arr("mask", vec![3, 1], vec![1.0, 0.0, 1.0]),
                arr("big", vec![2, 1], vec![-5.0, (1u64 << 40) as f64]),
                arr("u32", vec![1, 2], vec![f64::from(u32::MAX), 0.0]),
                arr("z", vec![1, 2], vec![1.0, 2.0]),
            ],
        );

        // A complex array without its imaginary part is corrupt.
        let file = [
            f.header(),
            f.matrix(&[
                f.flags(MX_DOUBLE, FLAG_COMPLEX),
                f.dims(&[1, 1]),
                f.name("z"),
                f.doubles(&[1.0]),
            ]),
        ]
        .concat();
        assert!(read_mat(&file).is_err());
    }

    #[test]
    fn matlab_skips_non_numeric() {
        let f = Fx(Endian::Little);
        let mut file = f.header();
        file.extend(f.double_matrix("KK", &[1, 1], &[1.0]));
        let text: Vec<u8> = "hello"
            .encode_utf16()
            .flat_map(|c| c.to_le_bytes())
            .collect();
        file.extend(f.matrix(&[
            f.flags(MX_CHAR, 0),
            f.dims(&[1, 5]),
            f.name("label"),
            f.element(MI_UINT16, &text),
        ]));
        // A struct, with a field-name length and field names the reader never looks at.
        file.extend(f.matrix(&[
            f.flags(2, 0),
            f.dims(&[1, 1]),
            f.name("s"),
            f.small(MI_INT32, &f.u32(8)),
            f.element(MI_INT8, b"field\0\0\0"),
            f.double_matrix("", &[1, 1], &[3.0]),
        ]));
        file.extend(f.compressed(&f.matrix(&[f.flags(MX_CELL, 0), f.dims(&[0, 0]), f.name("c")])));
        file.extend(f.double_matrix("Tc_1", &[3, 1], &[1.0, 2.0, 3.0]));
        let arrays = read_mat(&file).unwrap();
        assert_same(
            &arrays,
            &[
                arr("KK", vec![1, 1], vec![1.0]),
                arr("Tc_1", vec![3, 1], vec![1.0, 2.0, 3.0]),
            ],
        );
        assert!(find(&arrays, "label").is_none());
    }

    #[test]
    fn matlab_skips_subsystem_data() {
        let f = Fx(Endian::Little);
        let first = f.double_matrix("KK", &[1, 1], &[1.0]);
        let subsystem = (HEADER_LEN + first.len()) as u64;
        let mut file = f.header_with_subsystem(subsystem);
        file.extend(first);
        file.extend(f.matrix(&[
            f.flags(MX_UINT8, 0),
            f.dims(&[1, 8]),
            f.element(MI_INT8, b""),
            f.element(MI_UINT8, &[0, 1, 73, 77, 0, 0, 0, 0]),
        ]));
        let arrays = read_mat(&file).unwrap();
        assert_same(&arrays, &[arr("KK", vec![1, 1], vec![1.0])]);
    }

    #[test]
    fn matlab_header_errors() {
        assert!(matches!(read_mat(b""), Err(MatError::Truncated { .. })));
        let mut v73 = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .".to_vec();
        v73.resize(HEADER_LEN, b' ');
        assert!(matches!(read_mat(&v73), Err(MatError::Hdf5)));
        // A Level 4 file has no header: its first bytes are a matrix header.
        assert!(matches!(
            read_mat(&[0u8; 200]),
            Err(MatError::NotMat5 { .. })
        ));
        let mut version = Fx(Endian::Little).header();
        version[124] = 7;
        assert!(matches!(read_mat(&version), Err(MatError::NotMat5 { .. })));
        // A header alone is an empty file.
        assert!(read_mat(&Fx(Endian::Big).header()).unwrap().is_empty());
    }

    #[test]
    fn matlab_errors_name_variable_and_offset() {
        let f = Fx(Endian::Little);
        let file = [f.header(), f.double_matrix("KK", &[3, 3], &[1.0, 2.0])].concat();
        let e = read_mat(&file).unwrap_err();
        let message = e.to_string();
        assert!(
            matches!(e, MatError::InVariable { ref name, .. } if name == "KK"),
            "{message}"
        );
        // The real part's tag: after header, matrix tag, flags, dims and name (16 bytes each).
        assert!(
            message.contains(&format!("byte {}", HEADER_LEN + 8 + 16 + 16 + 16)),
            "{message}"
        );

        let file = [f.header(), f.doubles(&[1.0])].concat();
        let e = read_mat(&file).unwrap_err();
        assert!(e.to_string().contains("byte 128"), "{e}");

        let file = [f.header(), f.double_matrix("neg", &[-1, 1], &[])].concat();
        assert!(read_mat(&file).is_err());
    }

    /// Every prefix of `file` either fails or, cut exactly between variables, reads the
    /// variables before the cut.
    fn check_prefixes(file: &[u8], boundaries: &[usize], arrays: &[MatArray]) {
        for len in 0..file.len() {
            let result = read_mat(&file[..len]);
            match boundaries.iter().position(|&b| b == len) {
                Some(k) => assert_same(&result.unwrap(), &arrays[..k]),
                None => assert!(result.is_err(), "prefix of {len} bytes read"),
            }
        }
    }

    #[test]
    fn matlab_truncated_input_fails() {
        let arrays = sample_arrays();
        let file = write_mat(&arrays).unwrap();
        let boundaries: Vec<usize> = (0..arrays.len())
            .map(|k| write_mat(&arrays[..k]).unwrap().len())
            .collect();
        check_prefixes(&file, &boundaries, &arrays);

        let f = Fx(Endian::Big);
        let file = [
            f.header(),
            f.compressed(&f.double_matrix("Normal_gt", &[2, 2], &[0.0, 0.6, 0.8, 1.0])),
        ]
        .concat();
        check_prefixes(&file, &[HEADER_LEN], &[]);
    }

    #[test]
    fn matlab_corrupt_bytes_do_not_panic() {
        let f = Fx(Endian::Little);
        let mut files = vec![write_mat(&sample_arrays()[..4]).unwrap()];
        files.push(
            [
                f.header(),
                f.compressed(&f.double_matrix("KK", &[3, 1], &[1.0, 2.0, 3.0])),
                f.matrix(&[
                    f.flags(MX_DOUBLE, FLAG_COMPLEX),
                    f.dims(&[1, 1]),
                    f.small(MI_INT8, b"z"),
                    f.small(MI_UINT8, &[1]),
                    f.small(MI_UINT8, &[2]),
                ]),
            ]
            .concat(),
        );
        for file in files {
            for i in 0..file.len() {
                let original = file[i];
                for value in [
                    0x00,
                    0xFF,
                    0x80,
                    0x7F,
                    original ^ 0x01,
                    original.wrapping_add(1),
                ] {
                    let mut corrupt = file.clone();
                    corrupt[i] = value;
                    let _ = read_mat(&corrupt);
                }
            }
        }
    }

    #[test]
    fn matlab_diligent_normals() {
        let path = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/data/diligent/ballPNG/Normal_gt.mat"
        ));
        if !path.exists() {
            println!("skipping: ../shared/data/diligent not found");
            return;
        }
        let arrays = read_mat_file(path).unwrap();
        let normals = find(&arrays, "Normal_gt").unwrap();
        assert_eq!(normals.dims, vec![512, 612, 3]);
        let norm = |row: usize, col: usize| {
            (0..3)
                .map(|c| normals.get(&[row, col, c]).unwrap().powi(2))
                .sum::<f64>()
                .sqrt()
        };
        assert!((norm(256, 306) - 1.0).abs() < 1e-3, "{}", norm(256, 306));
        assert_eq!(norm(0, 0), 0.0);
    }
}
