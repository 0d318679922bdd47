//! Bounding-volume hierarchy over a triangle mesh, for ray queries (the renderer, the
//! evaluation): closest hit for camera and bounce rays, any hit for shadow rays towards the LEDs.
//!
//! Built once per scene with binned SAH and then only read, so one [`MeshBvh`] is shared by
//! every rayon worker. Nodes live in one flat array, siblings side by side; traversal is
//! iterative with a fixed stack whose depth the builder guarantees.

use nalgebra::{Point3, Vector3};

use crate::mesh::TriangleMesh;

/// SAH bins per axis: enough for near-sweep quality, few enough to bin 70k triangles fast.
const SAH_BINS: usize = 16;

/// Leaves hold at most this many triangles.
const MAX_LEAF_SIZE: usize = 4;

/// SAH cost of one node visit relative to one ray–triangle test.
const TRAVERSAL_COST: f64 = 1.0;

/// Below this depth splits follow SAH; from it on they halve the triangle count (object
/// median), so no tree is deeper than `SAH_DEPTH_LIMIT + 32` for up to 2³² triangles.
const SAH_DEPTH_LIMIT: usize = 24;

/// Traversal stack slots: one per level is enough, and the depth bound above stays below it.
const STACK_SIZE: usize = 64;

/// Relative widening of a slab interval's exit distance so rounding in the slab arithmetic
/// cannot reject a box that the ray grazes (Ize, "Robust BVH ray traversal", 1 + 2γ₃ with
/// margin).
const SLAB_TOLERANCE: f64 = 4.0 * f64::EPSILON;

/// Barycentric slack: rounding can put a ray through a shared edge just outside both
/// triangles, which leaks light through closed meshes. Dimensionless, so scale-independent.
const BARYCENTRIC_SLACK: f64 = 1e-12;

/// A ray `origin + t·direction`. The direction need not be unit length; `t` is measured in
/// multiples of it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Point3<f64>,
    pub direction: Vector3<f64>,
}

/// Where a ray meets a triangle: the hit point is `(1-u-v)·p0 + u·p1 + v·p2` (on an edge,
/// `u` and `v` may stray outside `[0, 1]` by 10⁻¹²).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter, in units of the ray's direction.
    pub t: f64,
    /// Index into the mesh's `triangles`.
    pub triangle: u32,
    pub u: f64,
    pub v: f64,
}

#[derive(Clone, Copy, Debug)]
struct Aabb {
    min: [f64; 3],
    max: [f64; 3],
}

impl Aabb {
    const EMPTY: Aabb = Aabb {
        min: [f64::INFINITY; 3],
        max: [f64::NEG_INFINITY; 3],
    };

    fn grow(&mut self, other: &Aabb) {
        for a in 0..3 {
            self.min[a] = self.min[a].min(other.min[a]);
            self.max[a] = self.max[a].max(other.max[a]);
        }
    }

    fn grow_point(&mut self, p: &[f64; 3]) {
        self.grow(&Aabb { min: *p, max: *p });
    }

    /// Half the surface area; SAH only compares ratios, so the factor 2 is dropped.
    fn half_area(&self) -> f64 {
        let d = [0, 1, 2].map(|a| (self.max[a] - self.min[a]).max(0.0));
        d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
    }
}

/// A node: a leaf when `count > 0` (triangles `first .. first + count` of the leaf order),
/// otherwise an interior node whose children are `first` and `first + 1`.
#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Aabb,
    first: u32,
    count: u32,
}

/// The ray with what the slab test needs precomputed.
struct PreparedRay {
    origin: [f64; 3],
    inv_direction: [f64; 3],
    negative: [bool; 3],
}

impl PreparedRay {
    fn new(ray: &Ray) -> Self {
        // A zero component gives an infinite inverse whose sign (from the zero's sign) still
        // orders the slab planes; the NaN from 0·∞ when the origin lies on a plane is then
        // discarded by f64::min/max, which is right: a parallel ray in the slab is unconstrained.
        let inv_direction = [0, 1, 2].map(|a| 1.0 / ray.direction[a]);
        PreparedRay {
            origin: [ray.origin.x, ray.origin.y, ray.origin.z],
            inv_direction,
            negative: inv_direction.map(f64::is_sign_negative),
        }
    }

    /// Entry distance into `bounds` within `[t_min, t_max]`, if the ray passes through it.
    #[inline]
    fn enter(&self, bounds: &Aabb, t_min: f64, t_max: f64) -> Option<f64> {
        let mut near = t_min;
        let mut far = t_max;
        for a in 0..3 {
            let (lo, hi) = if self.negative[a] {
                (bounds.max[a], bounds.min[a])
            } else {
                (bounds.min[a], bounds.max[a])
            };
            near = near.max((lo - self.origin[a]) * self.inv_direction[a]);
            far = far.min((hi - self.origin[a]) * self.inv_direction[a]);
        }
        (near <= far + far.abs() * SLAB_TOLERANCE).then_some(near)
    }
}

/// Möller–Trumbore without back-face culling: `(t, u, v)` for a hit with `t_min < t < t_max`.
/// `u` and `v` may stray outside the triangle by [`BARYCENTRIC_SLACK`].
#[inline]
fn intersect_triangle(
    ray: &Ray,
    [p0, p1, p2]: &[Point3<f64>; 3],
    t_min: f64,
    t_max: f64,
) -> Option<(f64, f64, f64)> {
    let e1 = p1 - p0;
    let e2 = p2 - p0;
    let p = ray.direction.cross(&e2);
    let det = e1.dot(&p);
    // Exactly zero only: the ray is parallel to the plane (or the triangle is degenerate).
    // Near-zero determinants are left to the barycentric tests, which reject them unless the
    // ray really crosses the triangle.
    if det == 0.0 {
        return None;
    }
    let inv_det = 1.0 / det;
    let s = ray.origin - p0;
    let u = s.dot(&p) * inv_det;
    // Written so that NaN fails every test.
    if !(-BARYCENTRIC_SLACK..=1.0 + BARYCENTRIC_SLACK).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = ray.direction.dot(&q) * inv_det;
    if !(v >= -BARYCENTRIC_SLACK && u + v <= 1.0 + BARYCENTRIC_SLACK) {
        return None;
    }
    let t = e2.dot(&q) * inv_det;
    (t > t_min && t < t_max).then_some((t, u, v))
}

/// A triangle mesh with a BVH over its triangles, for ray queries.
#[derive(Clone, Debug)]
pub struct MeshBvh {
    mesh: TriangleMesh,
    nodes: Vec<Node>,
    /// Triangle corners in leaf order, so a leaf's triangles are contiguous in memory.
    corners: Vec<[Point3<f64>; 3]>,
    /// Mesh triangle index of each entry of `corners`.
    triangle_ids: Vec<u32>,
}

struct BuildTask {
    node: usize,
    start: usize,
    count: usize,
    depth: usize,
}

impl MeshBvh {
    /// Builds the hierarchy (binned SAH, leaves of at most four triangles).
    ///
    /// # Panics
    /// If a triangle refers to a vertex outside `positions`, or the mesh has more than
    /// `u32::MAX` triangles.
    pub fn build(mesh: TriangleMesh) -> Self {
        assert!(
            u32::try_from(mesh.triangles.len()).is_ok(),
            "MeshBvh: more than u32::MAX triangles"
        );
        assert!(
            mesh.triangles
                .iter()
                .flatten()
                .all(|&i| (i as usize) < mesh.positions.len()),
            "MeshBvh: triangle vertex index out of range"
        );
        let triangle_corners: Vec<[Point3<f64>; 3]> = mesh
            .triangles
            .iter()
            .map(|t| t.map(|i| mesh.positions[i as usize]))
            .collect();
        let mut boxes = Vec::with_capacity(triangle_corners.len());
        let mut centroids = Vec::with_capacity(triangle_corners.len());
        for corners in &triangle_corners {
            let mut b = Aabb::EMPTY;
            for p in corners {
                b.grow_point(&[p.x, p.y, p.z]);
            }
            centroids.push([0, 1, 2].map(|a| (b.min[a] + b.max[a]) / 2.0));
            boxes.push(b);
        }
        // Fits in u32: checked above.
        let mut order: Vec<u32> = (0..triangle_corners.len() as u32).collect();

        let mut nodes = vec![Node {
            bounds: Aabb::EMPTY,
            first: 0,
            count: 0,
        }];
        let mut tasks = vec![BuildTask {
            node: 0,
            start: 0,
            count: order.len(),
            depth: 0,
        }];
        while let Some(task) = tasks.pop() {
            let prims = &mut order[task.start..task.start + task.count];
            let mut bounds = Aabb::EMPTY;
            let mut centroid_bounds = Aabb::EMPTY;
            for &p in prims.iter() {
                bounds.grow(&boxes[p as usize]);
                centroid_bounds.grow_point(&centroids[p as usize]);
            }
            nodes[task.node].bounds = bounds;
            let split = if task.count <= 1 {
                None
            } else if task.depth < SAH_DEPTH_LIMIT {
                match sah_split(prims, &boxes, &centroids, &bounds, &centroid_bounds) {
                    SahSplit::Leaf if task.count <= MAX_LEAF_SIZE => None,
                    SahSplit::At(mid) => Some(mid),
                    SahSplit::Leaf | SahSplit::Unsplittable => {
                        Some(median_split(prims, &centroids, &centroid_bounds))
                    }
                }
            } else if task.count <= MAX_LEAF_SIZE {
                None
            } else {
                Some(median_split(prims, &centroids, &centroid_bounds))
            };
            match split {
                None => {
                    // Both fit in u32: start + count ≤ triangle count, checked above.
                    nodes[task.node].first = task.start as u32;
                    nodes[task.node].count = task.count as u32;
                }
                Some(mid) => {
                    let left = nodes.len();
                    // Fewer than 2·triangles nodes, so the index fits in u32 too.
                    nodes[task.node].first = left as u32;
                    nodes.extend(
                        [Node {
                            bounds: Aabb::EMPTY,
                            first: 0,
                            count: 0,
                        }; 2],
                    );
                    tasks.push(BuildTask {
                        node: left + 1,
                        start: task.start + mid,
                        count: task.count - mid,
                        depth: task.depth + 1,
                    });
                    tasks.push(BuildTask {
                        node: left,
                        start: task.start,
                        count: mid,
                        depth: task.depth + 1,
                    });
                }
            }
        }
        let corners = order
            .iter()
            .map(|&t| triangle_corners[t as usize])
            .collect();
        MeshBvh {
            mesh,
            nodes,
            corners,
            triangle_ids: order,
        }
    }

    /// The mesh the hierarchy was built over.
    pub fn mesh(&self) -> &TriangleMesh {
        &self.mesh
    }

    /// The closest hit with `t_min < t < t_max`, from either side of a triangle.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut closest: Option<Hit> = None;
        let mut t_far = t_max;
        self.traverse(ray, t_min, t_max, |slot, bvh| {
            if let Some((t, u, v)) = intersect_triangle(ray, &bvh.corners[slot], t_min, t_far) {
                t_far = t;
                closest = Some(Hit {
                    t,
                    triangle: bvh.triangle_ids[slot],
                    u,
                    v,
                });
            }
            Visit::Continue(t_far)
        });
        closest
    }

    /// Whether anything is hit with `t_min < t < t_max`; stops at the first hit found.
    pub fn occluded(&self, ray: &Ray, t_min: f64, t_max: f64) -> bool {
        let mut hit = false;
        self.traverse(ray, t_min, t_max, |slot, bvh| {
            if intersect_triangle(ray, &bvh.corners[slot], t_min, t_max).is_some() {
                hit = true;
                Visit::Stop
            } else {
                Visit::Continue(t_max)
            }
        });
        hit
    }

    /// Walks the nodes the ray enters, nearer child first, handing each leaf triangle to
    /// `visit`, which returns the (possibly shortened) interval end or asks to stop.
    #[inline]
    fn traverse(
        &self,
        ray: &Ray,
        t_min: f64,
        t_max: f64,
        mut visit: impl FnMut(usize, &Self) -> Visit,
    ) {
        if self.corners.is_empty() {
            return;
        }
        let prepared = PreparedRay::new(ray);
        let mut t_far = t_max;
        if prepared
            .enter(&self.nodes[0].bounds, t_min, t_far)
            .is_none()
        {
            return;
        }
        let mut stack = [(0_u32, 0.0_f64); STACK_SIZE];
        let mut depth = 0;
        let mut current = 0_usize;
        loop {
            let node = &self.nodes[current];
            if node.count > 0 {
                let first = node.first as usize;
                for slot in first..first + node.count as usize {
                    match visit(slot, self) {
                        Visit::Continue(t) => t_far = t,
                        Visit::Stop => return,
                    }
                }
            } else {
                let left = node.first as usize;
                let right = left + 1;
                let t_left = prepared.enter(&self.nodes[left].bounds, t_min, t_far);
                let t_right = prepared.enter(&self.nodes[right].bounds, t_min, t_far);
                match (t_left, t_right) {
                    (Some(a), Some(b)) => {
                        let (near, far, t_far_child) = if a <= b {
                            (left, right, b)
                        } else {
                            (right, left, a)
                        };
                        // The builder bounds the depth below STACK_SIZE, and each level
                        // pushes at most one entry.
                        stack[depth] = (far as u32, t_far_child);
                        depth += 1;
                        current = near;
                        continue;
                    }
                    (Some(_), None) => {
                        current = left;
                        continue;
                    }
                    (None, Some(_)) => {
                        current = right;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            // Pop the next deferred node that can still beat the current closest hit.
            loop {
                if depth == 0 {
                    return;
                }
                depth -= 1;
                let (node, t_enter) = stack[depth];
                if t_enter <= t_far {
                    current = node as usize;
                    break;
                }
            }
        }
    }
}

enum Visit {
    /// Keep going; hits must now come before this `t`.
    Continue(f64),
    Stop,
}

enum SahSplit {
    /// Split so that the first `usize` triangles (now partitioned) form the left child.
    At(usize),
    /// Splitting costs more than testing every triangle.
    Leaf,
    /// All centroids coincide; SAH cannot tell triangles apart.
    Unsplittable,
}

fn bin_of(centroid: f64, lo: f64, scale: f64) -> usize {
    (((centroid - lo) * scale) as usize).min(SAH_BINS - 1)
}

/// The cheapest binned SAH split over all three axes, partitioning `prims` if there is one.
fn sah_split(
    prims: &mut [u32],
    boxes: &[Aabb],
    centroids: &[[f64; 3]],
    bounds: &Aabb,
    centroid_bounds: &Aabb,
) -> SahSplit {
    let mut best: Option<(f64, usize, usize)> = None;
    for (axis, (&lo, &hi)) in centroid_bounds
        .min
        .iter()
        .zip(&centroid_bounds.max)
        .enumerate()
    {
        let extent = hi - lo;
        // Also skips NaN and infinite extents, which binning cannot use.
        if !(extent.is_finite() && extent > 0.0) {
            continue;
        }
        let scale = SAH_BINS as f64 / extent;
        let mut bin_boxes = [Aabb::EMPTY; SAH_BINS];
        let mut bin_counts = [0_usize; SAH_BINS];
        for &p in prims.iter() {
            let b = bin_of(centroids[p as usize][axis], lo, scale);
            bin_boxes[b].grow(&boxes[p as usize]);
            bin_counts[b] += 1;
        }
        // Sweep from the right to get, for each split plane, the right side's area·count.
        let mut right_cost = [0.0; SAH_BINS];
        let mut acc = Aabb::EMPTY;
        let mut count = 0;
        for b in (1..SAH_BINS).rev() {
            acc.grow(&bin_boxes[b]);
            count += bin_counts[b];
            right_cost[b] = acc.half_area() * count as f64;
        }
        let mut acc = Aabb::EMPTY;
        let mut count = 0;
        for split in 1..SAH_BINS {
            acc.grow(&bin_boxes[split - 1]);
            count += bin_counts[split - 1];
            if count == 0 || count == prims.len() {
                continue;
            }
            let cost = acc.half_area() * count as f64 + right_cost[split];
            if best.is_none_or(|(c, ..)| cost < c) {
                best = Some((cost, axis, split));
            }
        }
    }
    let Some((cost, axis, split)) = best else {
        return SahSplit::Unsplittable;
    };
    let parent_area = bounds.half_area();
    let split_cost = if parent_area > 0.0 {
        TRAVERSAL_COST + cost / parent_area
    } else {
        TRAVERSAL_COST
    };
    if split_cost >= prims.len() as f64 {
        return SahSplit::Leaf;
    }
    let lo = centroid_bounds.min[axis];
    let scale = SAH_BINS as f64 / (centroid_bounds.max[axis] - lo);
    // Same binning function as above, so the sides get exactly the counted (non-zero) sizes.
    let mut mid = 0;
    for i in 0..prims.len() {
        if bin_of(centroids[prims[i] as usize][axis], lo, scale) < split {
            prims.swap(i, mid);
            mid += 1;
        }
    }
    SahSplit::At(mid)
}

/// Halves `prims` at the centroid median along the widest centroid axis; always splits, so
/// repeated use bounds the depth by log₂ of the count.
fn median_split(prims: &mut [u32], centroids: &[[f64; 3]], centroid_bounds: &Aabb) -> usize {
    let extent = [0, 1, 2].map(|a| centroid_bounds.max[a] - centroid_bounds.min[a]);
    let axis = (0..3)
        .max_by(|&a, &b| extent[a].total_cmp(&extent[b]))
        .unwrap_or(0);
    let mid = prims.len() / 2;
    prims.select_nth_unstable_by(mid, |&a, &b| {
        centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
    });
    mid
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64: deterministic and dependency-free, which is all these tests need.
    struct Rng(u64);

    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }

        /// Uniform in [lo, hi).
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * (self.next_u64() >> 11) as f64 / (1_u64 << 53) as f64
        }

        fn vector(&mut self, half_width: f64) -> Vector3<f64> {
            Vector3::from_fn(|_, _| self.uniform(-half_width, half_width))
        }
    }

    fn brute_force(mesh: &TriangleMesh, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut closest: Option<Hit> = None;
        for (i, t) in mesh.triangles.iter().enumerate() {
            let corners = t.map(|k| mesh.positions[k as usize]);
            let limit = closest.map_or(t_max, |h| h.t);
            if let Some((t, u, v)) = intersect_triangle(ray, &corners, t_min, limit) {
                closest = Some(Hit {
                    t,
                    triangle: i as u32,
                    u,
                    v,
                });
            }
        }
        closest
    }

    fn triangle_soup(rng: &mut Rng, count: usize) -> TriangleMesh {
        let mut mesh = TriangleMesh::default();
        for i in 0..count {
            let centre = rng.vector(10.0);
            for _ in 0..3 {
                mesh.positions.push(Point3::from(centre + rng.vector(1.5)));
            }
            let base = 3 * i as u32;
            mesh.triangles.push([base, base + 1, base + 2]);
        }
        mesh
    }

    /// The unit icosphere, scaled to `radius`.
    fn icosphere(radius: f64, levels: usize) -> TriangleMesh {
        crate::mesh::icosphere(levels as u32).transformed(
            radius,
            &nalgebra::Rotation3::identity(),
            &Vector3::zeros(),
        )
    }

    fn assert_matches_brute_force(bvh: &MeshBvh, ray: &Ray, t_min: f64, t_max: f64) {
        let expected = brute_force(bvh.mesh(), ray, t_min, t_max);
        let got = bvh.intersect(ray, t_min, t_max);
        match (expected, got) {
            (None, None) => {}
            (Some(e), Some(g)) => {
                assert!((e.t - g.t).abs() <= 1e-9, "{ray:?}: t {} vs {}", e.t, g.t);
                if e.triangle != g.triangle {
                    // A tie on a shared edge: the BVH's triangle must be hit at the same t.
                    let only = TriangleMesh {
                        positions: bvh.mesh().positions.clone(),
                        triangles: vec![bvh.mesh().triangles[g.triangle as usize]],
                    };
                    let alone = brute_force(&only, ray, t_min, t_max).expect("tie is a hit");
                    assert!((alone.t - g.t).abs() <= 1e-9);
                } else {
                    assert!((e.u - g.u).abs() <= 1e-9 && (e.v - g.v).abs() <= 1e-9);
                }
            }
            (e, g) => panic!("{ray:?}: brute force {e:?}, BVH {g:?}"),
        }
        assert_eq!(
            bvh.occluded(ray, t_min, t_max),
            expected.is_some(),
            "{ray:?}"
        );
    }

    /// Random rays from around the mesh, a share of them with zeroed direction components
    /// (axis-parallel) to exercise the infinite inverse directions.
    fn random_rays(rng: &mut Rng, count: usize, spread: f64) -> Vec<Ray> {
        (0..count)
            .map(|i| {
                let mut direction = rng.vector(2.0);
                match i % 5 {
                    0 => direction.x = 0.0,
                    1 => {
                        direction.y = -0.0;
                        direction.z = 0.0;
                    }
                    _ => {}
                }
                Ray {
                    origin: Point3::from(rng.vector(spread)),
                    direction,
                }
            })
            .collect()
    }

    /// Leaves within the size limit and depth within the traversal stack.
    fn check_structure(bvh: &MeshBvh) {
        let mut pending = vec![(0_usize, 1_usize)];
        let mut leaf_triangles = 0;
        while let Some((i, depth)) = pending.pop() {
            assert!(depth <= STACK_SIZE);
            let node = bvh.nodes[i];
            if node.count > 0 {
                assert!(node.count as usize <= MAX_LEAF_SIZE);
                leaf_triangles += node.count as usize;
            } else if !bvh.corners.is_empty() {
                pending.push((node.first as usize, depth + 1));
                pending.push((node.first as usize + 1, depth + 1));
            }
        }
        assert_eq!(leaf_triangles, bvh.mesh().triangles.len());
    }

    #[test]
    fn is_send_and_sync() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<MeshBvh>();
    }

    #[test]
    fn triangle_soup_matches_brute_force() {
        let mut rng = Rng(1);
        let bvh = MeshBvh::build(triangle_soup(&mut rng, 600));
        check_structure(&bvh);
        for ray in random_rays(&mut rng, 4000, 15.0) {
            assert_matches_brute_force(&bvh, &ray, 0.0, f64::INFINITY);
        }
    }

    #[test]
    fn sphere_matches_brute_force() {
        let mut rng = Rng(2);
        let bvh = MeshBvh::build(icosphere(5.0, 3));
        check_structure(&bvh);
        let mut hits = 0;
        for ray in random_rays(&mut rng, 4000, 8.0) {
            assert_matches_brute_force(&bvh, &ray, 0.0, f64::INFINITY);
            hits += usize::from(bvh.intersect(&ray, 0.0, f64::INFINITY).is_some());
        }
        assert!(hits > 500, "only {hits} hits: the test rays miss too often");
        // Rays aimed at mesh vertices and along edges stress the shared-edge ties.
        let mesh = bvh.mesh().clone();
        for [a, b, _] in mesh.triangles.iter().take(200) {
            let target =
                nalgebra::center(&mesh.positions[*a as usize], &mesh.positions[*b as usize]);
            let ray = Ray {
                origin: Point3::new(0.1, -0.2, 0.3),
                direction: target - Point3::new(0.1, -0.2, 0.3),
            };
            assert_matches_brute_force(&bvh, &ray, 0.0, f64::INFINITY);
            assert!(bvh.intersect(&ray, 0.0, f64::INFINITY).is_some());
        }
    }

    #[test]
    fn rays_from_inside_a_closed_mesh_hit_it() {
        let radius = 5.0;
        let bvh = MeshBvh::build(icosphere(radius, 3));
        let mut rng = Rng(3);
        for _ in 0..2000 {
            let ray = Ray {
                origin: Point3::from(rng.vector(1.5)),
                direction: rng.vector(1.0),
            };
            let hit = bvh
                .intersect(&ray, 0.0, f64::INFINITY)
                .expect("a ray from inside hits the sphere");
            let point = ray.origin + ray.direction * hit.t;
            // Flat facets lie inside the sphere, by at most a few percent at this subdivision.
            assert!(point.coords.norm() <= radius + 1e-9);
            assert!(point.coords.norm() >= 0.95 * radius);
            // The hit point is where the barycentrics say.
            let [p0, p1, p2] = bvh.mesh().triangles[hit.triangle as usize]
                .map(|i| bvh.mesh().positions[i as usize]);
            let from_uv = p0.coords * (1.0 - hit.u - hit.v) + p1.coords * hit.u + p2.coords * hit.v;
            assert!((from_uv - point.coords).norm() < 1e-9);
            // Seen from inside, the outward winding faces away: no back-face culling.
            assert!(
                bvh.mesh()
                    .face_normal(hit.triangle as usize)
                    .dot(&ray.direction)
                    > 0.0
            );
            assert!(bvh.occluded(&ray, 0.0, f64::INFINITY));
        }
    }

    #[test]
    fn rays_that_miss() {
        let bvh = MeshBvh::build(icosphere(5.0, 2));
        let away = [
            Ray {
                origin: Point3::new(10.0, 0.0, 0.0),
                direction: Vector3::new(1.0, 0.0, 0.0),
            },
            Ray {
                origin: Point3::new(0.0, 6.0, 0.0),
                direction: Vector3::new(1.0, 0.0, 0.0),
            },
            Ray {
                origin: Point3::new(-20.0, -20.0, -20.0),
                direction: Vector3::new(-1.0, 0.5, 0.25),
            },
            // Passes beside the sphere though through its bounding box's corner region.
            Ray {
                origin: Point3::new(4.9, 4.9, -20.0),
                direction: Vector3::new(0.0, 0.0, 3.0),
            },
        ];
        for ray in away {
            assert_eq!(bvh.intersect(&ray, 0.0, f64::INFINITY), None, "{ray:?}");
            assert!(!bvh.occluded(&ray, 0.0, f64::INFINITY));
        }
        let zero = Ray {
            origin: Point3::new(0.0, 0.0, -20.0),
            direction: Vector3::zeros(),
        };
        assert_eq!(bvh.intersect(&zero, 0.0, f64::INFINITY), None);
    }

    #[test]
    fn interval_is_respected() {
        let radius = 5.0;
        let bvh = MeshBvh::build(icosphere(radius, 3));
        // Along +z through the centre, direction of length 2: the sphere is met at t = 7.5
        // and t = 12.5; the facets, being inside it, a little later and earlier.
        let ray = Ray {
            origin: Point3::new(0.01, 0.02, -20.0),
            direction: Vector3::new(0.0, 0.0, 2.0),
        };
        let entry = bvh.intersect(&ray, 0.0, f64::INFINITY).expect("enters");
        let exit = bvh.intersect(&ray, entry.t, f64::INFINITY).expect("leaves");
        assert!(entry.t >= 7.5 - 1e-9 && entry.t < 8.0, "{}", entry.t);
        assert!(exit.t > 12.0 && exit.t <= 12.5 + 1e-9, "{}", exit.t);
        assert_eq!(bvh.intersect(&ray, 0.0, entry.t), None);
        assert!(!bvh.occluded(&ray, 0.0, entry.t));
        assert_eq!(bvh.intersect(&ray, entry.t, exit.t), None);
        assert!(!bvh.occluded(&ray, entry.t, exit.t));
        assert_eq!(bvh.intersect(&ray, 0.0, entry.t + 1e-6), Some(entry));
        assert!(bvh.occluded(&ray, entry.t + 1e-6, exit.t + 1e-6));
        assert_eq!(bvh.intersect(&ray, exit.t, f64::INFINITY), None);
        // Random intervals against brute force.
        let mut rng = Rng(4);
        for ray in random_rays(&mut rng, 1000, 8.0) {
            let a = rng.uniform(0.0, 10.0);
            let b = a + rng.uniform(0.0, 10.0);
            assert_matches_brute_force(&bvh, &ray, a, b);
        }
    }

    #[test]
    fn degenerate_inputs() {
        let empty = MeshBvh::build(TriangleMesh::default());
        let ray = Ray {
            origin: Point3::origin(),
            direction: Vector3::x(),
        };
        assert_eq!(empty.intersect(&ray, 0.0, f64::INFINITY), None);
        assert!(!empty.occluded(&ray, 0.0, f64::INFINITY));

        // Many copies of one triangle: all centroids coincide, so SAH cannot split.
        let mut copies = TriangleMesh {
            positions: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
            ],
            triangles: vec![[0, 1, 2]; 100],
        };
        // And an axis-aligned (flat-box) triangle plus a zero-area one.
        copies.positions.push(Point3::new(0.0, 0.0, 2.0));
        copies.positions.push(Point3::new(1.0, 0.0, 2.0));
        copies.triangles.push([0, 1, 3]);
        copies.triangles.push([0, 1, 4]);
        let bvh = MeshBvh::build(copies);
        check_structure(&bvh);
        let down = Ray {
            origin: Point3::new(0.2, 0.2, 5.0),
            direction: Vector3::new(0.0, 0.0, -1.0),
        };
        let hit = bvh
            .intersect(&down, 0.0, f64::INFINITY)
            .expect("hits a copy");
        assert!((hit.t - 5.0).abs() < 1e-12 && hit.triangle < 100);
        // In the plane y = 0 of the vertical triangle, along it: grazes, checked against
        // brute force rather than a fixed answer.
        let grazing = Ray {
            origin: Point3::new(0.2, 0.0, -1.0),
            direction: Vector3::new(0.0, 0.0, 1.0),
        };
        assert_matches_brute_force(&bvh, &grazing, 0.0, f64::INFINITY);
        let across = Ray {
            origin: Point3::new(0.2, -1.0, 0.5),
            direction: Vector3::new(0.0, 1.0, 0.0),
        };
        assert_matches_brute_force(&bvh, &across, 0.0, f64::INFINITY);
        assert!(bvh.intersect(&across, 0.0, f64::INFINITY).is_some());
    }

    #[test]
    fn bunny_matches_brute_force() {
        let path = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/data/meshes/stanford-bunny.obj"
        ));
        if !path.exists() {
            println!("skipping: ../shared/data/meshes not found");
            return;
        }
        let mesh = TriangleMesh::load(path).unwrap();
        let (lo, hi) = mesh.bounds();
        let centre = nalgebra::center(&lo, &hi);
        let extent = (hi - lo).norm();
        let bvh = MeshBvh::build(mesh);
        check_structure(&bvh);
        let mut rng = Rng(5);
        for _ in 0..200 {
            // Aimed at points inside the bounding box, so most rays hit.
            let origin = centre + rng.vector(extent);
            let target = centre + rng.vector(extent / 4.0);
            let ray = Ray {
                origin,
                direction: target - origin,
            };
            assert_matches_brute_force(&bvh, &ray, 0.0, f64::INFINITY);
        }
    }
}
