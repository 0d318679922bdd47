//! The training batches, drawn on the device from a seed.
//!
//! Everything a batch is drawn from — every view's candidate pixels (those whose ray meets the
//! unit sphere) with their rays, mask, priors and measured intensities, the pools the draw
//! prefers (inside the mask, the band along the silhouette, the rest), the lights — is
//! uploaded once per reconstruction ([`HostRayTables::upload`]). Each iteration then uploads only
//! the list of views it uses (at most a few dozen integers) and builds the rest on the device
//! with the counter-based generator of [`super::device_rng`]: the pixel and light draw, the
//! stratified coarse samples, their signed distances on the field, the importance sampling
//! (a cumulative sum and a search on the device), the finite-difference taps and the per-ray
//! weights of the loss. Nothing proportional to the rays or samples crosses to the host.
//!
//! The sampling distribution along a ray is a mixture: three quarters of the density follow
//! the VolSDF opacity of the coarse samples, one quarter is uniform over the ray's interval
//! inside the sphere (hierarchical sampling after NeuS/VolSDF). All `samples` are drawn from
//! the mixture by stratified inverse-CDF sampling, so they come out sorted along the ray — no
//! sort on the device — and every part of the interval keeps a share of them.
//! [`importance_host`] is the host reference the tests hold the device sampler to.

use super::data::{Normalisation, ReconView, ViewPriors, depth_point, pixel_rays};
use super::device_rng::{DeviceRng, StreamKey};
use super::field::SceneField;
use super::optimise::{LossTerms, OptimiseOptions, TETRAHEDRON, silhouette_band_px};
use super::transfer;
use anyhow::{Result, bail};
use burn::tensor::{Device, Int, Tensor};
use nalgebra::Vector3;

/// Share of the sampling density along a ray that follows the coarse opacities (the rest is
/// uniform over the ray).
const IMPORTANCE_SHARE: f32 = 0.75;

/// The random streams of one iteration (one [`StreamKey`] each).
#[derive(Clone, Copy)]
enum Stream {
    /// Per ray: pool choice, position in the pool, light.
    Draw = 0,
    /// Per coarse sample: its jitter inside its stratum.
    Coarse = 1,
    /// Per training sample: its jitter inside its stratum of the CDF.
    Importance = 2,
    /// The Eikonal term's points in the cube.
    Eikonal = 3,
}

/// Where a ray meets the unit sphere: (near, far), near ≥ 0.
pub fn sphere_interval(o: &[f32; 3], d: &[f32; 3]) -> Option<(f32, f32)> {
    let b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
    let c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - 1.0;
    let disc = b * b - c;
    if disc <= 0.0 {
        return None;
    }
    let root = disc.sqrt();
    let far = -b + root;
    (far > 0.0).then(|| ((-b - root).max(0.0), far))
}

/// The pools a view's rays are drawn from, in draw order: inside the mask, the band along the
/// silhouette, the rest (or the whole candidate set three times over when the draw is
/// uniform). An empty preferred pool falls back to all candidates.
const POOLS: usize = 3;

/// The host side of the tables, built once from the views and priors.
#[derive(Default)]
pub struct HostRayTables {
    origins: Vec<f32>,
    directions: Vec<f32>,
    near: Vec<f32>,
    far: Vec<f32>,
    inside: Vec<f32>,
    ps_normals: Vec<f32>,
    ps_weight: Vec<f32>,
    mvs_points: Vec<f32>,
    mvs_weight: Vec<f32>,
    render_weight: Vec<f32>,
    intensity_row: Vec<i32>,
    intensities: Vec<f32>,
    intensity_valid: Vec<f32>,
    pool_members: Vec<i32>,
    pool_offset: Vec<i32>,
    pool_size: Vec<f32>,
    pool_pixels_per_draw: Vec<f32>,
    lights: Vec<f32>,
    /// Per view × light, the near light's position (normalised frame), axis (world-oriented)
    /// and falloff row (see [`DeviceBatch::light_falloff`]).
    light_positions: Vec<f32>,
    light_axes: Vec<f32>,
    light_falloff: Vec<f32>,
    light_count: Vec<i32>,
    max_lights: usize,
    /// Views with at least one candidate pixel: the ones a batch may use.
    usable_views: Vec<usize>,
}

impl HostRayTables {
    /// The tables of `views` (their `priors`, the field's normalisation `norm`) for the loss
    /// terms and ray draw of `options`.
    pub fn build(
        views: &[ReconView],
        priors: &[ViewPriors],
        norm: &Normalisation,
        options: &OptimiseOptions,
    ) -> Result<Self> {
        let terms = options.terms;
        let max_lights = views
            .iter()
            .map(|v| v.stack.lights.len())
            .max()
            .unwrap_or(0);
        if max_lights == 0 {
            bail!("the views have no lights");
        }
        let mut t = HostRayTables {
            max_lights,
            ..HostRayTables::default()
        };
        let share = options.inside_ray_share.clamp(0.0, 1.0);
        let band_share = (1.0 - share) * 2.0 / 3.0;
        for (v, (view, prior)) in views.iter().zip(priors).enumerate() {
            let world_from_camera = view.camera_from_world.inverse().rotation;
            let rotate = |x: f64, y: f64, z: f64| {
                let w = world_from_camera * Vector3::new(x, y, z);
                [w.x as f32, w.y as f32, w.z as f32]
            };
            let first_candidate = t.near.len() as i32;
            let (mut inside, mut band, mut far) = (Vec::new(), Vec::new(), Vec::new());
            let (width, height) = (view.stack.width as usize, view.stack.height as usize);
            let near_mask = crate::masks::dilate_square(
                &view.stack.mask,
                width,
                height,
                silhouette_band_px(width, height),
            );
            for (pixel, (o, d)) in pixel_rays(view).into_iter().enumerate() {
                let o = norm.to_field(&o);
                let o = [o.x as f32, o.y as f32, o.z as f32];
                let d = [d.x as f32, d.y as f32, d.z as f32];
                let Some((near, far_t)) = sphere_interval(&o, &d) else {
                    continue;
                };
                let candidate = t.near.len() as i32;
                t.origins.extend(o);
                t.directions.extend(d);
                t.near.push(near);
                t.far.push(far_t);
                let is_inside = view.stack.mask[pixel];
                t.inside.push(if is_inside { 1.0 } else { 0.0 });
                let c_ps = is_inside && terms.ps && prior.ps_confident[pixel];
                let c_mvs = is_inside && terms.mvs && prior.mvs_confident[pixel];
                let n = prior.ps_normals[pixel];
                t.ps_normals
                    .extend(rotate(n[0] as f64, n[1] as f64, n[2] as f64));
                t.ps_weight.push(if c_ps { 1.0 } else { 0.0 });
                let depth = prior.depth_mm[pixel];
                let point = if c_mvs && depth > 0.0 {
                    let p = norm.to_field(&depth_point(view, pixel, depth as f64));
                    [p.x as f32, p.y as f32, p.z as f32]
                } else {
                    [0.0; 3]
                };
                t.mvs_points.extend(point);
                t.mvs_weight
                    .push(if c_mvs && depth > 0.0 { 1.0 } else { 0.0 });
                // Binary confidences: no rendering term where both priors are confident.
                let render = is_inside && terms.render && !(c_ps && c_mvs);
                t.render_weight.push(if render { 1.0 } else { 0.0 });
                if is_inside {
                    t.intensity_row
                        .push((t.intensities.len() / max_lights) as i32);
                    for light in 0..max_lights {
                        // The measurement itself: the rendering term models the near
                        // lights' falloff at each sample.
                        let value = if light < view.stack.images.len() {
                            view.stack.measured(light, pixel)
                        } else {
                            f32::NAN
                        };
                        let valid = value.is_finite();
                        t.intensities.push(if valid { value } else { 0.0 });
                        t.intensity_valid.push(if valid { 1.0 } else { 0.0 });
                    }
                    inside.push(candidate);
                } else {
                    t.intensity_row.push(0);
                    if near_mask[pixel] {
                        band.push(candidate);
                    } else {
                        far.push(candidate);
                    }
                }
            }
            let candidates: Vec<i32> = (first_candidate..t.near.len() as i32).collect();
            if !candidates.is_empty() {
                t.usable_views.push(v);
            }
            t.add_pools(candidates, [inside, band, far], share, band_share);
            t.add_lights(view, max_lights, norm);
            t.light_count.push(view.stack.lights.len() as i32);
        }
        if t.usable_views.is_empty() {
            bail!("no pixel's ray meets the object's bounding sphere: check the calibration");
        }
        // Keep every table non-empty (a scan without one inside pixel has no intensities).
        if t.intensities.is_empty() {
            t.intensities = vec![0.0; max_lights];
            t.intensity_valid = vec![0.0; max_lights];
        }
        if t.pool_members.is_empty() {
            t.pool_members.push(0);
        }
        Ok(t)
    }

    /// One view's three pools (inside, silhouette band, the rest) with their offsets, sizes
    /// and the pixels each draw stands for; an empty preferred pool falls back to all of the
    /// view's candidates, and a uniform draw (`share` 0) uses all three times over.
    fn add_pools(
        &mut self,
        candidates: Vec<i32>,
        [inside, band, far]: [Vec<i32>; POOLS],
        share: f64,
        band_share: f64,
    ) {
        // The pool and the chance of drawing from it: the mask term weighs each ray by the
        // pixels it stands for, so every pixel counts the same on either side of a
        // silhouette however densely its pool is sampled.
        let pools: [(Vec<i32>, f64); POOLS] = if share <= 0.0 {
            std::array::from_fn(|_| (candidates.clone(), 1.0))
        } else {
            [
                (inside, share),
                (band, band_share),
                (far, 1.0 - share - band_share),
            ]
        };
        for (members, chance) in pools {
            let (members, chance) = if members.is_empty() {
                (candidates.clone(), 1.0)
            } else {
                (members, chance)
            };
            self.pool_offset.push(self.pool_members.len() as i32);
            self.pool_size.push(members.len() as f32);
            self.pool_pixels_per_draw
                .push((members.len() as f64 / chance.max(1e-9)) as f32);
            self.pool_members.extend(members);
        }
    }

    /// One view's lights, padded to `max_lights`: the nominal directions in the world frame,
    /// and for near lights their positions, axes and falloff rows (a distant light's row
    /// makes the falloff 1 and keeps the nominal direction).
    fn add_lights(&mut self, view: &ReconView, max_lights: usize, norm: &Normalisation) {
        let world_from_camera = view.camera_from_world.inverse();
        let rotate = |v: Vector3<f64>| {
            let w = world_from_camera.rotation * v;
            [w.x as f32, w.y as f32, w.z as f32]
        };
        let near_lights = view
            .stack
            .geometry
            .as_ref()
            .map_or(&[][..], |g| &g.near_lights[..]);
        for light in 0..max_lights {
            let nominal = view.stack.lights.get(light);
            self.lights.extend(rotate(
                nominal.map_or(Vector3::zeros(), |l| l.cast::<f64>()),
            ));
            match near_lights.get(light).filter(|_| nominal.is_some()) {
                Some(near) => {
                    let position =
                        norm.to_field(&(world_from_camera * near.position.cast::<f64>()));
                    self.light_positions
                        .extend(position.coords.map(|c| c as f32).iter());
                    self.light_axes.extend(rotate(
                        near.axis.map_or(Vector3::zeros(), |a| a.cast::<f64>()),
                    ));
                    // Without an axis the profile is flat whatever the exponent.
                    let exponent = if near.axis.is_some() {
                        near.exponent
                    } else {
                        0.0
                    };
                    self.light_falloff.extend([
                        1.0,
                        (near.reference_distance_mm as f64 / norm.radius) as f32,
                        near.reference_cos,
                        exponent,
                    ]);
                }
                None => {
                    self.light_positions.extend([0.0; 3]);
                    self.light_axes.extend([0.0; 3]);
                    self.light_falloff.extend([0.0, 1.0, 1.0, 0.0]);
                }
            }
        }
    }

    /// The views a batch may use.
    pub fn usable_views(&self) -> &[usize] {
        &self.usable_views
    }

    /// Uploads the tables to `device` (once per reconstruction).
    pub fn upload(&self, options: &OptimiseOptions, device: &Device) -> RayTables {
        let p = self.near.len();
        let up1 = |v: &Vec<f32>| transfer::upload(v.clone(), [v.len()], device);
        let up3 = |v: &Vec<f32>| transfer::upload(v.clone(), [v.len() / 3, 3], device);
        let ints = |v: &Vec<i32>| transfer::upload_ints(v.clone(), [v.len()], device);
        let share = options.inside_ray_share.clamp(0.0, 1.0);
        // With a uniform draw the three pools are the same; never leave pool 0.
        let thresholds = if share <= 0.0 {
            [2.0, 2.0]
        } else {
            [share as f32, (share + (1.0 - share) * 2.0 / 3.0) as f32]
        };
        let counter_capacity = {
            let rays = self.usable_views.len() * options.rays_per_view;
            (rays * options.samples.max(options.coarse_samples).max(3))
                .max(options.eikonal_points * 3)
        };
        RayTables {
            candidates: p,
            origins: up3(&self.origins),
            directions: up3(&self.directions),
            near: up1(&self.near),
            far: up1(&self.far),
            inside: up1(&self.inside),
            ps_normals: up3(&self.ps_normals),
            ps_weight: up1(&self.ps_weight),
            mvs_points: up3(&self.mvs_points),
            mvs_weight: up1(&self.mvs_weight),
            render_weight: up1(&self.render_weight),
            intensity_row: ints(&self.intensity_row),
            intensities: up1(&self.intensities),
            intensity_valid: up1(&self.intensity_valid),
            pool_members: ints(&self.pool_members),
            pool_offset: ints(&self.pool_offset),
            pool_size: up1(&self.pool_size),
            pool_pixels_per_draw: up1(&self.pool_pixels_per_draw),
            lights: up3(&self.lights),
            light_positions: up3(&self.light_positions),
            light_axes: up3(&self.light_axes),
            light_falloff: transfer::upload(
                self.light_falloff.clone(),
                [self.light_falloff.len() / 4, 4],
                device,
            ),
            light_count: ints(&self.light_count),
            max_lights: self.max_lights,
            thresholds,
            tetrahedron: transfer::upload(
                TETRAHEDRON.iter().flatten().copied().collect(),
                [1, 4, 3],
                device,
            ),
            rng: DeviceRng::new(counter_capacity, device),
            device: device.clone(),
        }
    }
}

/// The tables on the device, and the generator the batches are drawn with.
pub struct RayTables {
    candidates: usize,
    origins: Tensor<2>,
    directions: Tensor<2>,
    near: Tensor<1>,
    far: Tensor<1>,
    inside: Tensor<1>,
    ps_normals: Tensor<2>,
    ps_weight: Tensor<1>,
    mvs_points: Tensor<2>,
    mvs_weight: Tensor<1>,
    render_weight: Tensor<1>,
    intensity_row: Tensor<1, Int>,
    intensities: Tensor<1>,
    intensity_valid: Tensor<1>,
    pool_members: Tensor<1, Int>,
    pool_offset: Tensor<1, Int>,
    pool_size: Tensor<1>,
    pool_pixels_per_draw: Tensor<1>,
    lights: Tensor<2>,
    light_positions: Tensor<2>,
    light_axes: Tensor<2>,
    light_falloff: Tensor<2>,
    light_count: Tensor<1, Int>,
    max_lights: usize,
    /// The pool draw's thresholds on a uniform number: below the first, the inside pool; below
    /// the second, the band; else the rest.
    thresholds: [f32; 2],
    /// `[1, 4, 3]`: the finite differences' tetrahedron.
    tetrahedron: Tensor<3>,
    rng: DeviceRng,
    device: Device,
}

/// One training batch, on the device: `rays` rays of `samples` samples, each taken at the
/// four tetrahedron vertices, then `eikonal_points` free points likewise.
pub struct DeviceBatch {
    /// Rays.
    pub rays: usize,
    /// Training samples per ray.
    pub samples: usize,
    /// Free points of the Eikonal term.
    pub eikonal_points: usize,
    /// `[(rays · samples + eikonal_points) · 4, 3]`, normalised frame.
    pub points: Tensor<2>,
    /// `[rays, samples]` interval lengths.
    pub deltas: Tensor<2>,
    /// `[rays, 3]` unit view directions (camera toward the point), world-oriented.
    pub view_dirs: Tensor<2>,
    /// `[rays, 3]` unit light directions, world-oriented: a distant light's direction, a near
    /// light's nominal one (the rendering term takes each sample's own, see
    /// [`DeviceBatch::light_falloff`]).
    pub light_dirs: Tensor<2>,
    /// `[rays, 3]` near lights' positions, normalised frame (zero for distant lights).
    pub light_positions: Tensor<2>,
    /// `[rays, 3]` near lights' optical axes, world-oriented (zero without one).
    pub light_axes: Tensor<2>,
    /// `[rays, 4]` per ray's light: near (1) or distant (0); the distance (normalised units)
    /// and the cosine off the axis at which the calibrated intensity holds; the angular
    /// profile's exponent. The falloff at a point x is (reference / |L − x|)² ·
    /// (cos∠(x − L, axis) / reference cos)^exponent, the host's `NearLight::falloff`.
    pub light_falloff: Tensor<2>,
    /// `[rays]` weight of the rendering term (0 where it does not apply).
    pub w_render: Tensor<1>,
    /// `[rays]` measured intensity.
    pub target: Tensor<1>,
    /// `[rays]` weight of the PS term (c_ps).
    pub w_ps: Tensor<1>,
    /// `[rays, 3]` PS normals, world frame.
    pub ps_normal: Tensor<2>,
    /// `[rays]` weight of the MVS term (c_mvs).
    pub w_mvs: Tensor<1>,
    /// `[rays, 3]` MVS points, normalised frame.
    pub mvs_points: Tensor<2>,
    /// `[rays]` outside the mask: the pixels the ray stands for (0 inside or with the term off).
    pub w_mask: Tensor<1>,
    /// `[rays]` inside the mask, where the two-sided mask term asks the ray to meet the
    /// surface: the pixels it stands for (0 elsewhere).
    pub w_mask_inside: Tensor<1>,
    /// `[1]`: rays inside the mask.
    pub inside_rays: Tensor<1>,
}

impl DeviceBatch {
    /// The batch on `device`'s autodiff twin, as constants of the graph.
    pub fn autodiff(self) -> Self {
        Self {
            points: self.points.autodiff(),
            deltas: self.deltas.autodiff(),
            view_dirs: self.view_dirs.autodiff(),
            light_dirs: self.light_dirs.autodiff(),
            light_positions: self.light_positions.autodiff(),
            light_axes: self.light_axes.autodiff(),
            light_falloff: self.light_falloff.autodiff(),
            w_render: self.w_render.autodiff(),
            target: self.target.autodiff(),
            w_ps: self.w_ps.autodiff(),
            ps_normal: self.ps_normal.autodiff(),
            w_mvs: self.w_mvs.autodiff(),
            mvs_points: self.mvs_points.autodiff(),
            w_mask: self.w_mask.autodiff(),
            w_mask_inside: self.w_mask_inside.autodiff(),
            inside_rays: self.inside_rays.autodiff(),
            ..self
        }
    }
}

/// What one iteration's draw is told by the optimiser.
pub struct DrawRequest<'a> {
    /// The run's seed.
    pub seed: u64,
    /// The iteration (0-based).
    pub iteration: usize,
    /// Views of this batch, from [`HostRayTables::usable_views`].
    pub views: &'a [usize],
    /// The paper's variant: this light (modulo each view's count) for every ray.
    pub single_light: Option<u32>,
    /// Hash levels active.
    pub active_levels: usize,
    /// Finite-difference step, normalised units.
    pub h: f32,
    /// VolSDF α and β (`[1]`, on the tables' device) for the coarse opacities.
    pub alpha: Tensor<1>,
    /// See `alpha`.
    pub beta: Tensor<1>,
}

/// `[n]` gathered rows of a `[N]` table.
fn pick(table: &Tensor<1>, index: &Tensor<1, Int>) -> Tensor<1> {
    table.clone().select(0, index.clone())
}

/// `[n, W]` gathered rows of a `[N, W]` table.
fn pick_rows(table: &Tensor<2>, index: &Tensor<1, Int>) -> Tensor<2> {
    table.clone().select(0, index.clone())
}

impl RayTables {
    /// Candidate pixels over all views.
    pub fn candidates(&self) -> usize {
        self.candidates
    }

    /// The batch of one iteration, drawn on the device; `field` is the inference module on the
    /// tables' device. In steps: the pixels and lights, the coarse pass, the importance
    /// samples, the finite-difference taps, the per-ray weights of the loss terms.
    pub fn draw(
        &mut self,
        field: &SceneField,
        options: &OptimiseOptions,
        request: DrawRequest<'_>,
    ) -> DeviceBatch {
        let drawn = self.draw_rays(options.rays_per_view, &request);
        let rays = drawn.rays;
        let origins = pick_rows(&self.origins, &drawn.candidate);
        let directions = pick_rows(&self.directions, &drawn.candidate);
        let near = pick(&self.near, &drawn.candidate);
        let far = pick(&self.far, &drawn.candidate);
        let coarse_f =
            self.coarse_sdf(field, options, &request, &origins, &directions, &near, &far);
        let samples = options.samples;
        let strata_jitter = self
            .rng
            .uniform(request.key(Stream::Importance), [rays, samples]);
        let sample_strata = self
            .rng
            .indices(samples)
            .float()
            .reshape([1, samples])
            .expand([rays, samples]);
        let u = (sample_strata + strata_jitter).div_scalar(samples as f32);
        let t = importance_samples(
            near.clone(),
            far.clone(),
            coarse_f,
            request.alpha.clone(),
            request.beta.clone(),
            u,
        );
        let next = Tensor::cat(
            vec![
                t.clone().slice([0..rays, 1..samples]),
                far.reshape([rays, 1]),
            ],
            1,
        );
        let deltas = (next - t.clone()).clamp_min(1e-6);
        let sample_points = along_rays(&origins, &directions, t);
        let (points, eikonal_points) = self.tap_points(sample_points, options, &request);
        self.weighted_batch(
            options,
            drawn,
            samples,
            eikonal_points,
            points,
            deltas,
            directions,
        )
    }

    /// The pixels of the batch (`per_view` from each of the request's views: a pool by its
    /// share, then a pixel in it) and the light each ray is lit by.
    fn draw_rays(&mut self, per_view: usize, request: &DrawRequest<'_>) -> DrawnRays {
        let device = self.device.clone();
        let k = request.views.len();
        let rays = k * per_view;
        let views = transfer::upload_ints(
            request.views.iter().map(|&v| v as i32).collect(),
            [k],
            &device,
        );
        let ray_view: Tensor<1, Int> = views
            .reshape([k, 1])
            .repeat_dim(1, per_view)
            .reshape([rays]);
        let u = self.rng.uniform(request.key(Stream::Draw), [rays, 3]);
        let column = |c: usize| u.clone().slice([0..rays, c..c + 1]).reshape([rays]);
        let u_pool = column(0);
        let pool = u_pool.clone().greater_equal_elem(self.thresholds[0]).int()
            + u_pool.greater_equal_elem(self.thresholds[1]).int();
        let slot = ray_view.clone().mul_scalar(POOLS as i32) + pool;
        let offset = self.pool_offset.clone().select(0, slot.clone());
        let size = pick(&self.pool_size, &slot);
        let position = (column(1) * size.clone())
            .floor()
            .min_pair(size.sub_scalar(1.0))
            .int();
        let candidate = self.pool_members.clone().select(0, offset + position);
        let light = match request.single_light {
            Some(l) => Tensor::<1, Int>::full([rays], (l & 0x3FFF_FFFF) as i32, &device)
                .remainder(self.light_count.clone().select(0, ray_view.clone())),
            None => {
                let count = self.light_count.clone().select(0, ray_view.clone()).float();
                (column(2) * count.clone())
                    .floor()
                    .min_pair(count.sub_scalar(1.0))
                    .int()
            }
        };
        let light_index = ray_view.mul_scalar(self.max_lights as i32) + light.clone();
        DrawnRays {
            rays,
            slot,
            candidate,
            light,
            light_index,
        }
    }

    /// The coarse pass: stratified depths along every ray, their signed distances (`[rays,
    /// coarse]`), without gradients; the importance samples follow from them.
    #[allow(clippy::too_many_arguments)]
    fn coarse_sdf(
        &mut self,
        field: &SceneField,
        options: &OptimiseOptions,
        request: &DrawRequest<'_>,
        origins: &Tensor<2>,
        directions: &Tensor<2>,
        near: &Tensor<1>,
        far: &Tensor<1>,
    ) -> Tensor<2> {
        let rays = near.dims()[0];
        let coarse = options.coarse_samples;
        let jitter = self
            .rng
            .uniform(request.key(Stream::Coarse), [rays, coarse]);
        let strata = self
            .rng
            .indices(coarse)
            .float()
            .reshape([1, coarse])
            .expand([rays, coarse]);
        let span = far.clone() - near.clone();
        let coarse_t = near.clone().reshape([rays, 1]).expand([rays, coarse])
            + (strata + jitter) * span.div_scalar(coarse as f32).reshape([rays, 1]);
        let coarse_points = along_rays(origins, directions, coarse_t);
        field
            .sdf_and_features(coarse_points, request.active_levels, &self.device)
            .slice([0..rays * coarse, 0..1])
            .reshape([rays, coarse])
    }

    /// The four finite-difference taps of every sample, then of every free Eikonal point
    /// (uniform in the cube); returns them and the number of Eikonal points.
    fn tap_points(
        &mut self,
        sample_points: Tensor<2>,
        options: &OptimiseOptions,
        request: &DrawRequest<'_>,
    ) -> (Tensor<2>, usize) {
        let taps = |centres: Tensor<2>| -> Tensor<2> {
            let n = centres.dims()[0];
            (centres.reshape([n, 1, 3]).expand([n, 4, 3])
                + self
                    .tetrahedron
                    .clone()
                    .mul_scalar(request.h)
                    .expand([n, 4, 3]))
            .reshape([n * 4, 3])
        };
        let eikonal_points = if options.terms.eikonal {
            options.eikonal_points
        } else {
            0
        };
        let mut points = vec![taps(sample_points)];
        if eikonal_points > 0 {
            let free = self
                .rng
                .uniform(request.key(Stream::Eikonal), [eikonal_points, 3])
                .mul_scalar(2.0)
                .sub_scalar(1.0);
            points.push(taps(free));
        }
        (Tensor::cat(points, 0), eikonal_points)
    }

    /// The batch with every ray's targets and the weights of its loss terms.
    #[allow(clippy::too_many_arguments)]
    fn weighted_batch(
        &self,
        options: &OptimiseOptions,
        drawn: DrawnRays,
        samples: usize,
        eikonal_points: usize,
        points: Tensor<2>,
        deltas: Tensor<2>,
        directions: Tensor<2>,
    ) -> DeviceBatch {
        let DrawnRays {
            rays,
            slot,
            candidate,
            light,
            light_index,
        } = drawn;
        // Per-ray weights of the loss terms.
        let terms: LossTerms = options.terms;
        let inside = pick(&self.inside, &candidate);
        let pixels_per_draw = pick(&self.pool_pixels_per_draw, &slot);
        let intensity_index = self
            .intensity_row
            .clone()
            .select(0, candidate.clone())
            .mul_scalar(self.max_lights as i32)
            + light;
        let valid = pick(&self.intensity_valid, &intensity_index);
        let outside = inside.clone().neg().add_scalar(1.0);
        let mask_on = if terms.mask { 1.0 } else { 0.0 };
        let mask_inside_on = if terms.mask && options.mask_inside {
            1.0
        } else {
            0.0
        };
        DeviceBatch {
            rays,
            samples,
            eikonal_points,
            points,
            deltas,
            view_dirs: directions,
            light_dirs: pick_rows(&self.lights, &light_index),
            light_positions: pick_rows(&self.light_positions, &light_index),
            light_axes: pick_rows(&self.light_axes, &light_index),
            light_falloff: pick_rows(&self.light_falloff, &light_index),
            w_render: pick(&self.render_weight, &candidate) * valid,
            target: pick(&self.intensities, &intensity_index),
            w_ps: pick(&self.ps_weight, &candidate),
            ps_normal: pick_rows(&self.ps_normals, &candidate),
            w_mvs: pick(&self.mvs_weight, &candidate),
            mvs_points: pick_rows(&self.mvs_points, &candidate),
            w_mask: (outside * pixels_per_draw.clone()).mul_scalar(mask_on),
            w_mask_inside: (inside.clone() * pixels_per_draw).mul_scalar(mask_inside_on),
            inside_rays: inside.sum(),
        }
    }
}

/// The rays of one draw: which candidate pixel each is, its pool slot and its light.
struct DrawnRays {
    rays: usize,
    /// View × pool of every ray.
    slot: Tensor<1, Int>,
    /// Its pixel, an index into the candidate tables.
    candidate: Tensor<1, Int>,
    /// Its light, within its view.
    light: Tensor<1, Int>,
    /// View × light, an index into the light tables.
    light_index: Tensor<1, Int>,
}

impl DrawRequest<'_> {
    /// The key of this iteration's random stream `stream`.
    fn key(&self, stream: Stream) -> StreamKey {
        StreamKey::new(self.seed, self.iteration as u64, stream as u64)
    }
}

/// `[rays · n, 3]` points `o + t d` for `t` `[rays, n]`.
fn along_rays(origins: &Tensor<2>, directions: &Tensor<2>, t: Tensor<2>) -> Tensor<2> {
    let [rays, n] = t.dims();
    let o = origins.clone().reshape([rays, 1, 3]).expand([rays, n, 3]);
    let d = directions
        .clone()
        .reshape([rays, 1, 3])
        .expand([rays, n, 3]);
    (o + d * t.reshape([rays, n, 1]).expand([rays, n, 3])).reshape([rays * n, 3])
}

/// The training samples' positions `[rays, S]` along rays with interval `[near, far]`
/// (`[rays]`), from the signed distances of `C` stratified coarse samples (`coarse_f`,
/// `[rays, C]`, one per stratum of width `(far − near)/C`), VolSDF's α and β (`[1]`), and `u`,
/// `[rays, S]` increasing numbers in [0, 1) (stratified): inverse-CDF sampling of the mixture
/// of the coarse opacities (`IMPORTANCE_SHARE`) and the uniform density. Sorted along each
/// ray because `u` is.
///
/// Each stratum's opacity uses β no narrower than half the stratum: a sharp density between
/// two coarse samples must still draw samples to it.
pub fn importance_samples(
    near: Tensor<1>,
    far: Tensor<1>,
    coarse_f: Tensor<2>,
    alpha: Tensor<1>,
    beta: Tensor<1>,
    u: Tensor<2>,
) -> Tensor<2> {
    let [rays, coarse] = coarse_f.dims();
    let samples = u.dims()[1];
    let width: Tensor<2> = (far - near.clone())
        .div_scalar(coarse as f32)
        .reshape([rays, 1]);
    let wide = width
        .clone()
        .mul_scalar(0.5)
        .max_pair(beta.clone().reshape([1, 1]).expand([rays, 1]));
    let alpha_wide = (alpha * beta).reshape([1, 1]).expand([rays, 1]) / wide.clone();
    // σ = α Φ_β(−f), Φ_β(−f) = ½ exp(−|f|/β) outside (f > 0), 1 − ½ exp(−|f|/β) inside.
    let e = (coarse_f.clone().abs() / wide.expand([rays, coarse]))
        .neg()
        .exp()
        .mul_scalar(0.5);
    let outside = coarse_f.greater_elem(0.0);
    let phi = e.clone().neg().add_scalar(1.0).mask_where(outside, e);
    let tau = phi * (alpha_wide * width.clone()).expand([rays, coarse]);
    let opacity = tau.clone().neg().exp().neg().add_scalar(1.0);
    let transmittance = (tau.clone().cumsum(1) - tau).neg().exp();
    let weights = (transmittance * opacity).add_scalar(1e-4);
    let total = weights.clone().sum_dim(1).expand([rays, coarse]);
    let mixture = (weights / total)
        .mul_scalar(IMPORTANCE_SHARE)
        .add_scalar((1.0 - IMPORTANCE_SHARE) / coarse as f32);
    let cdf = mixture.cumsum(1);
    let cdf = cdf.clone()
        / cdf
            .slice([0..rays, coarse - 1..coarse])
            .expand([rays, coarse]);
    // The stratum of each u: how many inner CDF values are ≤ u.
    let bin: Tensor<2, Int> = u
        .clone()
        .reshape([rays, samples, 1])
        .expand([rays, samples, coarse - 1])
        .greater_equal(
            cdf.clone()
                .slice([0..rays, 0..coarse - 1])
                .reshape([rays, 1, coarse - 1])
                .expand([rays, samples, coarse - 1]),
        )
        .int()
        .sum_dim(2)
        .reshape([rays, samples]);
    // Each stratum's share of the normalised CDF, and the CDF below it.
    let below = Tensor::cat(
        vec![
            Tensor::zeros([rays, 1], &cdf.device()),
            cdf.clone().slice([0..rays, 0..coarse - 1]),
        ],
        1,
    );
    let mass = cdf.clone() - below.clone();
    let lower = below.gather(1, bin.clone());
    let bin_mass = mass.gather(1, bin.clone()).clamp_min(1e-9);
    let within = ((u - lower) / bin_mass).clamp(0.0, 1.0);
    near.reshape([rays, 1]).expand([rays, samples])
        + (bin.float() + within) * width.expand([rays, samples])
}

/// The host reference of [`importance_samples`] for one ray, in f64: `coarse_f` (`C` values),
/// `u` (`S` increasing numbers in [0, 1)).
pub fn importance_host(
    near: f64,
    far: f64,
    coarse_f: &[f64],
    alpha: f64,
    beta: f64,
    u: &[f64],
) -> Vec<f64> {
    let coarse = coarse_f.len();
    let width = (far - near) / coarse as f64;
    let wide = beta.max(0.5 * width);
    let alpha_wide = alpha * beta / wide;
    let mut weights = Vec::with_capacity(coarse);
    let mut optical_depth = 0.0f64;
    for &f in coarse_f {
        let e = 0.5 * (-f.abs() / wide).exp();
        let phi = if f > 0.0 { e } else { 1.0 - e };
        let tau = alpha_wide * phi * width;
        weights.push((-optical_depth).exp() * (1.0 - (-tau).exp()) + 1e-4);
        optical_depth += tau;
    }
    let total: f64 = weights.iter().sum();
    let share = IMPORTANCE_SHARE as f64;
    let mass: Vec<f64> = weights
        .iter()
        .map(|w| share * w / total + (1.0 - share) / coarse as f64)
        .collect();
    let mut cdf = vec![0.0];
    for m in &mass {
        cdf.push(cdf.last().copied().unwrap_or(0.0) + m);
    }
    u.iter()
        .map(|&u| {
            let bin = (1..coarse).filter(|&j| cdf[j] <= u).count();
            let within = ((u - cdf[bin]) / mass[bin].max(1e-9)).clamp(0.0, 1.0);
            near + (bin as f64 + within) * width
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// The two-sample Kolmogorov–Smirnov statistic.
    fn ks_statistic(mut a: Vec<f64>, mut b: Vec<f64>) -> f64 {
        a.sort_by(f64::total_cmp);
        b.sort_by(f64::total_cmp);
        let (mut i, mut j, mut worst) = (0, 0, 0.0f64);
        while i < a.len() && j < b.len() {
            if a[i] <= b[j] {
                i += 1;
            } else {
                j += 1;
            }
            worst = worst.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
        }
        worst
    }

    /// Rays through a plane at depth `surface` (f = surface − t), with their coarse samples
    /// placed as the device sampler places them, jittered by `jitter(ray, j)`.
    fn plane_rays(
        rays: usize,
        coarse: usize,
        surface: f64,
        mut jitter: impl FnMut(usize, usize) -> f64,
    ) -> Vec<f64> {
        (0..rays)
            .flat_map(|r| (0..coarse).map(move |j| (r, j)))
            .map(|(r, j)| surface - (j as f64 + jitter(r, j)) / coarse as f64)
            .collect()
    }

    /// The device sampler and the host reference draw the same distribution of sample depths
    /// along rays through a plane: a seeded two-sample KS test (device: the counter-based
    /// generator; host: `StdRng`), and the samples come out sorted along every ray.
    fn check_device_sampler_against_host(device: &Device) {
        let (rays, coarse, samples) = (256, 32, 24);
        let (alpha, beta, surface) = (50.0f64, 0.02f64, 0.62f64);
        let mut rng = DeviceRng::new(rays * coarse, device);
        // Device: coarse jitter and strata jitter from the device generator.
        let key = |s: u64| StreamKey::new(5, 0, s);
        let coarse_jitter = transfer::read_values(rng.uniform(key(1), [rays, coarse])).unwrap();
        let f_device: Vec<f32> = plane_rays(rays, coarse, surface, |r, j| {
            coarse_jitter[r * coarse + j] as f64
        })
        .iter()
        .map(|&f| f as f32)
        .collect();
        let strata = rng.uniform(key(2), [rays, samples]);
        let offsets: Vec<f32> = (0..rays * samples).map(|k| (k % samples) as f32).collect();
        let u = (transfer::upload(offsets, [rays, samples], device) + strata)
            .div_scalar(samples as f32);
        let t_device = transfer::read_values(importance_samples(
            transfer::upload(vec![0.0; rays], [rays], device),
            transfer::upload(vec![1.0; rays], [rays], device),
            transfer::upload(f_device, [rays, coarse], device),
            transfer::upload(vec![alpha as f32], [1], device),
            transfer::upload(vec![beta as f32], [1], device),
            u,
        ))
        .unwrap();
        for ray in t_device.chunks_exact(samples) {
            assert!(ray.windows(2).all(|w| w[0] <= w[1]), "unsorted: {ray:?}");
            assert!(ray.iter().all(|t| (0.0..=1.0).contains(t)));
        }
        // Host: the same algorithm with an independent generator.
        let mut host_rng = StdRng::seed_from_u64(9);
        let mut t_host = Vec::new();
        for _ in 0..rays {
            let f: Vec<f64> = plane_rays(1, coarse, surface, |_, _| host_rng.random::<f64>());
            let u: Vec<f64> = (0..samples)
                .map(|k| (k as f64 + host_rng.random::<f64>()) / samples as f64)
                .collect();
            t_host.extend(importance_host(0.0, 1.0, &f, alpha, beta, &u));
        }
        let t_device: Vec<f64> = t_device.iter().map(|&t| t as f64).collect();
        // Three quarters of the samples gather within a few β of the surface.
        let near_surface = t_device
            .iter()
            .filter(|t| (*t - surface).abs() < 0.1)
            .count() as f64
            / t_device.len() as f64;
        assert!(
            near_surface > 0.6,
            "{near_surface} of the samples near the surface"
        );
        // KS at the 0.1 % level for two samples of n: c(α) √(2/n), c = 1.95.
        let n = t_host.len() as f64;
        let critical = 1.95 * (2.0 / n).sqrt();
        let d = ks_statistic(t_device, t_host);
        assert!(d < critical, "KS statistic {d} ≥ {critical}");
    }

    #[test]
    fn the_device_sampler_draws_the_host_references_distribution_on_flex() {
        check_device_sampler_against_host(&Device::flex());
    }

    #[test]
    fn the_device_sampler_draws_the_host_references_distribution_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("sampler on wgpu") {
            check_device_sampler_against_host(&device);
        }
    }

    #[test]
    fn a_wrong_distribution_fails_the_same_test() {
        // The test's power: uniform samples against the importance sampler's are far apart.
        let mut host_rng = StdRng::seed_from_u64(3);
        let (coarse, samples) = (32, 24);
        let mut importance = Vec::new();
        let mut uniform = Vec::new();
        for _ in 0..256 {
            let f: Vec<f64> = plane_rays(1, coarse, 0.62, |_, _| host_rng.random::<f64>());
            let u: Vec<f64> = (0..samples)
                .map(|k| (k as f64 + host_rng.random::<f64>()) / samples as f64)
                .collect();
            importance.extend(importance_host(0.0, 1.0, &f, 50.0, 0.02, &u));
            uniform.extend(u);
        }
        let critical = 1.95 * (2.0 / importance.len() as f64).sqrt();
        assert!(ks_statistic(importance, uniform) > critical);
    }

    #[test]
    fn rays_that_miss_the_sphere_have_no_interval() {
        assert_eq!(sphere_interval(&[0.0, 2.0, -3.0], &[0.0, 0.0, 1.0]), None);
        let (near, far) = sphere_interval(&[0.0, 0.0, -3.0], &[0.0, 0.0, 1.0]).unwrap();
        assert!((near - 2.0).abs() < 1e-6 && (far - 4.0).abs() < 1e-6);
    }

    #[test]
    fn dilation_grows_a_pixel_into_a_square_clipped_at_the_border() {
        let (width, height) = (7, 5);
        let mut mask = vec![false; width * height];
        mask[width + 1] = true; // (x 1, y 1)
        let grown = crate::masks::dilate_square(&mask, width, height, 2);
        for y in 0..height {
            for x in 0..width {
                let expected = x <= 3 && y <= 3;
                assert_eq!(grown[y * width + x], expected, "pixel ({x}, {y})");
            }
        }
        assert_eq!(crate::masks::dilate_square(&mask, width, height, 0), mask);
    }
}
