//! The statistics of `qpa report`, as pure functions: mean, sample standard deviation, and the 95%
//! confidence interval of a mean from Student's t distribution (exact for integer degrees of freedom,
//! not the normal approximation: with 5 or 10 seeds the normal 1.96 would understate the band by 10–40%).

/// Arithmetic mean; NaN for an empty slice.
pub fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Sample standard deviation (divisor n − 1, as numpy's `std(ddof=1)`); 0 for a single value, NaN for none.
pub fn sample_std(xs: &[f64]) -> f64 {
    match xs.len() {
        0 => f64::NAN,
        1 => 0.0,
        n => {
            let m = mean(xs);
            (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        }
    }
}

/// P(|T| < t) for Student's t with `df` ≥ 1 degrees of freedom, t ≥ 0: the finite series of Abramowitz &
/// Stegun 26.7.3 (odd df) and 26.7.4 (even df) in θ = atan(t/√df).
pub fn t_two_sided_mass(t: f64, df: u32) -> f64 {
    assert!(df >= 1, "Student's t needs at least one degree of freedom");
    let theta = (t / (df as f64).sqrt()).atan();
    let (s, c2) = (theta.sin(), theta.cos().powi(2));
    if df % 2 == 1 {
        // (2/π)[θ + sinθ cosθ (1 + (2/3)cos²θ + (2·4)/(3·5)cos⁴θ + … up to cos^(df−3)θ)]
        let mut sum = 0.0;
        if df > 1 {
            let (mut term, mut k) = (1.0, 1u32);
            sum = term;
            while k + 2 < df {
                term *= c2 * (k + 1) as f64 / (k + 2) as f64;
                sum += term;
                k += 2;
            }
            sum *= s * theta.cos();
        }
        2.0 / std::f64::consts::PI * (theta + sum)
    } else {
        // sinθ (1 + (1/2)cos²θ + (1·3)/(2·4)cos⁴θ + … up to cos^(df−2)θ)
        let (mut term, mut sum, mut k) = (1.0, 1.0, 1u32);
        while k + 1 < df {
            term *= c2 * k as f64 / (k + 1) as f64;
            sum += term;
            k += 2;
        }
        s * sum
    }
}

/// The t with P(T ≤ t) = `p` for Student's t with `df` degrees of freedom, p in (0.5, 1), by bisection on
/// [`t_two_sided_mass`] to 1e-12 relative.
pub fn t_quantile(p: f64, df: u32) -> f64 {
    assert!(p > 0.5 && p < 1.0, "t_quantile takes p in (0.5, 1), got {p}");
    let mass = 2.0 * p - 1.0;
    let mut hi = 1.0;
    while t_two_sided_mass(hi, df) < mass {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    while hi - lo > 1e-12 * hi {
        let mid = 0.5 * (lo + hi);
        if t_two_sided_mass(mid, df) < mass { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Half-width of the 95% confidence interval of the mean of `xs`: t(0.975, n − 1) · s / √n. `None` with
/// fewer than two values (no spread to estimate).
pub fn ci95_half_width(xs: &[f64]) -> Option<f64> {
    let n = xs.len();
    if n < 2 {
        return None;
    }
    Some(t_quantile(0.975, (n - 1) as u32) * sample_std(xs) / (n as f64).sqrt())
}

/// The last `k` values of `xs` (all of them when there are fewer).
pub fn last_k(xs: &[f64], k: usize) -> &[f64] {
    &xs[xs.len().saturating_sub(k)..]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    #[test]
    fn mean_and_sample_std_of_a_hand_worked_set() {
        // 2, 4, 4, 4, 5, 5, 7, 9: mean 40/8 = 5; squared deviations 9+1+1+1+0+0+4+16 = 32; 32/7 → s = 2.13809
        let xs = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
        close(mean(&xs), 5.0, 1e-12);
        close(sample_std(&xs), (32.0f64 / 7.0).sqrt(), 1e-12);
        assert_eq!(sample_std(&[3.0]), 0.0);
        assert!(sample_std(&[]).is_nan());
    }

    #[test]
    fn t_mass_matches_the_closed_forms_of_one_and_two_degrees_of_freedom() {
        // df = 1 (Cauchy): P(|T| < 1) = 2·atan(1)/π = 0.5. df = 2: P(|T| < t) = t / √(2 + t²).
        close(t_two_sided_mass(1.0, 1), 0.5, 1e-12);
        for t in [0.3, 1.0, 2.5, 10.0] {
            close(t_two_sided_mass(t, 2), t / (2.0 + t * t).sqrt(), 1e-12);
        }
        // df = 3: P(|T| < t) = (2/π)(θ + sinθ cosθ), θ = atan(t/√3); at t = 3, θ = π/3: 2/3 + √3/(2π).
        close(t_two_sided_mass(3.0, 3), 2.0 / 3.0 + 3f64.sqrt() / (2.0 * std::f64::consts::PI), 1e-12);
    }

    #[test]
    fn t_quantiles_match_the_printed_tables() {
        // df = 1: tan(0.95·π/2) = 12.7062; df = 2: t² = 0.9025·2/0.0975 → 4.30265; the rest from any t table.
        close(t_quantile(0.975, 1), (0.475 * std::f64::consts::PI).tan(), 1e-9);
        close(t_quantile(0.975, 2), (1.805f64 / 0.0975).sqrt(), 1e-9);
        close(t_quantile(0.975, 4), 2.7764, 1e-4);
        close(t_quantile(0.975, 9), 2.2622, 1e-4);
        close(t_quantile(0.975, 30), 2.0423, 1e-4);
        close(t_quantile(0.95, 9), 1.8331, 1e-4);
        // large df tends to the normal 1.95996
        close(t_quantile(0.975, 2000), 1.9612, 1e-3);
    }

    #[test]
    fn ci_half_width_is_t_times_the_standard_error() {
        // 1, 2, 3: mean 2, s = 1, n = 3 → 4.30265 · 1/√3 = 2.48414
        close(ci95_half_width(&[1.0, 2.0, 3.0]).unwrap(), 4.302653 / 3f64.sqrt(), 1e-5);
        assert_eq!(ci95_half_width(&[1.0]), None);
    }

    #[test]
    fn last_k_takes_the_tail_or_everything() {
        assert_eq!(last_k(&[1.0, 2.0, 3.0], 2), &[2.0, 3.0]);
        assert_eq!(last_k(&[1.0, 2.0], 10), &[1.0, 2.0]);
    }
}
