//! The learned photometric-stereo prior: a small CNN on per-pixel observation maps (Ikehata's
//! CNN-PS, ECCV 2018) with Monte-Carlo dropout for its uncertainty (paper, section 3.1).
//!
//! - [`observation_map`]: one pixel's observations as a 32×32 image over the light directions.
//! - [`fit_features`]: what the network is told of the pixel's robust Lambertian fit (its
//!   normal and the share of the light its shading explains).
//! - [`CnnPsNet`]: the network (three strided 3×3 convolutions, a dense layer, dropout with
//!   p = 0.2 after every layer) mapping an observation map and the fit's features to a unit
//!   normal. Told the fit, the network learns where to keep its normal (a Lambertian pixel,
//!   where the fit is exact) and how to correct it (a highlight, a shadow, a sheen).
//! - [`CnnPs`]: inference on a [`PsStack`] — N forward passes with dropout left on, giving the
//!   per-pixel variance (L1 norm of the per-component variances) and the mask of confident
//!   pixels (variance under τ, and the robust Lambertian fit agreeing), and R passes without
//!   dropout, the lights turned about the view axis by evenly spread angles, whose mean is the
//!   network's normal (with R = 0, the dropout passes' mean is, as in the paper). Where the
//!   fit's Lambertian shading explains enough of the pixel's light for how far the two are
//!   apart, the prior's normal is the fit's (a shadow or highlight edge the network misread;
//!   [`takes_fit_normal`]); [`CnnOptions::average_with_fit`] averages the two where they agree.
//! - [`train`]: training from a [`TrainingSource`] of observation maps, fit features and true
//!   normals, by the chord between predicted and true normal ([`TrainLoss`]). The
//!   synthetic data themselves (random normals, light sets and the simulator's analytic BRDFs,
//!   with cast shadows, inter-reflection, sensor noise and saturation) are made outside this
//!   crate, by the application's `training` module, so the reconstruction needs no renderer.
//!
//! Conventions: light directions and normals are in the OpenCV camera frame (x right, y down,
//! z forward; lights and normals face the camera, z < 0). A light `l` falls into the map cell
//! at column `⌊(l.x + 1)/2 · 32⌋` and row `⌊(l.y + 1)/2 · 32⌋` (rows grow with y, i.e.
//! downward, as image rows do). Cell values are the observation divided by the pixel's largest
//! one; a saturated observation (NaN in a [`PsStack`]) counts as that largest, and cells without
//! a light are 0.

use super::photometric::{
    MIN_DIFFUSE_SHARE, NormalMap, RobustOptions, diffuse_share, diffuse_shares, robust, robust_fit,
};
use super::preprocess::PsStack;
use crate::recon::device_rng;
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, Linear, LinearConfig, PaddingConfig2d};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::store::ModuleRecord;
use burn::tensor::activation::relu;
use burn::tensor::{Bytes, Device, DeviceKind, Distribution, Tensor, TensorData};
use nalgebra::Vector3;
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

/// Side of an observation map, cells.
pub const MAP_SIZE: usize = 32;
/// Cells of an observation map.
pub const MAP_CELLS: usize = MAP_SIZE * MAP_SIZE;
/// Dropout probability after every layer, in training and in the Monte-Carlo passes.
pub const DROPOUT: f64 = 0.2;
/// Default confidence threshold on the L1 norm of the normal's variance (the paper's τ_ps).
pub const DEFAULT_TAU: f32 = 0.03;
/// Default number of Monte-Carlo dropout passes, whose spread is the prior's uncertainty (a
/// tenth of the paper's 100: the prior is one term of several and its time counts). Measured
/// at 3, 10, 30 and 100 (5 rotation passes, which give the normal, so its error is the same at
/// any count): on the DiLiGenT ball and the demo object's diffuse, glossy and anisotropic views
/// under 24 LEDs the confident share and the confident-versus-rest error ratio move by at most
/// 0.3 points and 0.02 from 3 to 100; on the brushed metal 3 passes call 9.8 % of its pixels
/// confident (ratio 0.92) against 8.7 % (0.88) at 10 and 8.6 % (0.89) at 30. Each pass costs
/// as much as a rotation pass (the ball: 24 s at 3, 45 s at 10, 353 s at 100 on 2 CPU cores).
pub const DEFAULT_MC_SAMPLES: usize = 10;
/// Default number of rotation passes in a reconstruction ([`CnnOptions::rotations`]). The
/// normal is their mean rather than the dropout passes': the network without dropout is the
/// one training fitted (dropout's mean response is only near it), and its passes differ only
/// in where the map's grid cuts the light set, which their mean averages out. On the DiLiGenT
/// ball (with the weights before their horizon-wall fine-tune, the network alone) 5 rotation
/// passes give 1.69° mean error (10 give 1.78°, within what the grid's cut
/// varies; on rendered views 10 are 0.03–0.1° better than 5) where the mean of 10 dropout
/// passes gives 2.53°. Five keep the prior at one and a half times the time of the dropout
/// passes alone, the bulk of a reconstruction on a CPU.
pub const DEFAULT_ROTATIONS: usize = 5;
/// Default [`CnnOptions::max_disagreement_deg`]. The two estimators' own errors on pixels
/// they can both explain are a few degrees (the CNN's 1–6°, the robust fit's 1–5° on the
/// simulator's materials), so a gap of 12° means at least one of them is off by 6° or more.
/// On the spot cow's rendered views under 24 LEDs, the CNN's pixels beyond 10° of the robust
/// fit are the cast shadows under the head and between the legs, where the CNN, not the fit,
/// is wrong (18°, 20° and 12° mean error on the diffuse, glossy and anisotropic views,
/// against 3.0°, 4.9° and 5.5° for the rest; measured with the weights before their
/// horizon-wall fine-tune, `models/cnn-ps.txt`). Where the fit's shading explains such a
/// pixel, its normal is now taken ([`LAMBERTIAN_SHARE`]), and the disagreements left are
/// mostly highlights, on which the mean of the two ([`CnnOptions::use_fit_normals`]) beats
/// either: widening the bound from 10° to 12° then lowers the error of the glossy and
/// anisotropic rendered views (the demo object and spot, under 24 and 96 LEDs) by 0.04–0.16°,
/// leaves the diffuse ones within 0.01°, lowers the confident pixels' error against the
/// others' on the anisotropic demo view under 24 from 0.51 to 0.46, and raises the brushed
/// metal's confident share from 2.8 % to 4.0 %. (15° gains a little more on the normals but
/// leaves the glossy views only a few dozen unconfident pixels.) These were measured with the
/// network before it was told the fit ([`fit_features`]) and averaged with it; the bound now
/// serves the confidence and [`DISAGREEING_FIT_SHARE`].
pub const DEFAULT_MAX_DISAGREEMENT_DEG: f32 = 12.0;
/// The share of a pixel's light the robust fit's Lambertian shading must account for
/// ([`diffuse_shares`]) before its normal is taken instead of the network's, where the two
/// differ by [`LAMBERTIAN_MIN_DISAGREEMENT_DEG`] or more ([`CnnOptions::use_fit_normals`]): all
/// but the sensor noise. A pixel whose every observation the diffuse model explains is
/// Lambertian under these lights, whatever shadows fell on it, and there the fit is the
/// estimator that is right by construction, while the network misreads the shadows (most of
/// all under a sparse dome, whose map shows a shadowed light as an empty cell). A metal, whose
/// light the diffuse model cannot explain, stays below 0.95 on all its pixels (its fit is
/// 50–60° off), so it keeps the network's normal; so does any pixel with a highlight or more
/// noise than this allows. On the rendered views, 0.95–0.98 give the same errors within
/// 0.05° but for the demo's glossy view under 96 LEDs, which 0.95 costs 0.14°.
pub const LAMBERTIAN_SHARE: f32 = 0.98;
/// How far the network's normal must be from the robust fit's before the fit's is taken on a
/// pixel its shading explains ([`LAMBERTIAN_SHARE`]): beyond what the two estimators' own
/// errors on such a pixel give (1–3°), so that there it is the network that is wrong. On the
/// rendered views (demo object and spot cow, 24 and 96 LEDs), taking the fit from 5° improves
/// every material with a diffuse part; from 3° the demo's diffuse view under 96 LEDs, on
/// which the network is the better of the two, loses 0.06°.
pub const LAMBERTIAN_MIN_DISAGREEMENT_DEG: f32 = 5.0;
/// The share at which the fit's normal is taken where the two disagree beyond
/// [`CnnOptions::max_disagreement_deg`]: a gap that wide means one of them is badly wrong, and
/// on a pixel whose light is mostly diffuse it is the network (a shadow misread, or a
/// highlight's edge), the fit then 5–8° off against the network's 18–22° (spot's glossy view
/// under 24 LEDs). Such a normal is not confident unless the share also reaches
/// [`LAMBERTIAN_SHARE`]. Below about 0.9 are the brushed metal's pixels, whose fit is 50–60°
/// off: at 0.85 its views lose 0.5–0.7°, at 0.93 at most 0.03°.
///
/// Taking the fit's normal also where the two agree, wherever its shading explains all but
/// the noise (a share of 0.992 or more), was measured and rejected: it wins on every rendered
/// view, whose diffuse material is exactly the fit's model under exactly calibrated lights,
/// but costs the real DiLiGenT ball 0.39° (1.54° → 1.93°, with the network before it was told
/// the fit). On a real surface the model is not exact: on the ball's best-explained pixels
/// (share ≥ 0.992) that network was 0.9–1.0° off and the fit 2.1°.
pub const DISAGREEING_FIT_SHARE: f32 = 0.93;

/// Whether the robust fit's normal replaces the network's on a pixel, from the share of its
/// light the fit's Lambertian shading explains, whether the two are
/// [`LAMBERTIAN_MIN_DISAGREEMENT_DEG`] or more apart, and whether they agree within
/// [`CnnOptions::max_disagreement_deg`]. The wider the gap, the less of the light the diffuse
/// model need explain for the fit to be believed over the network.
pub fn takes_fit_normal(fit_share: f32, beyond_lambertian_gap: bool, agrees: bool) -> bool {
    (beyond_lambertian_gap && fit_share >= LAMBERTIAN_SHARE)
        || (!agrees && fit_share >= DISAGREEING_FIT_SHARE)
}

/// Default number of rotation passes of a standalone estimate (`rig normals`), where the
/// normals are the product: on the DiLiGenT ball 30 give 1.20° mean, 1.07° median (5 give
/// 1.20° and 1.09°; with the network before it was told the fit, 30 were 0.04–0.10° better
/// than 5 on three of the four materials of spot's rendered views under 96 LEDs).
pub const STANDALONE_ROTATIONS: usize = 30;
/// The committed weights, relative to the workspace root (beside this crate).
pub const COMMITTED_WEIGHTS: &str = "models/cnn-ps.bin";

/// The committed weights' path in this source tree (resolved at compile time, so `rig` finds
/// them wherever it is run from inside a checkout).
pub fn committed_weights_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(COMMITTED_WEIGHTS)
}

/// Where the network runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ComputeDevice {
    /// burn's pure-Rust CPU backend (flex); faster than wgpu on a software Vulkan driver.
    Cpu,
    /// burn's wgpu backend on the default adapter (a real GPU).
    Wgpu,
}

/// The environment variable that turns a missing Vulkan driver from a skipped wgpu test into a
/// failed one (CI sets it: a wgpu test must not pass silently because the driver is missing).
pub const REQUIRE_VULKAN_VAR: &str = "MVPS_REQUIRE_VULKAN";

/// Whether this machine has a Vulkan driver wgpu can use: an installable client driver
/// manifest (Mesa's lavapipe installs one) or an NVIDIA device node.
pub fn vulkan_driver_present() -> bool {
    let manifests = |dir: &str| std::fs::read_dir(dir).map_or(0, |d| d.count());
    manifests("/usr/share/vulkan/icd.d") + manifests("/etc/vulkan/icd.d") > 0
        || std::path::Path::new("/dev/nvidia0").exists()
}

/// The wgpu device for a test, or `None` (with the reason on stderr) where the machine has no
/// Vulkan driver — unless [`REQUIRE_VULKAN_VAR`] is set, when the missing driver is a failure.
pub fn wgpu_device_for_test(test: &str) -> Option<Device> {
    if vulkan_driver_present() {
        return Some(ComputeDevice::Wgpu.device());
    }
    let message = "no Vulkan driver (no manifest in /usr/share/vulkan/icd.d or \
                   /etc/vulkan/icd.d, no /dev/nvidia0; install mesa-vulkan-drivers)";
    if std::env::var_os(REQUIRE_VULKAN_VAR).is_some() {
        panic!("{test}: {message}, and {REQUIRE_VULKAN_VAR} is set");
    }
    eprintln!("skipping {test}: {message}");
    None
}

impl ComputeDevice {
    /// The burn device.
    pub fn device(self) -> Device {
        match self {
            ComputeDevice::Cpu => Device::flex(),
            ComputeDevice::Wgpu => Device::wgpu(DeviceKind::DefaultDevice),
        }
    }
}

/// Writes one pixel's observation map into `map` (`MAP_CELLS` values, row-major, see the module
/// documentation). Returns false, leaving `map` zero, when no observation is positive.
pub fn observation_map(values: &[f32], lights: &[Vector3<f32>], map: &mut [f32]) -> bool {
    map.fill(0.0);
    let Some(normalised) = normalised_observations(values) else {
        return false;
    };
    let cell = |c: f32| (((c + 1.0) * 0.5 * MAP_SIZE as f32) as usize).min(MAP_SIZE - 1);
    for (&value, light) in normalised.iter().zip(lights) {
        let index = cell(light.y) * MAP_SIZE + cell(light.x);
        // Two lights in one cell: keep the brighter, as one light's observation, not a sum.
        map[index] = map[index].max(value);
    }
    true
}

/// Values of [`fit_features`] per pixel.
pub const FIT_FEATURES: usize = 4;

/// What the network is told of the robust Lambertian fit of one pixel ([`robust_fit`]), from
/// its observations and its lights in the frame its map is drawn in: the fit's unit normal
/// in that frame and the share of the light its shading explains ([`diffuse_share`]); zeros
/// where the fit finds no normal. The network weighs it against what the map shows: on a
/// Lambertian pixel the fit is exact, under a highlight or a shadow it is not.
pub fn fit_features(values: &[f32], lights: &[Vector3<f32>]) -> [f32; FIT_FEATURES] {
    let Some(b) = robust_fit(values, lights, &RobustOptions::default()) else {
        return [0.0; FIT_FEATURES];
    };
    let albedo = b.norm();
    if albedo <= 1e-12 {
        return [0.0; FIT_FEATURES];
    }
    let normal = (b / albedo).cast::<f32>();
    let share = diffuse_share(values, lights, &normal, albedo as f32);
    [normal.x, normal.y, normal.z, share]
}

/// A pixel's observations as its observation map holds them: each divided by the brightest
/// (clamped to [0, 1]), a saturated one (NaN) as 1. `None` when no observation is positive
/// and none saturated: the pixel is unlit.
fn normalised_observations(values: &[f32]) -> Option<Vec<f32>> {
    let brightest = values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0f32, f32::max);
    let saturated = values.iter().any(|v| v.is_nan());
    if brightest <= 0.0 && !saturated {
        return None;
    }
    Some(
        values
            .iter()
            .map(|&value| match value.is_nan() {
                true => 1.0,
                false if brightest > 0.0 => (value / brightest).clamp(0.0, 1.0),
                false => 0.0,
            })
            .collect(),
    )
}

/// The network: observation map `[B, 1, 32, 32]` and [`fit_features`] `[B, 4]` → unit normal
/// `[B, 3]` (OpenCV frame).
#[derive(Module, Debug)]
pub struct CnnPsNet {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    dense: Linear,
    output: Linear,
    /// The fit's features into the dense layer, beside the map's.
    fit_dense: Linear,
    /// The fit's features straight into the output: the fit's normal, weighed by the network.
    fit_output: Linear,
}

/// The network before it was told the robust fit: a record of these weights loads into a
/// [`CnnPsNet`] whose fit layers are zero, which gives the same normals.
#[derive(Module, Debug)]
struct MapOnlyNet {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    dense: Linear,
    output: Linear,
}

impl CnnPsNet {
    /// A freshly initialised network on `device`.
    pub fn new(device: &Device) -> Self {
        let conv = |input, output| {
            Conv2dConfig::new([input, output], [3, 3])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        Self {
            // 32×32 → 16×16 → 8×8 → 4×4: strides keep inference of ~20k pixels × 10 passes
            // within seconds on a CPU.
            conv1: conv(1, 32),
            conv2: conv(32, 32),
            conv3: conv(32, 64),
            dense: LinearConfig::new(64 * 4 * 4, 128).init(device),
            output: LinearConfig::new(128, 3).init(device),
            // Zero at first, so that a network trained on the maps alone starts where it was.
            fit_dense: LinearConfig::new(FIT_FEATURES, 128)
                .with_initializer(Initializer::Zeros)
                .init(device),
            fit_output: LinearConfig::new(FIT_FEATURES, 3)
                .with_bias(false)
                .with_initializer(Initializer::Zeros)
                .init(device),
        }
    }

    /// Unit normals of a batch of maps; with `dropout`, every layer's output is dropped at
    /// p = [`DROPOUT`] (training, and the Monte-Carlo passes at inference; burn's own dropout
    /// layer switches itself off outside autodiff, which MC dropout must not).
    pub fn forward(&self, maps: Tensor<4>, fits: Tensor<2>, dropout: bool) -> Tensor<2> {
        let x = Self::drop(relu(self.conv1.forward(maps)), dropout);
        let x = Self::drop(relu(self.conv2.forward(x)), dropout);
        let x = Self::drop(relu(self.conv3.forward(x)), dropout);
        let x: Tensor<2> = x.flatten(1, 3);
        let x = Self::drop(
            relu(self.dense.forward(x) + self.fit_dense.forward(fits.clone())),
            dropout,
        );
        let raw = self.output.forward(x) + self.fit_output.forward(fits);
        let length = raw
            .clone()
            .powi_scalar(2)
            .sum_dim(1)
            .sqrt()
            .add_scalar(1e-6)
            .repeat_dim(1, 3);
        raw / length
    }

    fn drop<const D: usize>(x: Tensor<D>, dropout: bool) -> Tensor<D> {
        if !dropout {
            return x;
        }
        let mask = dropout_mask(&x, 1.0 - DROPOUT);
        x * mask
    }

    /// The weights as a burnpack byte buffer (burn's recorder format).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let bytes = self
            .valid()
            .into_record()
            .into_bytes()
            .map_err(|e| anyhow::anyhow!("serialising the CNN-PS weights: {e:?}"))?;
        Ok(bytes.to_vec())
    }

    /// A network on `device` with the weights of a burnpack byte buffer; `source` names where
    /// the bytes came from, for the error.
    pub fn from_bytes(bytes: Vec<u8>, device: &Device, source: &str) -> Result<Self> {
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes))
            .map_err(|e| anyhow::anyhow!("{source} is not a burnpack weights file: {e:?}"))?;
        let error = match Self::new(device).try_load_record(record.clone()) {
            Ok(net) => return Ok(net),
            Err(e) => e,
        };
        // Weights of the network before it was told the fit: their layers, zero fit layers.
        match MapOnlyNet::new_like(device).try_load_record(record) {
            Ok(old) => Ok(Self {
                conv1: old.conv1,
                conv2: old.conv2,
                conv3: old.conv3,
                dense: old.dense,
                output: old.output,
                ..Self::new(device)
            }),
            Err(_) => Err(anyhow::anyhow!(
                "{source} does not hold this CNN-PS network's weights: {error:?}"
            )),
        }
    }

    /// Saves the weights to `path` (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        crate::files::write_atomically(path, &self.to_bytes()?)
    }

    /// Loads weights saved by [`CnnPsNet::save`].
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| {
            format!(
                "cannot read the CNN-PS weights {} (train them with `rig train-ps`)",
                path.display()
            )
        })?;
        Self::from_bytes(bytes, device, &path.display().to_string())
    }
}

impl MapOnlyNet {
    fn new_like(device: &Device) -> Self {
        let net = CnnPsNet::new(device);
        Self {
            conv1: net.conv1,
            conv2: net.conv2,
            conv3: net.conv3,
            dense: net.dense,
            output: net.output,
        }
    }
}

/// Settings of [`CnnPs::estimate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CnnOptions {
    /// Monte-Carlo dropout passes (1 or more).
    pub mc_samples: usize,
    /// A pixel is confident where the L1 norm of its normal's variance is below this.
    pub tau: f32,
    /// Pixels per forward pass (memory against overhead).
    pub batch: usize,
    /// Seed of the dropout masks, so a run is repeatable.
    pub seed: u64,
    /// Turn the lights about the view axis by a different angle in each Monte-Carlo pass (and
    /// the normal back): test-time rotation augmentation on top of the dropout.
    pub rotate_passes: bool,
    /// Passes of the network without dropout, the lights turned by evenly spread angles, whose
    /// mean is the normal; the Monte-Carlo passes then give only the variance. 0: the normal is
    /// the Monte-Carlo passes' mean, as in the paper. See [`DEFAULT_ROTATIONS`].
    pub rotations: usize,
    /// A normal is confident only where the robust Lambertian fit ([`robust`]) finds a normal
    /// within this many degrees of it: two estimators that fail in different ways (the network
    /// under a cast shadow or a light set unlike its training's, the fit under a specular
    /// lobe) rarely agree on a wrong normal. `f32::INFINITY`: no such check. See
    /// [`DEFAULT_MAX_DISAGREEMENT_DEG`].
    pub max_disagreement_deg: f32,
    /// Where the fit's Lambertian shading explains enough of the pixel's light for how far
    /// the network's normal is from the fit's ([`takes_fit_normal`]), the normal is the fit's,
    /// confident where the shading explains all but the noise ([`LAMBERTIAN_SHARE`]). Off:
    /// the network's normal alone.
    pub use_fit_normals: bool,
    /// With [`Self::use_fit_normals`], where the robust fit agrees (within
    /// [`Self::max_disagreement_deg`]) the normal is the mean of the network's and the fit's.
    /// Off by default: the network is told the fit ([`fit_features`]) and has weighed it
    /// already, so the mean counts the fit twice. It helps only where the surface is exactly
    /// Lambertian (the simulator's diffuse material, on which the fit is exact) and costs every
    /// other surface, the real DiLiGenT ball (1.20° → 1.49°) and glossy views (the cow's under
    /// 24 LEDs 3.07° → 3.52°) among them. (It was the default of the network that was not told
    /// the fit, on which it won most views.)
    pub average_with_fit: bool,
}

impl Default for CnnOptions {
    fn default() -> Self {
        Self {
            mc_samples: DEFAULT_MC_SAMPLES,
            tau: DEFAULT_TAU,
            batch: 4096,
            seed: 0,
            rotate_passes: true,
            rotations: DEFAULT_ROTATIONS,
            max_disagreement_deg: DEFAULT_MAX_DISAGREEMENT_DEG,
            use_fit_normals: true,
            average_with_fit: false,
        }
    }
}

/// What the learned prior gives for one view.
#[derive(Debug, Clone, PartialEq)]
pub struct CnnNormals {
    /// Mean normals over the passes (and the albedo that fits them in least squares).
    pub map: NormalMap,
    /// Per pixel, the L1 norm of the per-component variance of the normal over the passes;
    /// zero where no normal was estimated.
    pub variance: Vec<f32>,
    /// Pixels with a normal whose variance is below τ, whose light the normal's diffuse
    /// shading accounts for at least [`MIN_DIFFUSE_SHARE`] of (see there), and near which the
    /// robust fit finds its own normal ([`CnnOptions::max_disagreement_deg`]).
    pub confident: Vec<bool>,
}

impl CnnNormals {
    /// Share of the estimated pixels that are confident (0–1).
    pub fn confident_share(&self) -> f64 {
        let estimated = self.map.normals.iter().filter(|n| **n != [0.0; 3]).count();
        let confident = self.confident.iter().filter(|&&c| c).count();
        confident as f64 / estimated.max(1) as f64
    }
}

/// The learned prior, ready for inference.
#[derive(Debug)]
pub struct CnnPs {
    net: CnnPsNet,
    device: Device,
}

impl CnnPs {
    /// Wraps a network (on its inference device).
    pub fn new(net: CnnPsNet, device: Device) -> Self {
        Self { net, device }
    }

    /// Loads weights from `path` onto `device`.
    pub fn load(path: &Path, device: ComputeDevice) -> Result<Self> {
        let device = device.device();
        Ok(Self::new(CnnPsNet::load(path, &device)?, device))
    }

    /// Normals, variance and confidence of every masked pixel of `stack`.
    pub fn estimate(&self, stack: &PsStack, options: &CnnOptions) -> Result<CnnNormals> {
        if options.mc_samples == 0 {
            bail!("the number of Monte-Carlo passes must be at least 1");
        }
        if stack.lights.len() != stack.images.len() {
            bail!(
                "{} images but {} lights",
                stack.images.len(),
                stack.lights.len()
            );
        }
        let n = stack.pixel_count();
        let pixels: Vec<usize> = (0..n).filter(|&i| stack.mask[i]).collect();
        let mut normals = vec![[0.0f32; 3]; n];
        let mut albedo = vec![0.0f32; n];
        let mut variance = vec![0.0f32; n];
        let mut confident = vec![false; n];
        self.device.seed(options.seed);
        let spread = |passes: usize| -> Vec<f32> {
            (0..passes)
                .map(|pass| std::f32::consts::TAU * pass as f32 / passes as f32)
                .collect()
        };
        // Each pass sees the lights turned about the view axis by its own angle and its normal
        // is turned back: the passes then also average out where the map's grid happens to cut
        // the light set.
        let mc_angles = match options.rotate_passes {
            true => spread(options.mc_samples),
            false => vec![0.0; options.mc_samples],
        };
        let rotation_angles = spread(options.rotations);
        let passes = mc_angles.len() + rotation_angles.len();
        // All passes of a chunk go through the network at once: `batch` maps a forward (in two
        // calls where there are rotation passes, which run without dropout).
        let chunk_pixels = (options.batch / passes).max(1);
        // The robust Lambertian fit, for the agreement check and the fit-taking rules.
        let fitted = (options.max_disagreement_deg.is_finite() || options.use_fit_normals)
            .then(|| robust(stack, &RobustOptions::default()));
        let fit_shares = match (&fitted, options.use_fit_normals) {
            (Some(fitted), true) => diffuse_shares(stack, fitted),
            _ => vec![0.0; n],
        };
        let lambertian_cosine = LAMBERTIAN_MIN_DISAGREEMENT_DEG.to_radians().cos();
        let min_cosine = match options.max_disagreement_deg.is_finite() {
            true => options.max_disagreement_deg.to_radians().cos(),
            false => -1.0,
        };
        for chunk in pixels.chunks(chunk_pixels) {
            let b = chunk.len();
            let inputs = MapInputs::of(stack, chunk);
            let lit = inputs.lit.clone();
            let on_device = inputs.upload(&self.device);
            // Per pixel, the matrix from its viewing frame into the camera's.
            let frames = crate::recon::transfer::upload(
                chunk
                    .iter()
                    .flat_map(|&i| {
                        let m = stack.view_frame(i).inverse().into_inner();
                        (0..3)
                            .flat_map(move |r| (0..3).map(move |c| m[(r, c)]))
                            .collect::<Vec<f32>>()
                    })
                    .collect(),
                [b, 3, 3],
                &self.device,
            );
            // The passes at `angles` (with dropout or not), each normal turned back by its
            // angle and into the camera frame: their sum and sum of squares, on the device.
            let passes_summed = |angles: &[f32], dropout: bool| -> (Tensor<2>, Tensor<2>) {
                let maps: Vec<Tensor<4>> =
                    angles.iter().map(|&angle| on_device.maps(angle)).collect();
                let fits: Vec<Tensor<2>> =
                    angles.iter().map(|&angle| on_device.fits(angle)).collect();
                let out = self
                    .net
                    .forward(Tensor::cat(maps, 0), Tensor::cat(fits, 0), dropout);
                let mut sum = Tensor::<2>::zeros([b, 3], &self.device);
                let mut sum_sq = Tensor::<2>::zeros([b, 3], &self.device);
                for (pass, &angle) in angles.iter().enumerate() {
                    let (sin, cos) = angle.sin_cos();
                    let v = out.clone().slice([pass * b..(pass + 1) * b, 0..3]);
                    let component = |c: usize| v.clone().slice([0..b, c..c + 1]);
                    let in_view_frame = Tensor::cat(
                        vec![
                            component(0).mul_scalar(cos) + component(1).mul_scalar(sin),
                            component(1).mul_scalar(cos) - component(0).mul_scalar(sin),
                            component(2),
                        ],
                        1,
                    );
                    let turned: Tensor<2> = (frames.clone()
                        * in_view_frame.reshape([b, 1, 3]).expand([b, 3, 3]))
                    .sum_dim(2)
                    .reshape([b, 3]);
                    sum_sq = sum_sq + turned.clone().powi_scalar(2);
                    sum = sum + turned;
                }
                (sum, sum_sq)
            };
            // One pass is the network as trained to be used, without dropout; more are the
            // Monte-Carlo passes.
            let (mc_sum, mc_sum_sq) = passes_summed(&mc_angles, mc_angles.len() > 1);
            let mut summed = vec![mc_sum, mc_sum_sq];
            if !rotation_angles.is_empty() {
                summed.push(passes_summed(&rotation_angles, false).0);
            }
            // The chunk's one readback: the sums over the passes, not every pass's output.
            let columns = 3 * summed.len();
            let sums = crate::recon::transfer::read_values(Tensor::cat(summed, 1))
                .context("reading the network's output")?;
            let mc_passes = mc_angles.len() as f64;
            for (k, &i) in chunk.iter().enumerate() {
                if !lit[k] {
                    continue;
                }
                let row = &sums[k * columns..(k + 1) * columns];
                let mc_sum = Vector3::new(row[0] as f64, row[1] as f64, row[2] as f64);
                let mc_sum_sq = Vector3::new(row[3] as f64, row[4] as f64, row[5] as f64);
                let mean = match rotation_angles.is_empty() {
                    true => mc_sum,
                    false => Vector3::new(row[6] as f64, row[7] as f64, row[8] as f64),
                };
                if mean.norm() < 1e-9 {
                    continue;
                }
                let var: f64 = (0..3)
                    .map(|c| (mc_sum_sq[c] / mc_passes - (mc_sum[c] / mc_passes).powi(2)).max(0.0))
                    .sum();
                let mut normal = mean.normalize().cast::<f32>();
                let mut agrees = true;
                let mut confident_fit = false;
                if let Some(fitted) = &fitted {
                    // A pixel the fit cannot estimate (too few lit lights) agrees with nothing.
                    let fitted = Vector3::from(fitted.normals[i]);
                    let cosine = normal.dot(&fitted);
                    agrees = cosine >= min_cosine;
                    if options.use_fit_normals {
                        let share = fit_shares[i];
                        if takes_fit_normal(share, cosine < lambertian_cosine, agrees) {
                            normal = fitted;
                            // Confident only where the shading explains all but the noise.
                            confident_fit = share >= LAMBERTIAN_SHARE;
                        } else if agrees && options.average_with_fit {
                            normal = (normal + fitted).normalize();
                        }
                    }
                }
                normals[i] = [normal.x, normal.y, normal.z];
                variance[i] = var as f32;
                confident[i] = ((var as f32) < options.tau && agrees) || confident_fit;
            }
            let albedos: Vec<(usize, f32)> = chunk
                .par_iter()
                .filter(|&&i| normals[i] != [0.0; 3])
                .map(|&i| {
                    let values: Vec<f32> = stack.images.iter().map(|im| im[i]).collect();
                    let normal = Vector3::from(normals[i]);
                    (i, fitted_albedo(&values, &stack.lights_at(i), &normal))
                })
                .collect();
            for (i, value) in albedos {
                albedo[i] = value;
            }
        }
        let map = NormalMap {
            width: stack.width,
            height: stack.height,
            normals,
            albedo,
        };
        for (confident, share) in confident.iter_mut().zip(diffuse_shares(stack, &map)) {
            *confident &= share >= MIN_DIFFUSE_SHARE;
        }
        Ok(CnnNormals {
            map,
            variance,
            confident,
        })
    }
}

/// An inverted-dropout mask shaped like `x`: each element independently `1/keep` with
/// probability `keep`, else 0, drawn from the backend's seeded generator.
///
/// On flex the backend's generator is one ChaCha stream filled on one thread, about 17 ns a
/// Bernoulli draw: at 4 096 maps a forward pass that is ~0.6 s, as long as the network itself.
/// There the tensor lives in host memory anyway, so the mask is filled on the host instead, in
/// parallel: element `i` is kept when [`device_rng::splitmix64`] of `i` and a key drawn from
/// the backend's generator falls below `keep`. That is still repeatable from the device's seed,
/// and the same whatever the thread count. Elsewhere (a GPU) the device draws the mask.
pub(crate) fn dropout_mask<const D: usize>(x: &Tensor<D>, keep: f64) -> Tensor<D> {
    let device = x.device();
    if !crate::recon::transfer::is_host_memory(&device) {
        return x
            .random_like(Distribution::Bernoulli(keep))
            .mul_scalar(1.0 / keep);
    }
    let key = crate::recon::transfer::read_values(Tensor::<1>::random(
        [2],
        Distribution::Uniform(0.0, 1.0),
        &device,
    ))
    .map(|k| (u64::from(k[0].to_bits()) << 32) | u64::from(k[1].to_bits()))
    // Flex reading back its own host memory: a failure is a burn defect, and a silent fixed
    // key would give every MC pass the same mask (and the prior a variance of zero).
    .expect("flex reads back the two key draws from its own memory");
    let shape = x.dims();
    let mut values = vec![0.0f32; shape.iter().product()];
    fill_dropout_mask(&mut values, key, keep);
    Tensor::from_data(TensorData::new(values, shape), &device)
}

/// Fills `values` with an inverted-dropout mask keyed by `key`: element `i` is `1/keep` where
/// the top 24 bits of [`device_rng::splitmix64`] of `i` and the key fall below `keep · 2²⁴`,
/// else 0. A function of the key and the index alone, so any split across threads gives the
/// same mask.
fn fill_dropout_mask(values: &mut [f32], key: u64, keep: f64) {
    let threshold = (keep * f64::from(1u32 << 24)).round() as u64;
    let scale = (1.0 / keep) as f32;
    const CHUNK: usize = 1 << 16;
    values
        .par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(chunk, values)| {
            let first = (chunk * CHUNK) as u64;
            for (index, value) in (first..).zip(values.iter_mut()) {
                let hash = device_rng::splitmix64(key ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                *value = if hash >> 40 < threshold { scale } else { 0.0 };
            }
        });
}

/// A chunk of pixels' observations, prepared once for all Monte-Carlo passes: each light's
/// value normalised as [`observation_map`] does (by the pixel's brightest; a saturated one
/// reads 1) and its direction in the pixel's viewing frame. The maps themselves are assembled
/// on the device, per pass ([`DeviceMapInputs::maps`]).
struct MapInputs {
    /// Pixels.
    pixels: usize,
    /// Lights per pixel.
    lights: usize,
    /// `[pixels · lights]`: the values as the map holds them (all zero for an unlit pixel).
    normalised: Vec<f32>,
    /// `[pixels · lights]`: the light directions' x and y in each pixel's viewing frame.
    x: Vec<f32>,
    y: Vec<f32>,
    /// Per pixel: whether any observation is positive (or saturated).
    lit: Vec<bool>,
    /// `[pixels · FIT_FEATURES]`: [`fit_features`] in each pixel's viewing frame.
    fits: Vec<f32>,
}

/// One pixel's part of [`MapInputs`]: normalised values, light x, light y, lit.
type PixelMapInputs = (Vec<f32>, Vec<f32>, Vec<f32>, bool, [f32; FIT_FEATURES]);

impl MapInputs {
    fn of(stack: &PsStack, chunk: &[usize]) -> Self {
        let lights = stack.images.len();
        let per_pixel: Vec<PixelMapInputs> = chunk
            .par_iter()
            .map(|&i| {
                let values: Vec<f32> = stack.images.iter().map(|im| im[i]).collect();
                let observed = normalised_observations(&values);
                let lit = observed.is_some();
                let normalised = observed.unwrap_or_else(|| vec![0.0; values.len()]);
                let frame = stack.view_frame(i);
                let in_view_frame: Vec<Vector3<f32>> =
                    stack.lights_at(i).iter().map(|l| frame * l).collect();
                let fits = fit_features(&values, &in_view_frame);
                let (x, y) = in_view_frame.iter().map(|l| (l.x, l.y)).unzip();
                (normalised, x, y, lit, fits)
            })
            .collect();
        let mut inputs = MapInputs {
            pixels: chunk.len(),
            lights,
            normalised: Vec::with_capacity(chunk.len() * lights),
            x: Vec::with_capacity(chunk.len() * lights),
            y: Vec::with_capacity(chunk.len() * lights),
            lit: Vec::with_capacity(chunk.len()),
            fits: Vec::with_capacity(chunk.len() * FIT_FEATURES),
        };
        for (normalised, x, y, lit, fits) in per_pixel {
            inputs.fits.extend(fits);
            inputs.normalised.extend(normalised);
            inputs.x.extend(x);
            inputs.y.extend(y);
            inputs.lit.push(lit);
        }
        inputs
    }

    fn upload(self, device: &Device) -> DeviceMapInputs {
        let shape = [self.pixels, self.lights];
        let up = |v: Vec<f32>| crate::recon::transfer::upload(v, shape, device);
        DeviceMapInputs {
            normalised: up(self.normalised),
            x: up(self.x),
            y: up(self.y),
            fits: crate::recon::transfer::upload(self.fits, [self.pixels, FIT_FEATURES], device),
        }
    }
}

/// [`MapInputs`] on the device.
struct DeviceMapInputs {
    normalised: Tensor<2>,
    x: Tensor<2>,
    y: Tensor<2>,
    fits: Tensor<2>,
}

impl DeviceMapInputs {
    /// The fit's features `[pixels, FIT_FEATURES]` with its normal turned by `angle` about the
    /// view axis, as [`Self::maps`] turns the lights.
    fn fits(&self, angle: f32) -> Tensor<2> {
        let [pixels, _] = self.fits.dims();
        let (sin, cos) = angle.sin_cos();
        let column = |c: usize| self.fits.clone().slice([0..pixels, c..c + 1]);
        Tensor::cat(
            vec![
                column(0).mul_scalar(cos) - column(1).mul_scalar(sin),
                column(0).mul_scalar(sin) + column(1).mul_scalar(cos),
                column(2),
                column(3),
            ],
            1,
        )
    }

    /// The observation maps `[pixels, 1, 32, 32]` with the lights turned by `angle` about the
    /// view axis: each light's value scattered into its cell, the brighter kept where two
    /// share one — [`observation_map`]'s arithmetic, op for op.
    fn maps(&self, angle: f32) -> Tensor<4> {
        let [pixels, _] = self.normalised.dims();
        let (sin, cos) = angle.sin_cos();
        let turned_x = self.x.clone().mul_scalar(cos) - self.y.clone().mul_scalar(sin);
        let turned_y = self.x.clone().mul_scalar(sin) + self.y.clone().mul_scalar(cos);
        let cell = |c: Tensor<2>| {
            c.add_scalar(1.0)
                .mul_scalar(0.5 * MAP_SIZE as f32)
                .floor()
                .clamp(0.0, (MAP_SIZE - 1) as f32)
                .int()
        };
        let index = cell(turned_y).mul_scalar(MAP_SIZE as i32) + cell(turned_x);
        Tensor::<2>::zeros([pixels, MAP_CELLS], &self.normalised.device())
            .scatter(
                1,
                index,
                self.normalised.clone(),
                burn::tensor::IndexingUpdateOp::Max,
            )
            .reshape([pixels, 1, MAP_SIZE, MAP_SIZE])
    }
}

/// The albedo that best explains the lit, unsaturated observations under `normal` (Lambertian
/// least squares with the normal fixed).
fn fitted_albedo(values: &[f32], lights: &[Vector3<f32>], normal: &Vector3<f32>) -> f32 {
    let (mut numerator, mut denominator) = (0.0f32, 0.0f32);
    for (&v, l) in values.iter().zip(lights) {
        let shading = normal.dot(l);
        if v.is_finite() && v > 0.0 && shading > 0.0 {
            numerator += v * shading;
            denominator += shading * shading;
        }
    }
    if denominator > 0.0 {
        numerator / denominator
    } else {
        0.0
    }
}

/// Training pixels: observation maps ([`MAP_CELLS`] values each, as [`observation_map`] lays
/// them out), the robust fit's [`fit_features`] ([`FIT_FEATURES`] each) and the true unit
/// normals (3 each), all in the frame the maps are drawn in.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainingBatch {
    /// `[pixels, 1, 32, 32]`, flattened.
    pub maps: Vec<f32>,
    /// `[pixels, FIT_FEATURES]`, flattened.
    pub fits: Vec<f32>,
    /// `[pixels, 3]`, flattened.
    pub normals: Vec<f32>,
}

impl TrainingBatch {
    /// Pixels in the batch.
    pub fn len(&self) -> usize {
        self.normals.len() / 3
    }

    /// Whether the batch holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.normals.is_empty()
    }

    /// Appends one pixel from its observations `values` under `lights` and its true normal.
    pub fn push(&mut self, values: &[f32], lights: &[Vector3<f32>], normal: &Vector3<f32>) {
        let start = self.maps.len();
        self.maps.resize(start + MAP_CELLS, 0.0);
        observation_map(values, lights, &mut self.maps[start..]);
        self.fits.extend(fit_features(values, lights));
        self.normals.extend_from_slice(normal.as_slice());
    }

    /// The network's inputs on `device`: maps `[pixels, 1, 32, 32]` and fits.
    pub fn inputs(&self, device: &Device) -> (Tensor<4>, Tensor<2>) {
        let count = self.len();
        (
            Tensor::<4>::from_data(
                TensorData::new(self.maps.clone(), [count, 1, MAP_SIZE, MAP_SIZE]),
                device,
            ),
            Tensor::<2>::from_data(
                TensorData::new(self.fits.clone(), [count, FIT_FEATURES]),
                device,
            ),
        )
    }
}

/// A seeded source of training pixels for [`train`]: `batch(n)` gives `n` of them. The
/// training data are synthesised outside this crate (the application renders them with the
/// simulator's BRDFs), so the reconstruction depends on no renderer.
pub trait TrainingSource {
    /// The next `pixels` pixels.
    fn batch(&mut self, pixels: usize) -> TrainingBatch;
}

/// What [`train`] minimises per pixel, between the predicted and the true unit normal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TrainLoss {
    /// The chord |n̂ − n| = 2 sin(θ/2), which grows as the angle θ does: the error is measured
    /// in degrees, so a 1° pixel weighs a thirtieth of a 30° one.
    #[default]
    Chord,
    /// 1 − cos θ ≈ θ²/2, which weighs a metal's 30° a thousand times a Lambertian pixel's 1°
    /// and leaves the easy pixels' precision unlearnt. It trained the committed weights' first
    /// three runs; the chord then took the DiLiGenT ball from 1.69° to 1.20° (network alone).
    Cosine,
}

/// Settings of [`train`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Pixels per step.
    pub batch: usize,
    /// Seed of the weights' initialisation and of the training data.
    pub seed: u64,
    /// Adam's learning rate at the start (cosine decay to a tenth of it).
    pub learning_rate: f64,
    /// L2 penalty on the weights (the paper's eq. 4), applied by Adam as weight decay.
    pub weight_decay: f32,
    /// Weights to start from (to train a network further); `None` starts from a fresh
    /// initialisation seeded by `seed`.
    pub init_weights: Option<std::path::PathBuf>,
    /// The loss.
    pub loss: TrainLoss,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 24_000,
            batch: 256,
            seed: 1,
            learning_rate: 2e-3,
            weight_decay: 1e-5,
            init_weights: None,
            loss: TrainLoss::default(),
        }
    }
}

/// Progress of [`train`], reported every `report_every` steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainProgress {
    /// Steps done.
    pub step: usize,
    /// Mean training loss ([`TrainConfig::loss`]) since the last report.
    pub loss: f32,
    /// Mean angular error on the fixed validation set, degrees.
    pub validation_deg: f64,
    /// Steps per second since the start.
    pub steps_per_s: f64,
}

/// Mean angular error, degrees, of `net` (no dropout) on a validation batch.
pub fn validation_error(net: &CnnPsNet, batch: &TrainingBatch, device: &Device) -> f64 {
    let count = batch.len();
    let (maps, fits) = batch.inputs(device);
    let out = net.forward(maps, fits, false).into_data();
    let predicted = out.as_slice::<f32>().unwrap_or(&[]);
    predicted
        .chunks_exact(3)
        .zip(batch.normals.chunks_exact(3))
        .map(|(p, t)| {
            let dot = (p[0] * t[0] + p[1] * t[1] + p[2] * t[2]).clamp(-1.0, 1.0);
            dot.acos().to_degrees() as f64
        })
        .sum::<f64>()
        / count.max(1) as f64
}

/// Trains a network (from scratch, or further from `config.init_weights`) on `device` (whose
/// autodiff twin does the training) and returns it on `device`. `source(seed)` gives the
/// training data seeded by `seed`: one source for the fixed validation set, one for the
/// training batches, both seeded from `config.seed`. `report` is called every `report_every`
/// steps and after the last, and may save a checkpoint.
pub fn train<S: TrainingSource>(
    config: &TrainConfig,
    device: &Device,
    source: impl Fn(u64) -> S,
    report_every: usize,
    mut report: impl FnMut(&TrainProgress, &CnnPsNet) -> Result<()>,
) -> Result<CnnPsNet> {
    if config.steps == 0 || config.batch == 0 {
        bail!("training needs at least one step of at least one pixel");
    }
    let autodiff = device.clone().autodiff();
    autodiff.seed(config.seed);
    let mut net = match &config.init_weights {
        Some(path) => CnnPsNet::load(path, &autodiff)?,
        None => CnnPsNet::new(&autodiff),
    };
    let mut optimiser = AdamConfig::new()
        .with_weight_decay(Some(WeightDecayConfig::new(config.weight_decay)))
        .init();
    let validation = source(config.seed ^ 0x05EE_D0F7_A11D).batch(512);
    // One generator per worker thread would reorder samples with the thread count; one
    // generator, batch by batch, keeps the data a function of the seed alone.
    let mut synthesizer = source(config.seed);
    let started = Instant::now();
    let (mut loss_sum, mut loss_count) = (0.0f64, 0usize);
    for step in 1..=config.steps {
        let batch = synthesizer.batch(config.batch);
        let (maps, fits) = batch.inputs(&autodiff);
        let truth =
            Tensor::<2>::from_data(TensorData::new(batch.normals, [config.batch, 3]), &autodiff);
        let predicted = net.forward(maps, fits, true);
        let loss = match config.loss {
            // The small constant keeps the square root's gradient finite at a perfect normal.
            TrainLoss::Chord => (predicted - truth)
                .powi_scalar(2)
                .sum_dim(1)
                .add_scalar(1e-8)
                .sqrt()
                .mean(),
            TrainLoss::Cosine => (predicted * truth).sum_dim(1).neg().add_scalar(1.0).mean(),
        };
        loss_sum += loss.clone().into_scalar::<f32>() as f64;
        loss_count += 1;
        let gradients = GradientsParams::from_grads(loss.backward(), &net);
        let progress = (step - 1) as f64 / config.steps as f64;
        let rate = config.learning_rate
            * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()));
        net = optimiser.step(rate, net, gradients);
        if step % report_every.max(1) == 0 || step == config.steps {
            let inference = net.valid();
            let validation_deg = validation_error(&inference, &validation, device);
            report(
                &TrainProgress {
                    step,
                    loss: (loss_sum / loss_count.max(1) as f64) as f32,
                    validation_deg,
                    steps_per_s: step as f64 / started.elapsed().as_secs_f64().max(1e-9),
                },
                &inference,
            )?;
            (loss_sum, loss_count) = (0.0, 0);
        }
    }
    Ok(net.valid())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::priors::photometric::{angular_error, least_squares};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_fit_is_taken_with_less_of_the_light_explained_the_wider_the_two_disagree() {
        // Agreeing within the Lambertian gap: not the fit, however well it explains the light.
        assert!(!takes_fit_normal(1.0, false, true));
        // Apart by the gap: only where the shading explains all but the noise.
        assert!(takes_fit_normal(LAMBERTIAN_SHARE, true, true));
        assert!(!takes_fit_normal(0.97, true, true));
        // Beyond the agreement bound: a mostly diffuse pixel takes the fit, a metal's not.
        assert!(takes_fit_normal(0.95, true, false));
        assert!(takes_fit_normal(DISAGREEING_FIT_SHARE, true, false));
        assert!(!takes_fit_normal(0.85, true, false));
    }

    #[test]
    fn dropout_masks_keep_each_element_independently_at_the_keep_rate() {
        let keep = 1.0 - DROPOUT;
        let n = 1 << 20;
        let mut mask = vec![0.0f32; n];
        fill_dropout_mask(&mut mask, 0x1234_5678_9ABC_DEF0, keep);
        let scale = (1.0 / keep) as f32;
        assert!(mask.iter().all(|&m| m == 0.0 || m == scale));
        let kept = |m: f32| m == scale;
        // Four standard deviations of a binomial share.
        let bound = |p: f64| 4.0 * (p * (1.0 - p) / n as f64).sqrt();
        let share = mask.iter().filter(|&&m| kept(m)).count() as f64 / n as f64;
        assert!((share - keep).abs() < bound(keep), "kept {share}");
        // Neighbours (in the row and a map's width apart) are kept together at keep², as
        // independent draws are.
        for step in [1, MAP_SIZE] {
            let both = (0..n - step)
                .filter(|&i| kept(mask[i]) && kept(mask[i + step]))
                .count() as f64
                / (n - step) as f64;
            let expected = keep * keep;
            assert!(
                (both - expected).abs() < bound(expected),
                "step {step}: {both}"
            );
        }
        // The key decides the mask, whatever the thread count; another key gives another.
        let mut again = vec![0.0f32; n];
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| fill_dropout_mask(&mut again, 0x1234_5678_9ABC_DEF0, keep));
        assert_eq!(mask, again);
        fill_dropout_mask(&mut again, 0x1234_5678_9ABC_DEF1, keep);
        let differing = mask.iter().zip(&again).filter(|(a, b)| a != b).count();
        assert!(differing > n / 5, "{differing} of {n} differ");
    }

    #[test]
    fn the_dropout_mask_on_flex_has_the_shape_and_values_of_an_inverted_dropout() {
        let device = Device::flex();
        let x = Tensor::<4>::ones([64, 8, 4, 4], &device);
        let mask = dropout_mask(&x, 0.8);
        assert_eq!(mask.dims(), [64, 8, 4, 4]);
        let values = crate::recon::transfer::read_values(mask).unwrap();
        let kept = values.iter().filter(|&&m| m == 1.25).count();
        assert_eq!(
            kept + values.iter().filter(|&&m| m == 0.0).count(),
            values.len()
        );
        assert!((0.7..0.9).contains(&(kept as f64 / values.len() as f64)));
    }

    /// Maps assembled on `device` against [`observation_map`] on the host, for pixels with
    /// lights sharing a cell, a saturated value and a dark pixel, at several pass angles.
    fn check_device_maps_against_host(device: &Device) {
        let mut rng = StdRng::seed_from_u64(4);
        let lights: Vec<Vector3<f32>> = (0..40)
            .map(|k| {
                // The last lights repeat earlier ones: two lights in one cell.
                let k = if k >= 36 { k - 36 } else { k };
                let (theta, phi) = (0.1 + 0.04 * k as f32, 0.7 * k as f32);
                Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                )
            })
            .collect();
        let pixels = 5;
        let values: Vec<Vec<f32>> = (0..pixels)
            .map(|p| {
                (0..lights.len())
                    .map(|k| match (p, k) {
                        (3, _) => 0.0,
                        (1, 7) => f32::NAN,
                        _ => rng.random::<f32>(),
                    })
                    .collect()
            })
            .collect();
        let stack = PsStack {
            width: pixels as u32,
            height: 1,
            images: (0..lights.len())
                .map(|k| values.iter().map(|v| v[k]).collect())
                .collect(),
            lights: lights.clone(),
            mask: vec![true; pixels],
            geometry: None,
        };
        let chunk: Vec<usize> = (0..pixels).collect();
        let inputs = MapInputs::of(&stack, &chunk);
        assert_eq!(inputs.lit, vec![true, true, true, false, true]);
        let on_device = inputs.upload(device);
        for angle in [0.0f32, 1.3, 4.0] {
            let maps = crate::recon::transfer::read_values(on_device.maps(angle)).unwrap();
            let (sin, cos) = angle.sin_cos();
            let turned: Vec<Vector3<f32>> = lights
                .iter()
                .map(|l| Vector3::new(cos * l.x - sin * l.y, sin * l.x + cos * l.y, l.z))
                .collect();
            // The fit's normal turned with the lights is the fit under the turned lights.
            let fits = crate::recon::transfer::read_values(on_device.fits(angle)).unwrap();
            for (p, pixel_values) in values.iter().enumerate() {
                let mut host = vec![0.0; MAP_CELLS];
                observation_map(pixel_values, &turned, &mut host);
                assert_eq!(
                    &maps[p * MAP_CELLS..(p + 1) * MAP_CELLS],
                    &host[..],
                    "pixel {p}, angle {angle}"
                );
                let host_fit = fit_features(pixel_values, &turned);
                let device_fit = &fits[p * FIT_FEATURES..(p + 1) * FIT_FEATURES];
                for (d, h) in device_fit.iter().zip(host_fit) {
                    assert!(
                        (d - h).abs() < 1e-4,
                        "pixel {p}, angle {angle}: {device_fit:?} against {host_fit:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn observation_maps_assembled_on_flex_are_the_host_maps() {
        check_device_maps_against_host(&Device::flex());
    }

    #[test]
    fn observation_maps_assembled_on_wgpu_are_the_host_maps() {
        if let Some(device) = wgpu_device_for_test("observation maps on wgpu") {
            check_device_maps_against_host(&device);
        }
    }

    #[test]
    fn the_observation_map_puts_each_light_in_its_cell_normalised_by_the_brightest() {
        let lights = [
            Vector3::new(0.0f32, 0.0, -1.0),
            Vector3::new(0.5, -0.5, -std::f32::consts::FRAC_1_SQRT_2),
            Vector3::new(-0.99, 0.99, -0.1),
        ];
        let mut map = vec![0.0; MAP_CELLS];
        assert!(observation_map(&[0.2, 0.8, f32::NAN], &lights, &mut map));
        // x = 0 → column 16; y = 0 → row 16.
        assert_eq!(map[16 * MAP_SIZE + 16], 0.25);
        // x = 0.5 → column 24; y = −0.5 (up in the image) → row 8.
        assert_eq!(map[8 * MAP_SIZE + 24], 1.0);
        // Saturated counts as the brightest; x = −0.99 → column 0, y = 0.99 → row 31.
        assert_eq!(map[31 * MAP_SIZE], 1.0);
        assert_eq!(map.iter().filter(|&&v| v > 0.0).count(), 3);
        assert!(!observation_map(&[0.0, 0.0, 0.0], &lights, &mut map));
        assert!(map.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn the_fit_features_of_a_lambertian_pixel_are_its_normal_and_all_of_its_light() {
        let normal = Vector3::new(0.3f32, -0.2, -0.9).normalize();
        let lights: Vec<Vector3<f32>> = (0..24)
            .map(|k| {
                let (polar, azimuth) = (0.2 + 0.03 * k as f32, 0.9 * k as f32);
                Vector3::new(
                    polar.sin() * azimuth.cos(),
                    polar.sin() * azimuth.sin(),
                    -polar.cos(),
                )
            })
            .collect();
        let values: Vec<f32> = lights
            .iter()
            .map(|l| 0.7 * normal.dot(l).max(0.0))
            .collect();
        let [x, y, z, share] = fit_features(&values, &lights);
        assert!(
            (Vector3::new(x, y, z) - normal).norm() < 1e-4,
            "{x} {y} {z}"
        );
        assert!(share > 0.999, "share {share}");
        // Unlit: no fit, and the network is told so by zeros.
        assert_eq!(fit_features(&[0.0; 24], &lights), [0.0; FIT_FEATURES]);
    }

    #[test]
    fn weights_of_the_network_before_it_saw_the_fit_load_with_zero_fit_layers() {
        let device = Device::flex();
        let old = MapOnlyNet::new_like(&device);
        let bytes = old.valid().into_record().into_bytes().unwrap().to_vec();
        let net = CnnPsNet::from_bytes(bytes, &device, "old.bin").expect("old weights load");
        let maps = Tensor::<4>::random(
            [8, 1, MAP_SIZE, MAP_SIZE],
            Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let out = |fits: Tensor<2>| {
            crate::recon::transfer::read_values(net.forward(maps.clone(), fits, false)).unwrap()
        };
        let told =
            Tensor::<2>::random([8, FIT_FEATURES], Distribution::Uniform(-1.0, 1.0), &device);
        assert_eq!(out(Tensor::zeros([8, FIT_FEATURES], &device)), out(told));
        let conv = |weights: &Conv2d| weights.weight.val().into_data();
        assert_eq!(conv(&net.conv1), conv(&old.conv1));
    }

    fn committed() -> Option<CnnPs> {
        let path = committed_weights_path();
        if !path.exists() {
            eprintln!("skipped: no committed weights at {}", path.display());
            return None;
        }
        Some(CnnPs::load(&path, ComputeDevice::Cpu).expect("the committed weights load"))
    }

    #[test]
    fn on_the_diligent_ball_the_cnn_beats_least_squares() {
        let dir = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/data/diligent/ballPNG"
        ));
        if !dir.exists() {
            eprintln!("skipped: no DiLiGenT ball at {}", dir.display());
            return;
        }
        let Some(cnn) = committed() else { return };
        let mut stack = PsStack::from_diligent_folder(dir).expect("the ball loads");
        let truth =
            formats::diligent::read_normals(&dir.join("Normal_gt.mat"), stack.width, stack.height)
                .expect("the ball's ground truth loads");
        // Every other pixel in x and y keeps this test to seconds in a debug build.
        let width = stack.width as usize;
        for (i, m) in stack.mask.iter_mut().enumerate() {
            *m &= (i % width).is_multiple_of(2) && (i / width).is_multiple_of(2);
        }
        let masked: Vec<[f32; 3]> = truth
            .iter()
            .zip(&stack.mask)
            .map(|(t, &m)| if m { *t } else { [0.0; 3] })
            .collect();
        let ls = angular_error(&least_squares(&stack).normals, &masked);
        let options = CnnOptions {
            mc_samples: 5,
            ..CnnOptions::default()
        };
        let result = cnn.estimate(&stack, &options).expect("inference runs");
        let learned = angular_error(&result.map.normals, &masked);
        eprintln!(
            "DiLiGenT ball ({} pixels): LS mean {:.2}° median {:.2}°, CNN mean {:.2}° median {:.2}° ({:.0} % confident)",
            ls.pixels,
            ls.mean_deg,
            ls.median_deg,
            learned.mean_deg,
            learned.median_deg,
            100.0 * result.confident_share()
        );
        assert_eq!(learned.pixels, ls.pixels);
        assert!(learned.mean_deg < ls.mean_deg);
    }
}
