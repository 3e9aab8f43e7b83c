//! Properties of the layers: results do not depend on the chunking, products
//! of independent networks add log values, selecting sums pick their child,
//! and deep products of tiny probabilities neither underflow nor lose digits.

mod common;

use common::*;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toponet_spn::generate::Dense;
use toponet_spn::{BlockId, Evidence, MISSING, NetworkBuilder, VarId};

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Every sample is computed on its own: chunks of 1, 7, 64 or the whole
    /// batch give bit-identical values.
    #[test]
    fn chunking_does_not_change_values(seed in 0u64..1000, kind in 0usize..3, len in 1usize..150) {
        let case = match kind {
            0 => dense_case(seed, 7, 3, 2),
            1 => rat_case(seed, 8, 2, 2),
            _ => hand_built_case(seed, 6, 0.4, 2),
        };
        let batch = random_evidence(&case, len, 0.4, true, &mut rng(seed + 1));
        let reference = case.net.log_values_chunked(&batch.ev, len).unwrap();
        for chunk in [1, 7, 64] {
            prop_assert_eq!(&case.net.log_values_chunked(&batch.ev, chunk).unwrap(), &reference);
        }
        prop_assert_eq!(&case.net.log_values(&batch.ev).unwrap(), &reference);
        // One sample at a time gives the same as the batch, derivatives included.
        let (v, d) = case.net.leaf_derivatives(&batch.ev, 0).unwrap();
        prop_assert_eq!(&v, &reference);
        let i = len / 2;
        let mut one = Evidence::new(&case.net, 1);
        one.copy_sample(0, &batch.ev, i).unwrap();
        let (v1, d1) = case.net.leaf_derivatives(&one, 0).unwrap();
        prop_assert_eq!(v1.get(0, 0), v.get(0, i));
        for (vi, var) in case.vars.iter().enumerate() {
            for c in 0..case.arity[vi] {
                prop_assert_eq!(d1.get(*var, c, 0).to_bits(), d.get(*var, c, i).to_bits());
            }
        }
    }

    /// The product of two networks over disjoint variables has the sum of
    /// their log values, and so do its MPE values.
    #[test]
    fn product_of_independent_networks_adds_logs(seed in 0u64..1000, p_missing in 0.0f64..1.0) {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let mut b = NetworkBuilder::new();
        let vars: Vec<VarId> = (0..8).map(|i| b.variable(2 + (i % 2))).collect();
        let leaves: Vec<BlockId> = vars.iter().map(|&v| b.indicator(v).unwrap()).collect();
        let g = Dense { decompositions: 2, subsets: 2, mixtures: 2, input_mixtures: 2 };
        let ra = g.generate(&mut b, &leaves[..3], 1, &mut r).unwrap();
        let rb = g.generate(&mut b, &leaves[3..], 1, &mut r).unwrap();
        let p = b.product(&[ra, rb]).unwrap();
        for blk in [ra, rb, p] {
            b.output(blk, 0).unwrap();
        }
        let mut net = b.build().unwrap();
        net.randomize(&mut r);
        let mut ev = Evidence::new(&net, 20);
        for i in 0..20 {
            for (k, &v) in vars.iter().enumerate() {
                let x = if r.random::<f64>() < p_missing { MISSING } else { r.random_range(0..2 + (k as u32 % 2)) };
                ev.set(i, v, x).unwrap();
            }
        }
        for lv in [net.log_values(&ev).unwrap(), net.log_max_values(&ev).unwrap()] {
            for i in 0..20 {
                let want = lv.get(0, i) + lv.get(1, i);
                prop_assert!((lv.get(2, i) - want).abs() <= 1e-12 * (1.0 + want.abs()), "{} vs {}", lv.get(2, i), want);
            }
        }
    }

    /// A sum whose weight row is a unit vector returns that child channel,
    /// and an element-wise product of one-channel blocks is their product.
    #[test]
    fn selecting_sums_and_elementwise_products(seed in 0u64..1000, pick in 0usize..6) {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let mut b = NetworkBuilder::new();
        let x = b.variable(2);
        let y = b.variable(3);
        let cx = b.categorical(x, 2).unwrap();
        let cy = b.categorical(y, 3).unwrap();
        let outer = b.product(&[cx, cy]).unwrap();
        let sel = b.sum(&[outer], 1).unwrap();
        let one_x = b.sum(&[cx], 1).unwrap();
        let one_y = b.sum(&[cy], 1).unwrap();
        let ew = b.elementwise_product(&[one_x, one_y]).unwrap();
        let pr = b.product(&[one_x, one_y]).unwrap();
        b.output(sel, 0).unwrap();
        b.output(outer, pick as u32).unwrap();
        b.output(ew, 0).unwrap();
        b.output(pr, 0).unwrap();
        let mut net = b.build().unwrap();
        net.randomize(&mut r);
        let mut p = net.params().to_vec();
        let s = net.blocks()[sel.index()].param_offset;
        p[s..s + 6].iter_mut().enumerate().for_each(|(j, w)| *w = if j == pick { 1.0 } else { 0.0 });
        net.set_params(p).unwrap();
        let mut ev = Evidence::new(&net, 12);
        for i in 0..12 {
            ev.set(i, x, [MISSING, 0, 1][i % 3]).unwrap();
            ev.set(i, y, [MISSING, 0, 1, 2][i % 4]).unwrap();
        }
        let lv = net.log_values(&ev).unwrap();
        for i in 0..12 {
            prop_assert!((lv.get(0, i) - lv.get(1, i)).abs() < 1e-12);
            prop_assert!((lv.get(2, i) - lv.get(3, i)).abs() < 1e-12);
        }
    }
}

/// 300 categorical leaves of probability 1e-5 each: the product is
/// `exp(-3453.9)`, far below the smallest double, and must stay exact in log
/// space, through products, sums, derivatives and the MPE.
#[test]
fn deep_products_of_tiny_probabilities_do_not_underflow() {
    let n = 300;
    let mut b = NetworkBuilder::new();
    let vars: Vec<VarId> = (0..n).map(|_| b.variable(2)).collect();
    let leaves: Vec<BlockId> = vars.iter().map(|&v| b.categorical(v, 1).unwrap()).collect();
    let flat = b.product(&leaves).unwrap();
    // The same product as a left-deep chain of two-child products.
    let mut chain = leaves[0];
    for &l in &leaves[1..] {
        chain = b.product(&[chain, l]).unwrap();
    }
    let mix = b.sum(&[flat, chain], 1).unwrap();
    for blk in [flat, chain, mix] {
        b.output(blk, 0).unwrap();
    }
    let mut net = b.build().unwrap();
    let mut p = net.params().to_vec();
    for (k, &l) in leaves.iter().enumerate() {
        let o = net.blocks()[l.index()].param_offset;
        let tiny = if k % 2 == 0 { 1e-5 } else { 1e-6 };
        p[o] = tiny;
        p[o + 1] = 1.0 - tiny;
    }
    let mo = net.blocks()[mix.index()].param_offset;
    p[mo] = 0.25;
    p[mo + 1] = 0.75;
    net.set_params(p).unwrap();
    let mut ev = Evidence::new(&net, 3);
    for &v in &vars {
        ev.set(0, v, 0).unwrap();
        ev.set(1, v, 0).unwrap();
    }
    ev.set(1, vars[7], MISSING).unwrap();
    let want: f64 = (0..n)
        .map(|k| {
            if k % 2 == 0 {
                1e-5f64.ln()
            } else {
                1e-6f64.ln()
            }
        })
        .sum();
    let lv = net.log_values(&ev).unwrap();
    for o in 0..3 {
        let got = lv.get(o, 0);
        assert!(
            got.is_finite() && (got - want).abs() < 1e-9 * want.abs(),
            "output {o}: {got} vs {want}"
        );
        // All missing: probability 1.
        assert!(lv.get(o, 2).abs() < 1e-12);
    }
    // Variable 7 marginalised: its factor 1e-6 becomes 1.
    assert!((lv.get(2, 1) - (want - 1e-6f64.ln())).abs() < 1e-9 * want.abs());
    // Its posterior is the leaf's distribution.
    let m = net.marginals(&ev, 2).unwrap();
    assert!(
        (m[7][1] - 1e-6).abs() < 1e-15 && (m[7][3] - (1.0 - 1e-6)).abs() < 1e-12,
        "{:?}",
        &m[7]
    );
    let (_, d) = net.leaf_derivatives(&ev, 2).unwrap();
    // Clamping an observed 0 to 1 multiplies by (1 - p) / p.
    let ratio = ((1.0 - 1e-5f64) / 1e-5).ln();
    assert!((d.get(vars[0], 1, 0) - ratio).abs() < 1e-9);
    assert!(d.get(vars[0], 0, 0).abs() < 1e-9);
    // Max-product: the root takes the better of its two (equal) children.
    let mpe = net.mpe(&ev, 2).unwrap();
    assert!((mpe.log_value[0] - (want + 0.75f64.ln())).abs() < 1e-9 * want.abs());
    // Unobserved: every leaf picks its likely value.
    let all_likely: f64 = (0..n)
        .map(|k| {
            if k % 2 == 0 {
                (1.0 - 1e-5f64).ln()
            } else {
                (1.0 - 1e-6f64).ln()
            }
        })
        .sum();
    assert!((mpe.log_value[2] - (all_likely + 0.75f64.ln())).abs() < 1e-9);
    assert!(vars.iter().all(|&v| mpe.value(v, 2) == 1));
}
