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
    /// Reads `Calib_Results.mat` and counts the view folders.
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
            Ok(m)
        };
        let k = matrix("KK", 3, 3)?;
        let intrinsics = Matrix3::from_iterator(k.iter().cloned());
        let mut poses = Vec::new();
        for view in 1.. {
            if find(&arrays, &format!("Rc_{view}")).is_none() {
                break;
            }
            let r = matrix(&format!("Rc_{view}"), 3, 3)?;
            let t = matrix(&format!("Tc_{view}"), 3, 1)?;
            poses.push((
                Matrix3::from_iterator(r.iter().cloned()),
                Vector3::from_iterator(t.iter().cloned()),
            ));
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

    /// Image file names of a view, in light order.
    pub fn image_names(&self, view: usize) -> Result<Vec<String>, DiligentError> {
        let path = view_dir(&self.root, view).join("filenames.txt");
        let text = std::fs::read_to_string(&path).map_err(io("read", &path))?;
        Ok(text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(String::from)
            .collect())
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

    /// Everything of one view.
    pub fn view(&self, view: usize) -> Result<DiligentView, DiligentError> {
        let dir = view_dir(&self.root, view);
        let lights = self.image_names(view)?.len();
        let mut images = Vec::with_capacity(lights);
        let (mut width, mut height) = (0, 0);
        for light in 0..lights {
            let (w, h, samples) = self.image(view, light)?;
            (width, height) = (w, h);
            images.push(samples);
        }
        let light_directions = read_light_directions(&dir.join("light_directions.txt"))?;
        let light_intensities = read_rows(&dir.join("light_intensities.txt"))?;
        let mask_path = dir.join("mask.png");
        let mask_image = image::open(&mask_path).map_err(|source| DiligentError::Image {
            path: mask_path.clone(),
            source,
        })?;
        let mask: Vec<bool> = mask_image.to_luma8().pixels().map(|p| p.0[0] > 0).collect();
        let normal_path = dir.join("Normal_gt.mat");
        let normals = if normal_path.exists() {
            Some(read_normals(&normal_path, width, height)?)
        } else {
            None
        };
        let (rotation, translation) = self.poses[view];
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

/// Reads `Normal_gt` (H×W×3, DiLiGenT frame) as camera-frame normals, row-major.
pub fn read_normals(path: &Path, width: u32, height: u32) -> Result<Vec<[f32; 3]>, DiligentError> {
    let arrays = read_mat_file(path).map_err(|source| DiligentError::Mat {
        path: path.to_path_buf(),
        source,
    })?;
    let normal =
        find(&arrays, "Normal_gt").ok_or_else(|| invalid(path, "no variable Normal_gt"))?;
    let (hu, wu) = (height as usize, width as usize);
    if normal.dims != [hu, wu, 3] {
        return Err(invalid(
            path,
            &format!("Normal_gt is {:?}, the images {hu}×{wu}", normal.dims),
        ));
    }
    Ok((0..hu * wu)
        .map(|i| {
            let (row, col) = (i / wu, i % wu);
            let n = flip_yz(&Vector3::from_fn(|k, _| {
                normal.data[row + hu * (col + wu * k)]
            }));
            [n.x as f32, n.y as f32, n.z as f32]
        })
        .collect())
}

/// Reads `light_directions.txt` (DiLiGenT frame: y up, z toward the camera) as directions in
/// the OpenCV camera frame, as written (not normalised).
pub fn read_light_directions(path: &Path) -> Result<Vec<Vector3<f64>>, DiligentError> {
    Ok(read_rows(path)?
        .into_iter()
        .map(|r| flip_yz(&Vector3::new(r[0], r[1], r[2])))
        .collect())
}

/// Reads a text file of three numbers per line (`light_directions.txt`, `light_intensities.txt`).
pub fn read_rows(path: &Path) -> Result<Vec<[f64; 3]>, DiligentError> {
    let text = std::fs::read_to_string(path).map_err(io("read", path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, line)| {
            let values: Vec<f64> = line
                .split_whitespace()
                .filter_map(|v| v.parse().ok())
                .collect();
            match values.as_slice() {
                [a, b, c] => Ok([*a, *b, *c]),
                _ => Err(invalid(
                    path,
                    &format!("line {} is not three numbers: {line:?}", n + 1),
                )),
            }
        })
        .collect()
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
