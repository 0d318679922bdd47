//! Robust statistics the procedures share: medians.
//!
//! Two kinds, on purpose: [`median`] averages the middle two of an even count (the textbook
//! median; the light calibration's levels and noise figures), while [`upper_median`] takes the
//! element of rank n/2 (the upper of the middle two), which the threshold and outlier tests of
//! the camera and radiometric calibrations were tuned with. Both are NaN when empty.

/// Median (mean of the middle two for even lengths); NaN when empty.
pub fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let middle = values.len() / 2;
    let odd = values.len() % 2 == 1;
    let (below, &mut upper, _) = values.select_nth_unstable_by(middle, f64::total_cmp);
    if odd {
        return upper;
    }
    let lower = below.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    0.5 * (lower + upper)
}

/// [`median`] of `f32` values (image math stays in `f32`).
pub fn median_f32(mut values: Vec<f32>) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let middle = values.len() / 2;
    let odd = values.len() % 2 == 1;
    let (below, &mut upper, _) = values.select_nth_unstable_by(middle, f32::total_cmp);
    if odd {
        return upper;
    }
    let lower = below.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    0.5 * (lower + upper)
}

/// The element of rank n/2 in `f64::total_cmp` order (reordering `values`): the median for odd lengths, the upper
/// of the middle two for even ones; NaN when empty.
pub fn upper_median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let middle = values.len() / 2;
    *values.select_nth_unstable_by(middle, f64::total_cmp).1
}

/// [`upper_median`] of `f32` values (the reconstruction's priors use it in their per-pixel
/// robust fits, hence in place).
pub fn upper_median_f32(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let middle = values.len() / 2;
    *values.select_nth_unstable_by(middle, f32::total_cmp).1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_medians_differ_only_for_even_counts_and_are_nan_when_empty() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(upper_median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(upper_median(&mut [4.0, 1.0, 3.0, 2.0]), 3.0);
        assert_eq!(median_f32(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(upper_median_f32(&mut [4.0, 1.0, 3.0, 2.0]), 3.0);
        assert!(median(Vec::new()).is_nan() && upper_median(&mut []).is_nan());
        assert!(median_f32(Vec::new()).is_nan() && upper_median_f32(&mut []).is_nan());
    }
}
