//! Plane projective geometry the procedures share: the homography between two point sets by
//! the normalised DLT (camera calibration's initial poses, the chessboard's grid prediction,
//! ArUco and ChArUco cell sampling), applying a projective map to a point, and the null vector
//! of a linear system that both the DLT and Zhang's closed form solve.

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Vector2, Vector3};

/// Similarity that moves points' centroid to 0 and their mean distance to √2 (Hartley).
fn normalising_transform(points: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    let n = points.len() as f64;
    let centroid = points.iter().map(|p| p.coords).sum::<Vector2<f64>>() / n;
    let mean_distance = points
        .iter()
        .map(|p| (p.coords - centroid).norm())
        .sum::<f64>()
        / n;
    if !(mean_distance.is_finite() && mean_distance > 0.0) {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean_distance;
    Some(Matrix3::new(
        s,
        0.0,
        -s * centroid.x,
        0.0,
        s,
        -s * centroid.y,
        0.0,
        0.0,
        1.0,
    ))
}

/// Homography `dst ~ H·src` by the normalised DLT (Hartley: both point sets moved to their
/// centroid and scaled to a mean distance of √2, then the right singular vector of the
/// smallest singular value); `None` with fewer than four point pairs, sets of different
/// lengths, or point sets that do not fix one (collinear or repeated points).
pub fn homography(src: &[Point2<f64>], dst: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    if src.len() < 4 || src.len() != dst.len() {
        return None;
    }
    let t_src = normalising_transform(src)?;
    let t_dst = normalising_transform(dst)?;
    let mut a = DMatrix::zeros(2 * src.len(), 9);
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        let s = t_src * s.coords.push(1.0);
        let d = t_dst * d.coords.push(1.0);
        let (x, y) = (s.x / s.z, s.y / s.z);
        let (u, v) = (d.x / d.z, d.y / d.z);
        let row = 2 * i;
        for (j, value) in [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u]
            .into_iter()
            .enumerate()
        {
            a[(row, j)] = value;
        }
        for (j, value) in [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]
            .into_iter()
            .enumerate()
        {
            a[(row + 1, j)] = value;
        }
    }
    let h = smallest_singular_vector(&a, HOMOGRAPHY_RANK_TOLERANCE)?;
    let normalised = Matrix3::from_row_slice(h.as_slice());
    let t_dst_inverse = t_dst.try_inverse()?;
    let homography = t_dst_inverse * normalised * t_src;
    homography
        .iter()
        .all(|v| v.is_finite())
        .then_some(homography)
}

/// A second null direction below this (relative to the largest singular value) means the
/// points fix no unique homography (all collinear, say).
const HOMOGRAPHY_RANK_TOLERANCE: f64 = 1e-10;

/// The right singular vector of the smallest singular value, or `None` if the second smallest
/// is also below `tolerance` × the largest (a null space of more than one dimension).
pub(crate) fn smallest_singular_vector(a: &DMatrix<f64>, tolerance: f64) -> Option<DVector<f64>> {
    let n = a.ncols();
    if a.nrows() < n - 1 {
        return None;
    }
    let svd = a.clone().svd(false, true);
    let v_t = svd.v_t?;
    let values = &svd.singular_values;
    if values.len() < n {
        // Fewer equations than unknowns: the missing singular values are zero, so the smallest
        // of those computed is the second-smallest overall.
        let smallest = values.min();
        return (smallest >= tolerance * values.max()).then(|| null_vector(&v_t))?;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| values[i].total_cmp(&values[j]));
    let largest = values[order[n - 1]];
    if !(largest.is_finite() && largest > 0.0) || values[order[1]] < tolerance * largest {
        return None;
    }
    Some(v_t.row(order[0]).transpose())
}

/// The unit vector orthogonal to every row of a (n−1) × n `v_t`: the missing null direction.
fn null_vector(v_t: &DMatrix<f64>) -> Option<DVector<f64>> {
    let n = v_t.ncols();
    let mut projector = DMatrix::<f64>::identity(n, n);
    for row in v_t.row_iter() {
        let r = row.transpose();
        projector -= &r * r.transpose();
    }
    // Any column of the projector onto the null space is along the null vector; take the largest.
    let best = (0..n).max_by(|&i, &j| {
        projector
            .column(i)
            .norm()
            .total_cmp(&projector.column(j).norm())
    })?;
    let column = projector.column(best).into_owned();
    let norm = column.norm();
    (norm > 0.0).then(|| column / norm)
}

/// [`homography`] for a view of a plane: `None` too where the fitted points do not all lie on
/// one side of the map's line at infinity, as a real view's do (a map that folds the plane
/// through infinity fits the points but predicts nothing).
pub fn view_homography(from: &[Point2<f64>], to: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    let map = homography(from, to)?;
    let sides: Vec<f64> = from
        .iter()
        .map(|g| (map * Vector3::new(g.x, g.y, 1.0)).z)
        .collect();
    let consistent = sides.iter().all(|&w| w > 0.0) || sides.iter().all(|&w| w < 0.0);
    consistent.then_some(map)
}

/// Applies a projective map to a point; `None` at or beyond the line at infinity.
pub fn apply(map: &Matrix3<f64>, point: Point2<f64>) -> Option<Point2<f64>> {
    let mapped = map * Vector3::new(point.x, point.y, 1.0);
    (mapped.z.abs() > 1e-12).then(|| Point2::new(mapped.x / mapped.z, mapped.y / mapped.z))
}
