//! nokhwa's frame formats: which one a camera streams ([`choose_format`]) and which of the
//! shared converters of [`crate::pixel`] turns its frames into 16-bit samples (`convert`).

use crate::pixel::{
    ChannelOrder, PixelFormat, mjpeg_luma_to_linear16, rgb8_to_linear16, to_linear16,
};
use nokhwa::utils::{CameraFormat, FrameFormat};
use std::fmt;

/// One format a camera offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NokhwaFormat {
    /// nokhwa's frame format.
    pub frame_format: FrameFormat,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Frames per second.
    pub frame_rate: u32,
}

impl NokhwaFormat {
    pub(super) fn of(format: &CameraFormat) -> Self {
        Self {
            frame_format: format.format(),
            width: format.width(),
            height: format.height(),
            frame_rate: format.frame_rate(),
        }
    }

    pub(super) fn camera_format(&self) -> CameraFormat {
        CameraFormat::new_from(self.width, self.height, self.frame_format, self.frame_rate)
    }

    /// Samples per pixel of the frames this backend makes from the format.
    pub fn channels(&self) -> u8 {
        match self.frame_format {
            FrameFormat::RAWRGB | FrameFormat::RAWBGR => 3,
            _ => 1,
        }
    }
}

impl fmt::Display for NokhwaFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {}×{} @ {} fps",
            self.frame_format, self.width, self.height, self.frame_rate
        )
    }
}

/// nokhwa's frame formats, most preferred first. All are 8-bit, so the order is by how little
/// the camera processed them: mono, then full-resolution luma (YUYV, NV12), then RGB, then
/// lossy MJPEG.
pub const FORMAT_PREFERENCE: [FrameFormat; 6] = [
    FrameFormat::GRAY,
    FrameFormat::YUYV,
    FrameFormat::NV12,
    FrameFormat::RAWRGB,
    FrameFormat::RAWBGR,
    FrameFormat::MJPEG,
];

/// The format to use: the most preferred frame format offered at `size` (or, without a size,
/// the most preferred one at its largest size), at `frame_rate` if given, else its highest.
pub fn choose_format(
    offered: &[NokhwaFormat],
    size: Option<(u32, u32)>,
    frame_rate: Option<u32>,
) -> Option<NokhwaFormat> {
    let area = |f: &NokhwaFormat| f.width as u64 * f.height as u64;
    FORMAT_PREFERENCE.into_iter().find_map(|frame_format| {
        let of_format = offered.iter().filter(|f| f.frame_format == frame_format);
        let at_size: Vec<&NokhwaFormat> = match size {
            Some(size) => of_format.filter(|f| (f.width, f.height) == size).collect(),
            None => {
                let formats: Vec<&NokhwaFormat> = of_format.collect();
                let largest = formats.iter().map(|f| area(f)).max()?;
                let widest = formats
                    .iter()
                    .filter(|f| area(f) == largest)
                    .map(|f| f.width)
                    .max()?;
                formats
                    .into_iter()
                    .filter(|f| area(f) == largest && f.width == widest)
                    .collect()
            }
        };
        match frame_rate {
            Some(fps) => at_size.into_iter().find(|f| f.frame_rate == fps),
            None => at_size.into_iter().max_by_key(|f| f.frame_rate),
        }
        .copied()
    })
}

/// Converts one frame of `format` to 16-bit samples, [`NokhwaFormat::channels`] per pixel,
/// with the shared converters of [`crate::pixel`] (8-bit `v` becomes `v << 8`, 255 becomes
/// `u16::MAX`).
pub(crate) fn convert(format: &NokhwaFormat, data: &[u8]) -> Result<Vec<u16>, String> {
    let (width, height) = (format.width, format.height);
    let converted = match format.frame_format {
        FrameFormat::GRAY => to_linear16(PixelFormat::Grey, width, height, 0, data),
        FrameFormat::YUYV => to_linear16(PixelFormat::Yuyv, width, height, 0, data),
        // NV12 starts with its full-resolution luma plane.
        FrameFormat::NV12 => to_linear16(PixelFormat::Grey, width, height, 0, data),
        FrameFormat::RAWRGB => rgb8_to_linear16(ChannelOrder::Rgb, width, height, data),
        FrameFormat::RAWBGR => rgb8_to_linear16(ChannelOrder::Bgr, width, height, data),
        FrameFormat::MJPEG => mjpeg_luma_to_linear16(width, height, data),
    };
    converted.map_err(|e| e.to_string())
}
