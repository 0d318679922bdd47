//! A DiLiGenT-MV object folder as a scan-store folder (`rig import`, and `rig reconstruct` on
//! a DiLiGenT-MV folder), so recorded benchmark data runs through everything a scan does.
//!
//! DiLiGenT-MV gives one camera pose per view in its own world frame. The scan store's world is
//! the turntable frame, so the turntable is recovered from the poses: every view is view 0
//! turned about one axis, `x_i = M_i·x_0 + b_i` with `M_i = R_i·R_0ᵀ`. The axis direction is the
//! (sign-aligned) mean of the rotation axes of the `M_i`, a point on it solves
//! `(I − M_i)·c = b_i` in least squares (taken nearest the dataset's world origin), and each
//! view's angle is the rotation angle of `M_i` about that axis. The mesh is moved into the
//! turntable frame; the fit's residual is reported and recorded in the calibration.

use crate::store::{FrameKind, ScanManifest, ScanWriter, rfc3339};
use anyhow::{Context, Result, bail};
use calibration::CameraModel;
use calibration::file::{
    CalibratedLight, CalibrationFile, CameraCalibration, FORMAT_VERSION, LightCalibration,
    LightKind, TurntableAxis,
};
use formats::diligent::{DiligentDataset, DiligentView};
use formats::mesh::TriangleMesh;
use formats::png16::write_mask_png;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use rig::sequencer::{ExposurePlan, ScanPlan};
use std::path::Path;
use std::time::{Duration, SystemTime};

/// How well the turntable model reproduces the dataset's poses.
#[derive(Debug, Clone, Copy)]
pub struct AxisFit {
    /// Views imported.
    pub views: usize,
    /// RMS rotation residual, degrees.
    pub rms_deg: f64,
    /// RMS translation residual (at the camera), mm.
    pub rms_mm: f64,
}

/// The turntable that turns view 0 into every other view, and each view's angle.
fn fit_turntable(
    poses: &[(Matrix3<f64>, Vector3<f64>)],
) -> Result<(TurntableAxis, Vec<f64>, AxisFit)> {
    let (r0, t0) = poses[0];
    let motions: Vec<(Rotation3<f64>, Vector3<f64>)> = poses
        .iter()
        .map(|(r, t)| {
            let m = Rotation3::from_matrix_unchecked(r * r0.transpose());
            (m, t - m * t0)
        })
        .collect();
    // Axis: sum of rotation axes, each weighted by its angle's sine and pointing "up" in the
    // image (−y in OpenCV's camera frame) so they add up rather than cancel.
    let mut axis_sum = Vector3::zeros();
    for (m, _) in &motions[1..] {
        if let Some((axis, angle)) = m.axis_angle() {
            let axis = if axis.y > 0.0 {
                -axis.into_inner()
            } else {
                axis.into_inner()
            };
            axis_sum += axis * angle.sin().abs().max(1e-3);
        }
    }
    if axis_sum.norm() < 1e-9 {
        bail!(
            "the views do not turn: all camera poses are the same, so no turntable axis can be fitted"
        );
    }
    let axis = axis_sum.normalize();
    // A point on the axis: (I − M_i)·c = b_i, least squares; the system is singular along the
    // axis, so take the solution nearest the dataset's world origin (its object centre).
    let rows = 3 * motions.len();
    let mut a = DMatrix::zeros(rows, 3);
    let mut b = DVector::zeros(rows);
    for (i, (m, bi)) in motions.iter().enumerate() {
        let lhs = Matrix3::identity() - m.matrix();
        a.view_mut((3 * i, 0), (3, 3)).copy_from(&lhs);
        b.rows_mut(3 * i, 3).copy_from(bi);
    }
    let solution = a
        .svd(true, true)
        .solve(&b, 1e-9)
        .map_err(|e| anyhow::anyhow!("axis fit failed: {e}"))?;
    let least_squares = Vector3::new(solution[0], solution[1], solution[2]);
    let centre = least_squares + axis * axis.dot(&(t0 - least_squares));
    // World +X at angle 0: the camera's x axis made orthogonal to the turntable axis.
    let zero_direction = (Vector3::x() - axis * axis.x).normalize();
    let turntable = TurntableAxis {
        axis,
        origin: Point3::from(centre),
        zero_direction,
        angle_offset_rad: 0.0,
        rms_deg: None,
    };
    let angles: Vec<f64> = motions
        .iter()
        .map(|(m, _)| {
            let q = UnitQuaternion::from_rotation_matrix(m);
            let (sin_half, cos_half) = (q.imag().dot(&axis), q.scalar());
            // One revolution, counted from view 0 in the axis's positive sense.
            (2.0 * sin_half.atan2(cos_half)).rem_euclid(std::f64::consts::TAU)
        })
        .collect();
    // Residuals of the model against the dataset, through the mesh-free definition of a pose:
    // camera_from_world(θ_i) · world_from_dataset must equal (R_i, T_i).
    let world_from_dataset = turntable.camera_from_lab().inverse() * isometry(&r0, &t0);
    let (mut sum_deg, mut sum_mm) = (0.0, 0.0);
    for ((r, t), angle) in poses.iter().zip(&angles) {
        let model = turntable.camera_from_world(*angle) * world_from_dataset;
        let rotation_error = (model.rotation.to_rotation_matrix().matrix().transpose() * r).trace();
        let angle_error = ((rotation_error - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        sum_deg += angle_error * angle_error;
        sum_mm += (model.translation.vector - t).norm_squared();
    }
    let n = poses.len() as f64;
    let fit = AxisFit {
        views: poses.len(),
        rms_deg: (sum_deg / n).sqrt(),
        rms_mm: (sum_mm / n).sqrt(),
    };
    Ok((
        TurntableAxis {
            rms_deg: Some(fit.rms_deg),
            ..turntable
        },
        angles,
        fit,
    ))
}

/// File under an imported scan's `gt/` holding the rigid map from the dataset's own frame into
/// the scan's world (turntable) frame, so a reconstruction can be handed back in the frame the
/// dataset's users (and its `mesh_Gt.ply`) work in.
pub const DATASET_FRAME: &str = "world_from_dataset.json";

fn write_dataset_frame(gt: &Path, world_from_dataset: &Isometry3<f64>) -> Result<()> {
    let rotation = world_from_dataset.rotation.to_rotation_matrix();
    let m = rotation.matrix();
    let rows: Vec<[f64; 3]> = (0..3).map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]).collect();
    let t = world_from_dataset.translation.vector;
    let json = serde_json::json!({
        "rotation": rows,
        "translation_mm": [t.x, t.y, t.z],
    });
    let path = gt.join(DATASET_FRAME);
    std::fs::write(&path, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The map from a DiLiGenT-MV dataset's frame into the world frame of the scan imported from
/// it (written by [`import_diligent_mv`]); `None` for a scan that was not imported.
pub fn read_dataset_frame(scan_dir: &Path) -> Result<Option<Isometry3<f64>>> {
    let path = scan_dir.join("gt").join(DATASET_FRAME);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    #[derive(serde::Deserialize)]
    struct Frame {
        rotation: [[f64; 3]; 3],
        translation_mm: [f64; 3],
    }
    let frame: Frame =
        serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))?;
    let r = Matrix3::from_fn(|i, j| frame.rotation[i][j]);
    let t = Vector3::from(frame.translation_mm);
    Ok(Some(Isometry3::from_parts(
        t.into(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )))
}

fn isometry(r: &Matrix3<f64>, t: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        (*t).into(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)),
    )
}

/// Imports `src` (DiLiGenT-MV) as the scan folder `out`.
pub fn import_diligent_mv(src: &Path, out: &Path) -> Result<AxisFit> {
    let dataset = DiligentDataset::open(src)?;
    let (turntable, angles, fit) = fit_turntable(&dataset.poses)?;
    let first = dataset.view(0)?;
    let lights = first.images.len();
    if lights == 0 || lights > firmware_protocol::MAX_LEDS {
        bail!(
            "{}: view_01 has {lights} images; a scan holds 1–{} lights",
            src.display(),
            firmware_protocol::MAX_LEDS
        );
    }
    let now = SystemTime::now();
    let calibration = dataset_calibration(src, &dataset, &first, turntable, now);
    let manifest = dataset_manifest(src, angles, lights, (first.width, first.height), now);
    let mut writer = ScanWriter::create(out, manifest, &calibration)?;
    let gt = out.join("gt");
    for view in 0..dataset.views() {
        let data = if view == 0 {
            first.clone()
        } else {
            dataset.view(view)?
        };
        if data.images.len() != lights {
            bail!(
                "{}: view {} has {} images, view 1 has {lights}",
                src.display(),
                view + 1,
                data.images.len()
            );
        }
        import_view(&mut writer, &gt, view, &data, now)?;
    }
    let (r0, t0) = dataset.poses[0];
    let world_from_dataset = turntable.camera_from_lab().inverse() * isometry(&r0, &t0);
    write_dataset_frame(&gt, &world_from_dataset)?;
    let mesh_path = src.join("mesh_Gt.ply");
    if mesh_path.exists() {
        let mesh = TriangleMesh::load(&mesh_path)?;
        let moved = TriangleMesh {
            positions: mesh
                .positions
                .iter()
                .map(|p| world_from_dataset * p)
                .collect(),
            triangles: mesh.triangles,
        };
        moved.write_ply(&gt.join("mesh.ply"))?;
    }
    writer.finish()?;
    Ok(fit)
}

/// The calibration of an imported dataset: its pinhole intrinsics, the fitted turntable and
/// its distant lights with their (RGB) intensities.
fn dataset_calibration(
    src: &Path,
    dataset: &DiligentDataset,
    first: &DiligentView,
    turntable: TurntableAxis,
    now: SystemTime,
) -> CalibrationFile {
    let k = dataset.intrinsics;
    let mut camera = CameraModel::pinhole(first.width, first.height, 1.0);
    camera.intrinsics.fx = k[(0, 0)];
    camera.intrinsics.fy = k[(1, 1)];
    camera.intrinsics.cx = k[(0, 2)];
    camera.intrinsics.cy = k[(1, 2)];
    camera.intrinsics.skew = k[(0, 1)];
    CalibrationFile {
        format_version: FORMAT_VERSION,
        software: format!("mvps-rig {}", env!("CARGO_PKG_VERSION")),
        created: rfc3339(now),
        source: format!("imported from DiLiGenT-MV {}", src.display()),
        units: "mm".into(),
        camera: CameraCalibration {
            model: camera,
            rms_px: None,
            focus: None,
        },
        turntable: Some(turntable),
        lights: Some(LightCalibration {
            kind: LightKind::Distant,
            profile_exponent: None,
            direction_error_deg: None,
            lights: first
                .light_directions
                .iter()
                .zip(&first.light_intensities)
                .map(|(d, i)| CalibratedLight {
                    direction: *d,
                    position_mm: None,
                    axis: None,
                    intensity: (i[0] + i[1] + i[2]) / 3.0,
                    intensity_rgb: Some(*i),
                })
                .collect(),
        }),
        radiometry: None,
        history: Vec::new(),
    }
}

/// The scan.toml of an imported dataset: its views at the fitted angles, all its lights, no
/// capture plan (nothing is to be captured).
fn dataset_manifest(
    src: &Path,
    angles: Vec<f64>,
    lights: usize,
    frame_size: (u32, u32),
    now: SystemTime,
) -> ScanManifest {
    let plan = ScanPlan {
        views: angles,
        lights: (0..lights as u16).collect(),
        level: 0,
        exposure: ExposurePlan::Fixed(0),
        dark_frames: false,
        settle: Duration::ZERO,
        discard_frames: 0,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let object = src
        .file_name()
        .map_or("imported".into(), |n| n.to_string_lossy().into_owned());
    let mut manifest = ScanManifest::for_plan(&object, &plan, frame_size, now);
    manifest.profile = "imported".into();
    manifest.rig = "DiLiGenT-MV".into();
    manifest.plan = None;
    manifest
}

/// One view's frames committed into the scan, its mask and (where given) normals under `gt`.
fn import_view(
    writer: &mut ScanWriter,
    gt: &Path,
    view: usize,
    data: &DiligentView,
    now: SystemTime,
) -> Result<()> {
    for (led, image) in data.images.iter().enumerate() {
        writer.commit_frame(
            view,
            FrameKind::Light(led as u16),
            data.width,
            data.height,
            image,
            now,
        )?;
    }
    let view_gt = gt.join(format!("v{view:03}"));
    std::fs::create_dir_all(&view_gt)
        .with_context(|| format!("cannot create {}", view_gt.display()))?;
    write_mask_png(
        &view_gt.join("mask.png"),
        data.width,
        data.height,
        &data.mask,
    )?;
    if let Some(normals) = &data.normals {
        let flat: Vec<f32> = normals.iter().flatten().copied().collect();
        formats::npy::write_f32(
            &view_gt.join("normal.npy"),
            &[data.height as usize, data.width as usize, 3],
            &flat,
        )?;
    }
    Ok(())
}
