//! NumPy `.npy` files of little-endian `f32` arrays: how exact ground truth (normals, depth)
//! is stored, so it loads with `numpy.load` as well as here. Only what the project writes is
//! read back: version 1.0, `<f4`, C order.

use std::path::{Path, PathBuf};

const MAGIC: &[u8] = b"\x93NUMPY";

/// Why an `.npy` file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    /// File system failure.
    #[error("cannot {action} {path}: {source}")]
    Io {
        /// "read" or "write".
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// Not an array this reader understands.
    #[error("{path} is not a little-endian float32 C-order .npy file: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Writes `data` (C order) with `shape`.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), NpyError> {
    debug_assert_eq!(shape.iter().product::<usize>(), data.len());
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Header padded with spaces and ended by a newline so the data starts 64-byte aligned.
    let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut bytes = Vec::with_capacity(MAGIC.len() + 4 + header.len() + data.len() * 4);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&[1, 0]);
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for value in data {
        bytes.extend_from_slice(&value.to_le_bytes());
    }
    std::fs::write(path, bytes).map_err(|source| NpyError::Io {
        action: "write",
        path: path.to_path_buf(),
        source,
    })
}

/// Reads an array written by [`write_f32`] (or NumPy, with the same dtype and order).
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), NpyError> {
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        action: "read",
        path: path.to_path_buf(),
        source,
    })?;
    parse_f32(&bytes, path)
}

/// Parses the bytes of an `.npy` file of `<f4` values in C order; `path` names it in errors.
/// The shape the header claims is checked against the bytes before anything is allocated.
pub fn parse_f32(bytes: &[u8], path: &Path) -> Result<(Vec<usize>, Vec<f32>), NpyError> {
    let format = |reason: &str| NpyError::Format {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    };
    let (Some(magic), Some(&[low, high])) = (bytes.get(..6), bytes.get(8..10)) else {
        return Err(format("missing the NUMPY magic"));
    };
    if magic != MAGIC {
        return Err(format("missing the NUMPY magic"));
    }
    let header_len = u16::from_le_bytes([low, high]) as usize;
    let header = bytes
        .get(10..10 + header_len)
        .ok_or_else(|| format("truncated header"))?;
    let header = std::str::from_utf8(header).map_err(|_| format("header is not text"))?;
    if !header.contains("'descr': '<f4'") || !header.contains("'fortran_order': False") {
        return Err(format("dtype is not <f4 in C order"));
    }
    let shape_start = header
        .find("'shape': (")
        .ok_or_else(|| format("no shape"))?
        + "'shape': (".len();
    let shape_text = header
        .get(shape_start..)
        .and_then(|rest| rest.split_once(')'))
        .map(|(shape, _)| shape)
        .ok_or_else(|| format("unterminated shape"))?;
    let shape: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse()
                .map_err(|_| format("shape is not a list of sizes"))
        })
        .collect::<Result<_, _>>()?;
    // In range: the header's slice above ended there.
    let data_bytes = bytes.get(10 + header_len..).unwrap_or_default();
    // Checked against the file before anything is allocated: a header may claim any shape.
    let claimed_bytes = shape
        .iter()
        .try_fold(4usize, |bytes, &n| bytes.checked_mul(n));
    if claimed_bytes != Some(data_bytes.len()) {
        return Err(format(&format!(
            "shape {shape:?} needs {} bytes of data, but the file has {}",
            claimed_bytes.map_or_else(|| "more than addressable".to_string(), |b| b.to_string()),
            data_bytes.len()
        )));
    }
    let data = data_bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(<[u8; 4]>::try_from(c).unwrap_or_default()))
        .collect();
    Ok((shape, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_with_an_aligned_header() {
        let dir = std::env::temp_dir().join(format!("npy-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.npy");
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        write_f32(&path, &[2, 3, 4], &data).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(
            (bytes.len() - 24 * 4) % 64,
            0,
            "data must start 64-byte aligned"
        );
        assert_eq!(read_f32(&path).unwrap(), (vec![2, 3, 4], data));
        write_f32(&path, &[5], &[1.0; 5]).unwrap();
        assert_eq!(read_f32(&path).unwrap().0, vec![5]);
        std::fs::write(&path, b"not numpy").unwrap();
        assert!(read_f32(&path).unwrap_err().to_string().contains("a.npy"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
