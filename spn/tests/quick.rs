//! Smoke test: partition function, one marginal and the MPE of a small dense SPN against enumeration.
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use toponet_spn::generate::Dense;
use toponet_spn::*;

#[test]
fn quick_dense_partition_and_marginals() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut b = NetworkBuilder::new();
    let vars: Vec<VarId> = (0..5).map(|_| b.variable(3)).collect();
    let leaves: Vec<BlockId> = vars.iter().map(|&v| b.indicator(v).unwrap()).collect();
    let g = Dense {
        decompositions: 2,
        subsets: 2,
        mixtures: 3,
        input_mixtures: 2,
    };
    let root = g.generate(&mut b, &leaves, 1, &mut rng).unwrap();
    b.output(root, 0).unwrap();
    let mut net = b.build().unwrap();
    net.randomize(&mut rng);
    // Enumerate all 3^5 assignments.
    let n = 243;
    let mut ev = Evidence::new(&net, n);
    for s in 0..n {
        let mut r = s;
        for &v in &vars {
            ev.set(s, v, (r % 3) as u32).unwrap();
            r /= 3;
        }
    }
    let ll = net.log_values(&ev).unwrap();
    let z: f64 = ll.output(0).iter().map(|x| x.exp()).sum();
    assert!((z - 1.0).abs() < 1e-9, "z = {z}");
    // Marginal of var 2 given var 0 = 1.
    let mut e = Evidence::new(&net, 1);
    e.set(0, vars[0], 1).unwrap();
    let m = net.marginals(&e, 0).unwrap();
    let mut brute = [0.0; 3];
    for s in 0..n {
        if ev.get(s, vars[0]) == 1 {
            brute[ev.get(s, vars[2]) as usize] += ll.get(0, s).exp();
        }
    }
    let t: f64 = brute.iter().sum();
    for k in 0..3 {
        assert!(
            (m[2][k] - brute[k] / t).abs() < 1e-9,
            "{:?} vs {:?}",
            m[2],
            brute
        );
    }
    // MPE
    let mpe = net.mpe(&e, 0).unwrap();
    let _ = mpe;
    let mx = net.log_max_values(&ev).unwrap();
    let best = (0..n)
        .filter(|&s| ev.get(s, vars[0]) == 1)
        .map(|s| mx.get(0, s))
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(
        (mpe.log_value[0] - best).abs() < 1e-9,
        "{} vs {}",
        mpe.log_value[0],
        best
    );
    let mut e2 = Evidence::new(&net, 1);
    for &v in &vars {
        e2.set(0, v, mpe.value(v, 0)).unwrap();
    }
    let at = net.log_max_values(&e2).unwrap().get(0, 0);
    assert!((at - best).abs() < 1e-9);
}
