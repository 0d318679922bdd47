//! The multi-resolution hash encoding as two CubeCL kernels: the forward lookup and the
//! table gradient by atomic adds, plugged into burn through its backend-extension glue
//! (`#[backend_extension]`) with a hand-written backward pass on `Autodiff`.
//!
//! Why kernels: the tensor-op encoding ([`super::field`]'s `hash_lookup`) materialises every
//! corner's index and weight (`points × levels × 8` of each, 134 M at a graphics card's batch)
//! and its gradient goes through `select`'s or `gather`'s backward, which write those 134 M
//! rows back through a generic scatter. Here one unit per (point, level) computes its eight
//! corners in registers, reads the table rows, and writes the level's features: nothing per
//! corner is stored. Its backward recomputes the corners and adds each weighted output
//! gradient into the table atomically.
//!
//! The kernels run on burn's cubecl backend (wgpu, and CUDA where built) where the device adds
//! 32-bit floats atomically, and on flex, the CPU backend, as host loops with the same
//! arithmetic (`flex`) ([`kernels_available`]). Elsewhere (a driver without float atomics)
//! the tensor-op encoding runs; it is also the reference the tests compare the kernels
//! against, forward and gradient, on flex and on lavapipe in CI.
//!
//! The encoding is differentiated with respect to the table only: the positions are constants
//! of the graph (the field's spatial gradient is taken by finite differences, so nothing needs
//! d(encoding)/d(position)).

use super::field::HashGridSpec;
use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::{FloatTensor, IntTensor};
use burn::backend::{AutodiffBackend, Dispatch, DispatchDevice, backend_extension};
use burn::tensor::{Device, Int, Tensor};
use burn_cubecl::CubeBackend;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::{empty_device_contiguous_dtype, zeros_client};
use burn_cubecl::tensor::CubeTensor;
use cubecl::features::AtomicUsage;
use cubecl::ir::{ElemType, FloatKind, Type};
use cubecl::{CubeCount, CubeDim, calculate_cube_count_elemwise};

/// The environment variable that turns the kernels off (`MVPS_HASH_KERNELS=0`): the
/// tensor-op encoding then runs everywhere, for comparison or as a fall-back.
pub const HASH_KERNELS_VAR: &str = "MVPS_HASH_KERNELS";

/// Instant-NGP's spatial hash primes for y and z (x's is 1), as `u32`: the hash keeps only
/// the low `log2_table ≤ 30` bits of each product, which a 32-bit wrapping product keeps.
const PRIME_Y: u32 = 2_654_435_761;
const PRIME_Z: u32 = 805_459_861;

/// burn's extension of its backends with the hash encoding. Routed for `Cube` (every cubecl
/// runtime), `Flex` and their `Autodiff` wrapper; calling it on another backend panics, so
/// callers go through [`encode`], which checks [`kernels_available`] first.
#[backend_extension(Autodiff, Cube, Flex)]
pub trait HashGridOps: burn::backend::Backend {
    /// The encoding `[N, levels · F]` of `points` (`[N, 3]`, the normalised cube [−1, 1]³)
    /// from the stacked `table` (`[levels · 2^log2_table, F]`), with `levels` (`[levels, 2]`:
    /// each level's cells along the cube, and 1 where the level is indexed densely rather
    /// than hashed). Levels from `active_levels` on read zero.
    fn hash_grid_encode(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
    ) -> FloatTensor<Self>;

    /// The gradient of the table (`[table_rows, F]`) for the output gradient `output_grad`
    /// (`[N, levels · F]`) of [`Self::hash_grid_encode`] at `points`.
    fn hash_grid_table_grad(
        points: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
        table_rows: usize,
    ) -> FloatTensor<Self>;
}

/// Whether the kernels run on `device`: flex, or a cubecl device whose shaders add 32-bit
/// floats atomically, unless [`HASH_KERNELS_VAR`] is `0`.
pub fn kernels_available(device: &Device) -> bool {
    if std::env::var(HASH_KERNELS_VAR).is_ok_and(|value| value.trim() == "0") {
        return false;
    }
    match device.clone().inner().as_dispatch() {
        DispatchDevice::Cube(cube) => cube
            .client()
            .properties()
            .atomic_type_usage(Type::atomic(ElemType::Float(FloatKind::F32)))
            .contains(AtomicUsage::Add),
        DispatchDevice::Flex(_) => true,
        _ => false,
    }
}

/// The per-level table the kernels read, `[levels, 2]`: cells along the cube, and whether the
/// level is indexed densely (its `(res + 1)³` corners fit the table) — the same rule as the
/// tensor-op lookup. One upload of `8 · levels` bytes per call; the caller may cache it.
pub fn level_table(spec: &HashGridSpec, device: &Device) -> Tensor<2, Int> {
    let table = spec.table_size() as u64;
    let values: Vec<i32> = (0..spec.levels)
        .flat_map(|level| {
            let res = spec.resolution(level);
            let dense = ((res as u64) + 1).pow(3) <= table;
            [res as i32, dense as i32]
        })
        .collect();
    super::transfer::upload_ints(values, [spec.levels, 2], device)
}

/// The hash encoding `[N, levels · F]` of `points` (`[N, 3]`) through the kernels, the
/// gradient flowing into `table` where it is tracked. `levels` comes from [`level_table`].
/// Only where [`kernels_available`] says so.
pub fn encode(
    points: Tensor<2>,
    table: Tensor<2>,
    levels: Tensor<2, Int>,
    spec: &HashGridSpec,
    active_levels: usize,
) -> Tensor<2> {
    let output = Dispatch::hash_grid_encode(
        points.into_dispatch(),
        table.into_dispatch(),
        levels.into_dispatch(),
        spec.log2_table,
        active_levels.min(spec.levels) as u32,
    );
    Tensor::from_dispatch(output)
}

mod flex;

/// The kernels themselves, apart from burn's names (`Tensor` and `Int` mean cubecl's here).
mod kernels {
    use super::{PRIME_Y, PRIME_Z};
    use cubecl::prelude::*;

    /// One unit per (point, level): the level's eight corners, their trilinear weights, and the
    /// weighted sum of their table rows into the level's `F` output features.
    #[cube(launch)]
    pub fn hash_encode_kernel<F: Float, I: Int>(
        points: &Tensor<F>,
        table: &Tensor<F>,
        levels: &Tensor<I>,
        output: &mut Tensor<F>,
        log2_table: u32,
        active_levels: u32,
        #[define(F, I)] _dtypes: [ElemType; 2],
    ) {
        let level_count = levels.shape(0);
        let point_count = points.shape(0);
        if ABSOLUTE_POS >= point_count * level_count {
            terminate!();
        }
        let point = ABSOLUTE_POS / level_count;
        let level = ABSOLUTE_POS % level_count;
        let channels = table.shape(1);
        let out_stride = output.stride(1);
        let out_base = point * output.stride(0) + level * channels * out_stride;
        for c in 0..channels {
            output[out_base + c * out_stride] = F::new(0.0_f32);
        }
        if level as u32 >= active_levels {
            terminate!();
        }
        let corners = level_corners::<F, I>(points, levels, point, level, log2_table);
        for corner in 0..8u32 {
            let (row, weight) = corner_row_and_weight::<F>(&corners, corner, log2_table);
            let table_base = row as usize * table.stride(0);
            for c in 0..channels {
                let at = out_base + c * out_stride;
                output[at] += weight * table[table_base + c * table.stride(1)];
            }
        }
    }

    /// One unit per (point, level): the same corners as [`hash_encode_kernel`], each adding its
    /// weight times the level's output gradient into its table row, atomically.
    #[cube(launch)]
    pub fn hash_table_grad_kernel<F: Float, I: Int>(
        points: &Tensor<F>,
        output_grad: &Tensor<F>,
        levels: &Tensor<I>,
        table_grad: &mut Tensor<Atomic<F>>,
        log2_table: u32,
        active_levels: u32,
        #[define(F, I)] _dtypes: [ElemType; 2],
    ) {
        let level_count = levels.shape(0);
        let point_count = points.shape(0);
        if ABSOLUTE_POS >= point_count * level_count {
            terminate!();
        }
        let point = ABSOLUTE_POS / level_count;
        let level = ABSOLUTE_POS % level_count;
        if level as u32 >= active_levels {
            terminate!();
        }
        let channels = table_grad.shape(1);
        let grad_row_stride = table_grad.stride(0);
        let grad_column_stride = table_grad.stride(1);
        let grad_base = point * output_grad.stride(0) + level * channels * output_grad.stride(1);
        let corners = level_corners::<F, I>(points, levels, point, level, log2_table);
        for corner in 0..8u32 {
            let (row, weight) = corner_row_and_weight::<F>(&corners, corner, log2_table);
            let table_base = row as usize * grad_row_stride;
            for c in 0..channels {
                let grad = output_grad[grad_base + c * output_grad.stride(1)];
                table_grad[table_base + c * grad_column_stride].fetch_add(weight * grad);
            }
        }
    }

    /// A point's cell at one level: its lower corner, the fractional position inside it, the
    /// level's resolution, whether it is dense, and the level's first row in the stacked table.
    #[derive(CubeType)]
    struct LevelCell<F: Float> {
        cell_x: u32,
        cell_y: u32,
        cell_z: u32,
        frac_x: F,
        frac_y: F,
        frac_z: F,
        resolution: u32,
        dense: u32,
        first_row: u32,
    }

    /// The cell of `point` at `level`: the tensor-op lookup's arithmetic, op for op (clamp to the
    /// cube, to [0, 1], scale, keep 1e-4 inside the last cell, floor).
    #[cube]
    fn level_corners<F: Float, I: Int>(
        points: &Tensor<F>,
        levels: &Tensor<I>,
        point: usize,
        level: usize,
        log2_table: u32,
    ) -> LevelCell<F> {
        let resolution = u32::cast_from(levels[level * levels.stride(0)]);
        let dense = u32::cast_from(levels[level * levels.stride(0) + levels.stride(1)]);
        let res = F::cast_from(resolution);
        let row = point * points.stride(0);
        let (cell_x, frac_x) = axis_cell::<F>(points[row], res);
        let (cell_y, frac_y) = axis_cell::<F>(points[row + points.stride(1)], res);
        let (cell_z, frac_z) = axis_cell::<F>(points[row + 2 * points.stride(1)], res);
        LevelCell::<F> {
            cell_x,
            cell_y,
            cell_z,
            frac_x,
            frac_y,
            frac_z,
            resolution,
            dense,
            first_row: (level as u32) << log2_table,
        }
    }

    /// One axis' cell index and fractional position at a level of `res` cells.
    #[cube]
    fn axis_cell<F: Float>(coordinate: F, res: F) -> (u32, F) {
        let unit = (F::clamp(coordinate, F::new(-1.0_f32), F::new(1.0_f32)) + F::new(1.0_f32))
            * F::new(0.5_f32);
        let scaled = F::min(unit * res, res - F::new(1e-4_f32));
        let cell = F::max(F::floor(scaled), F::new(0.0_f32));
        (u32::cast_from(cell), scaled - cell)
    }

    /// Corner `corner` (bit 0 x, bit 1 y, bit 2 z) of `cell`: its row in the stacked table and
    /// its trilinear weight (x's factor times y's times z's, as the tensor-op lookup multiplies).
    #[cube]
    fn corner_row_and_weight<F: Float>(
        cell: &LevelCell<F>,
        corner: u32,
        log2_table: u32,
    ) -> (u32, F) {
        let ox = corner & 1;
        let oy = (corner >> 1) & 1;
        let oz = (corner >> 2) & 1;
        let x = cell.cell_x + ox;
        let y = cell.cell_y + oy;
        let z = cell.cell_z + oz;
        let side = cell.resolution + 1;
        let hashed = (x ^ (y * PRIME_Y) ^ (z * PRIME_Z)) & ((1u32 << log2_table) - 1);
        let dense_row = x + y * side + z * side * side;
        let row = select(cell.dense == 1, dense_row, hashed);
        let wx = select(ox == 1, cell.frac_x, F::new(1.0_f32) - cell.frac_x);
        let wy = select(oy == 1, cell.frac_y, F::new(1.0_f32) - cell.frac_y);
        let wz = select(oz == 1, cell.frac_z, F::new(1.0_f32) - cell.frac_z);
        (cell.first_row + row, wx * wy * wz)
    }
}

/// What both kernels launch with: the points and the level table made contiguous, one unit
/// per (point, level), and the float and integer element types.
struct PerPointAndLevel {
    points: CubeTensor,
    levels: CubeTensor,
    point_count: usize,
    level_count: usize,
    cube_count: CubeCount,
    cube_dim: CubeDim,
    element_types: [ElemType; 2],
}

impl PerPointAndLevel {
    fn new(points: CubeTensor, levels: CubeTensor) -> Self {
        let points = into_contiguous(points);
        let levels = into_contiguous(levels);
        let point_count = points.meta.shape()[0];
        let level_count = levels.meta.shape()[0];
        let units = point_count * level_count;
        let cube_dim = CubeDim::new(&points.client, units);
        let cube_count = calculate_cube_count_elemwise(&points.client, units, cube_dim);
        let element_types = [
            burn::backend::cubecl::dtype_to_storage_type(points.dtype),
            burn::backend::cubecl::dtype_to_storage_type(levels.dtype),
        ];
        Self {
            points,
            levels,
            point_count,
            level_count,
            cube_count,
            cube_dim,
            element_types,
        }
    }
}

impl HashGridOps for CubeBackend {
    fn hash_grid_encode(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
    ) -> FloatTensor<Self> {
        let launch = PerPointAndLevel::new(points, levels);
        let table = into_contiguous(table);
        let channels = table.meta.shape()[1];
        let output = empty_device_contiguous_dtype(
            launch.points.client.clone(),
            launch.points.device.clone(),
            [launch.point_count, launch.level_count * channels].into(),
            launch.points.dtype,
        );
        kernels::hash_encode_kernel::launch(
            &launch.points.client.clone(),
            launch.cube_count,
            launch.cube_dim,
            launch.points.into_tensor_arg(),
            table.into_tensor_arg(),
            launch.levels.into_tensor_arg(),
            output.clone().into_tensor_arg(),
            log2_table,
            active_levels,
            launch.element_types,
        );
        output
    }

    fn hash_grid_table_grad(
        points: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
        table_rows: usize,
    ) -> FloatTensor<Self> {
        let launch = PerPointAndLevel::new(points, levels);
        let output_grad = into_contiguous(output_grad);
        let channels = output_grad.meta.shape()[1] / launch.level_count.max(1);
        let table_grad = zeros_client(
            launch.points.client.clone(),
            launch.points.device.clone(),
            [table_rows, channels].into(),
            output_grad.dtype,
        );
        kernels::hash_table_grad_kernel::launch(
            &launch.points.client.clone(),
            launch.cube_count,
            launch.cube_dim,
            launch.points.into_tensor_arg(),
            output_grad.into_tensor_arg(),
            launch.levels.into_tensor_arg(),
            table_grad.clone().into_tensor_arg(),
            log2_table,
            active_levels,
            launch.element_types,
        );
        table_grad
    }
}

/// The backward pass of the encoding: the table's gradient by the atomic-add kernel.
#[derive(Debug)]
struct HashEncodeBackward;

impl<B: HashGridOps> Backward<B, 1> for HashEncodeBackward {
    /// The points, the level table, `log2_table`, the active levels and the table's rows.
    type State = (FloatTensor<B>, IntTensor<B>, u32, u32, usize);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [table_node] = ops.parents;
        let output_grad = grads.consume::<B>(&ops.node);
        let (points, levels, log2_table, active_levels, table_rows) = ops.state;
        if let Some(node) = table_node {
            let table_grad = B::hash_grid_table_grad(
                points,
                output_grad,
                levels,
                log2_table,
                active_levels,
                table_rows,
            );
            grads.register::<B>(node.id, table_grad);
        }
    }
}

impl<B: HashGridOps, C: CheckpointStrategy> HashGridOps for Autodiff<B, C> {
    fn hash_grid_encode(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
    ) -> FloatTensor<Self> {
        use burn::backend::TensorMetadata;
        let points = points.into_primitive();
        let (table, table_node) = table.into_parts();
        let table_rows = table.shape()[0];
        match HashEncodeBackward
            .prepare::<C>([table_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let output = B::hash_grid_encode(
                    points.clone(),
                    table,
                    levels.clone(),
                    log2_table,
                    active_levels,
                );
                let state = (points, levels, log2_table, active_levels, table_rows);
                prep.finish(state, output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::hash_grid_encode(
                points,
                table,
                levels,
                log2_table,
                active_levels,
            )),
        }
    }

    fn hash_grid_table_grad(
        points: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
        table_rows: usize,
    ) -> FloatTensor<Self> {
        // The gradient itself is not differentiated (no double backward): a constant of the
        // graph, computed on the inner backend.
        let table_grad = B::hash_grid_table_grad(
            points.into_primitive(),
            output_grad.into_primitive(),
            levels,
            log2_table,
            active_levels,
            table_rows,
        );
        Autodiff::<B, C>::from_inner(table_grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recon::field::tensor_op_encoding;
    use crate::recon::transfer;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Coarse levels dense, fine ones hashed into a small table (so rows collide, as at the
    /// real sizes), and the last two levels inactive.
    fn spec() -> HashGridSpec {
        HashGridSpec {
            levels: 8,
            features: 2,
            log2_table: 12,
            base_resolution: 4,
            max_resolution: 256,
            initial_levels: 6,
        }
    }

    const ACTIVE_LEVELS: usize = 6;

    /// Points over the cube and a little outside it (the clamp), and a table, both seeded.
    fn inputs(points: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let spec = spec();
        let mut rng = StdRng::seed_from_u64(seed);
        let positions = (0..points * 3)
            .map(|_| rng.random_range(-1.05f32..1.05))
            .collect();
        let table = (0..spec.levels * spec.table_size() * spec.features)
            .map(|_| rng.random_range(-1f32..1.0))
            .collect();
        (positions, table)
    }

    fn read(tensor: Tensor<2>) -> Vec<f32> {
        transfer::read_values(tensor).unwrap()
    }

    /// `Σ encoding ⊙ weights`, the scalar the gradients are taken of.
    fn weighted_sum(encoding: Tensor<2>, weights: &Tensor<2>) -> Tensor<1> {
        (encoding * weights.clone()).sum()
    }

    /// The kernels' encoding and table gradient, and the tensor-op reference's, at the same
    /// inputs on `device`.
    struct Comparison {
        kernel: Vec<f32>,
        reference: Vec<f32>,
        kernel_grad: Vec<f32>,
        reference_grad: Vec<f32>,
    }

    fn compare(device: &Device) -> Comparison {
        let spec = spec();
        let n = 4000;
        let (positions, table) = inputs(n, 7);
        let device = device.clone().autodiff();
        let rows = spec.levels * spec.table_size();
        let out_dim = spec.levels * spec.features;
        let mut rng = StdRng::seed_from_u64(11);
        let weights: Vec<f32> = (0..n * out_dim)
            .map(|_| rng.random_range(-1f32..1.0))
            .collect();
        let weights = transfer::upload(weights, [n, out_dim], &device);
        let levels = level_table(&spec, &device);
        let run = |use_kernel: bool| {
            let points = transfer::upload(positions.clone(), [n, 3], &device);
            let table =
                transfer::upload(table.clone(), [rows, spec.features], &device).require_grad();
            let encoding = match use_kernel {
                true => encode(points, table.clone(), levels.clone(), &spec, ACTIVE_LEVELS),
                false => {
                    tensor_op_encoding(points, table.clone(), &spec, ACTIVE_LEVELS, true, &device)
                }
            };
            let values = read(encoding.clone());
            let grads = weighted_sum(encoding, &weights).backward();
            let grad = table.grad(&grads).expect("the table is tracked");
            (values, transfer::read_values(grad).unwrap())
        };
        let (kernel, kernel_grad) = run(true);
        let (reference, reference_grad) = run(false);
        Comparison {
            kernel,
            reference,
            kernel_grad,
            reference_grad,
        }
    }

    fn max_abs_difference(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn the_kernels_run_on_flex_and_where_floats_add_atomically() {
        assert!(kernels_available(&Device::flex()));
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("hash kernels on wgpu") {
            // Lavapipe (CI's driver) and the graphics cards' drivers all add floats atomically;
            // without it the kernels' tests below would pass without running a kernel.
            assert!(
                kernels_available(&device),
                "wgpu's device does not add 32-bit floats atomically: the hash kernels cannot run"
            );
        }
    }

    #[test]
    fn the_kernels_agree_with_the_tensor_op_encoding_forward_and_backward_on_flex() {
        check_against_the_tensor_op_encoding(&Device::flex());
    }

    #[test]
    fn the_kernels_agree_with_the_tensor_op_encoding_forward_and_backward_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("hash kernels on wgpu") {
            check_against_the_tensor_op_encoding(&device);
        }
    }

    fn check_against_the_tensor_op_encoding(device: &Device) {
        let result = compare(device);
        let spec = spec();
        // Forward: the same corners and weights, summed in another order.
        let forward = max_abs_difference(&result.kernel, &result.reference);
        assert!(forward < 1e-5, "forward differs by {forward}");
        // The inactive levels read zero.
        let out_dim = spec.levels * spec.features;
        for row in result.kernel.chunks(out_dim) {
            assert!(
                row[ACTIVE_LEVELS * spec.features..]
                    .iter()
                    .all(|&v| v == 0.0)
            );
        }
        // Backward: relative to the gradient's scale (the atomic adds land in any order).
        let scale = result
            .reference_grad
            .iter()
            .fold(0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.1, "the reference gradient is degenerate: {scale}");
        let backward = max_abs_difference(&result.kernel_grad, &result.reference_grad);
        assert!(
            backward <= 1e-4 * scale,
            "table gradients differ by {backward} (scale {scale})"
        );
        // Rows of inactive levels get no gradient.
        let inactive_start = ACTIVE_LEVELS * spec.table_size() * spec.features;
        assert!(
            result.kernel_grad[inactive_start..]
                .iter()
                .all(|&g| g == 0.0)
        );
    }

    #[test]
    fn the_kernel_gradient_passes_a_finite_difference_check_on_flex() {
        check_finite_differences(&Device::flex());
    }

    #[test]
    fn the_kernel_gradient_passes_a_finite_difference_check_on_wgpu() {
        if let Some(device) = crate::priors::cnn::wgpu_device_for_test("hash kernels on wgpu") {
            check_finite_differences(&device);
        }
    }

    fn check_finite_differences(device: &Device) {
        let spec = spec();
        let n = 500;
        let (positions, table) = inputs(n, 3);
        let rows = spec.levels * spec.table_size();
        let out_dim = spec.levels * spec.features;
        let mut rng = StdRng::seed_from_u64(5);
        let weights: Vec<f32> = (0..n * out_dim)
            .map(|_| rng.random_range(-1f32..1.0))
            .collect();
        let autodiff = device.clone().autodiff();
        let levels = level_table(&spec, device);
        let loss = |table_values: Vec<f32>, device: &Device| -> (f32, Option<Vec<f32>>) {
            let points = transfer::upload(positions.clone(), [n, 3], device);
            let weights = transfer::upload(weights.clone(), [n, out_dim], device);
            let tracked = device.is_autodiff();
            let mut table = transfer::upload(table_values, [rows, spec.features], device);
            if tracked {
                table = table.require_grad();
            }
            let encoding = encode(points, table.clone(), levels.clone(), &spec, ACTIVE_LEVELS);
            let loss = weighted_sum(encoding, &weights);
            let value = transfer::read_values(loss.clone()).unwrap()[0];
            let grad = tracked.then(|| {
                let grads = loss.backward();
                transfer::read_values(table.grad(&grads).expect("tracked")).unwrap()
            });
            (value, grad)
        };
        let (_, grad) = loss(table.clone(), &autodiff);
        let grad = grad.expect("a gradient on the autodiff device");
        // Entries with a gradient, from dense and hashed levels both.
        let with_gradient: Vec<usize> = grad
            .iter()
            .enumerate()
            .filter(|(_, g)| g.abs() > 0.05)
            .map(|(i, _)| i)
            .collect();
        let checked: Vec<usize> = with_gradient
            .iter()
            .copied()
            .step_by((with_gradient.len() / 24).max(1))
            .collect();
        assert!(checked.len() >= 12, "too few entries with a gradient");
        assert!(
            checked
                .iter()
                .any(|&i| i < spec.table_size() * spec.features)
        );
        assert!(
            checked
                .iter()
                .any(|&i| i >= 4 * spec.table_size() * spec.features)
        );
        // The encoding is linear in the table, so a central difference of any step is the
        // derivative up to the rounding of the summed loss; a step of 0.5 keeps that small.
        let step = 0.5f32;
        for &entry in &checked {
            let mut plus = table.clone();
            plus[entry] += step;
            let mut minus = table.clone();
            minus[entry] -= step;
            let numeric = (loss(plus, device).0 - loss(minus, device).0) / (2.0 * step);
            assert!(
                (numeric - grad[entry]).abs() <= 1e-3 * grad[entry].abs().max(1.0),
                "entry {entry}: kernel gradient {} vs finite difference {numeric}",
                grad[entry]
            );
        }
    }
}
