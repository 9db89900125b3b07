//! MetaWorld's reward shaping primitives (`reward_utils.tolerance` with the long-tail sigmoid, and the
//! Hamacher t-norm product).

/// `tolerance(x, bounds=(lower, upper), margin, sigmoid="long_tail", value_at_margin=0.1)`.
///
/// 1 inside `[lower, upper]`; outside, `1 / ((d * 3)^2 + 1)` with `d` the distance to the nearest bound
/// divided by `margin` (so 0.1 at one margin away). A zero margin gives 0 outside the bounds.
pub fn tolerance(x: f64, lower: f64, upper: f64, margin: f64) -> f64 {
    debug_assert!(lower <= upper && margin >= 0.0);
    let in_bounds = lower <= x && x <= upper;
    if in_bounds {
        return 1.0;
    }
    if margin == 0.0 {
        return 0.0;
    }
    let d = if x < lower { lower - x } else { x - upper } / margin;
    // scale = sqrt(1 / value_at_margin - 1) = sqrt(9) = 3
    let scaled = d * 3.0;
    1.0 / (scaled * scaled + 1.0)
}

/// Hamacher product `ab / (a + b - ab)`, 0 when the denominator is 0. Inputs in `[0, 1]`.
pub fn hamacher_product(a: f64, b: f64) -> f64 {
    let denominator = a + b - a * b;
    if denominator > 0.0 {
        a * b / denominator
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_is_one_inside_and_point_one_at_the_margin() {
        assert_eq!(tolerance(0.01, 0.0, 0.02, 0.2), 1.0);
        assert_eq!(tolerance(0.0, 0.0, 0.02, 0.2), 1.0);
        assert!((tolerance(0.22, 0.0, 0.02, 0.2) - 0.1).abs() < 1e-12);
        assert!((tolerance(-0.2, 0.0, 0.02, 0.2) - 0.1).abs() < 1e-12);
        // half a margin away: 1 / (1.5^2 + 1)
        assert!((tolerance(0.12, 0.0, 0.02, 0.2) - 1.0 / 3.25).abs() < 1e-12);
        assert_eq!(tolerance(0.5, 0.0, 0.02, 0.0), 0.0);
    }

    #[test]
    fn tolerance_decreases_away_from_bounds() {
        let a = tolerance(0.1, 0.0, 0.02, 0.2);
        let b = tolerance(0.3, 0.0, 0.02, 0.2);
        assert!(a > b && b > 0.0);
    }

    #[test]
    fn hamacher_product_matches_definition() {
        assert_eq!(hamacher_product(0.0, 0.0), 0.0);
        assert_eq!(hamacher_product(1.0, 1.0), 1.0);
        assert_eq!(hamacher_product(1.0, 0.3), 0.3);
        let (a, b) = (0.5, 0.4);
        assert!((hamacher_product(a, b) - 0.2 / 0.7).abs() < 1e-15);
    }
}
