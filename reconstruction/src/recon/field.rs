//! The neural scene: the signed distance field f_θ, the radiance field r_ψ and the VolSDF
//! density parameters, as one burn module (paper, sections 3.3–3.4 and 4.1c).
//!
//! Two architectures share the module:
//! - [`Architecture::paper`]: f_θ is an MLP of 8 layers × 256 with the input concatenated again
//!   before the 4th, Fourier features of the position (6 octaves), softplus(β = 100), and the
//!   geometric initialisation of IDR/SAL (the zero level set starts as a sphere); r_ψ has 4
//!   layers × 256 and takes the 256-wide feature vector z, the normal, the Fourier-encoded view
//!   direction and the light direction.
//! - [`Architecture::fast`]: a multi-resolution hash-grid encoding (Instant-NGP; the
//!   representation of Neuralangelo and SuperNormal: 14 levels × 2 features, coarse-to-fine
//!   level activation) in front of a small MLP, with the same geometric initialisation on its
//!   position input and a zero-initialised encoding input, so it too starts as a sphere.
//!
//! The hash-grid lookup runs on the device with tensor ops: each point's eight corner indices
//! and trilinear weights per level (integer arithmetic that stays inside `i32`, so every
//! backend computes the same rows), then a `select` of the table rows (whose backward is the
//! scatter-add into the table) and the blend. The points carry no gradient (normals are
//! finite differences), so the weights need none either.
//!
//! Coordinates: the field lives in the *normalised* frame, `x_n = (x_world − centre) / radius`,
//! in which the object fits the unit sphere; signed distances are in normalised units
//! (multiply by `radius` for mm). Negative inside.

use super::{hash_kernel, softplus_kernel, transfer};
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr_normal::sample_normal;
use serde::{Deserialize, Serialize};

/// The hash-grid encoding's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HashGridSpec {
    /// Resolution levels.
    pub levels: usize,
    /// Features per level.
    pub features: usize,
    /// log₂ of the table rows per level.
    pub log2_table: u32,
    /// Cells along the normalised cube [−1, 1]³ at the coarsest level.
    pub base_resolution: usize,
    /// Cells at the finest level.
    pub max_resolution: usize,
    /// Levels active at the start (coarse-to-fine).
    pub initial_levels: usize,
}

impl HashGridSpec {
    /// Cells along the cube at `level`: geometric from base to max.
    pub fn resolution(&self, level: usize) -> usize {
        if self.levels <= 1 {
            return self.base_resolution;
        }
        let growth = ((self.max_resolution as f64).ln() - (self.base_resolution as f64).ln())
            / (self.levels - 1) as f64;
        ((self.base_resolution as f64) * (growth * level as f64).exp()).round() as usize
    }

    /// Rows per level.
    pub fn table_size(&self) -> usize {
        1 << self.log2_table
    }
}

/// Which encoding feeds f_θ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Encoding {
    /// NeRF-style sin/cos of the position at `octaves` frequencies (plus the position itself).
    Fourier {
        /// Frequencies 2⁰π … 2^(octaves−1)π.
        octaves: usize,
    },
    /// The multi-resolution hash grid (plus the position itself).
    HashGrid(HashGridSpec),
}

/// The whole architecture; stored with every checkpoint so a resume rebuilds the same module.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Architecture {
    /// Encoding of the position.
    pub encoding: Encoding,
    /// Hidden width of f_θ.
    pub sdf_width: usize,
    /// Linear layers of f_θ (hidden and output).
    pub sdf_layers: usize,
    /// Index of the layer before which the encoded input is concatenated again (none: 0).
    pub skip_at: usize,
    /// Length of the feature vector z passed from f_θ to r_ψ.
    pub feature_dim: usize,
    /// Hidden width of r_ψ.
    pub radiance_width: usize,
    /// Linear layers of r_ψ.
    pub radiance_layers: usize,
    /// Octaves of the Fourier encoding of the view direction in r_ψ.
    pub view_octaves: usize,
    /// Radius of the initial sphere, normalised units.
    pub initial_radius: f64,
    /// Initial VolSDF β, normalised units.
    pub initial_beta: f64,
}

impl Architecture {
    /// The paper's configuration (section 4.1c).
    pub fn paper() -> Self {
        Self {
            encoding: Encoding::Fourier { octaves: 6 },
            sdf_width: 256,
            sdf_layers: 8,
            skip_at: 4,
            feature_dim: 256,
            radiance_width: 256,
            radiance_layers: 4,
            view_octaves: 4,
            initial_radius: 0.6,
            initial_beta: 0.1,
        }
    }

    /// The hash-grid configuration; `log2_table` 19 on a GPU, smaller on a CPU.
    pub fn fast(log2_table: u32, max_resolution: usize) -> Self {
        Self {
            encoding: Encoding::HashGrid(HashGridSpec {
                levels: 14,
                features: 2,
                log2_table,
                base_resolution: 16,
                max_resolution,
                initial_levels: 4,
            }),
            sdf_width: 64,
            sdf_layers: 3,
            skip_at: 0,
            feature_dim: 15,
            radiance_width: 64,
            radiance_layers: 3,
            view_octaves: 2,
            initial_radius: 0.6,
            initial_beta: 0.1,
        }
    }

    /// Width of the encoded position (what f_θ's first layer takes).
    pub fn encoded_dim(&self) -> usize {
        match self.encoding {
            Encoding::Fourier { octaves } => 3 + 6 * octaves,
            Encoding::HashGrid(spec) => 3 + spec.levels * spec.features,
        }
    }

    /// Width of r_ψ's input: z, normal, encoded view direction, light direction.
    pub fn radiance_input_dim(&self) -> usize {
        self.feature_dim + 3 + (3 + 6 * self.view_octaves) + 3
    }

    /// The hash grid's settings, if it has one.
    pub fn hash_grid(&self) -> Option<HashGridSpec> {
        match self.encoding {
            Encoding::HashGrid(spec) => Some(spec),
            Encoding::Fourier { .. } => None,
        }
    }
}

/// A tiny Box–Muller normal sampler, so the initialisation needs no extra crate.
mod rand_distr_normal {
    use rand::Rng;

    /// One N(mean, std²) sample.
    pub fn sample_normal(rng: &mut impl Rng, mean: f64, std: f64) -> f64 {
        let u1: f64 = rng.random::<f64>().max(1e-300);
        let u2: f64 = rng.random();
        mean + std * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// The scene module: f_θ, r_ψ and the density parameters.
#[derive(Module, Debug)]
pub struct SceneField {
    sdf: Vec<Linear>,
    /// `[levels · table, features]`; empty (one row) without a hash grid.
    hash_table: Param<Tensor<2>>,
    radiance: Vec<Linear>,
    /// log of s in α = s / β (VolSDF ties α to 1/β; s lets the optimiser move α on its own).
    log_alpha_scale: Param<Tensor<1>>,
    /// log of β − β_min.
    log_beta: Param<Tensor<1>>,
    #[module(skip)]
    architecture: Architecture,
    /// How the tensor-op encoding reads the hash table's rows (see [`gather_rows`]): by
    /// `gather` on every cubecl device (wgpu, a graphics card or lavapipe alike), by `select`
    /// on flex, where `select`'s serial backward measured faster.
    #[module(skip)]
    rows_by_gather: bool,
    /// The hash grid's per-level table for the encoding kernels ([`hash_kernel`]: CubeCL, or
    /// host loops on flex), uploaded once; `None` where they do not run (no float atomics,
    /// turned off, no hash grid): the tensor-op lookup then encodes.
    #[module(skip)]
    hash_kernel_levels: Option<Tensor<2, Int>>,
}

/// Smallest β, normalised units: keeps the density finite.
const BETA_MIN: f64 = 1e-4;

/// A linear layer with the given weights (`[input, output]`, row-major) and biases.
fn linear_from(weights: Vec<f32>, bias: Vec<f32>, input: usize, device: &Device) -> Linear {
    let output = bias.len();
    let mut layer = LinearConfig::new(input, output).init(device);
    layer.weight = Param::from_tensor(Tensor::from_data(
        TensorData::new(weights, [input, output]),
        device,
    ));
    layer.bias = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(bias, [output]),
        device,
    )));
    layer
}

/// The IDR/SAL geometric initialisation of f_θ: hidden weights N(0, 2/out), the encoding's
/// non-position inputs zeroed (at the first layer and at the skip), the output layer
/// N(√π/√in, 10⁻⁴) with bias −r, so f_θ(x) ≈ |x| − r at the start.
fn geometric_sdf_layers(arch: &Architecture, rng: &mut StdRng, device: &Device) -> Vec<Linear> {
    let encoded = arch.encoded_dim();
    let outputs = 1 + arch.feature_dim;
    (0..arch.sdf_layers)
        .map(|l| {
            let mut input = if l == 0 { encoded } else { arch.sdf_width };
            if arch.skip_at > 0 && l == arch.skip_at {
                input += encoded;
            }
            let last = l + 1 == arch.sdf_layers;
            let output = if last { outputs } else { arch.sdf_width };
            let mut weights = vec![0.0f32; input * output];
            let mut bias = vec![0.0f32; output];
            for i in 0..input {
                for o in 0..output {
                    let w = if last {
                        sample_normal(
                            rng,
                            std::f64::consts::PI.sqrt() / (input as f64).sqrt(),
                            1e-4,
                        )
                    } else {
                        sample_normal(rng, 0.0, 2f64.sqrt() / (output as f64).sqrt())
                    };
                    weights[i * output + o] = w as f32;
                }
            }
            let zero_rows = |weights: &mut Vec<f32>, rows: std::ops::Range<usize>| {
                for i in rows {
                    weights[i * output..(i + 1) * output].fill(0.0);
                }
            };
            if l == 0 && !last {
                zero_rows(&mut weights, 3..input);
            }
            if arch.skip_at > 0 && l == arch.skip_at {
                // The concatenated input comes last: keep its position, zero the rest.
                zero_rows(&mut weights, input - encoded + 3..input);
            }
            if last {
                bias[0] = -arch.initial_radius as f32;
            }
            linear_from(weights, bias, input, device)
        })
        .collect()
}

impl SceneField {
    /// A freshly initialised scene on `device` (the sphere of the geometric initialisation).
    pub fn new(architecture: Architecture, seed: u64, device: &Device) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let sdf = geometric_sdf_layers(&architecture, &mut rng, device);
        let hash_table = match architecture.hash_grid() {
            Some(spec) => {
                let rows = spec.levels * spec.table_size();
                let values: Vec<f32> = (0..rows * spec.features)
                    .map(|_| rng.random_range(-1e-4f32..1e-4))
                    .collect();
                Tensor::from_data(TensorData::new(values, [rows, spec.features]), device)
            }
            None => Tensor::zeros([1, 1], device),
        };
        // Host-side initialisation (burn's default U(±1/√in)), so a seed gives the same
        // start on every backend.
        let radiance = (0..architecture.radiance_layers)
            .map(|l| {
                let input = if l == 0 {
                    architecture.radiance_input_dim()
                } else {
                    architecture.radiance_width
                };
                let output = if l + 1 == architecture.radiance_layers {
                    1
                } else {
                    architecture.radiance_width
                };
                let k = (1.0 / input as f32).sqrt();
                let weights = (0..input * output)
                    .map(|_| rng.random_range(-k..k))
                    .collect();
                let bias = (0..output).map(|_| rng.random_range(-k..k)).collect();
                linear_from(weights, bias, input, device)
            })
            .collect();
        let beta0 = (architecture.initial_beta - BETA_MIN).max(1e-6).ln() as f32;
        let field = Self {
            sdf,
            hash_table: Param::from_tensor(hash_table),
            radiance,
            log_alpha_scale: Param::from_tensor(Tensor::zeros([1], device)),
            log_beta: Param::from_tensor(Tensor::from_data(
                TensorData::new(vec![beta0], [1]),
                device,
            )),
            rows_by_gather: !crate::recon::transfer::is_host_memory(device),
            hash_kernel_levels: architecture
                .hash_grid()
                .filter(|_| hash_kernel::kernels_available(device))
                .map(|spec| hash_kernel::level_table(&spec, device)),
            architecture,
        };
        field.centred_on_the_initial_sphere(device)
    }

    /// Shifts f_θ so that its mean over the initial sphere is zero. The geometric
    /// initialisation gives f ≈ |x| − r only up to an offset that softplus(β = 100) adds at every
    /// layer (about +0.3 for the paper's 8×256 network), which would start the zero level set
    /// well inside the sphere the normalisation was chosen for.
    fn centred_on_the_initial_sphere(mut self, device: &Device) -> Self {
        let radius = self.architecture.initial_radius as f32;
        let count = 256;
        let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
        let points: Vec<f32> = (0..count)
            .flat_map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / count as f32;
                let ring = (1.0 - z * z).sqrt();
                let (sin, cos) = (golden * i as f32).sin_cos();
                [radius * ring * cos, radius * ring * sin, radius * z]
            })
            .collect();
        let active = self.architecture.hash_grid().map_or(0, |spec| spec.levels);
        let points = transfer::upload(points, [count, 3], device);
        let out = self.sdf_and_features(points, active, device);
        let offset = out
            .slice([0..count, 0..1])
            .mean()
            .into_data()
            .try_to_vec::<f32>()
            .ok()
            .and_then(|v| v.first().copied())
            .unwrap_or(0.0);
        // An architecture without layers (only a corrupt checkpoint could name one) has no
        // bias to shift.
        let Some(last) = self.sdf.last_mut() else {
            return self;
        };
        if let Some(bias) = last.bias.take() {
            let values = bias
                .val()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default();
            let mut shifted = values;
            if let Some(first) = shifted.first_mut() {
                *first -= offset;
            }
            let n = shifted.len();
            last.bias = Some(Param::from_tensor(Tensor::from_data(
                TensorData::new(shifted, [n]),
                device,
            )));
        }
        self
    }

    /// The architecture it was built with.
    pub fn architecture(&self) -> &Architecture {
        &self.architecture
    }

    /// VolSDF's β (a `[1]` tensor), at most `cap` (the optimiser's annealing schedule; pass
    /// `f32::INFINITY` for the learned value alone).
    pub fn beta(&self, cap: f32) -> Tensor<1> {
        let learned = self.log_beta.val().exp().add_scalar(BETA_MIN);
        match cap.is_finite() {
            true => learned.clamp_max(cap),
            false => learned,
        }
    }

    /// VolSDF's α = s/β (a `[1]` tensor), with β at most `cap`.
    pub fn alpha(&self, cap: f32) -> Tensor<1> {
        self.log_alpha_scale.val().exp() / self.beta(cap)
    }

    /// α and β as numbers, β at most `cap` (for the host-side sampler and the log), in one
    /// readback.
    pub fn alpha_beta(&self, cap: f32) -> (f32, f32) {
        let both = Tensor::cat(vec![self.alpha(cap), self.beta(cap)], 0);
        match transfer::read_values(both).as_deref() {
            Ok([alpha, beta]) => (*alpha, *beta),
            _ => (f32::NAN, f32::NAN),
        }
    }

    /// f_θ's raw output `[N, 1 + feature_dim]` (signed distance, then z) at `points`
    /// (normalised frame, `[N, 3]`, on `device`), with the hash grid's first `active_levels`
    /// levels. Everything, the hash grid's corner indices and weights included, is computed on
    /// the device: nothing crosses to the host.
    pub fn sdf_and_features(
        &self,
        points: Tensor<2>,
        active_levels: usize,
        device: &Device,
    ) -> Tensor<2> {
        let x = points;
        let encoded = match (self.architecture.encoding, &self.hash_kernel_levels) {
            (Encoding::Fourier { octaves }, _) => fourier(x.clone(), octaves),
            (Encoding::HashGrid(spec), Some(levels)) => {
                let features = hash_kernel::encode(
                    x.clone(),
                    self.hash_table.val(),
                    levels.clone(),
                    &spec,
                    active_levels,
                );
                Tensor::cat(vec![x.clone(), features], 1)
            }
            (Encoding::HashGrid(spec), None) => {
                let features = tensor_op_encoding(
                    x.clone(),
                    self.hash_table.val(),
                    &spec,
                    active_levels,
                    self.rows_by_gather,
                    device,
                );
                Tensor::cat(vec![x.clone(), features], 1)
            }
        };
        let mut h = encoded.clone();
        let layers = self.sdf.len();
        for (l, layer) in self.sdf.iter().enumerate() {
            if self.architecture.skip_at > 0 && l == self.architecture.skip_at {
                h = Tensor::cat(vec![h, encoded.clone()], 1).div_scalar(2f32.sqrt());
            }
            h = layer.forward(h);
            if l + 1 < layers {
                h = softplus(h, 100.0);
            }
        }
        h
    }

    /// r_ψ: radiance `[N]` from features z `[N, F]`, unit normals `[N, 3]`, unit view directions
    /// (camera toward the point) `[N, 3]` and unit light directions (point toward the light)
    /// `[N, 3]`, all in the normalised (= world-oriented) frame. Non-negative.
    pub fn radiance(
        &self,
        features: Tensor<2>,
        normals: Tensor<2>,
        views: Tensor<2>,
        lights: Tensor<2>,
    ) -> Tensor<1> {
        let mut h = Tensor::cat(
            vec![
                features,
                normals,
                fourier(views, self.architecture.view_octaves),
                lights,
            ],
            1,
        );
        let layers = self.radiance.len();
        for (l, layer) in self.radiance.iter().enumerate() {
            h = layer.forward(h);
            if l + 1 < layers {
                h = relu(h);
            }
        }
        let n = h.dims()[0];
        softplus(h, 1.0).reshape([n])
    }
}

/// The rows `indices` (`[M]`) of `table` (`[rows, F]`), `[M, F]`, by `gather` rather than
/// `select`: the two agree forward, but their backward passes differ on a cubecl device.
/// `select`'s is burn-cubecl's `select_assign`, one thread per feature column looping over
/// every index (2 threads for 10⁸ indices a step); `gather`'s is a scatter-add with one thread
/// per value and atomic adds wherever the device adds floats atomically.
///
/// On wgpu `select`'s backward is also **wrong** at the encoding's sizes: 2¹⁸ lookups into
/// 2¹⁵ rows gave gradients off by up to 5.6 on a scale of 3 on lavapipe (burn-cubecl 0.22.1),
/// while `gather`'s matched a host sum (the test below checks both at that size). On flex the
/// serial loop is right and faster: 268 ms against 443 ms for 2²⁰ lookups
/// (`reconstruction/benches/hash_gradient.rs`, this project's 2-core build machine).
pub fn gather_rows(table: Tensor<2>, indices: Tensor<1, Int>) -> Tensor<2> {
    let m = indices.dims()[0];
    let features = table.dims()[1];
    table.gather(0, indices.reshape([m, 1]).expand([m, features]))
}

/// The hash encoding `[N, levels · F]` of `points` (`[N, 3]`) in tensor ops: the corner
/// indices and weights of `hash_lookup`, the table's rows read by `gather` (`by_gather`) or
/// `select`, weighted and summed per level. It runs where the CubeCL kernels do not
/// ([`hash_kernel::kernels_available`]), and is the reference the kernels are tested against.
pub fn tensor_op_encoding(
    points: Tensor<2>,
    table: Tensor<2>,
    spec: &HashGridSpec,
    active_levels: usize,
    by_gather: bool,
    device: &Device,
) -> Tensor<2> {
    let n = points.dims()[0];
    let (indices, weights) = hash_lookup(points, spec, active_levels, device);
    let rows = match by_gather {
        true => gather_rows(table, indices),
        false => table.select(0, indices),
    } * weights;
    rows.reshape([n * spec.levels, 8, spec.features])
        .sum_dim(1)
        .reshape([n, spec.levels * spec.features])
}

/// softplus_β(x) = ln(1 + e^(βx))/β, and x itself where βx > 20: the fused kernel where it
/// runs ([`softplus_kernel::fused_available`]), else the tensor-op reference.
fn softplus<const D: usize>(x: Tensor<D>, beta: f32) -> Tensor<D> {
    match softplus_kernel::fused_available(&x.device()) {
        true => softplus_kernel::softplus(x, beta),
        false => softplus_reference(x, beta),
    }
}

/// softplus_β(x) in tensor ops, the reference the fused kernel is tested against: burn's
/// softplus, but with `ln(1 + ·)` where burn takes `ln_1p`, which on flex is a scalar libm
/// call several times slower than `ln`. x itself where βx > [`softplus_kernel::LINEAR_ABOVE`]
/// (where the two agree to f32 and e^(βx) would overflow soon after). Where e^(βx) < 2⁻²⁴ the
/// sum rounds to 1 and the value reads 0 instead of ≤ 6·10⁻⁸/β, far below anything the field
/// resolves; the gradient there is still e^(βx)/(1 + e^(βx)), the sigmoid, as autodiff
/// differentiates the expression, not its rounded value.
pub fn softplus_reference<const D: usize>(x: Tensor<D>, beta: f32) -> Tensor<D> {
    let linear_above = softplus_kernel::LINEAR_ABOVE;
    let scaled = x.clone().mul_scalar(beta);
    let linear = scaled.clone().greater_elem(linear_above);
    scaled
        .mask_fill(linear.clone(), linear_above)
        .exp()
        .add_scalar(1.0)
        .log()
        .div_scalar(beta)
        .mask_where(linear, x)
}

/// `[x, sin(2^k π x), cos(2^k π x)]` for k < `octaves`.
fn fourier(x: Tensor<2>, octaves: usize) -> Tensor<2> {
    let mut parts = vec![x.clone()];
    for k in 0..octaves {
        let scaled = x
            .clone()
            .mul_scalar(std::f32::consts::PI * (1u32 << k) as f32);
        parts.push(scaled.clone().sin());
        parts.push(scaled.cos());
    }
    Tensor::cat(parts, 1)
}

/// Instant-NGP's spatial hash primes (the x axis' is 1).
const HASH_PRIMES: [u64; 2] = [2_654_435_761, 805_459_861];

/// The corner offsets of a cell, in corner order: bit 0 is x, bit 1 y, bit 2 z.
fn corner_offset(corner: usize) -> [usize; 3] {
    [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1]
}

/// `(a · prime) mod 2^bits` on the device for `0 ≤ a < 2¹⁵` and `bits ≤ 30`, without leaving
/// `i32` (the backends disagree on overflow): with `prime mod 2^bits = lo + 2¹⁶ hi`,
/// `a · lo < 2³¹`, and `(a · hi mod 2^(bits−16)) · 2¹⁶ < 2^bits`. The low bits of a product
/// depend only on the factors' low bits, so this equals the host's 64-bit wrapping product
/// reduced modulo the (power-of-two) table.
fn hash_multiply(a: Tensor<2, Int>, prime: u64, bits: u32) -> Tensor<2, Int> {
    let reduced = prime & ((1u64 << bits) - 1);
    let mask = ((1u64 << bits) - 1) as i32;
    let low = a
        .clone()
        .mul_scalar((reduced & 0xFFFF) as i32)
        .bitwise_and_scalar(mask);
    if bits <= 16 {
        return low;
    }
    let high_mask = ((1u64 << (bits - 16)) - 1) as i32;
    let high = a
        .mul_scalar((reduced >> 16) as i32)
        .bitwise_and_scalar(high_mask)
        .bitwise_left_shift_scalar(16);
    (low + high).bitwise_and_scalar(mask)
}

/// The eight corners of every point's cell at every level, on the device: corner indices into
/// the stacked table `[N · levels · 8]` and trilinear weights `[N · levels · 8, 1]`,
/// point-major, then level, then corner. Levels at or beyond `active_levels` get weight 0 and
/// their level's first row (their features read as zero): the coarse-to-fine activation.
///
/// The same arithmetic as the host reference in the tests, op for op, so the indices agree
/// exactly and the weights to rounding.
fn hash_lookup(
    points: Tensor<2>,
    spec: &HashGridSpec,
    active_levels: usize,
    device: &Device,
) -> (Tensor<1, Int>, Tensor<2>) {
    let n = points.dims()[0];
    let table = spec.table_size();
    let unit = points.clamp(-1.0, 1.0).add_scalar(1.0).mul_scalar(0.5);
    let mut level_indices = Vec::with_capacity(spec.levels);
    let mut level_weights = Vec::with_capacity(spec.levels);
    for level in 0..spec.levels {
        let first_row = (level * table) as i32;
        if level >= active_levels {
            level_indices.push(Tensor::<2, Int>::full([n, 8], first_row, device));
            level_weights.push(Tensor::<2>::zeros([n, 8], device));
            continue;
        }
        let res = spec.resolution(level);
        let scaled = unit
            .clone()
            .mul_scalar(res as f32)
            .clamp_max(res as f32 - 1e-4);
        let cell = scaled.clone().floor().clamp_min(0.0);
        let frac = scaled - cell.clone();
        let cell = cell.int();
        let axis = |t: &Tensor<2, Int>, a: usize| t.clone().slice([0..n, a..a + 1]);
        let frac_axis = |a: usize| frac.clone().slice([0..n, a..a + 1]);
        // Per axis, the two corner coordinates' contributions to the row.
        let dense = (res + 1).pow(3) <= table;
        let contributions: Vec<[Tensor<2, Int>; 2]> = (0..3)
            .map(|a| {
                std::array::from_fn(|o| {
                    let coordinate = axis(&cell, a).add_scalar(o as i32);
                    match (dense, a) {
                        (true, _) => coordinate.mul_scalar(((res + 1).pow(a as u32)) as i32),
                        (false, 0) => coordinate,
                        (false, _) => {
                            hash_multiply(coordinate, HASH_PRIMES[a - 1], spec.log2_table)
                        }
                    }
                })
            })
            .collect();
        let weights_1d: Vec<[Tensor<2>; 2]> = (0..3)
            .map(|a| [frac_axis(a).neg().add_scalar(1.0), frac_axis(a)])
            .collect();
        let mut corners = Vec::with_capacity(8);
        let mut weights = Vec::with_capacity(8);
        for corner in 0..8 {
            let [ox, oy, oz] = corner_offset(corner);
            let (x, y, z) = (
                contributions[0][ox].clone(),
                contributions[1][oy].clone(),
                contributions[2][oz].clone(),
            );
            let row = match dense {
                true => x + y + z,
                false => x
                    .bitwise_xor(y)
                    .bitwise_xor(z)
                    .bitwise_and_scalar((table - 1) as i32),
            };
            corners.push(row.add_scalar(first_row));
            weights.push(
                weights_1d[0][ox].clone() * weights_1d[1][oy].clone() * weights_1d[2][oz].clone(),
            );
        }
        level_indices.push(Tensor::cat(corners, 1));
        level_weights.push(Tensor::cat(weights, 1));
    }
    let count = n * spec.levels * 8;
    let indices = Tensor::stack::<3>(level_indices, 1).reshape([count]);
    let weights = Tensor::stack::<3>(level_weights, 1).reshape([count, 1]);
    (indices, weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// The host reference of [`hash_lookup`]: corner indices (into the stacked table) and
    /// trilinear weights, point-major, then level, then corner.
    struct HostLookup {
        indices: Vec<i32>,
        weights: Vec<f32>,
    }

    fn host_hash_lookup(points: &[f32], spec: &HashGridSpec, active_levels: usize) -> HostLookup {
        let n = points.len() / 3;
        let per_point = spec.levels * 8;
        let table = spec.table_size();
        let resolutions: Vec<usize> = (0..spec.levels).map(|l| spec.resolution(l)).collect();
        let mut indices = vec![0i32; n * per_point];
        let mut weights = vec![0f32; n * per_point];
        indices
            .par_chunks_mut(per_point)
            .zip(weights.par_chunks_mut(per_point))
            .enumerate()
            .for_each(|(p, (idx, w))| {
                let x = &points[3 * p..3 * p + 3];
                for (level, &res) in resolutions.iter().enumerate() {
                    let dense = (res + 1).pow(3) <= table;
                    let mut cell = [0usize; 3];
                    let mut frac = [0f32; 3];
                    for a in 0..3 {
                        let s = ((x[a].clamp(-1.0, 1.0) + 1.0) * 0.5 * res as f32)
                            .min(res as f32 - 1e-4);
                        let c = s.floor().max(0.0);
                        cell[a] = c as usize;
                        frac[a] = s - c;
                    }
                    for corner in 0..8 {
                        let offset = corner_offset(corner);
                        let (cx, cy, cz) = (
                            cell[0] + offset[0],
                            cell[1] + offset[1],
                            cell[2] + offset[2],
                        );
                        let row = if dense {
                            cx + cy * (res + 1) + cz * (res + 1) * (res + 1)
                        } else {
                            ((cx as u64)
                                ^ (cy as u64).wrapping_mul(HASH_PRIMES[0])
                                ^ (cz as u64).wrapping_mul(HASH_PRIMES[1]))
                                as usize
                                % table
                        };
                        let weight: f32 = (0..3)
                            .map(|a| {
                                if offset[a] == 1 {
                                    frac[a]
                                } else {
                                    1.0 - frac[a]
                                }
                            })
                            .product();
                        let k = level * 8 + corner;
                        idx[k] = (level * table + row) as i32;
                        w[k] = if level < active_levels { weight } else { 0.0 };
                    }
                }
            });
        HostLookup { indices, weights }
    }

    fn sdf_at(field: &SceneField, points: &[f32], device: &Device) -> Vec<f32> {
        let n = points.len() / 3;
        let out = field.sdf_and_features(
            transfer::upload(points.to_vec(), [n, 3], device),
            99,
            device,
        );
        let values: Vec<f32> = out
            .slice([0..n, 0..1])
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        values
    }

    #[test]
    fn softplus_is_burns_softplus_and_its_gradient_the_sigmoid() {
        let device = Device::flex().autodiff();
        let xs: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.0025).collect();
        let n = xs.len();
        for beta in [1.0f32, 100.0] {
            let x = transfer::upload(xs.clone(), [n], &device).require_grad();
            let ours = softplus_reference(x.clone(), beta);
            let reference =
                transfer::read_values(burn::tensor::activation::softplus(x.clone(), beta as f64))
                    .unwrap();
            let gradients = ours.clone().sum().backward();
            let gradient = transfer::read_values(x.grad(&gradients).unwrap()).unwrap();
            let ours = transfer::read_values(ours).unwrap();
            for (k, &x) in xs.iter().enumerate() {
                assert!(
                    (ours[k] - reference[k]).abs() <= 1e-6 * (1.0 + reference[k].abs()),
                    "β {beta}, x {x}: {} against burn's {}",
                    ours[k],
                    reference[k]
                );
                let sigmoid = 1.0 / (1.0 + (-beta * x).exp());
                assert!(
                    (gradient[k] - sigmoid).abs() < 1e-5,
                    "β {beta}, x {x}: gradient {} against σ(βx) {sigmoid}",
                    gradient[k]
                );
            }
        }
    }

    #[test]
    fn both_architectures_start_as_the_initial_sphere() {
        let device = Device::flex();
        let points = [
            0.0f32, 0.0, 0.0, 0.9, 0.0, 0.0, 0.0, -0.3, 0.0, 0.2, 0.2, 0.2,
        ];
        for arch in [Architecture::paper(), Architecture::fast(12, 128)] {
            let field = SceneField::new(arch, 1, &device);
            let f = sdf_at(&field, &points, &device);
            // Inside at the centre and at 0.3, outside at 0.9, and zero on the sphere r = 0.6.
            assert!(
                f[0] < -0.2 && f[2] < -0.1 && f[1] > 0.0,
                "{arch:?}: f = {f:?}"
            );
            let on_sphere = sdf_at(&field, &[0.6, 0.0, 0.0, 0.0, -0.6, 0.0], &device);
            // The narrow MLP of the fast configuration starts as a rougher sphere: 64 units
            // average the random weights of the geometric initialisation far less than 256.
            let tolerance = match arch.hash_grid() {
                Some(_) => 0.2,
                None => 0.05,
            };
            assert!(
                on_sphere.iter().all(|v| v.abs() < tolerance),
                "{arch:?}: f on the sphere = {on_sphere:?}"
            );
        }
    }

    #[test]
    fn hash_weights_are_a_partition_of_unity_and_inactive_levels_read_zero() {
        let spec = HashGridSpec {
            levels: 4,
            features: 2,
            log2_table: 10,
            base_resolution: 4,
            max_resolution: 64,
            initial_levels: 2,
        };
        assert_eq!(spec.resolution(0), 4);
        assert_eq!(spec.resolution(3), 64);
        let lookup = host_hash_lookup(&[0.13, -0.71, 0.5], &spec, 2);
        for level in 0..4 {
            let sum: f32 = lookup.weights[level * 8..level * 8 + 8].iter().sum();
            let want = if level < 2 { 1.0 } else { 0.0 };
            assert!((sum - want).abs() < 1e-5, "level {level}: {sum}");
        }
        assert!(
            lookup
                .indices
                .iter()
                .enumerate()
                .all(|(k, &i)| (i as usize) / 1024 == k / 8)
        );
    }

    #[test]
    fn the_density_parameters_start_at_volsdf_defaults() {
        let field = SceneField::new(Architecture::fast(10, 64), 3, &Device::flex());
        let (alpha, beta) = field.alpha_beta(f32::INFINITY);
        assert!((beta - 0.1).abs() < 1e-4 && (alpha - 10.0).abs() < 0.02);
    }

    /// Points spread over the cube, some outside it and on its faces (where the clamps act).
    fn spread_points(n: usize) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(11);
        let mut points: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-1.1f32..1.1)).collect();
        points.extend([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 0.0, 0.0, 0.0]);
        points
    }

    /// The device lookup against the host reference on `device`: every active corner index
    /// equal, every weight to float rounding.
    fn check_device_lookup_against_host(device: &Device) {
        // Dense coarse levels and hashed fine ones, with a table above and below 2¹⁶ rows
        // (the two paths of `hash_multiply`).
        for log2_table in [12, 19] {
            let spec = HashGridSpec {
                levels: 6,
                features: 2,
                log2_table,
                base_resolution: 4,
                max_resolution: 1024,
                initial_levels: 2,
            };
            let active = 5;
            let points = spread_points(400);
            let n = points.len() / 3;
            let host = host_hash_lookup(&points, &spec, active);
            let (indices, weights) = hash_lookup(
                transfer::upload(points.clone(), [n, 3], device),
                &spec,
                active,
                device,
            );
            let indices = transfer::read_ints(indices).unwrap();
            let weights = transfer::read_values(weights).unwrap();
            assert_eq!(indices.len(), host.indices.len());
            for (k, (&got, &want)) in indices.iter().zip(&host.indices).enumerate() {
                let level = (k / 8) % spec.levels;
                if level < active {
                    assert_eq!(
                        got, want as i64,
                        "log2 {log2_table}: index {k} (level {level})"
                    );
                }
                assert!(
                    (weights[k] - host.weights[k]).abs() < 1e-6,
                    "log2 {log2_table}: weight {k}: {} vs {}",
                    weights[k],
                    host.weights[k]
                );
            }
        }
    }

    #[test]
    fn the_device_hash_lookup_is_the_host_reference_on_flex() {
        check_device_lookup_against_host(&Device::flex());
    }

    #[test]
    fn the_device_hash_lookup_is_the_host_reference_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("hash lookup on wgpu") {
            check_device_lookup_against_host(&device);
        }
    }

    /// `gather_rows` against `select` (the reference), values and the table's gradient, on
    /// the autodiff twin of `device`, with repeated indices (rows several corners share).
    /// Reads table rows by `gather` (and, on flex, by `select`) at the hash encoding's scale
    /// (2¹⁸ lookups into 2¹² rows, many repeats) and checks the rows and the table's gradient
    /// against a host sum.
    fn check_row_reads_against_the_host(device: &Device, by_select_too: bool) {
        let autodiff = device.clone().autodiff();
        let (rows, features, m) = (4096, 2, 1 << 18);
        let mut rng = StdRng::seed_from_u64(5);
        let values: Vec<f32> = (0..rows * features).map(|_| rng.random()).collect();
        let indices: Vec<i32> = (0..m).map(|_| rng.random_range(0..rows as i32)).collect();
        let upstream: Vec<f32> = (0..m * features).map(|_| rng.random()).collect();
        let mut expected_rows = Vec::with_capacity(m * features);
        let mut expected_gradient = vec![0f64; rows * features];
        for (k, &row) in indices.iter().enumerate() {
            for f in 0..features {
                expected_rows.push(values[row as usize * features + f]);
                expected_gradient[row as usize * features + f] += upstream[k * features + f] as f64;
            }
        }
        let methods: &[bool] = if by_select_too {
            &[true, false]
        } else {
            &[true]
        };
        for &use_gather in methods {
            let table =
                transfer::upload(values.clone(), [rows, features], &autodiff).require_grad();
            let index = transfer::upload_ints(indices.clone(), [m], &autodiff);
            let picked = match use_gather {
                true => gather_rows(table.clone(), index),
                false => table.clone().select(0, index),
            };
            let weight = transfer::upload(upstream.clone(), [m, features], &autodiff);
            let loss = (picked.clone() * weight).sum();
            let gradients = loss.backward();
            let gradient = table.grad(&gradients).expect("the table has a gradient");
            let method = if use_gather { "gather" } else { "select" };
            assert_eq!(
                transfer::read_values(picked.inner()).unwrap(),
                expected_rows,
                "{method}: rows"
            );
            let gradient = transfer::read_values(gradient).unwrap();
            for (k, (a, b)) in gradient.iter().zip(&expected_gradient).enumerate() {
                assert!(
                    (*a as f64 - b).abs() <= 1e-4 * b.abs().max(1.0),
                    "{method}: gradient {k}: {a} vs the host's {b}"
                );
            }
        }
    }

    #[test]
    fn rows_read_by_gather_and_select_match_the_host_on_flex() {
        check_row_reads_against_the_host(&Device::flex(), true);
    }

    #[test]
    fn rows_read_by_gather_match_the_host_on_wgpu() {
        // Only gather: select's backward is wrong on wgpu at this size (see `gather_rows`).
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("gather on wgpu") {
            check_row_reads_against_the_host(&device, false);
        }
    }
}
