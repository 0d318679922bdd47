//! The DiLiGenT-MV dataset layout, written and read, so synthetic scans exchange with the
//! published benchmark and its tools.
//!
//! ```text
//! OBJECT/
//!   Calib_Results.mat      KK (3×3), Rc_i (3×3), Tc_i (3×1, mm) for views i = 1…V: x_cam = Rc·X + Tc
//!   mesh_Gt.ply            the object in world millimetres
//!   view_01/ … view_V/
//!     001.png … LLL.png    16-bit RGB linear images, dark frame subtracted
//!     filenames.txt        the image names, one per line
//!     light_directions.txt L rows "x y z": unit vectors toward each light
//!     light_intensities.txt L rows "r g b"
//!     mask.png             8-bit, object pixels 255
//!     Normal_gt.mat        Normal_gt, H×W×3 unit normals (zero outside the mask)
//!     Normal_gt.png        8-bit picture of the normals
//! ```
//!
//! DiLiGenT's normals and light directions use x right, y **up**, z **toward** the camera; this
//! module converts to and from the OpenCV camera frame used everywhere else (negate y and z),
//! here and nowhere else.

use crate::matlab::{MatArray, MatError, find, read_mat_file, write_mat_file};
use crate::mesh::{MeshError, TriangleMesh};
use crate::png16::{PngError, read_mono16};
use image::{ImageBuffer, Luma, Rgb};
use nalgebra::{Matrix3, Vector3};
use std::path::{Path, PathBuf};

/// Why a DiLiGenT-MV folder could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum DiligentError {
    /// File system failure.
    #[error("cannot {action} {path}: {source}")]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// An image failed to encode or decode.
    #[error("image {path}: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The codec's complaint.
        source: image::ImageError,
    },
    /// A MAT-file failed (its error names the file).
    #[error("{source}")]
    Mat {
        /// The file.
        path: PathBuf,
        /// The codec's complaint.
        source: MatError,
    },
    /// The mesh failed.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// A 16-bit PNG failed.
    #[error(transparent)]
    Png(#[from] PngError),
    /// Contents are not what the layout requires.
    #[error("{path}: {message}")]
    Invalid {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Converts a vector between the OpenCV camera frame and DiLiGenT's (the map is its own inverse).
/// Private: every reader and writer of this module converts, so no caller has to.
fn flip_yz(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// One view as written to or read from the layout. Vectors in the OpenCV camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DiligentView {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Per light: linear mono samples (written to all three channels), dark-subtracted.
    pub images: Vec<Vec<u16>>,
    /// Per light: unit direction toward the light.
    pub light_directions: Vec<Vector3<f64>>,
    /// Per light: RGB intensity.
    pub light_intensities: Vec<[f64; 3]>,
    /// Object pixels.
    pub mask: Vec<bool>,
    /// Ground-truth unit normals per pixel (zero outside the mask), where known.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Camera pose: `x_cam = rotation · x_world + translation` (mm).
    pub rotation: Matrix3<f64>,
    /// See `rotation`.
    pub translation: Vector3<f64>,
}

fn io<'a>(
    action: &'static str,
    path: &'a Path,
) -> impl FnOnce(std::io::Error) -> DiligentError + 'a {
    move |source| DiligentError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

fn view_dir(root: &Path, view: usize) -> PathBuf {
    root.join(format!("view_{:02}", view + 1))
}

/// Writes one view's folder (`view` counts from 0; the folder from `view_01`).
pub fn write_view(root: &Path, view: usize, data: &DiligentView) -> Result<(), DiligentError> {
    let dir = view_dir(root, view);
    std::fs::create_dir_all(&dir).map_err(io("create", &dir))?;
    let (w, h) = (data.width, data.height);
    let mut names = String::new();
    for (light, samples) in data.images.iter().enumerate() {
        let name = format!("{:03}.png", light + 1);
        let path = dir.join(&name);
        let rgb: Vec<u16> = samples.iter().flat_map(|&s| [s, s, s]).collect();
        let image: ImageBuffer<Rgb<u16>, Vec<u16>> = ImageBuffer::from_raw(w, h, rgb)
            .ok_or_else(|| invalid(&path, "image size does not match its samples"))?;
        image.save(&path).map_err(|source| DiligentError::Image {
            path: path.clone(),
            source,
        })?;
        names.push_str(&name);
        names.push('\n');
    }
    write_text(&dir.join("filenames.txt"), &names)?;
    let directions: String = data
        .light_directions
        .iter()
        .map(|d| {
            let d = flip_yz(d);
            format!("{:.12e} {:.12e} {:.12e}\n", d.x, d.y, d.z)
        })
        .collect();
    write_text(&dir.join("light_directions.txt"), &directions)?;
    let intensities: String = data
        .light_intensities
        .iter()
        .map(|i| format!("{:.12e} {:.12e} {:.12e}\n", i[0], i[1], i[2]))
        .collect();
    write_text(&dir.join("light_intensities.txt"), &intensities)?;

    let mask_path = dir.join("mask.png");
    let mask: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_raw(
        w,
        h,
        data.mask.iter().map(|&m| if m { 255 } else { 0 }).collect(),
    )
    .ok_or_else(|| invalid(&mask_path, "mask size does not match the image"))?;
    mask.save(&mask_path)
        .map_err(|source| DiligentError::Image {
            path: mask_path.clone(),
            source,
        })?;

    if let Some(normals) = &data.normals {
        write_normals(&dir, w, h, normals, &data.mask)?;
    }
    Ok(())
}

/// `Normal_gt.mat` (H×W×3, column-major, DiLiGenT frame) and its 8-bit picture.
fn write_normals(
    dir: &Path,
    w: u32,
    h: u32,
    normals: &[[f32; 3]],
    mask: &[bool],
) -> Result<(), DiligentError> {
    let (wu, hu) = (w as usize, h as usize);
    let mut column_major = vec![0.0f64; wu * hu * 3];
    let mut preview = Vec::with_capacity(wu * hu * 3);
    for row in 0..hu {
        for col in 0..wu {
            let n = normals[row * wu + col];
            let n = flip_yz(&Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64));
            for k in 0..3 {
                column_major[row + hu * (col + wu * k)] = n[k];
            }
            let inside = mask[row * wu + col];
            preview.extend((0..3).map(|k| {
                if inside {
                    ((n[k] + 1.0) / 2.0 * 255.0).round() as u8
                } else {
                    0
                }
            }));
        }
    }
    let mat_path = dir.join("Normal_gt.mat");
    let normals = MatArray::new("Normal_gt", vec![hu, wu, 3], column_major).map_err(|source| {
        DiligentError::Mat {
            path: mat_path.clone(),
            source,
        }
    })?;
    write_mat_file(&mat_path, &[normals]).map_err(|source| DiligentError::Mat {
        path: mat_path.clone(),
        source,
    })?;
    let preview_path = dir.join("Normal_gt.png");
    let preview: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(w, h, preview)
        .ok_or_else(|| invalid(&preview_path, "normal map size does not match the image"))?;
    preview
        .save(&preview_path)
        .map_err(|source| DiligentError::Image {
            path: preview_path,
            source,
        })?;
    Ok(())
}

/// Writes the object-level files: `Calib_Results.mat` (from each view's pose) and, where the
/// ground truth is known, `mesh_Gt.ply`.
pub fn write_object(
    root: &Path,
    intrinsics: &Matrix3<f64>,
    poses: &[(Matrix3<f64>, Vector3<f64>)],
    mesh: Option<&TriangleMesh>,
) -> Result<(), DiligentError> {
    std::fs::create_dir_all(root).map_err(io("create", root))?;
    let mut arrays = vec![MatArray::from_matrix(
        "KK",
        &nalgebra::DMatrix::from_iterator(3, 3, intrinsics.iter().cloned()),
    )];
    for (i, (rotation, translation)) in poses.iter().enumerate() {
        arrays.push(MatArray::from_matrix(
            format!("Rc_{}", i + 1),
            &nalgebra::DMatrix::from_iterator(3, 3, rotation.iter().cloned()),
        ));
        arrays.push(MatArray::from_matrix(
            format!("Tc_{}", i + 1),
            &nalgebra::DMatrix::from_iterator(3, 1, translation.iter().cloned()),
        ));
    }
    let path = root.join("Calib_Results.mat");
    write_mat_file(&path, &arrays).map_err(|source| DiligentError::Mat {
        path: path.clone(),
        source,
    })?;
    if let Some(mesh) = mesh {
        mesh.write_ply(&root.join("mesh_Gt.ply"))?;
    }
    Ok(())
}

/// A DiLiGenT-MV object folder opened for reading.
#[derive(Debug, Clone)]
pub struct DiligentDataset {
    /// The object folder.
    pub root: PathBuf,
    /// Camera matrix K.
    pub intrinsics: Matrix3<f64>,
    /// Per view: `x_cam = R·X + T`.
    pub poses: Vec<(Matrix3<f64>, Vector3<f64>)>,
}

impl DiligentDataset {
    /// Reads `Calib_Results.mat` and counts the view folders. Every matrix must be finite and
    /// each `Rc_i` a rotation, so a damaged file fails here, naming the variable, rather than as
    /// poses that put the cameras anywhere.
    pub fn open(root: &Path) -> Result<Self, DiligentError> {
        let calib_path = root.join("Calib_Results.mat");
        let arrays = read_mat_file(&calib_path).map_err(|source| DiligentError::Mat {
            path: calib_path.clone(),
            source,
        })?;
        let matrix = |name: &str,
                      rows: usize,
                      cols: usize|
         -> Result<nalgebra::DMatrix<f64>, DiligentError> {
            let m = find(&arrays, name)
                .and_then(|a| a.to_matrix())
                .ok_or_else(|| invalid(&calib_path, &format!("no variable {name}")))?;
            if m.shape() != (rows, cols) {
                return Err(invalid(
                    &calib_path,
                    &format!("{name} is {:?}, expected {rows}×{cols}", m.shape()),
                ));
            }
            if let Some(bad) = m.iter().find(|v| !v.is_finite()) {
                return Err(invalid(
                    &calib_path,
                    &format!("{name} holds {bad}: not a finite number"),
                ));
            }
            Ok(m)
        };
        let k = matrix("KK", 3, 3)?;
        let intrinsics = Matrix3::from_iterator(k.iter().cloned());
        if !(intrinsics[(0, 0)] > 0.0 && intrinsics[(1, 1)] > 0.0) {
            return Err(invalid(
                &calib_path,
                &format!(
                    "KK has focal lengths {} and {}: not positive",
                    intrinsics[(0, 0)],
                    intrinsics[(1, 1)]
                ),
            ));
        }
        let mut poses = Vec::new();
        for view in 1.. {
            if find(&arrays, &format!("Rc_{view}")).is_none() {
                break;
            }
            let r = matrix(&format!("Rc_{view}"), 3, 3)?;
            let t = matrix(&format!("Tc_{view}"), 3, 1)?;
            let rotation = Matrix3::from_iterator(r.iter().cloned());
            let off_orthonormal = (rotation.transpose() * rotation - Matrix3::identity()).amax();
            if off_orthonormal > 1e-3 || rotation.determinant() < 0.0 {
                return Err(invalid(
                    &calib_path,
                    &format!(
                        "Rc_{view} is not a rotation (RᵀR differs from I by {off_orthonormal:.3e}, det {:.4})",
                        rotation.determinant()
                    ),
                ));
            }
            poses.push((rotation, Vector3::from_iterator(t.iter().cloned())));
        }
        if poses.is_empty() {
            return Err(invalid(&calib_path, "no Rc_1/Tc_1: no views"));
        }
        Ok(Self {
            root: root.to_path_buf(),
            intrinsics,
            poses,
        })
    }

    /// Number of views.
    pub fn views(&self) -> usize {
        self.poses.len()
    }

    /// Image file names of a view, in light order ([`read_image_names`]).
    pub fn image_names(&self, view: usize) -> Result<Vec<String>, DiligentError> {
        read_image_names(&view_dir(&self.root, view))
    }

    /// One image as mono samples (the mean of the channels of an RGB file) with its size.
    pub fn image(&self, view: usize, light: usize) -> Result<(u32, u32, Vec<u16>), DiligentError> {
        let names = self.image_names(view)?;
        let dir = view_dir(&self.root, view);
        let name = names.get(light).ok_or_else(|| {
            invalid(
                &dir,
                &format!("no light {} (the view has {})", light + 1, names.len()),
            )
        })?;
        Ok(read_mono16(&dir.join(name))?)
    }

    /// Everything of one view, checked for consistency: as many images, light directions and
    /// intensities as each other, every image and the mask of one size.
    pub fn view(&self, view: usize) -> Result<DiligentView, DiligentError> {
        let dir = view_dir(&self.root, view);
        let &(rotation, translation) = self.poses.get(view).ok_or_else(|| {
            invalid(
                &self.root,
                &format!(
                    "no view {} (Calib_Results.mat has {})",
                    view + 1,
                    self.poses.len()
                ),
            )
        })?;
        let names = self.image_names(view)?;
        let (light_directions, light_intensities) = read_lights(&dir, names.len())?;
        let mut images = Vec::with_capacity(names.len());
        let (mut width, mut height) = (0, 0);
        for name in &names {
            let path = dir.join(name);
            let (w, h, samples) = read_mono16(&path)?;
            if images.is_empty() {
                (width, height) = (w, h);
            } else if (w, h) != (width, height) {
                return Err(invalid(
                    &path,
                    &format!("the image is {w}×{h}, the first one {width}×{height}"),
                ));
            }
            images.push(samples);
        }
        let mask_path = dir.join("mask.png");
        let mask_image = image::open(&mask_path).map_err(|source| DiligentError::Image {
            path: mask_path.clone(),
            source,
        })?;
        if mask_image.width() != width || mask_image.height() != height {
            return Err(invalid(
                &mask_path,
                &format!(
                    "the mask is {}×{}, the images {width}×{height}",
                    mask_image.width(),
                    mask_image.height()
                ),
            ));
        }
        let mask: Vec<bool> = mask_image.to_luma8().pixels().map(|p| p.0[0] > 0).collect();
        let normal_path = dir.join("Normal_gt.mat");
        let normals = if normal_path.exists() {
            Some(read_normals(&normal_path, width, height)?)
        } else {
            None
        };
        Ok(DiligentView {
            width,
            height,
            images,
            light_directions,
            light_intensities,
            mask,
            normals,
            rotation,
            translation,
        })
    }
}

/// The image names of a DiLiGenT object or view folder, in light order: `filenames.txt` (one
/// per line) or, without it, `001.png`, `002.png`, … while they exist. Each name must be a
/// plain file name in the folder (no separator, no `..`), so the list cannot send a reader
/// elsewhere.
pub fn read_image_names(dir: &Path) -> Result<Vec<String>, DiligentError> {
    let list = dir.join("filenames.txt");
    if !list.exists() {
        let names: Vec<String> = (1..)
            .map(|i| format!("{i:03}.png"))
            .take_while(|name| dir.join(name).exists())
            .collect();
        if names.is_empty() {
            return Err(invalid(
                dir,
                "neither filenames.txt nor 001.png: not a DiLiGenT object folder",
            ));
        }
        return Ok(names);
    }
    let text = std::fs::read_to_string(&list).map_err(io("read", &list))?;
    let mut names = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let name = line.trim();
        if name.is_empty() {
            continue;
        }
        let mut components = Path::new(name).components();
        let plain = matches!(
            (components.next(), components.next()),
            (Some(std::path::Component::Normal(_)), None)
        );
        if !plain {
            return Err(invalid(
                &list,
                &format!(
                    "line {}: {name:?} is not a file name in the folder (no separators or ..)",
                    n + 1
                ),
            ));
        }
        names.push(name.to_string());
    }
    if names.is_empty() {
        return Err(invalid(&list, "lists no images"));
    }
    Ok(names)
}

/// Per light of a folder: its direction (OpenCV camera frame) and its RGB intensity.
pub type Lights = (Vec<Vector3<f64>>, Vec<[f64; 3]>);

/// The light directions ([`read_light_directions`]) and intensities
/// ([`read_light_intensities`]) of the object or view folder `dir`, which has `images` images:
/// one of each per image, or an error naming all three counts.
pub fn read_lights(dir: &Path, images: usize) -> Result<Lights, DiligentError> {
    let directions = read_light_directions(&dir.join("light_directions.txt"))?;
    let intensities = read_light_intensities(&dir.join("light_intensities.txt"))?;
    if directions.len() != images || intensities.len() != images {
        return Err(invalid(
            dir,
            &format!(
                "{images} images, {} light directions, {} light intensities; they must match",
                directions.len(),
                intensities.len()
            ),
        ));
    }
    Ok((directions, intensities))
}

/// Reads `Normal_gt` (H×W×3, DiLiGenT frame) as camera-frame normals, row-major. Every value
/// must be finite (the background holds zeros, not NaN).
pub fn read_normals(path: &Path, width: u32, height: u32) -> Result<Vec<[f32; 3]>, DiligentError> {
    let arrays = read_mat_file(path).map_err(|source| DiligentError::Mat {
        path: path.to_path_buf(),
        source,
    })?;
    let normal =
        find(&arrays, "Normal_gt").ok_or_else(|| invalid(path, "no variable Normal_gt"))?;
    let (hu, wu) = (height as usize, width as usize);
    if normal.dims != [hu, wu, 3] || normal.data.len() != hu * wu * 3 {
        return Err(invalid(
            path,
            &format!("Normal_gt is {:?}, the images {hu}×{wu}", normal.dims),
        ));
    }
    if let Some(bad) = normal.data.iter().find(|v| !v.is_finite()) {
        return Err(invalid(
            path,
            &format!("Normal_gt holds {bad}: not a finite number"),
        ));
    }
    Ok((0..hu * wu)
        .map(|i| {
            let (row, col) = (i / wu, i % wu);
            // In range: the length was checked against H·W·3 above.
            let n = flip_yz(&Vector3::from_fn(|k, _| {
                normal.data[row + hu * (col + wu * k)]
            }));
            [n.x as f32, n.y as f32, n.z as f32]
        })
        .collect())
}

/// Reads `light_directions.txt` (DiLiGenT frame: y up, z toward the camera) as directions in
/// the OpenCV camera frame, as written (not normalised). A zero row is refused: it is no
/// direction.
pub fn read_light_directions(path: &Path) -> Result<Vec<Vector3<f64>>, DiligentError> {
    let rows = read_rows(path)?;
    if let Some(n) = rows.iter().position(|r| r.iter().all(|&v| v == 0.0)) {
        return Err(invalid(
            path,
            &format!("light {} has direction 0 0 0: not a direction", n + 1),
        ));
    }
    Ok(rows
        .into_iter()
        .map(|r| flip_yz(&Vector3::new(r[0], r[1], r[2])))
        .collect())
}

/// Reads `light_intensities.txt`: per light, RGB intensities that must all be positive (an
/// image is divided by them).
pub fn read_light_intensities(path: &Path) -> Result<Vec<[f64; 3]>, DiligentError> {
    let rows = read_rows(path)?;
    for (n, row) in rows.iter().enumerate() {
        if let Some(bad) = row.iter().find(|&&v| v <= 0.0) {
            return Err(invalid(
                path,
                &format!("light {} has intensity {bad}: not positive", n + 1),
            ));
        }
    }
    Ok(rows)
}

/// Reads a text file of three numbers per line (`light_directions.txt`,
/// `light_intensities.txt`); blank lines are skipped.
pub fn read_rows(path: &Path) -> Result<Vec<[f64; 3]>, DiligentError> {
    let text = std::fs::read_to_string(path).map_err(io("read", path))?;
    parse_rows(&text, path)
}

/// Parses the text of [`read_rows`]; `path` names the file in errors. Every value must be a
/// finite number, three to a line.
pub fn parse_rows(text: &str, path: &Path) -> Result<Vec<[f64; 3]>, DiligentError> {
    let mut rows = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad_line = || {
            invalid(
                path,
                &format!("line {} is not three finite numbers: {line:?}", n + 1),
            )
        };
        let mut row = [0.0; 3];
        let mut tokens = line.split_whitespace();
        for value in &mut row {
            *value = tokens
                .next()
                .and_then(|token| token.parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(bad_line)?;
        }
        if tokens.next().is_some() {
            return Err(bad_line());
        }
        rows.push(row);
    }
    Ok(rows)
}

fn write_text(path: &Path, text: &str) -> Result<(), DiligentError> {
    std::fs::write(path, text).map_err(io("write", path))
}

fn invalid(path: &Path, message: &str) -> DiligentError {
    DiligentError::Invalid {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("diligent-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn rows_are_three_finite_numbers_and_errors_name_the_line_and_value() {
        let path = Path::new("light_directions.txt");
        assert_eq!(
            parse_rows("0 0 1\n\n 0.5 -0.5 0.7 \n", path).unwrap(),
            vec![[0.0, 0.0, 1.0], [0.5, -0.5, 0.7]]
        );
        for (text, line) in [
            ("0 0 1\n0 nan 1\n", "line 2"),
            ("inf 0 1\n", "line 1"),
            ("0 0\n", "line 1"),
            ("0 0 1 4\n", "line 1"),
            // A stray word used to be dropped, leaving three numbers.
            ("0 x 0 1\n", "line 1"),
        ] {
            let error = parse_rows(text, path).unwrap_err().to_string();
            assert!(
                error.contains("light_directions.txt") && error.contains(line),
                "{text:?}: {error}"
            );
        }
    }

    #[test]
    fn zero_directions_non_positive_intensities_and_foreign_names_are_refused() {
        let dir = scratch("values");
        let directions = dir.join("light_directions.txt");
        std::fs::write(&directions, "0 0 1\n0 0 0\n").unwrap();
        let error = read_light_directions(&directions).unwrap_err().to_string();
        assert!(error.contains("light 2 has direction 0 0 0"), "{error}");
        let intensities = dir.join("light_intensities.txt");
        std::fs::write(&intensities, "1 1 1\n1 0 1\n").unwrap();
        let error = read_light_intensities(&intensities)
            .unwrap_err()
            .to_string();
        assert!(error.contains("light 2 has intensity 0"), "{error}");
        for name in ["../001.png", "/etc/passwd", "sub/001.png", ".."] {
            std::fs::write(dir.join("filenames.txt"), format!("001.png\n{name}\n")).unwrap();
            let error = read_image_names(&dir).unwrap_err().to_string();
            assert!(
                error.contains("filenames.txt") && error.contains("line 2"),
                "{name}: {error}"
            );
        }
        std::fs::write(dir.join("filenames.txt"), "001.png\n 002.png \n\n").unwrap();
        assert_eq!(read_image_names(&dir).unwrap(), ["001.png", "002.png"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn one_view_object(name: &str) -> (PathBuf, DiligentView) {
        let root = scratch(name);
        let (width, height) = (3, 2);
        let view = DiligentView {
            width,
            height,
            images: vec![vec![100; 6], vec![200; 6]],
            light_directions: vec![Vector3::new(0.0, 0.0, -1.0), Vector3::new(0.6, 0.0, -0.8)],
            light_intensities: vec![[1.0; 3], [2.0; 3]],
            mask: vec![true; 6],
            normals: Some(vec![[0.0, 0.0, -1.0]; 6]),
            rotation: Matrix3::identity(),
            translation: Vector3::new(0.0, 0.0, 500.0),
        };
        write_view(&root, 0, &view).unwrap();
        let calibration = [
            MatArray::from_matrix("KK", &nalgebra::DMatrix::identity(3, 3)),
            MatArray::from_matrix("Rc_1", &nalgebra::DMatrix::identity(3, 3)),
            MatArray::from_matrix(
                "Tc_1",
                &nalgebra::DMatrix::from_column_slice(3, 1, &[0.0, 0.0, 500.0]),
            ),
        ];
        write_mat_file(&root.join("Calib_Results.mat"), &calibration).unwrap();
        (root, view)
    }

    #[test]
    fn a_view_reads_back_and_inconsistent_views_are_refused() {
        let (root, written) = one_view_object("consistency");
        let dataset = DiligentDataset::open(&root).unwrap();
        let read = dataset.view(0).unwrap();
        assert_eq!(read.images, written.images);
        assert_eq!(read.light_directions.len(), 2);
        assert!(
            dataset
                .view(1)
                .unwrap_err()
                .to_string()
                .contains("no view 2 (Calib_Results.mat has 1)")
        );
        let view = root.join("view_01");
        std::fs::write(view.join("light_intensities.txt"), "1 1 1\n").unwrap();
        let error = dataset.view(0).unwrap_err().to_string();
        assert!(
            error.contains("2 images, 2 light directions, 1 light intensities"),
            "{error}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn calibration_matrices_must_be_finite_and_rotations() {
        let (root, _) = one_view_object("matrices");
        let path = root.join("Calib_Results.mat");
        let with = |name: &str, values: &[f64]| {
            let mut arrays = crate::matlab::read_mat_file(&path).unwrap();
            let array = arrays.iter_mut().find(|a| a.name == name).unwrap();
            array.data = values.to_vec();
            write_mat_file(&path, &arrays).unwrap();
        };
        with("Tc_1", &[0.0, f64::NAN, 500.0]);
        let error = DiligentDataset::open(&root).unwrap_err().to_string();
        assert!(error.contains("Tc_1 holds NaN"), "{error}");
        with("Tc_1", &[0.0, 0.0, 500.0]);
        with("Rc_1", &[2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let error = DiligentDataset::open(&root).unwrap_err().to_string();
        assert!(error.contains("Rc_1 is not a rotation"), "{error}");
        with("Rc_1", &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        with("KK", &[0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let error = DiligentDataset::open(&root).unwrap_err().to_string();
        assert!(error.contains("KK has focal lengths 0"), "{error}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
