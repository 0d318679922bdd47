//! 16-bit linear PNG frames (gray or RGB, never gamma-encoded: how the scan store and the
//! DiLiGenT layouts keep their images) and 8-bit masks.

use image::{ImageBuffer, ImageEncoder, Luma};
use std::path::{Path, PathBuf};

/// Why a PNG could not be read, encoded or written.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// A file failed to decode or to be written.
    #[error("image {path}: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The codec's complaint.
        source: image::ImageError,
    },
    /// The samples do not make a storable frame.
    #[error("{0}")]
    Invalid(String),
    /// The encoder failed.
    #[error(transparent)]
    Encode(#[from] image::ImageError),
}

/// Reads a 16-bit PNG (gray or RGB) as mono samples.
pub fn read_mono16(path: &Path) -> Result<(u32, u32, Vec<u16>), PngError> {
    let image = image::open(path).map_err(|source| PngError::Image {
        path: path.to_path_buf(),
        source,
    })?;
    let (w, h) = (image.width(), image.height());
    Ok((w, h, to_mono16(&image)))
}

/// Decodes an image from `source` (`path` names it in errors) after checking the size its
/// header claims against the `width`×`height` the caller expects, so a damaged or foreign file
/// is refused after reading its header only, before its pixels are allocated; the decoder is
/// then held to that size too. `source` is rewound between the two reads.
pub fn decode_sized<R: std::io::BufRead + std::io::Seek>(
    mut source: R,
    path: &Path,
    width: u32,
    height: u32,
) -> Result<image::DynamicImage, PngError> {
    let image_error = |source| PngError::Image {
        path: path.to_path_buf(),
        source,
    };
    let io_error = |e| image_error(image::ImageError::IoError(e));
    let claimed = image::ImageReader::new(&mut source)
        .with_guessed_format()
        .map_err(io_error)?
        .into_dimensions()
        .map_err(image_error)?;
    if claimed != (width, height) {
        return Err(PngError::Invalid(format!(
            "{}: its header says {}×{}; the expected size is {width}×{height}",
            path.display(),
            claimed.0,
            claimed.1
        )));
    }
    source.rewind().map_err(io_error)?;
    let mut reader = image::ImageReader::new(source)
        .with_guessed_format()
        .map_err(io_error)?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    reader.limits(limits);
    reader.decode().map_err(image_error)
}

/// An image's samples as 16-bit mono: a colour image's channels averaged (as DiLiGenT's RGB
/// images are used), row-major.
pub fn to_mono16(image: &image::DynamicImage) -> Vec<u16> {
    image
        .to_rgb16()
        .pixels()
        .map(|p| ((p.0[0] as u32 + p.0[1] as u32 + p.0[2] as u32 + 1) / 3) as u16)
        .collect()
}

/// 16-bit grayscale PNG, fast compression (frames are noisy; stronger compression buys little
/// and costs the capture throughput).
pub fn encode_png16(width: u32, height: u32, samples: &[u16]) -> Result<Vec<u8>, PngError> {
    encode_png16_channels(width, height, 1, samples)
}

/// 16-bit PNG of a mono (`channels` 1) or interleaved RGB (`channels` 3) frame — a colour
/// camera's frames are stored as 16-bit RGB; [`to_mono16`] reads them as the mean of the
/// channels, as DiLiGenT's RGB images are used.
pub fn encode_png16_channels(
    width: u32,
    height: u32,
    channels: u8,
    samples: &[u16],
) -> Result<Vec<u8>, PngError> {
    let colour = match channels {
        1 => image::ExtendedColorType::L16,
        3 => image::ExtendedColorType::Rgb16,
        n => {
            return Err(PngError::Invalid(format!(
                "a frame of {n} channels cannot be stored (1 or 3)"
            )));
        }
    };
    if samples.len() != (width * height) as usize * channels as usize {
        return Err(PngError::Invalid(format!(
            "{} samples for a {width}×{height} frame of {channels} channel(s)",
            samples.len()
        )));
    }
    let mut bytes = Vec::with_capacity(samples.len() * 2 + 1024);
    // The encoder takes native-endian samples and writes PNG's big-endian itself.
    let native: Vec<u8> = samples.iter().flat_map(|s| s.to_ne_bytes()).collect();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut bytes,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(&native, width, height, colour)?;
    Ok(bytes)
}

/// Writes an 8-bit mask PNG (255 inside).
pub fn write_mask_png(path: &Path, width: u32, height: u32, mask: &[bool]) -> Result<(), PngError> {
    let image: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_raw(
        width,
        height,
        mask.iter().map(|&m| if m { 255 } else { 0 }).collect(),
    )
    .ok_or_else(|| PngError::Invalid("mask size does not match the image".into()))?;
    image.save(path).map_err(|source| PngError::Image {
        path: path.to_path_buf(),
        source,
    })
}
