//! Structural validity (completeness, decomposability and the builder's
//! rules, each error naming the block) and bad parameters, outputs and
//! evidence, all reported as errors rather than panics.

use toponet_spn::learn::{Objective, gradient};
use toponet_spn::{Error, Evidence, MISSING, NetworkBuilder};

fn invalid_block(r: Result<toponet_spn::Network, Error>) -> (usize, String, String) {
    match r {
        Err(Error::Invalid {
            block,
            name,
            reason,
        }) => (block, name, reason),
        other => panic!("expected Error::Invalid, got {other:?}"),
    }
}

#[test]
fn sum_over_different_scopes_is_rejected_naming_the_block() {
    let mut b = NetworkBuilder::new();
    let (x, y) = (b.variable(2), b.variable(2));
    let lx = b.indicator(x).unwrap();
    let ly = b.indicator(y).unwrap();
    let s = b.sum(&[lx, ly], 1).unwrap();
    b.name(s, "mixed scopes");
    b.output(s, 0).unwrap();
    let (block, name, reason) = invalid_block(b.build());
    assert_eq!(block, s.index());
    assert_eq!(name, "mixed scopes");
    assert!(reason.contains("not complete"), "{reason}");
}

#[test]
fn incomplete_sum_deep_in_a_valid_network_is_found() {
    let mut b = NetworkBuilder::new();
    let v: Vec<_> = (0..4).map(|_| b.variable(3)).collect();
    let l: Vec<_> = v.iter().map(|&x| b.indicator(x).unwrap()).collect();
    let p01 = b.product(&[l[0], l[1]]).unwrap();
    let p23 = b.product(&[l[2], l[3]]).unwrap();
    let p02 = b.product(&[l[0], l[2]]).unwrap();
    let s01 = b.sum(&[p01], 2).unwrap();
    let bad = b.sum(&[p01, p02], 2).unwrap();
    let top = b.product(&[s01, p23]).unwrap();
    let root = b.sum(&[top], 1).unwrap();
    b.output(root, 0).unwrap();
    let _ = bad;
    let (block, _, _) = invalid_block(b.build());
    assert_eq!(block, bad.index());
}

#[test]
fn product_over_overlapping_scopes_is_rejected_naming_the_block() {
    let mut b = NetworkBuilder::new();
    let (x, y) = (b.variable(2), b.variable(2));
    let lx = b.indicator(x).unwrap();
    let ly = b.indicator(y).unwrap();
    let cx = b.categorical(x, 2).unwrap();
    let good = b.product(&[lx, ly]).unwrap();
    let p = b.product(&[good, cx]).unwrap();
    b.output(p, 0).unwrap();
    let (block, _, reason) = invalid_block(b.build());
    assert_eq!(block, p.index());
    assert!(reason.contains("not decomposable"), "{reason}");
}

#[test]
fn elementwise_product_over_overlapping_scopes_is_rejected() {
    let mut b = NetworkBuilder::new();
    let x = b.variable(2);
    let a = b.categorical(x, 2).unwrap();
    let c = b.categorical(x, 2).unwrap();
    let p = b.elementwise_product(&[a, c]).unwrap();
    b.output(p, 0).unwrap();
    assert_eq!(invalid_block(b.build()).0, p.index());
}

#[test]
fn builder_rules_are_errors_naming_the_block() {
    let mut b = NetworkBuilder::new();
    let x = b.variable(2);
    let y = b.variable(3);
    let lx = b.indicator(x).unwrap();
    let ly = b.indicator(y).unwrap();
    // Soft evidence on a hard variable.
    assert!(matches!(
        b.soft_evidence(x),
        Err(Error::Invalid { block: 2, .. })
    ));
    // Unknown variables, for every leaf kind.
    assert!(matches!(
        b.indicator(toponet_spn::VarId(9)),
        Err(Error::Invalid { block: 2, .. })
    ));
    assert!(matches!(
        b.soft_evidence(toponet_spn::VarId(9)),
        Err(Error::Invalid { block: 2, .. })
    ));
    assert!(matches!(
        b.categorical(toponet_spn::VarId(9), 2),
        Err(Error::Invalid { block: 2, .. })
    ));
    // Children that do not exist yet.
    assert!(matches!(
        b.product(&[lx, toponet_spn::BlockId(7)]),
        Err(Error::Invalid { block: 2, .. })
    ));
    // Element-wise products need equal channel counts; products and sums need children.
    assert!(matches!(
        b.elementwise_product(&[lx, ly]),
        Err(Error::Invalid { block: 2, .. })
    ));
    assert!(matches!(
        b.product(&[]),
        Err(Error::Invalid { block: 2, .. })
    ));
    assert!(matches!(
        b.sum(&[], 2),
        Err(Error::Invalid { block: 2, .. })
    ));
    // Nothing was added by the failures.
    assert_eq!(b.len(), 2);
    // Outputs.
    assert!(matches!(b.output(lx, 2), Err(Error::Mismatch(_))));
    assert!(matches!(
        b.output(toponet_spn::BlockId(5), 0),
        Err(Error::Mismatch(_))
    ));
    assert!(matches!(
        NetworkBuilder::new().build(),
        Err(Error::Mismatch(_))
    ));
}

#[test]
fn bad_parameters_are_rejected() {
    let mut b = NetworkBuilder::new();
    let x = b.variable(2);
    let l = b.indicator(x).unwrap();
    let s = b.sum(&[l], 2).unwrap();
    b.output(s, 0).unwrap();
    let mut net = b.build().unwrap();
    let before = net.params().to_vec();
    for p in [vec![0.5, 0.5, 0.7, 0.3, 0.1], vec![0.5, 0.5, 0.6, 0.3]] {
        assert!(net.set_params(p).is_err());
    }
    assert!(matches!(
        net.set_params(vec![0.5, 0.5, 1.5, -0.5]),
        Err(Error::InvalidParams(_))
    ));
    assert!(matches!(
        net.set_params(vec![0.5, 0.5, f64::NAN, 0.5]),
        Err(Error::InvalidParams(_))
    ));
    assert!(matches!(
        net.set_params(vec![0.5, 0.5, f64::INFINITY, 0.0]),
        Err(Error::InvalidParams(_))
    ));
    assert_eq!(net.params(), &before[..]);
    net.set_params(vec![0.25, 0.75, 1.0, 0.0]).unwrap();
}

#[test]
fn bad_evidence_is_an_error() {
    let mut b = NetworkBuilder::new();
    let x = b.variable(3);
    let y = b.soft_variable(2);
    let lx = b.indicator(x).unwrap();
    let ly = b.soft_evidence(y).unwrap();
    let p = b.product(&[lx, ly]).unwrap();
    let s = b.sum(&[p], 2).unwrap();
    b.output(s, 0).unwrap();
    b.output(s, 1).unwrap();
    let net = b.build().unwrap();
    let mut ev = Evidence::new(&net, 2);
    assert!(matches!(ev.set(0, x, 3), Err(Error::Evidence(_))));
    assert!(matches!(ev.set(2, x, 0), Err(Error::Evidence(_))));
    assert!(matches!(
        ev.set(0, toponet_spn::VarId(5), 0),
        Err(Error::Evidence(_))
    ));
    ev.set(0, x, MISSING).unwrap();
    assert!(matches!(
        ev.set_soft(0, y, &[0.0, f64::NAN]),
        Err(Error::Evidence(_))
    ));
    assert!(matches!(
        ev.set_soft(0, y, &[f64::INFINITY, 0.0]),
        Err(Error::Evidence(_))
    ));
    assert!(matches!(
        ev.set_soft(0, y, &[0.0, 0.0, 0.0]),
        Err(Error::Evidence(_))
    ));
    assert!(matches!(
        ev.set_soft(0, x, &[0.0, 0.0, 0.0]),
        Err(Error::Evidence(_))
    ));
    ev.set_soft(0, y, &[f64::NEG_INFINITY, -3.0]).unwrap();
    // A failed call leaves the evidence as it was.
    let ok = ev.clone();
    let _ = ev.set_soft(1, y, &[1.0, f64::NAN]);
    assert_eq!(ev, ok);

    // Evidence of another network, bad outputs and labels.
    let mut b2 = NetworkBuilder::new();
    let z = b2.variable(2);
    let lz = b2.indicator(z).unwrap();
    b2.output(lz, 0).unwrap();
    let other = Evidence::new(&b2.build().unwrap(), 2);
    assert!(matches!(net.log_values(&other), Err(Error::Mismatch(_))));
    assert!(matches!(
        net.leaf_derivatives(&other, 0),
        Err(Error::Mismatch(_))
    ));
    assert!(matches!(net.mpe(&other, 0), Err(Error::Mismatch(_))));
    assert!(matches!(
        net.leaf_derivatives(&ev, 2),
        Err(Error::Mismatch(_))
    ));
    assert!(matches!(net.mpe(&ev, 2), Err(Error::Mismatch(_))));
    assert!(matches!(
        net.conditional(&ev, &Evidence::new(&net, 1), 0),
        Err(Error::Mismatch(_))
    ));
    assert!(gradient(&net, &other, &Objective::Generative { output: 0 }).is_err());
    assert!(gradient(&net, &ev, &Objective::Generative { output: 2 }).is_err());
    let disc_smoothed = |labels: Vec<u32>, classes: Vec<usize>, smoothing: f64| {
        let obj = Objective::Discriminative {
            classes,
            labels,
            smoothing,
        };
        gradient(&net, &ev, &obj)
    };
    let disc = |labels, classes| disc_smoothed(labels, classes, 0.0);
    assert!(disc(vec![0], vec![0, 1]).is_err());
    assert!(disc(vec![0, 2], vec![0, 1]).is_err());
    assert!(disc(vec![0, 1], vec![0, 4]).is_err());
    assert!(disc(vec![0, MISSING], vec![0, 1]).is_ok());
    assert!(disc_smoothed(vec![0, 1], vec![0, 1], 0.1).is_ok());
    for bad in [-0.1, 1.0, f64::NAN] {
        assert!(disc_smoothed(vec![0, 1], vec![0, 1], bad).is_err(), "{bad}");
    }
}

/// An outer product of 70 two-channel blocks has 2^70 channels: computing
/// the count used to overflow (a panic in debug, a wrong count in release).
#[test]
fn huge_outer_product_is_an_error_not_an_overflow() {
    let mut b = NetworkBuilder::new();
    let leaves: Vec<_> = (0..70)
        .map(|_| {
            let v = b.variable(2);
            b.indicator(v).unwrap()
        })
        .collect();
    assert!(matches!(
        b.product(&leaves),
        Err(Error::Invalid { block: 70, .. })
    ));
    assert!(matches!(
        b.product(&leaves[..40]),
        Err(Error::Invalid { block: 70, .. })
    ));
    let p = b.product(&leaves[..20]).unwrap();
    assert_eq!(b.channels(p), 1 << 20);
}
