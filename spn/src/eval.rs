//! Batched kernels: the upward pass (sum or max mode), the downward pass of
//! derivatives, and MPE back-tracking, over one chunk of a batch.
//!
//! # Representation
//!
//! Every block output of every sample is held *scaled*: a log-scale `s` per
//! (block, sample) and linear channel values `v` with `max_k v_k = 1` after
//! every sum, so the true value is `exp(s) * v`. This is exact log-space
//! arithmetic at the cost of one `ln` per (sum block, sample) instead of one
//! `exp` per weight, and it turns sums into plain multiply-adds over the
//! batch (a dense `[K x J] * [J x B]` product). Products add scales and
//! multiply values, with no transcendental at all.
//!
//! Derivatives use the same trick: the adjoint `D = dF/dV` of a block is held
//! as `exp(t) * u`, with `F = sum_o g_o log R_o` for per-sample seeds `g`.

use crate::evidence::{Evidence, MISSING};
use crate::network::{BlockKind, Network};

/// Upward pass semantics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Mode {
    /// Sums are sums: probabilities.
    Sum,
    /// Sums are weighted maxima: max-product (MPE) values.
    Max,
}

/// The activations of one chunk of samples.
pub(crate) struct Pass {
    pub start: usize,
    pub len: usize,
    /// `[block * len + i]`
    pub scale: Vec<f64>,
    /// `[(channel_offset[block] + k) * len + i]`
    pub val: Vec<f64>,
}

impl Pass {
    /// Log value of channel `k` of block `b` for sample `i` of the chunk.
    pub fn log_value(&self, net: &Network, b: usize, k: usize, i: usize) -> f64 {
        let v = self.val[(net.channel_offset[b] + k) * self.len + i];
        self.scale[b * self.len + i] + v.ln()
    }
}

#[inline]
fn axpy(out: &mut [f64], a: f64, x: &[f64]) {
    for (o, &xv) in out.iter_mut().zip(x) {
        *o += a * xv;
    }
}

#[inline]
fn axpy_max(out: &mut [f64], a: f64, x: &[f64]) {
    for (o, &xv) in out.iter_mut().zip(x) {
        let c = a * xv;
        if c > *o {
            *o = c;
        }
    }
}

/// Scales rows so that each sample's maximum is 1; returns the log of the
/// maxima added to `scale` (or sets it to -inf where everything is 0).
fn normalise(rows: &mut [f64], channels: usize, len: usize, scale: &mut [f64], tmp: &mut Vec<f64>) {
    tmp.clear();
    tmp.resize(len, 0.0);
    for k in 0..channels {
        for (m, &v) in tmp.iter_mut().zip(&rows[k * len..(k + 1) * len]) {
            if v > *m {
                *m = v;
            }
        }
    }
    for i in 0..len {
        let m = tmp[i];
        if m > 0.0 && m.is_finite() {
            scale[i] += m.ln();
            tmp[i] = 1.0 / m;
        } else {
            scale[i] = f64::NEG_INFINITY;
            tmp[i] = 0.0;
        }
    }
    for k in 0..channels {
        for (v, &f) in rows[k * len..(k + 1) * len].iter_mut().zip(tmp.iter()) {
            *v *= f;
        }
    }
}

/// The upward pass over samples `[start, start + len)`.
/// Reusable per-chunk work buffers of the upward pass.
struct Scratch {
    tmp: Vec<f64>,
    tmp2: Vec<f64>,
    fac: Vec<f64>,
}

impl Scratch {
    fn new(len: usize) -> Self {
        Scratch {
            tmp: Vec::with_capacity(len),
            tmp2: vec![0.0; len],
            fac: Vec::with_capacity(len),
        }
    }
}

/// The upward pass over samples `[start, start + len)`, keeping every
/// block's activations (for a downward pass or a traceback).
pub(crate) fn forward(net: &Network, ev: &Evidence, start: usize, len: usize, mode: Mode) -> Pass {
    let nb = net.blocks.len();
    let mut scale = vec![0.0f64; nb * len];
    let mut val = vec![0.0f64; net.total_channels * len];
    let soff: Vec<usize> = (0..nb).collect();
    let mut sc = Scratch::new(len);
    for (bi, b) in net.blocks.iter().enumerate() {
        let ch = b.channels as usize;
        // Children precede the block, so they all lie below its offset.
        let (lower, upper) = val.split_at_mut(net.channel_offset[bi] * len);
        let (scale_lo, scale_hi) = scale.split_at_mut(bi * len);
        let (out, s_out) = (&mut upper[..ch * len], &mut scale_hi[..len]);
        block_forward(
            net,
            ev,
            start,
            len,
            mode,
            bi,
            (lower, scale_lo),
            (&net.channel_offset, &soff),
            (out, s_out),
            &mut sc,
        );
    }
    Pass {
        start,
        len,
        scale,
        val,
    }
}

/// Where an upward pass that keeps only live activations puts each block:
/// a block's buffer is reused once its last parent has been computed.
pub(crate) struct LiveLayout {
    /// Offset of each block's channels, in channels.
    voff: Vec<usize>,
    /// Index of each block's scale row.
    soff: Vec<usize>,
    channels: usize,
    rows: usize,
}

impl LiveLayout {
    /// Plans the buffers of `net`; outputs are never released.
    pub(crate) fn new(net: &Network) -> Self {
        let nb = net.blocks.len();
        let mut last: Vec<usize> = (0..nb).collect();
        for (bi, b) in net.blocks.iter().enumerate() {
            for c in &b.children {
                last[c.index()] = last[c.index()].max(bi);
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
            channels,
            rows,
        }
    }
}

/// The upward pass over samples `[start, start + len)` keeping only live
/// activations; writes the log value of every output to `out[o * len + i]`.
/// Computes exactly what [`forward`] computes.
pub(crate) fn forward_outputs(
    net: &Network,
    ev: &Evidence,
    layout: &LiveLayout,
    start: usize,
    len: usize,
    mode: Mode,
    out: &mut [f64],
) {
    let mut scale = vec![0.0f64; layout.rows * len];
    let mut val = vec![0.0f64; layout.channels * len];
    let max_ch = net
        .blocks
        .iter()
        .map(|b| b.channels as usize)
        .max()
        .unwrap_or(0);
    let mut obuf = vec![0.0f64; max_ch * len];
    let mut sbuf = vec![0.0f64; len];
    let mut sc = Scratch::new(len);
    for (bi, b) in net.blocks.iter().enumerate() {
        let ch = b.channels as usize;
        let o = &mut obuf[..ch * len];
        block_forward(
            net,
            ev,
            start,
            len,
            mode,
            bi,
            (&val, &scale),
            (&layout.voff, &layout.soff),
            (o, &mut sbuf),
            &mut sc,
        );
        let (vo, so) = (layout.voff[bi] * len, layout.soff[bi] * len);
        val[vo..vo + ch * len].copy_from_slice(o);
        scale[so..so + len].copy_from_slice(&sbuf);
    }
    for (k, o) in net.outputs.iter().enumerate() {
        let b = o.block.index();
        let v = &val[(layout.voff[b] + o.channel as usize) * len..][..len];
        let s = &scale[layout.soff[b] * len..][..len];
        for i in 0..len {
            out[k * len + i] = s[i] + v[i].ln();
        }
    }
}

/// One block of the upward pass: reads the children from `val`/`scale` at
/// the offsets `voff`/`soff` and writes the block to `out`/`s_out`.
#[allow(clippy::too_many_arguments)]
fn block_forward(
    net: &Network,
    ev: &Evidence,
    start: usize,
    len: usize,
    mode: Mode,
    bi: usize,
    (val, scale): (&[f64], &[f64]),
    (voff, soff): (&[usize], &[usize]),
    (out, s_out): (&mut [f64], &mut [f64]),
    sc: &mut Scratch,
) {
    let b = &net.blocks[bi];
    let ch = b.channels as usize;
    let Scratch { tmp, tmp2, fac } = sc;
    // Leaves and `normalise` add to a zero scale; the buffers may be reused.
    s_out.fill(0.0);
    match b.kind {
        BlockKind::Indicator(v) => {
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
            let xs = ev.values_of(v.0, start, start + len);
            s_out.iter_mut().for_each(|s| *s = f64::NEG_INFINITY);
            for k in 0..ch {
                let l = ev.soft_of(v.0, k, start, start + len);
                for i in 0..len {
                    if (xs[i] == MISSING || xs[i] as usize == k) && l[i] > s_out[i] {
                        s_out[i] = l[i];
                    }
                }
            }
            for k in 0..ch {
                let l = ev.soft_of(v.0, k, start, start + len);
                for i in 0..len {
                    let allowed = xs[i] == MISSING || xs[i] as usize == k;
                    out[k * len + i] = if allowed && s_out[i] > f64::NEG_INFINITY {
                        (l[i] - s_out[i]).exp()
                    } else {
                        0.0
                    };
                }
            }
        }
        BlockKind::Categorical(v) => {
            let xs = ev.values_of(v.0, start, start + len);
            let a = b.inputs as usize;
            let theta = &net.params[b.param_offset..b.param_offset + ch * a];
            for m in 0..ch {
                let row = &theta[m * a..(m + 1) * a];
                let missing = match mode {
                    Mode::Sum => row.iter().sum::<f64>(),
                    Mode::Max => row.iter().cloned().fold(0.0, f64::max),
                };
                for (i, &x) in xs.iter().enumerate() {
                    out[m * len + i] = if x == MISSING {
                        missing
                    } else {
                        row[x as usize]
                    };
                }
            }
            normalise(out, ch, len, s_out, tmp);
        }
        BlockKind::Product => {
            s_out.iter_mut().for_each(|s| *s = 0.0);
            for c in &b.children {
                let sc = &scale[soff[c.index()] * len..(soff[c.index()] + 1) * len];
                for (s, &x) in s_out.iter_mut().zip(sc) {
                    *s += x;
                }
            }
            // Outer product, one child at a time: `cur` channels so far.
            let first = b.children[0].index();
            let c0 = net.blocks[first].channels as usize;
            let o0 = voff[first] * len;
            out[..c0 * len].copy_from_slice(&val[o0..o0 + c0 * len]);
            let mut cur = c0;
            for c in &b.children[1..] {
                let cn = net.blocks[c.index()].channels as usize;
                let oc = voff[c.index()] * len;
                let child = &val[oc..oc + cn * len];
                // Expand in place from the back so nothing is overwritten early.
                for p in (0..cur).rev() {
                    for q in (0..cn).rev() {
                        let dst = (p * cn + q) * len;
                        for i in 0..len {
                            tmp2[i] = out[p * len + i] * child[q * len + i];
                        }
                        out[dst..dst + len].copy_from_slice(tmp2);
                    }
                }
                cur *= cn;
            }
        }
        BlockKind::ElementwiseProduct => {
            s_out.iter_mut().for_each(|s| *s = 0.0);
            out.iter_mut().for_each(|x| *x = 1.0);
            for c in &b.children {
                let sc = &scale[soff[c.index()] * len..(soff[c.index()] + 1) * len];
                for (s, &x) in s_out.iter_mut().zip(sc) {
                    *s += x;
                }
                let oc = voff[c.index()] * len;
                for (o, &x) in out.iter_mut().zip(&val[oc..oc + ch * len]) {
                    *o *= x;
                }
            }
            normalise(out, ch, len, s_out, tmp);
        }
        BlockKind::Sum => {
            let j_all = b.inputs as usize;
            let w = &net.params[b.param_offset..b.param_offset + ch * j_all];
            out.iter_mut().for_each(|x| *x = 0.0);
            let single = b.children.len() == 1;
            let child0 = &net.blocks[b.children[0].index()];
            if single && let BlockKind::Indicator(v) = child0.kind {
                // A sum straight over indicators is a table look-up.
                let xs = ev.values_of(v.0, start, start + len);
                for k in 0..ch {
                    let row = &w[k * j_all..(k + 1) * j_all];
                    let missing = match mode {
                        Mode::Sum => row.iter().sum::<f64>(),
                        Mode::Max => row.iter().cloned().fold(0.0, f64::max),
                    };
                    for (i, &x) in xs.iter().enumerate() {
                        out[k * len + i] = if x == MISSING {
                            missing
                        } else {
                            row[x as usize]
                        };
                    }
                }
                s_out.iter_mut().for_each(|s| *s = 0.0);
                normalise(out, ch, len, s_out, tmp);
                return;
            }
            // Common scale: the largest child scale per sample.
            s_out.iter_mut().for_each(|s| *s = f64::NEG_INFINITY);
            for c in &b.children {
                let sc = &scale[soff[c.index()] * len..(soff[c.index()] + 1) * len];
                for (s, &x) in s_out.iter_mut().zip(sc) {
                    if x > *s {
                        *s = x;
                    }
                }
            }
            let mut jo = 0usize;
            for c in &b.children {
                let cb = &net.blocks[c.index()];
                let cn = cb.channels as usize;
                let oc = voff[c.index()] * len;
                let child = &val[oc..oc + cn * len];
                if single {
                    for k in 0..ch {
                        let row = &w[k * j_all..(k + 1) * j_all];
                        let o = &mut out[k * len..(k + 1) * len];
                        match mode {
                            Mode::Sum => {
                                for j in 0..cn {
                                    axpy(o, row[j], &child[j * len..(j + 1) * len]);
                                }
                            }
                            Mode::Max => {
                                for j in 0..cn {
                                    axpy_max(o, row[j], &child[j * len..(j + 1) * len]);
                                }
                            }
                        }
                    }
                } else {
                    let sc = &scale[soff[c.index()] * len..(soff[c.index()] + 1) * len];
                    fac.clear();
                    fac.extend(sc.iter().zip(s_out.iter()).map(|(&x, &m)| {
                        if m == f64::NEG_INFINITY {
                            0.0
                        } else {
                            (x - m).exp()
                        }
                    }));
                    for k in 0..ch {
                        let row = &w[k * j_all + jo..k * j_all + jo + cn];
                        tmp2.iter_mut().for_each(|x| *x = 0.0);
                        match mode {
                            Mode::Sum => {
                                for (j, &wj) in row.iter().enumerate() {
                                    axpy(tmp2, wj, &child[j * len..(j + 1) * len]);
                                }
                                let o = &mut out[k * len..(k + 1) * len];
                                for i in 0..len {
                                    o[i] += fac[i] * tmp2[i];
                                }
                            }
                            Mode::Max => {
                                for (j, &wj) in row.iter().enumerate() {
                                    axpy_max(tmp2, wj, &child[j * len..(j + 1) * len]);
                                }
                                let o = &mut out[k * len..(k + 1) * len];
                                for i in 0..len {
                                    let c = fac[i] * tmp2[i];
                                    if c > o[i] {
                                        o[i] = c;
                                    }
                                }
                            }
                        }
                    }
                }
                jo += cn;
            }
            normalise(out, ch, len, s_out, tmp);
        }
    }
}

/// The downward pass of one chunk: adjoints of every block, optionally the
/// gradient of every parameter, and per-variable leaf derivatives.
pub(crate) struct Backward {
    /// `dF/dparam` accumulated over the chunk (empty unless requested).
    pub grad: Vec<f64>,
    /// Per variable `[value * len + i]` log of `dF/d lambda_{v,value}`
    /// (empty unless requested).
    pub leaf: Vec<Vec<f64>>,
}

/// Adds a scaled contribution `exp(t_new) * u_new` into `exp(t) * u`.
#[allow(clippy::too_many_arguments)]
fn accumulate(
    t: &mut [f64],
    u: &mut [f64],
    t_new: &[f64],
    u_new: &[f64],
    channels: usize,
    len: usize,
    fa: &mut Vec<f64>,
    fb: &mut Vec<f64>,
) {
    fa.clear();
    fb.clear();
    fa.resize(len, 1.0);
    fb.resize(len, 0.0);
    for i in 0..len {
        let (a, b) = (t[i], t_new[i]);
        if b == f64::NEG_INFINITY || b.is_nan() {
            fa[i] = 1.0;
            fb[i] = 0.0;
        } else if a == f64::NEG_INFINITY {
            fa[i] = 0.0;
            fb[i] = 1.0;
            t[i] = b;
        } else if b > a {
            fa[i] = (a - b).exp();
            fb[i] = 1.0;
            t[i] = b;
        } else {
            fa[i] = 1.0;
            fb[i] = (b - a).exp();
        }
    }
    for k in 0..channels {
        let uk = &mut u[k * len..(k + 1) * len];
        let nk = &u_new[k * len..(k + 1) * len];
        for i in 0..len {
            uk[i] = uk[i] * fa[i] + nk[i] * fb[i];
        }
    }
}

/// Runs the downward pass for seeds `seed(o, i)` = dF/d log R_o of sample `i`
/// of the chunk (0 where the output does not enter `F`).
pub(crate) fn backward(
    net: &Network,
    ev: &Evidence,
    pass: &Pass,
    seed: &dyn Fn(usize, usize) -> f64,
    want_grad: bool,
    want_leaf: bool,
) -> Backward {
    let len = pass.len;
    let start = pass.start;
    let nb = net.blocks.len();
    let mut t = vec![f64::NEG_INFINITY; nb * len];
    let mut u = vec![0.0f64; net.total_channels * len];
    let mut grad = if want_grad {
        vec![0.0; net.params.len()]
    } else {
        Vec::new()
    };
    let mut fa = Vec::new();
    let mut fb = Vec::new();
    let mut tn = vec![0.0f64; len];
    let mut un: Vec<f64> = Vec::new();

    // Seeds: D_root[ch] = g / V = exp(-(s + ln v)) * g.
    for (o, out) in net.outputs.iter().enumerate() {
        let bi = out.block.index();
        let ch = net.blocks[bi].channels as usize;
        un.clear();
        un.resize(ch * len, 0.0);
        for i in 0..len {
            let g = seed(o, i);
            let lv = pass.log_value(net, bi, out.channel as usize, i);
            if g == 0.0 || !lv.is_finite() {
                tn[i] = f64::NEG_INFINITY;
            } else {
                tn[i] = -lv;
                un[out.channel as usize * len + i] = g;
            }
        }
        let off = net.channel_offset[bi] * len;
        accumulate(
            &mut t[bi * len..(bi + 1) * len],
            &mut u[off..off + ch * len],
            &tn,
            &un,
            ch,
            len,
            &mut fa,
            &mut fb,
        );
    }

    let mut leaf_t: Vec<Vec<f64>> = Vec::new();
    let mut leaf_u: Vec<Vec<f64>> = Vec::new();
    if want_leaf {
        for v in &net.vars {
            leaf_t.push(vec![f64::NEG_INFINITY; len]);
            leaf_u.push(vec![0.0; v.arity as usize * len]);
        }
    }

    let mut partial = vec![0.0f64; len];
    // Per-block copies, allocated once per chunk rather than once per block.
    let mut tb = vec![0.0f64; len];
    let mut m = vec![0.0f64; len];
    for bi in (0..nb).rev() {
        let b = &net.blocks[bi];
        let ch = b.channels as usize;
        tb.copy_from_slice(&t[bi * len..(bi + 1) * len]);
        if tb.iter().all(|&x| x == f64::NEG_INFINITY) {
            continue;
        }
        let off = net.channel_offset[bi] * len;
        let (u_lo, u_hi) = u.split_at_mut(off);
        let ub = &u_hi[..ch * len];
        let (t_lo, _) = t.split_at_mut(bi * len);
        match b.kind {
            BlockKind::Indicator(v) => {
                if want_leaf {
                    let vi = v.0 as usize;
                    accumulate(
                        &mut leaf_t[vi],
                        &mut leaf_u[vi],
                        &tb,
                        ub,
                        ch,
                        len,
                        &mut fa,
                        &mut fb,
                    );
                }
            }
            BlockKind::SoftEvidence(v) => {
                if want_leaf {
                    // dF/d lambda_k = D_k * exp(l_k); scaled by the max over all k.
                    m.fill(f64::NEG_INFINITY);
                    for k in 0..ch {
                        for (mi, &l) in m.iter_mut().zip(ev.soft_of(v.0, k, start, start + len)) {
                            if l > *mi {
                                *mi = l;
                            }
                        }
                    }
                    un.clear();
                    un.resize(ch * len, 0.0);
                    for k in 0..ch {
                        let l = ev.soft_of(v.0, k, start, start + len);
                        for i in 0..len {
                            if m[i] > f64::NEG_INFINITY {
                                un[k * len + i] = ub[k * len + i] * (l[i] - m[i]).exp();
                            }
                        }
                    }
                    for i in 0..len {
                        tn[i] = if m[i] > f64::NEG_INFINITY {
                            tb[i] + m[i]
                        } else {
                            f64::NEG_INFINITY
                        };
                    }
                    let vi = v.0 as usize;
                    accumulate(
                        &mut leaf_t[vi],
                        &mut leaf_u[vi],
                        &tn,
                        &un,
                        ch,
                        len,
                        &mut fa,
                        &mut fb,
                    );
                }
            }
            BlockKind::Categorical(v) => {
                let a = b.inputs as usize;
                let xs = ev.values_of(v.0, start, start + len);
                let theta = &net.params[b.param_offset..b.param_offset + ch * a];
                // Forward normalised this block: V = exp(s) v with the stored
                // scale; the adjoint is of the true value, so no rescale here.
                if want_grad {
                    let g = &mut grad[b.param_offset..b.param_offset + ch * a];
                    for i in 0..len {
                        if tb[i] == f64::NEG_INFINITY {
                            continue;
                        }
                        let e = tb[i].exp();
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
                    let vi = v.0 as usize;
                    accumulate(
                        &mut leaf_t[vi],
                        &mut leaf_u[vi],
                        &tb,
                        &un,
                        a,
                        len,
                        &mut fa,
                        &mut fb,
                    );
                }
            }
            BlockKind::Sum => {
                let j_all = b.inputs as usize;
                let w = &net.params[b.param_offset..b.param_offset + ch * j_all];
                let mut jo = 0usize;
                for c in &b.children {
                    let ci = c.index();
                    let cn = net.blocks[ci].channels as usize;
                    un.clear();
                    un.resize(cn * len, 0.0);
                    for k in 0..ch {
                        let uk = &ub[k * len..(k + 1) * len];
                        for j in 0..cn {
                            axpy(&mut un[j * len..(j + 1) * len], w[k * j_all + jo + j], uk);
                        }
                    }
                    let oc = net.channel_offset[ci] * len;
                    if want_grad {
                        let sc = &pass.scale[ci * len..(ci + 1) * len];
                        let vc = &pass.val[oc..oc + cn * len];
                        for i in 0..len {
                            let e = tb[i] + sc[i];
                            partial[i] = if e == f64::NEG_INFINITY || e.is_nan() {
                                0.0
                            } else {
                                e.exp()
                            };
                        }
                        let g = &mut grad[b.param_offset..b.param_offset + ch * j_all];
                        for k in 0..ch {
                            let uk = &ub[k * len..(k + 1) * len];
                            for j in 0..cn {
                                let vj = &vc[j * len..(j + 1) * len];
                                let mut acc = 0.0;
                                for i in 0..len {
                                    acc += partial[i] * uk[i] * vj[i];
                                }
                                g[k * j_all + jo + j] += acc;
                            }
                        }
                    }
                    accumulate(
                        &mut t_lo[ci * len..(ci + 1) * len],
                        &mut u_lo[oc..oc + cn * len],
                        &tb,
                        &un,
                        cn,
                        len,
                        &mut fa,
                        &mut fb,
                    );
                    jo += cn;
                }
            }
            BlockKind::Product => {
                let nc = b.children.len();
                let dims: Vec<usize> = b
                    .children
                    .iter()
                    .map(|c| net.blocks[c.index()].channels as usize)
                    .collect();
                for (pos, c) in b.children.iter().enumerate() {
                    let ci = c.index();
                    let cn = dims[pos];
                    un.clear();
                    un.resize(cn * len, 0.0);
                    // t' = t_n + sum of the other children's scales.
                    tn.copy_from_slice(&tb);
                    for (q, o) in b.children.iter().enumerate() {
                        if q != pos {
                            let so = &pass.scale[o.index() * len..(o.index() + 1) * len];
                            for i in 0..len {
                                tn[i] += so[i];
                            }
                        }
                    }
                    let mut digits = vec![0usize; nc];
                    for idx in 0..ch {
                        // Decode idx into digits (first child most significant).
                        let mut r = idx;
                        for q in (0..nc).rev() {
                            digits[q] = r % dims[q];
                            r /= dims[q];
                        }
                        partial.copy_from_slice(&ub[idx * len..(idx + 1) * len]);
                        for (q, o) in b.children.iter().enumerate() {
                            if q != pos {
                                let oo = (net.channel_offset[o.index()] + digits[q]) * len;
                                let vo = &pass.val[oo..oo + len];
                                for i in 0..len {
                                    partial[i] *= vo[i];
                                }
                            }
                        }
                        let d = digits[pos];
                        for i in 0..len {
                            un[d * len + i] += partial[i];
                        }
                    }
                    let oc = net.channel_offset[ci] * len;
                    accumulate(
                        &mut t_lo[ci * len..(ci + 1) * len],
                        &mut u_lo[oc..oc + cn * len],
                        &tn,
                        &un,
                        cn,
                        len,
                        &mut fa,
                        &mut fb,
                    );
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
                            let so = &pass.scale[o.index() * len..(o.index() + 1) * len];
                            for i in 0..len {
                                tn[i] += so[i];
                            }
                            let oo = net.channel_offset[o.index()] * len;
                            for (x, &y) in un.iter_mut().zip(&pass.val[oo..oo + ch * len]) {
                                *x *= y;
                            }
                        }
                    }
                    let oc = net.channel_offset[ci] * len;
                    accumulate(
                        &mut t_lo[ci * len..(ci + 1) * len],
                        &mut u_lo[oc..oc + ch * len],
                        &tn,
                        &un,
                        ch,
                        len,
                        &mut fa,
                        &mut fb,
                    );
                }
            }
        }
    }

    let mut leaf = Vec::new();
    if want_leaf {
        for (vi, v) in net.vars.iter().enumerate() {
            let a = v.arity as usize;
            let mut out = vec![f64::NEG_INFINITY; a * len];
            for k in 0..a {
                for i in 0..len {
                    let x = leaf_u[vi][k * len + i];
                    if x > 0.0 && leaf_t[vi][i] > f64::NEG_INFINITY {
                        out[k * len + i] = leaf_t[vi][i] + x.ln();
                    } else if x < 0.0 {
                        out[k * len + i] = f64::NAN;
                    }
                }
            }
            leaf.push(out);
        }
    }
    Backward { grad, leaf }
}

/// MPE back-tracking for output `o` over a max-mode pass: fills `assign`
/// (`[var * len + i]`, pre-filled with the evidence) and returns, per sample,
/// the selected channel count (for hard EM) via `on_edge(param_index)`.
pub(crate) fn traceback(
    net: &Network,
    ev: &Evidence,
    pass: &Pass,
    o: usize,
    assign: &mut [u32],
    on_param: &mut dyn FnMut(usize),
) {
    let len = pass.len;
    let start = pass.start;
    let nb = net.blocks.len();
    const NONE: u32 = u32::MAX;
    let mut sel = vec![NONE; nb * len];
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
                    let ms = b
                        .children
                        .iter()
                        .map(|c| pass.scale[c.index() * len + i])
                        .fold(f64::NEG_INFINITY, f64::max);
                    let mut best = (f64::NEG_INFINITY, 0usize, 0usize);
                    let mut jo = 0;
                    for c in &b.children {
                        let ci = c.index();
                        let cn = net.blocks[ci].channels as usize;
                        let f = if ms == f64::NEG_INFINITY {
                            0.0
                        } else {
                            (pass.scale[ci * len + i] - ms).exp()
                        };
                        let vo = (net.channel_offset[ci]) * len;
                        for j in 0..cn {
                            let s = f * w[jo + j] * pass.val[vo + j * len + i];
                            if s > best.0 {
                                best = (s, ci, j);
                            }
                        }
                        jo += cn;
                    }
                    sel[best.1 * len + i] = best.2 as u32;
                    // Parameter index of the chosen edge.
                    let mut jo = 0;
                    for c in &b.children {
                        if c.index() == best.1 {
                            break;
                        }
                        jo += net.blocks[c.index()].channels as usize;
                    }
                    on_param(b.param_offset + k * j_all + jo + best.2);
                }
            }
        }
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
