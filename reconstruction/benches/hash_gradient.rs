//! Benchmark (not a test): the hash table's gradient through `select` (burn's `select_assign`
//! backward: one GPU thread per feature column, looping over every index) against `gather`
//! (a scatter-add backward: one thread per value, atomic adds where the device has them), at
//! the fast configuration's shape: 14 levels × 2¹⁶ rows × 2 features, 2²⁰ corner lookups
//! (about 9 400 points × 14 levels × 8 corners).
//!
//! Run: `cargo bench --bench hash_gradient` (or, without a release build,
//! `cargo test --bench hash_gradient`). Flex always; wgpu where a Vulkan driver exists.
//! Prints the mean forward+backward time of each; asserts nothing.

use burn::tensor::{Device, Tensor};
use reconstruction::priors::cnn::{ComputeDevice, vulkan_driver_present};
use reconstruction::recon::field::gather_rows;
use reconstruction::recon::transfer;
use std::time::Instant;

const ROWS: usize = 14 << 16;
const FEATURES: usize = 2;
const LOOKUPS: usize = 1 << 20;
const REPEATS: usize = 5;

fn time_backward(device: &Device, use_gather: bool) -> f64 {
    let autodiff = device.clone().autodiff();
    // A fixed, scattered index pattern (a multiplicative hash of the position).
    let indices: Vec<i32> = (0..LOOKUPS)
        .map(|i| ((i as u64 * 2_654_435_761) % ROWS as u64) as i32)
        .collect();
    let table: Tensor<2> = Tensor::zeros([ROWS, FEATURES], &autodiff).require_grad();
    let index = transfer::upload_ints(indices, [LOOKUPS], &autodiff);
    let mut total = 0.0;
    for repeat in 0..=REPEATS {
        let started = Instant::now();
        let picked = match use_gather {
            true => gather_rows(table.clone(), index.clone()),
            false => table.clone().select(0, index.clone()),
        };
        let gradients = picked.sum().backward();
        let gradient = table.grad(&gradients).expect("the table has a gradient");
        // One readback waits for the queued work.
        let _ = transfer::read_scalar(gradient.sum());
        if repeat > 0 {
            total += started.elapsed().as_secs_f64();
        }
    }
    total / REPEATS as f64
}

fn main() {
    let mut devices = vec![("flex", ComputeDevice::Cpu.device())];
    if vulkan_driver_present() {
        devices.push(("wgpu", ComputeDevice::Wgpu.device()));
    } else {
        println!("no Vulkan driver: wgpu skipped");
    }
    println!("{LOOKUPS} lookups into {ROWS} × {FEATURES}, forward + backward, mean of {REPEATS}");
    for (name, device) in devices {
        let select = time_backward(&device, false);
        let gather = time_backward(&device, true);
        println!(
            "{name}: select {:.1} ms, gather {:.1} ms ({:.2}×)",
            select * 1e3,
            gather * 1e3,
            select / gather
        );
    }
}
