//! Brute-force references on random valid networks (dense, RAT-SPN and
//! hand-built with every block kind): partition function, values under soft
//! evidence, leaf derivatives and clamped values, marginals, MPE, conditionals.

mod common;

use common::*;
use toponet_spn::{Evidence, MISSING};

const TOL: f64 = 1e-7;

/// Every check of this file on one network, with `samples` random evidences.
#[allow(clippy::needless_range_loop)]
fn check_case(case: &Case, seed: u64, samples: usize) {
    let net = &case.net;
    let xs = assignments(&case.arity);
    let all = complete_evidence(case, &xs);
    let ls = net.log_values(&all).unwrap();
    let lm = net.log_max_values(&all).unwrap();
    let no = net.outputs().len();

    // Normalised: the partition function is 1 and empty evidence gives log 1.
    let empty = net.log_values(&Evidence::new(net, 1)).unwrap();
    for o in 0..no {
        let z = lse(ls.output(o).iter().copied());
        assert!(z.abs() < 1e-9, "output {o}: log Z = {z}");
        assert!(
            empty.get(o, 0).abs() < 1e-9,
            "output {o}: empty evidence {}",
            empty.get(o, 0)
        );
    }

    let mut r = rng(seed);
    for p_missing in [0.3, 0.7] {
        let batch = random_evidence(case, samples, p_missing, true, &mut r);
        let ev = &batch.ev;
        let got = net.log_values(ev).unwrap();
        let got_max = net.log_max_values(ev).unwrap();
        for o in 0..no {
            let (_, d) = net.leaf_derivatives(ev, o).unwrap();
            let marg = net.marginals(ev, o).unwrap();
            let mpe = net.mpe(ev, o).unwrap();
            for i in 0..samples {
                let sw = &batch.soft[i];
                // Value: sum over consistent assignments of prod exp(w) S(x).
                let mut terms = Vec::new();
                // Clamped: per (var, value), assignments consistent with all
                // evidence but that variable's.
                let mut clamped: Vec<Vec<Vec<f64>>> = case
                    .arity
                    .iter()
                    .map(|&a| vec![Vec::new(); a as usize])
                    .collect();
                let mut best = f64::NEG_INFINITY;
                for (s, x) in xs.iter().enumerate() {
                    let w = soft_log_weight(sw, x);
                    let l = ls.get(o, s) + w;
                    let bad: Vec<usize> = case
                        .vars
                        .iter()
                        .enumerate()
                        .filter(|&(_, &v)| {
                            ev.get(i, v) != MISSING && ev.get(i, v) != x[v.0 as usize]
                        })
                        .map(|(k, _)| k)
                        .collect();
                    match bad.len() {
                        0 => {
                            terms.push(l);
                            best = best.max(lm.get(o, s) + w);
                            for (v, &xv) in x.iter().enumerate() {
                                clamped[v][xv as usize].push(l);
                            }
                        }
                        1 => clamped[bad[0]][x[bad[0]] as usize].push(l),
                        _ => {}
                    }
                }
                let value = lse(terms);
                assert_log_close(got.get(o, i), value, TOL, &format!("value o={o} i={i}"));

                // MPE value is the max over consistent complete assignments, and
                // the returned assignment is consistent and attains it.
                assert_log_close(mpe.log_value[i], best, TOL, &format!("mpe o={o} i={i}"));
                assert_log_close(
                    got_max.get(o, i),
                    best,
                    TOL,
                    &format!("max value o={o} i={i}"),
                );
                let a: Vec<u32> = case.vars.iter().map(|&v| mpe.value(v, i)).collect();
                assert!(
                    consistent(case, ev, i, &a),
                    "mpe assignment {a:?} breaks the evidence (value {best})"
                );
                let s = xs.iter().position(|x| *x == a).unwrap();
                assert_log_close(
                    lm.get(o, s) + soft_log_weight(sw, &a),
                    best,
                    TOL,
                    "mpe attained",
                );

                if value == f64::NEG_INFINITY {
                    continue;
                }
                // Leaf derivatives: log S|_{v=c} - log S, by enumeration and by
                // clamping the evidence; marginals are their normalisation.
                for (v, &var) in case.vars.iter().enumerate() {
                    let refs: Vec<f64> = clamped[v]
                        .iter()
                        .map(|t| lse(t.iter().copied()) - value)
                        .collect();
                    let z = lse(refs.iter().copied());
                    for c in 0..case.arity[v] {
                        let what = format!("leaf o={o} i={i} v={v} c={c}");
                        assert_log_close(d.get(var, c, i), refs[c as usize], TOL, &what);
                        let m = marg[v][c as usize * samples + i];
                        let want = (refs[c as usize] - z).exp();
                        assert!(
                            (m - want).abs() <= 1e-6 * want.max(1e-3),
                            "marginal {what}: {m} vs {want}"
                        );
                    }
                }
            }
            // The clamped values by the engine itself: observe v = c.
            for v in 0..case.vars.len() {
                for c in 0..case.arity[v] {
                    let mut e = ev.clone();
                    for i in 0..samples {
                        e.set(i, case.vars[v], c).unwrap();
                    }
                    let lc = net.log_values(&e).unwrap();
                    for i in 0..samples {
                        if got.get(o, i) == f64::NEG_INFINITY {
                            continue;
                        }
                        assert_log_close(
                            lc.get(o, i),
                            got.get(o, i) + d.get(case.vars[v], c, i),
                            TOL,
                            &format!("clamp o={o} i={i} v={v} c={c}"),
                        );
                    }
                }
            }
        }

        // Conditionals: observe a few more variables as the query.
        let mut joint = ev.clone();
        for i in 0..samples {
            for (v, &var) in case.vars.iter().enumerate() {
                if ev.get(i, var) == MISSING && (i + v) % 2 == 0 {
                    joint
                        .set(i, var, ((i + v) % case.arity[v] as usize) as u32)
                        .unwrap();
                }
            }
        }
        let lj = net.log_values(&joint).unwrap();
        for o in 0..no {
            let cond = net.conditional(&joint, ev, o).unwrap();
            for i in 0..samples {
                if got.get(o, i) == f64::NEG_INFINITY {
                    continue;
                }
                let sw = &batch.soft[i];
                let num = lse(xs
                    .iter()
                    .enumerate()
                    .filter(|(_, x)| consistent(case, &joint, i, x))
                    .map(|(s, x)| ls.get(o, s) + soft_log_weight(sw, x)));
                assert_log_close(lj.get(o, i), num, TOL, "joint");
                if num > f64::NEG_INFINITY {
                    assert_log_close(
                        cond[i],
                        num - got.get(o, i),
                        TOL,
                        &format!("conditional o={o} i={i}"),
                    );
                }
            }
        }
    }
}

#[test]
fn dense_binary_twelve_variables() {
    for seed in 0..3 {
        check_case(&dense_case(seed, 12, 2, 2), 100 + seed, 6);
    }
}

/// Products of four and five children (the place model's top SPN has
/// four): their downward pass contracts one child at a time.
#[test]
fn dense_wide_products_binary_ten_variables() {
    for seed in 0..6 {
        check_case(&dense_case_up_to(200 + seed, 10, 2, 2, 5), 300 + seed, 12);
    }
}

#[test]
fn dense_ternary_seven_variables() {
    for seed in 0..4 {
        check_case(&dense_case(10 + seed, 7, 3, 1), 200 + seed, 8);
    }
}

#[test]
fn rat_spn_binary_twelve_variables() {
    for seed in 0..3 {
        check_case(&rat_case(20 + seed, 12, 2, 2), 300 + seed, 6);
    }
}

#[test]
fn rat_spn_ternary_seven_variables() {
    for seed in 0..4 {
        check_case(&rat_case(30 + seed, 7, 3, 3), 400 + seed, 8);
    }
}

#[test]
fn hand_built_all_block_kinds() {
    for seed in 0..12 {
        let n = 3 + (seed as usize % 6);
        check_case(
            &hand_built_case(40 + seed, n, 0.4, 1 + seed as usize % 3),
            500 + seed,
            8,
        );
    }
}

#[test]
fn hand_built_soft_evidence_only() {
    for seed in 0..6 {
        check_case(
            &hand_built_case(60 + seed, 4 + seed as usize % 4, 1.0, 2),
            600 + seed,
            8,
        );
    }
}

/// A soft variable's log-weights enter as `d log R / d w_k = exp(leaf_k)`
/// when its hard value is missing (central finite differences).
#[test]
fn soft_leaf_derivatives_match_finite_differences() {
    for seed in 0..6 {
        let case = hand_built_case(80 + seed, 5, 0.7, 1);
        let mut r = rng(seed);
        let batch = random_evidence(&case, 4, 1.0, true, &mut r);
        let (base, d) = case.net.leaf_derivatives(&batch.ev, 0).unwrap();
        let h = 1e-5;
        for (v, &var) in case.vars.iter().enumerate() {
            if !case.soft[v] {
                continue;
            }
            for i in 0..4 {
                if base.get(0, i) == f64::NEG_INFINITY {
                    continue;
                }
                for k in 0..case.arity[v] as usize {
                    let w = &batch.soft[i][v];
                    if w[k] == f64::NEG_INFINITY {
                        assert_eq!(d.get(var, k as u32, i), f64::NEG_INFINITY);
                        continue;
                    }
                    let f = |delta: f64| {
                        let mut e = batch.ev.clone();
                        let mut w2 = w.clone();
                        w2[k] += delta;
                        e.set_soft(i, var, &w2).unwrap();
                        case.net.log_values(&e).unwrap().get(0, i)
                    };
                    let fd = (f(h) - f(-h)) / (2.0 * h);
                    let an = d.get(var, k as u32, i).exp();
                    assert!(
                        (fd - an).abs() < 1e-6,
                        "seed {seed} v {v} k {k}: fd {fd} vs {an}"
                    );
                }
            }
        }
    }
}
