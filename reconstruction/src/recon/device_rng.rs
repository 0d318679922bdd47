//! Random numbers made on the device from a seed, the same on every backend.
//!
//! The training batches are drawn on the device (see [`super::sampler`]), so their random
//! numbers must be made there too: uploading them would cross the host↔device boundary with
//! data proportional to the rays. burn's own `Tensor::random` runs on the device, but each
//! backend has its own generator, so flex and wgpu would draw different batches from one seed
//! and could no longer be checked against each other.
//!
//! This is a counter-based generator (the idea of Salmon et al.'s Philox, much simplified): the
//! `i`-th number of a stream is a keyed bijective hash of `i`, computed with integer tensor ops
//! on the 30-bit integers `0 ≤ x < 2³⁰`. Every operation is chosen so that no intermediate
//! value leaves the non-negative `i32` range — the backends disagree on integer overflow (WGSL
//! wraps; a CPU build with overflow checks would panic) — so the device and [`hash_host`], the
//! host reference, agree bit for bit. Multiplication by an odd 15-bit constant modulo 2³⁰ is
//! done in two 16-bit halves (see `MulMod30`); xor-shifts mix high bits down. Two keyed rounds
//! make different keys give unrelated streams, not index-permutations of one another.

use super::transfer;
use burn::tensor::{Device, Int, Tensor};

/// The generator's word: 30 bits.
const MASK_30: i32 = (1 << 30) - 1;

/// The mixing rounds' multipliers: odd, below 2¹⁵, so that a 16-bit half times one stays
/// below 2³¹.
const MULTIPLIERS: [i32; 3] = [0x6A09, 0x3C6F, 0x5BD1];

/// The xor-shift amounts between the multiplications.
const SHIFTS: [i32; 4] = [16, 13, 15, 14];

/// `x · a mod 2³⁰` for `x < 2³⁰`, `a < 2¹⁵`, without leaving `i32`: with `x = lo + 2¹⁶ hi`,
/// `x · a ≡ (lo · a mod 2³⁰) + ((hi · a) mod 2¹⁴) · 2¹⁶ (mod 2³⁰)`; `lo · a < 2³¹`, and the
/// sum of the two terms stays below 2³¹.
struct MulMod30;

impl MulMod30 {
    fn host(x: i32, a: i32) -> i32 {
        let low = ((x & 0xFFFF) * a) & MASK_30;
        let high = (((x >> 16) * a) & 0x3FFF) << 16;
        (low + high) & MASK_30
    }

    fn device<const D: usize>(x: Tensor<D, Int>, a: i32) -> Tensor<D, Int> {
        let low = x
            .clone()
            .bitwise_and_scalar(0xFFFF)
            .mul_scalar(a)
            .bitwise_and_scalar(MASK_30);
        let high = x
            .bitwise_right_shift_scalar(16)
            .mul_scalar(a)
            .bitwise_and_scalar(0x3FFF)
            .bitwise_left_shift_scalar(16);
        (low + high).bitwise_and_scalar(MASK_30)
    }
}

/// One unkeyed mixing round on the host: a bijection of the 30-bit words.
fn mix_host(mut x: i32) -> i32 {
    for (k, a) in MULTIPLIERS.iter().enumerate() {
        x ^= x >> SHIFTS[k];
        x = MulMod30::host(x, *a);
    }
    x ^ (x >> SHIFTS[3])
}

fn mix_device<const D: usize>(mut x: Tensor<D, Int>) -> Tensor<D, Int> {
    for (k, a) in MULTIPLIERS.iter().enumerate() {
        let shifted = x.clone().bitwise_right_shift_scalar(SHIFTS[k]);
        x = MulMod30::device(x.bitwise_xor(shifted), *a);
    }
    let shifted = x.clone().bitwise_right_shift_scalar(SHIFTS[3]);
    x.bitwise_xor(shifted)
}

/// A stream's two 30-bit keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamKey(i32, i32);

impl StreamKey {
    /// The key of stream `stream` of iteration `iteration` of a run seeded with `seed`
    /// (SplitMix64 of the three, split into two 30-bit words).
    pub fn new(seed: u64, iteration: u64, stream: u64) -> Self {
        let z = splitmix64(
            seed ^ iteration.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03),
        );
        Self((z as i32) & MASK_30, ((z >> 32) as i32) & MASK_30)
    }
}

/// SplitMix64's finaliser: a bijective 64-bit mix whose outputs for distinct inputs pass as
/// independent uniform words. On the host only (it needs 64-bit wrapping multiplication, which
/// the device words above avoid).
pub fn splitmix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The host reference: the 30-bit hash of `index` in the stream `key`.
pub fn hash_host(key: StreamKey, index: u32) -> i32 {
    mix_host(mix_host((index as i32 & MASK_30) ^ key.0) ^ key.1)
}

/// The host reference: the `index`-th uniform number in [0, 1) of the stream `key`.
pub fn uniform_host(key: StreamKey, index: u32) -> f32 {
    (hash_host(key, index) >> 6) as f32 / (1u32 << 24) as f32
}

/// The device generator: holds the counter `0, 1, …` on the device (uploaded once, grown when
/// a draw needs more), from which every stream is hashed.
pub struct DeviceRng {
    counter: Tensor<1, Int>,
    device: Device,
}

impl DeviceRng {
    /// A generator on `device` whose counter holds `capacity` entries (one upload of
    /// `4 · capacity` bytes; a larger draw later grows it once).
    pub fn new(capacity: usize, device: &Device) -> Self {
        Self {
            counter: Self::counter(capacity.max(1), device),
            device: device.clone(),
        }
    }

    fn counter(capacity: usize, device: &Device) -> Tensor<1, Int> {
        let capacity = capacity.min(MASK_30 as usize + 1);
        transfer::upload_ints((0..capacity as i32).collect(), [capacity], device)
    }

    /// `0, 1, …, n − 1` on the device, `[n]` (from the counter: no upload once it is long
    /// enough).
    pub fn indices(&mut self, n: usize) -> Tensor<1, Int> {
        if n > self.counter.dims()[0] {
            self.counter = Self::counter(n.next_power_of_two(), &self.device);
        }
        self.counter.clone().slice(0..n)
    }

    /// The first `n` hashes of stream `key`, `[n]`, each in `0..2³⁰`.
    pub fn hashes(&mut self, key: StreamKey, n: usize) -> Tensor<1, Int> {
        let index = self.indices(n);
        mix_device(mix_device(index.bitwise_xor_scalar(key.0)).bitwise_xor_scalar(key.1))
    }

    /// Uniform numbers in [0, 1) of stream `key`, shaped `shape` (row-major in the stream).
    pub fn uniform<const D: usize>(&mut self, key: StreamKey, shape: [usize; D]) -> Tensor<D> {
        let n = shape.iter().product();
        self.hashes(key, n)
            .bitwise_right_shift_scalar(6)
            .float()
            .div_scalar((1u32 << 24) as f32)
            .reshape(shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_device_stream_against_host(device: &Device) {
        let mut rng = DeviceRng::new(16, device);
        let key = StreamKey::new(7, 3, 1);
        // 5000 > 16: the counter grows on the way.
        let device_values = transfer::read_ints(rng.hashes(key, 5000)).unwrap();
        for (i, &v) in device_values.iter().enumerate() {
            assert_eq!(v as i32, hash_host(key, i as u32), "index {i}");
        }
        let uniforms = transfer::read_values(rng.uniform(key, [50, 100])).unwrap();
        for (i, &u) in uniforms.iter().enumerate() {
            assert_eq!(u, uniform_host(key, i as u32), "index {i}");
        }
    }

    #[test]
    fn the_device_stream_is_the_host_reference_bit_for_bit_on_flex() {
        check_device_stream_against_host(&Device::flex());
    }

    #[test]
    fn the_device_stream_is_the_host_reference_bit_for_bit_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("generator on wgpu") {
            check_device_stream_against_host(&device);
        }
    }

    #[test]
    fn the_hash_is_a_bijection_and_its_multiplication_stays_in_range() {
        // Odd multipliers modulo 2³⁰ and xor-shifts are invertible: 2¹⁸ consecutive inputs
        // give 2¹⁸ different outputs.
        let mut seen: Vec<i32> = (0..1 << 18).map(mix_host).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 1 << 18);
        for x in [0, 1, MASK_30, MASK_30 - 0xFFFF, 0x2AAA_AAAA & MASK_30] {
            for a in MULTIPLIERS {
                let exact = ((x as i64 * a as i64) & MASK_30 as i64) as i32;
                assert_eq!(MulMod30::host(x, a), exact, "{x} · {a}");
            }
        }
    }

    #[test]
    fn uniforms_are_uniform_and_streams_are_uncorrelated() {
        let n = 200_000u32;
        let a = StreamKey::new(1, 0, 0);
        let b = StreamKey::new(1, 0, 1);
        let us: Vec<f64> = (0..n).map(|i| uniform_host(a, i) as f64).collect();
        let vs: Vec<f64> = (0..n).map(|i| uniform_host(b, i) as f64).collect();
        // χ² over 100 bins: 99 degrees of freedom, 99.9 % quantile ≈ 149.
        let mut bins = [0f64; 100];
        for &u in &us {
            bins[(u * 100.0) as usize] += 1.0;
        }
        let expected = n as f64 / 100.0;
        let chi2: f64 = bins.iter().map(|c| (c - expected).powi(2) / expected).sum();
        assert!(chi2 < 149.0, "χ² = {chi2}");
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        let correlation = |x: &[f64], y: &[f64]| {
            let (mx, my) = (mean(x), mean(y));
            let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
            let vx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
            let vy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
            cov / (vx * vy).sqrt()
        };
        // Independent: |r| below 4/√n ≈ 0.009.
        let bound = 4.0 / (n as f64).sqrt();
        assert!(correlation(&us, &vs).abs() < bound, "streams");
        assert!(
            correlation(&us[..n as usize - 1], &us[1..]).abs() < bound,
            "neighbours"
        );
    }
}
