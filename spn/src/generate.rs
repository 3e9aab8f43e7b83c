//! Structure generators: dense random SPNs (Poon & Domingos, libspn's
//! `DenseSPNGenerator`) and RAT-SPNs (Peharz et al. 2019).
//!
//! Both add blocks to a [`NetworkBuilder`] and return the block of their
//! root region, so generated networks compose: the place model puts one
//! dense SPN over the outputs of eight dense view SPNs.

use std::collections::HashMap;

use rand::Rng;
use rand::seq::SliceRandom;

use crate::Error;
use crate::network::{BlockId, NetworkBuilder, VarId};

/// Parameters of the dense random generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Dense {
    /// Distinct random partitions of each region's scope.
    pub decompositions: usize,
    /// Number of subsets each scope is split into (fewer if it is smaller).
    pub subsets: usize,
    /// Sums (channels) per internal region.
    pub mixtures: usize,
    /// Sums over each input's channels; 0 feeds the inputs in directly.
    pub input_mixtures: usize,
}

impl Dense {
    /// Generates a dense SPN over `inputs` (blocks with pairwise disjoint
    /// scopes, e.g. indicator leaves or other SPNs' roots) whose root region
    /// has `root_channels` sums. Identical sub-scopes share one sub-SPN.
    pub fn generate(
        &self,
        b: &mut NetworkBuilder,
        inputs: &[BlockId],
        root_channels: usize,
        rng: &mut impl Rng,
    ) -> Result<BlockId, Error> {
        self.generate_laid_out(b, inputs, Layout::Unordered, root_channels, rng)
    }

    /// [`Dense::generate`] with the inputs laid out in space: each region
    /// is split into pieces that are contiguous in `layout` (rectangles of
    /// a grid, arcs of a cycle), so every sum mixes over inputs that lie
    /// together, as in Poon and Domingos' image SPNs. Where to cut is
    /// drawn from `rng`; [`Layout::Unordered`] is [`Dense::generate`].
    pub fn generate_laid_out(
        &self,
        b: &mut NetworkBuilder,
        inputs: &[BlockId],
        layout: Layout,
        root_channels: usize,
        rng: &mut impl Rng,
    ) -> Result<BlockId, Error> {
        match layout {
            Layout::Unordered => {}
            Layout::Grid { rows, cols } if rows * cols == inputs.len() && rows * cols > 0 => {}
            Layout::Cycle if !inputs.is_empty() => {}
            _ => {
                return Err(Error::Mismatch(format!(
                    "layout {layout:?} does not fit {} inputs",
                    inputs.len()
                )));
            }
        }
        if inputs.is_empty() {
            return Err(Error::Mismatch(
                "a dense SPN needs at least one input".into(),
            ));
        }
        if self.decompositions == 0 || self.subsets < 2 || self.mixtures == 0 {
            return Err(Error::Mismatch(format!(
                "dense generator needs decompositions >= 1, subsets >= 2, mixtures >= 1; got {self:?}"
            )));
        }
        let mut memo: HashMap<Vec<usize>, BlockId> = HashMap::new();
        let mut inputs_mixed: Vec<Option<BlockId>> = vec![None; inputs.len()];
        let all: Vec<usize> = (0..inputs.len()).collect();
        let root = self.region(
            b,
            inputs,
            layout,
            &all,
            root_channels.max(1),
            &mut memo,
            &mut inputs_mixed,
            rng,
            true,
        )?;
        Ok(root)
    }

    #[allow(clippy::too_many_arguments)]
    fn region(
        &self,
        b: &mut NetworkBuilder,
        inputs: &[BlockId],
        layout: Layout,
        set: &[usize],
        channels: usize,
        memo: &mut HashMap<Vec<usize>, BlockId>,
        mixed: &mut Vec<Option<BlockId>>,
        rng: &mut impl Rng,
        is_root: bool,
    ) -> Result<BlockId, Error> {
        if set.len() == 1 && !is_root {
            let i = set[0];
            if let Some(m) = mixed[i] {
                return Ok(m);
            }
            let m = if self.input_mixtures == 0 {
                inputs[i]
            } else {
                b.sum(&[inputs[i]], self.input_mixtures as u32)?
            };
            mixed[i] = Some(m);
            return Ok(m);
        }
        if set.len() == 1 {
            let leaf = self.region(b, inputs, layout, set, channels, memo, mixed, rng, false)?;
            return b.sum(&[leaf], channels as u32);
        }
        let mut key = set.to_vec();
        key.sort_unstable();
        if !is_root && let Some(&id) = memo.get(&key) {
            return Ok(id);
        }
        let k = self.subsets.min(set.len());
        let mut seen: Vec<Vec<Vec<usize>>> = Vec::new();
        let mut products = Vec::new();
        for _ in 0..self.decompositions {
            let mut parts = match layout {
                Layout::Unordered => {
                    let mut perm = key.clone();
                    perm.shuffle(rng);
                    // Near-equal sizes, random membership.
                    (0..k)
                        .map(|p| {
                            let lo = p * perm.len() / k;
                            let hi = (p + 1) * perm.len() / k;
                            let mut s = perm[lo..hi].to_vec();
                            s.sort_unstable();
                            s
                        })
                        .collect()
                }
                Layout::Grid { cols, .. } => split_rectangle(&key, cols, k, rng),
                Layout::Cycle => split_arc(&key, inputs.len(), k, rng),
            };
            parts.sort();
            if seen.contains(&parts) {
                continue;
            }
            let mut children = Vec::with_capacity(k);
            for p in &parts {
                children.push(self.region(
                    b,
                    inputs,
                    layout,
                    p,
                    self.mixtures,
                    memo,
                    mixed,
                    rng,
                    false,
                )?);
            }
            seen.push(parts);
            products.push(b.product(&children)?);
        }
        let id = b.sum(&products, channels as u32)?;
        if !is_root {
            memo.insert(key, id);
        }
        Ok(id)
    }
}

/// How the inputs of a dense SPN lie in space (see
/// [`Dense::generate_laid_out`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layout {
    /// No order: regions split into random subsets.
    Unordered,
    /// A `rows` x `cols` grid, input `r * cols + c` at (r, c): regions are
    /// rectangles, split across one axis.
    Grid {
        /// Rows of the grid.
        rows: usize,
        /// Columns of the grid.
        cols: usize,
    },
    /// A cycle, input `i` next to `i - 1` and `i + 1` modulo their number:
    /// regions are arcs (the whole cycle opened at a random input).
    Cycle,
}

/// The `k - 1` cut points (strictly increasing, in `1..len`) that split
/// `0..len` into `k` near-equal pieces (fewer if `len < k`), each cut moved
/// at random by up to a quarter of a piece.
fn cuts(len: usize, k: usize, rng: &mut impl Rng) -> Vec<usize> {
    let k = k.min(len);
    let jitter = len / (4 * k);
    let mut out = Vec::with_capacity(k - 1);
    let mut last = 0;
    for p in 1..k {
        let base = p * len / k;
        let lo = base.saturating_sub(jitter).max(last + 1);
        // Leave room for the cuts still to come.
        let hi = (base + jitter).min(len - (k - p));
        let c = if hi > lo {
            rng.random_range(lo..=hi)
        } else {
            lo
        };
        out.push(c);
        last = c;
    }
    out
}

/// A rectangle of a grid with `cols` columns (given by its sorted cells)
/// cut into `k` contiguous pieces across its rows or its columns, the axis
/// drawn in proportion to the cuts it allows.
fn split_rectangle(set: &[usize], cols: usize, k: usize, rng: &mut impl Rng) -> Vec<Vec<usize>> {
    let (r0, c0) = (set[0] / cols, set[0] % cols);
    let last = set[set.len() - 1];
    let (r1, c1) = (last / cols + 1, last % cols + 1);
    let (h, w) = (r1 - r0, c1 - c0);
    debug_assert_eq!(h * w, set.len(), "a region of a grid is a rectangle");
    let across_rows = w < 2 || (h >= 2 && rng.random_range(0..(h - 1) + (w - 1)) < h - 1);
    let len = if across_rows { h } else { w };
    let mut bounds = vec![0];
    bounds.extend(cuts(len, k, rng));
    bounds.push(len);
    bounds
        .windows(2)
        .map(|b| {
            let (ra, rb, ca, cb) = if across_rows {
                (r0 + b[0], r0 + b[1], c0, c1)
            } else {
                (r0, r1, c0 + b[0], c0 + b[1])
            };
            (ra..rb)
                .flat_map(|r| (ca..cb).map(move |c| r * cols + c))
                .collect()
        })
        .collect()
}

/// An arc of a cycle of `n` (given by its sorted members) cut into `k`
/// contiguous arcs; the whole cycle is opened at a random member first.
fn split_arc(set: &[usize], n: usize, k: usize, rng: &mut impl Rng) -> Vec<Vec<usize>> {
    let start = if set.len() == n {
        rng.random_range(0..n)
    } else {
        // The member whose predecessor is not one.
        *set.iter()
            .find(|&&i| set.binary_search(&((i + n - 1) % n)).is_err())
            .expect("a proper arc has a first member")
    };
    let arc: Vec<usize> = (0..set.len()).map(|j| (start + j) % n).collect();
    let mut bounds = vec![0];
    bounds.extend(cuts(arc.len(), k, rng));
    bounds.push(arc.len());
    bounds
        .windows(2)
        .map(|b| {
            let mut s = arc[b[0]..b[1]].to_vec();
            s.sort_unstable();
            s
        })
        .collect()
}

/// Parameters of a RAT-SPN: random region graph of binary splits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct RatSpn {
    /// Number of binary splits from the root to the leaf regions.
    pub depth: usize,
    /// Independent random region trees mixed at the root.
    pub repetitions: usize,
    /// Sums per internal region.
    pub sums: usize,
    /// Distributions (channels) per leaf region.
    pub leaves: usize,
}

impl RatSpn {
    /// Generates a RAT-SPN over `vars` with `root_channels` roots (e.g. one
    /// per class); leaf regions are factorised categorical distributions.
    pub fn generate(
        &self,
        b: &mut NetworkBuilder,
        vars: &[VarId],
        root_channels: usize,
        rng: &mut impl Rng,
    ) -> Result<BlockId, Error> {
        if vars.is_empty() || self.repetitions == 0 || self.sums == 0 || self.leaves == 0 {
            return Err(Error::Mismatch(format!(
                "RAT-SPN over {} variables with {self:?}",
                vars.len()
            )));
        }
        let mut tops = Vec::new();
        for _ in 0..self.repetitions {
            let mut perm = vars.to_vec();
            perm.shuffle(rng);
            tops.push(self.region(b, &perm, 0)?);
        }
        b.sum(&tops, root_channels.max(1) as u32)
    }

    fn region(
        &self,
        b: &mut NetworkBuilder,
        vars: &[VarId],
        level: usize,
    ) -> Result<BlockId, Error> {
        if level == self.depth || vars.len() < 2 {
            let leaves: Vec<BlockId> = vars
                .iter()
                .map(|&v| b.categorical(v, self.leaves as u32))
                .collect::<Result<_, _>>()?;
            return if leaves.len() == 1 {
                Ok(leaves[0])
            } else {
                b.elementwise_product(&leaves)
            };
        }
        let mid = vars.len() / 2;
        let left = self.region(b, &vars[..mid], level + 1)?;
        let right = self.region(b, &vars[mid..], level + 1)?;
        let p = b.product(&[left, right])?;
        if level == 0 {
            return Ok(p);
        }
        b.sum(&[p], self.sums as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn is_rectangle(s: &[usize], cols: usize) -> bool {
        let (r0, c0) = (s[0] / cols, s[0] % cols);
        let l = s[s.len() - 1];
        let (r1, c1) = (l / cols + 1, l % cols + 1);
        c1 > c0
            && (r1 - r0) * (c1 - c0) == s.len()
            && s.iter().all(|&i| (c0..c1).contains(&(i % cols)))
    }

    /// Every split of a rectangle covers it exactly once with `k` (or as
    /// many as fit) rectangles, and both axes get cut.
    #[test]
    fn rectangles_split_into_rectangles() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (rows, cols) = (7, 21);
        let mut axes = [0usize; 2];
        for _ in 0..500 {
            let r0 = rng.random_range(0..rows);
            let r1 = rng.random_range(r0 + 1..=rows);
            let c0 = rng.random_range(0..cols);
            let c1 = rng.random_range(c0 + 1..=cols);
            let set: Vec<usize> = (r0..r1)
                .flat_map(|r| (c0..c1).map(move |c| r * cols + c))
                .collect();
            if set.len() < 2 {
                continue;
            }
            let k = rng.random_range(2..5);
            let parts = split_rectangle(&set, cols, k, &mut rng);
            assert!(parts.len() >= 2 && parts.len() <= k);
            let mut all: Vec<usize> = parts.concat();
            all.sort_unstable();
            assert_eq!(all, set);
            for p in &parts {
                assert!(!p.is_empty() && is_rectangle(p, cols), "{p:?}");
            }
            if r1 - r0 >= 2 && c1 - c0 >= 2 {
                // Cut across the rows: the first piece spans every column.
                let p = &parts[0];
                let full_width = p[0] % cols == c0 && p[p.len() - 1] % cols == c1 - 1;
                axes[usize::from(full_width)] += 1;
            }
        }
        assert!(axes[0] > 0 && axes[1] > 0, "{axes:?}");
    }

    /// Arcs split into contiguous arcs, and the whole cycle opens at
    /// different members.
    #[test]
    fn arcs_split_into_arcs() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 8;
        let contiguous = |s: &[usize]| {
            s.len() == n
                || s.iter()
                    .filter(|&&i| s.binary_search(&((i + n - 1) % n)).is_err())
                    .count()
                    == 1
        };
        let mut firsts = std::collections::HashSet::new();
        for _ in 0..200 {
            let all: Vec<usize> = (0..n).collect();
            let parts = split_arc(&all, n, 4, &mut rng);
            assert_eq!(parts.len(), 4);
            let mut cover = parts.concat();
            cover.sort_unstable();
            assert_eq!(cover, all);
            for p in &parts {
                assert!(contiguous(p), "{p:?}");
                let sub = split_arc(p, n, 2, &mut rng);
                if p.len() >= 2 {
                    assert_eq!(sub.len(), 2);
                    assert!(sub.iter().all(|s| contiguous(s)));
                }
            }
            firsts.insert(parts.iter().map(|p| p.len()).collect::<Vec<_>>());
            firsts.insert(vec![parts[0][0]]);
        }
        assert!(firsts.len() > 3);
    }

    /// A laid-out dense SPN is a valid network, normalised, and reproducible
    /// from its seed; a layout that does not fit the inputs is an error.
    #[test]
    fn laid_out_networks_are_valid_and_seeded() {
        let g = Dense {
            decompositions: 2,
            subsets: 2,
            mixtures: 2,
            input_mixtures: 2,
        };
        let build = |layout: Layout, seed: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut b = NetworkBuilder::new();
            let leaves: Vec<BlockId> = (0..12)
                .map(|_| {
                    let v = b.variable(2);
                    b.indicator(v).unwrap()
                })
                .collect();
            let root = g.generate_laid_out(&mut b, &leaves, layout, 1, &mut rng)?;
            b.output(root, 0).unwrap();
            let mut net = b.build().unwrap();
            net.randomize(&mut rng);
            Ok::<_, Error>(net)
        };
        for layout in [Layout::Grid { rows: 3, cols: 4 }, Layout::Cycle] {
            let a = build(layout, 1).unwrap();
            let b = build(layout, 1).unwrap();
            assert_eq!(a.params(), b.params());
            assert_eq!(a.blocks().len(), b.blocks().len());
            // All cells missing: a normalised network has value 1.
            let mut ev = crate::Evidence::new(&a, 1);
            for v in 0..12 {
                ev.set(0, VarId(v), crate::MISSING).unwrap();
            }
            let lv = a.log_values(&ev).unwrap();
            assert!(lv.get(0, 0).abs() < 1e-9, "{}", lv.get(0, 0));
        }
        assert!(build(Layout::Grid { rows: 5, cols: 4 }, 1).is_err());
    }
}
