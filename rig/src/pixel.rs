//! Pixel formats of every camera backend (V4L2 four-character codes through [`V4l2Format`],
//! nokhwa's and GenICam's through the sample layouts of [`PixelFormat`]), their order of
//! preference, and their conversion to linear 16-bit (Bayer demosaiced to RGB, packed 8-bit
//! colour reordered to RGB, motion JPEG decoded to its luma). Every conversion of a camera's
//! bytes to samples lives here; the backends only say which one a frame needs.
//!
//! Pure functions on byte slices: no device involved, so every format is tested here.
//!
//! Scaling: an N-bit sample `v` becomes `v << (16 − N)` (left-justified, so the full scale of
//! every format spans the 16-bit range and values stay proportional to light). The one
//! exception is the sensor's ceiling `2^N − 1`, which becomes `u16::MAX`: a saturated pixel must
//! read as clipped to [`crate::Frame::has_clipped`] (which the sequencer's auto-exposure relies
//! on), and a clipped pixel carries no linear value anyway.

use std::fmt;

/// The layout of a format's samples, which [`to_linear16`] converts to linear 16-bit: V4L2's
/// mono formats, and the layout of the mosaic of a raw Bayer one ([`V4l2Format`], GenICam's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// `Y16 `: 16-bit mono, little-endian.
    Y16,
    /// `Y12 `: 12-bit mono in the low bits of little-endian 16-bit words.
    Y12,
    /// `Y12P`: 12-bit mono, MIPI CSI-2 packed (2 pixels in 3 bytes).
    Y12Packed,
    /// `Y10 `: 10-bit mono in the low bits of little-endian 16-bit words.
    Y10,
    /// `Y10P`: 10-bit mono, MIPI CSI-2 packed (4 pixels in 5 bytes).
    Y10Packed,
    /// `GREY`: 8-bit mono. Often gamma-encoded on UVC webcams.
    Grey,
    /// `YUYV`: 4:2:2 luma/chroma; only the luma is kept. Almost always gamma-encoded.
    Yuyv,
}

impl PixelFormat {
    /// Every supported format, most preferred first: deepest first, unpacked before packed at
    /// the same depth (cheaper to convert), 8-bit formats last.
    pub const PREFERENCE: [PixelFormat; 7] = [
        PixelFormat::Y16,
        PixelFormat::Y12,
        PixelFormat::Y12Packed,
        PixelFormat::Y10,
        PixelFormat::Y10Packed,
        PixelFormat::Grey,
        PixelFormat::Yuyv,
    ];

    /// The V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Y16 => *b"Y16 ",
            PixelFormat::Y12 => *b"Y12 ",
            PixelFormat::Y12Packed => *b"Y12P",
            PixelFormat::Y10 => *b"Y10 ",
            PixelFormat::Y10Packed => *b"Y10P",
            PixelFormat::Grey => *b"GREY",
            PixelFormat::Yuyv => *b"YUYV",
        }
    }

    /// The format of a four-character code, if this backend can convert it.
    pub fn from_fourcc(fourcc: [u8; 4]) -> Option<Self> {
        Self::PREFERENCE
            .into_iter()
            .find(|format| format.fourcc() == fourcc)
    }

    /// Bits per sample the sensor delivers.
    pub fn bits(self) -> u32 {
        match self {
            PixelFormat::Y16 => 16,
            PixelFormat::Y12 | PixelFormat::Y12Packed => 12,
            PixelFormat::Y10 | PixelFormat::Y10Packed => 10,
            PixelFormat::Grey | PixelFormat::Yuyv => 8,
        }
    }

    /// Whether the format is usually gamma-encoded (8-bit formats of UVC webcams), which
    /// photometric stereo cannot use: its shading is then not proportional to light.
    pub fn may_be_gamma_encoded(self) -> bool {
        matches!(self, PixelFormat::Grey | PixelFormat::Yuyv)
    }

    /// Bytes one row of `width` pixels occupies without padding.
    ///
    /// A packed row whose width is not a multiple of the group size ends in a partial group:
    /// its pixels' high bytes, then one byte of their low bits.
    pub fn min_row_bytes(self, width: u32) -> usize {
        let width = width as usize;
        match self {
            PixelFormat::Y16 | PixelFormat::Y12 | PixelFormat::Y10 => 2 * width,
            PixelFormat::Y12Packed => width / 2 * 3 + if width % 2 == 1 { 2 } else { 0 },
            PixelFormat::Y10Packed => {
                let rest = width % 4;
                width / 4 * 5 + if rest > 0 { rest + 1 } else { 0 }
            }
            PixelFormat::Grey => width,
            PixelFormat::Yuyv => width.div_ceil(2) * 4,
        }
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&fourcc_to_string(self.fourcc()))
    }
}

/// A four-character code as text (non-printable bytes as `?`).
pub fn fourcc_to_string(fourcc: [u8; 4]) -> String {
    fourcc
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            }
        })
        .collect()
}

/// A V4L2 format this crate converts: the layout of its samples and, for raw Bayer, the colour
/// filter. The bit depth of a 16-bit container comes from the format (`Y10 `, `BG10`: 10 bits,
/// right-justified; `Y16 `, `BYR2`: 16), never assumed, so 10- and 12-bit data reach full scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct V4l2Format {
    /// The four-character code.
    pub fourcc: [u8; 4],
    /// How the samples are laid out (a raw Bayer format's are those of the mono format of its
    /// depth and packing).
    pub layout: PixelFormat,
    /// The colour filter, for raw Bayer formats.
    pub bayer: Option<BayerPattern>,
}

impl V4l2Format {
    /// Every V4L2 format converted, most preferred first: deepest first; at one depth mono
    /// before Bayer, unpacked before packed; the 8-bit ones last, and the luma of `YUYV`
    /// (gamma-encoded) after raw 8-bit Bayer (linear).
    pub const PREFERENCE: [V4l2Format; 31] = {
        use BayerPattern::{Bggr, Gbrg, Grbg, Rggb};
        use PixelFormat::{Grey, Y10, Y10Packed, Y12, Y12Packed, Y16, Yuyv};
        const fn f(
            fourcc: &[u8; 4],
            layout: PixelFormat,
            bayer: Option<BayerPattern>,
        ) -> V4l2Format {
            V4l2Format {
                fourcc: *fourcc,
                layout,
                bayer,
            }
        }
        [
            f(b"Y16 ", Y16, None),
            f(b"BYR2", Y16, Some(Bggr)),
            f(b"GB16", Y16, Some(Gbrg)),
            f(b"GR16", Y16, Some(Grbg)),
            f(b"RG16", Y16, Some(Rggb)),
            f(b"Y12 ", Y12, None),
            f(b"Y12P", Y12Packed, None),
            f(b"BG12", Y12, Some(Bggr)),
            f(b"GB12", Y12, Some(Gbrg)),
            f(b"BA12", Y12, Some(Grbg)),
            f(b"RG12", Y12, Some(Rggb)),
            f(b"pBCC", Y12Packed, Some(Bggr)),
            f(b"pGCC", Y12Packed, Some(Gbrg)),
            f(b"pgCC", Y12Packed, Some(Grbg)),
            f(b"pRCC", Y12Packed, Some(Rggb)),
            f(b"Y10 ", Y10, None),
            f(b"Y10P", Y10Packed, None),
            f(b"BG10", Y10, Some(Bggr)),
            f(b"GB10", Y10, Some(Gbrg)),
            f(b"BA10", Y10, Some(Grbg)),
            f(b"RG10", Y10, Some(Rggb)),
            f(b"pBAA", Y10Packed, Some(Bggr)),
            f(b"pGAA", Y10Packed, Some(Gbrg)),
            f(b"pgAA", Y10Packed, Some(Grbg)),
            f(b"pRAA", Y10Packed, Some(Rggb)),
            f(b"GREY", Grey, None),
            f(b"BA81", Grey, Some(Bggr)),
            f(b"GBRG", Grey, Some(Gbrg)),
            f(b"GRBG", Grey, Some(Grbg)),
            f(b"RGGB", Grey, Some(Rggb)),
            f(b"YUYV", Yuyv, None),
        ]
    };

    /// The format of a four-character code, if it is converted.
    pub fn from_fourcc(fourcc: [u8; 4]) -> Option<Self> {
        Self::PREFERENCE.into_iter().find(|f| f.fourcc == fourcc)
    }

    /// Bits per sample the sensor delivers (of a 16-bit container: those it fills).
    pub fn bits(self) -> u32 {
        self.layout.bits()
    }

    /// Samples per pixel of the converted frame: 3 for Bayer (demosaiced), else 1.
    pub fn channels(self) -> u8 {
        if self.bayer.is_some() { 3 } else { 1 }
    }

    /// Whether the format is usually gamma-encoded: `GREY` and `YUYV` of UVC webcams. Raw
    /// Bayer comes straight off the sensor, so it is linear at any depth.
    pub fn may_be_gamma_encoded(self) -> bool {
        self.bayer.is_none() && self.layout.may_be_gamma_encoded()
    }

    /// Converts one buffer to linear 16-bit samples, as [`to_linear_channels`] does.
    pub fn convert(
        self,
        width: u32,
        height: u32,
        stride: usize,
        data: &[u8],
    ) -> Result<(u8, Vec<u16>), ConvertError> {
        to_linear_channels(self.layout, self.bayer, width, height, stride, data)
    }
}

impl fmt::Display for V4l2Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&fourcc_to_string(self.fourcc))
    }
}

/// The most preferred convertible format among those a V4L2 device offers.
pub fn choose_format(offered: &[[u8; 4]]) -> Option<V4l2Format> {
    V4l2Format::PREFERENCE
        .into_iter()
        .find(|format| offered.contains(&format.fourcc))
}

/// Why a buffer could not be converted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    /// The driver's bytes per line are fewer than a row needs.
    #[error("{stride} bytes per line are fewer than the {needed} a row of {width} pixels needs")]
    StrideTooSmall {
        /// Bytes per line.
        stride: usize,
        /// Bytes a row needs.
        needed: usize,
        /// Width, pixels.
        width: u32,
    },
    /// The buffer holds fewer bytes than the image (a truncated frame).
    #[error("the buffer holds {got} bytes, the image needs {needed}")]
    Short {
        /// Bytes in the buffer.
        got: usize,
        /// Bytes needed.
        needed: usize,
    },
    /// A compressed (motion-JPEG) frame did not decode, or decoded to another size.
    #[error("{message}")]
    Jpeg {
        /// What the decoder said, or the size mismatch.
        message: String,
    },
}

/// Converts one image to linear 16-bit mono samples, row-major, `width × height` of them.
///
/// `stride` is the driver's bytes per line (`bytesperline`); 0 means rows are not padded. The
/// last row may end without its padding.
pub fn to_linear16(
    format: PixelFormat,
    width: u32,
    height: u32,
    stride: usize,
    data: &[u8],
) -> Result<Vec<u16>, ConvertError> {
    let row_bytes = format.min_row_bytes(width);
    let stride = if stride == 0 { row_bytes } else { stride };
    if stride < row_bytes {
        return Err(ConvertError::StrideTooSmall {
            stride,
            needed: row_bytes,
            width,
        });
    }
    let needed = match height {
        0 => 0,
        h => stride * (h as usize - 1) + row_bytes,
    };
    if data.len() < needed {
        return Err(ConvertError::Short {
            got: data.len(),
            needed,
        });
    }
    let mut out = Vec::with_capacity(width as usize * height as usize);
    for y in 0..height as usize {
        // In range: `data` holds `needed` bytes, checked above, and the last row ends there.
        let row = &data[y * stride..y * stride + row_bytes];
        convert_row(format, width as usize, row, &mut out);
    }
    Ok(out)
}

/// Converts one image to linear 16-bit samples with their channel count: mono as one channel,
/// a raw Bayer mosaic (`bayer`) demosaiced to interleaved RGB ([`demosaic_bilinear`]). `layout`
/// is the layout of the samples (of the mosaic, for Bayer), as for [`to_linear16`].
pub fn to_linear_channels(
    layout: PixelFormat,
    bayer: Option<BayerPattern>,
    width: u32,
    height: u32,
    stride: usize,
    data: &[u8],
) -> Result<(u8, Vec<u16>), ConvertError> {
    let samples = to_linear16(layout, width, height, stride, data)?;
    Ok(match bayer {
        Some(pattern) => (3, demosaic_bilinear(pattern, width, height, &samples)),
        None => (1, samples),
    })
}

/// The order of the samples of packed 8-bit colour (nokhwa's `RAWRGB`, `RAWBGR`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelOrder {
    /// Red, green, blue.
    Rgb,
    /// Blue, green, red: swapped to RGB on conversion.
    Bgr,
}

/// Converts packed 8-bit colour to linear 16-bit interleaved RGB, `width × height × 3` samples.
/// Packed 8-bit colour is 8-bit mono three times as wide, so it scales as [`to_linear16`] does.
pub fn rgb8_to_linear16(
    order: ChannelOrder,
    width: u32,
    height: u32,
    data: &[u8],
) -> Result<Vec<u16>, ConvertError> {
    let mut samples = to_linear16(PixelFormat::Grey, width * 3, height, 0, data)?;
    if order == ChannelOrder::Bgr {
        samples.chunks_exact_mut(3).for_each(|bgr| bgr.swap(0, 2));
    }
    Ok(samples)
}

/// Decodes a motion-JPEG frame to linear 16-bit mono samples of its luma, scaled as 8-bit
/// [`PixelFormat::Grey`]; a frame of another size than `width × height` is refused.
#[cfg(feature = "nokhwa")]
pub fn mjpeg_luma_to_linear16(
    width: u32,
    height: u32,
    data: &[u8],
) -> Result<Vec<u16>, ConvertError> {
    let luma =
        decode_jpeg_luma(data, width, height).map_err(|message| ConvertError::Jpeg { message })?;
    to_linear16(PixelFormat::Grey, width, height, 0, &luma)
}

/// An `APP0` segment tagged `AVI1`: the mark of a motion-JPEG frame, for which the decoder
/// supplies the standard Huffman tables (ITU T.81 K.3) that such frames omit.
#[cfg(feature = "nokhwa")]
const AVI1_APP0: [u8; 9] = [0xff, 0xe0, 0x00, 0x07, b'A', b'V', b'I', b'1', 0x00];

/// Whether a JPEG defines Huffman tables (a `DHT` segment) before its first scan.
#[cfg(feature = "nokhwa")]
pub(crate) fn has_huffman_tables(jpeg: &[u8]) -> bool {
    const DHT: u8 = 0xc4;
    const SOS: u8 = 0xda;
    let mut at = 2;
    while let [0xff, marker, high, low, ..] = jpeg[at.min(jpeg.len())..] {
        match marker {
            DHT => return true,
            SOS => return false,
            _ => at += 2 + u16::from_be_bytes([high, low]) as usize,
        }
    }
    false
}

/// The luma plane of a JPEG frame. UVC MJPEG frames often omit their Huffman tables and the
/// `AVI1` mark that would tell the decoder to use the standard ones: such a frame gets the mark.
#[cfg(feature = "nokhwa")]
fn decode_jpeg_luma(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, String> {
    use zune_jpeg::JpegDecoder;
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let marked;
    let data = if data.len() > 2 && !has_huffman_tables(data) {
        marked = [&data[..2], &AVI1_APP0[..], &data[2..]].concat();
        &marked[..]
    } else {
        data
    };
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(data), options);
    let luma = decoder
        .decode()
        .map_err(|e| format!("cannot decode an MJPEG frame: {e}"))?;
    let info = decoder.info().ok_or("an MJPEG frame without a header")?;
    if (info.width as u32, info.height as u32) != (width, height) {
        return Err(format!(
            "an MJPEG frame of {}×{} in a {width}×{height} stream",
            info.width, info.height
        ));
    }
    Ok(luma)
}

/// An N-bit sample as a linear 16-bit one: left-justified, the ceiling to `u16::MAX`.
fn scale(value: u16, bits: u32) -> u16 {
    let ceiling = ((1u32 << bits) - 1) as u16;
    let value = value & ceiling;
    if value == ceiling {
        u16::MAX
    } else {
        value << (16 - bits)
    }
}

/// Converts one row of `width` pixels. `row` holds exactly [`PixelFormat::min_row_bytes`], so
/// the packed formats' groups index within it: a last group of `n` pixels has `n + 1` bytes
/// (Y10 packed) or 2 bytes for a lone pixel (Y12 packed).
fn convert_row(format: PixelFormat, width: usize, row: &[u8], out: &mut Vec<u16>) {
    let bits = format.bits();
    match format {
        PixelFormat::Y16 | PixelFormat::Y12 | PixelFormat::Y10 => out.extend(
            row.chunks_exact(2)
                .map(|b| scale(u16::from_le_bytes([b[0], b[1]]), bits)),
        ),
        PixelFormat::Grey => out.extend(row.iter().map(|&b| scale(b as u16, 8))),
        PixelFormat::Yuyv => out.extend(
            row.iter()
                .step_by(2)
                .take(width)
                .map(|&b| scale(b as u16, 8)),
        ),
        PixelFormat::Y10Packed => {
            // Per group of 4: the high 8 bits of each pixel, then a byte with the low 2 bits of
            // pixel i in bits 2i+1..2i.
            let mut left = width;
            for group in row.chunks(5) {
                let n = left.min(4);
                let low = group[n];
                for (i, &high) in group[..n].iter().enumerate() {
                    let value = (high as u16) << 2 | ((low >> (2 * i)) & 0b11) as u16;
                    out.push(scale(value, 10));
                }
                left -= n;
            }
        }
        PixelFormat::Y12Packed => {
            // Per pair: the high 8 bits of each pixel, then a byte with pixel 1's low 4 bits in
            // the high nibble and pixel 0's in the low one.
            let mut left = width;
            for group in row.chunks(3) {
                let n = left.min(2);
                let low = group[n];
                for (i, &high) in group[..n].iter().enumerate() {
                    let value = (high as u16) << 4 | ((low >> (4 * i)) & 0x0f) as u16;
                    out.push(scale(value, 12));
                }
                left -= n;
            }
        }
    }
}

/// The colour filter layout of a Bayer sensor, named by its top-left 2×2 block read row by row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BayerPattern {
    /// R G / G B.
    Rggb,
    /// G R / B G.
    Grbg,
    /// G B / R G.
    Gbrg,
    /// B G / G R.
    Bggr,
}

impl BayerPattern {
    /// The channel (0 red, 1 green, 2 blue) the filter at pixel (x, y) passes.
    pub fn channel_at(self, x: usize, y: usize) -> usize {
        let (even_row, odd_row) = match self {
            BayerPattern::Rggb => ([0, 1], [1, 2]),
            BayerPattern::Grbg => ([1, 0], [2, 1]),
            BayerPattern::Gbrg => ([1, 2], [0, 1]),
            BayerPattern::Bggr => ([2, 1], [1, 0]),
        };
        if y.is_multiple_of(2) {
            even_row[x % 2]
        } else {
            odd_row[x % 2]
        }
    }
}

/// Demosaics a linear 16-bit Bayer mosaic (`width × height` samples, as [`to_linear16`] gives
/// for a raw Bayer buffer) into interleaved linear RGB, `width × height × 3` samples.
///
/// Bilinear: each channel of each pixel is the mean of the samples of that colour in its 3×3
/// neighbourhood (the pixel's own, where its filter has the colour), so a uniformly lit flat
/// field stays flat and values stay proportional to light. A channel any of whose contributing
/// samples is clipped (`u16::MAX`) is clipped, so [`crate::Frame::has_clipped`] still sees it.
pub fn demosaic_bilinear(
    pattern: BayerPattern,
    width: u32,
    height: u32,
    mosaic: &[u16],
) -> Vec<u16> {
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0u16; w * h * 3];
    if mosaic.len() < w * h {
        return out;
    }
    for y in 0..h {
        for x in 0..w {
            let own = pattern.channel_at(x, y);
            for channel in 0..3 {
                let value = if channel == own {
                    mosaic[y * w + x]
                } else {
                    let (mut sum, mut count, mut clipped) = (0u32, 0u32, false);
                    for ny in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                        for nx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                            if pattern.channel_at(nx, ny) == channel {
                                let v = mosaic[ny * w + nx];
                                clipped |= v == u16::MAX;
                                sum += v as u32;
                                count += 1;
                            }
                        }
                    }
                    match count {
                        _ if clipped => u16::MAX,
                        0 => 0,
                        n => ((sum + n / 2) / n) as u16,
                    }
                };
                out[(y * w + x) * 3 + channel] = value;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flat_field_demosaics_flat_and_each_pattern_puts_its_colours_where_it_says() {
        // A scene of colour (r, g, b) seen through each pattern's filters.
        let (r, g, b) = (1000u16, 2000u16, 3000u16);
        for pattern in [
            BayerPattern::Rggb,
            BayerPattern::Grbg,
            BayerPattern::Gbrg,
            BayerPattern::Bggr,
        ] {
            let (w, h) = (6usize, 4usize);
            let mosaic: Vec<u16> = (0..w * h)
                .map(|i| [r, g, b][pattern.channel_at(i % w, i / w)])
                .collect();
            let rgb = demosaic_bilinear(pattern, w as u32, h as u32, &mosaic);
            assert_eq!(rgb.len(), w * h * 3);
            for pixel in rgb.chunks(3) {
                assert_eq!(pixel, [r, g, b], "{pattern:?}");
            }
        }
        assert_eq!(BayerPattern::Rggb.channel_at(0, 0), 0);
        assert_eq!(BayerPattern::Rggb.channel_at(1, 1), 2);
        assert_eq!(BayerPattern::Bggr.channel_at(0, 0), 2);
        assert_eq!(BayerPattern::Grbg.channel_at(1, 0), 0);
        assert_eq!(BayerPattern::Gbrg.channel_at(0, 1), 0);
    }

    #[test]
    fn a_clipped_sample_clips_the_channels_it_feeds() {
        let mut mosaic = vec![100u16; 16];
        mosaic[5] = u16::MAX; // (1, 1): blue under RGGB
        let rgb = demosaic_bilinear(BayerPattern::Rggb, 4, 4, &mosaic);
        assert_eq!(rgb[5 * 3 + 2], u16::MAX);
        assert_eq!(
            rgb[2],
            u16::MAX,
            "its neighbour (0, 0) interpolates blue from it"
        );
        assert_eq!(rgb[0], 100);
    }

    /// Packs 10-bit samples the way a MIPI sensor does (`Y10P`), the reference for unpacking.
    fn pack_y10p(row: &[u16]) -> Vec<u8> {
        let mut out = Vec::new();
        for group in row.chunks(4) {
            out.extend(group.iter().map(|&v| (v >> 2) as u8));
            out.push(
                group
                    .iter()
                    .enumerate()
                    .fold(0u8, |low, (i, &v)| low | ((v & 0b11) as u8) << (2 * i)),
            );
        }
        out
    }

    fn pack_y12p(row: &[u16]) -> Vec<u8> {
        let mut out = Vec::new();
        for group in row.chunks(2) {
            out.extend(group.iter().map(|&v| (v >> 4) as u8));
            out.push(
                group
                    .iter()
                    .enumerate()
                    .fold(0u8, |low, (i, &v)| low | ((v & 0x0f) as u8) << (4 * i)),
            );
        }
        out
    }

    fn le_words(values: &[u16]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn y16_is_taken_as_is_and_honours_the_stride() {
        // 3 × 2 pixels, 8 bytes per line (2 bytes of padding, filled with junk).
        let mut data = le_words(&[0, 1, 0xffff]);
        data.extend([0xaa, 0xbb]);
        data.extend(le_words(&[0x1234, 0x8000, 0xfffe]));
        let out = to_linear16(PixelFormat::Y16, 3, 2, 8, &data).unwrap();
        assert_eq!(out, [0, 1, 0xffff, 0x1234, 0x8000, 0xfffe]);
    }

    #[test]
    fn y12_is_left_justified_with_the_ceiling_at_full_scale() {
        // The high nibble of each word must be zero; junk there is masked off.
        let data = le_words(&[0, 1, 0x0800, 0x0ffe, 0x0fff, 0xf001]);
        let out = to_linear16(PixelFormat::Y12, 6, 1, 0, &data).unwrap();
        assert_eq!(out, [0, 16, 0x8000, 0xffe0, 0xffff, 16]);
    }

    #[test]
    fn y10_is_left_justified_with_the_ceiling_at_full_scale() {
        let data = le_words(&[0, 1, 512, 1022, 1023]);
        let out = to_linear16(PixelFormat::Y10, 5, 1, 0, &data).unwrap();
        assert_eq!(out, [0, 64, 0x8000, 1022 << 6, 0xffff]);
    }

    #[test]
    fn y10p_unpacks_a_known_group() {
        // Pixels 0x3ff, 0x000, 0x155, 0x2aa: high bytes ff 00 55 aa; low bits 11 00 01 10.
        let data = [0xff, 0x00, 0x55, 0xaa, 0b10_01_00_11];
        let out = to_linear16(PixelFormat::Y10Packed, 4, 1, 0, &data).unwrap();
        assert_eq!(out, [0xffff, 0, 0x155 << 6, 0x2aa << 6]);
    }

    #[test]
    fn y10p_round_trips_every_width_with_padded_rows() {
        for width in 1..=13u32 {
            let rows: Vec<Vec<u16>> = (0..3u16)
                .map(|y| {
                    (0..width as u16)
                        .map(|x| (x * 97 + y * 331 + 5) % 1023)
                        .collect()
                })
                .collect();
            let row_bytes = PixelFormat::Y10Packed.min_row_bytes(width);
            assert_eq!(row_bytes, pack_y10p(&rows[0]).len(), "width {width}");
            let stride = row_bytes + 3;
            let mut data = Vec::new();
            for row in &rows {
                let mut packed = pack_y10p(row);
                packed.resize(stride, 0xee);
                data.extend(packed);
            }
            // The last row may come without its padding.
            data.truncate(stride * 2 + row_bytes);
            let out = to_linear16(PixelFormat::Y10Packed, width, 3, stride, &data).unwrap();
            let expected: Vec<u16> = rows.iter().flatten().map(|&v| v << 6).collect();
            assert_eq!(out, expected, "width {width}");
        }
    }

    #[test]
    fn y12p_round_trips_odd_and_even_widths() {
        for width in 1..=7u32 {
            let row: Vec<u16> = (0..width as u16).map(|x| (x * 1237 + 3) % 4095).collect();
            let data = pack_y12p(&row);
            assert_eq!(data.len(), PixelFormat::Y12Packed.min_row_bytes(width));
            let out = to_linear16(PixelFormat::Y12Packed, width, 1, 0, &data).unwrap();
            let expected: Vec<u16> = row.iter().map(|&v| v << 4).collect();
            assert_eq!(out, expected, "width {width}");
        }
        let out = to_linear16(PixelFormat::Y12Packed, 1, 1, 0, &pack_y12p(&[4095])).unwrap();
        assert_eq!(out, [0xffff]);
    }

    #[test]
    fn grey_is_shifted_with_the_ceiling_at_full_scale_and_honours_the_stride() {
        // 3 × 2, 4 bytes per line.
        let data = [0, 1, 128, 0x99, 254, 255, 7, 0x99];
        let out = to_linear16(PixelFormat::Grey, 3, 2, 4, &data).unwrap();
        assert_eq!(out, [0, 256, 0x8000, 254 << 8, 0xffff, 7 << 8]);
    }

    #[test]
    fn yuyv_keeps_the_luma() {
        // Y0 U Y1 V | Y2 U Y3 V
        let data = [10, 200, 20, 201, 30, 202, 255, 203];
        let out = to_linear16(PixelFormat::Yuyv, 4, 1, 0, &data).unwrap();
        assert_eq!(out, [10 << 8, 20 << 8, 30 << 8, 0xffff]);
    }

    #[test]
    fn yuyv_of_odd_width_uses_whole_macropixels_and_the_stride() {
        // Width 3 needs two macropixels (8 bytes); stride 10.
        let data = [
            1, 0, 2, 0, 3, 0, 99, 0, 0xee, 0xee, //
            4, 0, 5, 0, 6, 0, 99, 0,
        ];
        let out = to_linear16(PixelFormat::Yuyv, 3, 2, 10, &data).unwrap();
        assert_eq!(out, [1 << 8, 2 << 8, 3 << 8, 4 << 8, 5 << 8, 6 << 8]);
    }

    #[test]
    fn a_short_buffer_is_refused() {
        let err = to_linear16(PixelFormat::Y16, 4, 2, 0, &[0; 15]).unwrap_err();
        assert_eq!(
            err,
            ConvertError::Short {
                got: 15,
                needed: 16
            }
        );
        // With padding the last row needs no padding, but every earlier one does.
        let err = to_linear16(PixelFormat::Grey, 4, 3, 6, &[0; 15]).unwrap_err();
        assert_eq!(
            err,
            ConvertError::Short {
                got: 15,
                needed: 16
            }
        );
        assert!(to_linear16(PixelFormat::Grey, 4, 3, 6, &[0; 16]).is_ok());
    }

    #[test]
    fn a_stride_shorter_than_a_row_is_refused() {
        let err = to_linear16(PixelFormat::Y10Packed, 8, 1, 9, &[0; 64]).unwrap_err();
        assert_eq!(
            err,
            ConvertError::StrideTooSmall {
                stride: 9,
                needed: 10,
                width: 8
            }
        );
    }

    #[test]
    fn an_empty_image_converts_to_nothing() {
        assert_eq!(to_linear16(PixelFormat::Y16, 0, 0, 0, &[]).unwrap(), []);
        assert_eq!(to_linear16(PixelFormat::Y16, 5, 0, 0, &[]).unwrap(), []);
    }

    #[test]
    fn preference_order_picks_the_deepest_convertible_format() {
        let chosen = |offered: &[[u8; 4]]| choose_format(offered).map(|f| f.to_string());
        let offered = [*b"YUYV", *b"MJPG", *b"GREY", *b"Y10P", *b"Y16 "];
        assert_eq!(chosen(&offered).as_deref(), Some("Y16 "));
        assert_eq!(
            chosen(&[*b"Y10P", *b"Y10 ", *b"GREY"]).as_deref(),
            Some("Y10 ")
        );
        assert_eq!(
            chosen(&[*b"GREY", *b"Y12P", *b"Y10 "]).as_deref(),
            Some("Y12P")
        );
        assert_eq!(chosen(&[*b"YUYV", *b"GREY"]).as_deref(), Some("GREY"));
        assert_eq!(chosen(&[*b"MJPG", *b"YUYV"]).as_deref(), Some("YUYV"));
        // A colour sensor: raw Bayer at its depth, before 8-bit and before the YUYV luma.
        assert_eq!(
            chosen(&[*b"YUYV", *b"BA81", *b"BG10"]).as_deref(),
            Some("BG10")
        );
        assert_eq!(chosen(&[*b"YUYV", *b"RGGB"]).as_deref(), Some("RGGB"));
        assert_eq!(chosen(&[*b"Y10 ", *b"RG12"]).as_deref(), Some("RG12"));
        assert_eq!(chosen(&[*b"MJPG", *b"H264", *b"RGB3"]), None);
        assert_eq!(chosen(&[]), None);
    }

    #[test]
    fn v4l2_bayer_fourccs_name_the_patterns_of_videodev2_h() {
        // videodev2.h: SBGGR*, SGBRG*, SGRBG*, SRGGB* (the 10-bit GRBG one is 'BA10', the
        // 16-bit BGGR one 'BYR2').
        let pattern = |code: &[u8; 4]| V4l2Format::from_fourcc(*code).and_then(|f| f.bayer);
        use BayerPattern::*;
        for (codes, expected) in [
            (["BA81", "BG10", "pBAA", "BG12", "pBCC", "BYR2"], Bggr),
            (["GBRG", "GB10", "pGAA", "GB12", "pGCC", "GB16"], Gbrg),
            (["GRBG", "BA10", "pgAA", "BA12", "pgCC", "GR16"], Grbg),
            (["RGGB", "RG10", "pRAA", "RG12", "pRCC", "RG16"], Rggb),
        ] {
            for code in codes {
                let code: [u8; 4] = code.as_bytes().try_into().unwrap();
                assert_eq!(pattern(&code), Some(expected), "{}", fourcc_to_string(code));
            }
        }
        let bits: Vec<u32> = V4l2Format::PREFERENCE.iter().map(|f| f.bits()).collect();
        assert!(bits.windows(2).all(|w| w[0] >= w[1]), "{bits:?}");
        let mut seen = std::collections::HashSet::new();
        for format in V4l2Format::PREFERENCE {
            assert!(seen.insert(format.fourcc), "{format} listed twice");
            assert_eq!(V4l2Format::from_fourcc(format.fourcc), Some(format));
            assert_eq!(format.channels() == 3, format.bayer.is_some(), "{format}");
        }
    }

    /// The bytes of a `width × 2` image of `format` whose every sample is `value` (at the
    /// format's own depth), the way a driver lays them out.
    fn flat_buffer(format: V4l2Format, width: usize, value: u16) -> Vec<u8> {
        let row = vec![value; width];
        let one_row = match format.layout {
            PixelFormat::Y16 | PixelFormat::Y12 | PixelFormat::Y10 => le_words(&row),
            PixelFormat::Y12Packed => pack_y12p(&row),
            PixelFormat::Y10Packed => pack_y10p(&row),
            PixelFormat::Grey => row.iter().map(|&v| v as u8).collect(),
            PixelFormat::Yuyv => row.iter().flat_map(|&v| [v as u8, 0x80]).collect(),
        };
        [one_row.clone(), one_row].concat()
    }

    #[test]
    fn every_v4l2_format_reaches_full_scale_at_the_depth_its_fourcc_says() {
        // Right-justified 10- and 12-bit samples in 16-bit words: read as 16-bit data they
        // would stay below 1/16 or 1/64 of full scale, so neither clipping nor auto-exposure
        // would ever fire.
        for format in V4l2Format::PREFERENCE {
            let bits = format.bits();
            // videodev2.h's naming: "16"/"BYR2", "12"/"pxCC", "10"/"pxAA", else 8 bits.
            let has = |pair: &[u8; 2]| format.fourcc.windows(2).any(|w| w == pair);
            let expected_bits = if has(b"16") || has(b"R2") {
                16
            } else if has(b"12") || has(b"CC") {
                12
            } else if has(b"10") || has(b"AA") {
                10
            } else {
                8
            };
            assert_eq!(bits, expected_bits, "{format}");
            let width = 4;
            for (value, linear) in [
                ((1u32 << bits) - 1, u16::MAX),
                (1 << (bits - 1), 0x8000),
                (1, 1 << (16 - bits)),
                (0, 0),
            ] {
                let data = flat_buffer(format, width, value as u16);
                let (channels, samples) = format.convert(width as u32, 2, 0, &data).unwrap();
                assert_eq!(channels, format.channels(), "{format}");
                assert_eq!(samples.len(), width * 2 * channels as usize, "{format}");
                assert!(
                    samples.iter().all(|&s| s == linear),
                    "{format}: {value} of {bits} bits gave {samples:?}, not {linear}"
                );
                let frame = crate::Frame {
                    width: width as u32,
                    height: 2,
                    channels,
                    data: samples,
                    exposure_us: 1000,
                    gain: 1.0,
                    sequence: 0,
                    timestamp: std::time::Duration::ZERO,
                };
                assert_eq!(
                    frame.has_clipped(),
                    linear == u16::MAX,
                    "{format} at {value}"
                );
            }
        }
    }

    #[test]
    fn a_bayer_10_bit_mosaic_demosaics_to_its_scene_colour() {
        // (r, g, b) at 10 bits through 'RG10' (R G / G B).
        let (r, g, b) = (100u16, 500u16, 900u16);
        let format = V4l2Format::from_fourcc(*b"RG10").unwrap();
        let (w, h) = (4usize, 4usize);
        let mosaic: Vec<u16> = (0..w * h)
            .map(|i| [r, g, b][[[0, 1], [1, 2]][(i / w) % 2][i % w % 2]])
            .collect();
        let (channels, rgb) = format
            .convert(w as u32, h as u32, 0, &le_words(&mosaic))
            .unwrap();
        assert_eq!(channels, 3);
        for pixel in rgb.chunks(3) {
            assert_eq!(pixel, [r << 6, g << 6, b << 6]);
        }
    }

    #[test]
    fn preference_is_by_depth_and_only_8_bit_formats_are_suspect() {
        let bits: Vec<u32> = PixelFormat::PREFERENCE.iter().map(|f| f.bits()).collect();
        assert!(bits.windows(2).all(|w| w[0] >= w[1]), "{bits:?}");
        for format in PixelFormat::PREFERENCE {
            assert_eq!(PixelFormat::from_fourcc(format.fourcc()), Some(format));
            assert_eq!(format.may_be_gamma_encoded(), format.bits() == 8);
        }
        assert_eq!(PixelFormat::from_fourcc(*b"MJPG"), None);
        assert_eq!(PixelFormat::Y10Packed.to_string(), "Y10P");
        assert_eq!(fourcc_to_string([b'Y', b'1', b'6', 0]), "Y16?");
    }
}
