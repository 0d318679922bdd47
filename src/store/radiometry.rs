//! Measures a scan's own radiometry from its frames when its capture completes, for its
//! `scan.toml` (`[radiometry]`, see [`calibration::scan_radiometry`] for why it is kept there):
//! the LEDs' drift curve from the reference LED's frames before and after every view's lights,
//! and the ambient light of every view's dark frame. `reconstruction::scan::FrameDrift` gives
//! the priors each frame's point on that curve, by the same capture orders.
//!
//! Capture order is a frame's line in the journal (the latest line of a frame that was taken
//! again): exact and monotonic, where wall clocks are neither; a scan's frames come at a
//! steady pace, so within it order stands for time. Where a scan was interrupted inside a view
//! (a crash, a power cut) and resumed, the LEDs cooled during the outage: the view's two
//! reference frames still give its net drift, but the straight line between them is then only
//! an approximation of what happened, which the curve's error figures do not show.

use super::{FrameKind, JournalEntry, ReferenceAt, ScanFolder, read_journal};
use anyhow::{Context, Result};
use calibration::file::CalibrationFile;
use calibration::radiometry::{DEFAULT_AMBIENT_WARN_RATIO, FrameCorrector};
use calibration::scan_radiometry::{
    AmbientRecord, DRIFT_WARN_ABOVE, LedDriftCurve, ReferencePair, ScanRadiometry, reference_ratio,
};
use reconstruction::scan::CALIBRATION;
use std::collections::HashMap;
use std::path::Path;

/// Each committed frame's capture order and journal line (the latest line per frame).
pub fn frame_orders(dir: &Path) -> Result<HashMap<(usize, FrameKind), (usize, JournalEntry)>> {
    Ok(read_journal(dir)?
        .into_iter()
        .enumerate()
        .map(|(order, entry)| ((entry.view, entry.frame), (order, entry)))
        .collect())
}

/// Measures the scan in `dir` (every planned frame committed): its drift curve where it has a
/// reference LED, its ambient light where it has dark frames and its calibration knows the
/// black level, and the warnings they call for.
pub fn measure(dir: &Path) -> Result<ScanRadiometry> {
    let folder = ScanFolder::open(dir)?;
    let manifest = folder.manifest();
    let calibration_path = dir.join(CALIBRATION);
    let calibration = CalibrationFile::load(&calibration_path)?;
    let radiometry = calibration.radiometry.as_ref();
    let corrector = FrameCorrector::new(radiometry, manifest.width, manifest.height)
        .map_err(|e| anyhow::anyhow!("{}: {e}", calibration_path.display()))?;
    let orders = frame_orders(dir)?;
    let committed = |view: usize, kind: FrameKind| {
        orders.get(&(view, kind)).with_context(|| {
            format!(
                "{}: view {view}'s {kind:?} frame is not in the journal",
                dir.display()
            )
        })
    };
    let mut pairs = Vec::new();
    let mut ambient = Vec::new();
    let mut lit = Vec::new();
    for view in 0..manifest.view_angles_deg.len() {
        let dark = match manifest.dark_frames {
            true => Some(folder.read_frame_channels(view, FrameKind::Dark)?),
            false => None,
        };
        // A frame's light per microsecond of exposure, dark-subtracted.
        let light = |kind: FrameKind| -> Result<Vec<f32>> {
            let (channels, samples) = folder.read_frame_channels(view, kind)?;
            let black = dark
                .as_ref()
                .filter(|(c, _)| *c == channels)
                .map(|(_, d)| d.as_slice());
            let exposure = committed(view, kind)?.1.exposure_us.max(1) as f32;
            let mut light = corrector.frame_light(&samples, black, channels as usize);
            light.iter_mut().for_each(|v| *v /= exposure);
            Ok(light)
        };
        let first_lit = match (manifest.reference_led, manifest.lights.first()) {
            (Some(_), _) => Some(FrameKind::Reference(ReferenceAt::BeforeLights)),
            (None, Some(&led)) => Some(FrameKind::Light(led)),
            (None, None) => None,
        };
        if let Some((_, dark)) = &dark
            && let Some(level) = corrector.ambient(dark)
        {
            ambient.push(level);
            // The bright part of the view, at the dark frame's exposure.
            let dark_exposure = committed(view, FrameKind::Dark)?.1.exposure_us.max(1) as f64;
            lit.push(match first_lit {
                Some(kind) => percentile(light(kind)?, 0.9).map(|v| v * dark_exposure),
                None => None,
            });
        }
        if manifest.reference_led.is_some() {
            let before = FrameKind::Reference(ReferenceAt::BeforeLights);
            let after = FrameKind::Reference(ReferenceAt::AfterLights);
            if let Some((ratio, ratio_error)) = reference_ratio(&light(before)?, &light(after)?) {
                pairs.push(ReferencePair {
                    view,
                    before_order: committed(view, before)?.0,
                    after_order: committed(view, after)?.0,
                    ratio,
                    ratio_error,
                });
            }
        }
    }
    let mut record = ScanRadiometry::default();
    if let Some(led) = manifest.reference_led {
        record.led_drift = LedDriftCurve::from_pairs(led, &pairs);
        match &record.led_drift {
            Some(_) if pairs.len() < manifest.view_angles_deg.len() => {
                record.warnings.push(format!(
                    "{}: in {} of the {} views the reference LED {led} lit too little of the \
                     image to measure its drift; the curve interpolates across them",
                    dir.display(),
                    manifest.view_angles_deg.len() - pairs.len(),
                    manifest.view_angles_deg.len(),
                ));
            }
            Some(_) => {}
            None => record.warnings.push(format!(
                "{}: the reference LED {led} lit too little of the image to measure the LEDs' \
                 drift; choose a reference LED that lights the object (--reference-led)",
                dir.display()
            )),
        }
        if let Some(curve) = &record.led_drift
            && curve.max_drift > DRIFT_WARN_ABOVE
        {
            record.warnings.push(format!(
                "{}: the LEDs drifted by up to {:.1} % during the scan (reference LED {led}); \
                 the priors correct it, but let the LEDs warm up before scanning",
                dir.display(),
                100.0 * curve.max_drift
            ));
        }
    }
    let warn_ratio = radiometry
        .and_then(|r| r.ambient_warn_ratio)
        .unwrap_or(DEFAULT_AMBIENT_WARN_RATIO);
    if ambient.len() == manifest.view_angles_deg.len() {
        record.ambient = AmbientRecord::new(ambient, &lit, warn_ratio);
    }
    if let Some(ambient) = record.ambient.as_ref().filter(|a| a.is_large()) {
        record.warnings.push(format!(
            "{}: the dark frames hold ambient light of {:.3} % of full scale on average (spread \
             {:.3} % across views), up to {:.1} % of the lit signal (warning above {:.1} %): it \
             is subtracted, but its noise stays and any change during a view biases the \
             normals; darken the room",
            dir.display(),
            100.0 * ambient.mean,
            100.0 * ambient.spread,
            100.0 * ambient.max_ratio.unwrap_or(0.0),
            100.0 * warn_ratio
        ));
    }
    Ok(record)
}

/// The `q`-quantile of the finite values; `None` if there is none.
fn percentile(mut values: Vec<f32>, q: f64) -> Option<f64> {
    values.retain(|v| v.is_finite());
    if values.is_empty() {
        return None;
    }
    let k = ((values.len() - 1) as f64 * q).round() as usize;
    let (_, v, _) = values.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    Some(*v as f64)
}
