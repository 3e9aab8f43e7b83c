//! Batched kernels: the upward pass (sum or max mode), the downward pass of
//! derivatives, and MPE back-tracking, over one chunk of a batch.
//!
//! # Representation
//!
//! Every block output of every sample is held *scaled*: an integer base-2
//! exponent `s` per (block, sample), stored in an `f64` (`-inf` for zero),
//! and linear channel values `v`, so the true value is `2^s * v`. After every
//! sum (and leaf) the values are renormalised so that `max_k v_k` lies in
//! `[1, 2)`: the exponent of the maximum is read from its bits and the rows
//! are multiplied by the exact power of two `2^-e`. Multiplying by a power of
//! two is exact, so this costs no rounding, no `ln` and no `exp`; sums are
//! plain multiply-adds over the batch (a dense `[K x J] * [J x B]` product)
//! and children of a multi-child sum are aligned by exact factors
//! `2^(s_c - s_max)` built from bits. Products add exponents and multiply
//! values; their maximum is the product of their children's maxima, so they
//! need no renormalisation at all. Logs appear only at the outputs
//! (`s ln 2 + ln v`), exps only at soft-evidence leaves.
//!
//! Derivatives use the same trick: the adjoint `D = dF/dV` of a block is held
//! as `2^t * u` with integer `t`, with `F = sum_o g_o log R_o` for per-sample
//! seeds `g`.
//!
//! Large buffers come from the per-thread [`pool`](crate::pool), so repeated
//! calls neither page-fault nor zero-fill whole fresh allocations.

use std::f64::consts::LN_2;

use crate::evidence::{Evidence, MISSING};
use crate::network::{BlockKind, Network};
use crate::pool;

/// Upward pass semantics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Mode {
    /// Sums are sums: probabilities.
    Sum,
    /// Sums are weighted maxima: max-product (MPE) values.
    Max,
}

/// Runs a kernel compiled for the widest vectors the CPU has: on x86-64
/// with AVX2 (checked once at run time) `f` is inlined into a copy built
/// with AVX2 enabled, else it runs at the build target's width (SSE2).
/// Only the vector width changes: Rust never contracts a multiply and an
/// add into an FMA on its own, and every reduction here has a fixed order,
/// so both copies give the same bits. (An earlier trial with pulp's
/// AVX2/AVX-512 dispatch gained 0-14% while the machine was loaded.)
///
/// The crate's one `unsafe`: calling a `target_feature` function, which is
/// sound exactly when the CPU has the feature.
#[inline(always)]
#[allow(unsafe_code)]
fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        fn wide<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { wide(f) };
    }
    f()
}

/// `2^k` for an integer-valued `k`, exactly, built from the exponent bits.
/// Below the normal range (or for `-inf`/NaN) it is 0: such a factor only
/// ever scales a term that is below `2^-1022` relative to the largest one.
///
/// Branch-free, so loops over it vectorise: `k` is clamped to
/// `[-1023, 1024]` (NaN to -1023), and `k + 1023 + 2^52` holds the biased
/// exponent in its low mantissa bits, which the shift moves into place
/// (-1023 gives the bits of 0, 1024 those of infinity).
#[inline(always)]
fn pow2(k: f64) -> f64 {
    let k = if k >= -1023.0 { k } else { -1023.0 };
    let k = if k <= 1024.0 { k } else { 1024.0 };
    f64::from_bits(((k + 1023.0) + 4503599627370496.0).to_bits() << 52)
}

/// The base-2 exponent `e` of a positive finite `m`, so `m * 2^-e` lies in
/// `[1, 2)`; read from the bits (subnormals are first scaled up by `2^64`).
#[inline(always)]
fn exponent(m: f64) -> f64 {
    let (m, bias) = if m < f64::MIN_POSITIVE {
        (m * 18446744073709551616.0, 64)
    } else {
        (m, 0)
    };
    (((m.to_bits() >> 52) & 0x7ff) as i64 - 1023 - bias) as f64
}

/// The activations of one chunk of samples, stored as `layout` places them.
pub(crate) struct Pass<'l> {
    pub start: usize,
    pub len: usize,
    pub layout: &'l LiveLayout,
    /// `[layout.soff[block] * len + i]`: base-2 exponents.
    pub scale: Vec<f64>,
    /// `[(layout.voff[block] + k) * len + i]`
    pub val: Vec<f64>,
}

impl Drop for Pass<'_> {
    fn drop(&mut self) {
        pool::give(std::mem::take(&mut self.scale));
        pool::give(std::mem::take(&mut self.val));
    }
}

impl Pass<'_> {
    /// Log value of channel `k` of block `b` for sample `i` of the chunk.
    pub fn log_value(&self, b: usize, k: usize, i: usize) -> f64 {
        let v = self.val[(self.layout.voff[b] + k) * self.len + i];
        log_of(self.scale[self.layout.soff[b] * self.len + i], v)
    }

    /// The scale row of block `b`.
    #[inline(always)]
    fn scale_of(&self, b: usize) -> &[f64] {
        &self.scale[self.layout.soff[b] * self.len..][..self.len]
    }

    /// The `n` value rows of block `b`.
    #[inline(always)]
    fn val_of(&self, b: usize, n: usize) -> &[f64] {
        &self.val[self.layout.voff[b] * self.len..][..n * self.len]
    }
}

/// `ln(2^s v)`.
#[inline]
fn log_of(s: f64, v: f64) -> f64 {
    if s == f64::NEG_INFINITY {
        f64::NEG_INFINITY
    } else {
        s * LN_2 + f64::ln(v)
    }
}

/// `out += a * x`
#[inline(always)]
fn axpy(out: &mut [f64], a: f64, x: &[f64]) {
    for (o, &xv) in out.iter_mut().zip(x) {
        *o += a * xv;
    }
}

/// `out = a * b`
#[inline(always)]
fn mul_into(out: &mut [f64], a: &[f64], b: &[f64]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x * y;
    }
}

/// `out += a * b`
#[inline(always)]
fn mul_add(out: &mut [f64], a: &[f64], b: &[f64]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o += x * y;
    }
}

/// Scales rows so that each sample's maximum lies in `[1, 2)`, adding the
/// exponent taken out to `scale` (or setting it to -inf where everything is
/// 0 or the maximum is not finite). Exact: only powers of two multiply.
#[inline(always)]
fn normalise(rows: &mut [f64], channels: usize, len: usize, scale: &mut [f64], tmp: &mut Vec<f64>) {
    tmp.clear();
    tmp.extend_from_slice(&rows[..len]);
    for k in 1..channels {
        // A select, not a conditional store, so the loop vectorises.
        for (m, &v) in tmp.iter_mut().zip(&rows[k * len..(k + 1) * len]) {
            *m = if v > *m { v } else { *m };
        }
    }
    renorm_factors(tmp, scale);
    for k in 0..channels {
        for (v, &f) in rows[k * len..(k + 1) * len].iter_mut().zip(tmp.iter()) {
            *v *= f;
        }
    }
}

/// [`renorm_factor`] of every maximum `m[i]` with scale `s[i]`, in place.
///
/// A normal maximum below `2^1023` (the usual case) is handled by selects
/// and integer bit operations, so the loop vectorises; its exponent is
/// made exact as `(2^52 + biased) - (2^52 + 1023)`. The rest (zero,
/// subnormal, huge, infinite or NaN) is left in place, where it still
/// fails the same test (a factor always passes it), for a second, scalar
/// pass.
#[inline(always)]
fn renorm_factors(m: &mut [f64], s: &mut [f64]) {
    const TWO52: i64 = 0x4330_0000_0000_0000;
    #[inline(always)]
    fn usual(m: f64) -> (bool, i64) {
        let biased = (m.to_bits() >> 52) as i64 & 0x7ff;
        (m > 0.0 && (1..=2045).contains(&biased), biased)
    }
    let mut rare = 0usize;
    for (m, s) in m.iter_mut().zip(s.iter_mut()) {
        let (ok, biased) = usual(*m);
        rare += usize::from(!ok);
        let e = f64::from_bits((TWO52 | biased) as u64) - f64::from_bits((TWO52 | 1023) as u64);
        let f = f64::from_bits(((2046 - biased) << 52) as u64);
        *s = if ok { *s + e } else { *s };
        *m = if ok { f } else { *m };
    }
    if rare > 0 {
        for (m, s) in m.iter_mut().zip(s.iter_mut()) {
            if !usual(*m).0 {
                *m = renorm_factor(*m, s);
            }
        }
    }
}

/// For a row maximum `m`: adds its exponent `e` to `s` and returns `2^-e`;
/// for `m` zero or not finite sets `s = -inf` and returns 0.
#[inline(always)]
fn renorm_factor(m: f64, s: &mut f64) -> f64 {
    let biased = ((m.to_bits() >> 52) & 0x7ff) as i64;
    if m > 0.0 && (1..=2045).contains(&biased) {
        // Normal m: 2^-e has biased exponent 1023 - e = 2046 - biased.
        *s += (biased - 1023) as f64;
        f64::from_bits(((2046 - biased) as u64) << 52)
    } else if m > 0.0 && m.is_finite() {
        let e = exponent(m);
        *s += e;
        pow2(-e)
    } else {
        *s = f64::NEG_INFINITY;
        0.0
    }
}

/// Reusable per-chunk work buffers of the upward pass.
struct Scratch {
    tmp: Vec<f64>,
    tmp2: Vec<f64>,
    fac: Vec<f64>,
    wt: Vec<f64>,
}

impl Scratch {
    fn new(len: usize) -> Self {
        Scratch {
            tmp: Vec::with_capacity(len),
            tmp2: vec![0.0; len],
            fac: Vec::with_capacity(len),
            wt: Vec::new(),
        }
    }
}

/// Read access to the rows of already computed blocks when the block being
/// written sits between them in one buffer: rows before it are in `lo`, rows
/// after it in `hi`, which starts at element `hi_start`.
#[derive(Clone, Copy)]
struct Rows<'a> {
    lo: &'a [f64],
    hi: &'a [f64],
    hi_start: usize,
}

impl<'a> Rows<'a> {
    /// `n` elements from element `off`.
    #[inline]
    fn get(&self, off: usize, n: usize) -> &'a [f64] {
        if off < self.lo.len() {
            &self.lo[off..off + n]
        } else {
            &self.hi[off - self.hi_start..off - self.hi_start + n]
        }
    }
}

/// Splits `buf` around `[at, at + n)`: the rows around it, and it.
fn split_around(buf: &mut [f64], at: usize, n: usize) -> (Rows<'_>, &mut [f64]) {
    let (lo, rest) = buf.split_at_mut(at);
    let (mid, hi) = rest.split_at_mut(n);
    (
        Rows {
            lo,
            hi,
            hi_start: at + n,
        },
        mid,
    )
}

/// The upward pass over samples `[start, start + len)`, keeping every
/// block's activations where `layout` (from [`LiveLayout::stored`]) puts
/// them, for a downward pass or a traceback.
pub(crate) fn forward<'l>(
    net: &Network,
    ev: &Evidence,
    layout: &'l LiveLayout,
    start: usize,
    len: usize,
    mode: Mode,
) -> Pass<'l> {
    let (scale, val) = simd(
        #[inline(always)]
        || upward_impl(net, ev, layout, start, len, mode),
    );
    Pass {
        start,
        len,
        layout,
        scale,
        val,
    }
}

/// Where an upward pass puts each block's activations. For the outputs
/// alone ([`LiveLayout::new`]) a block's buffer is reused once its last
/// parent has been computed; for a downward pass ([`LiveLayout::stored`])
/// every block keeps its own, in block order.
pub(crate) struct LiveLayout {
    /// Offset of each block's channels, in channels.
    voff: Vec<usize>,
    /// Index of each block's scale row.
    soff: Vec<usize>,
    /// Two-child products computed inside their only parent, a sum, so
    /// their rows are never stored (see [`dense_product`]).
    fused: Vec<bool>,
    channels: usize,
    rows: usize,
}

impl LiveLayout {
    /// Plans the buffers of `net`; outputs are never released. A block's
    /// slot is taken before its children are released, so it never aliases
    /// a child and the block can be computed straight into it.
    pub(crate) fn new(net: &Network) -> Self {
        Self::plan(net, true, true)
    }

    /// Every block in its own slot, in block order (so a block's children
    /// lie below it in both buffers). With `fuse`, a two-child product read
    /// only by one sum gets no slot: its parent computes it on the fly,
    /// upward and downward, which for the place network keeps four fifths
    /// of the activations out of memory; a sum of several children does so
    /// for each such child (the template SPNs' sums over two random
    /// decompositions). A traceback reads the products' children through
    /// their parent.
    pub(crate) fn stored(net: &Network, fuse: bool) -> Self {
        Self::plan(net, false, fuse)
    }

    /// How many products are computed inside their parent.
    #[cfg(test)]
    pub(crate) fn fused_count(&self) -> usize {
        self.fused.iter().filter(|&&f| f).count()
    }

    /// How many products are computed inside a parent of several children.
    #[cfg(test)]
    pub(crate) fn fused_in_wide_sums(&self, net: &Network) -> usize {
        net.blocks
            .iter()
            .filter(|b| b.kind == BlockKind::Sum && b.children.len() > 1)
            .flat_map(|b| &b.children)
            .filter(|c| self.fused[c.index()])
            .count()
    }

    fn plan(net: &Network, reuse: bool, fuse: bool) -> Self {
        let nb = net.blocks.len();
        let mut last: Vec<usize> = (0..nb).collect();
        for (bi, b) in net.blocks.iter().enumerate() {
            for c in &b.children {
                last[c.index()] = last[c.index()].max(bi);
            }
        }
        let mut parents = vec![0usize; nb];
        for b in &net.blocks {
            for c in &b.children {
                parents[c.index()] += 1;
            }
        }
        let mut fused = vec![false; nb];
        for (bi, b) in net.blocks.iter().enumerate() {
            if !fuse {
                break;
            }
            if b.kind != BlockKind::Sum {
                continue;
            }
            for &c in &b.children {
                if net.blocks[c.index()].kind == BlockKind::Product
                    && net.blocks[c.index()].children.len() == 2
                    && parents[c.index()] == 1
                    && !net.outputs.iter().any(|o| o.block == c)
                {
                    fused[c.index()] = true;
                    // The product's children are read by the sum instead.
                    for g in &net.blocks[c.index()].children {
                        last[g.index()] = last[g.index()].max(bi);
                    }
                }
            }
        }
        for o in &net.outputs {
            last[o.block.index()] = usize::MAX;
        }
        let mut pool: std::collections::HashMap<u32, Vec<(usize, usize)>> =
            std::collections::HashMap::new();
        let (mut voff, mut soff) = (vec![0; nb], vec![0; nb]);
        let (mut channels, mut rows) = (0usize, 0usize);
        for (bi, b) in net.blocks.iter().enumerate() {
            if !reuse {
                if !fused[bi] {
                    (voff[bi], soff[bi]) = (channels, rows);
                    channels += b.channels as usize;
                    rows += 1;
                }
                continue;
            }
            let slot = pool
                .get_mut(&b.channels)
                .and_then(Vec::pop)
                .unwrap_or_else(|| {
                    channels += b.channels as usize;
                    rows += 1;
                    (channels - b.channels as usize, rows - 1)
                });
            (voff[bi], soff[bi]) = slot;
            let mut release = |x: usize| {
                if last[x] == bi {
                    last[x] = usize::MAX - 1;
                    pool.entry(net.blocks[x].channels)
                        .or_default()
                        .push((voff[x], soff[x]));
                }
            };
            for c in &b.children {
                release(c.index());
            }
            release(bi);
        }
        LiveLayout {
            voff,
            soff,
            fused,
            channels,
            rows,
        }
    }
}

/// The upward pass over samples `[start, start + len)` with `layout`
/// (from [`LiveLayout::new`]: only live activations kept); writes the log
/// value of every output to `out[o * len + i]`.
pub(crate) fn forward_outputs(
    net: &Network,
    ev: &Evidence,
    layout: &LiveLayout,
    start: usize,
    len: usize,
    mode: Mode,
    out: &mut [f64],
) {
    let pass = forward(net, ev, layout, start, len, mode);
    for (k, o) in net.outputs.iter().enumerate() {
        for i in 0..len {
            out[k * len + i] = pass.log_value(o.block.index(), o.channel as usize, i);
        }
    }
}

/// The upward pass into buffers placed by `layout`: (scales, values).
#[inline(always)]
fn upward_impl(
    net: &Network,
    ev: &Evidence,
    layout: &LiveLayout,
    start: usize,
    len: usize,
    mode: Mode,
) -> (Vec<f64>, Vec<f64>) {
    // Every block writes all of its rows, so stale pool contents are fine.
    let mut scale = pool::take_at_least(layout.rows * len);
    let mut val = pool::take_at_least(layout.channels * len);
    let mut sc = Scratch::new(len);
    for (bi, b) in net.blocks.iter().enumerate() {
        if layout.fused[bi] {
            continue;
        }
        let ch = b.channels as usize;
        let (vals, o) = split_around(&mut val, layout.voff[bi] * len, ch * len);
        let (scales, s_out) = split_around(&mut scale, layout.soff[bi] * len, len);
        block_forward(
            net,
            ev,
            (start, len, mode, bi),
            (vals, scales),
            (&layout.voff, &layout.soff, &layout.fused),
            (o, s_out),
            &mut sc,
        );
    }
    (scale, val)
}

/// Soft-evidence leaf: `v_k = exp(l_k - e ln 2)` with
/// `e = floor(max_allowed l / ln 2)`, so the maximum lies in `[1, 2)`;
/// channels excluded by a hard value are 0.
#[inline(always)]
fn soft_leaf_forward<'a>(
    xs: &[u32],
    soft: &dyn Fn(usize) -> &'a [f64],
    ch: usize,
    out: &mut [f64],
    s_out: &mut [f64],
) {
    let len = xs.len();
    s_out.fill(f64::NEG_INFINITY);
    // Selects only, so the loops vectorise (with the branch-free exp).
    let allowed = |x: u32, k: usize| x == MISSING || x as usize == k;
    for k in 0..ch {
        let l = soft(k);
        for ((s, &lv), &x) in s_out.iter_mut().zip(l).zip(xs) {
            *s = if allowed(x, k) && lv > *s { lv } else { *s };
        }
    }
    for s in s_out.iter_mut() {
        *s = if *s > f64::NEG_INFINITY {
            (*s / LN_2).floor()
        } else {
            *s
        };
    }
    for k in 0..ch {
        let l = soft(k);
        let o = &mut out[k * len..(k + 1) * len];
        for (((o, &lv), &s), &x) in o.iter_mut().zip(l).zip(s_out.iter()).zip(xs) {
            let e = f64::exp(lv - s * LN_2);
            *o = if allowed(x, k) && s > f64::NEG_INFINITY {
                e
            } else {
                0.0
            };
        }
    }
}

/// Outer product of the children's rows (first child most significant):
/// `out[(a * nb + b) * nc + c] = vA[a] vB[b] vC[c]`, written directly.
#[inline(always)]
fn outer_product_forward(children: &[&[f64]], dims: &[usize], len: usize, out: &mut [f64]) {
    match children {
        [a] => out.copy_from_slice(a),
        [a, b] => {
            let nb = dims[1];
            for p in 0..dims[0] {
                let ra = &a[p * len..(p + 1) * len];
                for q in 0..nb {
                    let idx = p * nb + q;
                    mul_into(
                        &mut out[idx * len..(idx + 1) * len],
                        ra,
                        &b[q * len..(q + 1) * len],
                    );
                }
            }
        }
        _ => {
            // Odometer over the digits; each row is the product of one row
            // per child, multiplied left to right.
            let n = children.len();
            let mut digits = vec![0usize; n];
            let total: usize = dims.iter().product();
            for idx in 0..total {
                let o = &mut out[idx * len..(idx + 1) * len];
                mul_into(
                    o,
                    &children[0][digits[0] * len..(digits[0] + 1) * len],
                    &children[1][digits[1] * len..(digits[1] + 1) * len],
                );
                for q in 2..n {
                    let r = &children[q][digits[q] * len..(digits[q] + 1) * len];
                    for (x, &y) in o.iter_mut().zip(r) {
                        *x *= y;
                    }
                }
                for q in (0..n).rev() {
                    digits[q] += 1;
                    if digits[q] < dims[q] {
                        break;
                    }
                    digits[q] = 0;
                }
            }
        }
    }
}

/// One block of the upward pass: reads the children from `val`/`scale` at
/// the offsets `voff`/`soff` and writes the block to `out`/`s_out`.
#[inline(always)]
fn block_forward(
    net: &Network,
    ev: &Evidence,
    (start, len, mode, bi): (usize, usize, Mode, usize),
    (val, scale): (Rows<'_>, Rows<'_>),
    (voff, soff, fused): (&[usize], &[usize], &[bool]),
    (out, s_out): (&mut [f64], &mut [f64]),
    sc: &mut Scratch,
) {
    let b = &net.blocks[bi];
    let ch = b.channels as usize;
    let Scratch { tmp, tmp2, fac, wt } = sc;
    let child_scale = |c: usize| scale.get(soff[c] * len, len);
    match b.kind {
        BlockKind::Indicator(v) => {
            s_out.fill(0.0);
            out.fill(0.0);
            let xs = ev.values_of(v.0, start, start + len);
            for (i, &x) in xs.iter().enumerate() {
                if x == MISSING {
                    for k in 0..ch {
                        out[k * len + i] = 1.0;
                    }
                } else {
                    out[x as usize * len + i] = 1.0;
                }
            }
        }
        BlockKind::SoftEvidence(v) => {
            if let Some((vals, scales)) = ev.soft_leaf_of(v.0, start, start + len) {
                // Made ahead by `SoftLeaf`, with these very operations.
                s_out.copy_from_slice(scales);
                for k in 0..ch {
                    out[k * len..(k + 1) * len].copy_from_slice(vals(k));
                }
                return;
            }
            let xs = ev.values_of(v.0, start, start + len);
            let soft = |k: usize| ev.soft_of(v.0, k, start, start + len);
            soft_leaf_forward(xs, &soft, ch, out, s_out);
        }
        BlockKind::Categorical(v) => {
            let xs = ev.values_of(v.0, start, start + len);
            let a = b.inputs as usize;
            let theta = &net.params[b.param_offset..b.param_offset + ch * a];
            lookup_forward(xs, theta, ch, a, mode, out, s_out, tmp);
        }
        BlockKind::Product => {
            s_out.fill(0.0);
            for c in &b.children {
                for (s, &x) in s_out.iter_mut().zip(child_scale(c.index())) {
                    *s += x;
                }
            }
            let mut rows: [&[f64]; 8] = [&[]; 8];
            let mut dims = [0usize; 8];
            if b.children.len() <= 8 {
                for (q, c) in b.children.iter().enumerate() {
                    dims[q] = net.blocks[c.index()].channels as usize;
                    rows[q] = val.get(voff[c.index()] * len, dims[q] * len);
                }
                let n = b.children.len();
                outer_product_forward(&rows[..n], &dims[..n], len, out);
            } else {
                let dims: Vec<usize> = b
                    .children
                    .iter()
                    .map(|c| net.blocks[c.index()].channels as usize)
                    .collect();
                let rows: Vec<&[f64]> = b
                    .children
                    .iter()
                    .zip(&dims)
                    .map(|(c, &d)| val.get(voff[c.index()] * len, d * len))
                    .collect();
                outer_product_forward(&rows, &dims, len, out);
            }
            // Each child's maximum is in [1, 2), so the product's is in
            // [1, 2^n): no renormalisation needed.
        }
        BlockKind::ElementwiseProduct => {
            s_out.fill(0.0);
            out.fill(1.0);
            for c in &b.children {
                for (s, &x) in s_out.iter_mut().zip(child_scale(c.index())) {
                    *s += x;
                }
                for (o, &x) in out.iter_mut().zip(val.get(voff[c.index()] * len, ch * len)) {
                    *o *= x;
                }
            }
            normalise(out, ch, len, s_out, tmp);
        }
        BlockKind::Sum => {
            let j_all = b.inputs as usize;
            let w = &net.params[b.param_offset..b.param_offset + ch * j_all];
            let single = b.children.len() == 1;
            let child0 = &net.blocks[b.children[0].index()];
            if single && let BlockKind::Indicator(v) = child0.kind {
                // A sum straight over indicators is a table look-up.
                let xs = ev.values_of(v.0, start, start + len);
                lookup_forward(xs, w, ch, j_all, mode, out, s_out, tmp);
                return;
            }
            if single && fused.get(b.children[0].index()) == Some(&true) {
                let p = &net.blocks[b.children[0].index()];
                let (ca, cb) = (p.children[0].index(), p.children[1].index());
                for ((s, &x), &y) in s_out.iter_mut().zip(child_scale(ca)).zip(child_scale(cb)) {
                    *s = x + y;
                }
                let (na, nb) = (
                    net.blocks[ca].channels as usize,
                    net.blocks[cb].channels as usize,
                );
                let va = val.get(voff[ca] * len, na * len);
                let vb = val.get(voff[cb] * len, nb * len);
                dense_product(w, j_all, (va, vb), (na, nb), len, mode, out, wt);
            } else if single {
                let c = b.children[0].index();
                s_out.copy_from_slice(child_scale(c));
                let child = val.get(voff[c] * len, j_all * len);
                dense_rows(w, j_all, 0, child, j_all, len, mode, out, wt);
            } else {
                out.fill(0.0);
                // The children of a product computed on the fly (see
                // `LiveLayout::plan`), if `c` is one.
                let fused_pair = |c: usize| {
                    (fused.get(c) == Some(&true)).then(|| {
                        let p = &net.blocks[c];
                        (p.children[0].index(), p.children[1].index())
                    })
                };
                // The scale row of child `c` into `row`: a fused product's
                // as the stored block makes it, `(0 + s_A) + s_B`.
                let scale_into = |c: usize, row: &mut Vec<f64>| {
                    row.clear();
                    match fused_pair(c) {
                        Some((ca, cb)) => row.extend(
                            child_scale(ca)
                                .iter()
                                .zip(child_scale(cb))
                                .map(|(&x, &y)| (0.0 + x) + y),
                        ),
                        None => row.extend_from_slice(child_scale(c)),
                    }
                };
                // Common scale: the largest child scale per sample; each
                // child enters with the exact factor 2^(s_c - s_max).
                s_out.fill(f64::NEG_INFINITY);
                for c in &b.children {
                    scale_into(c.index(), fac);
                    for (s, &x) in s_out.iter_mut().zip(fac.iter()) {
                        if x > *s {
                            *s = x;
                        }
                    }
                }
                let mut jo = 0usize;
                for c in &b.children {
                    let ci = c.index();
                    let cn = net.blocks[ci].channels as usize;
                    scale_into(ci, fac);
                    for (f, &m) in fac.iter_mut().zip(s_out.iter()) {
                        *f = pow2(*f - m);
                    }
                    // This child's part, then added in with its factor.
                    // Every element is written, so the old contents may stay.
                    tmp2.resize(tmp2.len().max(ch * len), 0.0);
                    let part = &mut tmp2[..ch * len];
                    if let Some((ca, cb)) = fused_pair(ci) {
                        let (na, nb) = (
                            net.blocks[ca].channels as usize,
                            net.blocks[cb].channels as usize,
                        );
                        let va = val.get(voff[ca] * len, na * len);
                        let vb = val.get(voff[cb] * len, nb * len);
                        dense_product(&w[jo..], j_all, (va, vb), (na, nb), len, mode, part, wt);
                    } else {
                        let child = val.get(voff[ci] * len, cn * len);
                        dense_rows(w, j_all, jo, child, cn, len, mode, part, wt);
                    }
                    for k in 0..ch {
                        let o = &mut out[k * len..(k + 1) * len];
                        let p = &tmp2[k * len..(k + 1) * len];
                        match mode {
                            Mode::Sum => mul_add(o, fac, p),
                            Mode::Max => {
                                for i in 0..len {
                                    let c = fac[i] * p[i];
                                    if c > o[i] {
                                        o[i] = c;
                                    }
                                }
                            }
                        }
                    }
                    jo += cn;
                }
            }
            normalise(out, ch, len, s_out, tmp);
        }
    }
}

/// Rows `out[m] = table[m, x]`, normalised, for categorical leaves and sums
/// over indicators (`x` missing reads the row sum, or max in max mode).
///
/// The result depends on the sample only through `x`, so the `a + 1`
/// possible columns are normalised once (exactly as [`normalise`] would per
/// sample) and each sample is a branch-free gather of one column.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn lookup_forward(
    xs: &[u32],
    table: &[f64],
    ch: usize,
    a: usize,
    mode: Mode,
    out: &mut [f64],
    s_out: &mut [f64],
    tmp: &mut Vec<f64>,
) {
    let len = xs.len();
    let cols = a + 1;
    tmp.clear();
    tmp.resize(cols * (ch + 1), 0.0);
    let (col, exps) = tmp.split_at_mut(cols * ch);
    for m in 0..ch {
        let row = &table[m * a..(m + 1) * a];
        col[m * cols..m * cols + a].copy_from_slice(row);
        col[m * cols + a] = match mode {
            Mode::Sum => row.iter().sum::<f64>(),
            Mode::Max => row.iter().cloned().fold(0.0, f64::max),
        };
    }
    for (c, e) in exps.iter_mut().enumerate() {
        let mx = (0..ch)
            .map(|m| col[m * cols + c])
            .fold(col[c], |x, y| if y > x { y } else { x });
        let f = renorm_factor(mx, e);
        for m in 0..ch {
            col[m * cols + c] *= f;
        }
    }
    // MISSING is u32::MAX, so `min` maps it to the last column.
    let rows = std::iter::once(&*exps)
        .chain(col.chunks_exact(cols))
        .zip(std::iter::once(s_out).chain(out.chunks_exact_mut(len)));
    for (row, o) in rows {
        match a {
            1 => pick::<1>(row, xs, o),
            2 => pick::<2>(row, xs, o),
            3 => pick::<3>(row, xs, o),
            4 => pick::<4>(row, xs, o),
            _ => {
                for (o, &x) in o.iter_mut().zip(xs) {
                    *o = row[(x as usize).min(a)];
                }
            }
        }
    }
}

/// `o[i] = row[min(xs[i], A)]` for a row of `A + 1` columns, as a chain of
/// selects instead of a gather, so the loop vectorises.
#[inline(always)]
fn pick<const A: usize>(row: &[f64], xs: &[u32], o: &mut [f64]) {
    let row: &[f64] = &row[..=A];
    for (o, &x) in o.iter_mut().zip(xs) {
        let mut v = row[A];
        for (c, &r) in row[..A].iter().enumerate() {
            v = if x == c as u32 { r } else { v };
        }
        *o = v;
    }
}

/// Samples per register strip of the dense kernel.
const STRIP: usize = 4;
/// Output rows per register block of the dense kernel.
const ROWS: usize = 4;

/// `out[k] = sum_j weight(k, j) x_j` (sum mode) or the max of the terms
/// (max mode) over `cn` inputs whose rows `x_j` come from `input(j, i0, n)`:
/// the dense `[K x J] * [J x B]` product of a sum block.
///
/// Register-blocked: a block of [`ROWS`] outputs by [`STRIP`] samples is
/// accumulated in registers over all `j`, so each input strip is loaded
/// once per row block and each output written once, instead of one load and
/// store of `out` per multiply-add. Every sample's terms are still added in
/// `j` order from 0, so results do not depend on where a sample falls.
/// The block's weights are gathered once into `wt` (`[j][row]`), and the
/// block height is a constant ([`dense_block`]), so the accumulators stay
/// in registers.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dense_forward(
    weight: impl Fn(usize, usize) -> f64 + Copy,
    cn: usize,
    len: usize,
    mode: Mode,
    input: impl Fn(usize, usize) -> [f64; STRIP] + Copy,
    input_one: impl Fn(usize, usize) -> f64 + Copy,
    out: &mut [f64],
    wt: &mut Vec<f64>,
) {
    let ch = out.len() / len.max(1);
    let full = len / STRIP * STRIP;
    let mut k0 = 0;
    while k0 < ch {
        let kb = ROWS.min(ch - k0);
        let wr = |kk: usize, j: usize| weight(k0 + kk, j);
        if full > 0 {
            // Every element is written, so the old contents may stay.
            wt.resize(cn * kb, 0.0);
            for (j, c) in wt.chunks_exact_mut(kb).enumerate() {
                for (kk, x) in c.iter_mut().enumerate() {
                    *x = wr(kk, j);
                }
            }
            let rows = &mut out[k0 * len..(k0 + kb) * len];
            match (kb, mode) {
                (4, Mode::Sum) => dense_block::<4, true>(wt, cn, len, full, input, rows),
                (3, Mode::Sum) => dense_block::<3, true>(wt, cn, len, full, input, rows),
                (2, Mode::Sum) => dense_block::<2, true>(wt, cn, len, full, input, rows),
                (1, Mode::Sum) => dense_block::<1, true>(wt, cn, len, full, input, rows),
                (4, Mode::Max) => dense_block::<4, false>(wt, cn, len, full, input, rows),
                (3, Mode::Max) => dense_block::<3, false>(wt, cn, len, full, input, rows),
                (2, Mode::Max) => dense_block::<2, false>(wt, cn, len, full, input, rows),
                (_, Mode::Max) => dense_block::<1, false>(wt, cn, len, full, input, rows),
                (_, Mode::Sum) => dense_block::<1, true>(wt, cn, len, full, input, rows),
            }
        }
        for i in full..len {
            for kk in 0..kb {
                let mut a = 0.0f64;
                for j in 0..cn {
                    let t = wr(kk, j) * input_one(j, i);
                    a = match mode {
                        Mode::Sum => a + t,
                        Mode::Max => {
                            if t > a {
                                t
                            } else {
                                a
                            }
                        }
                    };
                }
                out[(k0 + kk) * len + i] = a;
            }
        }
        k0 += kb;
    }
}

/// `acc[k] = acc[k] + w[k] x` (`SUM`), else `max(acc[k], w[k] x)`, lane by
/// lane, for the `K` rows of a register block: the inner step of the dense
/// kernels, in one place so both keep the same order of operations.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // rows index `acc` and `w` at once
fn mac_rows<const K: usize, const L: usize, const SUM: bool>(
    acc: &mut [[f64; L]; K],
    w: &[f64],
    x: &[f64; L],
) {
    for k in 0..K {
        let wk = w[k];
        for s in 0..L {
            let t = wk * x[s];
            acc[k][s] = if SUM {
                acc[k][s] + t
            } else if t > acc[k][s] {
                t
            } else {
                acc[k][s]
            };
        }
    }
}

/// The full strips of [`dense_forward`] for one block of `KB` output rows
/// (`SUM`: sum mode, else max mode), with the block's weights side by side
/// in `wt` (`[j][row]`): `out` holds just the block's rows.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lanes and rows index several arrays at once
fn dense_block<const KB: usize, const SUM: bool>(
    wt: &[f64],
    cn: usize,
    len: usize,
    full: usize,
    input: impl Fn(usize, usize) -> [f64; STRIP],
    out: &mut [f64],
) {
    let wt = &wt[..cn * KB];
    for i0 in (0..full).step_by(STRIP) {
        let mut acc = [[0.0f64; STRIP]; KB];
        for (j, wj) in wt.chunks_exact(KB).enumerate() {
            mac_rows::<KB, STRIP, SUM>(&mut acc, wj, &input(j, i0));
        }
        for (kk, a) in acc.iter().enumerate() {
            out[kk * len + i0..][..STRIP].copy_from_slice(a);
        }
    }
}

/// Like [`dense_forward`] over the rows of a two-child outer product
/// computed on the fly, `x_(a nb + b) = vA[a] vB[b]`, exactly as the product
/// block would have stored them: the product's rows never touch memory.
/// Output row `k`'s weight of product row `j` is `w[k * stride + j]` (a
/// product that is one of several children of its sum reads its columns
/// of the sum's weights: `w` starts at its first column).
///
/// The common channel counts get a copy with the channel loop unrolled:
/// see [`dense_product_ch`]; `wt` is its scratch.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dense_product(
    w: &[f64],
    stride: usize,
    (va, vb): (&[f64], &[f64]),
    (na, nb): (usize, usize),
    len: usize,
    mode: Mode,
    out: &mut [f64],
    wt: &mut Vec<f64>,
) {
    let ch = out.len() / len.max(1);
    let args = (w, stride);
    let full = match (ch, mode) {
        (1, Mode::Sum) => dense_product_ch::<1, true>(args, (va, vb), nb, len, out, wt),
        (2, Mode::Sum) => dense_product_ch::<2, true>(args, (va, vb), nb, len, out, wt),
        (3, Mode::Sum) => dense_product_ch::<3, true>(args, (va, vb), nb, len, out, wt),
        (4, Mode::Sum) => dense_product_ch::<4, true>(args, (va, vb), nb, len, out, wt),
        (5, Mode::Sum) => dense_product_ch::<5, true>(args, (va, vb), nb, len, out, wt),
        (1, Mode::Max) => dense_product_ch::<1, false>(args, (va, vb), nb, len, out, wt),
        (2, Mode::Max) => dense_product_ch::<2, false>(args, (va, vb), nb, len, out, wt),
        (3, Mode::Max) => dense_product_ch::<3, false>(args, (va, vb), nb, len, out, wt),
        (4, Mode::Max) => dense_product_ch::<4, false>(args, (va, vb), nb, len, out, wt),
        (5, Mode::Max) => dense_product_ch::<5, false>(args, (va, vb), nb, len, out, wt),
        // More channels (the template SPNs' mixtures): blocks of four rows.
        _ if ch > 5 => dense_product_blocks(args, (va, vb), nb, len, mode, out, wt),
        // No outputs: nothing to compute.
        _ => 0,
    };
    // The tail samples (fewer than a strip) one at a time, same order.
    for i in full..len {
        for k in 0..ch {
            let mut acc = 0.0f64;
            for a in 0..na {
                for b in 0..nb {
                    let t = w[k * stride + a * nb + b] * (va[a * len + i] * vb[b * len + i]);
                    acc = match mode {
                        Mode::Sum => acc + t,
                        Mode::Max => {
                            if t > acc {
                                t
                            } else {
                                acc
                            }
                        }
                    };
                }
            }
            out[k * len + i] = acc;
        }
    }
}

/// Samples `i0..i0 + LANES` of row `r` of `v` (rows of `len`).
#[inline(always)]
fn strip_of(v: &[f64], r: usize, len: usize, i0: usize) -> &[f64; LANES] {
    v[r * len + i0..r * len + i0 + LANES].try_into().unwrap()
}

/// [`dense_product`]'s full strips of [`LANES`] samples for `CH` outputs
/// (`SUM`: sum mode, else max mode): the strip of all `CH` outputs is
/// accumulated in registers over every `(a, b)`, with the weights of one
/// `(a, b)` side by side in `wt`. Returns where the full strips end.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lanes and channels index several arrays at once
fn dense_product_ch<const CH: usize, const SUM: bool>(
    (w, stride): (&[f64], usize),
    (va, vb): (&[f64], &[f64]),
    nb: usize,
    len: usize,
    out: &mut [f64],
    wt: &mut Vec<f64>,
) -> usize {
    if len == 0 {
        return 0;
    }
    let na = va.len() / len;
    let j_all = na * nb;
    // Every element is written, so the old contents may stay.
    wt.resize(j_all * CH, 0.0);
    for (j, c) in wt.chunks_exact_mut(CH).enumerate() {
        for k in 0..CH {
            c[k] = w[k * stride + j];
        }
    }
    let full = len / LANES * LANES;
    // B's strips, copied once per strip when B is narrow, else read in place.
    const NARROW: usize = 12;
    let mut xbs = [[0.0f64; LANES]; NARROW];
    for i0 in (0..full).step_by(LANES) {
        let mut acc = [[0.0f64; LANES]; CH];
        let narrow = nb <= NARROW;
        if narrow {
            for (x, r) in xbs.iter_mut().zip(vb.chunks_exact(len)) {
                *x = *strip_of(r, 0, len, i0);
            }
        }
        for (a, wa) in wt.chunks_exact(nb * CH).enumerate() {
            let xa = strip_of(va, a, len, i0);
            for (b, wj) in wa.chunks_exact(CH).enumerate() {
                let xb = if narrow {
                    &xbs[b]
                } else {
                    strip_of(vb, b, len, i0)
                };
                let mut x = [0.0f64; LANES];
                for s in 0..LANES {
                    x[s] = xa[s] * xb[s];
                }
                mac_rows::<CH, LANES, SUM>(&mut acc, wj, &x);
            }
        }
        for (k, a) in acc.iter().enumerate() {
            out[k * len + i0..k * len + i0 + LANES].copy_from_slice(a);
        }
    }
    full
}

/// [`dense_product`]'s full strips for more than five outputs: blocks of
/// four output rows, each by [`dense_product_ch`] over its rows of `w`,
/// the last block of one to three. Returns where the full strips end.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dense_product_blocks(
    (w, stride): (&[f64], usize),
    (va, vb): (&[f64], &[f64]),
    nb: usize,
    len: usize,
    mode: Mode,
    out: &mut [f64],
    wt: &mut Vec<f64>,
) -> usize {
    let ch = out.len() / len.max(1);
    let mut full = 0;
    let mut k0 = 0;
    while k0 < ch {
        let kb = 4.min(ch - k0);
        let wk = (&w[k0 * stride..], stride);
        let o = &mut out[k0 * len..(k0 + kb) * len];
        full = match (kb, mode) {
            (4, Mode::Sum) => dense_product_ch::<4, true>(wk, (va, vb), nb, len, o, wt),
            (3, Mode::Sum) => dense_product_ch::<3, true>(wk, (va, vb), nb, len, o, wt),
            (2, Mode::Sum) => dense_product_ch::<2, true>(wk, (va, vb), nb, len, o, wt),
            (_, Mode::Sum) => dense_product_ch::<1, true>(wk, (va, vb), nb, len, o, wt),
            (4, Mode::Max) => dense_product_ch::<4, false>(wk, (va, vb), nb, len, o, wt),
            (3, Mode::Max) => dense_product_ch::<3, false>(wk, (va, vb), nb, len, o, wt),
            (2, Mode::Max) => dense_product_ch::<2, false>(wk, (va, vb), nb, len, o, wt),
            (_, Mode::Max) => dense_product_ch::<1, false>(wk, (va, vb), nb, len, o, wt),
        };
        k0 += kb;
    }
    full
}

/// The adjoint of a sum's child: `out[j] = sum_k w[k, jo + j] u[k]` over the
/// block's `ch` adjoint rows `u`, register-blocked like the upward product.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn dense_transposed(
    w: &[f64],
    j_all: usize,
    jo: usize,
    u: &[f64],
    ch: usize,
    len: usize,
    out: &mut [f64],
    wt: &mut Vec<f64>,
) {
    dense_forward(
        |j, k| w[k * j_all + jo + j],
        ch,
        len,
        Mode::Sum,
        |k, i0| {
            let mut x = [0.0; STRIP];
            x.copy_from_slice(&u[k * len + i0..k * len + i0 + STRIP]);
            x
        },
        |k, i| u[k * len + i],
        out,
        wt,
    );
}

/// `sum_i x_i y_i` in eight independent lanes, so the loop vectorises and
/// is not one long dependency chain (deterministic for a given length).
#[inline(always)]
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        for s in 0..8 {
            acc[s] += a[s] * b[s];
        }
    }
    let mut tail = 0.0;
    for (a, b) in xr.iter().zip(yr) {
        tail += a * b;
    }
    lane_sum(&acc) + tail
}

/// The full strips of one product row `(a, b)` of [`fused_rows`]: A's
/// and B's adjoint strips get `up * xb` and `up * xa` added (`FA`, `FB`:
/// added to 0 instead, the row's first term), and with `GRAD` the lanes
/// of the weight gradients accumulate in `gacc`.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lanes and channels index several arrays at once
fn fused_strips<'a, const CH: usize, const GRAD: bool, const FA: bool, const FB: bool>(
    wj: &[f64; CH],
    strips: impl Iterator<
        Item = (
            (
                (((&'a [f64], &'a [f64]), &'a mut [f64]), &'a mut [f64]),
                &'a [f64],
            ),
            &'a [f64],
        ),
    >,
    gacc: &mut [[f64; LANES]; CH],
) {
    for (((((xa, xb), sa), sb), uc), qc) in strips {
        // Every load of the strip before its two stores, so the compiler
        // need not prove the rows apart to vectorise.
        let mut up = [0.0f64; LANES];
        for s in 0..LANES {
            up[s] = wj[0] * uc[s];
        }
        for k in 1..CH {
            for s in 0..LANES {
                up[s] += wj[k] * uc[k * LANES + s];
            }
        }
        let (mut na, mut nb) = ([0.0f64; LANES], [0.0f64; LANES]);
        for s in 0..LANES {
            let pa = if FA { 0.0 } else { sa[s] };
            let pb = if FB { 0.0 } else { sb[s] };
            na[s] = pa + up[s] * xb[s];
            nb[s] = pb + up[s] * xa[s];
        }
        if GRAD {
            let mut x = [0.0f64; LANES];
            for s in 0..LANES {
                x[s] = xa[s] * xb[s];
            }
            for k in 0..CH {
                for s in 0..LANES {
                    gacc[k][s] += qc[k * LANES + s] * x[s];
                }
            }
        }
        sa.copy_from_slice(&na);
        sb.copy_from_slice(&nb);
    }
}

/// `g[k * stride] += lane_sum(acc[k]) + tail[k]` for every channel `k`
/// of [`fused_rows`]. Its caller passes `acc` through `black_box`, for
/// the reason [`lane_sum`] is not inlined: whole-width loads of the stored
/// accumulators, where the out-of-line copy stalled on loads straddling
/// them.
#[inline(always)]
fn add_lane_sums<const CH: usize>(
    acc: &[[f64; LANES]; CH],
    tail: &[f64; CH],
    g: &mut [f64],
    stride: usize,
) {
    for k in 0..CH {
        let a = &acc[k];
        g[k * stride] +=
            ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7])) + tail[k];
    }
}

/// `((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7))`: the lanes of
/// [`dot`] added in one fixed order (the order [`add_lane_sums`] adds
/// [`fused_rows`]' lanes in, so the two agree to the bit).
///
/// Not inlined on purpose: the accumulators must be stored for the call,
/// and from those stores the compiler vectorises the loops that fill them
/// across lanes. Inlined, it pairs lanes `i` and `i + 4` into
/// half-width vectors and shuffles every product.
#[inline(never)]
fn lane_sum(a: &[f64; 8]) -> f64 {
    ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]))
}

/// [`dense_forward`] over stored input rows `child` (`[j][sample]`).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dense_rows(
    w: &[f64],
    j_all: usize,
    jo: usize,
    child: &[f64],
    cn: usize,
    len: usize,
    mode: Mode,
    out: &mut [f64],
    wt: &mut Vec<f64>,
) {
    dense_forward(
        |k, j| w[k * j_all + jo + j],
        cn,
        len,
        mode,
        |j, i0| {
            let mut x = [0.0; STRIP];
            x.copy_from_slice(&child[j * len + i0..j * len + i0 + STRIP]);
            x
        },
        |j, i| child[j * len + i],
        out,
        wt,
    );
}

/// The downward pass of one chunk: adjoints of every block and
/// per-variable leaf derivatives (the parameter gradient, when asked for,
/// goes to the caller's buffer).
pub(crate) struct Backward {
    /// Per variable `[value * len + i]` log of `dF/d lambda_{v,value}`
    /// (empty unless requested).
    pub leaf: Vec<Vec<f64>>,
}

/// Adds a scaled contribution `2^t_new * u_new` into `2^t * u`, aligning on
/// the larger exponent with exact power-of-two factors. Selects only, so
/// the loops vectorise: where `t_new` is `-inf` (or NaN) the contribution
/// is dropped (`u * 1 + u_new * 0`), where `t` is `-inf` it is taken
/// (`u * 0 + u_new * 1`).
#[inline(always)]
fn accumulate(
    (t, u): (&mut [f64], &mut [f64]),
    (t_new, u_new): (&[f64], &[f64]),
    channels: usize,
    (fa, fb): (&mut Vec<f64>, &mut Vec<f64>),
) {
    let len = t.len();
    fa.clear();
    fb.clear();
    fa.resize(len, 0.0);
    fb.resize(len, 0.0);
    for (((a, &b), x), y) in t
        .iter_mut()
        .zip(t_new)
        .zip(fa.iter_mut())
        .zip(fb.iter_mut())
    {
        let up = b > *a;
        *x = if up { pow2(*a - b) } else { 1.0 };
        *y = if up { 1.0 } else { pow2(b - *a) };
        *a = if up { b } else { *a };
    }
    for k in 0..channels {
        let uk = &mut u[k * len..(k + 1) * len];
        let nk = &u_new[k * len..(k + 1) * len];
        for (((o, &n), &x), &y) in uk.iter_mut().zip(nk).zip(fa.iter()).zip(fb.iter()) {
            *o = *o * x + n * y;
        }
    }
}

/// [`accumulate`] into a zero adjoint (`t = -inf`, `u = 0`), with the same
/// operations, written over whatever `(t, u)` held.
#[inline(always)]
fn accumulate_first(
    (t, u): (&mut [f64], &mut [f64]),
    (t_new, u_new): (&[f64], &[f64]),
    channels: usize,
) {
    let len = t.len();
    for (a, &b) in t.iter_mut().zip(t_new) {
        *a = live_exponent(b);
    }
    for k in 0..channels {
        let uk = &mut u[k * len..(k + 1) * len];
        let nk = &u_new[k * len..(k + 1) * len];
        for ((o, &n), &b) in uk.iter_mut().zip(nk).zip(t_new) {
            // Live: 0 * 2^-inf + n * 1; else 0 * 1 + n * 2^NaN (0).
            *o = if b > f64::NEG_INFINITY {
                0.0 + n
            } else {
                0.0 + n * 0.0
            };
        }
    }
}

/// `2^t_new * u_new` into a block's adjoint slot `(t, u)`: added in with
/// [`accumulate`] if the slot already holds a contribution (`*touched`),
/// else written over whatever the slot held, exactly as [`accumulate`]
/// would add it to a zero adjoint: `-inf` (and NaN) exponents become `-inf`
/// with rows 0. The slots are never zero-filled.
#[inline(always)]
fn deposit(
    (t, u): (&mut [f64], &mut [f64]),
    touched: &mut bool,
    (t_new, u_new): (&[f64], &[f64]),
    channels: usize,
    bufs: (&mut Vec<f64>, &mut Vec<f64>),
) {
    if *touched {
        accumulate((t, u), (t_new, u_new), channels, bufs);
    } else {
        *touched = true;
        accumulate_first((t, u), (t_new, u_new), channels);
    }
}

/// `t` where it is above `-inf`, else (`-inf` or NaN) `-inf`.
#[inline(always)]
fn live_exponent(t: f64) -> f64 {
    if t > f64::NEG_INFINITY {
        t
    } else {
        f64::NEG_INFINITY
    }
}

/// Row `x` of a `[row][sample]` buffer.
#[inline(always)]
fn row(v: &[f64], x: usize, len: usize) -> &[f64] {
    &v[x * len..(x + 1) * len]
}

/// Adjoints of the children of an outer-product block with adjoint rows
/// `u` (one per product channel): `d_q[x] = sum over the other digits of
/// u[idx] * prod_{r != q} v_r[digit_r]`, written to `outs[q]` (zeroed here).
/// Two and three children use partial contractions, so each product row is
/// touched once; more children are contracted one at a time
/// ([`contract_backward`]).
#[inline(always)]
fn outer_product_backward(
    u: &[f64],
    vals: &[&[f64]],
    dims: &[usize],
    len: usize,
    outs: &mut [&mut [f64]],
    tmp: &mut Vec<f64>,
) {
    for o in outs.iter_mut() {
        o.fill(0.0);
    }
    match vals.len() {
        1 => outs[0].copy_from_slice(&u[..dims[0] * len]),
        2 => {
            // dA[a] = sum_b u[a,b] vB[b];  dB[b] = sum_a u[a,b] vA[a].
            let (da, db) = outs.split_at_mut(1);
            let (da, db) = (&mut *da[0], &mut *db[0]);
            let nb = dims[1];
            for a in 0..dims[0] {
                let va = row(vals[0], a, len);
                for b in 0..nb {
                    let ur = row(u, a * nb + b, len);
                    mul_add(&mut da[a * len..(a + 1) * len], ur, row(vals[1], b, len));
                    mul_add(&mut db[b * len..(b + 1) * len], ur, va);
                }
            }
        }
        3 => {
            // w[a,b] = sum_c u[ab,c] vC[c]; dA = w vB, dB = w^T vA,
            // dC[c] = sum_ab u[ab,c] (vA[a] vB[b]).
            let (nb, nc) = (dims[1], dims[2]);
            let (da, rest) = outs.split_at_mut(1);
            let (db, dc) = rest.split_at_mut(1);
            let (da, db, dc) = (&mut *da[0], &mut *db[0], &mut *dc[0]);
            tmp.clear();
            tmp.resize(2 * len, 0.0);
            let (w, vab) = tmp.split_at_mut(len);
            for a in 0..dims[0] {
                let va = row(vals[0], a, len);
                for b in 0..nb {
                    let vb = row(vals[1], b, len);
                    mul_into(vab, va, vb);
                    w.fill(0.0);
                    for c in 0..nc {
                        let ur = row(u, (a * nb + b) * nc + c, len);
                        mul_add(w, ur, row(vals[2], c, len));
                        mul_add(&mut dc[c * len..(c + 1) * len], ur, vab);
                    }
                    mul_add(&mut da[a * len..(a + 1) * len], w, vb);
                    mul_add(&mut db[b * len..(b + 1) * len], w, va);
                }
            }
        }
        _ => contract_backward(u, vals, dims, len, outs),
    }
}

/// [`outer_product_backward`] for any number of children, in time linear
/// in the product's size: the last child's adjoint is
/// `d_n[x] = sum_rest u[rest, x] P[rest]` with `P` the outer product of the
/// other children's rows (built digit by digit from prefix products), and
/// contracting `u` with the last child's rows leaves the adjoint rows of a
/// product of one child fewer, handled the same way. `outs` are zero.
fn contract_backward(
    u: &[f64],
    vals: &[&[f64]],
    dims: &[usize],
    len: usize,
    outs: &mut [&mut [f64]],
) {
    let n = dims.len();
    if n <= 3 {
        let mut tmp = Vec::new();
        outer_product_backward(u, vals, dims, len, outs, &mut tmp);
        return;
    }
    let last = n - 1;
    let dl = dims[last];
    let rest: usize = dims[..last].iter().product();
    let vl = vals[last];
    let mut w = vec![0.0f64; rest * len];
    // prefix[q] = v_0[d_0] * ... * v_q[d_q] for the current digits.
    let mut prefix = vec![0.0f64; last * len];
    let mut digits = vec![0usize; last];
    let fill_prefix = |prefix: &mut [f64], digits: &[usize], from: usize| {
        for q in from..digits.len() {
            let r = row(vals[q], digits[q], len);
            if q == 0 {
                prefix[..len].copy_from_slice(r);
            } else {
                let (lo, hi) = prefix.split_at_mut(q * len);
                mul_into(&mut hi[..len], &lo[(q - 1) * len..], r);
            }
        }
    };
    fill_prefix(&mut prefix, &digits, 0);
    let (head, tail) = outs.split_at_mut(last);
    let d_last = &mut *tail[0];
    for r in 0..rest {
        let p = &prefix[(last - 1) * len..last * len];
        let wr = &mut w[r * len..(r + 1) * len];
        for x in 0..dl {
            let ur = row(u, r * dl + x, len);
            mul_add(wr, ur, row(vl, x, len));
            mul_add(&mut d_last[x * len..(x + 1) * len], ur, p);
        }
        // Next digits (last one fastest), and the prefixes they change.
        let mut q = last;
        while q > 0 {
            q -= 1;
            digits[q] += 1;
            if digits[q] < dims[q] {
                break;
            }
            digits[q] = 0;
        }
        fill_prefix(&mut prefix, &digits, q);
    }
    contract_backward(&w, &vals[..last], &dims[..last], len, head);
}

/// A block's adjoint rows: its exponents `t` and its values `u`.
type Slot<'a> = (&'a mut [f64], &'a mut [f64]);

/// Work rows of [`fused_sum_product_backward`].
#[derive(Default)]
struct FusedScratch {
    up: Vec<f64>,
    x: Vec<f64>,
    uq: Vec<f64>,
    /// `u` and `uq` strip by strip (see [`fused_rows`]).
    uz: Vec<f64>,
    qz: Vec<f64>,
    /// For more than five channels without a gradient.
    wide: WideScratch,
}

/// The downward pass of a sum `S = W (A (x) B)` over a product that was
/// never stored, from the sum's adjoint `2^t u` (for one of several
/// children of a sum, `W` is its columns: `w[k * stride + ab]`):
/// - the product's adjoint rows `p_ab = sum_k w[k, ab] u_k`, at scale `t`,
///   made one row at a time and dropped;
/// - A's adjoint `2^(t + s_B) sum_b p_ab vB_b` into `(ta, da)` and B's
///   `2^(t + s_A) sum_a p_ab vA_a` into `(tb, db)` (written over, whatever
///   they held, with `-inf` where an exponent is NaN, as [`deposit`]
///   would);
/// - with `grad`, `dF/dW[k, ab] += sum_i 2^(t + s_A + s_B) u_k vA_a vB_b`.
///
/// Every sum is taken in the same order as the stored sum-then-product
/// pass takes it, so the results are bit for bit the same.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn fused_sum_product_backward(
    (w, stride): (&[f64], usize),
    (u, t): (&[f64], &[f64]),
    (va, sa): (&[f64], &[f64]),
    (vb, sb): (&[f64], &[f64]),
    len: usize,
    grad: Option<&mut [f64]>,
    ((ta, da), (tb, db)): (Slot<'_>, Slot<'_>),
    sc: &mut FusedScratch,
) {
    let (na, nb, ch) = (va.len() / len, vb.len() / len, u.len() / len);
    let FusedScratch {
        up,
        x,
        uq,
        uz,
        qz,
        wide,
    } = sc;
    for ((o, &x), &y) in ta.iter_mut().zip(t).zip(sb) {
        *o = live_exponent(x + y);
    }
    for ((o, &x), &y) in tb.iter_mut().zip(t).zip(sa) {
        *o = live_exponent(x + y);
    }
    up.resize(len, 0.0);
    x.resize(len, 0.0);
    if grad.is_some() {
        // x doubles as the row of factors 2^(t + s_A + s_B) here.
        for ((q, &ti), (&a, &b)) in x.iter_mut().zip(t).zip(sa.iter().zip(sb)) {
            *q = pow2((ti + a) + b);
        }
        // Every element is written, so the old contents may stay.
        uq.resize(ch * len, 0.0);
        for k in 0..ch {
            mul_into(&mut uq[k * len..(k + 1) * len], x, row(u, k, len));
        }
    }
    if (1..=5).contains(&ch) {
        // Strip-major copies: the `ch` rows' samples `i0..i0 + LANES` side
        // by side, for every full strip.
        strip_major(uz, u, ch, len);
        if grad.is_some() {
            strip_major(qz, uq, ch, len);
        }
    }
    let rows = FusedRows {
        w,
        stride,
        u,
        uq: if grad.is_some() { uq } else { &[] },
        uz,
        qz: if grad.is_some() { qz } else { uz },
        va,
        vb,
        len,
    };
    // The common channel counts get a copy with the channel loops unrolled
    // and the accumulators in registers.
    match (ch, grad) {
        (1, Some(g)) => fused_rows::<1, true>(&rows, da, db, g),
        (2, Some(g)) => fused_rows::<2, true>(&rows, da, db, g),
        (3, Some(g)) => fused_rows::<3, true>(&rows, da, db, g),
        (4, Some(g)) => fused_rows::<4, true>(&rows, da, db, g),
        (5, Some(g)) => fused_rows::<5, true>(&rows, da, db, g),
        (1, None) => fused_rows::<1, false>(&rows, da, db, &mut []),
        (2, None) => fused_rows::<2, false>(&rows, da, db, &mut []),
        (3, None) => fused_rows::<3, false>(&rows, da, db, &mut []),
        (4, None) => fused_rows::<4, false>(&rows, da, db, &mut []),
        (5, None) => fused_rows::<5, false>(&rows, da, db, &mut []),
        // More channels (the template SPNs' mixtures), no gradient.
        (_, None) if ch > 5 => {
            fused_backward_wide((w, stride), u, (va, vb), len, (da, db), wide);
        }
        (_, grad) => {
            da.fill(0.0);
            db.fill(0.0);
            let mut grad = grad;
            for a in 0..na {
                let ra = row(va, a, len);
                for b in 0..nb {
                    let rb = row(vb, b, len);
                    let j = a * nb + b;
                    let w0 = w[j];
                    for (p, &x0) in up.iter_mut().zip(row(u, 0, len)) {
                        *p = w0 * x0;
                    }
                    for k in 1..ch {
                        axpy(up, w[k * stride + j], row(u, k, len));
                    }
                    mul_add(&mut da[a * len..(a + 1) * len], up, rb);
                    mul_add(&mut db[b * len..(b + 1) * len], up, ra);
                    if let Some(g) = grad.as_deref_mut() {
                        mul_into(x, ra, rb);
                        for k in 0..ch {
                            g[k * stride + j] += dot(row(uq, k, len), x);
                        }
                    }
                }
            }
        }
    }
}

/// Strip-major copy of the first `len / LANES` full strips of `n` rows of
/// `len` samples: `z[(strip * n + r) * LANES + lane]`.
#[inline(always)]
fn strip_major(z: &mut Vec<f64>, rows: &[f64], n: usize, len: usize) {
    // Every element is written, so the old contents may stay.
    z.resize(len / LANES * n * LANES, 0.0);
    for (c, zc) in z.chunks_exact_mut(n * LANES).enumerate() {
        for (k, zk) in zc.chunks_exact_mut(LANES).enumerate() {
            zk.copy_from_slice(&rows[k * len + c * LANES..][..LANES]);
        }
    }
}

/// The inverse of [`strip_major`]: the full strips of `rows` from `z`.
#[inline(always)]
fn rows_of_strips(z: &[f64], rows: &mut [f64], n: usize, len: usize) {
    for (c, zc) in z.chunks_exact(n * LANES).enumerate() {
        for (k, zk) in zc.chunks_exact(LANES).enumerate() {
            rows[k * len + c * LANES..][..LANES].copy_from_slice(zk);
        }
    }
}

/// Work buffers of [`fused_backward_wide`].
#[derive(Default)]
struct WideScratch {
    /// The weights, `[a][block of b][k][b]`, each block's `b` side by side
    /// (blocks of fewer than four padded with 0).
    wt: Vec<[f64; 4]>,
    /// `u` strip-major, `[strip][k]`.
    uz: Vec<[f64; LANES]>,
    /// A's and B's rows and A's and B's adjoints, strip-major.
    az: Vec<f64>,
    bz: Vec<f64>,
    daz: Vec<f64>,
    dbz: Vec<f64>,
}

/// [`fused_sum_product_backward`] without a gradient for any number of
/// channels (the template SPNs' mixtures). Everything is read and written
/// strip-major ([`strip_major`]); per strip of [`LANES`] samples and row
/// `a` of A, the product's adjoint rows `p_ab` of a block of up to four `b`
/// are formed in registers over every channel, A's adjoint accumulates in
/// registers over `b` and B's rows get their term added. Each sample's sums
/// are taken in the order of [`fused_rows`]' (`p` from channel 0, A's over
/// `b` and B's over `a`, each from 0), so the bits are the same.
#[inline(always)]
fn fused_backward_wide(
    (w, stride): (&[f64], usize),
    u: &[f64],
    (va, vb): (&[f64], &[f64]),
    len: usize,
    (da, db): (&mut [f64], &mut [f64]),
    sc: &mut WideScratch,
) {
    let ch = u.len() / len;
    let (na, nb) = (va.len() / len, vb.len() / len);
    let WideScratch {
        wt,
        uz,
        az,
        bz,
        daz,
        dbz,
    } = sc;
    wt.clear();
    let blocks = nb.div_ceil(4);
    for a in 0..na {
        for b0 in (0..nb).step_by(4) {
            let bb = 4.min(nb - b0);
            for k in 0..ch {
                let mut x = [0.0; 4];
                x[..bb].copy_from_slice(&w[k * stride + a * nb + b0..][..bb]);
                wt.push(x);
            }
        }
    }
    let full = len / LANES * LANES;
    // Every element is written, so the old contents may stay.
    uz.resize(len / LANES * ch, [0.0; LANES]);
    for (c, zc) in uz.chunks_exact_mut(ch.max(1)).enumerate() {
        for (k, zk) in zc.iter_mut().enumerate() {
            zk.copy_from_slice(&u[k * len + c * LANES..][..LANES]);
        }
    }
    strip_major(az, va, na, len);
    strip_major(bz, vb, nb, len);
    daz.resize(az.len(), 0.0);
    dbz.resize(bz.len(), 0.0);
    let strips = uz
        .chunks_exact(ch.max(1))
        .zip(az.chunks_exact(na * LANES))
        .zip(bz.chunks_exact(nb * LANES))
        .zip(daz.chunks_exact_mut(na * LANES))
        .zip(dbz.chunks_exact_mut(nb * LANES));
    for ((((uc, xas), xbs), das), dbs) in strips {
        let per_a = wt.chunks_exact((blocks * ch).max(1));
        for (a, ((xa, da_a), wa)) in xas
            .chunks_exact(LANES)
            .zip(das.chunks_exact_mut(LANES))
            .zip(per_a)
            .enumerate()
        {
            let xa: &[f64; LANES] = xa.try_into().unwrap();
            let mut acc = [0.0f64; LANES];
            let mut wrest = wa;
            for b0 in (0..nb).step_by(4) {
                let bb = 4.min(nb - b0);
                let (wblk, r) = wrest.split_at(ch);
                wrest = r;
                let xb = &xbs[b0 * LANES..(b0 + bb) * LANES];
                let d = &mut dbs[b0 * LANES..(b0 + bb) * LANES];
                let args = (wblk, uc, xa, xb);
                match (bb, a == 0) {
                    (4, false) => fused_back_block::<4, false>(args, d, &mut acc),
                    (3, false) => fused_back_block::<3, false>(args, d, &mut acc),
                    (2, false) => fused_back_block::<2, false>(args, d, &mut acc),
                    (_, false) => fused_back_block::<1, false>(args, d, &mut acc),
                    (4, true) => fused_back_block::<4, true>(args, d, &mut acc),
                    (3, true) => fused_back_block::<3, true>(args, d, &mut acc),
                    (2, true) => fused_back_block::<2, true>(args, d, &mut acc),
                    (_, true) => fused_back_block::<1, true>(args, d, &mut acc),
                }
            }
            da_a.copy_from_slice(&acc);
        }
    }
    rows_of_strips(daz, da, na, len);
    rows_of_strips(dbz, db, nb, len);
    for i in full..len {
        for a in 0..na {
            let mut acc = 0.0f64;
            for b in 0..nb {
                let j = a * nb + b;
                let mut up = w[j] * u[i];
                for k in 1..ch {
                    up += w[k * stride + j] * u[k * len + i];
                }
                acc += up * vb[b * len + i];
                let pb = if a == 0 { 0.0 } else { db[b * len + i] };
                db[b * len + i] = pb + up * va[a * len + i];
            }
            da[a * len + i] = acc;
        }
    }
}

/// The weights, `u` strip, A's strip and B's rows of a block of
/// [`fused_back_block`].
type BlockInputs<'a> = (
    &'a [[f64; 4]],
    &'a [[f64; LANES]],
    &'a [f64; LANES],
    &'a [f64],
);

/// One block of `BB` product rows `(a, b)` of [`fused_backward_wide`] for
/// one strip: `wblk` holds their weights `[k][b]`, `uc` the strip of `u`,
/// `xb` and `d` B's rows and adjoints of the block. `FRESH`: B's adjoints
/// get their first term (`a` is 0), added to 0 rather than to what they
/// held.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lanes and rows index several arrays at once
fn fused_back_block<const BB: usize, const FRESH: bool>(
    (wblk, uc, xa, xb): BlockInputs<'_>,
    d: &mut [f64],
    acc: &mut [f64; LANES],
) {
    // `p` starts from 0 where `fused_rows` starts from the first term
    // (peeling that term off, or starting from -0, stops the vectoriser).
    // The two differ at most in the sign of a zero `p`, and no adjoint bit
    // depends on it: A's and B's adjoints are sums that start from +0, so
    // they are never -0, and adding a +0 or -0 term to such a sum leaves it
    // unchanged.
    let mut p = [[0.0f64; LANES]; BB];
    for (wk, uk) in wblk.iter().zip(uc) {
        for bb in 0..BB {
            let wv = wk[bb];
            for s in 0..LANES {
                p[bb][s] += wv * uk[s];
            }
        }
    }
    // Local copies, every load before the store, so the compiler need not
    // prove the rows apart to vectorise the lanes.
    let xa = *xa;
    let mut a = *acc;
    for ((pb, xr), dr) in p
        .iter()
        .zip(xb.chunks_exact(LANES))
        .zip(d.chunks_exact_mut(LANES))
    {
        let xr: [f64; LANES] = xr.try_into().unwrap();
        let old: [f64; LANES] = if FRESH {
            [0.0; LANES]
        } else {
            (&*dr).try_into().unwrap()
        };
        let mut nd = [0.0f64; LANES];
        for s in 0..LANES {
            a[s] += pb[s] * xr[s];
            nd[s] = old[s] + pb[s] * xa[s];
        }
        dr.copy_from_slice(&nd);
    }
    *acc = a;
}

/// The inputs of [`fused_rows`].
struct FusedRows<'a> {
    /// Weight of product row `j` for channel `k`: `w[k * stride + j]`.
    w: &'a [f64],
    stride: usize,
    u: &'a [f64],
    /// `u` times `2^(t + s_A + s_B)` (empty without a gradient).
    uq: &'a [f64],
    /// The full strips of `u` and `uq`, strip-major: `[strip][k][lane]`
    /// (`qz` is `uz` without a gradient).
    uz: &'a [f64],
    qz: &'a [f64],
    va: &'a [f64],
    vb: &'a [f64],
    len: usize,
}

/// Lanes of [`fused_rows`] and [`dense_product_ch`]; the same as
/// [`dot`]'s, so the gradient sums come out in the same order.
const LANES: usize = 8;

/// The loops of [`fused_sum_product_backward`] for `CH` channels, with the
/// gradient (`GRAD`, into `grad`) or without: one pass over the samples
/// per product row, in strips of [`LANES`] samples in which the product's
/// adjoint, both children's adjoints and the weight gradients' partial
/// sums are formed in registers. Sums are taken in the order the
/// row-at-a-time loops take them (the gradient's exactly as [`dot`] does),
/// so the results are the same bits.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // lanes and channels index several arrays at once
fn fused_rows<const CH: usize, const GRAD: bool>(
    r: &FusedRows<'_>,
    da: &mut [f64],
    db: &mut [f64],
    grad: &mut [f64],
) {
    let len = r.len;
    let nb = r.vb.len() / len;
    let stride = r.stride;
    let full = len / LANES * LANES;
    for (a, (ra, da_a)) in
        r.va.chunks_exact(len)
            .zip(da.chunks_exact_mut(len))
            .enumerate()
    {
        for (b, rb) in r.vb.chunks_exact(len).enumerate() {
            let db_b = &mut db[b * len..(b + 1) * len];
            // The first term of A's and B's adjoint rows is added to 0
            // rather than to the rows' old contents, so they need no
            // zero-filling.
            let (fresh_a, fresh_b) = (b == 0, a == 0);
            let j = a * nb + b;
            let mut wj = [0.0f64; CH];
            for k in 0..CH {
                wj[k] = r.w[k * stride + j];
            }
            let mut gacc = [[0.0f64; LANES]; CH];
            let strips = ra
                .chunks_exact(LANES)
                .zip(rb.chunks_exact(LANES))
                .zip(da_a.chunks_exact_mut(LANES))
                .zip(db_b.chunks_exact_mut(LANES))
                .zip(r.uz.chunks_exact(CH * LANES))
                .zip(r.qz.chunks_exact(CH * LANES));
            match (fresh_a, fresh_b) {
                (false, false) => fused_strips::<CH, GRAD, false, false>(&wj, strips, &mut gacc),
                (true, false) => fused_strips::<CH, GRAD, true, false>(&wj, strips, &mut gacc),
                (false, true) => fused_strips::<CH, GRAD, false, true>(&wj, strips, &mut gacc),
                (true, true) => fused_strips::<CH, GRAD, true, true>(&wj, strips, &mut gacc),
            }
            let mut tail = [0.0f64; CH];
            for i in full..len {
                let mut up = wj[0] * r.u[i];
                for k in 1..CH {
                    up += wj[k] * r.u[k * len + i];
                }
                let (pa, pb) = (
                    if fresh_a { 0.0 } else { da_a[i] },
                    if fresh_b { 0.0 } else { db_b[i] },
                );
                da_a[i] = pa + up * rb[i];
                db_b[i] = pb + up * ra[i];
                if GRAD {
                    let x = ra[i] * rb[i];
                    for k in 0..CH {
                        tail[k] += r.uq[k * len + i] * x;
                    }
                }
            }
            if GRAD {
                // Through memory (see `add_lane_sums`).
                let gacc = std::hint::black_box(gacc);
                add_lane_sums(&gacc, &tail, &mut grad[j..], stride);
            }
        }
    }
}

/// Runs the downward pass for seeds `seed(o, i)` = dF/d log R_o of sample `i`
/// of the chunk (0 where the output does not enter `F`). With `grad`
/// (`net.params.len()` long), `dF/dparam` over the chunk is written to it.
pub(crate) fn backward(
    net: &Network,
    ev: &Evidence,
    pass: &Pass<'_>,
    seed: &dyn Fn(usize, usize) -> f64,
    grad: Option<&mut [f64]>,
    want_leaf: bool,
) -> Backward {
    simd(
        #[inline(always)]
        || backward_impl(net, ev, pass, seed, grad, want_leaf),
    )
}

/// The two disjoint rows `[a, a + na)` and `[b, b + nb)` of `buf`.
fn two_mut(buf: &mut [f64], (a, na): (usize, usize), (b, nb): (usize, usize)) -> [&mut [f64]; 2] {
    if a < b {
        let (lo, hi) = buf.split_at_mut(b);
        [&mut lo[a..a + na], &mut hi[..nb]]
    } else {
        let (lo, hi) = buf.split_at_mut(a);
        [&mut hi[..na], &mut lo[b..b + nb]]
    }
}

#[inline(always)]
fn backward_impl(
    net: &Network,
    ev: &Evidence,
    pass: &Pass<'_>,
    seed: &dyn Fn(usize, usize) -> f64,
    grad: Option<&mut [f64]>,
    want_leaf: bool,
) -> Backward {
    let len = pass.len;
    let start = pass.start;
    let nb = net.blocks.len();
    let lay = pass.layout;
    let (voff, soff) = (&lay.voff, &lay.soff);
    // Adjoints `2^t u` of every stored block, placed like the activations.
    // A block's slot is written by its first contribution (see `deposit`)
    // and read only once `touched`, so the buffers are not filled first.
    let mut t = pool::take_at_least(lay.rows * len);
    let mut u = pool::take_at_least(lay.channels * len);
    let mut touched = vec![false; nb];
    let want_grad = grad.is_some();
    let grad = grad.unwrap_or_default();
    grad.fill(0.0);
    let mut fa = Vec::new();
    let mut fb = Vec::new();
    let mut tn = vec![0.0f64; len];
    let mut un: Vec<f64> = Vec::new();
    let mut tmp: Vec<f64> = Vec::new();
    let mut wt: Vec<f64> = Vec::new();

    // Seeds: D_root[ch] = g / V = 2^-(s + e) * g / (v 2^-e), with e the
    // exponent of v so the divisor lies in [1, 2) and cannot overflow.
    for (o, out) in net.outputs.iter().enumerate() {
        let bi = out.block.index();
        let ch = net.blocks[bi].channels as usize;
        let k = out.channel as usize;
        un.clear();
        un.resize(ch * len, 0.0);
        for i in 0..len {
            let g = seed(o, i);
            let s = pass.scale[soff[bi] * len + i];
            let v = pass.val[(voff[bi] + k) * len + i];
            if g == 0.0 || s == f64::NEG_INFINITY || !(v > 0.0 && v.is_finite()) {
                tn[i] = f64::NEG_INFINITY;
            } else {
                let e = exponent(v);
                tn[i] = -(s + e);
                un[k * len + i] = g / (v * pow2(-e));
            }
        }
        let off = voff[bi] * len;
        deposit(
            (
                &mut t[soff[bi] * len..(soff[bi] + 1) * len],
                &mut u[off..off + ch * len],
            ),
            &mut touched[bi],
            (&tn, &un),
            ch,
            (&mut fa, &mut fb),
        );
    }

    // Leaf adjoints `2^t u` per variable, in one pooled buffer: the
    // exponent rows, then `[value][sample]` rows from `leaf_at[var]`. A
    // variable's rows are written by its first contribution
    // (`accumulate_first`), so the buffer is not filled first.
    let nv = net.vars.len();
    let mut leaf_at = Vec::with_capacity(nv + 1);
    let mut at = 0usize;
    for v in &net.vars {
        leaf_at.push(at);
        at += v.arity as usize * len;
    }
    leaf_at.push(at);
    let mut leaf_buf = if want_leaf {
        pool::take_at_least(nv * len + at)
    } else {
        Vec::new()
    };
    let mut leaf_touched = vec![false; nv];
    let (leaf_ts, leaf_us) = leaf_buf.split_at_mut(if want_leaf { nv * len } else { 0 });
    // `2^t_new u_new` added to variable `vi`'s leaf adjoint.
    macro_rules! add_leaf {
        ($vi:expr, $new:expr, $n:expr) => {{
            let vi = $vi;
            let slot = (
                &mut leaf_ts[vi * len..(vi + 1) * len],
                &mut leaf_us[leaf_at[vi]..leaf_at[vi + 1]],
            );
            if leaf_touched[vi] {
                accumulate(slot, $new, $n, (&mut fa, &mut fb));
            } else {
                leaf_touched[vi] = true;
                accumulate_first(slot, $new, $n);
            }
        }};
    }

    let mut partial = vec![0.0f64; len];
    let mut tb = vec![0.0f64; len];
    let mut fused_bufs = FusedScratch::default();
    // Adjoints of fused products' children that already hold one.
    let (mut da, mut db, mut ta, mut tbb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // The contributions of a product fused into a sum of several children
    // to its children's adjoints, `[t_A | t_B | d_A | d_B]`, made by the sum
    // and deposited when the loop reaches the product, where the stored
    // product would deposit them: every adjoint then gets its contributions
    // in the stored layout's order, so the same bits. The flag: whether
    // any exponent is live (the stored product skips itself if none is).
    let mut pending: Vec<Option<(bool, Vec<f64>)>> = (0..nb).map(|_| None).collect();
    for bi in (0..nb).rev() {
        if let Some((live, buf)) = pending[bi].take() {
            let b = &net.blocks[bi];
            let (ca, cb) = (b.children[0].index(), b.children[1].index());
            let (na, nbc) = (
                net.blocks[ca].channels as usize,
                net.blocks[cb].channels as usize,
            );
            if live {
                let (ts, ds) = buf.split_at(2 * len);
                for (c, n, tc, dc) in [
                    (ca, na, &ts[..len], &ds[..na * len]),
                    (cb, nbc, &ts[len..], &ds[na * len..(na + nbc) * len]),
                ] {
                    deposit(
                        (
                            &mut t[soff[c] * len..(soff[c] + 1) * len],
                            &mut u[voff[c] * len..(voff[c] + n) * len],
                        ),
                        &mut touched[c],
                        (tc, dc),
                        n,
                        (&mut fa, &mut fb),
                    );
                }
            }
            pool::give(buf);
            continue;
        }
        if lay.fused[bi] || !touched[bi] {
            // Its parent sum took care of it, or nothing reaches it.
            continue;
        }
        let b = &net.blocks[bi];
        let ch = b.channels as usize;
        tb.copy_from_slice(&t[soff[bi] * len..(soff[bi] + 1) * len]);
        if tb.iter().all(|&x| x == f64::NEG_INFINITY) {
            continue;
        }
        let off = voff[bi] * len;
        let (u_lo, u_hi) = u.split_at_mut(off);
        let ub = &u_hi[..ch * len];
        let (t_lo, _) = t.split_at_mut(soff[bi] * len);
        let scale_of = |c: usize| pass.scale_of(c);
        let val_of = |c: usize, n: usize| pass.val_of(c, n);
        // The adjoint rows of stored child `c` (of `n` channels).
        macro_rules! child_adjoint {
            ($c:expr, $n:expr) => {
                (
                    &mut t_lo[soff[$c] * len..(soff[$c] + 1) * len],
                    &mut u_lo[voff[$c] * len..(voff[$c] + $n) * len],
                )
            };
        }
        // Deposits `(t_new, u_new)` (of `n` channels) into stored child `c`.
        macro_rules! deposit_child {
            ($c:expr, $n:expr, $new:expr) => {
                deposit(
                    child_adjoint!($c, $n),
                    &mut touched[$c],
                    $new,
                    $n,
                    (&mut fa, &mut fb),
                )
            };
        }
        match b.kind {
            BlockKind::Indicator(v) => {
                if want_leaf {
                    add_leaf!(v.0 as usize, (&tb, ub), ch);
                }
            }
            BlockKind::SoftEvidence(v) => {
                if want_leaf {
                    // dF/d lambda_k = D_k exp(l_k) = 2^(t + e) D_k exp(l_k - e ln 2)
                    // with e from the max over *all* k. Where the sample has
                    // no hard value, forward used the same e and stored
                    // exactly these factors: reuse them instead of exp.
                    let xs = ev.values_of(v.0, start, start + len);
                    let fwd_s = scale_of(bi);
                    let fwd_v = val_of(bi, ch);
                    // Every element of the first `ch` rows is written.
                    if un.len() < ch * len {
                        un.resize(ch * len, 0.0);
                    }
                    if xs.iter().all(|&x| x == MISSING) {
                        tn.copy_from_slice(fwd_s);
                        mul_into(&mut un, ub, fwd_v);
                    } else {
                        tn.fill(f64::NEG_INFINITY);
                        for k in 0..ch {
                            for (m, &l) in tn.iter_mut().zip(ev.soft_of(v.0, k, start, start + len))
                            {
                                if l > *m {
                                    *m = l;
                                }
                            }
                        }
                        for m in tn.iter_mut() {
                            if *m > f64::NEG_INFINITY {
                                *m = (*m / LN_2).floor();
                            }
                        }
                        for k in 0..ch {
                            let l = ev.soft_of(v.0, k, start, start + len);
                            for i in 0..len {
                                let e = f64::exp(l[i] - tn[i] * LN_2);
                                let f = if tn[i] > f64::NEG_INFINITY { e } else { 0.0 };
                                un[k * len + i] = ub[k * len + i] * f;
                            }
                        }
                    }
                    for (x, &y) in tn.iter_mut().zip(&tb) {
                        *x += y;
                    }
                    add_leaf!(v.0 as usize, (&tn, &un[..ch * len]), ch);
                }
            }
            BlockKind::Categorical(v) => {
                let a = b.inputs as usize;
                let xs = ev.values_of(v.0, start, start + len);
                let theta = &net.params[b.param_offset..b.param_offset + ch * a];
                // Forward normalised this block: V = 2^s v with the stored
                // scale; the adjoint is of the true value, so no rescale here.
                if want_grad {
                    let g = &mut grad[b.param_offset..b.param_offset + ch * a];
                    for i in 0..len {
                        if tb[i] == f64::NEG_INFINITY {
                            continue;
                        }
                        let e = pow2(tb[i]);
                        for m in 0..ch {
                            let d = e * ub[m * len + i];
                            if xs[i] == MISSING {
                                for x in 0..a {
                                    g[m * a + x] += d;
                                }
                            } else {
                                g[m * a + xs[i] as usize] += d;
                            }
                        }
                    }
                }
                if want_leaf {
                    un.clear();
                    un.resize(a * len, 0.0);
                    for m in 0..ch {
                        for x in 0..a {
                            let th = theta[m * a + x];
                            axpy(
                                &mut un[x * len..(x + 1) * len],
                                th,
                                &ub[m * len..(m + 1) * len],
                            );
                        }
                    }
                    add_leaf!(v.0 as usize, (&tb, &un), a);
                }
            }
            BlockKind::Sum => {
                let j_all = b.inputs as usize;
                let w = &net.params[b.param_offset..b.param_offset + ch * j_all];
                if let [p] = b.children[..]
                    && lay.fused[p.index()]
                {
                    // Sum over a product computed on the fly (see
                    // `LiveLayout::stored`).
                    let pb = &net.blocks[p.index()];
                    let (ca, cb) = (pb.children[0].index(), pb.children[1].index());
                    let (na, nbc) = (
                        net.blocks[ca].channels as usize,
                        net.blocks[cb].channels as usize,
                    );
                    let g = if want_grad {
                        Some(&mut grad[b.param_offset..b.param_offset + ch * j_all])
                    } else {
                        None
                    };
                    // A child's first contribution is computed straight into
                    // its slot, a later one into `da`/`db` and added in.
                    let (first_a, first_b) = (!touched[ca], !touched[cb]);
                    let [ua, ubc] = two_mut(
                        u_lo,
                        (voff[ca] * len, na * len),
                        (voff[cb] * len, nbc * len),
                    );
                    let [sa, sb] = two_mut(t_lo, (soff[ca] * len, len), (soff[cb] * len, len));
                    let out_a = if first_a {
                        (sa, ua)
                    } else {
                        ta.resize(len, 0.0);
                        da.resize(na * len, 0.0);
                        (&mut ta[..], &mut da[..])
                    };
                    let out_b = if first_b {
                        (sb, ubc)
                    } else {
                        tbb.resize(len, 0.0);
                        db.resize(nbc * len, 0.0);
                        (&mut tbb[..], &mut db[..])
                    };
                    fused_sum_product_backward(
                        (w, j_all),
                        (ub, &tb),
                        (val_of(ca, na), scale_of(ca)),
                        (val_of(cb, nbc), scale_of(cb)),
                        len,
                        g,
                        (out_a, out_b),
                        &mut fused_bufs,
                    );
                    if first_a {
                        touched[ca] = true;
                    } else {
                        deposit_child!(ca, na, (&ta[..len], &da[..na * len]));
                    }
                    if first_b {
                        touched[cb] = true;
                    } else {
                        deposit_child!(cb, nbc, (&tbb[..len], &db[..nbc * len]));
                    }
                    continue;
                }
                let mut jo = 0usize;
                for c in &b.children {
                    let ci = c.index();
                    let cn = net.blocks[ci].channels as usize;
                    if lay.fused[ci] {
                        // A product computed on the fly: its children's
                        // contributions, kept until the loop reaches it.
                        let pb = &net.blocks[ci];
                        let (ca, cb) = (pb.children[0].index(), pb.children[1].index());
                        let (na, nbc) = (
                            net.blocks[ca].channels as usize,
                            net.blocks[cb].channels as usize,
                        );
                        // Every element is written, so stale contents are fine.
                        let mut buf = pool::take_at_least((2 + na + nbc) * len);
                        let (ts, ds) = buf.split_at_mut(2 * len);
                        let (ta, tbc) = ts.split_at_mut(len);
                        let (da, dbc) = ds.split_at_mut(na * len);
                        let g = if want_grad {
                            Some(&mut grad[b.param_offset + jo..b.param_offset + ch * j_all])
                        } else {
                            None
                        };
                        fused_sum_product_backward(
                            (&w[jo..], j_all),
                            (ub, &tb),
                            (val_of(ca, na), scale_of(ca)),
                            (val_of(cb, nbc), scale_of(cb)),
                            len,
                            g,
                            ((ta, da), (tbc, dbc)),
                            &mut fused_bufs,
                        );
                        let live = tb.iter().any(|&x| x > f64::NEG_INFINITY);
                        pending[ci] = Some((live, buf));
                        jo += cn;
                        continue;
                    }
                    // An indicator's adjoint is only ever read for leaf
                    // derivatives.
                    let need_child =
                        want_leaf || !matches!(net.blocks[ci].kind, BlockKind::Indicator(_));
                    // Adjoint of the child: W^T u, straight into its slot
                    // if it is the first.
                    let direct = need_child && !touched[ci];
                    if direct {
                        let (tc, uc) = child_adjoint!(ci, cn);
                        dense_transposed(w, j_all, jo, ub, ch, len, uc, &mut wt);
                        for (o, &x) in tc.iter_mut().zip(&tb) {
                            *o = live_exponent(x);
                        }
                        touched[ci] = true;
                    } else if need_child {
                        un.clear();
                        un.resize(cn * len, 0.0);
                        dense_transposed(w, j_all, jo, ub, ch, len, &mut un, &mut wt);
                    }
                    if want_grad {
                        // dF/dW[k,j] = sum_i 2^(t + s_c) u[k] v_c[j].
                        for ((p, &x), &y) in partial.iter_mut().zip(&tb).zip(scale_of(ci)) {
                            *p = pow2(x + y);
                        }
                        let vc = val_of(ci, cn);
                        tmp.clear();
                        tmp.resize(len, 0.0);
                        let g = &mut grad[b.param_offset..b.param_offset + ch * j_all];
                        for k in 0..ch {
                            mul_into(&mut tmp, &partial, &ub[k * len..(k + 1) * len]);
                            for j in 0..cn {
                                let vj = &vc[j * len..(j + 1) * len];
                                g[k * j_all + jo + j] += dot(&tmp, vj);
                            }
                        }
                    }
                    if need_child && !direct {
                        deposit_child!(ci, cn, (&tb, &un));
                    }
                    jo += cn;
                }
            }
            BlockKind::Product => {
                let dims: Vec<usize> = b
                    .children
                    .iter()
                    .map(|c| net.blocks[c.index()].channels as usize)
                    .collect();
                let vals: Vec<&[f64]> = b
                    .children
                    .iter()
                    .zip(&dims)
                    .map(|(c, &d)| val_of(c.index(), d))
                    .collect();
                let total: usize = dims.iter().sum();
                un.clear();
                un.resize(total * len, 0.0);
                {
                    let mut outs: Vec<&mut [f64]> = Vec::with_capacity(dims.len());
                    let mut rest: &mut [f64] = &mut un;
                    for &d in &dims {
                        let (head, tail) = rest.split_at_mut(d * len);
                        outs.push(head);
                        rest = tail;
                    }
                    outer_product_backward(ub, &vals, &dims, len, &mut outs, &mut tmp);
                }
                let mut at = 0usize;
                for (pos, c) in b.children.iter().enumerate() {
                    let ci = c.index();
                    let cn = dims[pos];
                    // t' = t + the other children's scales.
                    tn.copy_from_slice(&tb);
                    for (q, o) in b.children.iter().enumerate() {
                        if q != pos {
                            for (x, &y) in tn.iter_mut().zip(scale_of(o.index())) {
                                *x += y;
                            }
                        }
                    }
                    deposit_child!(ci, cn, (&tn, &un[at * len..(at + cn) * len]));
                    at += cn;
                }
            }
            BlockKind::ElementwiseProduct => {
                for (pos, c) in b.children.iter().enumerate() {
                    let ci = c.index();
                    un.clear();
                    un.extend_from_slice(ub);
                    tn.copy_from_slice(&tb);
                    for (q, o) in b.children.iter().enumerate() {
                        if q != pos {
                            for (x, &y) in tn.iter_mut().zip(scale_of(o.index())) {
                                *x += y;
                            }
                            for (x, &y) in un.iter_mut().zip(val_of(o.index(), ch)) {
                                *x *= y;
                            }
                        }
                    }
                    deposit_child!(ci, ch, (&tn, &un));
                }
            }
        }
    }
    pool::give(t);
    pool::give(u);

    let mut leaf = Vec::new();
    if want_leaf {
        for (vi, v) in net.vars.iter().enumerate() {
            let a = v.arity as usize;
            let mut out = vec![f64::NEG_INFINITY; a * len];
            // Untouched: `t = -inf, u = 0`, all `-inf`.
            if leaf_touched[vi] {
                let lt = &leaf_ts[vi * len..(vi + 1) * len];
                let lu = &leaf_us[leaf_at[vi]..leaf_at[vi + 1]];
                for k in 0..a {
                    for i in 0..len {
                        let x = lu[k * len + i];
                        if x > 0.0 && lt[i] > f64::NEG_INFINITY {
                            out[k * len + i] = lt[i] * LN_2 + f64::ln(x);
                        } else if x < 0.0 {
                            out[k * len + i] = f64::NAN;
                        }
                    }
                }
            }
            leaf.push(out);
        }
    }
    pool::give(leaf_buf);
    Backward { leaf }
}

/// MPE back-tracking for output `o` over a max-mode pass: fills `assign`
/// (`[var * len + i]`, pre-filled with the evidence) and returns, per sample,
/// the selected channel count (for hard EM) via `on_edge(param_index)`.
pub(crate) fn traceback(
    net: &Network,
    ev: &Evidence,
    pass: &Pass<'_>,
    o: usize,
    assign: &mut [u32],
    on_param: &mut dyn FnMut(usize),
) {
    let len = pass.len;
    let start = pass.start;
    let nb = net.blocks.len();
    const NONE: u32 = u32::MAX;
    let mut sel = vec![NONE; nb * len];
    // A sum's candidates for one sample, and a column of a block.
    let (mut cand, mut col) = (Vec::new(), Vec::new());
    let out = net.outputs[o];
    for i in 0..len {
        sel[out.block.index() * len + i] = out.channel;
    }
    for bi in (0..nb).rev() {
        let b = &net.blocks[bi];
        for i in 0..len {
            let k = sel[bi * len + i];
            if k == NONE {
                continue;
            }
            let k = k as usize;
            match b.kind {
                BlockKind::Indicator(v) | BlockKind::SoftEvidence(v) => {
                    // Observed values are kept even where every channel is 0
                    // (an impossible sample), where any channel would "win".
                    let slot = &mut assign[v.0 as usize * len + i];
                    if *slot == MISSING {
                        *slot = k as u32;
                    }
                }
                BlockKind::Categorical(v) => {
                    let a = b.inputs as usize;
                    let x = ev.values_of(v.0, start + i, start + i + 1)[0];
                    let row = &net.params[b.param_offset + k * a..b.param_offset + (k + 1) * a];
                    let x = if x == MISSING {
                        argmax(row)
                    } else {
                        x as usize
                    };
                    assign[v.0 as usize * len + i] = x as u32;
                    on_param(b.param_offset + k * a + x);
                }
                BlockKind::Product => {
                    let mut r = k;
                    for c in b.children.iter().rev() {
                        let cn = net.blocks[c.index()].channels as usize;
                        sel[c.index() * len + i] = (r % cn) as u32;
                        r /= cn;
                    }
                }
                BlockKind::ElementwiseProduct => {
                    for c in &b.children {
                        sel[c.index() * len + i] = k as u32;
                    }
                }
                BlockKind::Sum => {
                    let j_all = b.inputs as usize;
                    let w =
                        &net.params[b.param_offset + k * j_all..b.param_offset + (k + 1) * j_all];
                    if let [p] = b.children[..]
                        && pass.layout.fused[p.index()]
                    {
                        // A sum over a product that was never stored (see
                        // `LiveLayout::stored`): its channels, scale and
                        // selection are made from its two children exactly
                        // as the product block would have made them.
                        let pb = &net.blocks[p.index()];
                        let (ca, cb) = (pb.children[0].index(), pb.children[1].index());
                        let nbc = net.blocks[cb].channels as usize;
                        let at = |c: usize| pass.scale[pass.layout.soff[c] * len + i];
                        let sp = (0.0 + at(ca)) + at(cb);
                        let ms = f64::NEG_INFINITY.max(sp);
                        let f = if ms == f64::NEG_INFINITY {
                            0.0
                        } else {
                            pow2(sp - ms)
                        };
                        let (va, vb) = (pass.layout.voff[ca] * len, pass.layout.voff[cb] * len);
                        col.clear();
                        col.extend((0..nbc).map(|x| pass.val[vb + x * len + i]));
                        cand.resize(j_all, 0.0);
                        for ((cr, wr), xa) in cand
                            .chunks_exact_mut(nbc)
                            .zip(w.chunks_exact(nbc))
                            .zip((0..j_all / nbc).map(|x| pass.val[va + x * len + i]))
                        {
                            for ((c, &wj), &xb) in cr.iter_mut().zip(wr).zip(col.iter()) {
                                *c = f * wj * (xa * xb);
                            }
                        }
                        if let Some(j) = first_max(&cand) {
                            sel[ca * len + i] = (j / nbc) as u32;
                            sel[cb * len + i] = (j % nbc) as u32;
                            on_param(b.param_offset + k * j_all + j);
                        } else {
                            // As the stored product's sum does (below).
                            sel[i] = 0;
                            on_param(b.param_offset + k * j_all + j_all);
                        }
                        continue;
                    }
                    // Children that are products computed on the fly: their
                    // scale and channels as the stored block would hold them.
                    let at = |c: usize| pass.scale[pass.layout.soff[c] * len + i];
                    let pair = |c: usize| {
                        pass.layout.fused[c].then(|| {
                            let pb = &net.blocks[c];
                            (pb.children[0].index(), pb.children[1].index())
                        })
                    };
                    let scale_of = |c: usize| match pair(c) {
                        Some((ca, cb)) => (0.0 + at(ca)) + at(cb),
                        None => at(c),
                    };
                    let ms = b
                        .children
                        .iter()
                        .map(|c| scale_of(c.index()))
                        .fold(f64::NEG_INFINITY, f64::max);
                    // Every candidate `f w v`, then the first of the largest:
                    // the one a running strict maximum from -inf picks.
                    cand.resize(j_all, 0.0);
                    let mut jo = 0;
                    for c in &b.children {
                        let ci = c.index();
                        let cn = net.blocks[ci].channels as usize;
                        let f = if ms == f64::NEG_INFINITY {
                            0.0
                        } else {
                            pow2(scale_of(ci) - ms)
                        };
                        let (cands, ws) = (&mut cand[jo..jo + cn], &w[jo..jo + cn]);
                        if let Some((ca, cb)) = pair(ci) {
                            let nbc = net.blocks[cb].channels as usize;
                            let (va, vb) = (pass.layout.voff[ca] * len, pass.layout.voff[cb] * len);
                            col.clear();
                            col.extend((0..nbc).map(|x| pass.val[vb + x * len + i]));
                            for ((cr, wr), xa) in cands
                                .chunks_exact_mut(nbc)
                                .zip(ws.chunks_exact(nbc))
                                .zip((0..cn / nbc).map(|x| pass.val[va + x * len + i]))
                            {
                                for ((c, &wj), &xb) in cr.iter_mut().zip(wr).zip(col.iter()) {
                                    *c = f * wj * (xa * xb);
                                }
                            }
                        } else {
                            let vo = pass.layout.voff[ci] * len;
                            for (j, (c, &wj)) in cands.iter_mut().zip(ws).enumerate() {
                                *c = f * wj * pass.val[vo + j * len + i];
                            }
                        }
                        jo += cn;
                    }
                    // (block, channel) of the winner; (0, 0) if none is above
                    // -inf.
                    let mut best = (0usize, 0usize);
                    if let Some(jj) = first_max(&cand) {
                        let mut jo = 0;
                        for c in &b.children {
                            let cn = net.blocks[c.index()].channels as usize;
                            if jj < jo + cn {
                                best = (c.index(), jj - jo);
                                break;
                            }
                            jo += cn;
                        }
                    }
                    match pair(best.0) {
                        // As the product's own traceback would split it.
                        Some((ca, cb)) => {
                            let nbc = net.blocks[cb].channels as usize;
                            sel[ca * len + i] = (best.1 / nbc) as u32;
                            sel[cb * len + i] = (best.1 % nbc) as u32;
                        }
                        None => sel[best.0 * len + i] = best.1 as u32,
                    }
                    // Parameter index of the chosen edge.
                    let mut jo = 0;
                    for c in &b.children {
                        if c.index() == best.0 {
                            break;
                        }
                        jo += net.blocks[c.index()].channels as usize;
                    }
                    on_param(b.param_offset + k * j_all + jo + best.1);
                }
            }
        }
    }
}

/// The index of the first largest element of `s` (NaNs never win), or
/// `None` if none is above -inf: the element a running strict maximum
/// started at -inf ends on. The maximum is taken in four lanes, so the
/// loop vectorises; it is the same value in any order, as no element is
/// NaN in it.
fn first_max(s: &[f64]) -> Option<usize> {
    let mut m = [f64::NEG_INFINITY; 4];
    let chunks = s.chunks_exact(4);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..4 {
            m[l] = if c[l] > m[l] { c[l] } else { m[l] };
        }
    }
    let mut mx = f64::NEG_INFINITY;
    for &x in m.iter().chain(rest) {
        if x > mx {
            mx = x;
        }
    }
    if mx > f64::NEG_INFINITY {
        s.iter().position(|&x| x == mx)
    } else {
        None
    }
}

fn argmax(row: &[f64]) -> usize {
    let mut best = 0;
    for (i, &x) in row.iter().enumerate() {
        if x > row[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::Dense;
    use crate::{NetworkBuilder, VarId};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A star-template-like network: `n` soft variables over 10 classes,
    /// binary splits with `mixtures` sums per region (so sums of that many
    /// channels over fused products, and sums of several children), random
    /// weights and evidence for `len` samples (some classes clamped).
    fn wide_network(n: usize, mixtures: usize, len: usize, seed: u64) -> (Network, Evidence) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut b = NetworkBuilder::new();
        let mut leaves = Vec::new();
        for _ in 0..n {
            let v = b.soft_variable(10);
            leaves.push(b.soft_evidence(v).unwrap());
        }
        let g = Dense {
            decompositions: 2,
            subsets: 2,
            mixtures,
            input_mixtures: 0,
        };
        let root = g.generate(&mut b, &leaves, 1, &mut rng).unwrap();
        b.output(root, 0).unwrap();
        let mut net = b.build().unwrap();
        net.randomize(&mut rng);
        let mut ev = Evidence::new(&net, len);
        for i in 0..len {
            for v in 0..n {
                let lv: Vec<f64> = (0..10).map(|_| -8.0 * rng.random::<f64>()).collect();
                ev.set_soft(i, VarId(v as u32), &lv).unwrap();
                if rng.random::<f64>() < 0.15 {
                    ev.set(i, VarId(v as u32), rng.random_range(0..10)).unwrap();
                }
            }
        }
        (net, ev)
    }

    /// The kernels for sums of more than five channels (the template SPNs'
    /// mixtures: dense blocks of four rows, the register-blocked fused
    /// downward pass, back-tracking through fused products) give the bits
    /// of the stored layout, where every product is a block of its own, for
    /// channel counts with and without a partial block and lengths with
    /// and without partial strips.
    #[test]
    fn fused_wide_sums_match_the_stored_layout_to_the_bit() {
        for (mixtures, len, seed) in [(12, 67, 1), (7, 13, 2), (6, 64, 3), (13, 5, 4), (12, 1, 5)] {
            let (net, ev) = wide_network(5, mixtures, len, seed);
            let fused = LiveLayout::stored(&net, true);
            let stored = LiveLayout::stored(&net, false);
            assert!(fused.fused_count() > 0 && stored.fused_count() == 0);
            assert!(fused.fused_in_wide_sums(&net) > 0);
            let seed_fn = |_: usize, _: usize| 1.0;
            let (pf, ps) = (
                forward(&net, &ev, &fused, 0, len, Mode::Sum),
                forward(&net, &ev, &stored, 0, len, Mode::Sum),
            );
            let out = net.outputs[0];
            for i in 0..len {
                let (a, b) = (
                    pf.log_value(out.block.index(), 0, i),
                    ps.log_value(out.block.index(), 0, i),
                );
                assert_eq!(a.to_bits(), b.to_bits(), "log value {i}: {a} vs {b}");
            }
            let (bf, bs) = (
                backward(&net, &ev, &pf, &seed_fn, None, true),
                backward(&net, &ev, &ps, &seed_fn, None, true),
            );
            for (v, (x, y)) in bf.leaf.iter().zip(&bs.leaf).enumerate() {
                for (k, (a, b)) in x.iter().zip(y).enumerate() {
                    assert_eq!(
                        a.to_bits(),
                        b.to_bits(),
                        "{mixtures}: var {v} [{k}]: {a} vs {b}"
                    );
                }
            }
            let (mf, ms) = (
                forward(&net, &ev, &fused, 0, len, Mode::Max),
                forward(&net, &ev, &stored, 0, len, Mode::Max),
            );
            let nv = net.vars.len();
            let mut picks = [Vec::new(), Vec::new()];
            let mut assign = [vec![MISSING; nv * len], vec![MISSING; nv * len]];
            for (q, pass) in [&mf, &ms].into_iter().enumerate() {
                for i in 0..len {
                    for v in 0..nv {
                        assign[q][v * len + i] = ev.values_of(v as u32, i, i + 1)[0];
                    }
                    let (a, b) = (
                        pass.log_value(out.block.index(), 0, i),
                        ms.log_value(out.block.index(), 0, i),
                    );
                    assert_eq!(a.to_bits(), b.to_bits(), "MPE value {i}");
                }
                traceback(&net, &ev, pass, 0, &mut assign[q], &mut |p| {
                    picks[q].push(p)
                });
            }
            assert_eq!(assign[0], assign[1], "{mixtures}: MPE assignments");
            assert_eq!(picks[0], picks[1], "{mixtures}: MPE edges");
        }
    }

    /// Every pass over one chunk, as bits: output values, leaf derivatives,
    /// MPE values and assignment.
    fn chunk_bits(net: &Network, ev: &Evidence, start: usize, len: usize) -> Vec<u64> {
        let layout = LiveLayout::stored(net, true);
        let out = net.outputs[0];
        let mut bits = Vec::new();
        let pass = forward(net, ev, &layout, start, len, Mode::Sum);
        bits.extend((0..len).map(|i| pass.log_value(out.block.index(), 0, i).to_bits()));
        let bw = backward(net, ev, &pass, &|_, _| 1.0, None, true);
        bits.extend(bw.leaf.iter().flatten().map(|x| x.to_bits()));
        drop(pass);
        let pass = forward(net, ev, &layout, start, len, Mode::Max);
        bits.extend((0..len).map(|i| pass.log_value(out.block.index(), 0, i).to_bits()));
        let mut assign = ev.values_block(start, len);
        traceback(net, ev, &pass, 0, &mut assign, &mut |_| {});
        bits.extend(assign.iter().map(|&a| a as u64));
        let live = LiveLayout::new(net);
        let mut v = vec![0.0; len];
        forward_outputs(net, ev, &live, start, len, Mode::Sum, &mut v);
        bits.extend(v.iter().map(|x| x.to_bits()));
        bits
    }

    /// Buffers reused from the thread's pool (stale contents of a larger
    /// chunk, of another network) change no bit: a small chunk after large
    /// ones gives what it gives on a fresh thread with an empty pool.
    #[test]
    fn reused_buffers_do_not_leak_into_later_passes() {
        let (big, ev_big) = wide_network(5, 12, 200, 7);
        let (small, ev_small) = wide_network(4, 7, 21, 8);
        let fresh = std::thread::scope(|s| {
            s.spawn(|| chunk_bits(&small, &ev_small, 3, 13))
                .join()
                .unwrap()
        });
        let warm = std::thread::scope(|s| {
            s.spawn(|| {
                chunk_bits(&big, &ev_big, 0, 200);
                chunk_bits(&small, &ev_small, 0, 21);
                chunk_bits(&big, &ev_big, 17, 150);
                chunk_bits(&small, &ev_small, 3, 13)
            })
            .join()
            .unwrap()
        });
        assert_eq!(fresh, warm);
    }

    /// Leaves made ahead by [`crate::SoftLeaf`] give the upward pass's
    /// own bits, and a later plain `set_soft` or `set` drops them.
    #[test]
    fn soft_leaves_made_ahead_give_the_same_bits() {
        let (net, ev) = wide_network(5, 6, 40, 9);
        let mut ahead = Evidence::new(&net, 40);
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        for i in 0..40 {
            for v in 0..5u32 {
                let mut lv: Vec<f64> = (0..10).map(|k| ev.soft_of(v, k, i, i + 1)[0]).collect();
                if rng.random::<f64>() < 0.1 {
                    lv[rng.random_range(0..10)] = f64::NEG_INFINITY;
                }
                if i == 7 {
                    lv = vec![f64::NEG_INFINITY; 10];
                }
                let hard = ev.values_of(v, i, i + 1)[0];
                let leaf = crate::SoftLeaf::new(&lv, hard).unwrap();
                ahead.set_soft_leaf(i, VarId(v), &leaf).unwrap();
            }
        }
        // The same evidence without the leaves (a copy drops them).
        let mut plain = Evidence::new(&net, 40);
        for i in 0..40 {
            plain.copy_sample(i, &ahead, i).unwrap();
        }
        assert!(ahead.soft_leaf_of(0, 0, 40).is_some() && plain.soft_leaf_of(0, 0, 40).is_none());
        assert_eq!(
            chunk_bits(&net, &ahead, 0, 40),
            chunk_bits(&net, &plain, 0, 40)
        );
        // Overwritten evidence is read, not the stale leaf.
        let lv: Vec<f64> = (0..10).map(|k| -(k as f64)).collect();
        ahead.set_soft(3, VarId(2), &lv).unwrap();
        plain.set_soft(3, VarId(2), &lv).unwrap();
        ahead.set(5, VarId(1), 4).unwrap();
        plain.set(5, VarId(1), 4).unwrap();
        assert!(ahead.soft_leaf_of(2, 0, 40).is_none());
        assert_eq!(
            chunk_bits(&net, &ahead, 0, 40),
            chunk_bits(&net, &plain, 0, 40)
        );
        assert!(crate::SoftLeaf::new(&[0.0, f64::NAN], MISSING).is_err());
        assert!(crate::SoftLeaf::new(&[0.0, 1.0], 2).is_err());
    }

    /// [`first_max`] picks what a running strict maximum from -inf picks,
    /// NaNs, infinities, ties and zeros of either sign included.
    #[test]
    fn first_max_is_the_running_strict_maximum() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let pool = [
            f64::NAN,
            f64::NEG_INFINITY,
            f64::INFINITY,
            0.0,
            -0.0,
            1.0,
            2.0,
            0.5,
        ];
        for n in 0..40 {
            for _ in 0..200 {
                let s: Vec<f64> = (0..n)
                    .map(|_| pool[rng.random_range(0..pool.len())])
                    .collect();
                let mut best = (f64::NEG_INFINITY, None);
                for (j, &x) in s.iter().enumerate() {
                    if x > best.0 {
                        best = (x, Some(j));
                    }
                }
                assert_eq!(first_max(&s), best.1, "{s:?}");
            }
        }
    }

    /// The branch-free [`pow2`] against its definition, over every integer
    /// exponent around the normal range and the non-finite inputs.
    #[test]
    fn pow2_is_exact() {
        for k in -1100..=1100 {
            let want = if k < -1022 {
                0.0
            } else if k > 1023 {
                f64::INFINITY
            } else {
                2f64.powi(k)
            };
            assert_eq!(pow2(k as f64).to_bits(), want.to_bits(), "2^{k}");
        }
        assert_eq!(pow2(f64::NEG_INFINITY).to_bits(), 0.0f64.to_bits());
        assert_eq!(pow2(f64::NAN).to_bits(), 0.0f64.to_bits());
        assert_eq!(pow2(f64::INFINITY), f64::INFINITY);
        assert_eq!(pow2(-0.0), 1.0);
    }
}
