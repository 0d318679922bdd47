//! The plane sweep of one reference view, on burn.
//!
//! For each depth hypothesis every reference pixel's ray (distortion included, through
//! [`CameraModel::ray`]) gives a 3-D point; the point is moved into each source camera,
//! projected with its Brown–Conrady distortion, and the source image (and its mask) sampled
//! there bilinearly (`grid_sample_2d`). Windowed NCC between the reference and the warped source
//! uses box filters (`avg_pool2d`); the sources' scores are averaged (dropping the worst when
//! there are three or more, so one occluded source does not veto the true depth) and the
//! scores over hypotheses reduced by a softmax with a temperature (paper, eq. 5):
//! depth = Σ_j p_j·d_j.
//!
//! [`CameraModel::ray`]: calibration::camera::CameraModel::ray
//!
//! The confidence describes the depth that is reported: it is the wide sweep's probability
//! mass within the refinement's half-width of that depth (MVSNet's "photometric confidence",
//! the probability summed over the hypotheses next to the estimate). Where the wide sweep is
//! sure, that mass is the best hypothesis' probability and its neighbours'; where the
//! refinement moved the depth off the wide sweep's mode, or the distribution has several
//! modes, it is what the wide sweep says of the reported depth, not of its own best guess.
//!
//! Hypotheses are processed in chunks with an online softmax, so memory stays bounded at any
//! image size and depth count. Pixels are per-pixel hypotheses `start + k·step`: the wide sweep
//! uses one range per view (fronto-parallel planes), the refinement a narrow range centred on
//! each pixel's wide-sweep depth, so its windows follow the surface found so far.

use super::{DepthMap, MvsOptions, MvsView};
use anyhow::{Result, bail};
use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::{
    AvgPoolOptions, GridSampleOptions, GridSamplePaddingMode, InterpolateMode,
};
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::{Point2, Vector3};

/// Score of a hypothesis a source cannot judge (outside its image or silhouette, or behind
/// it): as bad as anti-correlation, so the silhouettes bound the depth too.
const INVALID_SCORE: f32 = -1.0;

/// Added to the product of the two windows' variances (image scaled to mean 1) so a window
/// with a contrast below ≈2 % of the mean scores near 0 instead of amplifying noise.
const VARIANCE_PRODUCT_FLOOR: f32 = 1.6e-7;

/// Samples a source must land inside its silhouette by (bilinear mask value) to count.
const MASK_INSIDE: f32 = 0.5;

/// Nearest camera-frame z accepted as in front of a source camera, mm.
const MIN_Z_MM: f32 = 1e-3;

/// Largest hypothesis chunk on `device`, in pixel-hypotheses over all sources: bounds memory
/// (≈ a dozen f32 temporaries of this size) at any resolution. A graphics card takes 2²⁵
/// (about 1.6 GB of temporaries; a 612×512 view with four sources sweeps 26 hypotheses a
/// chunk, against one at 2²¹), a CPU 2²¹, where a larger chunk only costs memory.
fn chunk_elements(device: &Device) -> usize {
    if crate::recon::transfer::is_graphics_card(device) {
        1 << 25
    } else {
        1 << 21
    }
}

/// The wide sweep's hypotheses: `near_mm + k·step_mm` for k in 0..count.
struct WideGrid {
    near_mm: f32,
    step_mm: f32,
    count: usize,
}

/// Half-width of the refinement range in wide-sweep steps: the wide sweep's soft-argmax is
/// within a step of the truth where it is confident.
const REFINE_HALF_WIDTH_STEPS: f32 = 1.5;

/// The online softmax over hypothesis chunks: eq. 5 without holding every hypothesis' score.
///
/// Per pixel it keeps the running maximum logit m, Σ exp(l−m) and Σ exp(l−m)·d; the softmax
/// depth is their ratio and the best hypothesis' probability is exp(m−m)/Σ exp(l−m).
pub struct SoftmaxDepth {
    state: Option<(Tensor<1>, Tensor<1>, Tensor<1>)>,
}

impl Default for SoftmaxDepth {
    fn default() -> Self {
        Self::new()
    }
}

impl SoftmaxDepth {
    /// An empty reduction.
    pub fn new() -> Self {
        Self { state: None }
    }

    /// Adds a chunk: `logits` and `depths` are `[hypotheses, pixels]`.
    pub fn add(&mut self, logits: Tensor<2>, depths: Tensor<2>) {
        let chunk_max: Tensor<1> = logits.clone().max_dim(0).squeeze_dim(0);
        let (max, sum, weighted) = match self.state.take() {
            None => {
                let e = (logits - chunk_max.clone().unsqueeze_dim(0)).exp();
                let sum = e.clone().sum_dim(0).squeeze_dim(0);
                let weighted = (e * depths).sum_dim(0).squeeze_dim(0);
                (chunk_max, sum, weighted)
            }
            Some((max, sum, weighted)) => {
                let new_max = max.clone().max_pair(chunk_max);
                let rescale = (max - new_max.clone()).exp();
                let e = (logits - new_max.clone().unsqueeze_dim(0)).exp();
                let sum = sum * rescale.clone() + e.clone().sum_dim(0).squeeze_dim(0);
                let weighted = weighted * rescale + (e * depths).sum_dim(0).squeeze_dim(0);
                (new_max, sum, weighted)
            }
        };
        self.state = Some((max, sum, weighted));
    }

    /// Softmax-weighted depth and the best hypothesis' probability, per pixel; `None` before
    /// any chunk.
    pub fn finish(self) -> Option<(Tensor<1>, Tensor<1>)> {
        self.finish_with_partition()
            .map(|done| (done.depth, done.partition.recip()))
    }

    /// The reduction with what it takes to find any hypothesis' probability afterwards:
    /// p = exp(l − max_logit) / partition.
    fn finish_with_partition(self) -> Option<SoftmaxDone> {
        self.state.map(|(max, sum, weighted)| SoftmaxDone {
            depth: weighted / sum.clone(),
            max_logit: max,
            partition: sum,
        })
    }
}

/// A finished softmax over hypotheses, per pixel.
struct SoftmaxDone {
    /// Σ_j p_j·d_j.
    depth: Tensor<1>,
    /// The largest logit.
    max_logit: Tensor<1>,
    /// Σ_j exp(l_j − max_logit).
    partition: Tensor<1>,
}

/// A source view on the device: its image and mask as two channels, and what moves reference
/// rays into it.
struct Source {
    image_and_mask: Tensor<4>,
    /// Reference rays (scaled to unit z) rotated into the source frame, per component `[1, N]`.
    rotated_rays: [Tensor<2>; 3],
    /// Reference camera centre in the source frame, mm.
    translation: Vector3<f32>,
    camera: calibration::camera::CameraModel,
}

/// The reference view on the device.
struct Reference {
    width: usize,
    height: usize,
    image: Tensor<4>,
    mean: Tensor<4>,
    variance: Tensor<4>,
}

/// Everything one reference view's sweeps share.
struct Sweep<'a> {
    device: &'a Device,
    reference: Reference,
    sources: Vec<Source>,
    window: usize,
    temperature: f32,
}

/// Depth and confidence of `views[reference]` from the given `sources` over the depth range
/// `[near_mm, far_mm]`, with `options.depths` wide and `options.refine_depths` narrow hypotheses.
pub fn sweep_view(
    device: &Device,
    views: &[MvsView],
    reference: usize,
    sources: &[usize],
    (near_mm, far_mm): (f64, f64),
    options: &MvsOptions,
) -> Result<DepthMap> {
    options.validate()?;
    if sources.is_empty() {
        bail!("view {reference} has no source views to match against");
    }
    if !(near_mm > 0.0 && far_mm > near_mm) {
        bail!("view {reference}: the depth range {near_mm}..{far_mm} mm is empty");
    }
    let sweep = Sweep::new(device, views, reference, sources, options);
    let n = sweep.reference.width * sweep.reference.height;
    let step = ((far_mm - near_mm) / (options.depths - 1) as f64) as f32;
    let start = Tensor::<1>::full([n], near_mm as f32, device);
    let steps = Tensor::<1>::full([n], step, device);
    let wide = sweep.run(start, steps, options.depths);
    let half = REFINE_HALF_WIDTH_STEPS * step;
    let depth = if options.refine_depths >= 2 {
        let start = wide.depth.clone().sub_scalar(half);
        let steps = Tensor::<1>::full([n], 2.0 * half / (options.refine_depths - 1) as f32, device);
        sweep.run(start, steps, options.refine_depths).depth
    } else {
        wide.depth.clone()
    };
    let grid = WideGrid {
        near_mm: near_mm as f32,
        step_mm: step,
        count: options.depths,
    };
    let confidence = sweep.mass_near(&wide, &grid, depth.clone(), half);
    let depth: Vec<f32> = to_vec(depth)?;
    let confidence: Vec<f32> = to_vec(confidence)?;
    let mask = &views[reference].mask;
    Ok(DepthMap {
        width: sweep.reference.width as u32,
        height: sweep.reference.height as u32,
        depth_mm: depth
            .iter()
            .zip(mask)
            .map(|(&d, &m)| if m && d.is_finite() { d } else { 0.0 })
            .collect(),
        confidence: confidence
            .iter()
            .zip(mask)
            .map(|(&c, &m)| if m && c.is_finite() { c } else { 0.0 })
            .collect(),
    })
}

fn to_vec(tensor: Tensor<1>) -> Result<Vec<f32>> {
    tensor
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("reading the sweep's result back from the device: {e:?}"))
}

/// An image as `[1, 1, H, W]`.
fn image_tensor(values: &[f32], width: usize, height: usize, device: &Device) -> Tensor<4> {
    Tensor::from_data(
        TensorData::new(values.to_vec(), [1, 1, height, width]),
        device,
    )
}

impl<'a> Sweep<'a> {
    fn new(
        device: &'a Device,
        views: &[MvsView],
        reference: usize,
        sources: &[usize],
        options: &MvsOptions,
    ) -> Self {
        let view = &views[reference];
        let (width, height) = (view.camera.width as usize, view.camera.height as usize);
        // Rays scaled to z = 1, so a hypothesis' depth multiplies them into camera-frame points.
        let rays: Vec<Vector3<f64>> = (0..width * height)
            .map(|i| {
                let pixel = Point2::new((i % width) as f64, (i / width) as f64);
                let ray = view.camera.ray(&pixel).into_inner();
                ray / ray.z
            })
            .collect();
        let world_from_reference = view.camera_from_world.inverse();
        let sources = sources
            .iter()
            .map(|&s| {
                let source = &views[s];
                let source_from_reference = source.camera_from_world * world_from_reference;
                let rotation = source_from_reference.rotation.to_rotation_matrix();
                let component = |axis: usize| {
                    let values: Vec<f32> =
                        rays.iter().map(|r| (rotation * r)[axis] as f32).collect();
                    Tensor::<2>::from_data(TensorData::new(values, [1, width * height]), device)
                };
                let (sw, sh) = (source.camera.width as usize, source.camera.height as usize);
                let mask: Vec<f32> = source.mask.iter().map(|&m| f32::from(m)).collect();
                let image_and_mask = Tensor::cat(
                    vec![
                        image_tensor(&source.image, sw, sh, device),
                        image_tensor(&mask, sw, sh, device),
                    ],
                    1,
                );
                Source {
                    image_and_mask,
                    rotated_rays: [component(0), component(1), component(2)],
                    translation: source_from_reference.translation.vector.cast::<f32>(),
                    camera: source.camera,
                }
            })
            .collect();
        let image = image_tensor(&view.image, width, height, device);
        let mean = box_filter(image.clone(), options.window);
        let variance = (box_filter(image.clone().powi_scalar(2), options.window)
            - mean.clone().powi_scalar(2))
        .clamp_min(0.0);
        Self {
            device,
            reference: Reference {
                width,
                height,
                image,
                mean,
                variance,
            },
            sources,
            window: options.window,
            temperature: options.temperature,
        }
    }

    /// Sweeps hypotheses `start + k·step`, k = 0..count, returning the finished softmax per
    /// pixel.
    fn run(&self, start: Tensor<1>, step: Tensor<1>, count: usize) -> SoftmaxDone {
        let n = self.reference.width * self.reference.height;
        let chunk = (chunk_elements(self.device) / (n * self.sources.len())).clamp(1, count);
        let mut softmax = SoftmaxDepth::new();
        let (start, step) = (start.unsqueeze_dim::<2>(0), step.unsqueeze_dim::<2>(0));
        let mut first = 0;
        while first < count {
            let size = chunk.min(count - first);
            let indices: Vec<f32> = (first..first + size).map(|k| k as f32).collect();
            let k = Tensor::<2>::from_data(TensorData::new(indices, [size, 1]), self.device);
            let depths = start.clone() + step.clone() * k;
            let score = self.score(depths.clone());
            softmax.add(score.div_scalar(self.temperature), depths);
            first += size;
        }
        // `count` ≥ 2 is validated, so a chunk was added.
        softmax
            .finish_with_partition()
            .unwrap_or_else(|| SoftmaxDone {
                depth: Tensor::zeros([n], self.device),
                max_logit: Tensor::zeros([n], self.device),
                partition: Tensor::ones([n], self.device),
            })
    }

    /// The wide sweep's probability mass within `half` mm of `depth` (per pixel): its
    /// hypotheses there are scored again, one hypothesis per pass so memory stays within the
    /// sweep's chunk, and normalised by the wide sweep's own partition.
    fn mass_near(
        &self,
        wide: &SoftmaxDone,
        grid: &WideGrid,
        depth: Tensor<1>,
        half: f32,
    ) -> Tensor<1> {
        // The lowest wide hypothesis at or above depth − half; a window of 2·half holds at
        // most ⌊2·half/step⌋ + 1 of them.
        let first = (depth.clone().sub_scalar(half + grid.near_mm))
            .div_scalar(grid.step_mm)
            .ceil()
            .clamp_min(0.0);
        let in_window = (2.0 * half / grid.step_mm).floor() as usize + 1;
        let last_index = (grid.count - 1) as f32;
        let mut mass = Tensor::<1>::zeros(depth.dims(), self.device);
        for j in 0..in_window {
            let index = first.clone().add_scalar(j as f32);
            let hypothesis = index
                .clone()
                .mul_scalar(grid.step_mm)
                .add_scalar(grid.near_mm);
            let logit = self
                .score(hypothesis.clone().unsqueeze_dim(0))
                .squeeze_dim(0)
                .div_scalar(self.temperature);
            let inside = (hypothesis - depth.clone())
                .abs()
                .lower_equal_elem(half + 1e-3 * grid.step_mm)
                .float()
                * index.lower_equal_elem(last_index).float();
            mass = mass + (logit - wide.max_logit.clone()).exp() * inside;
        }
        mass / wide.partition.clone()
    }

    /// Aggregated NCC of hypotheses `depths` (`[hypotheses, pixels]`), same shape.
    fn score(&self, depths: Tensor<2>) -> Tensor<2> {
        let scores: Vec<Tensor<2>> = self
            .sources
            .iter()
            .map(|source| self.ncc(source, depths.clone()))
            .collect();
        let count = scores.len();
        let stacked: Tensor<3> = Tensor::stack(scores, 0);
        // Three or more sources: drop the worst one, which is the occluded one where any is.
        let kept = if count >= 3 { count - 1 } else { count };
        let kept_scores = if kept < count {
            stacked.topk(kept, 0)
        } else {
            stacked
        };
        kept_scores.mean_dim(0).squeeze_dim(0)
    }

    /// NCC between the reference windows and the source warped by `depths`.
    fn ncc(&self, source: &Source, depths: Tensor<2>) -> Tensor<2> {
        let [hypotheses, n] = depths.dims();
        let (w, h) = (self.reference.width, self.reference.height);
        let [ax, ay, az] = &source.rotated_rays;
        let t = &source.translation;
        let x = (ax.clone() * depths.clone()).add_scalar(t.x);
        let y = (ay.clone() * depths.clone()).add_scalar(t.y);
        let z = (az.clone() * depths).add_scalar(t.z);
        let behind = z.clone().lower_elem(MIN_Z_MM);
        let z = z.clamp_min(MIN_Z_MM);
        let (u, v) = project(&source.camera, x / z.clone(), y / z);
        // Behind the camera: push the sample off the image, where grid sampling reads zeros
        // (an invalid mask value).
        let u = u.mask_fill(behind, -1e4);
        let (sw, sh) = (source.camera.width as f32, source.camera.height as f32);
        // align_corners: −1 and 1 are the centres of the first and last pixels.
        let gx = u.mul_scalar(2.0 / (sw - 1.0)).sub_scalar(1.0);
        let gy = v.mul_scalar(2.0 / (sh - 1.0)).sub_scalar(1.0);
        let grid: Tensor<3> = Tensor::stack(vec![gx, gy], 2);
        let grid = grid.reshape([1, hypotheses * h, w, 2]);
        let options = GridSampleOptions {
            mode: InterpolateMode::Bilinear,
            padding_mode: GridSamplePaddingMode::Zeros,
            align_corners: true,
        };
        let sampled = source.image_and_mask.clone().grid_sample_2d(grid, options);
        let warped = sampled
            .clone()
            .narrow(1, 0, 1)
            .reshape([hypotheses, 1, h, w]);
        let inside = sampled.narrow(1, 1, 1).reshape([hypotheses, n]);
        let mean = box_filter(warped.clone(), self.window);
        let variance = (box_filter(warped.clone().powi_scalar(2), self.window)
            - mean.clone().powi_scalar(2))
        .clamp_min(0.0);
        let cross = box_filter(warped * self.reference.image.clone(), self.window);
        let covariance = cross - mean * self.reference.mean.clone();
        let ncc = covariance
            / (variance * self.reference.variance.clone())
                .add_scalar(VARIANCE_PRODUCT_FLOOR)
                .sqrt();
        ncc.reshape([hypotheses, n])
            .mask_fill(inside.lower_elem(MASK_INSIDE), INVALID_SCORE)
    }
}

/// Pixel coordinates of normalised camera coordinates, with the camera's distortion.
fn project(
    camera: &calibration::camera::CameraModel,
    x: Tensor<2>,
    y: Tensor<2>,
) -> (Tensor<2>, Tensor<2>) {
    let d = &camera.distortion;
    let k = &camera.intrinsics;
    let r2 = x.clone().powi_scalar(2) + y.clone().powi_scalar(2);
    let radial = ((r2.clone().mul_scalar(d.k3 as f32).add_scalar(d.k2 as f32)) * r2.clone())
        .add_scalar(d.k1 as f32)
        * r2.clone();
    let radial = radial.add_scalar(1.0);
    let xy = x.clone() * y.clone();
    let xd = x.clone() * radial.clone()
        + xy.clone().mul_scalar(2.0 * d.p1 as f32)
        + (r2.clone() + x.powi_scalar(2).mul_scalar(2.0)).mul_scalar(d.p2 as f32);
    let yd = y.clone() * radial
        + (r2 + y.powi_scalar(2).mul_scalar(2.0)).mul_scalar(d.p1 as f32)
        + xy.mul_scalar(2.0 * d.p2 as f32);
    let u = xd.clone().mul_scalar(k.fx as f32) + yd.clone().mul_scalar(k.skew as f32);
    let v = yd.mul_scalar(k.fy as f32);
    (u.add_scalar(k.cx as f32), v.add_scalar(k.cy as f32))
}

/// Mean over a `window`² box centred on each pixel; the border averages what is inside.
fn box_filter(image: Tensor<4>, window: usize) -> Tensor<4> {
    let options = AvgPoolOptions::new([window, window])
        .with_stride([1, 1])
        .with_padding([window / 2, window / 2])
        .with_count_include_pad(false);
    avg_pool2d(image, options)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// eq. 5 by hand, in f64.
    fn softmax_reference(logits: &[f64], depths: &[f64]) -> (f64, f64) {
        let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
        let sum: f64 = e.iter().sum();
        let depth = e.iter().zip(depths).map(|(e, d)| e * d).sum::<f64>() / sum;
        let best = e.iter().copied().fold(0.0, f64::max) / sum;
        (depth, best)
    }

    #[test]
    fn the_chunked_softmax_gives_eq5s_depth_and_best_probability() {
        let device = Device::flex();
        // Two pixels, seven hypotheses: a sharp peak, and a flat cost (no texture).
        let depths = [400.0, 401.0, 402.0, 403.0, 404.0, 405.0, 406.0];
        let sharp = [-1.0, 0.1, 2.5, 4.0, 2.0, 0.0, -0.5];
        let flat = [0.3; 7];
        for chunk in [1, 3, 7] {
            let mut softmax = SoftmaxDepth::new();
            let mut first = 0;
            while first < depths.len() {
                let size = chunk.min(depths.len() - first);
                let rows = first..first + size;
                let logits: Vec<f32> = rows
                    .clone()
                    .flat_map(|k| [sharp[k] as f32, flat[k] as f32])
                    .collect();
                let ds: Vec<f32> = rows.flat_map(|k| [depths[k] as f32; 2]).collect();
                softmax.add(
                    Tensor::from_data(TensorData::new(logits, [size, 2]), &device),
                    Tensor::from_data(TensorData::new(ds, [size, 2]), &device),
                );
                first += size;
            }
            let (depth, confidence) = softmax.finish().unwrap();
            let depth = depth.into_data().try_to_vec::<f32>().unwrap();
            let confidence = confidence.into_data().try_to_vec::<f32>().unwrap();
            let (sharp_depth, sharp_best) = softmax_reference(&sharp, &depths);
            assert!(
                (depth[0] as f64 - sharp_depth).abs() < 1e-3,
                "chunk {chunk}: {depth:?}"
            );
            assert!(
                (confidence[0] as f64 - sharp_best).abs() < 1e-5,
                "{confidence:?}"
            );
            // A flat cost: the middle of the range, confidence 1/7.
            assert!((depth[1] - 403.0).abs() < 1e-3, "{depth:?}");
            assert!((confidence[1] - 1.0 / 7.0).abs() < 1e-5, "{confidence:?}");
            assert!(confidence[0] > 0.5 && confidence[0] > confidence[1]);
        }
    }

    #[test]
    fn the_device_projection_matches_the_camera_model_with_distortion() {
        let device = Device::flex();
        let mut camera = calibration::camera::CameraModel::pinhole(160, 128, 0.6);
        camera.distortion = calibration::camera::Distortion {
            k1: -0.21,
            k2: 0.12,
            p1: 0.003,
            p2: -0.002,
            k3: -0.03,
        };
        camera.intrinsics.skew = 0.4;
        let points = [
            (12.0, -30.0, 400.0),
            (-45.0, 20.0, 380.0),
            (0.0, 0.0, 420.0),
        ];
        let xs: Vec<f32> = points.iter().map(|p| (p.0 / p.2) as f32).collect();
        let ys: Vec<f32> = points.iter().map(|p| (p.1 / p.2) as f32).collect();
        let (u, v) = project(
            &camera,
            Tensor::from_data(TensorData::new(xs, [1, 3]), &device),
            Tensor::from_data(TensorData::new(ys, [1, 3]), &device),
        );
        let u = u.into_data().try_to_vec::<f32>().unwrap();
        let v = v.into_data().try_to_vec::<f32>().unwrap();
        for (i, p) in points.iter().enumerate() {
            let expected = camera
                .project(&nalgebra::Point3::new(p.0, p.1, p.2))
                .unwrap();
            assert!(
                (u[i] as f64 - expected.x).abs() < 1e-3,
                "{} vs {}",
                u[i],
                expected.x
            );
            assert!(
                (v[i] as f64 - expected.y).abs() < 1e-3,
                "{} vs {}",
                v[i],
                expected.y
            );
        }
    }
}
