//! Fitting the scene to the priors and the images: ray batches, VolSDF volume rendering, the
//! loss of paper eq. 6, Adam, and checkpoints.
//!
//! Per iteration:
//! 1. rays are drawn from the chosen views (pixels whose ray meets the unit sphere: by default
//!    70 % inside the mask, 20 % in a band of background along the silhouette, 10 % from the
//!    rest — see [`OptimiseOptions::inside_ray_share`]), each with one light of its view (all
//!    lights over a run; `single_light` keeps the paper's variant: one random light per
//!    iteration for every view);
//! 2. coarse samples along each ray are evaluated without gradients, their VolSDF opacities
//!    give a distribution, and the training samples are drawn from it (three quarters) and
//!    stratified over the ray (one quarter) — hierarchical sampling after NeuS/VolSDF, not
//!    VolSDF's error-bounded sampler;
//! 3. every sample is evaluated at the four vertices of a small tetrahedron around it: their
//!    mean is f, their differences the gradient (∇f ≈ Σₖ eₖ f(x + h eₖ) / 4h, first-order
//!    accurate: see `tetrahedral_gradient`), so normals and the Eikonal term need only
//!    first-order backprop (burn has no double backward); h follows the finest active hash
//!    level;
//! 4. σ = α Φ_β(−f), w_j = T_j (1 − exp(−σ_j δ_j)), the rendered intensity Σ w_j r_ψ(z, n, v, l)
//!    and normal Σ w_j n_j, and the loss (the Eikonal expectation over the ray samples and
//!    uniform points in the cube)
//!
//! ```text
//! mean_i [c_mvs |f(p_i)| + c_ps ‖n_r − n_ps‖ + (1 − c_mvs c_ps) |I − Î|]
//!   + λ_m [CE(max_j σ_j/α, 0) over rays outside the mask + CE(max_j σ_j/α, 1) inside]
//!   + λ_e E(‖∇f‖ − 1)²
//! ```
//!
//! The paper's mask term is the outside half alone; the inside half is on by default
//! ([`OptimiseOptions::mask_inside`]) because without it only the photometric terms keep the
//! silhouettes from shrinking.

use super::data::{Normalisation, ReconView, ViewPriors};
use super::field::{Architecture, SceneField};
use super::sampler::{DeviceBatch, DrawRequest, HostRayTables, RayTables};
use super::transfer::{self, IterationTransfers, TransferCounts};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor};
use nalgebra::Point3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Which terms of eq. 6 are on (the paper's ablation, Table 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LossTerms {
    /// c_mvs |f(p_i)|.
    pub mvs: bool,
    /// c_ps ‖n_r − n_ps‖.
    pub ps: bool,
    /// (1 − c_mvs c_ps) |I − Î|.
    pub render: bool,
    /// Cross-entropy of the max density outside the mask.
    pub mask: bool,
    /// (‖∇f‖ − 1)².
    pub eikonal: bool,
}

impl LossTerms {
    /// Every term.
    pub fn all() -> Self {
        Self {
            mvs: true,
            ps: true,
            render: true,
            mask: true,
            eikonal: true,
        }
    }
}

/// Settings of the optimisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimiseOptions {
    /// Adam steps.
    pub iterations: usize,
    /// Rays per view per batch.
    pub rays_per_view: usize,
    /// Views per batch (0: all, as the paper).
    pub views_per_batch: usize,
    /// Training samples per ray.
    pub samples: usize,
    /// Coarse samples per ray for the sampling distribution (evaluated without gradients).
    pub coarse_samples: usize,
    /// Uniform points in the cube for the Eikonal term, per batch.
    pub eikonal_points: usize,
    /// Peak learning rate (warm-up, then cosine decay to a tenth).
    pub learning_rate: f64,
    /// λ_m.
    pub lambda_mask: f64,
    /// λ_e.
    pub lambda_eikonal: f64,
    /// Which terms are on.
    pub terms: LossTerms,
    /// The paper's variant: one random light per iteration for all views.
    pub single_light: bool,
    /// Finite-difference step for architectures without a hash grid, normalised units.
    pub fd_step: f64,
    /// Seed of the initialisation and of every batch.
    pub seed: u64,
    /// The annealed ceiling of VolSDF's β at the end, normalised units (0: β as learned
    /// alone). β left to itself shrinks slowly, and a wide density keeps the surface a few β
    /// inside the silhouettes (the mask term) — a systematic shrink of the mesh; the ceiling
    /// falls geometrically from the initial β to this over the first three quarters.
    #[serde(default)]
    pub final_beta: f64,
    /// Share of each view's training rays drawn from the pixels inside its mask; of the rest,
    /// two thirds come from a band of background pixels along the silhouette and one third
    /// from anywhere else in the bounding sphere. 0 draws uniformly from every pixel whose ray
    /// meets the sphere. The object covers a fifth of those pixels on a typical scan, so the
    /// uniform draw spends four rays in five on background, most of them far from the object,
    /// where the mask term has long been satisfied: the photometric terms then see a few dozen
    /// rays a step and the silhouette's exact position is seldom tested.
    #[serde(default)]
    pub inside_ray_share: f64,
    /// Also ask rays inside the mask to meet the surface: cross-entropy of their max density
    /// against 1, beside the paper's term against 0 outside. Without it nothing but the
    /// photometric terms keeps the silhouette from shrinking inward.
    #[serde(default)]
    pub mask_inside: bool,
}

/// Width of the background band along a view's silhouette for [`OptimiseOptions::inside_ray_share`],
/// pixels: about 1.5 % of the image's larger side, at least two.
pub fn silhouette_band_px(width: usize, height: usize) -> usize {
    (width.max(height) / 64).max(2)
}

/// One logged point of the loss curve (means since the previous point).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    /// Iteration (1-based) at which it was logged.
    pub iter: usize,
    /// The weighted total.
    pub total: f64,
    /// MVS term.
    pub mvs: f64,
    /// PS term.
    pub ps: f64,
    /// Rendering term.
    pub render: f64,
    /// Mask term (unweighted).
    pub mask: f64,
    /// Eikonal term (unweighted).
    pub eikonal: f64,
    /// VolSDF β at that point.
    pub beta: f64,
}

impl LossPoint {
    /// A point from the loss terms in [`TermSlot`]'s order, as read back.
    fn from_terms(values: &[f32]) -> Self {
        let at = |i: usize| values.get(i).copied().unwrap_or(f32::NAN) as f64;
        LossPoint {
            total: at(TermSlot::TOTAL),
            mvs: at(TermSlot::MVS),
            ps: at(TermSlot::PS),
            render: at(TermSlot::RENDER),
            mask: at(TermSlot::MASK),
            eikonal: at(TermSlot::EIKONAL),
            ..LossPoint::default()
        }
    }

    fn scaled(mut self, k: f64) -> Self {
        self.total *= k;
        self.mvs *= k;
        self.ps *= k;
        self.render *= k;
        self.mask *= k;
        self.eikonal *= k;
        self
    }
}

/// One step's loss terms on the device, `[COUNT]` (detached from the graph): summed over a
/// log interval there and read back once per interval, not once per term and step.
struct TermSlot;

impl TermSlot {
    const TOTAL: usize = 0;
    const MVS: usize = 1;
    const PS: usize = 2;
    const RENDER: usize = 3;
    const MASK: usize = 4;
    const EIKONAL: usize = 5;
    const COUNT: usize = 6;
}

/// What a checkpoint records beside the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Software that wrote it.
    pub software: String,
    /// Iterations done.
    pub iteration: usize,
    /// The architecture (rebuilt on resume).
    pub architecture: Architecture,
    /// The settings; a resume with other settings starts afresh.
    pub options: OptimiseOptions,
    /// The normalisation of the field's frame.
    pub normalisation: Normalisation,
    /// The loss curve so far.
    pub loss_curve: Vec<LossPoint>,
    /// Seconds of optimisation so far.
    pub seconds: f64,
}

/// Checkpoint file names inside the reconstruction folder.
pub const CHECKPOINT_WEIGHTS: &str = "checkpoint.bin";
/// The checkpoint's state, JSON.
pub const CHECKPOINT_STATE: &str = "checkpoint.json";

/// The fitted scene and its record.
pub struct Fitted {
    /// The field, on the inference device.
    pub field: SceneField,
    /// The final state (also what the last checkpoint holds).
    pub state: CheckpointState,
    /// Whether the run continued a checkpoint, and from which iteration.
    pub resumed_from: Option<usize>,
    /// Host↔device traffic per iteration of this run ([`transfer`]).
    pub transfers: IterationTransfers,
}

/// The ceiling of β at `iteration`: from the initial β down to `final_beta`, geometrically
/// over the first three quarters of the run; unbounded when `final_beta` is 0.
pub fn beta_cap(options: &OptimiseOptions, architecture: &Architecture, iteration: usize) -> f32 {
    if options.final_beta <= 0.0 {
        return f32::INFINITY;
    }
    let start = architecture.initial_beta.max(options.final_beta);
    let span = (options.iterations as f64 * 0.75).max(1.0);
    let progress = (iteration as f64 / span).min(1.0);
    (start * (options.final_beta / start).powf(progress)) as f32
}

/// The tetrahedron of the finite differences.
pub(super) const TETRAHEDRON: [[f32; 3]; 4] = [
    [1.0, -1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [-1.0, 1.0, -1.0],
    [1.0, 1.0, 1.0],
];

/// ∇f at the points whose f was taken at the four tetrahedron vertices x + h eₖ (`taps`,
/// `[N, 4]` in [`TETRAHEDRON`]'s order): Σₖ eₖ f(x + h eₖ) / 4h, `[N, 3]`.
///
/// First-order accurate, not second: Σₖ eₖ = 0 and Σₖ eₖeₖᵀ = 4I cancel f and give ∇f, but
/// every vertex of this tetrahedron has eₓ e_y e_z = 1, so the second-order term leaves
/// h (f_yz, f_xz, f_xy): the error is O(h), exact only where the mixed second derivatives
/// vanish (planes, spheres' axes). The taps' mean is f to O(h²) (h²/2 Δf).
fn tetrahedral_gradient(taps: Tensor<2>, h: f32, device: &Device) -> Tensor<2> {
    let tetra = transfer::upload(
        TETRAHEDRON
            .iter()
            .flatten()
            .map(|v| v / (4.0 * h))
            .collect::<Vec<f32>>(),
        [4, 3],
        device,
    );
    taps.matmul(tetra)
}

/// VolSDF's density and rendering weights along rays (`sdf`, `deltas`: `[rays, samples]`;
/// `alpha`, `beta`: `[1]`): Φ_β(−f), the Laplace CDF, and wⱼ = Tⱼ (1 − exp(−σⱼδⱼ)) with
/// σ = α Φ_β(−f) and Tⱼ = exp(−Σ_{k<j} σₖδₖ). Returns (Φ_β(−f), w), both `[rays, samples]`.
fn volsdf_weights(
    sdf: Tensor<2>,
    deltas: Tensor<2>,
    alpha: Tensor<1>,
    beta: Tensor<1>,
) -> (Tensor<2>, Tensor<2>) {
    let [b, s] = sdf.dims();
    // Φ_β(−f) = ½ + sign(−f)(½ − ½ exp(−|f|/β)).
    let e = sdf
        .clone()
        .abs()
        .div(beta.reshape([1, 1]).repeat_dim(0, b).repeat_dim(1, s))
        .neg()
        .exp()
        .mul_scalar(0.5);
    let phi = sdf.neg().sign() * (e.neg().add_scalar(0.5)) + 0.5;
    let sigma = phi.clone() * alpha.reshape([1, 1]).repeat_dim(0, b).repeat_dim(1, s);
    let tau = sigma * deltas;
    // The exclusive prefix sum along the ray.
    let transmittance = (tau.clone().cumsum(1) - tau.clone()).neg().exp();
    let weights = transmittance * (tau.neg().exp().neg().add_scalar(1.0));
    (phi, weights)
}

/// The Eikonal term: the mean of (|∇f| − 1)² over the points whose gradient norms `grad_norm`
/// (`[points, 1]`) are given.
fn eikonal_term(grad_norm: Tensor<2>) -> Tensor<1> {
    grad_norm.sub_scalar(1.0).powi_scalar(2).mean()
}

/// The rendering term: Σ over rays of w · |Σⱼ wⱼ rⱼ − I| (the rendered intensity against the
/// measured one, each ray weighted by `w_render`: its uncertainty weight, 0 where the term does
/// not apply) per ray inside the mask (`inside`, `[1]`). `weights`, `radiance`:
/// `[rays, samples]`; `target`, `w_render`: `[rays]`.
fn rendering_term(
    weights: Tensor<2>,
    radiance: Tensor<2>,
    target: Tensor<1>,
    w_render: Tensor<1>,
    inside: Tensor<1>,
) -> Tensor<1> {
    let [b, _] = weights.dims();
    let rendered: Tensor<1> = (weights * radiance).sum_dim(1).reshape([b]);
    ((rendered - target).abs() * w_render).sum().div(inside)
}

/// Each rendering sample's light: the unit direction from the sample toward it and the falloff
/// of its irradiance there, relative to the calibrated intensity. Near lights give each sample
/// its own, (L − x)/|L − x| and (reference / |L − x|)² · (cos off axis / reference cos)^k (the
/// host's `NearLight::falloff`); distant lights keep their direction and a falloff of 1.
/// `points`, `nominal`, `positions`, `axes`: `[n, 3]` (see [`DeviceBatch`] for their frames);
/// `falloff`: `[n, 4]` rows as in [`DeviceBatch::light_falloff`]. Returns `[n, 3]`, `[n]`.
fn sample_lighting(
    points: Tensor<2>,
    nominal: Tensor<2>,
    positions: Tensor<2>,
    axes: Tensor<2>,
    falloff: Tensor<2>,
) -> (Tensor<2>, Tensor<1>) {
    let [n, _] = points.dims();
    let column = |k: usize| falloff.clone().slice([0..n, k..k + 1]);
    let (near, reference, reference_cos, exponent) = (column(0), column(1), column(2), column(3));
    let to_light = positions - points;
    let distance = to_light
        .clone()
        .powi_scalar(2)
        .sum_dim(1)
        .add_scalar(1e-12)
        .sqrt();
    let toward = to_light / distance.clone().repeat_dim(1, 3);
    let off_axis_cos = (toward.clone().neg() * axes).sum_dim(1).clamp_min(1e-3);
    let profile = ((off_axis_cos / reference_cos).log() * exponent).exp();
    let near_falloff = (reference / distance).powi_scalar(2) * profile;
    let distant = near.clone().neg().add_scalar(1.0);
    let directions =
        toward * near.clone().repeat_dim(1, 3) + nominal * distant.clone().repeat_dim(1, 3);
    (directions, (near_falloff * near + distant).reshape([n]))
}

/// The PS-normal term: Σ over rays of w · |Σⱼ wⱼ nⱼ − n_ps| (the rendered normal against the
/// prior's) per ray inside the mask. `weights`: `[rays, samples]`; `normals`:
/// `[rays · samples, 3]`; `ps_normal`: `[rays, 3]`; `w_ps`: `[rays]`.
fn ps_term(
    weights: Tensor<2>,
    normals: Tensor<2>,
    ps_normal: Tensor<2>,
    w_ps: Tensor<1>,
    inside: Tensor<1>,
) -> Tensor<1> {
    let [b, s] = weights.dims();
    let normal: Tensor<2> = (weights.reshape([b, s, 1]).repeat_dim(2, 3)
        * normals.reshape([b, s, 3]))
    .sum_dim(1)
    .reshape([b, 3]);
    let error: Tensor<1> = (normal - ps_normal)
        .powi_scalar(2)
        .sum_dim(1)
        .add_scalar(1e-10)
        .sqrt()
        .reshape([b]);
    (error * w_ps).sum().div(inside)
}

/// The mask term: the cross-entropy of each ray's largest Φ_β(−f) (`phi`, `[rays, samples]`)
/// against its label. One-sided (the paper): the mean of −log(1 − max Φ) over background
/// pixels, each ray weighing the pixels it stands for (`w_mask`). Two-sided (`w_mask_inside`
/// not all zero): −log(max Φ) over object pixels is added and the sum is taken per object
/// pixel, so the silhouette feels the same pull from either side.
fn mask_term(phi: Tensor<2>, w_mask: Tensor<1>, w_mask_inside: Tensor<1>) -> Tensor<1> {
    let [b, _] = phi.dims();
    let max_phi: Tensor<1> = phi.max_dim(1).reshape([b]);
    let ce_out = max_phi
        .clone()
        .neg()
        .add_scalar(1.0)
        .clamp_min(1e-6)
        .log()
        .neg();
    let ce_in = max_phi.clamp_min(1e-6).log().neg();
    let outside = w_mask.clone().sum().clamp_min(1e-6);
    let object = w_mask_inside.clone().sum();
    let summed = (ce_out * w_mask).sum() + (ce_in * w_mask_inside).sum();
    let has_object = object.clone().greater_elem(0.0);
    let per = outside.mask_where(has_object, object.clamp_min(1e-6));
    summed.div(per)
}

/// The MVS term: Σ over rays of w · |f(p_mvs)| per ray inside the mask; `sdf_at_points`,
/// `w_mvs`: `[rays]`.
fn mvs_term(sdf_at_points: Tensor<1>, w_mvs: Tensor<1>, inside: Tensor<1>) -> Tensor<1> {
    (sdf_at_points.abs() * w_mvs).sum().div(inside)
}

/// Everything one optimisation needs.
pub struct Optimiser {
    /// What batches are drawn from, uploaded once per run.
    tables: HostRayTables,
    norm: Normalisation,
    architecture: Architecture,
    options: OptimiseOptions,
}

impl Optimiser {
    /// Prepares the ray tables of `views` and their `priors`.
    pub fn new(
        views: &[ReconView],
        priors: &[ViewPriors],
        norm: Normalisation,
        architecture: Architecture,
        options: OptimiseOptions,
    ) -> Result<Self> {
        if views.is_empty() || views.len() != priors.len() {
            bail!("{} views but {} prior sets", views.len(), priors.len());
        }
        if options.samples < 4 || options.coarse_samples < 4 || options.rays_per_view == 0 {
            bail!(
                "too few rays or samples: {} rays per view, {} samples, {} coarse",
                options.rays_per_view,
                options.samples,
                options.coarse_samples
            );
        }
        let tables = HostRayTables::build(views, priors, &norm, &options)?;
        Ok(Self {
            tables,
            norm,
            architecture,
            options,
        })
    }

    /// Hash levels active at `iteration` and the finite-difference step that goes with them.
    fn schedule(&self, iteration: usize) -> (usize, f32) {
        match self.architecture.hash_grid() {
            Some(spec) => {
                // All levels by half-way through.
                let ramp = (self.options.iterations / 2).max(1);
                let extra = (spec.levels - spec.initial_levels.min(spec.levels)) * iteration / ramp;
                let active = (spec.initial_levels + extra).min(spec.levels);
                let res = spec.resolution(active - 1) as f32;
                (active, 1.0 / res)
            }
            None => (usize::MAX, self.options.fd_step as f32),
        }
    }

    /// The ceiling of β at `iteration` (see [`OptimiseOptions::final_beta`]).
    pub fn beta_cap(&self, iteration: usize) -> f32 {
        beta_cap(&self.options, &self.architecture, iteration)
    }

    fn learning_rate(&self, iteration: usize) -> f64 {
        let n = self.options.iterations.max(1) as f64;
        let warmup = (n * 0.02).max(1.0);
        let i = iteration as f64;
        let peak = self.options.learning_rate;
        if i < warmup {
            return peak * (i + 1.0) / warmup;
        }
        let progress = ((i - warmup) / (n - warmup).max(1.0)).min(1.0);
        peak * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
    }

    /// One iteration's batch, drawn on the device: the host picks only the views (and, in the
    /// paper's single-light variant, the light).
    fn draw(
        &self,
        tables: &mut RayTables,
        field: &SceneField,
        iteration: usize,
        active_levels: usize,
        h: f32,
        beta_cap: f32,
    ) -> DeviceBatch {
        let mut rng = StdRng::seed_from_u64(
            self.options.seed ^ (iteration as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let usable = self.tables.usable_views();
        let views: Vec<usize> =
            if self.options.views_per_batch == 0 || self.options.views_per_batch >= usable.len() {
                usable.to_vec()
            } else {
                rand::seq::index::sample(&mut rng, usable.len(), self.options.views_per_batch)
                    .into_iter()
                    .map(|k| usable[k])
                    .collect()
            };
        let single_light = self.options.single_light.then(|| rng.random::<u32>());
        tables.draw(
            field,
            &self.options,
            DrawRequest {
                seed: self.options.seed,
                iteration,
                views: &views,
                single_light,
                active_levels,
                h,
                alpha: field.alpha(beta_cap),
                beta: field.beta(beta_cap),
            },
        )
    }

    /// One step's loss and its terms (`[TermSlot::COUNT]`, detached, on the device).
    fn loss(
        &self,
        field: &SceneField,
        batch: DeviceBatch,
        active: usize,
        h: f32,
        beta_cap: f32,
        device: &Device,
    ) -> (Tensor<1>, Tensor<1>) {
        let (b, s) = (batch.rays, batch.samples);
        let f_dim = 1 + self.architecture.feature_dim;
        let n_ray_points = b * s;
        // Each training sample's position: the centre of its four taps.
        let sample_points: Tensor<2> = batch
            .points
            .clone()
            .slice([0..n_ray_points * 4, 0..3])
            .reshape([n_ray_points, 4, 3])
            .mean_dim(1)
            .reshape([n_ray_points, 3]);
        let out = field.sdf_and_features(batch.points, active, device);
        let n_all = n_ray_points + batch.eikonal_points;
        let out: Tensor<3> = out.reshape([n_all, 4, f_dim]);
        let taps: Tensor<2> = out
            .clone()
            .slice([0..n_all, 0..4, 0..1])
            .reshape([n_all, 4]);
        let gradient = tetrahedral_gradient(taps.clone(), h, device); // [n_all, 3]
        let grad_norm = gradient
            .clone()
            .powi_scalar(2)
            .sum_dim(1)
            .add_scalar(1e-12)
            .sqrt();
        let eikonal = eikonal_term(grad_norm.clone());

        let sdf: Tensor<2> = taps
            .slice([0..n_ray_points, 0..4])
            .mean_dim(1)
            .reshape([b, s]);
        let features: Tensor<2> = out
            .slice([0..n_ray_points, 0..4, 1..f_dim])
            .mean_dim(1)
            .reshape([n_ray_points, f_dim - 1]);
        let normals = gradient.slice([0..n_ray_points, 0..3])
            / grad_norm.slice([0..n_ray_points, 0..1]).repeat_dim(1, 3);

        let (phi, weights) = volsdf_weights(
            sdf.clone(),
            batch.deltas,
            field.alpha(beta_cap),
            field.beta(beta_cap),
        );

        let repeat_samples = |t: Tensor<2>, width: usize| -> Tensor<2> {
            t.reshape([b, 1, width])
                .repeat_dim(1, s)
                .reshape([b * s, width])
        };
        let views = repeat_samples(batch.view_dirs, 3);
        let (lights, falloff) = sample_lighting(
            sample_points,
            repeat_samples(batch.light_dirs, 3),
            repeat_samples(batch.light_positions, 3),
            repeat_samples(batch.light_axes, 3),
            repeat_samples(batch.light_falloff, 4),
        );
        let terms = self.options.terms;
        let inside = batch.inside_rays.clamp_min(1.0);

        let mut total = eikonal.clone().mul_scalar(if terms.eikonal {
            self.options.lambda_eikonal as f32
        } else {
            0.0
        });
        let mut terms_out: Vec<Tensor<1>> = (0..TermSlot::COUNT)
            .map(|_| Tensor::zeros([1], device))
            .collect();
        terms_out[TermSlot::EIKONAL] = eikonal.clone().detach();
        if terms.render {
            // What reaches the camera from each sample: the radiance r_ψ under its own light
            // direction, times the light's falloff there.
            let radiance = (field.radiance(features, normals.clone(), views, lights) * falloff)
                .reshape([b, s]);
            let render = rendering_term(
                weights.clone(),
                radiance,
                batch.target,
                batch.w_render,
                inside.clone(),
            );
            terms_out[TermSlot::RENDER] = render.clone().detach();
            total = total + render;
        }
        if terms.ps {
            let ps = ps_term(
                weights.clone(),
                normals,
                batch.ps_normal,
                batch.w_ps,
                inside.clone(),
            );
            terms_out[TermSlot::PS] = ps.clone().detach();
            total = total + ps;
        }
        if terms.mask {
            let mask = mask_term(phi, batch.w_mask, batch.w_mask_inside);
            terms_out[TermSlot::MASK] = mask.clone().detach();
            total = total + mask.mul_scalar(self.options.lambda_mask as f32);
        }
        if terms.mvs {
            let out = field.sdf_and_features(batch.mvs_points, active, device);
            let mvs = mvs_term(out.slice([0..b, 0..1]).reshape([b]), batch.w_mvs, inside);
            terms_out[TermSlot::MVS] = mvs.clone().detach();
            total = total + mvs;
        }
        terms_out[TermSlot::TOTAL] = total.clone().detach();
        (total, Tensor::cat(terms_out, 0))
    }

    /// Runs the optimisation on `device` (its autodiff twin trains), continuing the checkpoint
    /// in `checkpoint_dir` when it matches these settings, and saving one every
    /// `checkpoint_every` iterations. `progress(iteration, point)` is called every `log_every`.
    pub fn run(
        &self,
        device: &Device,
        checkpoint_dir: &Path,
        checkpoint_every: usize,
        log_every: usize,
        resume: bool,
        mut progress: impl FnMut(usize, &LossPoint),
    ) -> Result<Fitted> {
        let autodiff = device.clone().autodiff();
        let (mut state, mut field, resumed_from) =
            self.start_or_resume(checkpoint_dir, resume, &autodiff)?;
        // Adam's moments are not checkpointed: a resumed run restarts them (a short warm-up
        // of the step size), which costs a few iterations, not the run.
        let mut optimiser = AdamConfig::new().with_epsilon(1e-15).init();
        let started = Instant::now();
        let seconds_before = state.seconds;
        let mut window = LossWindow::default();
        let mut transfers = TransferCounts::default();
        let first_iteration = state.iteration;
        // Everything the batches are drawn from, once (counted apart from the iterations).
        let counted_before = transfer::counts();
        let mut tables = self.tables.upload(&self.options, device);
        let setup = transfer::counts().since(&counted_before);
        tracing::debug!(
            "ray tables: {} candidate pixels, {} B uploaded once",
            tables.candidates(),
            setup.host_to_device_bytes
        );
        for iteration in state.iteration..self.options.iterations {
            let (active, h) = self.schedule(iteration);
            let counted_before = transfer::counts();
            let t0 = Instant::now();
            let beta_cap = self.beta_cap(iteration);
            let batch = self.draw(&mut tables, &field.valid(), iteration, active, h, beta_cap);
            let t1 = Instant::now();
            let (loss, terms) = self.loss(&field, batch.autodiff(), active, h, beta_cap, &autodiff);
            let t2 = Instant::now();
            let gradients = GradientsParams::from_grads(loss.backward(), &field);
            let t3 = Instant::now();
            field = optimiser.step(self.learning_rate(iteration), field, gradients);
            // Where an iteration's time goes (`RUST_LOG=reconstruction::recon::optimise=debug`). On a
            // GPU these are the times to queue the work: it runs by the next readback.
            tracing::debug!(
                "iteration {}: batch {:.3} s, forward {:.3} s, backward {:.3} s, step {:.3} s",
                iteration + 1,
                (t1 - t0).as_secs_f64(),
                (t2 - t1).as_secs_f64(),
                (t3 - t2).as_secs_f64(),
                t3.elapsed().as_secs_f64()
            );
            window.add(terms);
            let done = iteration + 1;
            if done % log_every.max(1) == 0 || done == self.options.iterations {
                let beta = field.beta(beta_cap).detach().reshape([1]);
                let mean = window.mean_and_restart(beta, done, &autodiff)?;
                state.loss_curve.push(mean);
                progress(done, &mean);
            }
            let spent = transfer::counts().since(&counted_before);
            transfers = transfers.plus(&spent);
            tracing::debug!(
                "iteration {}: host→device {} B in {} uploads, device→host {} B, {} syncs",
                iteration + 1,
                spent.host_to_device_bytes,
                spent.uploads,
                spent.device_to_host_bytes,
                spent.syncs
            );
            state.iteration = done;
            state.seconds = seconds_before + started.elapsed().as_secs_f64();
            if done % checkpoint_every.max(1) == 0 || done == self.options.iterations {
                // Never checkpoint a field a non-finite loss has already spoilt.
                window.check_finite(done)?;
                save_checkpoint(checkpoint_dir, &state, &field)?;
            }
        }
        if state.iteration == 0 {
            save_checkpoint(checkpoint_dir, &state, &field)?;
        }
        let transfers = IterationTransfers::mean(&transfers, state.iteration - first_iteration);
        tracing::debug!("transfers per iteration: {transfers:?}");
        Ok(Fitted {
            field: field.valid(),
            state,
            resumed_from,
            transfers,
        })
    }

    /// The state and field to start from: the checkpoint in `checkpoint_dir` when `resume`
    /// is set and it was made with these settings (its iteration, then, as `resumed_from`),
    /// else a fresh field.
    fn start_or_resume(
        &self,
        checkpoint_dir: &Path,
        resume: bool,
        autodiff: &Device,
    ) -> Result<(CheckpointState, SceneField, Option<usize>)> {
        let mut state = CheckpointState {
            software: format!("mvps-rig {}", env!("CARGO_PKG_VERSION")),
            iteration: 0,
            architecture: self.architecture,
            options: self.options.clone(),
            normalisation: self.norm,
            loss_curve: Vec::new(),
            seconds: 0.0,
        };
        let mut field = SceneField::new(self.architecture, self.options.seed, autodiff);
        let mut resumed_from = None;
        if resume && let Some((saved, weights)) = load_checkpoint(checkpoint_dir)? {
            if saved.architecture == self.architecture
                && saved.options == self.options
                && saved.normalisation == self.norm
            {
                let record =
                    ModuleRecord::from_bytes(Bytes::from_bytes_vec(weights)).map_err(|e| {
                        anyhow::anyhow!("the checkpoint's weights are unreadable: {e:?}")
                    })?;
                field = field.try_load_record(record).map_err(|e| {
                    anyhow::anyhow!("the checkpoint does not fit this architecture: {e:?}")
                })?;
                resumed_from = Some(saved.iteration);
                state = saved;
            } else {
                tracing::warn!(
                    "the checkpoint in {} was made with other settings; starting afresh",
                    checkpoint_dir.display()
                );
            }
        }
        Ok((state, field, resumed_from))
    }
}

/// The loss terms summed since the last log point, on the device: read back once per log
/// interval (the iteration's only sync), and checked before a checkpoint is written.
#[derive(Default)]
struct LossWindow {
    terms: Option<Tensor<1>>,
    count: usize,
}

impl LossWindow {
    /// Adds one iteration's terms (`TermSlot::COUNT` values).
    fn add(&mut self, terms: Tensor<1>) {
        self.terms = Some(match self.terms.take() {
            Some(sum) => sum + terms,
            None => terms,
        });
        self.count += 1;
    }

    /// The interval's mean terms with `beta` (a 1-element tensor), read back in one transfer,
    /// ending at iteration `done`; then starts the next interval. A non-finite loss is an
    /// error naming the interval.
    fn mean_and_restart(
        &mut self,
        beta: Tensor<1>,
        done: usize,
        device: &Device,
    ) -> Result<LossPoint> {
        let summed = self
            .terms
            .take()
            .unwrap_or_else(|| Tensor::zeros([TermSlot::COUNT], device));
        let values = transfer::read_values(Tensor::cat(vec![summed, beta], 0))?;
        let sums = LossPoint::from_terms(&values);
        if !sums.total.is_finite() {
            return Err(self.not_finite(sums.total, done));
        }
        let mean = LossPoint {
            iter: done,
            beta: values.get(TermSlot::COUNT).copied().unwrap_or(f32::NAN) as f64,
            ..sums.scaled(1.0 / self.count.max(1) as f64)
        };
        self.count = 0;
        Ok(mean)
    }

    /// Refuses (naming the interval) when the loss since the last log point is not finite:
    /// one readback, at checkpoints only, so a spoilt field is never saved.
    fn check_finite(&self, done: usize) -> Result<()> {
        let Some(summed) = &self.terms else {
            return Ok(());
        };
        let total = transfer::read_values(summed.clone().slice(0..1))?;
        match total.first() {
            Some(total) if total.is_finite() => Ok(()),
            total => Err(self.not_finite(total.map_or(f64::NAN, |&t| t as f64), done)),
        }
    }

    /// The error of a loss that became `total` in this interval, which ends at `done`.
    fn not_finite(&self, total: f64, done: usize) -> anyhow::Error {
        anyhow::anyhow!(
            "the loss became {total} between iterations {} and {done} (lower --learning-rate?)",
            done + 1 - self.count
        )
    }
}

/// Signed distances (normalised units) of `points` (`N·3`) on the inference module, in batches.
pub fn evaluate_sdf(
    field: &SceneField,
    points: &[f32],
    active: usize,
    device: &Device,
) -> Result<Vec<f32>> {
    let batch = transfer::evaluation_batch(device);
    let mut values = Vec::with_capacity(points.len() / 3);
    for chunk in points.chunks(batch * 3) {
        let n = chunk.len() / 3;
        let chunk = transfer::upload(chunk.to_vec(), [n, 3], device);
        let out = field.sdf_and_features(chunk, active, device);
        values.extend(transfer::read_values(out.slice([0..n, 0..1]))?);
    }
    Ok(values)
}

fn save_checkpoint(dir: &Path, state: &CheckpointState, field: &SceneField) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let bytes = field
        .valid()
        .into_record()
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("serialising the field: {e:?}"))?;
    // Weights first, then the state that points at them: a crash between the two leaves the
    // old state, which a resume reads with weights one checkpoint newer — harmless.
    crate::files::write_atomically(&dir.join(CHECKPOINT_WEIGHTS), &bytes)?;
    crate::files::write_atomically(
        &dir.join(CHECKPOINT_STATE),
        serde_json::to_string_pretty(state)?.as_bytes(),
    )
}

fn load_checkpoint(dir: &Path) -> Result<Option<(CheckpointState, Vec<u8>)>> {
    let state_path = dir.join(CHECKPOINT_STATE);
    let weights_path = dir.join(CHECKPOINT_WEIGHTS);
    if !state_path.exists() || !weights_path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&state_path)
        .with_context(|| format!("cannot read {}", state_path.display()))?;
    let state: CheckpointState = match serde_json::from_str(&text) {
        Ok(state) => state,
        Err(e) => {
            tracing::warn!(
                "{} is unreadable ({e}); starting afresh",
                state_path.display()
            );
            return Ok(None);
        }
    };
    let weights = std::fs::read(&weights_path)
        .with_context(|| format!("cannot read {}", weights_path.display()))?;
    Ok(Some((state, weights)))
}

/// The world points of the field's zero level set are found by the mesher; this converts a
/// normalised-frame point back to world mm.
pub fn to_world(norm: &Normalisation, p: [f32; 3]) -> Point3<f64> {
    norm.to_world(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_sample_is_lit_from_its_own_near_light_direction_and_falloff_as_on_the_host() {
        use crate::priors::preprocess::NearLight;
        use nalgebra::{Point3, Vector3};
        let device = Device::flex();
        let centre = Point3::new(0.0f32, 0.0, 0.0);
        let lights = [
            // Tilted toward the centre, cos² profile; isotropic; a distant light.
            NearLight::new(
                Point3::new(3.0, -2.0, 4.0),
                Some(Vector3::new(-3.0, 2.0, -4.5)),
                2.0,
                &centre,
            ),
            NearLight::new(Point3::new(-4.0, 1.0, 2.0), None, 0.0, &centre),
        ];
        let distant = Vector3::new(0.0f32, 0.6, 0.8);
        let points = [
            Point3::new(0.3f32, -0.2, 0.5),
            Point3::new(-0.6, 0.4, 0.1),
            Point3::new(0.0, 0.0, 0.0),
        ];
        let (mut p, mut nominal, mut positions, mut axes, mut rows) =
            (vec![], vec![], vec![], vec![], vec![]);
        for point in &points {
            for light in 0..3 {
                p.extend(point.coords.iter());
                match lights.get(light) {
                    Some(l) => {
                        nominal.extend([0.0; 3]);
                        positions.extend(l.position.coords.iter());
                        axes.extend(l.axis.unwrap_or_else(Vector3::zeros).iter());
                        rows.extend([1.0, l.reference_distance_mm, l.reference_cos, l.exponent]);
                    }
                    None => {
                        nominal.extend(distant.iter());
                        positions.extend([0.0; 3]);
                        axes.extend([0.0; 3]);
                        rows.extend([0.0, 1.0, 1.0, 0.0]);
                    }
                }
            }
        }
        let n = points.len() * 3;
        let up = |v: Vec<f32>, w: usize| transfer::upload(v, [n, w], &device);
        let (directions, falloff) = sample_lighting(
            up(p, 3),
            up(nominal, 3),
            up(positions, 3),
            up(axes, 3),
            up(rows, 4),
        );
        let directions = transfer::read_values(directions).unwrap();
        let falloff = transfer::read_values(falloff).unwrap();
        for (i, point) in points.iter().enumerate() {
            for light in 0..3 {
                let k = i * 3 + light;
                let (want_direction, want_falloff) = match lights.get(light) {
                    Some(l) => (l.direction_from(point), l.falloff(point)),
                    None => (distant, 1.0),
                };
                let got = Vector3::new(
                    directions[k * 3],
                    directions[k * 3 + 1],
                    directions[k * 3 + 2],
                );
                assert!(
                    (got - want_direction).norm() < 1e-5,
                    "{got:?} vs {want_direction:?}"
                );
                assert!(
                    (falloff[k] - want_falloff).abs() < 1e-4 * want_falloff,
                    "point {i} light {light}: {} vs {want_falloff}",
                    falloff[k]
                );
            }
        }
        assert!(
            (falloff[6] - 1.0).abs() < 1e-5,
            "the centre gets the calibrated intensity"
        );
    }

    #[test]
    fn the_silhouette_band_scales_with_the_image_and_is_never_under_two_pixels() {
        assert_eq!(silhouette_band_px(96, 80), 2);
        assert_eq!(silhouette_band_px(200, 160), 3);
        assert_eq!(silhouette_band_px(612, 512), 9);
    }

    /// Taps of `f` at the tetrahedron around each of `points`.
    fn taps_of(f: impl Fn([f64; 3]) -> f64, points: &[[f64; 3]], h: f64) -> Vec<f32> {
        points
            .iter()
            .flat_map(|p| {
                TETRAHEDRON
                    .iter()
                    .map(|e| f(std::array::from_fn(|a| p[a] + h * e[a] as f64)) as f32)
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    fn gradient_error(
        f: &impl Fn([f64; 3]) -> f64,
        grad: &impl Fn([f64; 3]) -> [f64; 3],
        h: f64,
    ) -> f64 {
        let device = Device::flex();
        let points = [[0.3, -0.2, 0.1], [-0.4, 0.5, 0.25], [0.1, 0.1, -0.6]];
        let taps = transfer::upload(taps_of(f, &points, h), [points.len(), 4], &device);
        let estimated =
            transfer::read_values(tetrahedral_gradient(taps, h as f32, &device)).unwrap();
        points
            .iter()
            .zip(estimated.chunks_exact(3))
            .map(|(p, g)| {
                let exact = grad(*p);
                (0..3)
                    .map(|a| (g[a] as f64 - exact[a]).abs())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn the_tetrahedral_gradient_is_exact_on_planes_and_first_order_otherwise() {
        // A plane: exact (to float rounding) at any step.
        let plane = |p: [f64; 3]| 0.3 * p[0] - 0.5 * p[1] + 0.8 * p[2] + 0.1;
        let plane_grad = |_: [f64; 3]| [0.3, -0.5, 0.8];
        assert!(gradient_error(&plane, &plane_grad, 0.05) < 1e-5);
        // Squares have no mixed derivatives: still exact to rounding.
        let squares = |p: [f64; 3]| p[0] * p[0] + 2.0 * p[1] * p[1] - p[2] * p[2];
        let squares_grad = |p: [f64; 3]| [2.0 * p[0], 4.0 * p[1], -2.0 * p[2]];
        assert!(gradient_error(&squares, &squares_grad, 0.05) < 1e-5);
        // f = xy: the z component is off by exactly h·f_xy = h.
        let xy = |p: [f64; 3]| p[0] * p[1];
        let xy_grad = |p: [f64; 3]| [p[1], p[0], 0.0];
        for h in [0.04, 0.02, 0.01] {
            let error = gradient_error(&xy, &xy_grad, h);
            assert!((error - h).abs() < 1e-4, "h {h}: error {error}");
        }
        // A smooth field with every mixed derivative: halving h halves the error (order 1).
        let smooth = |p: [f64; 3]| (p[0] + 0.5 * p[1]).sin() * (0.7 * p[2]).cos() + p[0] * p[2];
        let smooth_grad = |p: [f64; 3]| {
            let (u, w) = (p[0] + 0.5 * p[1], 0.7 * p[2]);
            [
                u.cos() * w.cos() + p[2],
                0.5 * u.cos() * w.cos(),
                -0.7 * u.sin() * w.sin() + p[0],
            ]
        };
        let coarse = gradient_error(&smooth, &smooth_grad, 0.04);
        let fine = gradient_error(&smooth, &smooth_grad, 0.02);
        let order = (coarse / fine).log2();
        assert!(
            (0.8..1.3).contains(&order),
            "observed order {order:.2} ({coarse} → {fine})"
        );
    }

    /// `values` as a `[rows, cols]` tensor on flex.
    fn tensor2(values: &[f32], rows: usize, cols: usize) -> Tensor<2> {
        transfer::upload(values.to_vec(), [rows, cols], &Device::flex())
    }

    fn tensor1(values: &[f32]) -> Tensor<1> {
        transfer::upload(values.to_vec(), [values.len()], &Device::flex())
    }

    fn scalar(t: Tensor<1>) -> f64 {
        transfer::read_values(t).unwrap()[0] as f64
    }

    fn assert_near(got: f64, expected: f64, what: &str) {
        assert!(
            (got - expected).abs() <= 1e-5 * expected.abs().max(1.0),
            "{what}: {got} against {expected}"
        );
    }

    #[test]
    fn the_eikonal_term_is_the_mean_squared_departure_of_the_gradient_norm_from_one() {
        let term = eikonal_term(tensor2(&[1.0, 2.0, 0.5, 1.0], 4, 1));
        assert_near(scalar(term), (0.0 + 1.0 + 0.25 + 0.0) / 4.0, "eikonal");
    }

    #[test]
    fn the_rendering_and_mvs_terms_are_weighted_absolute_errors_per_inside_ray() {
        // Two rays of three samples.
        let weights = [0.1f32, 0.7, 0.2, 0.0, 0.5, 0.5];
        let radiance = [0.3f32, 0.6, 0.9, 1.0, 0.2, 0.4];
        let (target, w, inside) = ([0.5f32, 0.1], [1.0f32, 0.5], 2.0f32);
        let rendered = [
            0.1 * 0.3 + 0.7 * 0.6 + 0.2 * 0.9,
            0.0 * 1.0 + 0.5 * 0.2 + 0.5 * 0.4,
        ];
        let expected = (w[0] * (rendered[0] - target[0]).abs()
            + w[1] * (rendered[1] - target[1]).abs())
            / inside;
        let term = rendering_term(
            tensor2(&weights, 2, 3),
            tensor2(&radiance, 2, 3),
            tensor1(&target),
            tensor1(&w),
            tensor1(&[inside]),
        );
        assert_near(scalar(term), expected as f64, "rendering");
        // A ray of weight 0 (outside the term) does not count, whatever its error.
        let term = mvs_term(
            tensor1(&[-0.2, 0.05, 3.0]),
            tensor1(&[1.0, 2.0, 0.0]),
            tensor1(&[2.0]),
        );
        assert_near(scalar(term), (0.2 + 2.0 * 0.05) / 2.0, "mvs");
    }

    #[test]
    fn the_ps_term_compares_the_weight_averaged_normal_with_the_prior() {
        // One ray of two samples whose normals average to (0.6, 0, 0.8) with weights ½, ½.
        let weights = [0.5, 0.5];
        let normals = [0.6, 0.0, 0.8, 0.6, 0.0, 0.8];
        let prior = [0.0, 0.0, 1.0];
        let expected = ((0.6f64).powi(2) + (0.8f64 - 1.0).powi(2)).sqrt() * 0.7 / 1.0;
        let term = ps_term(
            tensor2(&weights, 1, 2),
            tensor2(&normals, 2, 3),
            tensor2(&prior, 1, 3),
            tensor1(&[0.7]),
            tensor1(&[1.0]),
        );
        assert_near(scalar(term), expected, "ps");
        // The prior's own normal costs nothing.
        let term = ps_term(
            tensor2(&weights, 1, 2),
            tensor2(&normals, 2, 3),
            tensor2(&[0.6, 0.0, 0.8], 1, 3),
            tensor1(&[0.7]),
            tensor1(&[1.0]),
        );
        assert!(scalar(term) < 1e-4);
    }

    #[test]
    fn the_mask_term_is_one_sided_by_default_and_two_sided_with_inside_weights() {
        // Ray 0 in the background reaches Φ 0.2; ray 1 on the object reaches Φ 0.9.
        let phi = [0.1, 0.2, 0.05, 0.9, 0.4, 0.3];
        let out_ce = -(1.0f64 - 0.2).ln();
        let in_ce = -(0.9f64).ln();
        // One-sided: only the background ray, per background pixel (it stands for 3).
        let one_sided = mask_term(
            tensor2(&phi, 2, 3),
            tensor1(&[3.0, 0.0]),
            tensor1(&[0.0, 0.0]),
        );
        assert_near(scalar(one_sided), out_ce, "one-sided mask");
        // Two-sided: both rays, per object pixel (ray 1 stands for 2).
        let two_sided = mask_term(
            tensor2(&phi, 2, 3),
            tensor1(&[3.0, 0.0]),
            tensor1(&[0.0, 2.0]),
        );
        assert_near(
            scalar(two_sided),
            (3.0 * out_ce + 2.0 * in_ce) / 2.0,
            "two-sided mask",
        );
    }

    #[test]
    fn volsdf_weights_match_the_formula_and_concentrate_at_the_surface() {
        let device = Device::flex();
        // One ray through a plane at t = 0.5: f(t) = 0.5 − t, 200 samples over [0, 1].
        let samples = 200;
        let ts: Vec<f64> = (0..samples)
            .map(|j| (j as f64 + 0.5) / samples as f64)
            .collect();
        let sdf: Vec<f32> = ts.iter().map(|t| (0.5 - t) as f32).collect();
        let delta = 1.0 / samples as f64;
        let (alpha, beta) = (1.0 / 0.01, 0.01);
        let (phi, weights) = volsdf_weights(
            transfer::upload(sdf.clone(), [1, samples], &device),
            transfer::upload(vec![delta as f32; samples], [1, samples], &device),
            transfer::upload(vec![alpha as f32], [1], &device),
            transfer::upload(vec![beta as f32], [1], &device),
        );
        let phi = transfer::read_values(phi).unwrap();
        let weights = transfer::read_values(weights).unwrap();
        // Against the formula on the host.
        let mut optical_depth = 0.0f64;
        for j in 0..samples {
            let f = sdf[j] as f64;
            let expected_phi = if f > 0.0 {
                0.5 * (-f / beta).exp()
            } else {
                1.0 - 0.5 * (f / beta).exp()
            };
            let sigma_delta = alpha * expected_phi * delta;
            let expected_w = (-optical_depth).exp() * (1.0 - (-sigma_delta).exp());
            optical_depth += sigma_delta;
            assert!((phi[j] as f64 - expected_phi).abs() < 1e-5, "Φ at {j}");
            assert!((weights[j] as f64 - expected_w).abs() < 1e-5, "w at {j}");
        }
        // Opaque behind the surface: the weights sum to 1, centred within a few β of it.
        let total: f64 = weights.iter().map(|&w| w as f64).sum();
        let depth: f64 = weights
            .iter()
            .zip(&ts)
            .map(|(&w, t)| w as f64 * t)
            .sum::<f64>()
            / total;
        assert!((total - 1.0).abs() < 1e-3, "weights sum to {total}");
        assert!((depth - 0.5).abs() < 3.0 * beta, "expected depth {depth}");
    }
}
