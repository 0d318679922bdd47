//! Writing normal maps: `normals.png` as DiLiGenT does (16-bit RGB, each component n of the
//! normal in DiLiGenT's frame — x right, y up, z toward the camera — stored as (n+1)/2·65535,
//! zero outside the mask) and `.npy` arrays (H×W×3 `f32`, the same frame).

use crate::files::write_atomically;
use anyhow::{Context, Result};
use image::{ImageBuffer, Rgb};
use std::path::Path;

/// An OpenCV-frame normal in DiLiGenT's frame (y and z flipped).
fn to_diligent(n: &[f32; 3]) -> [f32; 3] {
    [n[0], -n[1], -n[2]]
}

/// Writes `normals` (OpenCV camera frame, zero where unknown) as a DiLiGenT normal PNG.
pub fn write_normal_png(path: &Path, width: u32, height: u32, normals: &[[f32; 3]]) -> Result<()> {
    let encode = |v: f32| (((v + 1.0) / 2.0).clamp(0.0, 1.0) * 65535.0).round() as u16;
    let data: Vec<u16> = normals
        .iter()
        .flat_map(|n| match *n == [0.0; 3] {
            true => [0; 3],
            false => to_diligent(n).map(encode),
        })
        .collect();
    let image: ImageBuffer<Rgb<u16>, Vec<u16>> =
        ImageBuffer::from_raw(width, height, data).context("normal map size mismatch")?;
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .context("encoding the normal map")?;
    write_atomically(path, &bytes)
}

/// Writes `normals` as an H×W×3 `.npy` in DiLiGenT's frame.
pub fn write_normal_npy(path: &Path, width: u32, height: u32, normals: &[[f32; 3]]) -> Result<()> {
    let data: Vec<f32> = normals.iter().flat_map(to_diligent).collect();
    formats::npy::write_f32(path, &[height as usize, width as usize, 3], &data)
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads a normal PNG written by [`write_normal_png`] back as OpenCV-frame normals.
pub fn read_normal_png(path: &Path) -> Result<(u32, u32, Vec<[f32; 3]>)> {
    let image = image::open(path)
        .with_context(|| format!("cannot read {}", path.display()))?
        .to_rgb16();
    let (width, height) = image.dimensions();
    let normals = image
        .pixels()
        .map(|p| match p.0 == [0; 3] {
            true => [0.0; 3],
            false => to_diligent(&p.0.map(|v| v as f32 / 65535.0 * 2.0 - 1.0)),
        })
        .collect();
    Ok((width, height, normals))
}

/// Writes a 0–1 confidence map as a 16-bit greyscale PNG (65535 ≙ 1).
pub fn write_unit_png(path: &Path, width: u32, height: u32, confidence: &[f32]) -> Result<()> {
    let data: Vec<u16> = confidence
        .iter()
        .map(|c| (c.clamp(0.0, 1.0) * 65535.0).round() as u16)
        .collect();
    let image: ImageBuffer<image::Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(width, height, data)
        .with_context(|| format!("{}: confidence map size mismatch", path.display()))?;
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .with_context(|| format!("encoding {}", path.display()))?;
    write_atomically(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_normal_png_round_trips_in_the_diligent_frame() {
        let dir = std::env::temp_dir().join(format!("normals-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("n.png");
        let n = [0.6f32, -0.0, -0.8];
        write_normal_png(&path, 2, 1, &[n, [0.0; 3]]).unwrap();
        // Camera-facing (OpenCV z < 0) is DiLiGenT z > 0: the blue channel is above half.
        let raw = image::open(&path).unwrap().to_rgb16();
        assert!(
            raw.get_pixel(0, 0).0[2] > 58000,
            "{:?}",
            raw.get_pixel(0, 0)
        );
        assert_eq!(raw.get_pixel(1, 0).0, [0; 3]);
        let (w, h, back) = read_normal_png(&path).unwrap();
        assert_eq!((w, h), (2, 1));
        for k in 0..3 {
            assert!((back[0][k] - n[k]).abs() < 1e-4, "{back:?}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
