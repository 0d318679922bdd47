//! Evaluation of a reconstructed mesh against a ground-truth mesh, by the protocol of DESIGN.md
//! (so numbers compare with the DiLiGenT-MV literature):
//!
//! - every view casts a ray through each in-mask pixel (every `stride`-th pixel along both axes);
//!   the nearest hit on each mesh gives two point sets, the reconstructed and the ground-truth
//!   one;
//! - accuracy = mean distance from the reconstructed points to the ground-truth *surface*,
//!   completeness = mean distance from the ground-truth points to the reconstructed surface, and
//!   Chamfer = their mean. Distances go to the other mesh's surface (exact point–triangle
//!   distance) rather than to its ray-hit point set, so the figure does not carry a floor of half
//!   a pixel footprint from the sampling;
//! - F-score at τ: precision = share of reconstructed points within τ of the ground truth, recall
//!   = share of ground-truth points within τ of the reconstruction, F = 2PR/(P+R);
//! - normal error = mean angle between the two meshes' normals at the pixels where both are hit
//!   (interpolated vertex normals, each turned to face the camera so a mesh's winding does not
//!   matter), per view and over all such pixels.
//!
//! Both meshes and the views are in one world frame (the dataset's). Millimetres and degrees.

use crate::mesh::MaskedView;
use anyhow::{Result, bail};
use formats::bvh::{MeshBvh, Ray};
use formats::mesh::TriangleMesh;
use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;
use serde_json::{Map, Value, json};

/// The thresholds every evaluation reports besides the requested one, mm (DESIGN.md).
pub const STANDARD_TAUS_MM: [f64; 3] = [0.5, 1.0, 2.0];

/// Triangles per leaf of the closest-point hierarchy.
const LEAF_TRIANGLES: usize = 4;

/// How the evaluation samples and thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Use every `stride`-th pixel along x and y (1: every pixel).
    pub stride: usize,
    /// F-score thresholds, mm.
    pub taus_mm: Vec<f64>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            stride: 1,
            taus_mm: STANDARD_TAUS_MM.to_vec(),
        }
    }
}

/// Precision, recall and F-score at one threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FScore {
    /// The threshold τ, mm.
    pub tau_mm: f64,
    /// Share of reconstructed points within τ of the ground-truth surface.
    pub precision: f64,
    /// Share of ground-truth points within τ of the reconstructed surface.
    pub recall: f64,
    /// 2PR / (P + R); 0 when both are 0.
    pub fscore: f64,
}

/// Per-view figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewEvaluation {
    /// Rays cast (in-mask pixels at the stride).
    pub rays: usize,
    /// Rays that hit the reconstructed mesh.
    pub reconstructed_hits: usize,
    /// Rays that hit the ground-truth mesh.
    pub ground_truth_hits: usize,
    /// Mean normal angle where both are hit, degrees (`None` where no ray hits both).
    pub normal_error_deg: Option<f64>,
}

/// The evaluation's results.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// Mean distance reconstructed → ground truth, mm.
    pub accuracy_mm: f64,
    /// Mean distance ground truth → reconstructed, mm.
    pub completeness_mm: f64,
    /// (accuracy + completeness) / 2, mm.
    pub chamfer_mm: f64,
    /// One per threshold, in the order of [`EvalOptions::taus_mm`] (deduplicated).
    pub fscores: Vec<FScore>,
    /// Mean normal angle over every pixel where both meshes are hit, degrees.
    pub normal_error_deg: Option<f64>,
    /// Per view, in the views' order.
    pub views: Vec<ViewEvaluation>,
    /// The pixel stride used.
    pub stride: usize,
}

impl Evaluation {
    /// The F-score entry at `tau_mm`, if it was computed.
    pub fn fscore_at(&self, tau_mm: f64) -> Option<&FScore> {
        self.fscores.iter().find(|f| f.tau_mm == tau_mm)
    }

    /// Total reconstructed and ground-truth points.
    pub fn point_counts(&self) -> (usize, usize) {
        self.views.iter().fold((0, 0), |(r, g), v| {
            (r + v.reconstructed_hits, g + v.ground_truth_hits)
        })
    }

    /// The results as `metrics.json`'s `evaluation` block: `chamfer_mm`, `accuracy_mm`,
    /// `completeness_mm`, `fscore` / `precision` / `recall` keyed by τ in mm as written by
    /// Rust's float formatting ("0.5", "1", "2"), `normal_error_deg`, `points`, `stride` and
    /// `views` (per view: rays, hits, normal error).
    pub fn to_json(&self) -> Value {
        let keyed = |value: fn(&FScore) -> f64| -> Value {
            let map: Map<String, Value> = self
                .fscores
                .iter()
                .map(|f| (format!("{}", f.tau_mm), json!(value(f))))
                .collect();
            Value::Object(map)
        };
        let (reconstructed, ground_truth) = self.point_counts();
        json!({
            "chamfer_mm": self.chamfer_mm,
            "accuracy_mm": self.accuracy_mm,
            "completeness_mm": self.completeness_mm,
            "fscore": keyed(|f| f.fscore),
            "precision": keyed(|f| f.precision),
            "recall": keyed(|f| f.recall),
            "normal_error_deg": self.normal_error_deg,
            "points": {"reconstructed": reconstructed, "ground_truth": ground_truth},
            "stride": self.stride,
            "views": self.views.iter().enumerate().map(|(i, v)| json!({
                "view": i,
                "rays": v.rays,
                "reconstructed_hits": v.reconstructed_hits,
                "ground_truth_hits": v.ground_truth_hits,
                "normal_error_deg": v.normal_error_deg,
            })).collect::<Vec<_>>(),
        })
    }
}

/// A mesh prepared for ray casting: its BVH and interpolated vertex normals.
struct RayTarget {
    bvh: MeshBvh,
    vertex_normals: Vec<Vector3<f64>>,
}

/// Where a pixel's ray meets a mesh.
#[derive(Debug, Clone, Copy)]
struct SurfaceHit {
    point: Point3<f64>,
    /// Unit normal facing the camera.
    normal: Vector3<f64>,
}

impl RayTarget {
    fn new(mesh: &TriangleMesh) -> Self {
        Self {
            vertex_normals: mesh.vertex_normals(),
            bvh: MeshBvh::build(mesh.clone()),
        }
    }

    fn cast(&self, origin: &Point3<f64>, direction: &Vector3<f64>) -> Option<SurfaceHit> {
        let ray = Ray {
            origin: *origin,
            direction: *direction,
        };
        let hit = self.bvh.intersect(&ray, 0.0, f64::INFINITY)?;
        let mesh = self.bvh.mesh();
        let [a, b, c] = mesh.triangles[hit.triangle as usize].map(|i| i as usize);
        let interpolated = self.vertex_normals[a] * (1.0 - hit.u - hit.v)
            + self.vertex_normals[b] * hit.u
            + self.vertex_normals[c] * hit.v;
        let normal = interpolated
            .try_normalize(1e-12)
            .unwrap_or_else(|| mesh.face_normal(hit.triangle as usize));
        let normal = if normal.dot(direction) > 0.0 {
            -normal
        } else {
            normal
        };
        Some(SurfaceHit {
            point: origin + direction * hit.t,
            normal,
        })
    }
}

/// Evaluates `reconstructed` against `ground_truth` through the views' in-mask pixels (see the
/// module documentation). Fails when either mesh is hit by no ray (a mesh in another frame).
pub fn evaluate(
    reconstructed: &TriangleMesh,
    ground_truth: &TriangleMesh,
    views: &[MaskedView],
    options: &EvalOptions,
) -> Result<Evaluation> {
    if options.stride == 0 {
        bail!("the pixel stride must be at least 1");
    }
    if views.is_empty() {
        bail!("no views to cast rays from");
    }
    if let Some(tau) = options
        .taus_mm
        .iter()
        .find(|t| !(t.is_finite() && **t > 0.0))
    {
        bail!("F-score threshold {tau} mm is not a positive length");
    }
    let reconstructed_target = RayTarget::new(reconstructed);
    let ground_truth_target = RayTarget::new(ground_truth);
    let reconstructed_surface = SurfaceIndex::build(reconstructed);
    let ground_truth_surface = SurfaceIndex::build(ground_truth);

    let mut reconstructed_points = Vec::new();
    let mut ground_truth_points = Vec::new();
    let mut view_results = Vec::with_capacity(views.len());
    let (mut angle_sum, mut angle_count) = (0.0, 0usize);
    for view in views {
        let (w, h) = (view.camera.width as usize, view.camera.height as usize);
        let pixels: Vec<(usize, usize)> = (0..h)
            .step_by(options.stride)
            .flat_map(|y| (0..w).step_by(options.stride).map(move |x| (x, y)))
            .filter(|&(x, y)| view.mask[y * w + x])
            .collect();
        let hits: Vec<(Option<SurfaceHit>, Option<SurfaceHit>)> = pixels
            .par_iter()
            .map(|&(x, y)| {
                let (origin, direction) = view.ray_in_world(&Point2::new(x as f64, y as f64));
                (
                    reconstructed_target.cast(&origin, &direction),
                    ground_truth_target.cast(&origin, &direction),
                )
            })
            .collect();
        let (mut view_sum, mut view_count) = (0.0, 0usize);
        let mut result = ViewEvaluation {
            rays: pixels.len(),
            reconstructed_hits: 0,
            ground_truth_hits: 0,
            normal_error_deg: None,
        };
        for (rec, gt) in &hits {
            if let Some(r) = rec {
                reconstructed_points.push(r.point);
                result.reconstructed_hits += 1;
            }
            if let Some(g) = gt {
                ground_truth_points.push(g.point);
                result.ground_truth_hits += 1;
            }
            if let (Some(r), Some(g)) = (rec, gt) {
                view_sum += r.normal.dot(&g.normal).clamp(-1.0, 1.0).acos().to_degrees();
                view_count += 1;
            }
        }
        if view_count > 0 {
            result.normal_error_deg = Some(view_sum / view_count as f64);
        }
        angle_sum += view_sum;
        angle_count += view_count;
        view_results.push(result);
    }
    let rays: usize = view_results.iter().map(|v| v.rays).sum();
    if ground_truth_points.is_empty() {
        bail!(
            "none of the {rays} rays through the views' in-mask pixels hits the ground-truth \
             mesh: is it in the dataset's world frame?"
        );
    }
    if reconstructed_points.is_empty() {
        bail!(
            "none of the {rays} rays through the views' in-mask pixels hits the reconstructed \
             mesh: is it in the dataset's world frame?"
        );
    }
    let distances = |points: &[Point3<f64>], surface: &SurfaceIndex| -> Vec<f64> {
        points
            .par_iter()
            .map(|p| surface.distance(p).unwrap_or(f64::INFINITY))
            .collect()
    };
    let to_ground_truth = distances(&reconstructed_points, &ground_truth_surface);
    let to_reconstructed = distances(&ground_truth_points, &reconstructed_surface);
    let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len() as f64;
    let accuracy_mm = mean(&to_ground_truth);
    let completeness_mm = mean(&to_reconstructed);
    let fscores = fscores(&to_ground_truth, &to_reconstructed, &options.taus_mm);
    Ok(Evaluation {
        accuracy_mm,
        completeness_mm,
        chamfer_mm: (accuracy_mm + completeness_mm) / 2.0,
        fscores,
        normal_error_deg: (angle_count > 0).then(|| angle_sum / angle_count as f64),
        views: view_results,
        stride: options.stride,
    })
}

/// Precision, recall and F-score at every distinct threshold of `taus_mm`, from the distances
/// of the reconstructed points to the ground truth and back.
fn fscores(to_ground_truth: &[f64], to_reconstructed: &[f64], taus_mm: &[f64]) -> Vec<FScore> {
    let share_within =
        |d: &[f64], tau: f64| d.iter().filter(|&&x| x < tau).count() as f64 / d.len() as f64;
    let mut taus: Vec<f64> = Vec::new();
    for &tau in taus_mm {
        if !taus.contains(&tau) {
            taus.push(tau);
        }
    }
    taus.iter()
        .map(|&tau_mm| {
            let precision = share_within(to_ground_truth, tau_mm);
            let recall = share_within(to_reconstructed, tau_mm);
            let fscore = if precision + recall > 0.0 {
                2.0 * precision * recall / (precision + recall)
            } else {
                0.0
            };
            FScore {
                tau_mm,
                precision,
                recall,
                fscore,
            }
        })
        .collect()
}

/// A node of the closest-point hierarchy: a leaf holds `count` triangles from `first`; an inner
/// node (`count` 0) has its children at `first` and `first + 1`.
#[derive(Debug, Clone, Copy)]
struct BoxNode {
    min: Point3<f64>,
    max: Point3<f64>,
    first: u32,
    count: u32,
}

impl BoxNode {
    fn distance_squared(&self, p: &Point3<f64>) -> f64 {
        (0..3)
            .map(|a| {
                let d = (self.min[a] - p[a]).max(p[a] - self.max[a]).max(0.0);
                d * d
            })
            .sum()
    }
}

/// A triangle mesh's surface prepared for nearest-point queries: a median-split box hierarchy
/// over its non-degenerate triangles.
#[derive(Debug, Clone)]
pub struct SurfaceIndex {
    nodes: Vec<BoxNode>,
    triangles: Vec<[Point3<f64>; 3]>,
}

impl SurfaceIndex {
    /// Builds the hierarchy. Zero-area triangles are left out: the nearest point on one lies on
    /// its neighbours' edges anyway.
    pub fn build(mesh: &TriangleMesh) -> Self {
        let mut triangles: Vec<[Point3<f64>; 3]> = mesh
            .triangles
            .iter()
            .map(|t| t.map(|i| mesh.positions[i as usize]))
            .filter(|[a, b, c]| (b - a).cross(&(c - a)).norm_squared() > 0.0)
            .collect();
        let mut nodes = Vec::new();
        if triangles.is_empty() {
            return Self { nodes, triangles };
        }
        nodes.push(BoxNode {
            min: Point3::origin(),
            max: Point3::origin(),
            first: 0,
            count: 0,
        });
        let centroid = |t: &[Point3<f64>; 3]| (t[0].coords + t[1].coords + t[2].coords) / 3.0;
        let mut tasks = vec![(0usize, 0usize, triangles.len())];
        while let Some((node, start, end)) = tasks.pop() {
            let slice = &mut triangles[start..end];
            let (mut lo, mut hi) = (slice[0][0], slice[0][0]);
            let (mut clo, mut chi) = (centroid(&slice[0]), centroid(&slice[0]));
            for t in slice.iter() {
                for p in t {
                    lo = lo.inf(p);
                    hi = hi.sup(p);
                }
                let c = centroid(t);
                clo = clo.inf(&c);
                chi = chi.sup(&c);
            }
            nodes[node].min = lo;
            nodes[node].max = hi;
            if slice.len() <= LEAF_TRIANGLES {
                nodes[node].first = start as u32;
                nodes[node].count = slice.len() as u32;
                continue;
            }
            let axis = (chi - clo).imax();
            let mid = slice.len() / 2;
            slice.select_nth_unstable_by(mid, |a, b| {
                centroid(a)[axis].total_cmp(&centroid(b)[axis])
            });
            let left = nodes.len();
            nodes[node].first = left as u32;
            nodes.extend([nodes[node]; 2]);
            tasks.push((left, start, start + mid));
            tasks.push((left + 1, start + mid, end));
        }
        Self { nodes, triangles }
    }

    /// The nearest point of the surface to `p` and its distance, mm; `None` for an empty
    /// surface.
    pub fn closest_point(&self, p: &Point3<f64>) -> Option<(Point3<f64>, f64)> {
        let root = self.nodes.first()?;
        let mut best: Option<(Point3<f64>, f64)> = None;
        let mut best_squared = f64::INFINITY;
        let mut stack = vec![(0u32, root.distance_squared(p))];
        while let Some((index, box_squared)) = stack.pop() {
            if box_squared >= best_squared {
                continue;
            }
            let node = &self.nodes[index as usize];
            if node.count > 0 {
                let range = node.first as usize..(node.first + node.count) as usize;
                for [a, b, c] in &self.triangles[range] {
                    let q = closest_point_on_triangle(p, a, b, c);
                    let d = (q - p).norm_squared();
                    if d < best_squared {
                        best_squared = d;
                        best = Some((q, d));
                    }
                }
                continue;
            }
            let children = [node.first, node.first + 1]
                .map(|c| (c, self.nodes[c as usize].distance_squared(p)));
            // Nearer child last, so it is popped first and tightens the bound early.
            let (near, far) = if children[0].1 <= children[1].1 {
                (children[0], children[1])
            } else {
                (children[1], children[0])
            };
            stack.push(far);
            stack.push(near);
        }
        best.map(|(q, d)| (q, d.sqrt()))
    }

    /// Distance from `p` to the surface, mm; `None` for an empty surface.
    pub fn distance(&self, p: &Point3<f64>) -> Option<f64> {
        self.closest_point(p).map(|(_, d)| d)
    }
}

/// The point of triangle abc nearest to p (Ericson, *Real-Time Collision Detection*, 5.1.5:
/// Voronoi regions of the vertices, then the edges, else the face).
fn closest_point_on_triangle(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> Point3<f64> {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denominator = 1.0 / (va + vb + vc);
    a + ab * (vb * denominator) + ac * (vc * denominator)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_force_distance(mesh: &TriangleMesh, p: &Point3<f64>) -> f64 {
        mesh.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
                (closest_point_on_triangle(p, &a, &b, &c) - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn closest_point_on_triangle_covers_every_region() {
        let (a, b, c) = (
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(2.0, 0.0, 0.0),
            Point3::new(0.0, 2.0, 0.0),
        );
        let cases = [
            (Point3::new(0.5, 0.5, 3.0), Point3::new(0.5, 0.5, 0.0)),
            (Point3::new(-1.0, -1.0, 0.0), a),
            (Point3::new(3.0, -0.5, 1.0), b),
            (Point3::new(-0.5, 3.0, 0.0), c),
            (Point3::new(1.0, -2.0, 0.0), Point3::new(1.0, 0.0, 0.0)),
            (Point3::new(-2.0, 1.0, 1.0), Point3::new(0.0, 1.0, 0.0)),
            (Point3::new(2.0, 2.0, 0.0), Point3::new(1.0, 1.0, 0.0)),
        ];
        for (p, expected) in cases {
            let q = closest_point_on_triangle(&p, &a, &b, &c);
            assert!(
                (q - expected).norm() < 1e-12,
                "{p:?} → {q:?}, expected {expected:?}"
            );
        }
    }

    #[test]
    fn surface_index_agrees_with_brute_force() {
        // A bumpy height field of 2·12·12 triangles.
        let n = 13;
        let positions: Vec<Point3<f64>> = (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f64, (i / n) as f64);
                Point3::new(x, y, (x * 0.7).sin() * (y * 0.4).cos())
            })
            .collect();
        let mut triangles = Vec::new();
        for y in 0..n - 1 {
            for x in 0..n - 1 {
                let i = (y * n + x) as u32;
                triangles.push([i, i + 1, i + n as u32 + 1]);
                triangles.push([i, i + n as u32 + 1, i + n as u32]);
            }
        }
        let mesh = TriangleMesh {
            positions,
            triangles,
        };
        let index = SurfaceIndex::build(&mesh);
        for k in 0..200 {
            let t = k as f64;
            let p = Point3::new(
                (t * 0.37).sin() * 8.0 + 6.0,
                (t * 0.91).cos() * 8.0 + 6.0,
                (t * 0.13).sin() * 4.0,
            );
            let fast = index.distance(&p).unwrap();
            let slow = brute_force_distance(&mesh, &p);
            assert!((fast - slow).abs() < 1e-12, "{p:?}: {fast} vs {slow}");
        }
        assert!(
            SurfaceIndex::build(&TriangleMesh::default())
                .distance(&Point3::origin())
                .is_none()
        );
    }
}
