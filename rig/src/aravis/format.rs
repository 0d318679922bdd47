//! The GenICam pixel formats this backend converts, their order of preference, and which of
//! the shared converters of [`crate::pixel`] each buffer goes through.

use crate::pixel::{BayerPattern, PixelFormat, to_linear_channels};

/// A GenICam pixel format (PFNC code) this backend converts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GenicamFormat {
    /// PFNC code.
    pub code: u32,
    /// SFNC name.
    pub name: &'static str,
    /// How the samples are laid out (GenICam's unpacked mono formats are V4L2's).
    pub layout: PixelFormat,
    /// The colour filter, for Bayer formats.
    pub bayer: Option<BayerPattern>,
}

/// Every format converted, most preferred first: mono deepest first, then Bayer.
pub const FORMATS: [GenicamFormat; 20] = {
    use BayerPattern::*;
    use PixelFormat::{Grey, Y10, Y12, Y16};
    const fn f(
        code: u32,
        name: &'static str,
        layout: PixelFormat,
        bayer: Option<BayerPattern>,
    ) -> GenicamFormat {
        GenicamFormat {
            code,
            name,
            layout,
            bayer,
        }
    }
    [
        f(0x0110_0007, "Mono16", Y16, None),
        f(0x0110_0005, "Mono12", Y12, None),
        f(0x0110_0003, "Mono10", Y10, None),
        f(0x0108_0001, "Mono8", Grey, None),
        f(0x0110_002F, "BayerRG16", Y16, Some(Rggb)),
        f(0x0110_002E, "BayerGR16", Y16, Some(Grbg)),
        f(0x0110_0030, "BayerGB16", Y16, Some(Gbrg)),
        f(0x0110_0031, "BayerBG16", Y16, Some(Bggr)),
        f(0x0110_0011, "BayerRG12", Y12, Some(Rggb)),
        f(0x0110_0010, "BayerGR12", Y12, Some(Grbg)),
        f(0x0110_0012, "BayerGB12", Y12, Some(Gbrg)),
        f(0x0110_0013, "BayerBG12", Y12, Some(Bggr)),
        f(0x0110_000D, "BayerRG10", Y10, Some(Rggb)),
        f(0x0110_000C, "BayerGR10", Y10, Some(Grbg)),
        f(0x0110_000E, "BayerGB10", Y10, Some(Gbrg)),
        f(0x0110_000F, "BayerBG10", Y10, Some(Bggr)),
        f(0x0108_0009, "BayerRG8", Grey, Some(Rggb)),
        f(0x0108_0008, "BayerGR8", Grey, Some(Grbg)),
        f(0x0108_000A, "BayerGB8", Grey, Some(Gbrg)),
        f(0x0108_000B, "BayerBG8", Grey, Some(Bggr)),
    ]
};

/// The preferred convertible format among `offered` (PFNC codes), or the one named `forced`.
pub fn choose_format(offered: &[u32], forced: Option<&str>) -> Option<GenicamFormat> {
    FORMATS
        .into_iter()
        .filter(|f| forced.is_none_or(|name| f.name.eq_ignore_ascii_case(name)))
        .find(|f| offered.contains(&f.code))
}

/// A format's name, or its code in hex when this backend does not know it.
pub(super) fn format_name(code: u32) -> String {
    FORMATS
        .iter()
        .find(|f| f.code == code)
        .map(|f| f.name.to_string())
        .unwrap_or_else(|| format!("0x{code:08x}"))
}

/// Converts one GenICam buffer to linear 16-bit samples: mono as one channel, Bayer
/// demosaiced to three.
pub fn convert(
    format: GenicamFormat,
    width: u32,
    height: u32,
    data: &[u8],
) -> Result<(u8, Vec<u16>), crate::pixel::ConvertError> {
    to_linear_channels(format.layout, format.bayer, width, height, 0, data)
}
