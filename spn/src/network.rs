//! The network structure: variables, blocks, the builder, and the validity check.
//!
//! A network is a DAG of *blocks*. Every block is a node of the SPN holding a
//! vector of channels (EinsumNetworks and RAT-SPNs call the same idea a
//! "vectorised node"): a leaf block over one variable, a product block over
//! children with disjoint scopes, or a sum block mixing the concatenated
//! channels of children with a common scope. Blocks are stored in topological
//! order (children before parents), which the builder guarantees by
//! construction: a block can only name blocks that already exist.

use crate::Error;
use rand::Rng;

/// Index of a variable of a network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct VarId(pub u32);

/// Index of a block of a network (its position in topological order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BlockId(pub u32);

impl BlockId {
    /// The block's index as a `usize`.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// A categorical random variable of the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Variable {
    /// Number of values, at least 1.
    pub arity: u32,
    /// Whether the evidence carries a per-value log-weight for this variable
    /// ("soft evidence"), on top of its optional hard value.
    pub soft: bool,
}

/// What a block computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    /// Channel `k` is the indicator `[X = k]`; a missing value makes every
    /// indicator 1 (the variable is marginalised). Channels = arity.
    Indicator(VarId),
    /// Channel `k` is `[X = k] * exp(w_k)` with the log-weights `w` taken from
    /// the evidence (a missing hard value leaves every indicator 1). Channels = arity.
    SoftEvidence(VarId),
    /// Channel `m` is a learned categorical distribution `theta_m(X)`; a missing
    /// value gives 1 in sum mode and `max_x theta_m(x)` in max mode.
    Categorical(VarId),
    /// Outer (Cartesian) product of the children's channels; the first child's
    /// channel is the most significant digit of the output channel index.
    Product,
    /// Channel-wise product of children with equal channel counts.
    ElementwiseProduct,
    /// Each output channel is a normalised weighted sum over the concatenated
    /// channels of all children.
    Sum,
}

/// One vectorised node of the network.
#[derive(Clone, Debug, PartialEq)]
pub struct Block {
    /// What the block computes.
    pub kind: BlockKind,
    /// Inputs, all earlier in topological order.
    pub children: Vec<BlockId>,
    /// Number of output channels.
    pub channels: u32,
    /// Offset of the block's parameters in [`Network::params`]: a row-major
    /// `channels x inputs` weight matrix for sums, `channels x arity`
    /// distributions for categorical leaves, nothing otherwise.
    pub param_offset: usize,
    /// Number of input channels (sums: total channels of the children;
    /// categorical leaves: the arity).
    pub inputs: u32,
}

impl Block {
    /// Number of parameters the block owns.
    pub fn num_params(&self) -> usize {
        match self.kind {
            BlockKind::Sum | BlockKind::Categorical(_) => {
                self.channels as usize * self.inputs as usize
            }
            _ => 0,
        }
    }
}

/// A network output: one channel of one block (a root).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Output {
    /// The block holding the root.
    pub block: BlockId,
    /// The channel of that block.
    pub channel: u32,
}

/// A validated sum-product network with its parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Network {
    pub(crate) vars: Vec<Variable>,
    pub(crate) blocks: Vec<Block>,
    pub(crate) outputs: Vec<Output>,
    pub(crate) params: Vec<f64>,
    pub(crate) names: Vec<String>,
    /// Offset of each block's channels in an activation buffer, in channels.
    pub(crate) channel_offset: Vec<usize>,
    pub(crate) total_channels: usize,
    /// Offset of each soft variable's log-weights in the evidence, in values.
    pub(crate) soft_offset: Vec<usize>,
    pub(crate) total_soft: usize,
}

impl Network {
    /// The variables.
    pub fn variables(&self) -> &[Variable] {
        &self.vars
    }

    /// The blocks, in topological order.
    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    /// The outputs (roots).
    pub fn outputs(&self) -> &[Output] {
        &self.outputs
    }

    /// All parameters, linear and normalised per row.
    pub fn params(&self) -> &[f64] {
        &self.params
    }

    /// Parameters of one block (weights of a sum, distributions of a leaf).
    pub fn block_params(&self, id: BlockId) -> &[f64] {
        let b = &self.blocks[id.index()];
        &self.params[b.param_offset..b.param_offset + b.num_params()]
    }

    /// The label given to a block, or "" if none.
    pub fn name(&self, id: BlockId) -> &str {
        self.names.get(id.index()).map(String::as_str).unwrap_or("")
    }

    /// Number of free parameters in the usual sense: every weight of every sum
    /// and every probability of every categorical leaf.
    pub fn num_weights(&self) -> usize {
        self.params.len()
    }

    /// Floating-point operations of one forward evaluation of one sample in
    /// sum mode, counting a multiply-add as two (exp/log not counted).
    pub fn forward_flops(&self) -> u64 {
        let mut f = 0u64;
        for b in &self.blocks {
            let c = b.channels as u64;
            f += match b.kind {
                BlockKind::Sum => 2 * c * b.inputs as u64,
                BlockKind::Product => {
                    let n = b.children.len() as u64;
                    c * n.saturating_sub(1)
                }
                BlockKind::ElementwiseProduct => c * b.children.len() as u64,
                _ => 0,
            };
        }
        f
    }

    /// Replaces every parameter row by a random point of the simplex
    /// (uniform plus noise), reproducibly from `rng`.
    pub fn randomize(&mut self, rng: &mut impl Rng) {
        for b in &self.blocks {
            let rows = b.channels as usize;
            let cols = b.inputs as usize;
            for r in 0..rows {
                let row =
                    &mut self.params[b.param_offset + r * cols..b.param_offset + (r + 1) * cols];
                if row.is_empty() {
                    continue;
                }
                for w in row.iter_mut() {
                    *w = 0.5 + rng.random::<f64>();
                }
                let s: f64 = row.iter().sum();
                row.iter_mut().for_each(|w| *w /= s);
            }
        }
    }

    /// Sets all parameters at once (linear, normalised per row), checking them.
    pub fn set_params(&mut self, params: Vec<f64>) -> Result<(), Error> {
        if params.len() != self.params.len() {
            return Err(Error::Mismatch(format!(
                "expected {} parameters, got {}",
                self.params.len(),
                params.len()
            )));
        }
        check_rows(&self.blocks, &params)?;
        self.params = params;
        Ok(())
    }

    /// Builds a network from parts, validating everything (used by the loader).
    pub(crate) fn from_parts(
        vars: Vec<Variable>,
        blocks: Vec<Block>,
        outputs: Vec<Output>,
        params: Vec<f64>,
        names: Vec<String>,
    ) -> Result<Network, Error> {
        let mut b = NetworkBuilder {
            vars,
            blocks: Vec::new(),
            outputs: Vec::new(),
            names: Vec::new(),
            num_params: 0,
        };
        for (i, blk) in blocks.iter().enumerate() {
            let name = names.get(i).cloned().unwrap_or_default();
            let id = b.push(blk.kind, blk.children.clone(), Some(blk.channels), &name)?;
            let got = &b.blocks[id.index()];
            if got.param_offset != blk.param_offset || got.inputs != blk.inputs {
                return Err(Error::Mismatch(format!(
                    "block {i}: inconsistent parameter layout"
                )));
            }
        }
        for o in outputs {
            b.output(o.block, o.channel)?;
        }
        let mut net = b.build()?;
        net.set_params(params)?;
        Ok(net)
    }
}

fn check_rows(blocks: &[Block], params: &[f64]) -> Result<(), Error> {
    for (i, b) in blocks.iter().enumerate() {
        let cols = b.inputs as usize;
        for r in 0..b.channels as usize {
            if b.num_params() == 0 {
                break;
            }
            let row = &params[b.param_offset + r * cols..b.param_offset + (r + 1) * cols];
            if row.iter().any(|w| !w.is_finite() || *w < 0.0) {
                return Err(Error::InvalidParams(format!(
                    "block {i} row {r}: weights must be finite and non-negative"
                )));
            }
            let s: f64 = row.iter().sum();
            if (s - 1.0).abs() > 1e-6 {
                return Err(Error::InvalidParams(format!(
                    "block {i} row {r}: weights sum to {s}, not 1"
                )));
            }
        }
    }
    Ok(())
}

/// Builds a network block by block; [`NetworkBuilder::build`] validates it.
///
/// Parameters start uniform; call [`Network::randomize`] for a random start.
#[derive(Debug, Default)]
pub struct NetworkBuilder {
    vars: Vec<Variable>,
    blocks: Vec<Block>,
    outputs: Vec<Output>,
    names: Vec<String>,
    num_params: usize,
}

impl NetworkBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Declares a categorical variable with hard evidence only.
    pub fn variable(&mut self, arity: u32) -> VarId {
        self.vars.push(Variable {
            arity: arity.max(1),
            soft: false,
        });
        VarId(self.vars.len() as u32 - 1)
    }

    /// Declares a categorical variable that also takes soft evidence.
    pub fn soft_variable(&mut self, arity: u32) -> VarId {
        self.vars.push(Variable {
            arity: arity.max(1),
            soft: true,
        });
        VarId(self.vars.len() as u32 - 1)
    }

    /// The variables declared so far.
    pub fn variables(&self) -> &[Variable] {
        &self.vars
    }

    /// Channels of an existing block.
    pub fn channels(&self, id: BlockId) -> u32 {
        self.blocks[id.index()].channels
    }

    /// Number of blocks so far.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// Whether no block exists yet.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    fn push(
        &mut self,
        kind: BlockKind,
        children: Vec<BlockId>,
        channels: Option<u32>,
        name: &str,
    ) -> Result<BlockId, Error> {
        let id = self.blocks.len() as u32;
        for c in &children {
            if c.0 >= id {
                return Err(Error::Invalid {
                    block: id as usize,
                    name: name.to_string(),
                    reason: format!("child {} does not precede it", c.0),
                });
            }
        }
        let var_arity = |v: VarId| -> Result<u32, Error> {
            self.vars
                .get(v.0 as usize)
                .map(|x| x.arity)
                .ok_or_else(|| Error::Invalid {
                    block: id as usize,
                    name: name.to_string(),
                    reason: format!("unknown variable {}", v.0),
                })
        };
        let invalid = |reason: String| Error::Invalid {
            block: id as usize,
            name: name.to_string(),
            reason,
        };
        let child_ch: Vec<u32> = children
            .iter()
            .map(|c| self.blocks[c.index()].channels)
            .collect();
        let declared = channels;
        let (channels, inputs) = match kind {
            BlockKind::Indicator(v) => {
                if !children.is_empty() {
                    return Err(invalid("a leaf has no children".into()));
                }
                (var_arity(v)?, 0)
            }
            BlockKind::SoftEvidence(v) => {
                if !children.is_empty() {
                    return Err(invalid("a leaf has no children".into()));
                }
                // Arity first: it also rejects an unknown variable.
                let a = var_arity(v)?;
                if !self.vars[v.0 as usize].soft {
                    return Err(invalid(format!("variable {} was not declared soft", v.0)));
                }
                (a, 0)
            }
            BlockKind::Categorical(v) => {
                if !children.is_empty() {
                    return Err(invalid("a leaf has no children".into()));
                }
                let a = var_arity(v)?;
                (channels.unwrap_or(1).max(1), a)
            }
            BlockKind::Product => {
                if children.is_empty() {
                    return Err(invalid("a product needs children".into()));
                }
                // Checked: 64 two-channel children already overflow a u64.
                let n = child_ch
                    .iter()
                    .try_fold(1u64, |acc, &c| acc.checked_mul(c as u64));
                let n = match n {
                    Some(n) if n <= u32::MAX as u64 / 2 => n,
                    _ => {
                        return Err(invalid(format!(
                            "outer product of channels {child_ch:?} is too large"
                        )));
                    }
                };
                (n as u32, 0)
            }
            BlockKind::ElementwiseProduct => {
                if children.is_empty() {
                    return Err(invalid("a product needs children".into()));
                }
                if child_ch.iter().any(|&c| c != child_ch[0]) {
                    return Err(invalid(format!(
                        "element-wise product of unequal channel counts {child_ch:?}"
                    )));
                }
                (child_ch[0], 0)
            }
            BlockKind::Sum => {
                if children.is_empty() {
                    return Err(invalid("a sum needs children".into()));
                }
                (channels.unwrap_or(1).max(1), child_ch.iter().sum())
            }
        };
        if let Some(c) = declared
            && !matches!(kind, BlockKind::Sum | BlockKind::Categorical(_))
            && c != channels_check(kind, &child_ch, &self.vars)
        {
            return Err(invalid(format!(
                "declared {c} channels, computes {}",
                channels_check(kind, &child_ch, &self.vars)
            )));
        }
        let block = Block {
            kind,
            children,
            channels,
            param_offset: self.num_params,
            inputs,
        };
        self.num_params += block.num_params();
        self.blocks.push(block);
        self.names.push(name.to_string());
        Ok(BlockId(id))
    }

    /// An indicator leaf over `var`.
    pub fn indicator(&mut self, var: VarId) -> Result<BlockId, Error> {
        self.push(BlockKind::Indicator(var), vec![], None, "")
    }

    /// A soft-evidence leaf over `var` (which must be declared soft).
    pub fn soft_evidence(&mut self, var: VarId) -> Result<BlockId, Error> {
        self.push(BlockKind::SoftEvidence(var), vec![], None, "")
    }

    /// `count` learned categorical distributions over `var`.
    pub fn categorical(&mut self, var: VarId, count: u32) -> Result<BlockId, Error> {
        self.push(BlockKind::Categorical(var), vec![], Some(count), "")
    }

    /// The outer product of the children's channels.
    pub fn product(&mut self, children: &[BlockId]) -> Result<BlockId, Error> {
        self.push(BlockKind::Product, children.to_vec(), None, "")
    }

    /// The channel-wise product of children with equal channel counts.
    pub fn elementwise_product(&mut self, children: &[BlockId]) -> Result<BlockId, Error> {
        self.push(BlockKind::ElementwiseProduct, children.to_vec(), None, "")
    }

    /// `channels` weighted sums over the concatenated channels of `children`.
    pub fn sum(&mut self, children: &[BlockId], channels: u32) -> Result<BlockId, Error> {
        self.push(BlockKind::Sum, children.to_vec(), Some(channels), "")
    }

    /// Labels a block, so errors and dumps can name it.
    pub fn name(&mut self, id: BlockId, name: impl Into<String>) {
        if let Some(n) = self.names.get_mut(id.index()) {
            *n = name.into();
        }
    }

    /// Declares `channel` of `block` an output (a root), in declaration order.
    pub fn output(&mut self, block: BlockId, channel: u32) -> Result<usize, Error> {
        let b = self
            .blocks
            .get(block.index())
            .ok_or_else(|| Error::Mismatch(format!("no block {}", block.0)))?;
        if channel >= b.channels {
            return Err(Error::Mismatch(format!(
                "block {} has no channel {channel}",
                block.0
            )));
        }
        self.outputs.push(Output { block, channel });
        Ok(self.outputs.len() - 1)
    }

    /// Validates the network (completeness and decomposability, naming the
    /// offending block) and returns it with uniform parameters.
    pub fn build(self) -> Result<Network, Error> {
        if self.outputs.is_empty() {
            return Err(Error::Mismatch(
                "a network needs at least one output".into(),
            ));
        }
        validate(&self.blocks, &self.names)?;
        let mut params = vec![0.0; self.num_params];
        for b in &self.blocks {
            let n = b.num_params();
            if n > 0 {
                let w = 1.0 / b.inputs as f64;
                params[b.param_offset..b.param_offset + n]
                    .iter_mut()
                    .for_each(|p| *p = w);
            }
        }
        let mut channel_offset = Vec::with_capacity(self.blocks.len());
        let mut total = 0usize;
        for b in &self.blocks {
            channel_offset.push(total);
            total += b.channels as usize;
        }
        let mut soft_offset = vec![usize::MAX; self.vars.len()];
        let mut total_soft = 0;
        for (i, v) in self.vars.iter().enumerate() {
            if v.soft {
                soft_offset[i] = total_soft;
                total_soft += v.arity as usize;
            }
        }
        Ok(Network {
            vars: self.vars,
            blocks: self.blocks,
            outputs: self.outputs,
            params,
            names: self.names,
            channel_offset,
            total_channels: total,
            soft_offset,
            total_soft,
        })
    }
}

fn channels_check(kind: BlockKind, child_ch: &[u32], vars: &[Variable]) -> u32 {
    match kind {
        BlockKind::Indicator(v) | BlockKind::SoftEvidence(v) => {
            vars.get(v.0 as usize).map(|x| x.arity).unwrap_or(0)
        }
        BlockKind::Product => child_ch.iter().product(),
        BlockKind::ElementwiseProduct => child_ch.first().copied().unwrap_or(0),
        BlockKind::Sum | BlockKind::Categorical(_) => 0,
    }
}

/// Sorted variable sets, merged without allocation churn.
fn union_disjoint(a: &[u32], b: &[u32]) -> Option<Vec<u32>> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => {
                out.push(a[i]);
                i += 1;
            }
            std::cmp::Ordering::Greater => {
                out.push(b[j]);
                j += 1;
            }
            std::cmp::Ordering::Equal => return None,
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    Some(out)
}

/// Completeness (children of a sum share one scope) and decomposability
/// (children of a product have disjoint scopes); the error names the block.
fn validate(blocks: &[Block], names: &[String]) -> Result<(), Error> {
    let mut scopes: Vec<std::rc::Rc<Vec<u32>>> = Vec::with_capacity(blocks.len());
    for (i, b) in blocks.iter().enumerate() {
        let err = |reason: String| Error::Invalid {
            block: i,
            name: names.get(i).cloned().unwrap_or_default(),
            reason,
        };
        let scope = match b.kind {
            BlockKind::Indicator(v) | BlockKind::SoftEvidence(v) | BlockKind::Categorical(v) => {
                std::rc::Rc::new(vec![v.0])
            }
            BlockKind::Product | BlockKind::ElementwiseProduct => {
                let mut acc: Vec<u32> = Vec::new();
                for c in &b.children {
                    acc = union_disjoint(&acc, &scopes[c.index()]).ok_or_else(|| {
                        err(format!(
                            "not decomposable: child block {} shares variables with an earlier child",
                            c.0
                        ))
                    })?;
                }
                std::rc::Rc::new(acc)
            }
            BlockKind::Sum => {
                let first = scopes[b.children[0].index()].clone();
                for c in &b.children[1..] {
                    if *scopes[c.index()] != *first {
                        return Err(err(format!(
                            "not complete: child block {} has a different scope from child block {}",
                            c.0, b.children[0].0
                        )));
                    }
                }
                first
            }
        };
        scopes.push(scope);
    }
    Ok(())
}
