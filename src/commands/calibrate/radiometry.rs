//! `rig calibrate response | flat-field | drift`: the radiometric steps of the `calibration`
//! crate (`calibration::radiometry`) as commands, each writing its part of `calibration.toml`'s
//! `[radiometry]` section with its quality figures and a history record.

use super::{expand_glob, load_gray, save_section};
use crate::store::{FrameKind, ScanFolder};
use anyhow::{Context, Result, bail};
use calibration::GrayImage;
use calibration::file::CalibrationFile;
use calibration::radiometry::{
    DriftReference, ExposureImage, FrameCorrector, RadiometricCalibration, ResponseOptions,
    black_level_of, calibrate_flat_field, calibrate_response, region_level,
};
use clap::Args;
use std::path::{Path, PathBuf};

pub(super) const RESPONSE_EXAMPLES: &str = "\
Photometric stereo reads light from sample values, so they must be linear in light. Raw
machine-vision sensors are; webcams and anything delivering 8-bit or JPEG frames usually are not
(a gamma or sRGB-like curve). Image a STATIC scene with a range of tones (a matte sphere or a
grey card under one LED) at 7 or more exposures stepping by 1.5–2×, from the brightest pixels
just below clipping to them all below a tenth of full scale; take 4 or more images at each
exposure (they are averaged: the curve's error falls with the noise). Plus one dark frame
(lens capped, or every light off) for the black level.

The fit recovers the inverse response on 33 knots; the linearity check is its largest departure
from a straight line. Below --linear-tolerance the camera is recorded as linear.

Examples:
  rig calibrate response --images 'series/*.png' --exposures 500,500,500,500,800,800,800,800,... --dark dark.png
  rig calibrate response --images 'series/e*.png' --exposures 1000,1600,2600,4200,6800,11000,18000 --black-level 256";

pub(super) const FLAT_FIELD_EXPOSURE_EXAMPLES: &str = "\
Image a UNIFORM target that fills the view: a diffuser (opal glass, a few layers of white
paper) over the lens under even light, or a white card lit evenly. Exposure about half of full
scale; 4 or more images (averaged). What is measured is the lens's vignetting and the sensor's
shading: the target must be uniform, or its unevenness is taken for the camera's. The response
must be calibrated first (rig calibrate response), so the images are read as light.

Examples:
  rig calibrate flat-field --images 'flat/*.png' --dark dark.png
  rig calibrate flat-field --images 'flat/*.png' --degree 4 --calibration lab/calibration.toml";

pub(super) const DRIFT_EXAMPLES: &str = "\
LEDs warm up and drift: an LED that gives 5 % more light than when its intensity was calibrated
tilts every normal it contributes to. Fix a white reference tile beside the turntable (not on
it), in view and lit by every LED, and give its rectangle in pixels. Every frame of a scan then
shows the tile under its LED: each frame is its own repeat of the reference, and the priors
divide it by its LED's output now over its output when the intensities were measured.

Run this on the capture the intensities came from (the matte-sphere capture of rig calibrate
lights): its tile levels are the reference. A capture with several views also gives the drift
during the capture itself.

Examples:
  rig calibrate drift --scan scans/calibration-matte/<time> --region 10,10,40,30
  rig calibrate drift --scan scans/calibration-matte/<time> --region 10,10,40,30 --warn-above 0.03";

/// Arguments of `rig calibrate response`.
#[derive(Debug, Args)]
pub struct ResponseArgs {
    /// The exposure series: a glob (quote it), 8- or 16-bit PNG or JPEG, sorted by name.
    #[arg(long)]
    pub images: String,
    /// Exposure of each image in name order, microseconds (any unit: only ratios count).
    #[arg(long, value_delimiter = ',', required = true)]
    pub exposures: Vec<f64>,
    /// A dark frame (lens capped or lights off) giving the black level.
    #[arg(long, conflicts_with = "black_level")]
    pub dark: Option<PathBuf>,
    /// The black level instead of --dark, in the images' own codes (e.g. 256 of 65535, or 0).
    #[arg(long)]
    pub black_level: Option<f64>,
    /// A curve departing from a straight line by less than this (fraction of full scale) is
    /// recorded as linear.
    #[arg(long, default_value_t = 0.005)]
    pub linear_tolerance: f64,
    /// The calibration file to update (it must hold the camera already).
    #[arg(long, default_value = "calibration.toml")]
    pub out: PathBuf,
    /// Print one JSON object with the result instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `rig calibrate flat-field`.
#[derive(Debug, Args)]
pub struct FlatFieldArgs {
    /// Images of the uniform target: a glob (quote it), 8- or 16-bit PNG or JPEG.
    #[arg(long)]
    pub images: String,
    /// A dark frame at the same exposure, subtracted (default: the response's black level).
    #[arg(long)]
    pub dark: Option<PathBuf>,
    /// Degree of the polynomial in the image coordinates (2–8).
    #[arg(long, default_value_t = 6)]
    pub degree: u32,
    /// The file with the response (default: --out).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The calibration file to update.
    #[arg(long, default_value = "calibration.toml")]
    pub out: PathBuf,
    /// Print one JSON object with the result instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `rig calibrate drift`.
#[derive(Debug, Args)]
pub struct DriftArgs {
    /// The capture whose tile levels are the reference (a scan folder): the one the intensities
    /// were measured from.
    #[arg(long)]
    pub scan: PathBuf,
    /// The reference tile's rectangle, pixels: X0,Y0,X1,Y1 (X1, Y1 exclusive).
    #[arg(long, value_name = "X0,Y0,X1,Y1", value_parser = parse_region)]
    pub region: [u32; 4],
    /// The view of the capture that gives the reference levels.
    #[arg(long, default_value_t = 0)]
    pub view: usize,
    /// Warn when a scan's frame shows its LED further than this from its reference output.
    #[arg(long, default_value_t = 0.05)]
    pub warn_above: f64,
    /// The file with the response and flat-field (default: --out).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The calibration file to update.
    #[arg(long, default_value = "calibration.toml")]
    pub out: PathBuf,
    /// Print one JSON object with the result instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

/// Parses `--region X0,Y0,X1,Y1` (pixels; X1, Y1 exclusive).
pub fn parse_region(text: &str) -> Result<[u32; 4], String> {
    let values: Vec<u32> = text
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<u32>()
                .map_err(|_| format!("{text:?}: {:?} is not a pixel coordinate", v.trim()))
        })
        .collect::<Result<_, _>>()?;
    let region: [u32; 4] = values
        .try_into()
        .map_err(|_| format!("{text:?} is not four numbers X0,Y0,X1,Y1"))?;
    if region[0] >= region[2] || region[1] >= region[3] {
        return Err(format!(
            "{text:?}: X0 < X1 and Y0 < Y1 are needed (X1, Y1 exclusive)"
        ));
    }
    Ok(region)
}

/// Loads the calibration a radiometric step updates; it must exist (it holds the camera).
fn existing(path: &Path, step: &str) -> Result<CalibrationFile> {
    if !path.exists() {
        bail!(
            "{} does not exist: calibrate the camera first (rig calibrate intrinsics --out {}), \
             then run rig calibrate {step}",
            path.display(),
            path.display()
        );
    }
    Ok(CalibrationFile::load(path)?)
}

/// Images of one size, named in messages.
fn load_all(paths: &[PathBuf]) -> Result<Vec<GrayImage>> {
    let images: Vec<GrayImage> = paths.iter().map(|p| load_gray(p)).collect::<Result<_>>()?;
    let (w, h) = (images[0].width, images[0].height);
    if let Some((path, image)) = paths
        .iter()
        .zip(&images)
        .find(|(_, i)| (i.width, i.height) != (w, h))
    {
        bail!(
            "{} is {}×{} but {} is {w}×{h}: one camera mode at a time",
            path.display(),
            image.width,
            image.height,
            paths[0].display()
        );
    }
    Ok(images)
}

/// 16-bit codes of an image read as fractions of full scale.
fn codes(image: &GrayImage) -> Vec<u16> {
    image
        .pixels
        .iter()
        .map(|v| (v * 65535.0).round().clamp(0.0, 65535.0) as u16)
        .collect()
}

pub(super) fn response(args: ResponseArgs) -> Result<()> {
    let file = existing(&args.out, "response")?;
    let paths = expand_glob(&args.images)?;
    if paths.len() != args.exposures.len() {
        bail!(
            "{} images match {:?} but --exposures gives {}: one exposure per image, in name order",
            paths.len(),
            args.images,
            args.exposures.len()
        );
    }
    check_exposures(&paths, &args.exposures)?;
    let images = load_all(&paths)?;
    let black = black_level(&args, &paths, &images[0])?;
    let shots: Vec<ExposureImage> = images
        .iter()
        .zip(&args.exposures)
        .map(|(image, &exposure)| ExposureImage { exposure, image })
        .collect();
    let options = ResponseOptions {
        linear_tolerance: args.linear_tolerance,
        ..ResponseOptions::default()
    };
    let response = calibrate_response(&shots, black, &options)
        .with_context(|| format!("fitting the response to {:?}", args.images))?;
    let linear = response.is_linear();
    let summary = format!(
        "{}: departs from linear by {:.2} % of full scale (tolerance {:.2} %), exposure ratios \
         reproduced to {:.2} % rms; black level {:.5}",
        if linear {
            "linear"
        } else {
            "not linear, curve fitted"
        },
        100.0 * response.nonlinearity,
        100.0 * args.linear_tolerance,
        100.0 * response.ratio_rms,
        black
    );
    let section = response.clone();
    save_section(
        &args.out,
        file.camera,
        "radiometry.response",
        format!(
            "exposure series of {} images at {} exposures ({:?})",
            paths.len(),
            response.exposures,
            args.images
        ),
        summary.clone(),
        move |file| {
            file.radiometry
                .get_or_insert_with(RadiometricCalibration::default)
                .response = Some(section);
        },
    )?;
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "linear": linear,
                "nonlinearity": response.nonlinearity,
                "ratio_rms": response.ratio_rms,
                "black_level": black,
                "exposures": response.exposures,
                "equations": response.equations,
                "inverse": response.inverse,
                "out": args.out,
            })
        );
    } else {
        println!("camera response {summary}; wrote {}", args.out.display());
        if file
            .radiometry
            .as_ref()
            .is_some_and(|r| r.flat_field.is_some() || r.drift.is_some())
        {
            eprintln!(
                "note: the flat-field and drift reference in {} were read through the previous \
                 response; run rig calibrate flat-field and drift again",
                args.out.display()
            );
        }
    }
    Ok(())
}

/// Every exposure of the series positive and finite, naming the image of the first that is not.
fn check_exposures(paths: &[PathBuf], exposures: &[f64]) -> Result<()> {
    if let Some((path, bad)) = paths
        .iter()
        .zip(exposures)
        .find(|(_, e)| !(e.is_finite() && **e > 0.0))
    {
        bail!(
            "--exposures gives {bad} for {}: exposures are positive",
            path.display()
        );
    }
    Ok(())
}

/// The black level (0–1 of full scale): measured from `--dark` (which must be the series'
/// size), or `--black-level` in the images' own codes.
fn black_level(args: &ResponseArgs, paths: &[PathBuf], first: &GrayImage) -> Result<f64> {
    Ok(match (&args.dark, args.black_level) {
        (Some(dark), _) => {
            let image = load_gray(dark)?;
            if (image.width, image.height) != (first.width, first.height) {
                bail!(
                    "dark frame {} is {}×{}, the series {}×{}",
                    dark.display(),
                    image.width,
                    image.height,
                    first.width,
                    first.height
                );
            }
            black_level_of(&image.pixels)
        }
        (None, Some(code)) => {
            // The images' full scale: 255 for 8-bit files, 65535 for 16-bit ones.
            let bits16 = image::ImageReader::open(&paths[0])
                .ok()
                .and_then(|r| r.with_guessed_format().ok())
                .and_then(|r| r.decode().ok())
                .is_some_and(|i| i.color().bytes_per_pixel() / i.color().channel_count() == 2);
            let full = if bits16 { 65535.0 } else { 255.0 };
            if !(0.0..full / 2.0).contains(&code) {
                bail!(
                    "--black-level {code} is not a code between 0 and {}",
                    full / 2.0
                );
            }
            code / full
        }
        (None, None) => bail!(
            "say what black is: --dark FILE (a frame with the lens capped) or --black-level CODE"
        ),
    })
}

pub(super) fn flat_field(args: FlatFieldArgs) -> Result<()> {
    let source = args.calibration.clone().unwrap_or_else(|| args.out.clone());
    let file = existing(&source, "flat-field")?;
    let response = file.radiometry.as_ref().and_then(|r| r.response.clone());
    if response.is_none() {
        eprintln!(
            "note: {} has no camera response; the images are taken as linear (run rig calibrate \
             response first if the camera is not)",
            source.display()
        );
    }
    let paths = expand_glob(&args.images)?;
    let images = load_all(&paths)?;
    let (w, h) = (images[0].width, images[0].height);
    let only_response = RadiometricCalibration {
        response,
        ..RadiometricCalibration::default()
    };
    let corrector = FrameCorrector::new(Some(&only_response), w, h)?;
    let dark = match &args.dark {
        Some(path) => {
            let image = load_gray(path)?;
            if (image.width, image.height) != (w, h) {
                bail!(
                    "dark frame {} is {}×{}, the images {w}×{h}",
                    path.display(),
                    image.width,
                    image.height
                );
            }
            Some(codes(&image))
        }
        None => None,
    };
    let light: Vec<Vec<f32>> = images
        .iter()
        .map(|image| corrector.frame_light(&codes(image), dark.as_deref(), 1))
        .collect();
    let field = calibrate_flat_field(&light, w, h, args.degree)
        .with_context(|| format!("fitting the flat-field to {:?}", args.images))?;
    let summary = format!(
        "corner gain {:.3}, fit residual {:.2} % rms over {} images",
        field.corner_gain,
        100.0 * field.residual_rms,
        field.images
    );
    let section = field.clone();
    save_section(
        &args.out,
        file.camera,
        "radiometry.flat_field",
        format!(
            "uniform target, {} images ({:?}), degree {}",
            paths.len(),
            args.images,
            args.degree
        ),
        summary.clone(),
        move |file| {
            file.radiometry
                .get_or_insert_with(RadiometricCalibration::default)
                .flat_field = Some(section);
        },
    )?;
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "corner_gain": field.corner_gain,
                "residual_rms": field.residual_rms,
                "degree": field.degree,
                "width": w, "height": h,
                "images": field.images,
                "out": args.out,
            })
        );
    } else {
        println!(
            "flat-field {w}×{h}: {summary}; wrote {}",
            args.out.display()
        );
    }
    Ok(())
}

pub(super) fn drift(args: DriftArgs) -> Result<()> {
    let source = args.calibration.clone().unwrap_or_else(|| args.out.clone());
    let file = existing(&source, "drift")?;
    let folder = ScanFolder::open(&args.scan)?;
    let manifest = folder.manifest().clone();
    let region = args.region;
    DriftReference::check_region(region, manifest.width, manifest.height)
        .with_context(|| format!("--region for the frames of {}", args.scan.display()))?;
    let views = manifest.view_angles_deg.len();
    if args.view >= views {
        bail!(
            "{} has {views} views; --view {} is not one of them (they count from 0)",
            args.scan.display(),
            args.view
        );
    }
    if !(args.warn_above.is_finite() && args.warn_above > 0.0) {
        bail!(
            "--warn-above {} is not a positive fraction",
            args.warn_above
        );
    }
    let corrector = FrameCorrector::new(file.radiometry.as_ref(), manifest.width, manifest.height)
        .with_context(|| format!("{} against {}", source.display(), args.scan.display()))?;
    let levels = tile_levels(&folder, &corrector, region)?;
    let reference = &levels[args.view];
    let led_count = manifest
        .lights
        .iter()
        .map(|&l| l as usize + 1)
        .max()
        .unwrap_or(0);
    let mut per_led = vec![0.0; led_count];
    for (k, &led) in manifest.lights.iter().enumerate() {
        per_led[led as usize] = reference[k];
    }
    let dark_leds: Vec<u16> = manifest
        .lights
        .iter()
        .zip(reference)
        .filter(|(_, level)| level.is_nan() || **level < calibration::radiometry::DRIFT_MIN_LEVEL)
        .map(|(&led, _)| led)
        .collect();
    if dark_leds.len() == manifest.lights.len() {
        bail!(
            "the region {},{},{},{} is dark under every LED in view {} of {}: it must show the \
             reference tile, lit",
            region[0],
            region[1],
            region[2],
            region[3],
            args.view,
            args.scan.display()
        );
    }
    let capture_drift = (views > 1).then(|| {
        levels
            .iter()
            .flat_map(|row| row.iter().zip(reference).map(|(l, r)| (l / r - 1.0).abs()))
            .filter(|d| d.is_finite())
            .fold(0.0, f64::max)
    });
    let summary = format!(
        "tile region {},{},{},{}: {} of {} LEDs light it{}",
        region[0],
        region[1],
        region[2],
        region[3],
        manifest.lights.len() - dark_leds.len(),
        manifest.lights.len(),
        match capture_drift {
            Some(d) => format!(
                ", the LEDs drifted by up to {:.2} % during the capture",
                100.0 * d
            ),
            None => String::new(),
        }
    );
    let section = DriftReference {
        region,
        levels: per_led,
        warn_above: args.warn_above,
        capture_drift,
    };
    save_section(
        &args.out,
        file.camera,
        "radiometry.drift",
        format!(
            "reference tile levels from view {} of {}",
            args.view,
            args.scan.display()
        ),
        summary.clone(),
        move |file| {
            file.radiometry
                .get_or_insert_with(RadiometricCalibration::default)
                .drift = Some(section);
        },
    )?;
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "region": region,
                "unlit_leds": dark_leds,
                "capture_drift": capture_drift,
                "out": args.out,
            })
        );
    } else {
        println!(
            "LED drift reference: {summary}; wrote {}",
            args.out.display()
        );
        if !dark_leds.is_empty() {
            eprintln!(
                "LEDs {dark_leds:?} leave the tile dark: their frames are not drift-corrected"
            );
        }
    }
    Ok(())
}

/// levels[view][k]: the reference tile's light (`region`, through `corrector`, dark frame
/// subtracted) in every view of the scan, under the k-th LED of its capture.
fn tile_levels(
    folder: &ScanFolder,
    corrector: &FrameCorrector,
    region: [u32; 4],
) -> Result<Vec<Vec<f64>>> {
    let manifest = folder.manifest();
    let views = manifest.view_angles_deg.len();
    let mut levels = vec![vec![f64::NAN; manifest.lights.len()]; views];
    for (view, row) in levels.iter_mut().enumerate() {
        let dark = match manifest.dark_frames {
            true => Some(folder.read_frame(view, FrameKind::Dark)?),
            false => None,
        };
        for (k, &led) in manifest.lights.iter().enumerate() {
            let frame = folder.read_frame(view, FrameKind::Light(led))?;
            let light = corrector.frame_light(&frame, dark.as_deref(), 1);
            row[k] = region_level(&light, manifest.width, region);
        }
    }
    Ok(levels)
}
