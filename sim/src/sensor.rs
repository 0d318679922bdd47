//! The camera sensor: how scene radiance becomes 16-bit linear values, with the noise and
//! limits a real machine-vision sensor has — exposure, analogue gain, black level, photon shot
//! noise, read noise, full-well saturation and quantisation — and the dark frame.
//!
//! `electrons = radiance · electrons_per_unit_us · exposure_us` (Poisson), plus Gaussian read
//! noise; `value = black_level + gain · electrons`, rounded and clipped to 0–65535.
//!
//! Two departures from that ideal can be injected, so radiometric calibration has something to
//! recover: a non-linear [`Response`] (a webcam's gamma, an sRGB curve) applied to the value
//! above black, and lens [`vignetting`](SensorModel::vignetting) applied to the radiance of
//! each pixel ([`SensorModel::expose_image`]). Both are off by default: the frames are linear
//! and evenly sensitive, as DESIGN.md's frames claim to be.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Samples per independently seeded noise stream (parallel exposure).
const EXPOSE_CHUNK: usize = 8192;

/// Above this mean the Poisson draw uses its Gaussian approximation (error < 0.1 % of σ).
const POISSON_GAUSSIAN_ABOVE: f64 = 64.0;

/// Sensor and exposure settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorModel {
    /// Exposure time, microseconds.
    pub exposure_us: u32,
    /// Output values per electron (analogue gain × ADC conversion).
    pub gain: f64,
    /// Offset added to every sample, output values.
    pub black_level: f64,
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// Full-well capacity: a pixel saturates at this many electrons.
    pub full_well_e: f64,
    /// Electrons per microsecond of exposure for unit radiance (unit-irradiance Lambertian
    /// white): the scene's brightness scale.
    pub electrons_per_unit_us: f64,
    /// Seed of the noise; each frame mixes in its own index so frames differ but repeat.
    pub seed: u64,
    /// Turn noise off entirely (for exact ground-truth comparisons).
    pub noiseless: bool,
    /// What the camera's processing does to the value above black (linear by default).
    #[serde(default, skip_serializing_if = "Response::is_linear")]
    pub response: Response,
    /// Lens vignetting: the radiance reaching a pixel is scaled by `1 / (1 + v·r²)²`, `r` the
    /// distance from the image centre over the half-diagonal (`cos⁴`-like; 0: none). Applied
    /// by [`SensorModel::expose_image`], which knows where each sample lies.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub vignetting: f64,
}

fn is_zero(value: &f64) -> bool {
    *value == 0.0
}

/// A camera response: how the processing encodes the linear value above black (both as
/// fractions of the range above black).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Response {
    /// Linear, as a machine-vision sensor read raw.
    #[default]
    Linear,
    /// `u = l^(1/gamma)`.
    Gamma {
        /// The exponent decoding undoes (2.2 for most webcams).
        gamma: f64,
    },
    /// The sRGB transfer curve (linear toe, then a 1/2.4 power).
    Srgb,
}

impl Response {
    /// Whether the response is linear.
    pub fn is_linear(&self) -> bool {
        *self == Response::Linear
    }

    /// The encoded value of a linear one (0–1; below 0 clips to 0, as processed outputs do).
    pub fn encode(&self, linear: f64) -> f64 {
        let l = linear.max(0.0);
        match *self {
            Response::Linear => linear,
            Response::Gamma { gamma } => l.powf(1.0 / gamma),
            Response::Srgb if l <= 0.003_130_8 => 12.92 * l,
            Response::Srgb => 1.055 * l.powf(1.0 / 2.4) - 0.055,
        }
    }

    /// The linear value of an encoded one (the inverse of [`encode`](Self::encode) on 0–1).
    pub fn decode(&self, encoded: f64) -> f64 {
        let u = encoded.max(0.0);
        match *self {
            Response::Linear => encoded,
            Response::Gamma { gamma } => u.powf(gamma),
            Response::Srgb if u <= 0.040_45 => u / 12.92,
            Response::Srgb => ((u + 0.055) / 1.055).powf(2.4),
        }
    }
}

impl Default for SensorModel {
    /// A 12-bit-class sensor read out at 16 bits: 20 ke⁻ full well, 3 e⁻ read noise; unit radiance
    /// fills about 60 % of the full well at the default 10 ms exposure. The gain puts the full
    /// well just above the top code, so a saturated pixel reads 65535, as on real cameras.
    fn default() -> Self {
        Self {
            exposure_us: 10_000,
            gain: 3.3,
            black_level: 256.0,
            read_noise_e: 3.0,
            full_well_e: 20_000.0,
            electrons_per_unit_us: 1.2,
            seed: 1,
            noiseless: false,
            response: Response::Linear,
            vignetting: 0.0,
        }
    }
}

impl SensorModel {
    /// Mean electrons for a radiance (before saturation).
    pub fn mean_electrons(&self, radiance: f64) -> f64 {
        radiance.max(0.0) * self.electrons_per_unit_us * self.exposure_us as f64
    }

    /// Expected output value for a radiance (noise-free, saturating, through the response).
    pub fn expected_value(&self, radiance: f64) -> f64 {
        let electrons = self.mean_electrons(radiance).min(self.full_well_e);
        self.respond(self.black_level + self.gain * electrons)
            .clamp(0.0, 65535.0)
    }

    /// A linear value (black level included) through the response.
    fn respond(&self, value: f64) -> f64 {
        if self.response.is_linear() {
            return value;
        }
        let span = 65535.0 - self.black_level;
        self.black_level + span * self.response.encode((value - self.black_level) / span)
    }

    /// The vignetting gain of pixel `(x, y)` of a `width × height` image (1 at the centre).
    pub fn vignetting_gain(&self, x: f64, y: f64, width: u32, height: u32) -> f64 {
        if self.vignetting == 0.0 {
            return 1.0;
        }
        let (hw, hh) = (width as f64 / 2.0, height as f64 / 2.0);
        let r2 = ((x + 0.5 - hw).powi(2) + (y + 0.5 - hh).powi(2)) / (hw * hw + hh * hh);
        1.0 / (1.0 + self.vignetting * r2).powi(2)
    }

    /// Exposes one `width`-wide image: [`expose`](Self::expose) after the lens's vignetting.
    pub fn expose_image(&self, radiance: &[f32], width: u32, frame_index: u64) -> Vec<u16> {
        if self.vignetting == 0.0 || width == 0 {
            return self.expose(radiance, frame_index);
        }
        let height = (radiance.len() / width as usize) as u32;
        let vignetted: Vec<f32> = radiance
            .iter()
            .enumerate()
            .map(|(i, &r)| {
                let (x, y) = ((i % width as usize) as f64, (i / width as usize) as f64);
                r * self.vignetting_gain(x, y, width, height) as f32
            })
            .collect();
        self.expose(&vignetted, frame_index)
    }

    /// Standard deviation of the output value for a radiance (shot + read noise).
    pub fn noise_sigma(&self, radiance: f64) -> f64 {
        if self.noiseless {
            return 0.0;
        }
        let electrons = self.mean_electrons(radiance).min(self.full_well_e);
        self.gain * (electrons + self.read_noise_e * self.read_noise_e).sqrt()
    }

    /// Radiance that an output value stands for (inverse of the mean response, unsaturated).
    pub fn radiance_of(&self, value: f64) -> f64 {
        (value - self.black_level)
            / self.gain
            / (self.electrons_per_unit_us * self.exposure_us as f64)
    }

    /// Exposes one frame: `radiance` per sample → 16-bit values (no vignetting: the samples'
    /// positions are unknown here; see [`expose_image`](Self::expose_image)). `frame_index` makes the noise
    /// of every frame different and reproducible. Runs in parallel over fixed chunks, each with
    /// its own generator, so the result does not depend on the number of threads.
    pub fn expose(&self, radiance: &[f32], frame_index: u64) -> Vec<u16> {
        let mut out = vec![0u16; radiance.len()];
        out.par_chunks_mut(EXPOSE_CHUNK)
            .zip(radiance.par_chunks(EXPOSE_CHUNK))
            .enumerate()
            .for_each(|(chunk, (values, radiance))| {
                let stream = frame_index.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (chunk as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
                let mut rng = StdRng::seed_from_u64(self.seed ^ stream);
                for (value, &r) in values.iter_mut().zip(radiance) {
                    *value = self.sample(&mut rng, r as f64);
                }
            });
        out
    }

    fn sample(&self, rng: &mut StdRng, radiance: f64) -> u16 {
        let mean = self.mean_electrons(radiance);
        let electrons = if self.noiseless {
            mean.min(self.full_well_e)
        } else {
            poisson(rng, mean).min(self.full_well_e) + gaussian(rng) * self.read_noise_e
        };
        self.respond(self.black_level + self.gain * electrons)
            .round()
            .clamp(0.0, 65535.0) as u16
    }

    /// A frame with the lights off: black level and read noise only.
    pub fn dark_frame(&self, samples: usize, frame_index: u64) -> Vec<u16> {
        self.expose(&vec![0.0; samples], frame_index)
    }
}

/// Standard normal deviate (Box–Muller).
fn gaussian(rng: &mut StdRng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Poisson deviate: Knuth's product method for small means, Gaussian approximation above.
fn poisson(rng: &mut StdRng, mean: f64) -> f64 {
    if mean <= 0.0 {
        return 0.0;
    }
    if mean > POISSON_GAUSSIAN_ABOVE {
        return (mean + mean.sqrt() * gaussian(rng)).max(0.0);
    }
    let limit = (-mean).exp();
    let mut product: f64 = rng.random();
    let mut count = 0.0;
    while product > limit {
        product *= rng.random::<f64>();
        count += 1.0;
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(values: &[u16]) -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / (n - 1.0);
        (mean, var.sqrt())
    }

    #[test]
    fn mean_and_noise_follow_the_model_at_several_levels() {
        let sensor = SensorModel::default();
        for radiance in [0.0f32, 0.001, 0.05, 0.5, 1.0] {
            let (mean, sigma) = stats(&sensor.expose(&vec![radiance; 40_000], 3));
            let expected = sensor.expected_value(radiance as f64);
            let expected_sigma = sensor.noise_sigma(radiance as f64);
            assert!(
                (mean - expected).abs() < 4.0 * expected_sigma / 200.0 + 0.6,
                "r={radiance}: mean {mean} vs {expected}"
            );
            assert!(
                (sigma / expected_sigma - 1.0).abs() < 0.05,
                "r={radiance}: σ {sigma} vs {expected_sigma}"
            );
        }
    }

    #[test]
    fn bright_pixels_saturate_at_the_full_well() {
        let sensor = SensorModel::default();
        let frame = sensor.expose(&[50.0; 100], 0);
        let ceiling = (sensor.black_level + sensor.gain * sensor.full_well_e).min(65535.0);
        assert!(
            frame
                .iter()
                .all(|&v| (v as f64 - ceiling).abs()
                    <= 3.0 * sensor.gain * sensor.read_noise_e + 1.0)
        );
    }

    #[test]
    fn the_dark_frame_is_black_level_plus_read_noise() {
        let sensor = SensorModel::default();
        let (mean, sigma) = stats(&sensor.dark_frame(40_000, 9));
        assert!((mean - sensor.black_level).abs() < 0.2, "{mean}");
        assert!(
            (sigma - sensor.gain * sensor.read_noise_e).abs() < 0.5,
            "{sigma}"
        );
    }

    #[test]
    fn frames_repeat_for_a_seed_and_differ_between_frames() {
        let sensor = SensorModel::default();
        let radiance = vec![0.3f32; 1000];
        assert_eq!(sensor.expose(&radiance, 5), sensor.expose(&radiance, 5));
        assert_ne!(sensor.expose(&radiance, 5), sensor.expose(&radiance, 6));
    }

    #[test]
    fn an_injected_response_and_vignetting_shape_the_frame_as_stated() {
        let sensor = SensorModel {
            noiseless: true,
            response: Response::Gamma { gamma: 2.2 },
            vignetting: 0.5,
            ..SensorModel::default()
        };
        let linear = SensorModel {
            noiseless: true,
            ..SensorModel::default()
        };
        let (w, h) = (41u32, 31u32);
        let frame = sensor.expose_image(&vec![0.4; (w * h) as usize], w, 0);
        let reference = linear.expected_value(0.4);
        let span = 65535.0 - sensor.black_level;
        let decode = |v: u16| {
            sensor.black_level
                + span
                    * sensor
                        .response
                        .decode((v as f64 - sensor.black_level) / span)
        };
        // The centre pixel decodes to the linear value; a corner to it times the vignetting.
        let centre = decode(frame[(15 * w + 20) as usize]);
        assert!((centre - reference).abs() < 3.0, "{centre} vs {reference}");
        let corner = decode(frame[0]) - sensor.black_level;
        let expected = (reference - sensor.black_level) * sensor.vignetting_gain(0.0, 0.0, w, h);
        assert!(
            (corner / expected - 1.0).abs() < 2e-3,
            "{corner} vs {expected}"
        );
        assert!(sensor.vignetting_gain(0.0, 0.0, w, h) < 0.75);
        for r in [Response::Srgb, Response::Gamma { gamma: 2.2 }] {
            for l in [0.001, 0.02, 0.3, 1.0] {
                assert!((r.decode(r.encode(l)) - l).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn radiance_of_inverts_the_mean_response() {
        let sensor = SensorModel::default();
        let value = sensor.expected_value(0.37);
        assert!((sensor.radiance_of(value) - 0.37).abs() < 1e-12);
    }
}
