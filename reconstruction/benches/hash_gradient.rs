//! Benchmark (not a test): the hash table's gradient through `select` (burn's `select_assign`
//! backward: one GPU thread per feature column, looping over every index) against `gather`
//! (a scatter-add backward: one thread per value, atomic adds where the device has them), at
//! the fast configuration's shape: 14 levels × 2¹⁶ rows × 2 features, 2²⁰ corner lookups
//! (about 9 400 points × 14 levels × 8 corners).
//!
//! Then the whole encoding (corner lookup, row reads, weighted sum per level), forward and
//! backward, for 2¹⁶ points at the fast configuration's grid: the tensor ops (the reference,
//! and the fall-back) against the kernels of `recon::hash_kernel` (CubeCL on wgpu, host loops on
//! flex), with the bytes the tensor-op path materialises per point.
//!
//! Run: `cargo bench -p reconstruction --bench hash_gradient` (or, without a release build,
//! `cargo test -p reconstruction --bench hash_gradient`). Flex always; wgpu where a Vulkan driver exists.
//! Prints the mean forward+backward time of each; asserts nothing.

use burn::tensor::{Device, Tensor};
use reconstruction::priors::cnn::{ComputeDevice, vulkan_driver_present};
use reconstruction::recon::field::{Architecture, HashGridSpec, gather_rows, tensor_op_encoding};
use reconstruction::recon::hash_kernel;
use reconstruction::recon::transfer;

mod common;
use common::mean_forward_backward_seconds;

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
    mean_forward_backward_seconds(REPEATS, &table, || match use_gather {
        true => gather_rows(table.clone(), index.clone()),
        false => table.clone().select(0, index.clone()),
    })
}

const ENCODED_POINTS: usize = 1 << 16;

/// Mean forward+backward time of the encoding of [`ENCODED_POINTS`] points: by the kernels
/// (`use_kernels`) or by the tensor ops (rows by gather on wgpu, select on flex).
fn time_encoding(device: &Device, spec: &HashGridSpec, use_kernels: bool, by_gather: bool) -> f64 {
    let autodiff = device.clone().autodiff();
    let rows = spec.levels * spec.table_size();
    let positions: Vec<f32> = (0..ENCODED_POINTS * 3)
        .map(|i| (((i as u64 * 2_654_435_761) % 20_000) as f32 / 10_000.0) - 1.0)
        .collect();
    let points = transfer::upload(positions, [ENCODED_POINTS, 3], &autodiff);
    let table: Tensor<2> = Tensor::zeros([rows, spec.features], &autodiff).require_grad();
    let levels = hash_kernel::level_table(spec, &autodiff);
    mean_forward_backward_seconds(REPEATS, &table, || match use_kernels {
        true => hash_kernel::encode(
            points.clone(),
            table.clone(),
            levels.clone(),
            spec,
            spec.levels,
        ),
        false => tensor_op_encoding(
            points.clone(),
            table.clone(),
            spec,
            spec.levels,
            by_gather,
            &autodiff,
        ),
    })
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

    let spec = Architecture::fast(16, 512)
        .hash_grid()
        .expect("the fast configuration has a hash grid");
    // Per point and level, the tensor-op path stores 8 corner indices and 8 weights (4 B
    // each) and 8 gathered rows of `features` floats, forward, and as much again backward.
    let bytes_per_point = spec.levels * 8 * (4 + 4 + 4 * spec.features);
    println!(
        "encoding of {ENCODED_POINTS} points, {} levels × 2^{} rows × {} features, forward + \
         backward, mean of {REPEATS}; the tensor ops materialise {bytes_per_point} B per point \
         forward ({:.0} MB here)",
        spec.levels,
        spec.log2_table,
        spec.features,
        (bytes_per_point * ENCODED_POINTS) as f64 / 1e6
    );
    let flex = ComputeDevice::Cpu.device();
    let tensor_ops = time_encoding(&flex, &spec, false, false);
    let kernels = time_encoding(&flex, &spec, true, false);
    println!(
        "flex: tensor ops {:.1} ms, host-loop kernels {:.1} ms ({:.1}×)",
        tensor_ops * 1e3,
        kernels * 1e3,
        tensor_ops / kernels
    );
    if vulkan_driver_present() {
        let wgpu = ComputeDevice::Wgpu.device();
        let tensor_ops = time_encoding(&wgpu, &spec, false, true);
        match hash_kernel::kernels_available(&wgpu) {
            true => {
                let kernels = time_encoding(&wgpu, &spec, true, true);
                println!(
                    "wgpu: tensor ops {:.1} ms, kernels {:.1} ms ({:.2}×)",
                    tensor_ops * 1e3,
                    kernels * 1e3,
                    tensor_ops / kernels
                );
            }
            false => println!(
                "wgpu: tensor ops {:.1} ms; no float atomics, no kernels",
                tensor_ops * 1e3
            ),
        }
    }
}
