//! Operations on binary masks (row-major `bool` images) that the priors and the ray sampler
//! share.

/// `mask` dilated by a square of half-width `radius` pixels, clipped at the image's border
/// (separably: rows, then columns).
pub fn dilate_square(mask: &[bool], width: usize, height: usize, radius: usize) -> Vec<bool> {
    let mut rows = vec![false; mask.len()];
    for y in 0..height {
        for x in 0..width {
            let (lo, hi) = (x.saturating_sub(radius), (x + radius).min(width - 1));
            rows[y * width + x] = (lo..=hi).any(|k| mask[y * width + k]);
        }
    }
    let mut out = vec![false; mask.len()];
    for y in 0..height {
        let (lo, hi) = (y.saturating_sub(radius), (y + radius).min(height - 1));
        for x in 0..width {
            out[y * width + x] = (lo..=hi).any(|k| rows[k * width + x]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dilation_grows_by_its_radius_and_stops_at_the_border() {
        let (width, height) = (7, 5);
        let mut mask = vec![false; width * height];
        mask[2 * width + 3] = true;
        mask[0] = true;
        let grown = dilate_square(&mask, width, height, 1);
        let count = grown.iter().filter(|&&m| m).count();
        // The centre pixel's 3×3 and the corner's clipped 2×2.
        assert_eq!(count, 9 + 4);
        assert!(grown[width + 2] && grown[3 * width + 4] && !grown[4 * width + 3]);
        assert_eq!(dilate_square(&mask, width, height, 0), mask);
        assert!(dilate_square(&mask, width, height, 10).iter().all(|&m| m));
    }
}
