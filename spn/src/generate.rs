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
            let leaf = self.region(b, inputs, set, channels, memo, mixed, rng, false)?;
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
            let mut perm = key.clone();
            perm.shuffle(rng);
            // Near-equal sizes, random membership.
            let mut parts: Vec<Vec<usize>> = (0..k)
                .map(|p| {
                    let lo = p * perm.len() / k;
                    let hi = (p + 1) * perm.len() / k;
                    let mut s = perm[lo..hi].to_vec();
                    s.sort_unstable();
                    s
                })
                .collect();
            parts.sort();
            if seen.contains(&parts) {
                continue;
            }
            let mut children = Vec::with_capacity(k);
            for p in &parts {
                children.push(self.region(b, inputs, p, self.mixtures, memo, mixed, rng, false)?);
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
