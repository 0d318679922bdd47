//! Benchmark (not a test): the field's softplus(β = 100), forward and backward, over one
//! hidden layer's activations at the fast configuration's shape (64 wide, 2¹⁸ rows: about
//! 65 000 samples × 4 finite-difference taps), by the fused kernel of
//! `recon::softplus_kernel` (a host loop on flex, CubeCL on wgpu) against the tensor-op
//! reference it replaces.
//!
//! Run: `cargo bench -p reconstruction --bench softplus` (or, without a release build,
//! `cargo test --workspace --bench softplus`). Flex always; wgpu where a Vulkan driver exists.
//! Prints the mean forward+backward time of each; asserts nothing.

use burn::tensor::{Device, Distribution, Tensor};
use reconstruction::priors::cnn::{ComputeDevice, vulkan_driver_present};
use reconstruction::recon::field::softplus_reference;
use reconstruction::recon::softplus_kernel;

mod common;
use common::mean_forward_backward_seconds;

const ROWS: usize = 1 << 18;
const WIDTH: usize = 64;
const BETA: f32 = 100.0;
const REPEATS: usize = 5;

/// Mean seconds of one forward and backward pass, after one warm-up.
fn time(device: &Device, fused: bool) -> f64 {
    let autodiff = device.clone().autodiff();
    // Pre-activations of the scale a hidden layer gives: βx spans both branches.
    let x: Tensor<2> =
        Tensor::random([ROWS, WIDTH], Distribution::Normal(0.0, 0.1), &autodiff).require_grad();
    mean_forward_backward_seconds(REPEATS, &x, || match fused {
        true => softplus_kernel::softplus(x.clone(), BETA),
        false => softplus_reference(x.clone(), BETA),
    })
}

fn main() {
    let mut devices = vec![("flex", ComputeDevice::Cpu.device())];
    if vulkan_driver_present() {
        devices.push(("wgpu", ComputeDevice::Wgpu.device()));
    }
    println!("softplus(β = {BETA}) of [{ROWS}, {WIDTH}], forward + backward, mean of {REPEATS}:");
    for (name, device) in devices {
        let reference = time(&device, false);
        let fused = time(&device, true);
        println!(
            "  {name}: tensor ops {:.1} ms, fused kernel {:.1} ms ({:.1}×)",
            reference * 1e3,
            fused * 1e3,
            reference / fused
        );
    }
}
