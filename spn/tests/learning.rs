//! Learning: soft EM never lowers the training log-likelihood (and weighted
//! soft EM is soft EM on repeated samples), hard EM never
//! lowers the max-product objective and keeps weights normalised, and Adam
//! on the discriminative objective learns a separable toy problem.

mod common;

use common::*;
use rand::Rng;
use toponet_spn::learn::{
    Adam, AdamConfig, EmConfig, Objective, hard_em, soft_em, soft_em_weighted,
};
use toponet_spn::{Evidence, MISSING, Network};

/// `len` samples drawn from `teacher`'s output 0 by enumeration, with each
/// value missing with probability `p_missing`.
fn sample_data(teacher: &Case, student: &Case, len: usize, p_missing: f64, seed: u64) -> Evidence {
    let xs = assignments(&teacher.arity);
    let ls = teacher
        .net
        .log_values(&complete_evidence(teacher, &xs))
        .unwrap();
    let cdf: Vec<f64> = ls
        .output(0)
        .iter()
        .scan(0.0, |acc, l| {
            *acc += l.exp();
            Some(*acc)
        })
        .collect();
    let mut r = rng(seed);
    let mut ev = Evidence::new(&student.net, len);
    for i in 0..len {
        let u = r.random::<f64>() * cdf[cdf.len() - 1];
        let s = cdf.partition_point(|&c| c < u).min(xs.len() - 1);
        for (v, &var) in student.vars.iter().enumerate() {
            let x = if r.random::<f64>() < p_missing {
                MISSING
            } else {
                xs[s][v]
            };
            ev.set(i, var, x).unwrap();
        }
    }
    ev
}

fn assert_normalised(net: &Network) {
    for b in net.blocks() {
        let cols = b.inputs as usize;
        if b.num_params() == 0 {
            continue;
        }
        let p = &net.params()[b.param_offset..b.param_offset + b.num_params()];
        for row in p.chunks(cols) {
            assert!(row.iter().all(|w| w.is_finite() && *w >= 0.0), "{row:?}");
            assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{row:?}");
        }
    }
}

fn check_soft_em(mut student: Case, teacher: &Case, seed: u64) {
    let data = sample_data(teacher, &student, 300, 0.2, seed);
    let cfg = EmConfig {
        iterations: 15,
        prior: 0.0,
    };
    let h = soft_em(&mut student.net, &data, 0, &cfg).unwrap();
    assert_eq!(h.len(), cfg.iterations + 1);
    for w in h.windows(2) {
        assert!(
            w[1] >= w[0] - 1e-9 * w[0].abs(),
            "log-likelihood fell: {h:?}"
        );
    }
    assert!(h[h.len() - 1] > h[0] + 1e-3, "EM did not improve: {h:?}");
    assert_normalised(&student.net);
    // The history is the real log-likelihood of the final weights.
    let ll = student.net.log_values(&data).unwrap();
    let mean = ll.output(0).iter().sum::<f64>() / data.len() as f64;
    assert!((mean - h[h.len() - 1]).abs() < 1e-9);
}

#[test]
fn soft_em_is_monotone_on_dense_networks() {
    for seed in 0..3 {
        let teacher = dense_case(100 + seed, 8, 2, 1);
        check_soft_em(dense_case(seed, 8, 2, 1), &teacher, seed);
    }
}

#[test]
fn soft_em_is_monotone_on_rat_spns() {
    for seed in 0..3 {
        let teacher = rat_case(200 + seed, 6, 3, 1);
        check_soft_em(rat_case(seed, 6, 3, 1), &teacher, 10 + seed);
    }
}

#[test]
fn soft_em_is_monotone_on_hand_built_networks() {
    for seed in 0..3 {
        let student = hand_built_case(seed, 6, 0.0, 1);
        let teacher = dense_case(300 + seed, 6, 3, 1);
        // The teacher's arities may differ; sample from one with the student's.
        let teacher = if teacher.arity == student.arity {
            teacher
        } else {
            hand_built_case(400 + seed, 6, 0.0, 1)
        };
        let teacher = if teacher.arity == student.arity {
            teacher
        } else {
            hand_built_case(seed, 6, 0.0, 1)
        };
        check_soft_em(student, &teacher, 20 + seed);
    }
}

/// Sample `b` of `compact` copied `weights[b]` times (whole weights), in order.
fn repeat_samples(net: &Network, compact: &Evidence, weights: &[f64]) -> Evidence {
    let total = weights.iter().sum::<f64>() as usize;
    let mut repeated = Evidence::new(net, total);
    let mut to = 0;
    for (b, &w) in weights.iter().enumerate() {
        for _ in 0..w as usize {
            repeated.copy_sample(to, compact, b).unwrap();
            to += 1;
        }
    }
    repeated
}

/// Counting a sample `w` times is training on it repeated `w` times: the
/// same weights and the same history, in one evaluation per distinct sample.
#[test]
fn weighted_soft_em_is_soft_em_on_the_samples_repeated() {
    let teacher = dense_case(500, 8, 2, 1);
    let start = dense_case(7, 8, 2, 1);
    let compact = sample_data(&teacher, &start, 40, 0.2, 9);
    let mut r = rng(11);
    // Zero drops a sample.
    let weights: Vec<f64> = (0..compact.len())
        .map(|_| r.random_range(0..4) as f64)
        .collect();
    let repeated = repeat_samples(&start.net, &compact, &weights);
    let cfg = EmConfig {
        iterations: 12,
        prior: 0.1,
    };
    let (mut a, mut b) = (start.net.clone(), start.net.clone());
    let ha = soft_em(&mut a, &repeated, 0, &cfg).unwrap();
    let hb = soft_em_weighted(&mut b, &compact, 0, &weights, &cfg).unwrap();
    assert_eq!(ha.len(), hb.len());
    for (x, y) in ha.iter().zip(&hb) {
        assert!(
            (x - y).abs() < 1e-9 * x.abs().max(1.0),
            "{ha:?} against {hb:?}"
        );
    }
    assert!(
        ha[ha.len() - 1] > ha[0] + 1e-3,
        "EM did not improve: {ha:?}"
    );
    for (x, y) in a.params().iter().zip(b.params()) {
        assert!((x - y).abs() < 1e-9, "weights differ: {x} against {y}");
    }
    assert_normalised(&b);
    // Weights that do not fit the samples are refused, and nothing moves.
    let before = b.params().to_vec();
    for bad in [
        vec![1.0; 3],
        {
            let mut w = weights.clone();
            w[5] = -1.0;
            w
        },
        {
            let mut w = weights.clone();
            w[0] = f64::NAN;
            w
        },
    ] {
        assert!(soft_em_weighted(&mut b, &compact, 0, &bad, &cfg).is_err());
    }
    assert!(soft_em_weighted(&mut b, &compact, 3, &weights, &cfg).is_err());
    assert_eq!(b.params(), &before[..]);
}

/// An Adam step on weighted samples is the step on the samples repeated:
/// the same objective per unit of weight and the same new weights (the
/// gradient is scaled by the total weight, not by the sample count).
#[test]
fn a_weighted_adam_step_is_the_step_on_the_samples_repeated() {
    let teacher = dense_case(500, 8, 2, 1);
    let start = dense_case(7, 8, 2, 1);
    let compact = sample_data(&teacher, &start, 12, 0.2, 9);
    let weights: Vec<f64> = (0..compact.len()).map(|b| (b % 3) as f64 + 1.0).collect();
    let repeated = repeat_samples(&start.net, &compact, &weights);
    let cfg = AdamConfig {
        learning_rate: 0.05,
        ..AdamConfig::default()
    };
    let (mut a, mut b) = (start.net.clone(), start.net.clone());
    let (mut adam_a, mut adam_b) = (Adam::new(&a, cfg), Adam::new(&b, cfg));
    for _ in 0..3 {
        let fa = adam_a
            .step(&mut a, &repeated, &Objective::Generative { output: 0 })
            .unwrap();
        let weighted = Objective::WeightedGenerative {
            output: 0,
            weights: weights.clone(),
        };
        let fb = adam_b.step(&mut b, &compact, &weighted).unwrap();
        assert!(
            (fa - fb).abs() < 1e-9 * fa.abs().max(1.0),
            "{fa} against {fb}"
        );
    }
    for (x, y) in a.params().iter().zip(b.params()) {
        assert!((x - y).abs() < 1e-9, "weights differ: {x} against {y}");
    }
    assert_ne!(a.params(), start.net.params(), "Adam moved nothing");
}

/// Viterbi EM with no prior: re-fitting to the current MPE trees and then
/// re-choosing the trees can only raise the summed max-product value.
#[test]
fn hard_em_is_monotone_in_the_max_product_objective() {
    for (seed, mut student, teacher) in [
        (0, dense_case(1, 8, 2, 1), dense_case(101, 8, 2, 1)),
        (1, rat_case(2, 6, 3, 1), rat_case(102, 6, 3, 1)),
    ] {
        let data = sample_data(&teacher, &student, 200, 0.1, seed);
        let objective = |net: &Network| {
            net.log_max_values(&data)
                .unwrap()
                .output(0)
                .iter()
                .sum::<f64>()
        };
        let mut prev = objective(&student.net);
        let first = prev;
        for _ in 0..8 {
            hard_em(
                &mut student.net,
                &data,
                0,
                &EmConfig {
                    iterations: 1,
                    prior: 0.0,
                },
            )
            .unwrap();
            let now = objective(&student.net);
            assert!(
                now >= prev - 1e-9 * prev.abs(),
                "max-product objective fell: {prev} -> {now}"
            );
            prev = now;
        }
        assert!(prev > first, "hard EM did not improve: {first} -> {prev}");
        assert_normalised(&student.net);
    }
}

#[test]
fn hard_em_with_a_prior_keeps_weights_normalised_and_positive() {
    let mut student = dense_case(5, 8, 2, 1);
    let teacher = dense_case(105, 8, 2, 1);
    let data = sample_data(&teacher, &student, 200, 0.1, 7);
    let h = hard_em(
        &mut student.net,
        &data,
        0,
        &EmConfig {
            iterations: 5,
            prior: 0.5,
        },
    )
    .unwrap();
    assert_eq!(h.len(), 6);
    assert!(h.iter().all(|x| x.is_finite()), "{h:?}");
    assert_normalised(&student.net);
    assert!(student.net.params().iter().all(|&w| w > 0.0));
    assert!(h[5] > h[0], "{h:?}");
}

fn accuracy(net: &Network, ev: &Evidence, labels: &[u32]) -> f64 {
    let ll = net.log_values(ev).unwrap();
    let hits = (0..ev.len()).filter(|&i| {
        let pred = if ll.get(0, i) >= ll.get(1, i) { 0 } else { 1 };
        pred == labels[i]
    });
    hits.count() as f64 / ev.len() as f64
}

/// Two classes, the label is the majority of the first three of eight
/// binary variables: separable by a mixture of products.
#[test]
fn adam_discriminative_learns_a_separable_problem() {
    let mut r = rng(8);
    let mut b = toponet_spn::NetworkBuilder::new();
    let vars: Vec<toponet_spn::VarId> = (0..8).map(|_| b.variable(2)).collect();
    let g = toponet_spn::generate::RatSpn {
        depth: 2,
        repetitions: 2,
        sums: 3,
        leaves: 3,
    };
    let root = g.generate(&mut b, &vars, 2, &mut r).unwrap();
    b.output(root, 0).unwrap();
    b.output(root, 1).unwrap();
    let mut net = b.build().unwrap();
    net.randomize(&mut r);
    let mut case = Case {
        net,
        vars,
        arity: vec![2; 8],
        soft: vec![false; 8],
    };
    let n = 400;
    let mut ev = Evidence::new(&case.net, n);
    let mut labels = Vec::with_capacity(n);
    for i in 0..n {
        let x: Vec<u32> = (0..8).map(|_| r.random_range(0..2)).collect();
        for (v, &var) in case.vars.iter().enumerate() {
            ev.set(i, var, x[v]).unwrap();
        }
        labels.push(u32::from(x[0] + x[1] + x[2] >= 2));
    }
    let before = accuracy(&case.net, &ev, &labels);
    let obj = Objective::Discriminative {
        classes: vec![0, 1],
        labels: labels.clone(),
        smoothing: 0.0,
    };
    let cfg = AdamConfig {
        learning_rate: 0.1,
        epochs: 30,
        batch_size: 50,
        seed: 9,
        ..AdamConfig::default()
    };
    let mut adam = Adam::new(&case.net, cfg);
    let mut epochs = 0;
    let h = adam
        .fit(&mut case.net, &ev, &obj, &mut |_, _| epochs += 1)
        .unwrap();
    assert_eq!(epochs, 30);
    let after = accuracy(&case.net, &ev, &labels);
    assert!(
        after >= 0.97 && after > before,
        "accuracy {before} -> {after}, objective {h:?}"
    );
    assert!(h[h.len() - 1] > h[0], "{h:?}");
    assert_normalised(&case.net);
}
