//! Shared helpers of the integration tests: random valid networks of every
//! block kind and brute-force enumeration of their complete assignments.

#![allow(dead_code)]

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toponet_spn::generate::{Dense, RatSpn};
use toponet_spn::{BlockId, Evidence, MISSING, Network, NetworkBuilder, VarId};

/// A network with its variables (all in the scope of every output).
pub struct Case {
    pub net: Network,
    pub vars: Vec<VarId>,
    pub arity: Vec<u32>,
    pub soft: Vec<bool>,
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A dense SPN with random weights over `n` indicator leaves of `arity`.
pub fn dense_case(seed: u64, n: usize, arity: u32, roots: usize) -> Case {
    dense_case_up_to(seed, n, arity, roots, 3)
}

/// [`dense_case`] with products of up to `max_subsets` children.
pub fn dense_case_up_to(seed: u64, n: usize, arity: u32, roots: usize, max_subsets: usize) -> Case {
    let mut r = rng(seed);
    let mut b = NetworkBuilder::new();
    let vars: Vec<VarId> = (0..n).map(|_| b.variable(arity)).collect();
    let leaves: Vec<BlockId> = vars.iter().map(|&v| b.indicator(v).unwrap()).collect();
    let g = Dense {
        decompositions: r.random_range(1..=3),
        subsets: r.random_range(2..=max_subsets),
        mixtures: r.random_range(1..=3),
        input_mixtures: r.random_range(0..=2),
    };
    let root = g.generate(&mut b, &leaves, roots, &mut r).unwrap();
    hard_case(b, root, roots, &mut r, vars, arity)
}

/// Declares channels `0..roots` of `root` the outputs, builds, randomises
/// the weights, and describes the hard variables `vars` of `arity`.
fn hard_case(
    mut b: NetworkBuilder,
    root: BlockId,
    roots: usize,
    r: &mut ChaCha8Rng,
    vars: Vec<VarId>,
    arity: u32,
) -> Case {
    for k in 0..roots {
        b.output(root, k as u32).unwrap();
    }
    let mut net = b.build().unwrap();
    net.randomize(r);
    let n = vars.len();
    Case {
        net,
        vars,
        arity: vec![arity; n],
        soft: vec![false; n],
    }
}

/// A RAT-SPN with random weights over `n` variables of `arity`.
pub fn rat_case(seed: u64, n: usize, arity: u32, roots: usize) -> Case {
    let mut r = rng(seed);
    let mut b = NetworkBuilder::new();
    let vars: Vec<VarId> = (0..n).map(|_| b.variable(arity)).collect();
    let g = RatSpn {
        depth: r.random_range(1..=3),
        repetitions: r.random_range(1..=3),
        sums: r.random_range(1..=3),
        leaves: r.random_range(1..=3),
    };
    let root = g.generate(&mut b, &vars, roots, &mut r).unwrap();
    hard_case(b, root, roots, &mut r, vars, arity)
}

/// A random hand-built network over `n` variables of arity 2 or 3 (soft with
/// probability `p_soft`), using every block kind: indicator, categorical and
/// soft-evidence leaves, outer and element-wise products, sums over one or
/// several children. Soft variables only ever appear in soft-evidence leaves.
pub fn hand_built_case(seed: u64, n: usize, p_soft: f64, roots: usize) -> Case {
    let mut r = rng(seed);
    let mut b = NetworkBuilder::new();
    let mut vars = Vec::new();
    let mut arity = Vec::new();
    let mut soft = Vec::new();
    for _ in 0..n {
        let a = r.random_range(2..=3);
        let s = r.random::<f64>() < p_soft;
        vars.push(if s { b.soft_variable(a) } else { b.variable(a) });
        arity.push(a);
        soft.push(s);
    }
    let all: Vec<usize> = (0..n).collect();
    let top = region(&mut b, &mut r, &vars, &soft, &all, 0);
    let root = b.sum(&[top], roots as u32).unwrap();
    for k in 0..roots {
        b.output(root, k as u32).unwrap();
    }
    let mut net = b.build().unwrap();
    net.randomize(&mut r);
    Case {
        net,
        vars,
        arity,
        soft,
    }
}

fn leaf(b: &mut NetworkBuilder, r: &mut ChaCha8Rng, v: VarId, soft: bool) -> BlockId {
    if soft {
        return b.soft_evidence(v).unwrap();
    }
    if r.random::<bool>() {
        b.indicator(v).unwrap()
    } else {
        b.categorical(v, r.random_range(1..=3)).unwrap()
    }
}

/// A block over `set` with at most a few channels.
fn region(
    b: &mut NetworkBuilder,
    r: &mut ChaCha8Rng,
    vars: &[VarId],
    soft: &[bool],
    set: &[usize],
    depth: usize,
) -> BlockId {
    if set.len() == 1 {
        let v = set[0];
        let first = leaf(b, r, vars[v], soft[v]);
        return match r.random_range(0..3) {
            0 => first,
            1 => b.sum(&[first], r.random_range(1..=3)).unwrap(),
            _ => {
                // A sum over several leaf blocks of the same variable.
                let second = leaf(b, r, vars[v], soft[v]);
                b.sum(&[first, second], r.random_range(1..=3)).unwrap()
            }
        };
    }
    let decompositions = if depth < 2 { r.random_range(1..=2) } else { 1 };
    let mut products = Vec::new();
    for _ in 0..decompositions {
        let mut perm = set.to_vec();
        perm.shuffle(r);
        let k = if perm.len() >= 3 {
            r.random_range(2..=3)
        } else {
            2
        };
        let parts: Vec<Vec<usize>> = (0..k)
            .map(|p| perm[p * perm.len() / k..(p + 1) * perm.len() / k].to_vec())
            .collect();
        let mut kids: Vec<BlockId> = parts
            .iter()
            .map(|p| region(b, r, vars, soft, p, depth + 1))
            .collect();
        if r.random::<bool>() {
            // Element-wise product: bring every child to a common channel count.
            let c = r.random_range(1..=3);
            kids = kids.into_iter().map(|k| b.sum(&[k], c).unwrap()).collect();
            products.push(b.elementwise_product(&kids).unwrap());
        } else {
            // Keep outer products small.
            kids = kids
                .into_iter()
                .map(|k| {
                    if b.channels(k) > 3 {
                        b.sum(&[k], 2).unwrap()
                    } else {
                        k
                    }
                })
                .collect();
            products.push(b.product(&kids).unwrap());
        }
    }
    b.sum(&products, r.random_range(1..=3)).unwrap()
}

/// Every complete assignment of variables with these arities, in order
/// (first variable fastest).
pub fn assignments(arity: &[u32]) -> Vec<Vec<u32>> {
    let total: usize = arity.iter().map(|&a| a as usize).product();
    (0..total)
        .map(|mut s| {
            arity
                .iter()
                .map(|&a| {
                    let x = (s % a as usize) as u32;
                    s /= a as usize;
                    x
                })
                .collect()
        })
        .collect()
}

/// Evidence holding the given complete assignments (soft log-weights 0).
pub fn complete_evidence(case: &Case, xs: &[Vec<u32>]) -> Evidence {
    let mut ev = Evidence::new(&case.net, xs.len());
    for (i, x) in xs.iter().enumerate() {
        for (v, &xv) in x.iter().enumerate() {
            ev.set(i, case.vars[v], xv).unwrap();
        }
    }
    ev
}

/// A batch of random partial evidence and the soft log-weights it holds
/// (`soft[sample][var]`, empty for hard variables).
pub struct Batch {
    pub ev: Evidence,
    pub soft: Vec<Vec<Vec<f64>>>,
}

/// Random partial evidence: each variable missing with probability
/// `p_missing`; soft variables get random log-weights in [-1, 1]
/// (occasionally one `-inf`) if `with_soft`.
pub fn random_evidence(
    case: &Case,
    len: usize,
    p_missing: f64,
    with_soft: bool,
    r: &mut ChaCha8Rng,
) -> Batch {
    let mut ev = Evidence::new(&case.net, len);
    let mut soft = Vec::with_capacity(len);
    for i in 0..len {
        let mut row = Vec::new();
        for (v, &var) in case.vars.iter().enumerate() {
            let x = if r.random::<f64>() < p_missing {
                MISSING
            } else {
                r.random_range(0..case.arity[v])
            };
            ev.set(i, var, x).unwrap();
            let mut w = Vec::new();
            if case.soft[v] && with_soft {
                w = (0..case.arity[v])
                    .map(|_| 2.0 * r.random::<f64>() - 1.0)
                    .collect();
                if r.random::<f64>() < 0.1 {
                    w[0] = f64::NEG_INFINITY;
                }
                ev.set_soft(i, var, &w).unwrap();
            }
            row.push(w);
        }
        soft.push(row);
    }
    Batch { ev, soft }
}

/// A reference that a sample's evidence allows `x`.
pub fn consistent(case: &Case, ev: &Evidence, i: usize, x: &[u32]) -> bool {
    case.vars.iter().zip(x).all(|(&v, &xv)| {
        let e = ev.get(i, v);
        e == MISSING || e == xv
    })
}

/// `sum_v w_v(x_v)`: the log of the soft weights that the complete
/// assignment `x` collects (`soft[v]` empty for weight 1).
pub fn soft_log_weight(soft: &[Vec<f64>], x: &[u32]) -> f64 {
    soft.iter()
        .zip(x)
        .map(|(w, &xv)| if w.is_empty() { 0.0 } else { w[xv as usize] })
        .sum()
}

/// `ln sum exp`, for references.
pub fn lse(xs: impl IntoIterator<Item = f64>) -> f64 {
    let v: Vec<f64> = xs.into_iter().collect();
    let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

/// Asserts two log values agree to `tol` (relative in linear space), with
/// `-inf` only equal to `-inf`.
pub fn assert_log_close(a: f64, b: f64, tol: f64, what: &str) {
    if a == f64::NEG_INFINITY || b == f64::NEG_INFINITY {
        assert!(a == b || (a.max(b) < -700.0), "{what}: {a} vs {b}");
        return;
    }
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}
