//! The calibrated silhouettes of a dataset folder: per view the camera, its pose and the object
//! mask — what visual-hull carving and ray-based evaluation need, and nothing more (no photometric
//! images are decoded when the folder has its masks on disk).
//!
//! Two layouts are read:
//! - a scan-store folder (`scan.toml`, `calibration.toml` with the turntable section): poses from
//!   the turntable calibration at each view's angle, world = turntable frame; masks from
//!   `gt/vNNN/mask.png` when present (simulated and imported scans), else computed from the
//!   view's frames as every other stage computes them ([`PsStack::from_scan_view`]);
//! - a DiLiGenT-MV object folder (`Calib_Results.mat`, `view_01/mask.png` …): the dataset's own
//!   poses and world frame (that of its `mesh_Gt.ply`).

use crate::priors::mvs::MvsView;
use crate::priors::preprocess::PsStack;
use crate::scan::{MANIFEST, ScanLayout};
use anyhow::{Context, Result, bail};
use calibration::camera::CameraModel;
use formats::diligent::DiligentDataset;
use nalgebra::{Isometry3, Matrix3, Point2, Point3, Rotation3, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};

/// One calibrated view's silhouette.
#[derive(Debug, Clone)]
pub struct MaskedView {
    /// The camera (intrinsics and distortion at the mask's size).
    pub camera: CameraModel,
    /// `x_cam = camera_from_world · x_world`.
    pub camera_from_world: Isometry3<f64>,
    /// Object pixels, row-major.
    pub mask: Vec<bool>,
}

impl MaskedView {
    /// A view from its parts, checking that the mask fits the camera.
    pub fn new(
        camera: CameraModel,
        camera_from_world: Isometry3<f64>,
        mask: Vec<bool>,
    ) -> Result<Self> {
        let n = camera.width as usize * camera.height as usize;
        if mask.len() != n {
            bail!(
                "the camera is {}×{} ({n} pixels) but the mask has {} pixels",
                camera.width,
                camera.height,
                mask.len()
            );
        }
        Ok(Self {
            camera,
            camera_from_world,
            mask,
        })
    }

    /// The camera centre in the world frame, mm.
    pub fn centre_in_world(&self) -> Point3<f64> {
        self.camera_from_world.inverse() * Point3::origin()
    }

    /// The ray through a pixel: the camera centre and a unit direction, world frame.
    pub fn ray_in_world(&self, pixel: &Point2<f64>) -> (Point3<f64>, Vector3<f64>) {
        let world_from_camera = self.camera_from_world.inverse();
        let direction = world_from_camera.rotation * self.camera.ray(pixel).into_inner();
        (world_from_camera * Point3::origin(), direction)
    }
}

impl From<&MvsView> for MaskedView {
    fn from(view: &MvsView) -> Self {
        Self {
            camera: view.camera,
            camera_from_world: view.camera_from_world,
            mask: view.mask.clone(),
        }
    }
}

/// Which dataset layout a folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetLayout {
    /// A scan-store folder.
    ScanStore,
    /// A DiLiGenT-MV object folder.
    DiligentMv,
}

/// The layout of `dir`, or an error saying what was expected.
pub fn dataset_layout(dir: &Path) -> Result<DatasetLayout> {
    if dir.join(MANIFEST).exists() {
        Ok(DatasetLayout::ScanStore)
    } else if dir.join("Calib_Results.mat").exists() {
        Ok(DatasetLayout::DiligentMv)
    } else {
        bail!(
            "{} is neither a scan-store folder (no {MANIFEST}) nor a DiLiGenT-MV object folder \
             (no Calib_Results.mat)",
            dir.display()
        )
    }
}

/// The ground-truth mesh a dataset folder ships, if any: `gt/mesh.ply` of a scan (turntable
/// frame), `mesh_Gt.ply` of a DiLiGenT-MV object (dataset frame).
pub fn ground_truth_mesh_path(dir: &Path) -> Result<Option<PathBuf>> {
    let path = match dataset_layout(dir)? {
        DatasetLayout::ScanStore => dir.join("gt").join("mesh.ply"),
        DatasetLayout::DiligentMv => dir.join("mesh_Gt.ply"),
    };
    Ok(path.exists().then_some(path))
}

/// Every view of a scan-store or DiLiGenT-MV folder (see the module documentation).
pub fn load_masked_views(dir: &Path) -> Result<Vec<MaskedView>> {
    match dataset_layout(dir)? {
        DatasetLayout::ScanStore => load_scan_store(dir),
        DatasetLayout::DiligentMv => load_diligent_mv(dir),
    }
}

fn load_scan_store(dir: &Path) -> Result<Vec<MaskedView>> {
    let manifest = ScanLayout::read(dir)?;
    let (camera, turntable) =
        crate::scan::scan_camera_and_turntable(dir, manifest.width, manifest.height)?;
    manifest
        .view_angles_deg
        .iter()
        .enumerate()
        .map(|(view, angle_deg)| {
            let mask_path = dir.join("gt").join(format!("v{view:03}")).join("mask.png");
            let mask = if mask_path.exists() {
                let (w, h, samples) = formats::png16::read_mono16(&mask_path)?;
                if (w, h) != (camera.width, camera.height) {
                    bail!(
                        "{} is {w}×{h}, the scan's images are {}×{}",
                        mask_path.display(),
                        camera.width,
                        camera.height
                    );
                }
                samples.into_iter().map(|s| s > 0).collect()
            } else {
                PsStack::from_scan_view(dir, view)
                    .with_context(|| format!("computing the mask of view {view}"))?
                    .mask
            };
            MaskedView::new(
                camera,
                turntable.camera_from_world(angle_deg.to_radians()),
                mask,
            )
        })
        .collect()
}

fn load_diligent_mv(dir: &Path) -> Result<Vec<MaskedView>> {
    let dataset = DiligentDataset::open(dir)?;
    let k = dataset.intrinsics;
    (0..dataset.views())
        .map(|view| {
            let mask_path = dir.join(format!("view_{:02}", view + 1)).join("mask.png");
            let mask_image = image::open(&mask_path)
                .with_context(|| format!("cannot read the mask {}", mask_path.display()))?
                .to_luma8();
            let (width, height) = mask_image.dimensions();
            let mut camera = CameraModel::pinhole(width, height, 1.0);
            camera.intrinsics.fx = k[(0, 0)];
            camera.intrinsics.fy = k[(1, 1)];
            camera.intrinsics.cx = k[(0, 2)];
            camera.intrinsics.cy = k[(1, 2)];
            camera.intrinsics.skew = k[(0, 1)];
            let (rotation, translation) = dataset.poses[view];
            MaskedView::new(
                camera,
                isometry(&rotation, &translation),
                mask_image.pixels().map(|p| p.0[0] > 0).collect(),
            )
        })
        .collect()
}

fn isometry(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        (*translation).into(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*rotation)),
    )
}
