//! Log-space arithmetic with defined edge cases.
//!
//! - `log_sum_exp(&[])` and a slice of only `-inf` give `-inf` (the log of 0).
//! - Any `NaN` input gives `Err`.
//! - Any `+inf` input gives `+inf` (an infinite mass stays infinite).
//! - Otherwise the result is `m + ln(sum exp(x - m))` with `m` the maximum,
//!   which neither overflows nor underflows for finite inputs.

/// A `NaN` reached a log-space reduction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("NaN in a log-space reduction")]
pub struct NanError;

/// `ln(sum_i exp(x_i))`, stably; see the module docs for the edge cases.
pub fn log_sum_exp(xs: &[f64]) -> Result<f64, NanError> {
    let mut m = f64::NEG_INFINITY;
    for &x in xs {
        if x.is_nan() {
            return Err(NanError);
        }
        if x > m {
            m = x;
        }
    }
    if m.is_infinite() {
        return Ok(m);
    }
    let s: f64 = xs.iter().map(|&x| (x - m).exp()).sum();
    Ok(m + s.ln())
}

/// `ln(exp(a) + exp(b))`, stably; `NaN` if either is `NaN`.
pub fn log_add_exp(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        return f64::NAN;
    }
    let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
    if hi.is_infinite() {
        return hi;
    }
    hi + (lo - hi).exp().ln_1p()
}

/// Normalises log-weights in place into probabilities (`exp(x - lse)`);
/// returns the log normaliser. All `-inf` leaves all probabilities 0.
pub fn softmax_in_place(xs: &mut [f64]) -> Result<f64, NanError> {
    let z = log_sum_exp(xs)?;
    if z == f64::NEG_INFINITY {
        xs.iter_mut().for_each(|x| *x = 0.0);
    } else if z == f64::INFINITY {
        let n = xs.iter().filter(|&&x| x == f64::INFINITY).count() as f64;
        xs.iter_mut()
            .for_each(|x| *x = if *x == f64::INFINITY { 1.0 / n } else { 0.0 });
    } else {
        xs.iter_mut().for_each(|x| *x = (*x - z).exp());
    }
    Ok(z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn edge_cases() {
        assert_eq!(log_sum_exp(&[]), Ok(f64::NEG_INFINITY));
        assert_eq!(log_sum_exp(&[f64::NEG_INFINITY; 3]), Ok(f64::NEG_INFINITY));
        assert_eq!(log_sum_exp(&[1.0, f64::INFINITY]), Ok(f64::INFINITY));
        assert_eq!(log_sum_exp(&[1.0, f64::NAN]), Err(NanError));
        assert!((log_sum_exp(&[1000.0, 1000.0]).unwrap() - (1000.0 + 2f64.ln())).abs() < 1e-12);
        assert!((log_sum_exp(&[-1000.0, -1000.0]).unwrap() - (-1000.0 + 2f64.ln())).abs() < 1e-12);
        assert!(log_add_exp(f64::NAN, 0.0).is_nan());
        assert_eq!(
            log_add_exp(f64::NEG_INFINITY, f64::NEG_INFINITY),
            f64::NEG_INFINITY
        );
    }

    proptest! {
        #[test]
        fn lse_bounds(xs in proptest::collection::vec(-700.0f64..700.0, 1..20)) {
            let m = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let l = log_sum_exp(&xs).unwrap();
            prop_assert!(l >= m - 1e-12);
            prop_assert!(l <= m + (xs.len() as f64).ln() + 1e-12);
        }

        #[test]
        fn lse_shift_invariant(xs in proptest::collection::vec(-50.0f64..50.0, 1..20), c in -600.0f64..600.0) {
            let a = log_sum_exp(&xs).unwrap() + c;
            let shifted: Vec<f64> = xs.iter().map(|x| x + c).collect();
            let b = log_sum_exp(&shifted).unwrap();
            prop_assert!((a - b).abs() < 1e-9 * (1.0 + a.abs()));
        }

        #[test]
        fn lse_matches_pairwise(a in -800.0f64..800.0, b in -800.0f64..800.0) {
            let x = log_sum_exp(&[a, b]).unwrap();
            let y = log_add_exp(a, b);
            prop_assert!((x - y).abs() < 1e-9 * (1.0 + x.abs()));
        }

        #[test]
        fn lse_with_neg_inf_ignores_them(xs in proptest::collection::vec(-50.0f64..50.0, 1..10), k in 0usize..5) {
            let mut ys = xs.clone();
            ys.extend(std::iter::repeat_n(f64::NEG_INFINITY, k));
            prop_assert_eq!(log_sum_exp(&xs).unwrap(), log_sum_exp(&ys).unwrap());
        }

        #[test]
        fn softmax_sums_to_one(xs in proptest::collection::vec(-500.0f64..500.0, 1..20)) {
            let mut p = xs.clone();
            softmax_in_place(&mut p).unwrap();
            let s: f64 = p.iter().sum();
            prop_assert!((s - 1.0).abs() < 1e-12);
        }
    }
}
