//! Triangle meshes (the simulator's scenes, reconstructed and ground-truth surfaces): loading
//! scanned objects (OBJ, PLY in ASCII and both binary byte orders), normalising them into the
//! rig's working volume, normals, area and volume, a unit icosphere, and export (binary PLY,
//! OBJ) so meshes can be inspected in ordinary tools.
//!
//! Lengths are millimetres. Polygons are fan-triangulated on load, so every consumer (the BVH,
//! the renderer) sees triangles only. Errors name the file at fault and, for text, the line.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::fs;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};

use nalgebra::{Point3, Rotation3, Vector3};

/// Reservations taken from a file's own counts are capped, so a corrupt header announcing
/// billions of vertices fails on the missing data rather than on allocating memory up front.
const PREALLOC_LIMIT: usize = 1 << 20;

/// A triangle counts as zero-area when |e1 × e2| ≤ this · |e1| · |e2|, i.e. the sine of its
/// angle at vertex 0 is at rounding level. Relative, so it is independent of the mesh's scale.
const DEGENERATE_SINE: f64 = 1e-12;

/// An indexed triangle mesh. Triangles list vertex indices counter-clockwise seen from outside.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleMesh {
    /// Vertex positions, millimetres.
    pub positions: Vec<Point3<f64>>,
    /// Vertex indices into `positions`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// Why a mesh could not be read or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// Reading or writing the file failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A text line (OBJ, PLY header or ASCII PLY body) is malformed.
    #[error("{}: line {line}: {message}", path.display())]
    Parse {
        path: PathBuf,
        /// 1-based line number in the file.
        line: usize,
        message: String,
    },
    /// The body of a binary PLY is malformed or truncated.
    #[error("{}: byte {offset}: {message}", path.display())]
    Binary {
        path: PathBuf,
        /// Byte offset from the start of the file.
        offset: usize,
        message: String,
    },
    /// The file extension or the PLY format line names a format this module does not read.
    #[error("{}: unsupported mesh format: {reason}", path.display())]
    UnsupportedFormat { path: PathBuf, reason: String },
    /// A face refers to a vertex that does not exist.
    #[error(
        "{}: face {face}{}: vertex index {index} out of range for {vertex_count} vertices",
        path.display(),
        line_suffix(*line)
    )]
    IndexOutOfRange {
        path: PathBuf,
        /// 1-based position of the face among the file's faces.
        face: usize,
        /// 1-based line of the face, where the format has lines.
        line: Option<usize>,
        /// The index as written in the file (OBJ: 1-based or negative, PLY: 0-based).
        index: i64,
        vertex_count: usize,
    },
    /// The file holds no triangles.
    #[error("{}: mesh has no triangles", path.display())]
    Empty { path: PathBuf },
}

fn line_suffix(line: Option<usize>) -> String {
    line.map(|l| format!(" (line {l})")).unwrap_or_default()
}

fn parse_error(path: &Path, line: usize, message: impl Into<String>) -> MeshError {
    MeshError::Parse {
        path: path.to_path_buf(),
        line,
        message: message.into(),
    }
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> MeshError + '_ {
    move |source| MeshError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Splits a polygon into the triangles (p0, pᵢ, pᵢ₊₁), which keeps its winding.
fn push_fan(triangles: &mut Vec<[u32; 3]>, polygon: &[u32]) {
    if let Some((&first, rest)) = polygon.split_first() {
        triangles.extend(rest.windows(2).map(|pair| [first, pair[0], pair[1]]));
    }
}

/// Remembers the largest vertex index seen, so files whose faces precede (PLY) or refer
/// forward to (OBJ) their vertices are checked once every vertex is known.
#[derive(Default)]
struct IndexCheck {
    largest: Option<(u32, usize, Option<usize>, i64)>,
}

impl IndexCheck {
    fn note(&mut self, index: u32, face: usize, line: Option<usize>, written: i64) {
        if self.largest.is_none_or(|(largest, ..)| index > largest) {
            self.largest = Some((index, face, line, written));
        }
    }

    fn finish(&self, path: &Path, vertex_count: usize) -> Result<(), MeshError> {
        match self.largest {
            Some((index, face, line, written)) if index as usize >= vertex_count => {
                Err(MeshError::IndexOutOfRange {
                    path: path.to_path_buf(),
                    face,
                    line,
                    index: written,
                    vertex_count,
                })
            }
            _ => Ok(()),
        }
    }
}

impl TriangleMesh {
    /// Loads an OBJ or PLY file, chosen by the extension (case-insensitive).
    pub fn load(path: &Path) -> Result<Self, MeshError> {
        let extension = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match extension.as_deref() {
            Some("obj") => {
                let bytes = fs::read(path).map_err(io_error(path))?;
                // Exporters write comments and material names in legacy encodings; geometry
                // is ASCII, so a lossy decode loses nothing that matters.
                Self::parse_obj(&String::from_utf8_lossy(&bytes), path)
            }
            Some("ply") => {
                let bytes = fs::read(path).map_err(io_error(path))?;
                Self::parse_ply(&bytes, path)
            }
            _ => Err(MeshError::UnsupportedFormat {
                path: path.to_path_buf(),
                reason: "expected extension .obj or .ply".into(),
            }),
        }
    }

    /// Parses Wavefront OBJ text; `source` only names the file in errors.
    ///
    /// Reads `v` (extra w or colour components ignored) and `f` (`v`, `v/vt`, `v//vn`,
    /// `v/vt/vn`, negative indices relative to the vertices so far). Other statements
    /// (texture coordinates, normals, groups, materials, lines) are ignored.
    pub fn parse_obj(text: &str, source: &Path) -> Result<Self, MeshError> {
        let mut mesh = TriangleMesh::default();
        let mut check = IndexCheck::default();
        let mut polygon = Vec::new();
        let mut faces = 0_usize;
        for (line_index, raw_line) in text.lines().enumerate() {
            let line = line_index + 1;
            let content = raw_line.split_once('#').map_or(raw_line, |(c, _)| c);
            let mut tokens = content.split_whitespace();
            match tokens.next() {
                Some("v") => {
                    let mut coordinate = [0.0; 3];
                    for c in &mut coordinate {
                        let token = tokens.next().ok_or_else(|| {
                            parse_error(source, line, "vertex needs three coordinates")
                        })?;
                        *c = token
                            .parse::<f64>()
                            .ok()
                            .filter(|v| v.is_finite())
                            .ok_or_else(|| {
                                parse_error(
                                    source,
                                    line,
                                    format!(
                                        "bad vertex coordinate `{token}` (not a finite number)"
                                    ),
                                )
                            })?;
                    }
                    mesh.positions.push(Point3::from(coordinate));
                }
                Some("f") => {
                    faces += 1;
                    polygon.clear();
                    for token in tokens {
                        let vertex = token.split_once('/').map_or(token, |(v, _)| v);
                        let written: i64 = vertex.parse().map_err(|_| {
                            parse_error(source, line, format!("bad face vertex `{token}`"))
                        })?;
                        let resolved = match written {
                            0 => {
                                return Err(parse_error(
                                    source,
                                    line,
                                    "face index 0 (OBJ indices start at 1)",
                                ));
                            }
                            i if i > 0 => i - 1,
                            // Relative: -1 is the most recent vertex.
                            i => mesh.positions.len() as i64 + i,
                        };
                        let index =
                            u32::try_from(resolved).map_err(|_| MeshError::IndexOutOfRange {
                                path: source.to_path_buf(),
                                face: faces,
                                line: Some(line),
                                index: written,
                                vertex_count: mesh.positions.len(),
                            })?;
                        check.note(index, faces, Some(line), written);
                        polygon.push(index);
                    }
                    if polygon.len() < 3 {
                        return Err(parse_error(
                            source,
                            line,
                            "face needs at least three vertices",
                        ));
                    }
                    push_fan(&mut mesh.triangles, &polygon);
                }
                _ => {}
            }
        }
        check.finish(source, mesh.positions.len())?;
        if mesh.triangles.is_empty() {
            return Err(MeshError::Empty {
                path: source.to_path_buf(),
            });
        }
        Ok(mesh)
    }

    /// Parses a PLY file (ASCII, binary little- or big-endian); `source` only names the file
    /// in errors.
    ///
    /// Needs a `vertex` element with scalar `x`, `y`, `z` of any numeric type and a `face`
    /// element with a list `vertex_indices` (or `vertex_index`). Other properties and
    /// elements, list-valued ones included, are skipped.
    pub fn parse_ply(bytes: &[u8], source: &Path) -> Result<Self, MeshError> {
        let header = ply::parse_header(bytes, source)?;
        match header.format {
            ply::Format::Ascii => {
                let body = bytes.get(header.body_offset..).unwrap_or_default();
                let text = std::str::from_utf8(body).map_err(|_| {
                    parse_error(source, header.body_line, "ASCII body is not valid UTF-8")
                })?;
                let mut reader = ply::AsciiBody::new(text, header.body_line, source);
                ply::read_body(&header, &mut reader, source)
            }
            ply::Format::BinaryLittleEndian | ply::Format::BinaryBigEndian => {
                let mut reader = ply::BinaryBody {
                    bytes,
                    pos: header.body_offset,
                    big_endian: header.format == ply::Format::BinaryBigEndian,
                    path: source,
                };
                ply::read_body(&header, &mut reader, source)
            }
        }
    }

    /// Encodes the mesh as binary little-endian PLY: `float x y z`, `list uchar int
    /// vertex_indices`.
    pub fn to_ply_binary(&self) -> Vec<u8> {
        let mut header = String::new();
        // Writing to a String cannot fail.
        let _ = write!(
            header,
            "ply\nformat binary_little_endian 1.0\ncomment written by formats::mesh\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             element face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.positions.len(),
            self.triangles.len()
        );
        let mut out = Vec::with_capacity(
            header.len() + self.positions.len() * 12 + self.triangles.len() * 13,
        );
        out.extend_from_slice(header.as_bytes());
        for p in &self.positions {
            for c in [p.x, p.y, p.z] {
                out.extend_from_slice(&(c as f32).to_le_bytes());
            }
        }
        for triangle in &self.triangles {
            out.push(3);
            for &index in triangle {
                // `int` is signed, but an index below 2³¹ has the same bytes either way, and a
                // mesh with 2³¹ vertices would not fit in memory.
                out.extend_from_slice(&index.to_le_bytes());
            }
        }
        out
    }

    /// Writes the mesh as binary little-endian PLY (see [`Self::to_ply_binary`]).
    pub fn write_ply(&self, path: &Path) -> Result<(), MeshError> {
        fs::write(path, self.to_ply_binary()).map_err(io_error(path))
    }

    /// Writes the mesh as OBJ, coordinates in shortest round-trip decimal form.
    pub fn write_obj(&self, path: &Path) -> Result<(), MeshError> {
        let file = fs::File::create(path).map_err(io_error(path))?;
        let mut out = BufWriter::new(file);
        let write_all = |out: &mut BufWriter<fs::File>| -> std::io::Result<()> {
            writeln!(out, "# written by formats::mesh")?;
            for p in &self.positions {
                writeln!(out, "v {} {} {}", p.x, p.y, p.z)?;
            }
            for [a, b, c] in &self.triangles {
                writeln!(out, "f {} {} {}", a + 1, b + 1, c + 1)?;
            }
            out.flush()
        };
        write_all(&mut out).map_err(io_error(path))
    }

    /// Axis-aligned bounds of all positions as (min, max); both are the origin when there are
    /// no positions.
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let Some(first) = self.positions.first() else {
            return (Point3::origin(), Point3::origin());
        };
        self.positions
            .iter()
            .fold((*first, *first), |(lo, hi), p| (lo.inf(p), hi.sup(p)))
    }

    // Indexing by vertex index: every reader refuses an index out of range (`IndexCheck`),
    // and the meshers emit only their own vertices.
    fn corners(&self, triangle: usize) -> [Point3<f64>; 3] {
        self.triangles[triangle].map(|i| self.positions[i as usize])
    }

    /// Twice the area, along the normal (right-hand rule).
    fn scaled_normal(&self, triangle: usize) -> Vector3<f64> {
        let [p0, p1, p2] = self.corners(triangle);
        (p1 - p0).cross(&(p2 - p0))
    }

    /// Unit normal of a triangle by the right-hand rule (counter-clockwise = outward), or the
    /// zero vector for a degenerate triangle.
    ///
    /// # Panics
    /// If `triangle` or one of its vertex indices is out of range.
    pub fn face_normal(&self, triangle: usize) -> Vector3<f64> {
        self.scaled_normal(triangle)
            .try_normalize(0.0)
            .unwrap_or_else(Vector3::zeros)
    }

    /// Area-weighted vertex normals, unit length; zero for vertices in no (non-degenerate)
    /// triangle.
    ///
    /// # Panics
    /// If a vertex index is out of range.
    pub fn vertex_normals(&self) -> Vec<Vector3<f64>> {
        let mut normals = vec![Vector3::zeros(); self.positions.len()];
        for (t, triangle) in self.triangles.iter().enumerate() {
            let n = self.scaled_normal(t);
            for &i in triangle {
                normals[i as usize] += n;
            }
        }
        for n in &mut normals {
            *n = n.try_normalize(0.0).unwrap_or_else(Vector3::zeros);
        }
        normals
    }

    /// Total triangle area, square millimetres.
    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| 0.5 * self.scaled_normal(t).norm())
            .sum()
    }

    /// Signed enclosed volume by the divergence theorem (sum of origin-apex tetrahedra), cubic
    /// millimetres: positive for a closed mesh with outward winding. For an open mesh the
    /// value depends on where the origin is.
    pub fn volume(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [p0, p1, p2] = self.corners(t);
                p0.coords.dot(&p1.coords.cross(&p2.coords))
            })
            .sum::<f64>()
            / 6.0
    }

    /// The mesh with every position mapped to `R·(s·p) + t`. A negative scale mirrors the
    /// mesh and so turns its winding inside out.
    pub fn transformed(
        &self,
        scale: f64,
        rotation: &Rotation3<f64>,
        translation: &Vector3<f64>,
    ) -> Self {
        TriangleMesh {
            positions: self
                .positions
                .iter()
                .map(|p| Point3::from(rotation * (p.coords * scale) + translation))
                .collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// The mesh uniformly scaled and translated so that its bounding-box centre lands on
    /// `centre` and half the box diagonal becomes `radius`. A mesh whose box is a single point
    /// is only translated.
    pub fn normalised(&self, centre: &Point3<f64>, radius: f64) -> Self {
        let (lo, hi) = self.bounds();
        let box_centre = nalgebra::center(&lo, &hi);
        let half_diagonal = (hi - lo).norm() / 2.0;
        let scale = if half_diagonal > 0.0 && half_diagonal.is_finite() {
            radius / half_diagonal
        } else {
            1.0
        };
        TriangleMesh {
            positions: self
                .positions
                .iter()
                .map(|p| centre + (p - box_centre) * scale)
                .collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// Drops triangles that repeat a vertex index or have zero area (collinear or coincident
    /// corners, up to rounding). Vertices are kept, so indices stay valid.
    ///
    /// # Panics
    /// If a vertex index is out of range.
    pub fn remove_degenerate(&mut self) {
        let positions = &self.positions;
        self.triangles.retain(|&[a, b, c]| {
            if a == b || b == c || a == c {
                return false;
            }
            let p0 = positions[a as usize];
            let e1 = positions[b as usize] - p0;
            let e2 = positions[c as usize] - p0;
            e1.cross(&e2).norm() > DEGENERATE_SINE * e1.norm() * e2.norm()
        });
    }
}

/// The PLY reader: header, then one body walk shared by the ASCII and binary encodings.
mod ply {
    use super::{
        IndexCheck, MeshError, PREALLOC_LIMIT, Path, Point3, TriangleMesh, parse_error, push_fan,
    };

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub(super) enum Format {
        Ascii,
        BinaryLittleEndian,
        BinaryBigEndian,
    }

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub(super) enum ScalarType {
        I8,
        U8,
        I16,
        U16,
        I32,
        U32,
        F32,
        F64,
    }

    impl ScalarType {
        fn from_name(name: &str) -> Option<Self> {
            Some(match name {
                "char" | "int8" => Self::I8,
                "uchar" | "uint8" => Self::U8,
                "short" | "int16" => Self::I16,
                "ushort" | "uint16" => Self::U16,
                "int" | "int32" => Self::I32,
                "uint" | "uint32" => Self::U32,
                "float" | "float32" => Self::F32,
                "double" | "float64" => Self::F64,
                _ => return None,
            })
        }

        fn size(self) -> usize {
            match self {
                Self::I8 | Self::U8 => 1,
                Self::I16 | Self::U16 => 2,
                Self::I32 | Self::U32 | Self::F32 => 4,
                Self::F64 => 8,
            }
        }

        fn is_integer(self) -> bool {
            !matches!(self, Self::F32 | Self::F64)
        }
    }

    #[derive(Clone, Copy, Debug)]
    pub(super) enum Scalar {
        Int(i64),
        Float(f64),
    }

    impl Scalar {
        fn as_f64(self) -> f64 {
            match self {
                Self::Int(i) => i as f64,
                Self::Float(f) => f,
            }
        }

        /// Integers only; list counts and indices are declared with integer types, which the
        /// header check enforces, so a float here is a reader bug, not a file error.
        fn as_i64(self) -> i64 {
            match self {
                Self::Int(i) => i,
                Self::Float(f) => f as i64,
            }
        }
    }

    #[derive(Debug)]
    enum Property {
        Scalar {
            name: String,
            ty: ScalarType,
        },
        List {
            name: String,
            count: ScalarType,
            item: ScalarType,
        },
    }

    impl Property {
        fn name(&self) -> &str {
            match self {
                Self::Scalar { name, .. } | Self::List { name, .. } => name,
            }
        }
    }

    #[derive(Debug)]
    struct Element {
        name: String,
        count: usize,
        properties: Vec<Property>,
        /// Header line, for errors about what the element lacks.
        line: usize,
    }

    pub(super) struct Header {
        pub(super) format: Format,
        elements: Vec<Element>,
        pub(super) body_offset: usize,
        /// Line number of the first body line (ASCII).
        pub(super) body_line: usize,
    }

    pub(super) fn parse_header(bytes: &[u8], path: &Path) -> Result<Header, MeshError> {
        let mut format = None;
        let mut elements: Vec<Element> = Vec::new();
        let mut offset = 0;
        let mut line = 0;
        loop {
            line += 1;
            let rest = bytes.get(offset..).unwrap_or_default();
            if rest.is_empty() {
                return Err(parse_error(path, line, "missing `end_header`"));
            }
            let (raw, next) = match rest.iter().position(|&b| b == b'\n') {
                Some(n) => (&rest[..n], offset + n + 1),
                None => (rest, bytes.len()),
            };
            offset = next;
            let text = String::from_utf8_lossy(raw);
            let mut tokens = text.split_whitespace();
            let keyword = tokens.next();
            if line == 1 {
                if keyword != Some("ply") || tokens.next().is_some() {
                    return Err(parse_error(path, line, "not a PLY file (no `ply` magic)"));
                }
                continue;
            }
            match keyword {
                None | Some("comment") | Some("obj_info") => {}
                Some("format") => {
                    let name = tokens.next().unwrap_or_default();
                    format = Some(match name {
                        "ascii" => Format::Ascii,
                        "binary_little_endian" => Format::BinaryLittleEndian,
                        "binary_big_endian" => Format::BinaryBigEndian,
                        _ => {
                            return Err(MeshError::UnsupportedFormat {
                                path: path.to_path_buf(),
                                reason: format!("PLY format `{name}` (line {line})"),
                            });
                        }
                    });
                }
                Some("element") => {
                    let (Some(name), Some(count), None) =
                        (tokens.next(), tokens.next(), tokens.next())
                    else {
                        return Err(parse_error(path, line, "expected `element <name> <count>`"));
                    };
                    let count = count.parse().map_err(|_| {
                        parse_error(path, line, format!("bad element count `{count}`"))
                    })?;
                    elements.push(Element {
                        name: name.to_owned(),
                        count,
                        properties: Vec::new(),
                        line,
                    });
                }
                Some("property") => {
                    let Some(element) = elements.last_mut() else {
                        return Err(parse_error(path, line, "property before any element"));
                    };
                    let scalar_type = |name: Option<&str>| {
                        let name = name.unwrap_or_default();
                        ScalarType::from_name(name).ok_or_else(|| {
                            parse_error(path, line, format!("unknown property type `{name}`"))
                        })
                    };
                    let first = tokens.next();
                    let property = if first == Some("list") {
                        let count = scalar_type(tokens.next())?;
                        let item = scalar_type(tokens.next())?;
                        if !count.is_integer() {
                            return Err(parse_error(
                                path,
                                line,
                                "list count type must be integral",
                            ));
                        }
                        Property::List {
                            name: tokens.next().unwrap_or_default().to_owned(),
                            count,
                            item,
                        }
                    } else {
                        Property::Scalar {
                            ty: scalar_type(first)?,
                            name: tokens.next().unwrap_or_default().to_owned(),
                        }
                    };
                    if property.name().is_empty() || tokens.next().is_some() {
                        return Err(parse_error(path, line, "expected `property <type> <name>`"));
                    }
                    element.properties.push(property);
                }
                Some("end_header") => break,
                Some(other) => {
                    return Err(parse_error(
                        path,
                        line,
                        format!("unknown header keyword `{other}`"),
                    ));
                }
            }
        }
        let format = format.ok_or_else(|| parse_error(path, line, "missing `format` line"))?;
        Ok(Header {
            format,
            elements,
            body_offset: offset,
            body_line: line + 1,
        })
    }

    /// One element instance's worth of reading, whatever the encoding.
    pub(super) trait Body {
        fn scalar(&mut self, ty: ScalarType) -> Result<Scalar, MeshError>;
        fn skip(&mut self, ty: ScalarType) -> Result<(), MeshError> {
            self.scalar(ty).map(|_| ())
        }
        /// Line of the last value read, where the encoding has lines.
        fn line(&self) -> Option<usize>;
        fn error(&self, message: String) -> MeshError;
    }

    pub(super) struct AsciiBody<'a> {
        lines: std::iter::Enumerate<std::str::Lines<'a>>,
        tokens: std::str::SplitWhitespace<'a>,
        first_line: usize,
        line: usize,
        path: &'a Path,
    }

    impl<'a> AsciiBody<'a> {
        pub(super) fn new(text: &'a str, first_line: usize, path: &'a Path) -> Self {
            AsciiBody {
                lines: text.lines().enumerate(),
                tokens: "".split_whitespace(),
                first_line,
                line: first_line,
                path,
            }
        }

        fn token(&mut self) -> Result<&'a str, MeshError> {
            loop {
                if let Some(token) = self.tokens.next() {
                    return Ok(token);
                }
                let Some((i, text)) = self.lines.next() else {
                    return Err(self.error("unexpected end of data".into()));
                };
                self.line = self.first_line + i;
                self.tokens = text.split_whitespace();
            }
        }
    }

    impl Body for AsciiBody<'_> {
        fn scalar(&mut self, ty: ScalarType) -> Result<Scalar, MeshError> {
            let token = self.token()?;
            let value = if ty.is_integer() {
                token.parse().ok().map(Scalar::Int)
            } else {
                token.parse().ok().map(Scalar::Float)
            };
            value.ok_or_else(|| self.error(format!("bad {ty:?} value `{token}`")))
        }

        fn line(&self) -> Option<usize> {
            Some(self.line)
        }

        fn error(&self, message: String) -> MeshError {
            parse_error(self.path, self.line, message)
        }
    }

    pub(super) struct BinaryBody<'a> {
        pub(super) bytes: &'a [u8],
        pub(super) pos: usize,
        pub(super) big_endian: bool,
        pub(super) path: &'a Path,
    }

    impl BinaryBody<'_> {
        fn take<const N: usize>(&mut self) -> Result<[u8; N], MeshError> {
            let chunk = self
                .bytes
                .get(self.pos..)
                .and_then(|rest| rest.first_chunk::<N>())
                .ok_or_else(|| self.error("data ends early".into()))?;
            self.pos += N;
            Ok(*chunk)
        }
    }

    macro_rules! decode {
        ($body:expr, $t:ty) => {{
            let bytes = $body.take::<{ size_of::<$t>() }>()?;
            if $body.big_endian {
                <$t>::from_be_bytes(bytes)
            } else {
                <$t>::from_le_bytes(bytes)
            }
        }};
    }

    impl Body for BinaryBody<'_> {
        fn scalar(&mut self, ty: ScalarType) -> Result<Scalar, MeshError> {
            Ok(match ty {
                ScalarType::I8 => Scalar::Int(decode!(self, i8).into()),
                ScalarType::U8 => Scalar::Int(decode!(self, u8).into()),
                ScalarType::I16 => Scalar::Int(decode!(self, i16).into()),
                ScalarType::U16 => Scalar::Int(decode!(self, u16).into()),
                ScalarType::I32 => Scalar::Int(decode!(self, i32).into()),
                ScalarType::U32 => Scalar::Int(decode!(self, u32).into()),
                ScalarType::F32 => Scalar::Float(decode!(self, f32).into()),
                ScalarType::F64 => Scalar::Float(decode!(self, f64)),
            })
        }

        fn skip(&mut self, ty: ScalarType) -> Result<(), MeshError> {
            let end = self.pos + ty.size();
            if end > self.bytes.len() {
                return Err(self.error("data ends early".into()));
            }
            self.pos = end;
            Ok(())
        }

        fn line(&self) -> Option<usize> {
            None
        }

        fn error(&self, message: String) -> MeshError {
            MeshError::Binary {
                path: self.path.to_path_buf(),
                offset: self.pos,
                message,
            }
        }
    }

    fn list_count(body: &mut impl Body, ty: ScalarType) -> Result<usize, MeshError> {
        let count = body.scalar(ty)?.as_i64();
        usize::try_from(count).map_err(|_| body.error(format!("negative list length {count}")))
    }

    fn skip_property(body: &mut impl Body, property: &Property) -> Result<(), MeshError> {
        match property {
            Property::Scalar { ty, .. } => body.skip(*ty),
            Property::List { count, item, .. } => {
                for _ in 0..list_count(body, *count)? {
                    body.skip(*item)?;
                }
                Ok(())
            }
        }
    }

    /// What the vertex element contributes: the positions of x, y, z among its properties.
    fn coordinate_slots(element: &Element, path: &Path) -> Result<[usize; 3], MeshError> {
        let mut slots = [0; 3];
        for (slot, axis) in slots.iter_mut().zip(["x", "y", "z"]) {
            *slot = element
                .properties
                .iter()
                .position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
                .ok_or_else(|| {
                    parse_error(
                        path,
                        element.line,
                        format!("vertex element has no scalar property `{axis}`"),
                    )
                })?;
        }
        Ok(slots)
    }

    fn index_slot(element: &Element, path: &Path) -> Result<usize, MeshError> {
        let slot = element
            .properties
            .iter()
            .position(|p| {
                matches!(p, Property::List { name, .. }
                    if name == "vertex_indices" || name == "vertex_index")
            })
            .ok_or_else(|| {
                parse_error(
                    path,
                    element.line,
                    "face element has no list property `vertex_indices`",
                )
            })?;
        // `slot` was found among these properties just above.
        if let Property::List { item, .. } = element.properties[slot]
            && !item.is_integer()
        {
            return Err(parse_error(
                path,
                element.line,
                "vertex indices must be integral",
            ));
        }
        Ok(slot)
    }

    pub(super) fn read_body(
        header: &Header,
        body: &mut impl Body,
        path: &Path,
    ) -> Result<TriangleMesh, MeshError> {
        let mut mesh = TriangleMesh::default();
        let mut check = IndexCheck::default();
        let mut saw_vertices = false;
        let mut faces = 0_usize;
        let mut polygon = Vec::new();
        for element in &header.elements {
            match element.name.as_str() {
                "vertex" => {
                    saw_vertices = true;
                    let slots = coordinate_slots(element, path)?;
                    mesh.positions.reserve(element.count.min(PREALLOC_LIMIT));
                    let mut coordinate = [0.0; 3];
                    for _ in 0..element.count {
                        for (i, property) in element.properties.iter().enumerate() {
                            match (property, slots.iter().position(|&s| s == i)) {
                                (Property::Scalar { ty, .. }, Some(axis)) => {
                                    let value = body.scalar(*ty)?.as_f64();
                                    if !value.is_finite() {
                                        return Err(body.error(format!(
                                            "vertex {} has coordinate {value}: not a finite number",
                                            mesh.positions.len() + 1
                                        )));
                                    }
                                    coordinate[axis] = value;
                                }
                                _ => skip_property(body, property)?,
                            }
                        }
                        mesh.positions.push(Point3::from(coordinate));
                    }
                }
                "face" => {
                    let slot = index_slot(element, path)?;
                    mesh.triangles.reserve(element.count.min(PREALLOC_LIMIT));
                    for _ in 0..element.count {
                        faces += 1;
                        for (i, property) in element.properties.iter().enumerate() {
                            match property {
                                Property::List { count, item, .. } if i == slot => {
                                    let n = list_count(body, *count)?;
                                    if n < 3 {
                                        return Err(body.error(format!(
                                            "face {faces} has {n} vertices, needs at least 3"
                                        )));
                                    }
                                    polygon.clear();
                                    for _ in 0..n {
                                        let written = body.scalar(*item)?.as_i64();
                                        let index = u32::try_from(written).map_err(|_| {
                                            MeshError::IndexOutOfRange {
                                                path: path.to_path_buf(),
                                                face: faces,
                                                line: body.line(),
                                                index: written,
                                                vertex_count: mesh.positions.len(),
                                            }
                                        })?;
                                        check.note(index, faces, body.line(), written);
                                        polygon.push(index);
                                    }
                                    push_fan(&mut mesh.triangles, &polygon);
                                }
                                _ => skip_property(body, property)?,
                            }
                        }
                    }
                }
                // An element without properties holds no data however many it counts:
                // nothing to skip (and no loop of 2^64 empty steps on a hostile header).
                _ if element.properties.is_empty() => {}
                _ => {
                    for _ in 0..element.count {
                        for property in &element.properties {
                            skip_property(body, property)?;
                        }
                    }
                }
            }
        }
        if !saw_vertices {
            return Err(parse_error(
                path,
                header.body_line - 1,
                "no `vertex` element",
            ));
        }
        check.finish(path, mesh.positions.len())?;
        if mesh.triangles.is_empty() {
            return Err(MeshError::Empty {
                path: path.to_path_buf(),
            });
        }
        Ok(mesh)
    }
}

/// Unit icosphere with `subdivisions` levels of 4-to-1 triangle splitting, outward-facing.
pub fn icosphere(subdivisions: u32) -> TriangleMesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut positions: Vec<Point3<f64>> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Point3::from(Vector3::new(x, y, z).normalize()))
    .collect();
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut midpoints: HashMap<(u32, u32), u32> = HashMap::new();
        let mut midpoint = |a: u32, b: u32, positions: &mut Vec<Point3<f64>>| {
            let key = (a.min(b), a.max(b));
            *midpoints.entry(key).or_insert_with(|| {
                let m = (positions[a as usize].coords + positions[b as usize].coords).normalize();
                positions.push(Point3::from(m));
                (positions.len() - 1) as u32
            })
        };
        let mut finer = Vec::with_capacity(triangles.len() * 4);
        for [a, b, c] in triangles {
            let ab = midpoint(a, b, &mut positions);
            let bc = midpoint(b, c, &mut positions);
            let ca = midpoint(c, a, &mut positions);
            finer.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = finer;
    }
    // The index table above winds counter-clockwise seen from outside, and so does every split.
    TriangleMesh {
        positions,
        triangles,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Unit;

    const CUBE_OBJ: &str = "\
# unit cube, side 2, centred on the origin, outward counter-clockwise faces
mtllib cube.mtl
o cube
v -1 -1 -1
v  1 -1 -1
v  1  1 -1
v -1  1 -1
v -1 -1  1
v  1 -1  1
v  1  1  1
v -1  1  1
vt 0 0
vn 0 0 1
g sides
usemtl grey
s off
f 1 4 3 2
f 5 6 7 8
f 1 2 6 5
f 2 3 7 6
f 3 4 8 7
f 4 1 5 8
";

    fn src(name: &str) -> PathBuf {
        PathBuf::from(name)
    }

    fn cube() -> TriangleMesh {
        TriangleMesh::parse_obj(CUBE_OBJ, &src("cube.obj")).expect("cube parses")
    }

    fn assert_close(a: f64, b: f64, tolerance: f64) {
        assert!((a - b).abs() <= tolerance, "{a} vs {b}");
    }

    /// A scratch path unique to this process and test.
    fn scratch(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("sim-mesh-test-{}-{name}", std::process::id()))
    }

    #[test]
    fn the_icosphere_is_closed_outward_and_close_to_the_unit_sphere() {
        let sphere = icosphere(3);
        assert_eq!(sphere.triangles.len(), 20 * 64);
        let volume = sphere.volume();
        let exact = 4.0 / 3.0 * std::f64::consts::PI;
        assert!(volume > 0.0, "faces must point outward");
        assert!((volume / exact - 1.0).abs() < 0.02, "{volume}");
    }

    #[test]
    fn cube_area_volume_and_outward_normals() {
        let mesh = cube();
        assert_eq!(mesh.positions.len(), 8);
        assert_eq!(mesh.triangles.len(), 12);
        assert_close(mesh.surface_area(), 24.0, 1e-12);
        assert_close(mesh.volume(), 8.0, 1e-12);
        for t in 0..mesh.triangles.len() {
            let n = mesh.face_normal(t);
            assert_close(n.norm(), 1.0, 1e-12);
            let [p0, p1, p2] = mesh.corners(t);
            let centroid = (p0.coords + p1.coords + p2.coords) / 3.0;
            assert!(n.dot(&centroid) > 0.0, "triangle {t} points inward");
        }
        for (p, n) in mesh.positions.iter().zip(mesh.vertex_normals()) {
            assert_close(n.norm(), 1.0, 1e-12);
            assert!(n.dot(&p.coords) > 0.0);
        }
        assert_eq!(
            mesh.bounds(),
            (Point3::new(-1.0, -1.0, -1.0), Point3::new(1.0, 1.0, 1.0))
        );
    }

    #[test]
    fn scaled_cube_area_and_volume() {
        let side = 3.5;
        let mesh = cube().transformed(side / 2.0, &Rotation3::identity(), &Vector3::zeros());
        assert_close(mesh.surface_area(), 6.0 * side * side, 1e-9);
        assert_close(mesh.volume(), side * side * side, 1e-9);
    }

    #[test]
    fn obj_face_forms_polygons_and_extra_vertex_components() {
        let text = "\
v 0 0 0 1.0
v 1 0 0 0.5 0.5 0.5
v 1 1 0
v 0 1 0
v -0.5 0.5 0
vt 0 0
vn 0 0 1
f 1/1 2/1 3/1 4/1
f 1//1 2//1 3//1
f 1/1/1 2/1/1 3/1/1 4/1/1 5/1/1   # a pentagon
";
        let mesh = TriangleMesh::parse_obj(text, &src("forms.obj")).unwrap();
        assert_eq!(mesh.positions[1], Point3::new(1.0, 0.0, 0.0));
        assert_eq!(
            mesh.triangles,
            vec![
                [0, 1, 2],
                [0, 2, 3],
                [0, 1, 2],
                [0, 1, 2],
                [0, 2, 3],
                [0, 3, 4]
            ]
        );
        // A flat counter-clockwise polygon in z = 0: every normal is +z.
        for n in mesh.vertex_normals() {
            assert_close((n - Vector3::z()).norm(), 0.0, 1e-12);
        }
    }

    #[test]
    fn obj_negative_indices_are_relative() {
        let text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 1 1 0\nf -3/1 -1/1 -2/1\n";
        let mesh = TriangleMesh::parse_obj(text, &src("rel.obj")).unwrap();
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [1, 3, 2]]);
    }

    #[test]
    fn obj_forward_references_are_allowed() {
        let text = "f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n";
        let mesh = TriangleMesh::parse_obj(text, &src("fwd.obj")).unwrap();
        assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn obj_malformed_line_names_file_and_line() {
        let text = "v 0 0 0\nv 1 0 0\nv 0 abc 0\nf 1 2 3\n";
        let error = TriangleMesh::parse_obj(text, &src("models/bad.obj")).unwrap_err();
        assert!(
            matches!(error, MeshError::Parse { line: 3, .. }),
            "{error:?}"
        );
        let message = error.to_string();
        assert!(message.contains("models/bad.obj"), "{message}");
        assert!(message.contains("line 3"), "{message}");
        assert!(message.contains("abc"), "{message}");
    }

    #[test]
    fn obj_errors() {
        let path = src("e.obj");
        let parse = |text| TriangleMesh::parse_obj(text, &path).unwrap_err();
        let error = parse("v 0 0 0\nv 1 inf 0\nv 0 1 0\nf 1 2 3\n");
        assert!(matches!(error, MeshError::Parse { line: 2, .. }), "{error}");
        assert!(error.to_string().contains("`inf` (not a finite number)"));
        assert!(matches!(
            parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n"),
            MeshError::IndexOutOfRange {
                face: 1,
                line: Some(4),
                index: 4,
                vertex_count: 3,
                ..
            }
        ));
        assert!(matches!(
            parse("v 0 0 0\nf -1 -2 -3\n"),
            MeshError::IndexOutOfRange { index: -2, .. }
        ));
        assert!(matches!(
            parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"),
            MeshError::Parse { line: 4, .. }
        ));
        assert!(matches!(
            parse("v 0 0 0\nv 1 0 0\nf 1 2\n"),
            MeshError::Parse { line: 3, .. }
        ));
        assert!(matches!(parse("v 0 0\n"), MeshError::Parse { line: 1, .. }));
        assert!(matches!(
            parse("# nothing\nv 0 0 0\n"),
            MeshError::Empty { .. }
        ));
        let error = parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n").to_string();
        assert!(
            error.contains("e.obj") && error.contains("line 4"),
            "{error}"
        );
    }

    /// The cube as ASCII PLY with per-vertex normals and colours, plus elements the reader must
    /// skip: one before the faces with a list property, one after.
    fn cube_ascii_ply() -> String {
        let mesh = cube();
        let mut text = String::from(
            "ply\r\nformat ascii 1.0\r\ncomment exported with extras\r\nobj_info test\r\n\
             element vertex 8\nproperty float x\nproperty float y\nproperty float z\n\
             property float nx\nproperty float ny\nproperty float nz\n\
             property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n\
             element material 2\nproperty list uchar float coefficients\nproperty int id\n\
             element face 6\nproperty uchar flags\nproperty list uchar int vertex_indices\n\
             property list uint8 float32 texcoord\n\
             element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n",
        );
        for p in &mesh.positions {
            text += &format!("{} {} {} 0 0 1 255 128 0 255\n", p.x, p.y, p.z);
        }
        text += "3 0.5 0.25 0.125 7\n0 8\n";
        for face in [
            [0, 3, 2, 1],
            [4, 5, 6, 7],
            [0, 1, 5, 4],
            [1, 2, 6, 5],
            [2, 3, 7, 6],
            [3, 0, 4, 7],
        ] {
            text += &format!(
                "1 4 {} {} {} {} 2 0.0 1.0\n",
                face[0], face[1], face[2], face[3]
            );
        }
        text += "0 1\n";
        text
    }

    #[test]
    fn ascii_ply_with_extra_properties_and_elements() {
        let mesh = TriangleMesh::parse_ply(cube_ascii_ply().as_bytes(), &src("cube.ply")).unwrap();
        assert_eq!(mesh, cube());
    }

    #[test]
    fn binary_ply_round_trip() {
        let original = cube().transformed(
            1.25,
            &Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, 2.0, 3.0)), 0.7),
            &Vector3::new(10.0, -20.0, 30.0),
        );
        let bytes = original.to_ply_binary();
        let decoded = TriangleMesh::parse_ply(&bytes, &src("round.ply")).unwrap();
        assert_eq!(decoded.triangles, original.triangles);
        for (a, b) in decoded.positions.iter().zip(&original.positions) {
            for axis in 0..3 {
                assert_eq!(a[axis], f64::from(b[axis] as f32));
            }
        }
        assert_close(decoded.volume(), original.volume(), 1e-4);
    }

    /// Encodes values for a hand-built binary PLY in either byte order.
    struct Encoder {
        bytes: Vec<u8>,
        big_endian: bool,
    }

    macro_rules! put {
        ($enc:expr, $value:expr) => {{
            let v = $value;
            if $enc.big_endian {
                $enc.bytes.extend_from_slice(&v.to_be_bytes());
            } else {
                $enc.bytes.extend_from_slice(&v.to_le_bytes());
            }
        }};
    }

    /// A quad (0,0,0) (2,0,0) (2,3,0) (0,3,0) and one triangle above it, with doubles, a short
    /// extra property, a list-valued element in between and `vertex_index` naming.
    fn mixed_binary_ply(big_endian: bool) -> Vec<u8> {
        let format = if big_endian {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let mut enc = Encoder {
            bytes: format!(
                "ply\nformat {format} 1.0\nelement vertex 5\nproperty int16 quality\n\
                 property double x\nproperty float64 y\nproperty double z\n\
                 property list uchar int extra\n\
                 element camera 2\nproperty list ushort double matrix\nproperty char tag\n\
                 element face 2\nproperty list uint8 uint32 vertex_index\nproperty uint flags\n\
                 end_header\n"
            )
            .into_bytes(),
            big_endian,
        };
        let vertices: [[f64; 3]; 5] = [
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [2.0, 3.0, 0.0],
            [0.0, 3.0, 0.0],
            [1.0, 1.0, 5.0],
        ];
        for (i, v) in vertices.iter().enumerate() {
            put!(enc, -7_i16);
            for c in v {
                put!(enc, *c);
            }
            put!(enc, i as u8);
            for k in 0..i as i32 {
                put!(enc, k);
            }
        }
        for n in [3_u16, 0] {
            put!(enc, n);
            for k in 0..n {
                put!(enc, f64::from(k));
            }
            put!(enc, -1_i8);
        }
        put!(enc, 4_u8);
        for i in [0_u32, 1, 2, 3] {
            put!(enc, i);
        }
        put!(enc, 0xdead_beef_u32);
        put!(enc, 3_u8);
        for i in [0_u32, 1, 4] {
            put!(enc, i);
        }
        put!(enc, 0_u32);
        enc.bytes
    }

    #[test]
    fn binary_ply_both_byte_orders_with_skipped_data() {
        for big_endian in [false, true] {
            let bytes = mixed_binary_ply(big_endian);
            let mesh = TriangleMesh::parse_ply(&bytes, &src("mixed.ply")).unwrap();
            assert_eq!(mesh.positions.len(), 5);
            assert_eq!(mesh.positions[2], Point3::new(2.0, 3.0, 0.0));
            assert_eq!(mesh.positions[4], Point3::new(1.0, 1.0, 5.0));
            assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 4]]);
        }
    }

    #[test]
    fn binary_ply_integer_coordinates() {
        let mut enc = Encoder {
            bytes: b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n\
                     property char x\nproperty ushort y\nproperty uint8 z\n\
                     element face 1\nproperty list uchar short vertex_indices\nend_header\n"
                .to_vec(),
            big_endian: false,
        };
        for (x, y, z) in [(-1_i8, 0_u16, 0_u8), (1, 0, 0), (0, 40_000, 200)] {
            put!(enc, x);
            put!(enc, y);
            put!(enc, z);
        }
        put!(enc, 3_u8);
        for i in [0_i16, 1, 2] {
            put!(enc, i);
        }
        let mesh = TriangleMesh::parse_ply(&enc.bytes, &src("int.ply")).unwrap();
        assert_eq!(mesh.positions[0], Point3::new(-1.0, 0.0, 0.0));
        assert_eq!(mesh.positions[2], Point3::new(0.0, 40_000.0, 200.0));
    }

    #[test]
    fn ply_errors() {
        let path = src("broken.ply");
        let mut truncated = mixed_binary_ply(false);
        truncated.truncate(truncated.len() - 3);
        let error = TriangleMesh::parse_ply(&truncated, &path).unwrap_err();
        assert!(matches!(error, MeshError::Binary { .. }), "{error:?}");
        assert!(error.to_string().contains("broken.ply"));

        let error = TriangleMesh::parse_ply(b"ply\nformat binary_middle_endian 1.0\n", &path);
        assert!(matches!(error, Err(MeshError::UnsupportedFormat { .. })));

        let error = TriangleMesh::parse_ply(b"PLY?\n", &path);
        assert!(matches!(error, Err(MeshError::Parse { line: 1, .. })));

        let no_end = b"ply\nformat ascii 1.0\nelement vertex 0\n";
        assert!(matches!(
            TriangleMesh::parse_ply(no_end, &path),
            Err(MeshError::Parse { .. })
        ));

        let bad_type = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n";
        assert!(matches!(
            TriangleMesh::parse_ply(bad_type, &path),
            Err(MeshError::Parse { line: 4, .. })
        ));

        let header = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n\
                      property float y\nproperty float z\nelement face 1\n\
                      property list uchar int vertex_indices\nend_header\n";
        let ascii = |body: &str| {
            TriangleMesh::parse_ply(format!("{header}{body}").as_bytes(), &path).unwrap_err()
        };
        let error = ascii("0 0 0\n1 0 0\n0 nan 0\n3 0 1 2\n");
        assert!(
            error.to_string().contains("vertex 3 has coordinate NaN"),
            "{error}"
        );
        // An element of no properties counting 2^64 - 1 items: skipped at once, not looped.
        let empty_element = format!(
            "ply\nformat ascii 1.0\nelement junk 18446744073709551615\n{}",
            header.trim_start_matches("ply\nformat ascii 1.0\n")
        );
        let mesh = TriangleMesh::parse_ply(
            format!("{empty_element}0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n").as_bytes(),
            &path,
        )
        .unwrap();
        assert_eq!(mesh.triangles.len(), 1);
        let error = ascii("0 0 0\n1 0 0\n0 x 0\n3 0 1 2\n");
        assert!(
            matches!(error, MeshError::Parse { line: 12, .. }),
            "{error:?}"
        );
        assert!(error.to_string().contains("line 12"));
        assert!(matches!(
            ascii("0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n"),
            MeshError::IndexOutOfRange {
                face: 1,
                index: 3,
                vertex_count: 3,
                ..
            }
        ));
        assert!(matches!(
            ascii("0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n"),
            MeshError::IndexOutOfRange { index: -1, .. }
        ));
        assert!(matches!(
            ascii("0 0 0\n1 0 0\n0 1 0\n2 0 1\n"),
            MeshError::Parse { line: 13, .. }
        ));
        assert!(matches!(
            ascii("0 0 0\n1 0 0\n0 1 0\n"),
            MeshError::Parse { .. }
        ));

        let no_faces = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n\
                        property float y\nproperty float z\nend_header\n0 0 0\n";
        assert!(matches!(
            TriangleMesh::parse_ply(no_faces.as_bytes(), &path),
            Err(MeshError::Empty { .. })
        ));
        let no_z = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n\
                    property float y\nend_header\n0 0\n";
        assert!(matches!(
            TriangleMesh::parse_ply(no_z.as_bytes(), &path),
            Err(MeshError::Parse { line: 3, .. })
        ));
    }

    #[test]
    fn load_and_write_files() {
        let mesh = cube();
        let obj = scratch("cube.OBJ");
        let ply = scratch("cube.Ply");
        mesh.write_obj(&obj).unwrap();
        mesh.write_ply(&ply).unwrap();
        let from_obj = TriangleMesh::load(&obj);
        let from_ply = TriangleMesh::load(&ply);
        let _ = fs::remove_file(&obj);
        let _ = fs::remove_file(&ply);
        assert_eq!(from_obj.unwrap(), mesh);
        assert_eq!(from_ply.unwrap(), mesh);

        let missing = scratch("missing.obj");
        let error = TriangleMesh::load(&missing).unwrap_err();
        assert!(matches!(error, MeshError::Io { .. }));
        assert!(error.to_string().contains("missing.obj"));
        assert!(matches!(
            TriangleMesh::load(Path::new("model.stl")),
            Err(MeshError::UnsupportedFormat { .. })
        ));
        assert!(matches!(
            TriangleMesh::load(Path::new("model")),
            Err(MeshError::UnsupportedFormat { .. })
        ));
        let unwritable = Path::new("/nonexistent-dir/x.ply");
        assert!(matches!(
            mesh.write_ply(unwritable),
            Err(MeshError::Io { .. })
        ));
    }

    #[test]
    fn transformed_applies_scale_then_rotation_then_translation() {
        let mesh = TriangleMesh {
            positions: vec![Point3::new(1.0, 0.0, 0.0)],
            triangles: vec![],
        };
        let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let moved = mesh.transformed(2.0, &rotation, &Vector3::new(0.0, 0.0, 5.0));
        assert_close(
            (moved.positions[0] - Point3::new(0.0, 2.0, 5.0)).norm(),
            0.0,
            1e-12,
        );
    }

    #[test]
    fn normalised_centres_and_scales() {
        let mesh = cube().transformed(
            7.0,
            &Rotation3::identity(),
            &Vector3::new(100.0, 50.0, -3.0),
        );
        let centre = Point3::new(1.0, 2.0, 3.0);
        let normalised = mesh.normalised(&centre, 10.0);
        let (lo, hi) = normalised.bounds();
        assert_close((nalgebra::center(&lo, &hi) - centre).norm(), 0.0, 1e-12);
        assert_close((hi - lo).norm() / 2.0, 10.0, 1e-12);
        assert_close(normalised.volume(), (20.0 / 3.0_f64.sqrt()).powi(3), 1e-9);

        let point = TriangleMesh {
            positions: vec![Point3::new(4.0, 4.0, 4.0)],
            triangles: vec![],
        };
        assert_eq!(point.normalised(&centre, 10.0).positions, vec![centre]);
        assert_eq!(
            TriangleMesh::default().bounds(),
            (Point3::origin(), Point3::origin())
        );
    }

    #[test]
    fn degenerate_triangles() {
        let mut mesh = TriangleMesh {
            positions: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
                Point3::new(0.3, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
            ],
            triangles: vec![
                [0, 1, 2],
                [0, 0, 2],
                [0, 3, 1],
                [1, 4, 2],
                [2, 1, 0],
                [1, 2, 1],
            ],
        };
        assert_eq!(mesh.face_normal(2), Vector3::zeros());
        assert_eq!(mesh.face_normal(3), Vector3::zeros());
        assert_eq!(mesh.face_normal(4), -Vector3::z());
        mesh.remove_degenerate();
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [2, 1, 0]]);
        let lone = mesh.vertex_normals();
        assert_eq!(lone[3], Vector3::zeros());
    }

    fn check_real_mesh(path: &str, vertices: std::ops::Range<usize>, min_triangles: usize) {
        let path = Path::new(path);
        if !path.exists() {
            println!("skipping: ../shared/data/meshes not found");
            return;
        }
        let mesh = TriangleMesh::load(path).unwrap();
        assert!(
            vertices.contains(&mesh.positions.len()),
            "{} vertices",
            mesh.positions.len()
        );
        assert!(
            mesh.triangles.len() >= min_triangles,
            "{} triangles",
            mesh.triangles.len()
        );
        assert!(mesh.surface_area() > 0.0);
        let (lo, hi) = mesh.bounds();
        assert!((hi - lo).iter().all(|d| d.is_finite() && *d > 0.0));
    }

    #[test]
    fn loads_spot() {
        check_real_mesh(
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../shared/data/meshes/spot.obj"
            ),
            2_500..3_500,
            5_000,
        );
    }

    #[test]
    fn loads_stanford_bunny() {
        check_real_mesh(
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../shared/data/meshes/stanford-bunny.obj"
            ),
            34_000..38_000,
            65_000,
        );
    }
}
