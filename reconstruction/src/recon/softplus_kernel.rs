//! The field's softplus as one fused kernel, forward and backward, plugged into burn through
//! its backend-extension glue (`#[backend_extension]`) like the hash encoding's kernels.
//!
//! Why: the SDF network applies softplus(β = 100) after each of its hidden layers to every
//! tap of every sample. In tensor ops ([`super::field`]'s reference) that is eight passes over
//! the activations (scale, compare, clamp, exp, add, log, divide, select), each allocating its
//! result, and autodiff records and replays a backward step for each. A profile of the fast
//! configuration's CPU iteration put 18.9 % of the samples under it, most in its `exp` and
//! `log` passes, each a trip through memory with an allocation of its own. Here one pass computes
//! softplus_β(x) = ln(1 + e^(βx))/β (x itself where βx > 20), and the backward pass one more
//! for the output gradient times σ(βx), from the saved input.
//!
//! It runs on burn's cubecl backend (wgpu, and CUDA where built) as a CubeCL kernel and on
//! flex, the CPU backend, as a parallel host loop ([`fused_available`]); elsewhere, or with
//! [`FUSED_SOFTPLUS_VAR`] set to `0`, the tensor-op reference runs. The tests compare the two,
//! forward and gradient, on flex and on lavapipe, and check the gradient against finite
//! differences.

use crate::recon::transfer::flex_floats;
use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::{Flex, FlexTensor};
use burn::backend::tensor::FloatTensor;
use burn::backend::{AutodiffBackend, Dispatch, DispatchDevice, TensorMetadata, backend_extension};
use burn::tensor::{Device, Tensor, TensorData};
use burn_cubecl::CubeBackend;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;
use cubecl::ir::ElemType;
use cubecl::{CubeDim, calculate_cube_count_elemwise};
use rayon::prelude::*;

/// The environment variable that turns the fused softplus off (`MVPS_FUSED_SOFTPLUS=0`): the
/// tensor-op softplus then runs everywhere, for comparison or as a fall-back.
pub const FUSED_SOFTPLUS_VAR: &str = "MVPS_FUSED_SOFTPLUS";

/// Above this βx softplus_β(x) is x itself: the two agree to f32 there, and e^(βx) would
/// overflow soon after. The tensor-op reference uses the same threshold.
pub const LINEAR_ABOVE: f32 = 20.0;

/// burn's extension of its backends with the fused softplus. Routed for `Cube`, `Flex` and
/// their `Autodiff` wrapper; calling it on another backend panics, so callers go through
/// [`softplus`], which checks [`fused_available`] first.
#[backend_extension(Autodiff, Cube, Flex)]
pub trait SoftplusOps: burn::backend::Backend {
    /// softplus_β of every element of `x` (any shape).
    fn fused_softplus(x: FloatTensor<Self>, beta: f32) -> FloatTensor<Self>;

    /// The gradient with respect to `x` of [`Self::fused_softplus`] for the output gradient
    /// `output_grad` (the shape of `x`): `output_grad · σ(βx)`, and `output_grad` itself where
    /// βx > [`LINEAR_ABOVE`].
    fn fused_softplus_grad(
        x: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        beta: f32,
    ) -> FloatTensor<Self>;
}

/// Whether the fused softplus runs on `device`: flex or a cubecl device, unless
/// [`FUSED_SOFTPLUS_VAR`] was `0` when the process first asked.
pub fn fused_available(device: &Device) -> bool {
    // Asked at every hidden layer of every forward pass: the environment is read once.
    static TURNED_OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let turned_off = *TURNED_OFF
        .get_or_init(|| std::env::var(FUSED_SOFTPLUS_VAR).is_ok_and(|value| value.trim() == "0"));
    if turned_off {
        return false;
    }
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Cube(_) | DispatchDevice::Flex(_)
    )
}

/// softplus_β(x) through the fused kernel, the gradient flowing into `x` where it is tracked.
/// Only where [`fused_available`] says so.
pub fn softplus<const D: usize>(x: Tensor<D>, beta: f32) -> Tensor<D> {
    Tensor::from_dispatch(Dispatch::fused_softplus(x.into_dispatch(), beta))
}

/// One element's softplus_β, the arithmetic of the tensor-op reference op for op.
fn softplus_of(x: f32, beta: f32) -> f32 {
    let scaled = x * beta;
    match scaled > LINEAR_ABOVE {
        true => x,
        false => (scaled.exp() + 1.0).ln() / beta,
    }
}

/// One element's gradient: the output gradient times σ(βx), or itself where softplus is x.
fn softplus_grad_of(x: f32, output_grad: f32, beta: f32) -> f32 {
    let scaled = x * beta;
    match scaled > LINEAR_ABOVE {
        true => output_grad,
        false => output_grad / (1.0 + (-scaled).exp()),
    }
}

/// The kernels themselves, apart from burn's names (`Tensor` means cubecl's here).
mod kernels {
    use super::LINEAR_ABOVE;
    use cubecl::prelude::*;

    /// One unit per element: [`super::softplus_of`].
    #[cube(launch)]
    pub fn softplus_kernel<F: Float>(
        x: &Tensor<F>,
        output: &mut Tensor<F>,
        beta: f32,
        #[define(F)] _dtype: ElemType,
    ) {
        if ABSOLUTE_POS >= x.len() {
            terminate!();
        }
        let value = x[ABSOLUTE_POS];
        let beta = F::cast_from(beta);
        let scaled = value * beta;
        // Clamped before the exponential so that the branch not taken cannot overflow.
        let bounded = F::min(scaled, F::new(LINEAR_ABOVE));
        let smooth = F::ln(F::exp(bounded) + F::new(1.0_f32)) / beta;
        output[ABSOLUTE_POS] = select(scaled > F::new(LINEAR_ABOVE), value, smooth);
    }

    /// One unit per element: [`super::softplus_grad_of`].
    #[cube(launch)]
    pub fn softplus_grad_kernel<F: Float>(
        x: &Tensor<F>,
        output_grad: &Tensor<F>,
        input_grad: &mut Tensor<F>,
        beta: f32,
        #[define(F)] _dtype: ElemType,
    ) {
        if ABSOLUTE_POS >= x.len() {
            terminate!();
        }
        let scaled = x[ABSOLUTE_POS] * F::cast_from(beta);
        let grad = output_grad[ABSOLUTE_POS];
        // σ(s) = 1 / (1 + e^(−s)): where s is very negative e^(−s) is +∞ and σ its limit 0.
        let sigmoid = F::new(1.0_f32) / (F::new(1.0_f32) + F::exp(-scaled));
        input_grad[ABSOLUTE_POS] = select(scaled > F::new(LINEAR_ABOVE), grad, grad * sigmoid);
    }
}

/// A contiguous output like `like` and the launch shape of one unit per element.
fn elementwise_launch(like: &CubeTensor) -> (CubeTensor, cubecl::CubeCount, CubeDim, ElemType) {
    let units = like.meta.num_elements();
    let cube_dim = CubeDim::new(&like.client, units);
    let cube_count = calculate_cube_count_elemwise(&like.client, units, cube_dim);
    let output = empty_device_contiguous_dtype(
        like.client.clone(),
        like.device.clone(),
        like.shape(),
        like.dtype,
    );
    let dtype = burn::backend::cubecl::dtype_to_storage_type(like.dtype);
    (output, cube_count, cube_dim, dtype)
}

impl SoftplusOps for CubeBackend {
    fn fused_softplus(x: FloatTensor<Self>, beta: f32) -> FloatTensor<Self> {
        let x = into_contiguous(x);
        let (output, cube_count, cube_dim, dtype) = elementwise_launch(&x);
        kernels::softplus_kernel::launch(
            &x.client.clone(),
            cube_count,
            cube_dim,
            x.into_tensor_arg(),
            output.clone().into_tensor_arg(),
            beta,
            dtype,
        );
        output
    }

    fn fused_softplus_grad(
        x: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        beta: f32,
    ) -> FloatTensor<Self> {
        let x = into_contiguous(x);
        let output_grad = into_contiguous(output_grad);
        let (input_grad, cube_count, cube_dim, dtype) = elementwise_launch(&x);
        kernels::softplus_grad_kernel::launch(
            &x.client.clone(),
            cube_count,
            cube_dim,
            x.into_tensor_arg(),
            output_grad.into_tensor_arg(),
            input_grad.clone().into_tensor_arg(),
            beta,
            dtype,
        );
        input_grad
    }
}

/// Elements per parallel task on flex: large enough that the split costs nothing.
const FLEX_CHUNK: usize = 1 << 14;

impl SoftplusOps for Flex {
    fn fused_softplus(x: FloatTensor<Self>, beta: f32) -> FloatTensor<Self> {
        let values: Vec<f32> = flex_floats(&x)
            .par_iter()
            .with_min_len(FLEX_CHUNK)
            .map(|&v| softplus_of(v, beta))
            .collect();
        FlexTensor::from_data(TensorData::new(values, x.shape()))
    }

    fn fused_softplus_grad(
        x: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        beta: f32,
    ) -> FloatTensor<Self> {
        let grad: Vec<f32> = flex_floats(&x)
            .par_iter()
            .zip(flex_floats(&output_grad).par_iter())
            .with_min_len(FLEX_CHUNK)
            .map(|(&x, &g)| softplus_grad_of(x, g, beta))
            .collect();
        FlexTensor::from_data(TensorData::new(grad, x.shape()))
    }
}

/// The backward pass of the fused softplus, from the saved input.
#[derive(Debug)]
struct SoftplusBackward;

impl<B: SoftplusOps> Backward<B, 1> for SoftplusBackward {
    /// The input and β.
    type State = (FloatTensor<B>, f32);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [x_node] = ops.parents;
        let output_grad = grads.consume::<B>(&ops.node);
        let (x, beta) = ops.state;
        if let Some(node) = x_node {
            grads.register::<B>(node.id, B::fused_softplus_grad(x, output_grad, beta));
        }
    }
}

impl<B: SoftplusOps, C: CheckpointStrategy> SoftplusOps for Autodiff<B, C> {
    fn fused_softplus(x: FloatTensor<Self>, beta: f32) -> FloatTensor<Self> {
        let (x, x_node) = x.into_parts();
        match SoftplusBackward
            .prepare::<C>([x_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let output = B::fused_softplus(x.clone(), beta);
                prep.finish((x, beta), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_softplus(x, beta)),
        }
    }

    fn fused_softplus_grad(
        x: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        beta: f32,
    ) -> FloatTensor<Self> {
        // Not differentiated itself (no double backward): a constant of the graph.
        Autodiff::<B, C>::from_inner(B::fused_softplus_grad(
            x.into_primitive(),
            output_grad.into_primitive(),
            beta,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recon::field::softplus_reference;
    use crate::recon::transfer;

    /// Inputs across both branches and the threshold: βx from −30 to 30 for β 1 and 100, laid
    /// out `[rows, 2]` and handed over transposed, so the kernel also meets a strided tensor.
    fn inputs(beta: f32) -> Vec<f32> {
        (-600..=600).map(|i| i as f32 * 0.05 / beta).collect()
    }

    /// The fused softplus and the reference, values and the gradient of `Σ wᵢ softplus(xᵢ)`.
    fn run(device: &Device, beta: f32, fused: bool) -> (Vec<f32>, Vec<f32>) {
        let device = device.clone().autodiff();
        let values = inputs(beta);
        let rows = values.len() / 2;
        let x = transfer::upload(values[..rows * 2].to_vec(), [rows, 2], &device).require_grad();
        let transposed = x.clone().transpose();
        let y = match fused {
            true => softplus(transposed, beta),
            false => softplus_reference(transposed, beta),
        };
        let weights: Vec<f32> = (0..rows * 2).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let weights = transfer::upload(weights, [2, rows], &device);
        let out = transfer::read_values(y.clone()).unwrap();
        let gradients = (y * weights).sum().backward();
        let grad = transfer::read_values(x.grad(&gradients).expect("x is tracked")).unwrap();
        (out, grad)
    }

    fn check_against_the_reference(device: &Device) {
        for beta in [1.0f32, 100.0] {
            let (fused, fused_grad) = run(device, beta, true);
            let (reference, reference_grad) = run(device, beta, false);
            for (k, (a, b)) in fused.iter().zip(&reference).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                    "β {beta}, element {k}: fused {a} against the reference's {b}"
                );
            }
            let scale = reference_grad.iter().fold(0f32, |m, g| m.max(g.abs()));
            assert!(scale > 1.0, "degenerate reference gradient {scale}");
            for (k, (a, b)) in fused_grad.iter().zip(&reference_grad).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-4 * scale,
                    "β {beta}, element {k}: fused gradient {a} against the reference's {b}"
                );
            }
        }
    }

    #[test]
    fn the_fused_softplus_runs_on_flex_and_wgpu() {
        // The field trains on the autodiff twin of its device: the kernel must be taken there.
        assert!(fused_available(&Device::flex()));
        assert!(fused_available(&Device::flex().autodiff()));
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("fused softplus on wgpu") {
            assert!(fused_available(&device));
            assert!(fused_available(&device.autodiff()));
        }
    }

    #[test]
    fn the_fused_softplus_agrees_with_the_tensor_ops_forward_and_backward_on_flex() {
        check_against_the_reference(&Device::flex());
    }

    #[test]
    fn the_fused_softplus_agrees_with_the_tensor_ops_forward_and_backward_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("fused softplus on wgpu") {
            check_against_the_reference(&device);
        }
    }

    /// The fused gradient against central differences of the fused forward, in f64 steps
    /// small against the curvature (β = 100 bends over 1/β).
    fn check_finite_differences(device: &Device) {
        for beta in [1.0f32, 100.0] {
            let (_, grad) = run(device, beta, true);
            let values = inputs(beta);
            let rows = values.len() / 2;
            let step = 1e-2 / beta;
            let forward = |shift: f32| {
                let shifted: Vec<f32> = values[..rows * 2].iter().map(|v| v + shift).collect();
                let x = transfer::upload(shifted, [rows, 2], device).transpose();
                transfer::read_values(softplus(x, beta)).unwrap()
            };
            let (plus, minus) = (forward(step), forward(-step));
            // Element (r, c) of x is element (c, r) of the transposed output; its weight is
            // that of the output's row-major position c · rows + r.
            for (r, c) in (0..rows).step_by(37).flat_map(|r| [(r, 0), (r, 1)]) {
                let at = c * rows + r;
                let weight = 0.5 + (at % 7) as f32 * 0.25;
                let numeric = weight * (plus[at] - minus[at]) / (2.0 * step);
                let analytic = grad[r * 2 + c];
                assert!(
                    (numeric - analytic).abs() <= 2e-3 * weight,
                    "β {beta}, x {}: gradient {analytic} against the difference {numeric}",
                    values[r * 2 + c]
                );
            }
        }
    }

    #[test]
    fn the_fused_softplus_gradient_passes_a_finite_difference_check_on_flex() {
        check_finite_differences(&Device::flex());
    }

    #[test]
    fn the_fused_softplus_gradient_passes_a_finite_difference_check_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("fused softplus on wgpu") {
            check_finite_differences(&device);
        }
    }
}
