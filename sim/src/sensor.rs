//! The camera sensor: how scene radiance becomes 16-bit linear values, with the noise and
//! limits a real machine-vision sensor has — exposure, analogue gain, black level, photon shot
//! noise, read noise, full-well saturation and quantisation — and the dark frame.
//!
//! `electrons = radiance · electrons_per_unit_us · exposure_us` (Poisson), plus Gaussian read
//! noise; `value = black_level + gain · electrons`, rounded and clipped to 0–65535.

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
        }
    }
}

impl SensorModel {
    /// Mean electrons for a radiance (before saturation).
    pub fn mean_electrons(&self, radiance: f64) -> f64 {
        radiance.max(0.0) * self.electrons_per_unit_us * self.exposure_us as f64
    }

    /// Expected output value for a radiance (noise-free, saturating).
    pub fn expected_value(&self, radiance: f64) -> f64 {
        let electrons = self.mean_electrons(radiance).min(self.full_well_e);
        (self.black_level + self.gain * electrons).clamp(0.0, 65535.0)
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

    /// Exposes one frame: `radiance` per sample → 16-bit values. `frame_index` makes the noise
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
        (self.black_level + self.gain * electrons)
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
    fn radiance_of_inverts_the_mean_response() {
        let sensor = SensorModel::default();
        let value = sensor.expected_value(0.37);
        assert!((sensor.radiance_of(value) - 0.37).abs() < 1e-12);
    }
}
