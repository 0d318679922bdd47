//! What the reconstruction's benchmarks share: timing a tracked computation forward and
//! backward the same way in each.

use burn::tensor::Tensor;
use reconstruction::recon::transfer;
use std::time::Instant;

/// Mean seconds of `repeats` runs, after one warm-up, of `forward` and the backward pass of
/// its sum into `input`, each ended by one readback of the gradient (which waits for the
/// queued work on a GPU).
pub fn mean_forward_backward_seconds(
    repeats: usize,
    input: &Tensor<2>,
    forward: impl Fn() -> Tensor<2>,
) -> f64 {
    let mut total = 0.0;
    for repeat in 0..=repeats {
        let started = Instant::now();
        let gradients = forward().sum().backward();
        let gradient = input.grad(&gradients).expect("the input is tracked");
        let _ = transfer::read_scalar(gradient.sum());
        if repeat > 0 {
            total += started.elapsed().as_secs_f64();
        }
    }
    total / repeats.max(1) as f64
}
