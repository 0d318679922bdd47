//! `rig export DIR --layout diligent-mv --out OUT`: a complete scan in the DiLiGenT-MV layout,
//! so the published benchmark's tools (and anyone else's reconstruction) can read it.
//!
//! Images are dark-subtracted (DiLiGenT images carry no offset); light directions and
//! intensities come from the scan's calibration, view poses from its turntable axis and the
//! view angles. Masks and normals come from the ground truth of simulated scans; for real scans
//! the mask is the pixels that some light brightens by more than a few percent of the brightest
//! response, and no `Normal_gt` is written.

use crate::store::{FrameKind, ScanFolder, inspect};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use formats::diligent::{DiligentView, write_object, write_view};
use formats::mesh::TriangleMesh;
use std::path::{Path, PathBuf};

/// A pixel belongs to the object when some light raises it above this share of the brightest
/// dark-subtracted value of the view (real scans without ground-truth masks).
const MASK_THRESHOLD: f64 = 0.04;

/// Export layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExportLayout {
    /// view_NN/NNN.png, light_directions.txt, light_intensities.txt, mask.png, Calib_Results.mat.
    DiligentMv,
}

/// Arguments of `rig export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The scan folder (must be complete: see `rig verify`).
    pub dir: PathBuf,
    /// Target layout.
    #[arg(long, value_enum, default_value_t = ExportLayout::DiligentMv)]
    pub layout: ExportLayout,
    /// Folder to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the export.
pub fn run(args: ExportArgs) -> Result<()> {
    let ExportLayout::DiligentMv = args.layout;
    let views = export_diligent_mv(&args.dir, &args.out)?;
    println!(
        "exported {} views of {} to {} (DiLiGenT-MV layout)",
        views,
        args.dir.display(),
        args.out.display()
    );
    Ok(())
}

/// Writes `dir` as a DiLiGenT-MV object folder at `out`; returns the number of views.
pub fn export_diligent_mv(dir: &Path, out: &Path) -> Result<usize> {
    let problems = inspect(dir)?.problems;
    if !problems.is_empty() {
        bail!(
            "{} is not a complete scan ({} problems, first: {}); see rig verify",
            dir.display(),
            problems.len(),
            problems[0]
        );
    }
    let folder = ScanFolder::open(dir)?;
    let manifest = folder.manifest().clone();
    let calibration_path = dir.join(reconstruction::scan::CALIBRATION);
    let calibration = calibration::file::CalibrationFile::load(&calibration_path)?;
    let lights = calibration.require_lights(&calibration_path)?;
    let turntable = calibration.require_turntable(&calibration_path)?;
    let light_of = |led: u16| {
        lights
            .lights
            .get(led as usize)
            .with_context(|| format!("calibration.toml of {} has no light {led}", dir.display()))
    };
    let light_directions = manifest
        .lights
        .iter()
        .map(|&l| light_of(l).map(|c| c.direction))
        .collect::<Result<Vec<_>>>()?;
    let light_intensities = manifest
        .lights
        .iter()
        .map(|&l| light_of(l).map(|c| [c.intensity; 3]))
        .collect::<Result<Vec<_>>>()?;
    let (w, h) = (manifest.width as usize, manifest.height as usize);
    let mut poses = Vec::new();
    for (view, angle_deg) in manifest.view_angles_deg.iter().enumerate() {
        let dark = match manifest.dark_frames {
            true => folder.read_frame(view, FrameKind::Dark)?,
            false => vec![0; w * h],
        };
        let images: Vec<Vec<u16>> = manifest
            .lights
            .iter()
            .map(|&led| {
                let frame = folder.read_frame(view, FrameKind::Light(led))?;
                Ok(frame
                    .iter()
                    .zip(&dark)
                    .map(|(&f, &d)| f.saturating_sub(d))
                    .collect())
            })
            .collect::<Result<_>>()?;
        let gt = dir.join("gt").join(format!("v{view:03}"));
        let mask = match gt.join("mask.png").exists() {
            true => formats::png16::read_mono16(&gt.join("mask.png"))?
                .2
                .iter()
                .map(|&m| m > 0)
                .collect(),
            false => threshold_mask(&images),
        };
        let normals = match gt.join("normal.npy").exists() {
            true => {
                let (shape, data) = formats::npy::read_f32(&gt.join("normal.npy"))?;
                if shape != [h, w, 3] {
                    bail!(
                        "{} has shape {shape:?}, frames are {h}×{w}",
                        gt.join("normal.npy").display()
                    );
                }
                Some(data.chunks_exact(3).map(|n| [n[0], n[1], n[2]]).collect())
            }
            false => None,
        };
        let pose = turntable.camera_from_world(angle_deg.to_radians());
        let rotation = *pose.rotation.to_rotation_matrix().matrix();
        let translation = pose.translation.vector;
        poses.push((rotation, translation));
        let data = DiligentView {
            width: manifest.width,
            height: manifest.height,
            images,
            light_directions: light_directions.clone(),
            light_intensities: light_intensities.clone(),
            mask,
            normals,
            rotation,
            translation,
        };
        write_view(out, view, &data)?;
    }
    let mesh_path = dir.join("gt").join("mesh.ply");
    let mesh = match mesh_path.exists() {
        true => Some(TriangleMesh::load(&mesh_path)?),
        false => None,
    };
    write_object(
        out,
        &calibration.camera.model.intrinsics.matrix(),
        &poses,
        mesh.as_ref(),
    )?;
    Ok(poses.len())
}

fn threshold_mask(images: &[Vec<u16>]) -> Vec<bool> {
    let len = images.first().map_or(0, Vec::len);
    let brightest: Vec<u16> = (0..len)
        .map(|i| images.iter().map(|im| im[i]).max().unwrap_or(0))
        .collect();
    let ceiling = brightest.iter().copied().max().unwrap_or(0) as f64;
    brightest
        .iter()
        .map(|&b| b as f64 > MASK_THRESHOLD * ceiling)
        .collect()
}
