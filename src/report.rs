//! The reconstruction report: `SCAN_DIR/recon/report.html`, one self-contained page (every
//! image a PNG data URI, the loss curve inline SVG, no scripts or styles fetched) that can be
//! mailed or archived with the scan.
//!
//! It shows a contact sheet of the views (each view's median over a dozen of its lights), per
//! view the PS normal map, PS and MVS confidence and the depth (colour-mapped), the mesh rendered
//! from four sides with the simulator's ray tracer under a headlight, the loss curve, metrics and
//! stage timings from `metrics.json`, the calibration's quality and history, and the scan's
//! warnings (state, `rig verify` problems). Anything missing is shown as "not available": a
//! report of a half-finished reconstruction is still a report.
//!
//! The page carries a few lines of script that count the images that decoded and write the
//! count into `<html data-images-decoded="N/M">` and the footer, so a headless browser (the
//! tests, CI) can tell the page rendered with its images.

use crate::store::{FrameKind, ScanFolder, ScanState, inspect, read_manifest};
use anyhow::Result;
use calibration::stats::upper_median_f32;
use image::{GrayImage, ImageBuffer, RgbImage};
use nalgebra::Point3;
use reconstruction::files::write_atomically;
use reconstruction::priors::output::read_normal_png;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A view's contact-sheet image is the median over at most this many of its lights.
const THUMB_LIGHTS: usize = 12;
/// Thumbnails of per-view images are at most this wide, pixels: a 36-view report stays a few MB.
const THUMB_WIDTH: u32 = 200;
/// Size of each of the four mesh renders, pixels.
const MESH_RENDER: (u32, u32) = (320, 256);
/// Turntable angles of the four mesh renders, degrees.
const MESH_AZIMUTHS_DEG: [f64; 4] = [0.0, 90.0, 180.0, 270.0];
/// Listed scan problems beyond this many are counted, not listed.
const MAX_PROBLEMS_LISTED: usize = 40;
/// The loss curve's size, pixels.
const PLOT: (f64, f64) = (640.0, 300.0);

/// Writes `scan_dir/recon/report.html` for the reconstruction in `scan_dir/recon/` and returns
/// its path. Fails only when the scan folder has no `recon/` (nothing to report) or the page
/// cannot be written; every missing piece inside is reported as not available.
pub fn write_report(scan_dir: &Path) -> Result<PathBuf> {
    let recon = scan_dir.join("recon");
    if !recon.is_dir() {
        anyhow::bail!(
            "{} has no recon/ folder: run `rig reconstruct {}` first",
            scan_dir.display(),
            scan_dir.display()
        );
    }
    let html = render_report(scan_dir)?;
    let path = recon.join("report.html");
    write_atomically(&path, html.as_bytes())?;
    Ok(path)
}

/// The report page for `scan_dir` as HTML text.
pub fn render_report(scan_dir: &Path) -> Result<String> {
    let recon = scan_dir.join("recon");
    let metrics = read_metrics(&recon.join("metrics.json"));
    let manifest = read_manifest(scan_dir).ok();
    let title = manifest.as_ref().map_or_else(
        || scan_dir.display().to_string(),
        |m| format!("{} — {}", m.object, m.started),
    );
    let mut page = String::new();
    let _ = write!(
        page,
        "<!DOCTYPE html>\n<html lang=\"en\" data-images-decoded=\"pending\">\n<head>\n<meta charset=\"utf-8\">\n<title>Reconstruction report: {}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n<h1>Reconstruction report: {}</h1>\n<p class=\"where\">{}</p>\n",
        escape(&title),
        escape(&title),
        escape(&scan_dir.display().to_string())
    );
    page.push_str(&summary_section(manifest.as_ref(), metrics.as_ref()));
    page.push_str(&contact_sheet(scan_dir, manifest.as_ref()));
    page.push_str(&priors_section(&recon, manifest.as_ref()));
    page.push_str(&mesh_section(&recon));
    page.push_str(&loss_section(metrics.as_ref()));
    page.push_str(&metrics_section(metrics.as_ref()));
    page.push_str(&calibration_section(scan_dir));
    page.push_str(&warnings_section(scan_dir, manifest.as_ref()));
    let _ = write!(
        page,
        "<footer>Written by mvps-rig {} (<code>rig report</code>). <span id=\"image-check\">images: not checked (scripts off)</span></footer>\n<script>{CHECK_SCRIPT}</script>\n</body>\n</html>\n",
        env!("CARGO_PKG_VERSION")
    );
    Ok(page)
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}\
h2{border-bottom:1px solid #ccc;margin-top:1.6em}table{border-collapse:collapse;margin:.5em 0}\
td,th{border:1px solid #ccc;padding:2px 8px;text-align:left;vertical-align:top}\
figure{display:inline-block;margin:4px;text-align:center;font-size:80%}figure img{display:block;image-rendering:pixelated;background:#000}\
.na{color:#a60;font-style:italic}.bar{background:#4a7;height:10px;display:inline-block}.where{color:#666}\
.warn{color:#a00}footer{margin-top:2em;color:#666;font-size:85%}";

/// Counts decoded images into `data-images-decoded` once the page (and so every image) loaded.
const CHECK_SCRIPT: &str = "window.addEventListener('load',function(){var all=document.images,ok=0;\
for(var i=0;i<all.length;i++){if(all[i].complete&&all[i].naturalWidth>0)ok++;}\
var text=ok+'/'+all.length;document.documentElement.setAttribute('data-images-decoded',text);\
document.getElementById('image-check').textContent='images decoded: '+text;});";

fn not_available(what: &str) -> String {
    format!("<p class=\"na\">{}: not available</p>\n", escape(what))
}

fn read_metrics(path: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

/// HTML-escapes text.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

/// A JSON value as table text: numbers to 4 significant figures, strings bare.
fn show(value: &Value) -> String {
    match value {
        Value::Number(n) => match (n.as_i64(), n.as_f64()) {
            (Some(i), _) => i.to_string(),
            (None, Some(f)) => format_number(f),
            _ => n.to_string(),
        },
        Value::String(s) => s.clone(),
        Value::Null => "—".into(),
        other => other.to_string(),
    }
}

fn format_number(f: f64) -> String {
    if f == 0.0 || (1e-3..1e6).contains(&f.abs()) {
        let text = format!("{f:.4}");
        text.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{f:.3e}")
    }
}

fn summary_section(
    manifest: Option<&crate::store::ScanManifest>,
    metrics: Option<&Value>,
) -> String {
    let mut rows: Vec<(String, String)> = Vec::new();
    if let Some(m) = manifest {
        rows.push(("object".into(), m.object.clone()));
        rows.push(("scan started".into(), m.started.clone()));
        rows.push(("rig".into(), m.rig.clone()));
        rows.push(("profile".into(), m.profile.clone()));
        rows.push((
            "capture".into(),
            format!(
                "{} views × {} lights, {}×{} px, {} µs",
                m.view_angles_deg.len(),
                m.lights.len(),
                m.width,
                m.height,
                m.exposure_us
            ),
        ));
        rows.push(("captured by".into(), m.software.clone()));
    }
    if let Some(metrics) = metrics {
        for key in ["software", "config", "device", "iterations"] {
            if let Some(value) = metrics.get(key) {
                rows.push((format!("reconstruction {key}"), show(value)));
            }
        }
    }
    let mut html = String::from("<h2>Summary</h2>\n");
    if rows.is_empty() {
        html.push_str(&not_available("scan.toml and metrics.json"));
    } else {
        html.push_str(&table(
            &["", ""],
            &rows
                .into_iter()
                .map(|(a, b)| vec![a, b])
                .collect::<Vec<_>>(),
            false,
        ));
    }
    html
}

fn table(header: &[&str], rows: &[Vec<String>], show_header: bool) -> String {
    let mut html = String::from("<table>\n");
    if show_header {
        html.push_str("<tr>");
        for h in header {
            let _ = write!(html, "<th>{}</th>", escape(h));
        }
        html.push_str("</tr>\n");
    }
    for row in rows {
        html.push_str("<tr>");
        for cell in row {
            let _ = write!(html, "<td>{}</td>", escape(cell));
        }
        html.push_str("</tr>\n");
    }
    html.push_str("</table>\n");
    html
}

// ---- images ----

/// Standard base64 (RFC 4648, with padding).
pub fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for (i, shift) in [18, 12, 6, 0].into_iter().enumerate() {
            match i <= chunk.len() {
                true => out.push(ALPHABET[(n >> shift & 63) as usize] as char),
                false => out.push('='),
            }
        }
    }
    out
}

/// An 8-bit image as a PNG data URI.
fn data_uri<P: image::PixelWithColorType<Subpixel = u8>>(
    image: &ImageBuffer<P, Vec<u8>>,
) -> Option<String>
where
    [P::Subpixel]: image::EncodableLayout,
{
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .ok()?;
    Some(format!("data:image/png;base64,{}", base64(&bytes)))
}

/// A `<figure>` with the image, or a "not available" note in its place.
fn figure(uri: Option<String>, caption: &str) -> String {
    match uri {
        Some(uri) => format!(
            "<figure><img src=\"{uri}\" alt=\"{0}\"><figcaption>{0}</figcaption></figure>\n",
            escape(caption)
        ),
        None => format!(
            "<figure><span class=\"na\">not available</span><figcaption>{}</figcaption></figure>\n",
            escape(caption)
        ),
    }
}

fn shrink<P: image::Pixel<Subpixel = u8> + 'static>(
    image: ImageBuffer<P, Vec<u8>>,
) -> ImageBuffer<P, Vec<u8>> {
    let (w, h) = image.dimensions();
    if w <= THUMB_WIDTH {
        return image;
    }
    let height = ((h as f64 * THUMB_WIDTH as f64 / w as f64).round() as u32).max(1);
    image::imageops::resize(
        &image,
        THUMB_WIDTH,
        height,
        image::imageops::FilterType::Triangle,
    )
}

/// Linear radiance to display gray: scaled so the 99th percentile is white, then sRGB-like
/// gamma, because the frames are linear and would look nearly black as stored.
fn tone_map(width: u32, height: u32, values: &[f32]) -> Option<GrayImage> {
    let mut finite: Vec<f32> = values
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if finite.is_empty() {
        return None;
    }
    let index = ((finite.len() - 1) as f64 * 0.99) as usize;
    let (_, &mut white, _) = finite.select_nth_unstable_by(index, f32::total_cmp);
    let white = white.max(f32::MIN_POSITIVE);
    let pixels = values
        .iter()
        .map(|&v| match v.is_finite() {
            true => ((v / white).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8,
            // Saturated samples are white.
            false => 255,
        })
        .collect();
    GrayImage::from_raw(width, height, pixels)
}

/// A value in 0..=1 through a viridis-like colour map (five stops, linearly blended).
fn colour_map(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|k| (STOPS[i][k] + (STOPS[i + 1][k] - STOPS[i][k]) * f).round() as u8)
}

/// Depth (mm, 0 = none) colour-mapped between its nearest and farthest valid values; none is black.
fn depth_image(width: u32, height: u32, depth: &[f32]) -> Option<(RgbImage, f32, f32)> {
    let valid = depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0);
    let (near, far) = valid.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), d| {
        (lo.min(d), hi.max(d))
    });
    if !near.is_finite() {
        return None;
    }
    let span = (far - near).max(1e-6);
    let pixels = depth
        .iter()
        .flat_map(|&d| match d.is_finite() && d > 0.0 {
            // Near is bright: the colour map's yellow end.
            true => colour_map(1.0 - (d - near) / span),
            false => [0, 0, 0],
        })
        .collect();
    Some((RgbImage::from_raw(width, height, pixels)?, near, far))
}

/// A 16-bit gray PNG (confidence maps) as 8-bit colour-mapped; 0 stays black.
fn confidence_image(path: &Path) -> Option<RgbImage> {
    let image = image::open(path).ok()?.to_luma16();
    let (w, h) = image.dimensions();
    let pixels = image
        .pixels()
        .flat_map(|p| match p.0[0] {
            0 => [0, 0, 0],
            v => colour_map(v as f32 / 65535.0),
        })
        .collect();
    RgbImage::from_raw(w, h, pixels)
}

/// A DiLiGenT normal PNG shown as stored: (n+1)/2 per channel, which is the usual normal-map
/// colouring (in the DiLiGenT frame, camera-facing is blue).
fn normal_image(path: &Path) -> Option<RgbImage> {
    let (w, h, normals) = read_normal_png(path).ok()?;
    let pixels = normals
        .iter()
        .flat_map(|n| match *n == [0.0; 3] {
            true => [0, 0, 0],
            // Back to DiLiGenT's frame for display: x right, y up, z toward the camera.
            false => [n[0], -n[1], -n[2]]
                .map(|v| (((v + 1.0) * 0.5).clamp(0.0, 1.0) * 255.0).round() as u8),
        })
        .collect();
    RgbImage::from_raw(w, h, pixels)
}

fn contact_sheet(scan_dir: &Path, manifest: Option<&crate::store::ScanManifest>) -> String {
    use rayon::prelude::*;
    let mut html = String::from("<h2>Views</h2>\n");
    let Some(manifest) = manifest else {
        html.push_str(&not_available("scan.toml (the views)"));
        return html;
    };
    let _ = writeln!(
        html,
        "<p>Each view's median over up to {THUMB_LIGHTS} of its lights, dark frame subtracted (linear, tone-mapped for display).</p>\n<div>"
    );
    let figures: Vec<String> = manifest
        .view_angles_deg
        .par_iter()
        .enumerate()
        .map(|(view, angle)| {
            let uri = view_thumbnail(scan_dir, manifest, view).and_then(|im| data_uri(&shrink(im)));
            figure(uri, &format!("v{view:03} · {angle:.1}°"))
        })
        .collect();
    html.push_str(&figures.concat());
    html.push_str("</div>\n");
    html
}

/// The view's median image over up to [`THUMB_LIGHTS`] evenly spread lights, minus its dark
/// frame: the multi-view image of the pipeline without reading all 72–96 frames of every view.
fn view_thumbnail(
    scan_dir: &Path,
    manifest: &crate::store::ScanManifest,
    view: usize,
) -> Option<GrayImage> {
    let folder = ScanFolder::open(scan_dir).ok()?;
    let dark = match manifest.dark_frames {
        true => folder.read_frame(view, FrameKind::Dark).ok(),
        false => None,
    };
    let step = manifest.lights.len().div_ceil(THUMB_LIGHTS).max(1);
    let frames: Vec<Vec<u16>> = manifest
        .lights
        .iter()
        .step_by(step)
        .filter_map(|&led| folder.read_frame(view, FrameKind::Light(led)).ok())
        .collect();
    if frames.is_empty() {
        return None;
    }
    let mut values = Vec::with_capacity(frames.len());
    let pixels = (manifest.width * manifest.height) as usize;
    let image: Vec<f32> = (0..pixels)
        .map(|i| {
            values.clear();
            let black = dark.as_ref().map_or(0, |d| d[i]);
            values.extend(frames.iter().map(|f| f[i].saturating_sub(black) as f32));
            upper_median_f32(&mut values)
        })
        .collect();
    tone_map(manifest.width, manifest.height, &image)
}

fn priors_section(recon: &Path, manifest: Option<&crate::store::ScanManifest>) -> String {
    let mut html = String::from("<h2>Priors per view</h2>\n");
    let priors = recon.join("priors");
    let mut views: Vec<String> = std::fs::read_dir(&priors)
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| e.path().is_dir())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.starts_with('v'))
                .collect()
        })
        .unwrap_or_default();
    views.sort();
    if views.is_empty() {
        // Say which views should have had them.
        let expected = manifest.map_or(0, |m| m.view_angles_deg.len());
        html.push_str(&not_available(&format!(
            "recon/priors/ ({expected} views expected)"
        )));
        return html;
    }
    html.push_str("<p>PS normals (DiLiGenT colours), PS confidence, MVS confidence (dark → bright = low → high), depth (near = yellow).</p>\n");
    for view in views {
        let dir = priors.join(&view);
        let _ = writeln!(html, "<div><h3>{}</h3>", escape(&view));
        html.push_str(&figure(
            normal_image(&dir.join("normals.png")).and_then(|im| data_uri(&shrink(im))),
            "PS normals",
        ));
        html.push_str(&figure(
            confidence_image(&dir.join("ps_confidence.png")).and_then(|im| data_uri(&shrink(im))),
            "PS confidence",
        ));
        html.push_str(&figure(
            confidence_image(&dir.join("mvs_confidence.png")).and_then(|im| data_uri(&shrink(im))),
            "MVS confidence",
        ));
        let depth = formats::npy::read_f32(&dir.join("depth.npy"))
            .ok()
            .and_then(|(shape, data)| match shape.as_slice() {
                [h, w] => depth_image(*w as u32, *h as u32, &data),
                _ => None,
            });
        let caption = depth
            .as_ref()
            .map_or("depth".to_string(), |(_, near, far)| {
                format!("depth {near:.1}–{far:.1} mm")
            });
        html.push_str(&figure(
            depth.and_then(|(im, _, _)| data_uri(&shrink(im))),
            &caption,
        ));
        html.push_str("</div>\n");
    }
    html
}

// ---- the mesh ----

/// The mesh shaded under a headlight (a light at the camera: what faces the viewer is bright),
/// from the turntable angle `azimuth_deg`, with the simulator's ray tracer. The mesh is
/// centred and scaled to fill the frame.
pub fn render_mesh_view(
    mesh: &formats::mesh::TriangleMesh,
    azimuth_deg: f64,
    (width, height): (u32, u32),
) -> Option<GrayImage> {
    const RADIUS_MM: f64 = 50.0;
    if mesh.triangles.is_empty() {
        return None;
    }
    let centred = mesh.normalised(&Point3::origin(), RADIUS_MM);
    let scene = sim::render::Scene::new(centred, sim::material::Material::preset("diffuse")?);
    let rig =
        sim::scene::RigGeometry::framing(width, height, RADIUS_MM, 6.0 * RADIUS_MM, 20.0, 0.9);
    let trace = sim::render::trace_view(&scene, &rig, azimuth_deg.to_radians());
    let pixels = trace
        .samples
        .iter()
        .map(|sample| match sample {
            None => 255,
            Some(s) => {
                let towards_camera = -s.point_camera.coords.normalize();
                let lambert = s.normal_camera.dot(&towards_camera).max(0.0);
                // A little ambient so grazing surfaces keep their outline against white.
                ((0.12 + 0.8 * lambert) * 255.0).round() as u8
            }
        })
        .collect();
    GrayImage::from_raw(width, height, pixels)
}

fn mesh_section(recon: &Path) -> String {
    let mut html = String::from("<h2>Mesh</h2>\n");
    let path = recon.join("mesh.ply");
    let mesh = match formats::mesh::TriangleMesh::load(&path) {
        Ok(mesh) => mesh,
        Err(e) => {
            html.push_str(&not_available(&format!("recon/mesh.ply ({e})")));
            return html;
        }
    };
    let (lo, hi) = mesh.bounds();
    let _ = writeln!(
        html,
        "<p>{} vertices, {} triangles; bounding box {:.1} × {:.1} × {:.1} mm (world frame), area {:.1} mm², volume {:.1} mm³.</p>",
        mesh.positions.len(),
        mesh.triangles.len(),
        hi.x - lo.x,
        hi.y - lo.y,
        hi.z - lo.z,
        mesh.surface_area(),
        mesh.volume()
    );
    html.push_str("<div>\n");
    for azimuth in MESH_AZIMUTHS_DEG {
        let uri = render_mesh_view(&mesh, azimuth, MESH_RENDER).and_then(|im| data_uri(&im));
        html.push_str(&figure(uri, &format!("turntable {azimuth:.0}°")));
    }
    html.push_str("</div>\n");
    html
}

// ---- loss curve, metrics ----

const LOSS_TERMS: [(&str, &str); 6] = [
    ("total", "#000000"),
    ("mvs", "#1f77b4"),
    ("ps", "#ff7f0e"),
    ("render", "#2ca02c"),
    ("mask", "#d62728"),
    ("eikonal", "#9467bd"),
];

/// One loss term's plot: its name, colour and (iteration, value) points.
type Series<'a> = (&'a str, &'a str, Vec<(f64, f64)>);

/// The loss curve of `metrics.json`'s `loss_curve` as inline SVG, log-scaled (the terms span
/// decades); `None` when there are fewer than two positive points.
pub fn loss_curve_svg(curve: &[Value]) -> Option<String> {
    let series: Vec<Series> = LOSS_TERMS
        .iter()
        .map(|(term, colour)| {
            let points = curve
                .iter()
                .filter_map(|p| Some((p.get("iter")?.as_f64()?, p.get(*term)?.as_f64()?)))
                .filter(|(i, v)| i.is_finite() && v.is_finite() && *v > 0.0)
                .collect();
            (*term, *colour, points)
        })
        .filter(|(_, _, points): &Series| points.len() >= 2)
        .collect();
    if series.is_empty() {
        return None;
    }
    let all = series.iter().flat_map(|(_, _, p)| p.iter());
    let (mut i0, mut i1, mut v0, mut v1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(i, v) in all {
        (i0, i1, v0, v1) = (i0.min(i), i1.max(i), v0.min(v.log10()), v1.max(v.log10()));
    }
    let (i1, v0, v1) = (
        if i1 > i0 { i1 } else { i0 + 1.0 },
        v0.floor(),
        v1.ceil().max(v0.floor() + 1.0),
    );
    let (w, h) = PLOT;
    let (left, bottom, top, right) = (60.0, 30.0, 10.0, 90.0);
    let x = |i: f64| left + (i - i0) / (i1 - i0) * (w - left - right);
    let y = |v: f64| top + (v1 - v.log10()) / (v1 - v0) * (h - top - bottom);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" role=\"img\" aria-label=\"loss curve\">\n<rect x=\"{left}\" y=\"{top}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#999\"/>\n",
        w - left - right,
        h - top - bottom
    );
    for decade in (v0 as i32)..=(v1 as i32) {
        let yy = y(10f64.powi(decade));
        let _ = writeln!(
            svg,
            "<line x1=\"{left}\" x2=\"{}\" y1=\"{yy:.1}\" y2=\"{yy:.1}\" stroke=\"#eee\"/><text x=\"{}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"end\">1e{decade}</text>",
            w - right,
            left - 4.0,
            yy + 4.0
        );
    }
    let _ = writeln!(
        svg,
        "<text x=\"{left}\" y=\"{}\" font-size=\"11\">{}</text><text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"end\">iteration {}</text>",
        h - 10.0,
        i0,
        w - right,
        h - 10.0,
        i1
    );
    for (k, (term, colour, points)) in series.iter().enumerate() {
        let path: Vec<String> = points
            .iter()
            .map(|&(i, v)| format!("{:.1},{:.1}", x(i), y(v)))
            .collect();
        let _ = writeln!(
            svg,
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" points=\"{}\"/><text x=\"{}\" y=\"{}\" font-size=\"12\" fill=\"{colour}\">{term}</text>",
            path.join(" "),
            w - right + 8.0,
            top + 14.0 + 16.0 * k as f64
        );
    }
    svg.push_str("</svg>\n");
    Some(svg)
}

fn loss_section(metrics: Option<&Value>) -> String {
    let mut html = String::from("<h2>Loss curve</h2>\n");
    let curve = metrics
        .and_then(|m| m.get("loss_curve"))
        .and_then(Value::as_array);
    match curve.and_then(|c| loss_curve_svg(c)) {
        Some(svg) => html.push_str(&svg),
        None => html.push_str(&not_available("metrics.json loss_curve")),
    }
    html
}

fn metrics_section(metrics: Option<&Value>) -> String {
    let mut html = String::from("<h2>Metrics and timings</h2>\n");
    let Some(metrics) = metrics else {
        html.push_str(&not_available("recon/metrics.json"));
        return html;
    };
    // Stage timings, with bars relative to the longest.
    let stages: Vec<(String, f64)> = metrics
        .get("stages")
        .and_then(Value::as_array)
        .map(|stages| {
            stages
                .iter()
                .filter_map(|s| {
                    Some((
                        s.get("name")?.as_str()?.to_string(),
                        s.get("seconds")?.as_f64()?,
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    if stages.is_empty() {
        html.push_str(&not_available("stage timings"));
    } else {
        let longest = stages.iter().map(|s| s.1).fold(0.0, f64::max).max(1e-9);
        let total: f64 = stages.iter().map(|s| s.1).sum();
        html.push_str("<table>\n<tr><th>stage</th><th>seconds</th><th></th></tr>\n");
        for (name, seconds) in &stages {
            let _ = writeln!(
                html,
                "<tr><td>{}</td><td>{seconds:.1}</td><td><span class=\"bar\" style=\"width:{:.0}px\"></span></td></tr>",
                escape(name),
                200.0 * seconds / longest
            );
        }
        let _ = writeln!(
            html,
            "<tr><th>total</th><th>{total:.1}</th><th></th></tr>\n</table>"
        );
    }
    for (section, title) in [
        ("input", "input"),
        ("priors", "priors"),
        ("mesh", "mesh"),
        ("evaluation", "evaluation (against ground truth)"),
    ] {
        let rows = flatten(metrics.get(section));
        let _ = writeln!(html, "<h3>{}</h3>", escape(title));
        if rows.is_empty() {
            html.push_str(&not_available(&format!("metrics.json {section}")));
        } else {
            html.push_str(&table(&["", ""], &rows, false));
        }
    }
    html
}

/// A JSON object's leaves as (dotted key, value) rows.
fn flatten(value: Option<&Value>) -> Vec<Vec<String>> {
    fn walk(prefix: &str, value: &Value, rows: &mut Vec<Vec<String>>) {
        match value {
            Value::Object(map) => {
                for (key, inner) in map {
                    let name = match prefix.is_empty() {
                        true => key.clone(),
                        false => format!("{prefix} {key}"),
                    };
                    walk(&name, inner, rows);
                }
            }
            leaf => rows.push(vec![prefix.to_string(), show(leaf)]),
        }
    }
    let mut rows = Vec::new();
    if let Some(value) = value {
        walk("", value, &mut rows);
    }
    rows
}

// ---- calibration, warnings ----

fn calibration_section(scan_dir: &Path) -> String {
    let mut html = String::from("<h2>Calibration</h2>\n");
    let path = scan_dir.join(reconstruction::scan::CALIBRATION);
    let file = match calibration::file::CalibrationFile::load(&path) {
        Ok(file) => file,
        Err(e) => {
            html.push_str(&not_available(&format!(
                "the scan's calibration.toml ({e})"
            )));
            return html;
        }
    };
    let optional = |v: Option<f64>, unit: &str| {
        v.map_or("not measured".to_string(), |v| format!("{v:.3} {unit}"))
    };
    let camera = &file.camera.model;
    let mut rows = vec![
        vec!["source".to_string(), file.source.clone()],
        vec!["created".to_string(), file.created.clone()],
        vec![
            "camera".to_string(),
            format!(
                "{}×{} px, f = {:.1}/{:.1} px, reprojection RMS {}",
                camera.width,
                camera.height,
                camera.intrinsics.fx,
                camera.intrinsics.fy,
                optional(file.camera.rms_px, "px")
            ),
        ],
    ];
    rows.push(vec![
        "turntable".to_string(),
        match &file.turntable {
            Some(t) => format!("axis fitted, RMS {}", optional(t.rms_deg, "°")),
            None => "not calibrated".to_string(),
        },
    ]);
    rows.push(vec![
        "lights".to_string(),
        match &file.lights {
            Some(l) => format!(
                "{} lights ({:?}), direction error {}",
                l.lights.len(),
                l.kind,
                optional(l.direction_error_deg, "°")
            ),
            None => "not calibrated".to_string(),
        },
    ]);
    html.push_str(&table(&["", ""], &rows, false));
    if file.history.is_empty() {
        html.push_str(&not_available("calibration history"));
    } else {
        let history: Vec<Vec<String>> = file
            .history
            .iter()
            .map(|r| {
                vec![
                    r.section.clone(),
                    r.created.clone(),
                    r.method.clone(),
                    r.quality.clone(),
                ]
            })
            .collect();
        html.push_str("<h3>History</h3>\n");
        html.push_str(&table(
            &["section", "created", "method", "quality"],
            &history,
            true,
        ));
    }
    html
}

fn warnings_section(scan_dir: &Path, manifest: Option<&crate::store::ScanManifest>) -> String {
    let mut html = String::from("<h2>Scan warnings</h2>\n");
    let mut warnings: Vec<String> = Vec::new();
    match manifest {
        None => warnings.push("scan.toml cannot be read".into()),
        Some(m) if m.state != ScanState::Complete => warnings.push(format!(
            "the scan is not complete (state {:?}): `rig scan --resume {}`",
            m.state,
            scan_dir.display()
        )),
        Some(_) => {}
    }
    match inspect(scan_dir) {
        Ok(inspection) => {
            let count = inspection.problems.len();
            warnings.extend(
                inspection
                    .problems
                    .iter()
                    .take(MAX_PROBLEMS_LISTED)
                    .map(|p| p.to_string()),
            );
            if count > MAX_PROBLEMS_LISTED {
                warnings.push(format!(
                    "… and {} more (rig verify lists them all)",
                    count - MAX_PROBLEMS_LISTED
                ));
            }
        }
        Err(e) => warnings.push(format!("cannot verify the scan: {e:#}")),
    }
    for piece in ["mesh.ply", "metrics.json"] {
        if !scan_dir.join("recon").join(piece).exists() {
            warnings.push(format!(
                "recon/{piece} is missing: the reconstruction did not finish"
            ));
        }
    }
    if warnings.is_empty() {
        html.push_str("<p>None: every frame is committed and matches its checksum.</p>\n");
    } else {
        html.push_str("<ul class=\"warn\">\n");
        for warning in warnings {
            let _ = writeln!(html, "<li>{}</li>", escape(&warning));
        }
        html.push_str("</ul>\n");
    }
    html
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (input, expected) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(input.as_bytes()), expected, "{input:?}");
        }
    }

    #[test]
    fn html_is_escaped() {
        assert_eq!(
            escape("<a href=\"x\">&'"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;"
        );
    }

    #[test]
    fn the_loss_curve_plots_each_term_present() {
        let curve: Vec<Value> = serde_json::from_str(
            r#"[{"iter":0,"total":1.0,"ps":0.2},{"iter":10,"total":0.1,"ps":0.02},{"iter":20,"total":0.05}]"#,
        )
        .unwrap();
        let svg = loss_curve_svg(&curve).unwrap();
        assert_eq!(svg.matches("<polyline").count(), 2, "{svg}");
        assert!(svg.contains(">total<") && svg.contains(">ps<") && !svg.contains(">mvs<"));
        assert!(loss_curve_svg(&curve[..1]).is_none());
    }
}
