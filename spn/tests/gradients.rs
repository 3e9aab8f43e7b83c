//! Weight gradients (generative and discriminative) against central finite
//! differences along directions that stay on the simplex (`e_j - e_l` in one
//! parameter row), on dense, RAT-SPN and hand-built networks.

mod common;

use common::*;
use rand::Rng;
use toponet_spn::MISSING;
use toponet_spn::learn::{Objective, gradient};

/// Compares `g_j - g_l` with `(F(w + h d) - F(w - h d)) / 2h` for `d = e_j - e_l`
/// on random pairs in random rows of every parametrised block.
fn check_gradient(case: &Case, seed: u64) {
    let mut r = rng(seed);
    let mut batch = random_evidence(case, 20, 0.4, true, &mut r);
    // Impossible samples have no gradient: keep every soft weight positive.
    for (i, row) in batch.soft.iter_mut().enumerate() {
        for (v, w) in row.iter_mut().enumerate() {
            if w.contains(&f64::NEG_INFINITY) {
                w.iter_mut()
                    .filter(|x| **x == f64::NEG_INFINITY)
                    .for_each(|x| *x = -2.0);
                batch.ev.set_soft(i, case.vars[v], w).unwrap();
            }
        }
    }
    let no = case.net.outputs().len();
    let labels: Vec<u32> = (0..20)
        .map(|i| {
            if i % 7 == 3 {
                MISSING
            } else {
                r.random_range(0..no as u32)
            }
        })
        .collect();
    let objectives = [
        Objective::Generative { output: no - 1 },
        Objective::Discriminative {
            classes: (0..no).collect(),
            labels: labels.clone(),
            smoothing: 0.0,
        },
        Objective::Discriminative {
            classes: (0..no).collect(),
            labels,
            smoothing: 0.2,
        },
    ];
    let h = 1e-6;
    let mut checked = 0;
    for obj in &objectives {
        let (f0, g) = gradient(&case.net, &batch.ev, obj).unwrap();
        assert!(f0.is_finite(), "objective {f0}");
        assert_eq!(g.len(), case.net.num_weights());
        for b in case.net.blocks() {
            let cols = b.inputs as usize;
            if b.num_params() == 0 || cols < 2 {
                continue;
            }
            for _ in 0..2 {
                let row = r.random_range(0..b.channels as usize);
                let j = r.random_range(0..cols);
                let l = (j + r.random_range(1..cols)) % cols;
                let (pj, pl) = (
                    b.param_offset + row * cols + j,
                    b.param_offset + row * cols + l,
                );
                let f = |delta: f64| {
                    let mut net = case.net.clone();
                    let mut p = net.params().to_vec();
                    p[pj] += delta;
                    p[pl] -= delta;
                    net.set_params(p).unwrap();
                    gradient(&net, &batch.ev, obj).unwrap().0
                };
                let fd = (f(h) - f(-h)) / (2.0 * h);
                let an = g[pj] - g[pl];
                assert!(
                    (fd - an).abs() <= 2e-5 * an.abs().max(1.0),
                    "{obj:?}: block at {} row {row} ({j}, {l}): fd {fd} vs analytic {an}",
                    b.param_offset
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 0, "no parameter row was checked");
}

#[test]
fn dense_gradients_match_finite_differences() {
    for seed in 0..3 {
        check_gradient(&dense_case(seed, 6, 3, 3), 10 + seed);
    }
}

#[test]
fn dense_wide_product_gradients_match_finite_differences() {
    for seed in 0..3 {
        check_gradient(&dense_case_up_to(40 + seed, 8, 2, 2, 5), 50 + seed);
    }
}

#[test]
fn rat_spn_gradients_match_finite_differences() {
    for seed in 0..3 {
        check_gradient(&rat_case(seed, 8, 2, 3), 20 + seed);
    }
}

#[test]
fn hand_built_gradients_match_finite_differences() {
    for seed in 0..6 {
        check_gradient(&hand_built_case(seed, 6, 0.3, 2), 30 + seed);
    }
}

/// The generative gradient of a single sum's weights is `V_j / R` exactly:
/// a root mixing indicators of one variable.
#[test]
fn gradient_of_a_mixture_of_indicators_is_the_likelihood_ratio() {
    let mut b = toponet_spn::NetworkBuilder::new();
    let x = b.variable(3);
    let l = b.indicator(x).unwrap();
    let s = b.sum(&[l], 1).unwrap();
    b.output(s, 0).unwrap();
    let mut net = b.build().unwrap();
    net.set_params(vec![0.2, 0.3, 0.5]).unwrap();
    let mut ev = toponet_spn::Evidence::new(&net, 2);
    ev.set(0, x, 1).unwrap();
    let (f, g) = gradient(&net, &ev, &Objective::Generative { output: 0 }).unwrap();
    assert!((f - 0.3f64.ln()).abs() < 1e-12);
    // Sample 0 observes x = 1 (d/dw_1 = 1/0.3); sample 1 is missing (all 1).
    let want = [1.0, 1.0 / 0.3 + 1.0, 1.0];
    for k in 0..3 {
        assert!((g[k] - want[k]).abs() < 1e-12, "{g:?}");
    }
}
