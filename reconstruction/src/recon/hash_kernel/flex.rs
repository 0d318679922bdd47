//! The hash encoding's two kernels on flex, burn's CPU backend: the same arithmetic as the
//! CubeCL kernels, written as host loops over flex's own memory.
//!
//! Why: on flex the tensor-op encoding runs some 600 separate passes a step over
//! `points × levels × 8` corner indices and weights, and its gradient goes through a generic
//! scatter; a step of the reduced scan's fast configuration spent most of its time there. Here
//! one loop per point computes its corners in registers, as a GPU unit does.
//!
//! - Forward: parallel over points, each writing its own output row.
//! - Table gradient: parallel over levels. Each level owns a disjoint block of the stacked
//!   table's rows (`level << log2_table` on), so the levels' adds never meet and no atomics
//!   are needed; within a level the points are added in order, so the result is the same on
//!   any number of threads.

use super::{HashGridOps, PRIME_Y, PRIME_Z};
use crate::recon::transfer::flex_floats;
use burn::backend::flex::{Flex, FlexTensor};
use burn::backend::tensor::{FloatTensor, IntTensor};
use burn::tensor::TensorData;
use rayon::prelude::*;

/// A level of the grid as the kernels read it from the level table.
#[derive(Debug, Clone, Copy)]
struct Level {
    /// Cells along the cube.
    resolution: u32,
    /// Whether the level's `(resolution + 1)³` corners are indexed densely instead of hashed.
    dense: bool,
}

/// The eight corners of a point's cell at one level: their rows in the stacked table and
/// their trilinear weights, corner `k` having bit 0 for x, bit 1 for y, bit 2 for z.
///
/// The CubeCL kernels' `level_corners` and `corner_row_and_weight`, op for op: clamp to the
/// cube, map to [0, 1], scale, keep 1e-4 inside the last cell, floor; the weight is x's factor
/// times y's times z's.
fn corners(point: &[f32], level: Level, level_index: u32, log2_table: u32) -> [(u32, f32); 8] {
    let res = level.resolution as f32;
    let axis = |coordinate: f32| {
        let unit = (coordinate.clamp(-1.0, 1.0) + 1.0) * 0.5;
        let scaled = (unit * res).min(res - 1e-4);
        let cell = scaled.floor().max(0.0);
        (cell as u32, scaled - cell)
    };
    let (cx, fx) = axis(point[0]);
    let (cy, fy) = axis(point[1]);
    let (cz, fz) = axis(point[2]);
    let side = level.resolution + 1;
    let first_row = level_index << log2_table;
    let mask = (1u32 << log2_table) - 1;
    std::array::from_fn(|corner| {
        let (ox, oy, oz) = (corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
        let (x, y, z) = (cx + ox as u32, cy + oy as u32, cz + oz as u32);
        let row = match level.dense {
            true => x + y * side + z * side * side,
            false => (x ^ y.wrapping_mul(PRIME_Y) ^ z.wrapping_mul(PRIME_Z)) & mask,
        };
        let factor = |offset: usize, frac: f32| if offset == 1 { frac } else { 1.0 - frac };
        (
            first_row + row,
            factor(ox, fx) * factor(oy, fy) * factor(oz, fz),
        )
    })
}

/// The level table `[levels, 2]` (see [`super::level_table`]).
fn levels_of(levels: &FlexTensor) -> Vec<Level> {
    let values = levels
        .clone()
        .into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .expect("an integer tensor converts to i64");
    values
        .chunks_exact(2)
        .map(|level| Level {
            resolution: level[0] as u32,
            dense: level[1] == 1,
        })
        .collect()
}

fn tensor(values: Vec<f32>, shape: [usize; 2]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

impl HashGridOps for Flex {
    fn hash_grid_encode(
        points: FloatTensor<Self>,
        table: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
    ) -> FloatTensor<Self> {
        let levels = levels_of(&levels);
        let (points, table_values) = (flex_floats(&points), flex_floats(&table));
        let channels = table.layout().shape()[1];
        let width = levels.len() * channels;
        let point_count = points.len() / 3;
        let mut output = vec![0.0f32; point_count * width];
        let active = (active_levels as usize).min(levels.len());
        output
            .par_chunks_mut(width.max(1))
            .zip(points.par_chunks_exact(3))
            .for_each(|(row, point)| {
                for (index, &level) in levels.iter().enumerate().take(active) {
                    let features = &mut row[index * channels..(index + 1) * channels];
                    for (table_row, weight) in corners(point, level, index as u32, log2_table) {
                        let base = table_row as usize * channels;
                        for (feature, value) in features
                            .iter_mut()
                            .zip(&table_values[base..base + channels])
                        {
                            *feature += weight * value;
                        }
                    }
                }
            });
        tensor(output, [point_count, width])
    }

    fn hash_grid_table_grad(
        points: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        levels: IntTensor<Self>,
        log2_table: u32,
        active_levels: u32,
        table_rows: usize,
    ) -> FloatTensor<Self> {
        let levels = levels_of(&levels);
        let (points, output_grad) = (flex_floats(&points), flex_floats(&output_grad));
        let point_count = points.len() / 3;
        let width = output_grad.len() / point_count.max(1);
        let channels = width / levels.len().max(1);
        let rows_per_level = 1usize << log2_table;
        let mut table_grad = vec![0.0f32; table_rows * channels];
        let active = (active_levels as usize).min(levels.len());
        table_grad
            .par_chunks_mut((rows_per_level * channels).max(1))
            .zip(&levels)
            .enumerate()
            .take(active)
            .for_each(|(index, (block, &level))| {
                let first_row = index * rows_per_level;
                for (point, grad) in points
                    .chunks_exact(3)
                    .zip(output_grad.chunks_exact(width.max(1)))
                {
                    let grad = &grad[index * channels..(index + 1) * channels];
                    for (table_row, weight) in corners(point, level, index as u32, log2_table) {
                        let base = (table_row as usize - first_row) * channels;
                        for (slot, g) in block[base..base + channels].iter_mut().zip(grad) {
                            *slot += weight * g;
                        }
                    }
                }
            });
        tensor(table_grad, [table_rows, channels])
    }
}
