//! `rig sim render`: renders a synthetic scan with exact ground truth and writes it in the scan
//! store's layout (what `rig scan` produces) or DiLiGenT-MV's (what the published benchmark and
//! its tools read).

use crate::store::{FrameKind, ScanManifest, ScanState, ScanWriter, rfc3339};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use formats::diligent::{DiligentView, write_object, write_view};
use formats::png16::{encode_png16, write_mask_png};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use sim::lights::LightModel;
use sim::material::Material;
use sim::render::{GroundTruth, ShadeOptions};
use sim::sensor::SensorModel;
use sim::synthetic::{ObjectSource, SyntheticScan, SyntheticScanConfig};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime};

/// Dataset layouts `rig sim render` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Layout {
    /// The scan store: views/vNNN/lNNN.png, journal, scan.toml, calibration.toml, gt/.
    ScanStore,
    /// DiLiGenT-MV: view_NN/NNN.png, Calib_Results.mat, mesh_Gt.ply, Normal_gt.mat.
    DiligentMv,
}

/// Light models `rig sim render` offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LightKindArg {
    /// Point sources with 1/r² falloff and a cosine emission profile (what LEDs are).
    Near,
    /// Directions only (the photometric-stereo idealisation).
    Distant,
}

/// Arguments of `rig sim render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// The object: an OBJ or PLY file (normalised into the working volume), or `demo` for the
    /// built-in procedural object.
    #[arg(long, default_value = "demo")]
    pub mesh: String,
    /// Surface material: diffuse, textured, glossy, anisotropic, brushed-metal (no diffuse part)
    /// or mixed.
    #[arg(long, default_value = "diffuse", value_parser = parse_material)]
    pub material: String,
    /// Turntable views, evenly spaced over one revolution.
    #[arg(long, default_value_t = 20)]
    pub views: usize,
    /// LEDs (lit one at a time per view).
    #[arg(long, default_value_t = 96)]
    pub lights: usize,
    /// Image width, pixels.
    #[arg(long, default_value_t = 612)]
    pub width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 512)]
    pub height: u32,
    /// Folder to write (must not exist for the scan-store layout).
    #[arg(long)]
    pub out: PathBuf,
    /// Dataset layout.
    #[arg(long, value_enum, default_value_t = Layout::ScanStore)]
    pub layout: Layout,
    /// Light model.
    #[arg(long, value_enum, default_value_t = LightKindArg::Near)]
    pub light_model: LightKindArg,
    /// Hemisphere samples per pixel for one bounce of inter-reflection (0: direct light only).
    #[arg(long, default_value_t = 0)]
    pub interreflection: u32,
    /// Render without cast shadows.
    #[arg(long)]
    pub no_shadows: bool,
    /// Render without sensor noise (exact expected values).
    #[arg(long)]
    pub noiseless: bool,
    /// Exposure, microseconds.
    #[arg(long, default_value_t = 10_000)]
    pub exposure_us: u32,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn parse_material(name: &str) -> Result<String, String> {
    match Material::preset(name) {
        Some(_) => Ok(name.to_string()),
        None => Err(format!(
            "unknown material {name:?}; choose one of {}",
            Material::PRESETS.join(", ")
        )),
    }
}

impl RenderArgs {
    fn config(&self) -> Result<SyntheticScanConfig> {
        if self.views == 0 || self.lights == 0 || self.width < 8 || self.height < 8 {
            bail!("--views and --lights must be at least 1, --width and --height at least 8");
        }
        if self.lights > firmware_protocol::MAX_LEDS {
            bail!(
                "--lights {} is more than a controller drives ({})",
                self.lights,
                firmware_protocol::MAX_LEDS
            );
        }
        let object = if self.mesh == "demo" {
            ObjectSource::Demo
        } else {
            let path = PathBuf::from(&self.mesh);
            if !path.exists() {
                bail!("mesh file {} does not exist", path.display());
            }
            ObjectSource::Mesh(path)
        };
        Ok(SyntheticScanConfig {
            object,
            material: Material::preset(&self.material).context("material validated by clap")?,
            views: self.views,
            lights: self.lights,
            width: self.width,
            height: self.height,
            light_model: match self.light_model {
                LightKindArg::Near => LightModel::Near {
                    profile_exponent: 1.0,
                },
                LightKindArg::Distant => LightModel::Distant,
            },
            sensor: SensorModel {
                exposure_us: self.exposure_us,
                seed: self.seed,
                noiseless: self.noiseless,
                ..SensorModel::default()
            },
            shading: ShadeOptions {
                shadows: !self.no_shadows,
                interreflection_samples: self.interreflection,
            },
            ..SyntheticScanConfig::default()
        })
    }

    fn object_name(&self) -> String {
        Path::new(&self.mesh)
            .file_stem()
            .map_or("demo".into(), |s| s.to_string_lossy().into_owned())
    }
}

/// Frame noise index: distinct for every frame of the scan.
fn frame_index(view: usize, light: Option<usize>, lights: usize) -> u64 {
    (view * (lights + 1) + light.map_or(0, |l| l + 1)) as u64
}

/// Renders and writes the scan; returns the folder written.
pub fn run(args: RenderArgs) -> Result<PathBuf> {
    let config = args.config()?;
    let started = Instant::now();
    let scan =
        SyntheticScan::new(&config).with_context(|| format!("loading the object {}", args.mesh))?;
    let total = (config.views * (config.lights + 1)) as u64;
    let progress = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} frames, {per_sec}, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    match args.layout {
        Layout::ScanStore => write_scan_store(&args, &config, &scan, &progress)?,
        Layout::DiligentMv => write_diligent_mv(&args, &config, &scan, &progress)?,
    }
    progress.finish_and_clear();
    println!(
        "wrote {} views × {} lights (+ dark frames) at {}×{} to {} in {:.1} s",
        config.views,
        config.lights,
        config.width,
        config.height,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(args.out)
}

fn write_scan_store(
    args: &RenderArgs,
    config: &SyntheticScanConfig,
    scan: &SyntheticScan,
    progress: &ProgressBar,
) -> Result<()> {
    let now = SystemTime::now();
    let manifest = ScanManifest {
        object: args.object_name(),
        profile: "simulated".into(),
        rig: format!(
            "simulated ({} material, {:?} lights)",
            args.material, args.light_model
        )
        .to_lowercase(),
        software: format!("mvps-rig {}", env!("CARGO_PKG_VERSION")),
        started: rfc3339(now),
        state: ScanState::Capturing,
        view_angles_deg: (0..config.views)
            .map(|v| scan.view_angle(v).to_degrees())
            .collect(),
        lights: (0..config.lights as u16).collect(),
        dark_frames: true,
        width: config.width,
        height: config.height,
        exposure_us: config.sensor.exposure_us,
        gain: config.sensor.gain as f32,
        plan: None,
        simulation: None,
        hardware: None,
        reference_led: None,
        radiometry: None,
    };
    let calibration = scan.calibration(&rfc3339(now));
    let mut writer = ScanWriter::create(&args.out, manifest, &calibration)?;
    let gt_dir = args.out.join("gt");
    std::fs::create_dir_all(&gt_dir)
        .with_context(|| format!("cannot create {}", gt_dir.display()))?;
    scan.mesh()
        .write_ply(&gt_dir.join("mesh.ply"))
        .context("writing the ground-truth mesh")?;
    let (w, h) = (config.width, config.height);
    for view in 0..config.views {
        let trace = scan.trace(view);
        write_ground_truth(&gt_dir.join(format!("v{view:03}")), &trace.ground_truth())?;
        let dark = scan.dark_frame(frame_index(view, None, config.lights));
        writer.commit_frame(view, FrameKind::Dark, w, h, &dark, SystemTime::now())?;
        progress.inc(1);
        // Render and encode a batch of lights in parallel, commit them in order.
        let encoded: Vec<Result<Vec<u8>, formats::png16::PngError>> = (0..config.lights)
            .into_par_iter()
            .map(|led| {
                encode_png16(
                    w,
                    h,
                    &scan.frame(&trace, led, frame_index(view, Some(led), config.lights)),
                )
            })
            .collect();
        for (led, png) in encoded.into_iter().enumerate() {
            writer.commit_encoded(
                view,
                FrameKind::Light(led as u16),
                &png?,
                config.sensor.exposure_us,
                SystemTime::now(),
            )?;
            progress.inc(1);
        }
    }
    writer.finish()?;
    Ok(())
}

fn write_ground_truth(dir: &Path, gt: &GroundTruth) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let (w, h) = (gt.width as usize, gt.height as usize);
    write_mask_png(&dir.join("mask.png"), gt.width, gt.height, &gt.mask)?;
    let normals: Vec<f32> = gt.normals.iter().flatten().copied().collect();
    formats::npy::write_f32(&dir.join("normal.npy"), &[h, w, 3], &normals)?;
    formats::npy::write_f32(&dir.join("depth.npy"), &[h, w], &gt.depth_mm)?;
    Ok(())
}

fn write_diligent_mv(
    args: &RenderArgs,
    config: &SyntheticScanConfig,
    scan: &SyntheticScan,
    progress: &ProgressBar,
) -> Result<()> {
    let calibration = scan.calibration(&rfc3339(SystemTime::now()));
    let lights = &calibration
        .lights
        .as_ref()
        .expect("simulator calibrations are complete")
        .lights;
    let light_directions: Vec<_> = lights.iter().map(|l| l.direction).collect();
    let light_intensities: Vec<[f64; 3]> = lights.iter().map(|l| [l.intensity; 3]).collect();
    let mut poses = Vec::with_capacity(config.views);
    for view in 0..config.views {
        let trace = scan.trace(view);
        let gt = trace.ground_truth();
        let dark = scan.dark_frame(frame_index(view, None, config.lights));
        progress.inc(1);
        // DiLiGenT images carry no offset: subtract this view's dark frame.
        let images: Vec<Vec<u16>> = (0..config.lights)
            .into_par_iter()
            .map(|led| {
                let frame = scan.frame(&trace, led, frame_index(view, Some(led), config.lights));
                frame
                    .iter()
                    .zip(&dark)
                    .map(|(&f, &d)| f.saturating_sub(d))
                    .collect()
            })
            .collect();
        progress.inc(config.lights as u64);
        let pose = trace.camera_from_world;
        let rotation = *pose.rotation.to_rotation_matrix().matrix();
        let translation = pose.translation.vector;
        poses.push((rotation, translation));
        let data = DiligentView {
            width: config.width,
            height: config.height,
            images,
            light_directions: light_directions.clone(),
            light_intensities: light_intensities.clone(),
            mask: gt.mask,
            normals: Some(gt.normals),
            rotation,
            translation,
        };
        write_view(&args.out, view, &data)?;
    }
    write_object(
        &args.out,
        &scan.rig.camera.intrinsics.matrix(),
        &poses,
        Some(scan.mesh()),
    )?;
    Ok(())
}
