//! Iso-surfaces of sampled scalar fields: the grid, batched sampling (the neural SDF evaluates a
//! batch per call on its device), a watertight extraction, and the checks and clean-up a mesh
//! gets before it is written.
//!
//! The extraction is marching *tetrahedra* on the Kuhn (Freudenthal) split of every cell into six
//! tetrahedra around its main diagonal, not a 256-case marching-cubes table. The split is the
//! same in every cell, so two cells sharing a face cut it along the same diagonal, and a
//! tetrahedron has no ambiguous configurations: the surface is a closed 2-manifold by
//! construction, with no case table to get subtly wrong (the classic table leaves cracks on
//! ambiguous faces). The price is about twice the triangles of marching cubes, which the
//! consumers here (evaluation, PLY export) do not mind.
//!
//! Every crossing edge gets exactly one vertex, linearly interpolated, shared by all triangles
//! around it; triangles wind counter-clockwise seen from the side where the field is above the
//! iso value ("outside", as for an SDF that is negative inside). Samples beyond the grid count
//! as outside, so a surface cut by the grid's box is closed by a cap half a cell outside it and
//! the result is always watertight.

use anyhow::{Result, bail};
use formats::mesh::TriangleMesh;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

/// A scalar field sampled on a regular grid.
#[derive(Debug, Clone, PartialEq)]
pub struct ScalarGrid {
    /// Position of sample (0, 0, 0), mm.
    pub origin: Point3<f64>,
    /// Distance between neighbouring samples along every axis, mm.
    pub spacing: f64,
    /// Samples along x, y, z.
    pub dims: [usize; 3],
    /// The samples, x fastest, then y, then z: sample (x, y, z) is at
    /// `x + dims[0]·(y + dims[1]·z)`.
    pub values: Vec<f32>,
}

impl ScalarGrid {
    /// A grid from its parts, checking that they fit together.
    pub fn new(
        origin: Point3<f64>,
        spacing: f64,
        dims: [usize; 3],
        values: Vec<f32>,
    ) -> Result<Self> {
        if !(spacing.is_finite() && spacing > 0.0) {
            bail!("grid spacing {spacing} mm is not a positive length");
        }
        if dims.iter().any(|&d| d < 2) {
            bail!("a grid needs at least 2 samples along each axis, got {dims:?}");
        }
        let expected = dims[0]
            .checked_mul(dims[1])
            .and_then(|n| n.checked_mul(dims[2]));
        if expected != Some(values.len()) {
            bail!(
                "a {dims:?} grid holds {:?} samples but {} were given",
                expected,
                values.len()
            );
        }
        Ok(Self {
            origin,
            spacing,
            dims,
            values,
        })
    }

    /// Samples `field` at every grid point of the box `min..max` with `resolution` cells along
    /// its longest axis (see [`sample_grid`]), in parallel.
    pub fn from_fn(
        min: Point3<f64>,
        max: Point3<f64>,
        resolution: usize,
        field: impl Fn(&Point3<f64>) -> f32 + Sync,
    ) -> Result<Self> {
        let (origin, spacing, dims) = grid_layout(&min, &max, resolution)?;
        let mut grid = Self {
            origin,
            spacing,
            dims,
            values: vec![0.0; dims[0] * dims[1] * dims[2]],
        };
        let layer = dims[0] * dims[1];
        let mut values = std::mem::take(&mut grid.values);
        values
            .par_chunks_mut(layer)
            .enumerate()
            .for_each(|(z, slice)| {
                for (i, value) in slice.iter_mut().enumerate() {
                    *value = field(&grid.point(i % dims[0], i / dims[0], z));
                }
            });
        grid.values = values;
        Ok(grid)
    }

    /// Position of sample (x, y, z), mm.
    pub fn point(&self, x: usize, y: usize, z: usize) -> Point3<f64> {
        self.origin + Vector3::new(x as f64, y as f64, z as f64) * self.spacing
    }

    /// The sample at (x, y, z).
    ///
    /// # Panics
    /// If the index lies outside the grid.
    pub fn value(&self, x: usize, y: usize, z: usize) -> f32 {
        self.values[x + self.dims[0] * (y + self.dims[1] * z)]
    }

    /// The grid's box (first and last sample), mm.
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let [x, y, z] = self.dims;
        (self.origin, self.point(x - 1, y - 1, z - 1))
    }
}

/// Origin, spacing and sample counts of a grid over `min..max` with `resolution` cells along the
/// longest axis; shorter axes get as many cells as cover them, centred on the box.
fn grid_layout(
    min: &Point3<f64>,
    max: &Point3<f64>,
    resolution: usize,
) -> Result<(Point3<f64>, f64, [usize; 3])> {
    if resolution == 0 {
        bail!("the grid resolution must be at least 1 cell");
    }
    let extent = max - min;
    if !extent.iter().all(|e| e.is_finite() && *e >= 0.0) {
        bail!(
            "the grid box ({:.3}, {:.3}, {:.3})..({:.3}, {:.3}, {:.3}) mm is not a box",
            min.x,
            min.y,
            min.z,
            max.x,
            max.y,
            max.z
        );
    }
    let longest = extent.max();
    if longest <= 0.0 {
        bail!("the grid box is a single point: nothing to sample");
    }
    let spacing = longest / resolution as f64;
    // The tolerance keeps an axis of exactly k cells from rounding up to k + 1.
    let cells = extent.map(|e| ((e / spacing) - 1e-9).ceil().max(1.0) as usize);
    let dims = [cells.x + 1, cells.y + 1, cells.z + 1];
    let centre = nalgebra::center(min, max);
    let half = Vector3::new(cells.x as f64, cells.y as f64, cells.z as f64) * (spacing / 2.0);
    Ok((centre - half, spacing, dims))
}

/// Samples a field on the grid over `min..max` with `resolution` cells along the box's longest
/// axis, `batch` points per call of `eval` (points as `[x, y, z]` in mm, x fastest; `eval`
/// returns one value per point, negative inside). This is the entry point for a neural SDF,
/// whose closure runs each batch on its device.
pub fn sample_grid(
    min: Point3<f64>,
    max: Point3<f64>,
    resolution: usize,
    batch: usize,
    mut eval: impl FnMut(&[[f32; 3]]) -> Result<Vec<f32>>,
) -> Result<ScalarGrid> {
    if batch == 0 {
        bail!("the sampling batch must hold at least one point");
    }
    let (origin, spacing, dims) = grid_layout(&min, &max, resolution)?;
    let total = dims[0] * dims[1] * dims[2];
    let mut values = Vec::with_capacity(total);
    let mut points = Vec::with_capacity(batch.min(total));
    for start in (0..total).step_by(batch) {
        points.clear();
        points.extend((start..(start + batch).min(total)).map(|i| {
            let (x, y, z) = (
                i % dims[0],
                (i / dims[0]) % dims[1],
                i / (dims[0] * dims[1]),
            );
            let p = origin + Vector3::new(x as f64, y as f64, z as f64) * spacing;
            [p.x as f32, p.y as f32, p.z as f32]
        }));
        let batch_values = eval(&points)?;
        if batch_values.len() != points.len() {
            bail!(
                "the field returned {} values for a batch of {} points (grid points {start}..)",
                batch_values.len(),
                points.len()
            );
        }
        values.extend_from_slice(&batch_values);
    }
    ScalarGrid::new(origin, spacing, dims, values)
}

/// Edge directions from a grid vertex, as corner bit sets (x = 1, y = 2, z = 4). The Kuhn split
/// only uses edges whose direction has non-negative components, so each edge is owned by its
/// lower vertex and named by (vertex, direction).
const EDGE_DIRECTIONS: [u8; 7] = [1, 2, 4, 3, 5, 6, 7];

/// Index into [`EDGE_DIRECTIONS`] of each corner bit set (0 is no edge).
const DIRECTION_INDEX: [u32; 8] = [u32::MAX, 0, 1, 3, 2, 4, 5, 6];

/// The six tetrahedra of a cell, as corner bit sets, each listed with positive orientation
/// (right-handed). Each is a monotone path 0 → one axis → two axes → 7, so within a
/// tetrahedron one end of every edge is a bitwise subset of the other.
const CELL_TETRAHEDRA: [[u8; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 7, 5],
    [0, 2, 7, 3],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 7, 6],
];

/// For a lone vertex k (the only one inside, or the only one outside): an even permutation of
/// the tetrahedron starting at k, so (k, a, b, c) keeps the orientation.
const EVEN_FROM: [[usize; 4]; 4] = [[0, 1, 2, 3], [1, 0, 3, 2], [2, 0, 1, 3], [3, 0, 2, 1]];

/// For two inside vertices {p, q}: an even permutation (p, q, r, s).
fn even_pair(inside: u8) -> [usize; 4] {
    match inside {
        0b0011 => [0, 1, 2, 3],
        0b0101 => [0, 2, 3, 1],
        0b1001 => [0, 3, 1, 2],
        0b0110 => [1, 2, 0, 3],
        0b1010 => [1, 3, 2, 0],
        _ => [2, 3, 0, 1],
    }
}

/// Triangles of one tetrahedron as pairs of its vertex indices (each pair names the crossing
/// edge between them), wound counter-clockwise seen from outside. `inside` has bit i set when
/// vertex i is inside; the orientation rules are derived for the unit tetrahedron
/// (0, x, y, z) and carried over by even permutations.
fn tetrahedron_triangles(inside: u8, emit: &mut impl FnMut([(usize, usize); 3])) {
    match inside.count_ones() {
        1 | 3 => {
            let lone_inside = inside.count_ones() == 1;
            let lone_bits = if lone_inside { inside } else { !inside & 0xf };
            let [k, a, b, c] = EVEN_FROM[lone_bits.trailing_zeros() as usize];
            // The normal of (ka, kb, kc) points away from k: outward when k is inside.
            if lone_inside {
                emit([(k, a), (k, b), (k, c)]);
            } else {
                emit([(k, a), (k, c), (k, b)]);
            }
        }
        2 => {
            let [p, q, r, s] = even_pair(inside);
            emit([(p, r), (p, s), (q, s)]);
            emit([(p, r), (q, s), (q, r)]);
        }
        _ => {}
    }
}

/// The field on the grid padded by one layer of "outside" samples on every side.
struct PaddedGrid<'a> {
    grid: &'a ScalarGrid,
    iso: f32,
    /// Padded sample counts.
    dims: [usize; 3],
    /// Whether each padded sample is inside (below `iso`).
    inside: Vec<bool>,
}

impl<'a> PaddedGrid<'a> {
    fn new(grid: &'a ScalarGrid, iso: f32) -> Self {
        let dims = grid.dims.map(|d| d + 2);
        let layer = dims[0] * dims[1];
        let mut inside = vec![false; layer * dims[2]];
        inside
            .par_chunks_mut(layer)
            .enumerate()
            .for_each(|(z, slice)| {
                if z == 0 || z == dims[2] - 1 {
                    return;
                }
                for y in 1..dims[1] - 1 {
                    for x in 1..dims[0] - 1 {
                        // NaN compares false, so unknown samples count as outside.
                        slice[x + dims[0] * y] = grid.value(x - 1, y - 1, z - 1) < iso;
                    }
                }
            });
        Self {
            grid,
            iso,
            dims,
            inside,
        }
    }

    fn index(&self, x: usize, y: usize, z: usize) -> usize {
        x + self.dims[0] * (y + self.dims[1] * z)
    }

    /// The field at a padded sample, `None` on the padding.
    fn value(&self, x: usize, y: usize, z: usize) -> Option<f32> {
        let [dx, dy, dz] = self.dims;
        let interior =
            (1..dx - 1).contains(&x) && (1..dy - 1).contains(&y) && (1..dz - 1).contains(&z);
        interior.then(|| self.grid.value(x - 1, y - 1, z - 1))
    }

    /// Position of a padded sample, mm.
    fn point(&self, x: usize, y: usize, z: usize) -> Point3<f64> {
        self.grid.origin
            + Vector3::new(x as f64 - 1.0, y as f64 - 1.0, z as f64 - 1.0) * self.grid.spacing
    }

    /// Where the iso-surface crosses the edge from (x, y, z) along `direction` (corner bits).
    fn crossing(&self, x: usize, y: usize, z: usize, direction: u8) -> Point3<f64> {
        let (x2, y2, z2) = (
            x + (direction & 1) as usize,
            y + ((direction >> 1) & 1) as usize,
            z + ((direction >> 2) & 1) as usize,
        );
        let t = match (self.value(x, y, z), self.value(x2, y2, z2)) {
            (Some(a), Some(b)) => {
                let t = (f64::from(self.iso) - f64::from(a)) / (f64::from(b) - f64::from(a));
                // Non-finite samples (NaN, ±∞) give no usable slope: take the midpoint.
                if t.is_finite() {
                    t.clamp(0.0, 1.0)
                } else {
                    0.5
                }
            }
            // The padding is a phantom outside sample: the cap goes halfway to it.
            _ => 0.5,
        };
        let a = self.point(x, y, z);
        a + (self.point(x2, y2, z2) - a) * t
    }
}

/// Crossing edges owned by the vertices of one padded z layer: sorted keys
/// `(x + dims_x·y)·7 + direction index`, and the vertex position of each.
struct LayerVertices {
    keys: Vec<u32>,
    positions: Vec<Point3<f64>>,
}

/// The iso-surface `field = iso` of `grid` as a watertight triangle mesh, wound outward (towards
/// values above `iso`). See the module documentation for the method.
///
/// # Panics
/// If the padded grid has more than 2³² / 7 samples per z layer, or the surface more than 2³²
/// vertices (a grid far beyond 10⁴ samples per axis).
pub fn marching_cubes(grid: &ScalarGrid, iso: f32) -> TriangleMesh {
    let padded = PaddedGrid::new(grid, iso);
    let [px, py, pz] = padded.dims;
    assert!(
        (px * py * 7) < u32::MAX as usize,
        "marching_cubes: a z layer of {px}×{py} samples is too large"
    );
    let layers: Vec<LayerVertices> = (0..pz)
        .into_par_iter()
        .map(|z| {
            let mut layer = LayerVertices {
                keys: Vec::new(),
                positions: Vec::new(),
            };
            for y in 0..py {
                for x in 0..px {
                    let here = padded.inside[padded.index(x, y, z)];
                    for (d, &direction) in EDGE_DIRECTIONS.iter().enumerate() {
                        let (x2, y2, z2) = (
                            x + (direction & 1) as usize,
                            y + ((direction >> 1) & 1) as usize,
                            z + ((direction >> 2) & 1) as usize,
                        );
                        if x2 >= px || y2 >= py || z2 >= pz {
                            continue;
                        }
                        if padded.inside[padded.index(x2, y2, z2)] != here {
                            layer.keys.push(((x + px * y) * 7 + d) as u32);
                            layer.positions.push(padded.crossing(x, y, z, direction));
                        }
                    }
                }
            }
            layer
        })
        .collect();
    let mut first_vertex = Vec::with_capacity(pz + 1);
    let mut total = 0usize;
    for layer in &layers {
        first_vertex.push(total);
        total += layer.keys.len();
    }
    assert!(
        total <= u32::MAX as usize,
        "marching_cubes: more than 2³² vertices"
    );
    let vertex_of = |x: usize, y: usize, z: usize, direction: u8| -> u32 {
        let key = ((x + px * y) * 7 + DIRECTION_INDEX[direction as usize] as usize) as u32;
        let layer = &layers[z];
        // The edge crosses (its ends differ in sign), so layer 1 recorded it.
        let local = layer
            .keys
            .binary_search(&key)
            .expect("every crossing edge has a vertex");
        (first_vertex[z] + local) as u32
    };
    let triangles: Vec<Vec<[u32; 3]>> = (0..pz - 1)
        .into_par_iter()
        .map(|z| {
            let mut triangles = Vec::new();
            for y in 0..py - 1 {
                for x in 0..px - 1 {
                    let corner = |c: u8| {
                        (
                            x + (c & 1) as usize,
                            y + ((c >> 1) & 1) as usize,
                            z + ((c >> 2) & 1) as usize,
                        )
                    };
                    let mut case = 0u8;
                    for c in 0..8u8 {
                        let (cx, cy, cz) = corner(c);
                        if padded.inside[padded.index(cx, cy, cz)] {
                            case |= 1 << c;
                        }
                    }
                    if case == 0 || case == 0xff {
                        continue;
                    }
                    for tetrahedron in &CELL_TETRAHEDRA {
                        let inside = tetrahedron
                            .iter()
                            .enumerate()
                            .fold(0u8, |bits, (i, &c)| bits | (((case >> c) & 1) << i));
                        tetrahedron_triangles(inside, &mut |edges| {
                            triangles.push(edges.map(|(i, j)| {
                                let (a, b) = (tetrahedron[i], tetrahedron[j]);
                                let (lower, upper) = (a & b, a | b);
                                let (lx, ly, lz) = corner(lower);
                                vertex_of(lx, ly, lz, lower ^ upper)
                            }));
                        });
                    }
                }
            }
            triangles
        })
        .collect();
    TriangleMesh {
        positions: layers.into_iter().flat_map(|l| l.positions).collect(),
        triangles: triangles.into_iter().flatten().collect(),
    }
}

/// Union–find over vertex indices, with path halving.
struct DisjointSets {
    parent: Vec<u32>,
}

impl DisjointSets {
    fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
        }
    }

    fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let grandparent = self.parent[self.parent[i as usize] as usize];
            self.parent[i as usize] = grandparent;
            i = grandparent;
        }
        i
    }

    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb) as usize] = ra.min(rb);
        }
    }
}

/// The connected component (triangles sharing vertices) with the largest surface area, its
/// vertices renumbered in their original order. Area rather than triangle count, so a finely
/// tessellated speck cannot outvote the object. The empty mesh stays empty.
///
/// # Panics
/// If a triangle refers to a vertex outside `positions`.
pub fn largest_component(mesh: &TriangleMesh) -> TriangleMesh {
    let mut sets = DisjointSets::new(mesh.positions.len());
    for &[a, b, c] in &mesh.triangles {
        sets.union(a, b);
        sets.union(a, c);
    }
    let mut area = std::collections::HashMap::<u32, f64>::new();
    let roots: Vec<u32> = mesh.triangles.iter().map(|t| sets.find(t[0])).collect();
    for (t, &root) in roots.iter().enumerate() {
        let [p0, p1, p2] = mesh.triangles[t].map(|i| mesh.positions[i as usize]);
        *area.entry(root).or_default() += 0.5 * (p1 - p0).cross(&(p2 - p0)).norm();
    }
    // Ties (all-degenerate components) go to the lowest root, so the result is deterministic.
    let Some(best) = area
        .iter()
        .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(a.0)))
        .map(|(&root, _)| root)
    else {
        return TriangleMesh::default();
    };
    // Renumber the kept vertices in their original order.
    let mut kept = vec![false; mesh.positions.len()];
    for (triangle, &root) in mesh.triangles.iter().zip(&roots) {
        if root == best {
            for &i in triangle {
                kept[i as usize] = true;
            }
        }
    }
    let mut new_index = vec![u32::MAX; mesh.positions.len()];
    let mut positions = Vec::new();
    for (old, position) in mesh.positions.iter().enumerate() {
        if kept[old] {
            new_index[old] = positions.len() as u32;
            positions.push(*position);
        }
    }
    let triangles = mesh
        .triangles
        .iter()
        .zip(&roots)
        .filter(|(_, root)| **root == best)
        .map(|(t, _)| t.map(|i| new_index[i as usize]))
        .collect();
    TriangleMesh {
        positions,
        triangles,
    }
}

fn directed_edges(mesh: &TriangleMesh) -> Vec<u64> {
    mesh.triangles
        .iter()
        .flat_map(|&[a, b, c]| [(a, b), (b, c), (c, a)])
        .map(|(a, b)| (u64::from(a) << 32) | u64::from(b))
        .collect()
}

/// Whether the mesh is closed and consistently oriented: every edge is shared by exactly two
/// triangles that traverse it in opposite directions (and no triangle repeats a vertex). The
/// empty mesh does not count as watertight: it bounds nothing.
pub fn is_watertight(mesh: &TriangleMesh) -> bool {
    if mesh.triangles.is_empty() {
        return false;
    }
    if mesh
        .triangles
        .iter()
        .any(|&[a, b, c]| a == b || b == c || a == c)
    {
        return false;
    }
    let mut edges = directed_edges(mesh);
    edges.par_sort_unstable();
    // A directed edge used twice means two triangles disagree on orientation, or more than two
    // triangles meet at the edge.
    if edges.windows(2).any(|w| w[0] == w[1]) {
        return false;
    }
    edges.par_iter().all(|&e| {
        let reverse = e.rotate_right(32);
        edges.binary_search(&reverse).is_ok()
    })
}

/// V − E + F over the vertices that triangles use: 2 for a closed surface of genus 0 (a
/// sphere), 0 for genus 1 (a torus), 2 − 2g in general.
pub fn euler_characteristic(mesh: &TriangleMesh) -> i64 {
    let mut used = vec![false; mesh.positions.len()];
    for &i in mesh.triangles.iter().flatten() {
        used[i as usize] = true;
    }
    let vertices = used.iter().filter(|&&u| u).count() as i64;
    let mut edges: Vec<u64> = directed_edges(mesh)
        .into_iter()
        .map(|e| {
            let (a, b) = (e >> 32, e & 0xffff_ffff);
            (a.min(b) << 32) | a.max(b)
        })
        .collect();
    edges.par_sort_unstable();
    edges.dedup();
    vertices - edges.len() as i64 + mesh.triangles.len() as i64
}

/// Size and shape figures of a mesh, as `metrics.json`'s `mesh` block.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeshSummary {
    /// Vertex count.
    pub vertices: usize,
    /// Triangle count.
    pub triangles: usize,
    /// See [`is_watertight`].
    pub watertight: bool,
    /// Surface area, mm².
    pub area_mm2: f64,
    /// Enclosed volume, mm³ (meaningful when watertight).
    pub volume_mm3: f64,
}

impl MeshSummary {
    /// The figures of `mesh`.
    pub fn of(mesh: &TriangleMesh) -> Self {
        Self {
            vertices: mesh.positions.len(),
            triangles: mesh.triangles.len(),
            watertight: is_watertight(mesh),
            area_mm2: mesh.surface_area(),
            volume_mm3: mesh.volume(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corner_position(c: u8) -> Vector3<f64> {
        Vector3::new(
            f64::from(c & 1),
            f64::from((c >> 1) & 1),
            f64::from((c >> 2) & 1),
        )
    }

    #[test]
    fn cell_tetrahedra_are_positively_oriented_and_fill_the_cell() {
        let mut volume = 0.0;
        for t in &CELL_TETRAHEDRA {
            let [a, b, c, d] = t.map(corner_position);
            let det = (b - a).dot(&(c - a).cross(&(d - a)));
            assert!(det > 0.0, "{t:?} has orientation {det}");
            volume += det / 6.0;
            for i in 0..4 {
                for j in 0..4 {
                    let (p, q) = (t[i], t[j]);
                    assert!(
                        p & q == p || p & q == q,
                        "{t:?}: edge {p}-{q} is not monotone"
                    );
                }
            }
        }
        assert!((volume - 1.0).abs() < 1e-12, "six tetrahedra fill {volume}");
    }

    #[test]
    fn even_permutations_are_even() {
        let parity = |p: [usize; 4]| {
            let mut inversions = 0;
            for i in 0..4 {
                for j in i + 1..4 {
                    inversions += usize::from(p[i] > p[j]);
                }
            }
            inversions % 2
        };
        for p in EVEN_FROM {
            assert_eq!(parity(p), 0, "{p:?}");
        }
        for inside in [0b0011u8, 0b0101, 0b1001, 0b0110, 0b1010, 0b1100] {
            let p = even_pair(inside);
            assert_eq!(parity(p), 0, "{p:?}");
            assert_eq!((1 << p[0]) | (1 << p[1]), inside);
        }
    }

    /// In one tetrahedron with a linear field, every triangle's normal must point up the
    /// field's gradient (from inside to outside), for every sign pattern.
    #[test]
    fn tetrahedron_triangles_face_up_the_gradient() {
        let vertices = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.1, 0.0),
            Vector3::new(0.2, 1.0, 0.1),
            Vector3::new(0.1, 0.3, 1.0),
        ];
        for inside in 1u8..15 {
            // Field values: −1 inside, +1 outside, perturbed so the gradient is generic.
            let values: Vec<f64> = (0..4)
                .map(|i| {
                    if (inside >> i) & 1 == 1 {
                        -1.0 - 0.1 * i as f64
                    } else {
                        1.0 + 0.2 * i as f64
                    }
                })
                .collect();
            // Gradient of the linear interpolant: solve [e1 e2 e3]ᵀ g = Δvalues.
            let m = nalgebra::Matrix3::from_rows(&[
                (vertices[1] - vertices[0]).transpose(),
                (vertices[2] - vertices[0]).transpose(),
                (vertices[3] - vertices[0]).transpose(),
            ]);
            let rhs = Vector3::new(
                values[1] - values[0],
                values[2] - values[0],
                values[3] - values[0],
            );
            let gradient = m.try_inverse().unwrap() * rhs;
            let mut count = 0;
            tetrahedron_triangles(inside, &mut |edges| {
                count += 1;
                let p = edges.map(|(i, j)| {
                    let t = values[i] / (values[i] - values[j]);
                    vertices[i] + (vertices[j] - vertices[i]) * t
                });
                let normal = (p[1] - p[0]).cross(&(p[2] - p[0]));
                assert!(
                    normal.dot(&gradient) > 0.0,
                    "case {inside:04b}: normal {normal:?} against gradient {gradient:?}"
                );
            });
            let expected = if inside.count_ones() == 2 { 2 } else { 1 };
            assert_eq!(count, expected, "case {inside:04b}");
        }
    }

    #[test]
    fn grid_layout_covers_the_box_with_the_requested_cells() {
        let (origin, spacing, dims) =
            grid_layout(&Point3::new(0.0, 0.0, 0.0), &Point3::new(10.0, 5.0, 2.5), 4).unwrap();
        assert_eq!(spacing, 2.5);
        assert_eq!(dims, [5, 3, 2]);
        assert_eq!(origin, Point3::new(0.0, 0.0, 0.0));
        let (origin, _, dims) =
            grid_layout(&Point3::new(0.0, 0.0, 0.0), &Point3::new(10.0, 4.0, 1.0), 4).unwrap();
        assert_eq!(dims, [5, 3, 2]);
        // 4 mm covered by 2 cells of 2.5 mm, centred: from −0.5 to 4.5.
        assert!((origin.y + 0.5).abs() < 1e-12);
        assert!(grid_layout(&Point3::origin(), &Point3::origin(), 4).is_err());
        assert!(grid_layout(&Point3::origin(), &Point3::new(1.0, 1.0, 1.0), 0).is_err());
        assert!(grid_layout(&Point3::new(1.0, 0.0, 0.0), &Point3::new(0.0, 1.0, 1.0), 4).is_err());
    }

    #[test]
    fn sample_grid_matches_from_fn_and_checks_the_batch_answers() {
        let field = |p: &Point3<f64>| (p.x + 2.0 * p.y - 3.0 * p.z) as f32;
        let (min, max) = (Point3::new(-1.0, -2.0, 0.0), Point3::new(3.0, 1.0, 2.0));
        let direct = ScalarGrid::from_fn(min, max, 8, field).unwrap();
        let mut calls = 0;
        let batched = sample_grid(min, max, 8, 37, |points| {
            calls += 1;
            assert!(points.len() <= 37);
            Ok(points
                .iter()
                .map(|p| field(&Point3::new(p[0].into(), p[1].into(), p[2].into())))
                .collect())
        })
        .unwrap();
        assert_eq!(batched.dims, direct.dims);
        assert_eq!(calls, direct.values.len().div_ceil(37));
        for (a, b) in batched.values.iter().zip(&direct.values) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        let short = sample_grid(min, max, 8, 10, |points| Ok(vec![0.0; points.len() - 1]));
        assert!(short.unwrap_err().to_string().contains("returned 9 values"));
        assert!(sample_grid(min, max, 8, 0, |p| Ok(vec![0.0; p.len()])).is_err());
    }

    #[test]
    fn a_field_cut_by_the_grid_box_is_capped_watertight() {
        // A half-space: inside everywhere below z = 0.3, so the surface leaves the grid.
        let grid = ScalarGrid::from_fn(
            Point3::new(-1.0, -1.0, -1.0),
            Point3::new(1.0, 1.0, 1.0),
            6,
            |p| (p.z - 0.3) as f32,
        )
        .unwrap();
        let mesh = marching_cubes(&grid, 0.0);
        assert!(is_watertight(&mesh));
        assert_eq!(euler_characteristic(&mesh), 2);
        // The slab z < 0.3 within the box, capped at most half a cell outside it.
        let h = grid.spacing;
        let (inner, outer) = (2.0 * 2.0 * 1.3, (2.0 + h) * (2.0 + h) * (1.3 + h / 2.0));
        let volume = mesh.volume();
        assert!(
            inner < volume && volume < outer,
            "{inner} < {volume} < {outer}"
        );
    }

    #[test]
    fn watertightness_catches_holes_and_flipped_triangles() {
        // A tetrahedron, outward.
        let closed = TriangleMesh {
            positions: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
                Point3::new(0.0, 0.0, 1.0),
            ],
            triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        };
        assert!(is_watertight(&closed));
        assert_eq!(euler_characteristic(&closed), 2);
        assert!(closed.volume() > 0.0);
        let mut open = closed.clone();
        open.triangles.pop();
        assert!(!is_watertight(&open));
        let mut flipped = closed.clone();
        flipped.triangles[3] = [1, 3, 2];
        assert!(!is_watertight(&flipped));
        let mut doubled = closed.clone();
        doubled.triangles.extend(closed.triangles.clone());
        assert!(!is_watertight(&doubled));
        assert!(!is_watertight(&TriangleMesh::default()));
    }
}
