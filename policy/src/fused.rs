//! The SAC update's forward and backward passes written out by hand for the CPU.
//!
//! burn's autodiff records every tensor operation of the update and replays it backwards: on
//! the paper-sized network that is a few hundred small operations per pass, each allocating
//! its output, and half of the update's time went to work around the matrix products
//! (allocation, zeroing, element-wise kernels, the bookkeeping of the graph). Here the same
//! network ([`crate::network::PolicyNet`]: the token MLPs, the token-type embedding, the
//! pre-norm encoder, mean pooling and the head) runs as matrix products through `gemm` (the
//! kernels burn's flex backend calls) with every element-wise step fused into one pass,
//! into buffers kept from one update to the next, and the backward pass is the chain rule
//! written out for that one network. The losses and their gradients are those of
//! [`crate::sac`], term by term.
//!
//! Only the gradients come from here: they are handed to the same burn optimisers (Adam,
//! the same clipping) as [`GradientsParams`], so the parameters, the optimiser states and
//! the checkpoint format are exactly those of the autodiff path, which stays the reference
//! (`policy/tests/fused.rs` compares the two, gradient by gradient) and the path for what
//! this does not cover: a GPU device, GELU, dropout.

use crate::config::{Activation, ObservationShape, PolicyConfig};
use crate::network::{PolicyNet, TokenMlp};
use burn::module::{Param, ParamId};
use burn::nn::{LayerNorm, Linear};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

/// burn's layer-norm epsilon (the encoder's default, which the network keeps).
pub(crate) const LN_EPS: f32 = 1e-5;

/// Whether this module computes the update for `config`: ReLU, no dropout (the defaults).
pub fn supports(config: &PolicyConfig) -> bool {
    config.activation == Activation::Relu && config.dropout == 0.0
}

// ---------------------------------------------------------------------------------------
// Matrix products.

/// A matrix in a slice: element (i, j) at `i * rs + j * cs`.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// Row-major, rows packed.
    fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, rs: cols, cs: 1 }
    }

    /// Row-major with row stride `rs`.
    fn strided(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self { data, rows, cols, rs, cs: 1 }
    }

    fn t(self) -> Self {
        Self { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }

    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            assert!(
                (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len(),
                "view out of bounds"
            );
        }
    }
}

/// `out` (rows of stride `ld`) = a b, or += a b when `acc`.
#[expect(unsafe_code, reason = "gemm's raw-pointer API; the views are bounds-checked above")]
fn matmul(a: View, b: View, out: &mut [f32], ld: usize, acc: bool) {
    assert_eq!(a.cols, b.rows, "matmul: inner dimensions differ");
    let (m, k, n) = (a.rows, a.cols, b.cols);
    a.check();
    b.check();
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * ld + n <= out.len(), "matmul: output out of bounds");
    if k == 0 {
        if !acc {
            for i in 0..m {
                out[i * ld..i * ld + n].fill(0.0);
            }
        }
        return;
    }
    // SAFETY: the three views were checked to lie inside their slices above, `out` is a
    // unique borrow, and gemm reads and writes only within those extents.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            ld as isize,
            acc,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Sum of `a[i] * b[i]`, in eight lanes (a plain float sum is one long dependency chain the
/// compiler may not reorder).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let split = n / 8 * 8;
    for (x, y) in a[..split].chunks_exact(8).zip(b[..split].chunks_exact(8)) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0.0;
    for i in split..n {
        tail += a[i] * b[i];
    }
    acc.iter().sum::<f32>() + tail
}

/// Sum of `a`, in eight lanes.
#[inline]
fn sum(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let split = a.len() / 8 * 8;
    for x in a[..split].chunks_exact(8) {
        for i in 0..8 {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f32>() + a[split..].iter().sum::<f32>()
}

/// Adds `bias` to each of `rows` rows (stride `ld`) and, with `relu`, clamps at 0.
fn bias_act(out: &mut [f32], rows: usize, ld: usize, bias: &[f32], relu: bool) {
    let n = bias.len();
    for r in 0..rows {
        let row = &mut out[r * ld..r * ld + n];
        if relu {
            for (x, b) in row.iter_mut().zip(bias) {
                *x = (*x + b).max(0.0);
            }
        } else {
            for (x, b) in row.iter_mut().zip(bias) {
                *x += b;
            }
        }
    }
}

/// `out[j] = sum over rows of m[r, j]` (rows of stride `ld`, `out.len()` columns).
fn colsum(m: &[f32], rows: usize, ld: usize, out: &mut [f32]) {
    let n = out.len();
    out.fill(0.0);
    for r in 0..rows {
        for (o, x) in out.iter_mut().zip(&m[r * ld..r * ld + n]) {
            *o += x;
        }
    }
}

/// Zeroes `grad` where the ReLU's output `act` is 0 (where its input was <= 0).
fn relu_back(grad: &mut [f32], act: &[f32]) {
    for (g, a) in grad.iter_mut().zip(act) {
        if *a <= 0.0 {
            *g = 0.0;
        }
    }
}

// ---------------------------------------------------------------------------------------
// Where each parameter lies in a network's flat parameter vector.

#[derive(Clone, Copy, Debug)]
struct Lin {
    w: usize,
    b: usize,
    /// Input width.
    i: usize,
}

#[derive(Clone, Copy, Debug)]
struct Mlp {
    a: Lin,
    b: Lin,
}

#[derive(Clone, Copy, Debug)]
struct Ln {
    g: usize,
    b: usize,
}

#[derive(Clone, Copy, Debug)]
struct Layer {
    /// burn's `norm_2`: before the attention when `norm_first`.
    ln_attn: Ln,
    q: Lin,
    k: Lin,
    v: Lin,
    o: Lin,
    /// burn's `norm_1`: before the feed-forward when `norm_first`.
    ln_ff: Ln,
    ff1: Lin,
    ff2: Lin,
}

/// The layout of one network's parameters, in the order [`flatten`] writes them.
#[derive(Clone, Debug)]
struct Layout {
    parts: Vec<Mlp>,
    token_type: usize,
    layers: Vec<Layer>,
    head: Mlp,
    len: usize,
    /// Token count, model width, heads, feed-forward width, MLP width, outputs.
    t: usize,
    d: usize,
    heads: usize,
    f: usize,
    hid: usize,
    a: usize,
}

/// Hands out consecutive offsets, in [`flatten`]'s visiting order.
struct Alloc(usize);

impl Alloc {
    fn take(&mut self, n: usize) -> usize {
        self.0 += n;
        self.0 - n
    }

    fn lin(&mut self, i: usize, o: usize) -> Lin {
        Lin { w: self.take(i * o), b: self.take(o), i }
    }

    fn mlp(&mut self, i: usize, hid: usize, o: usize) -> Mlp {
        Mlp { a: self.lin(i, hid), b: self.lin(hid, o) }
    }

    fn ln(&mut self, d: usize) -> Ln {
        Ln { g: self.take(d), b: self.take(d) }
    }
}

impl Layout {
    fn new(config: &PolicyConfig, shape: &ObservationShape) -> Self {
        let (d, hid) = (config.d_model, config.hidden);
        let mut inputs = vec![shape.beams, shape.target];
        if config.mask_input {
            inputs.push(shape.actions);
        }
        let mut at = Alloc(0);
        let parts: Vec<Mlp> = inputs.iter().map(|&i| at.mlp(i, hid, d)).collect();
        let t = parts.len();
        let token_type = at.take(t * d);
        let layers = (0..config.layers)
            .map(|_| Layer {
                ln_attn: at.ln(d),
                q: at.lin(d, d),
                k: at.lin(d, d),
                v: at.lin(d, d),
                o: at.lin(d, d),
                ln_ff: at.ln(d),
                ff1: at.lin(d, config.d_ff),
                ff2: at.lin(config.d_ff, d),
            })
            .collect();
        let head = at.mlp(d, hid, shape.actions);
        Self {
            parts,
            token_type,
            layers,
            head,
            len: at.0,
            t,
            d,
            heads: config.heads,
            f: config.d_ff,
            hid,
            a: shape.actions,
        }
    }
}

/// One parameter: its id and shape, for the gradient handed back.
#[derive(Clone, Debug)]
struct Entry {
    id: ParamId,
    shape: Vec<usize>,
    offset: usize,
    len: usize,
}

/// Appends `net`'s parameters to `out` in [`Layout`]'s order and returns their entries;
/// `None` where the network has a part this module does not compute (a missing bias).
fn flatten(net: &PolicyNet, out: &mut Vec<f32>) -> Option<Vec<Entry>> {
    fn push<const D: usize>(
        p: &Param<Tensor<D>>,
        out: &mut Vec<f32>,
        entries: &mut Vec<Entry>,
    ) -> Option<()> {
        let data = p.val().into_data();
        let shape = data.shape().to_vec();
        let v = data.as_slice::<f32>().ok()?;
        entries.push(Entry { id: p.id, shape, offset: out.len(), len: v.len() });
        out.extend_from_slice(v);
        Some(())
    }
    fn linear(l: &Linear, out: &mut Vec<f32>, entries: &mut Vec<Entry>) -> Option<()> {
        push(&l.weight, out, entries)?;
        push(l.bias.as_ref()?, out, entries)
    }
    fn norm(n: &LayerNorm, out: &mut Vec<f32>, entries: &mut Vec<Entry>) -> Option<()> {
        push(&n.gamma, out, entries)?;
        push(n.beta.as_ref()?, out, entries)
    }
    fn mlp(m: &TokenMlp, out: &mut Vec<f32>, entries: &mut Vec<Entry>) -> Option<()> {
        linear(&m.a, out, entries)?;
        linear(&m.b, out, entries)
    }
    out.clear();
    let mut entries = Vec::new();
    for part in net.parts() {
        mlp(part, out, &mut entries)?;
    }
    push(&net.token_type, out, &mut entries)?;
    for layer in &net.encoder.layers {
        if !layer.norm_first || layer.mha.quiet_softmax {
            return None;
        }
        norm(&layer.norm_2, out, &mut entries)?;
        for l in [&layer.mha.query, &layer.mha.key, &layer.mha.value, &layer.mha.output] {
            linear(l, out, &mut entries)?;
        }
        norm(&layer.norm_1, out, &mut entries)?;
        linear(&layer.pwff.linear_inner, out, &mut entries)?;
        linear(&layer.pwff.linear_outer, out, &mut entries)?;
    }
    mlp(&net.head, out, &mut entries)?;
    Some(entries)
}

/// `grad` (laid out as `entries`) as burn gradients on `device`, added to `grads`.
fn register(grads: &mut GradientsParams, entries: &[Entry], grad: &[f32], device: &Device) {
    for e in entries {
        let g = grad[e.offset..e.offset + e.len].to_vec();
        let data = TensorData::new(g, e.shape.clone());
        match e.shape.len() {
            1 => grads.register::<1>(e.id, Tensor::from_data(data, device)),
            _ => grads.register::<2>(e.id, Tensor::from_data(data, device)),
        }
    }
}

// ---------------------------------------------------------------------------------------
// The network's forward and backward passes.

#[derive(Default)]
struct LnCache {
    y: Vec<f32>,
    xhat: Vec<f32>,
    rstd: Vec<f32>,
}

#[derive(Default)]
struct LayerCache {
    ln_attn: LnCache,
    /// q, k, v side by side: [N, 3D].
    qkv: Vec<f32>,
    /// Attention weights: [B, heads, T, T].
    probs: Vec<f32>,
    ctx: Vec<f32>,
    /// The residual stream after the attention.
    mid: Vec<f32>,
    ln_ff: LnCache,
    /// The feed-forward's hidden layer, after the ReLU: [N, F].
    ff: Vec<f32>,
}

/// What a forward pass keeps for its backward pass, and the gradient buffers, sized for one
/// batch size and kept from update to update.
#[derive(Default)]
pub struct Cache {
    rows: usize,
    /// Each token MLP's hidden layer after the ReLU: [B, hid].
    part_h: Vec<Vec<f32>>,
    /// The residual stream entering each layer, and leaving the last: [N, D] each.
    xs: Vec<Vec<f32>>,
    layers: Vec<LayerCache>,
    pooled: Vec<f32>,
    head_h: Vec<f32>,
    /// The network's outputs: [B, outputs].
    pub out: Vec<f32>,
    // Backward scratch.
    dx: Vec<f32>,
    dmid: Vec<f32>,
    dy: Vec<f32>,
    dqkv: Vec<f32>,
    dctx: Vec<f32>,
    dff: Vec<f32>,
    dpooled: Vec<f32>,
    dhid: Vec<f32>,
}

fn size(v: &mut Vec<f32>, n: usize) {
    v.resize(n, 0.0);
}

impl Cache {
    fn ensure(&mut self, l: &Layout, b: usize) {
        if self.rows == b && self.layers.len() == l.layers.len() && self.part_h.len() == l.parts.len() {
            return;
        }
        let n = b * l.t;
        self.rows = b;
        self.part_h = (0..l.parts.len()).map(|_| vec![0.0; b * l.hid]).collect();
        self.xs = (0..=l.layers.len()).map(|_| vec![0.0; n * l.d]).collect();
        self.layers = (0..l.layers.len()).map(|_| LayerCache::default()).collect();
        for c in &mut self.layers {
            for ln in [&mut c.ln_attn, &mut c.ln_ff] {
                size(&mut ln.y, n * l.d);
                size(&mut ln.xhat, n * l.d);
                size(&mut ln.rstd, n);
            }
            size(&mut c.qkv, n * 3 * l.d);
            size(&mut c.probs, b * l.heads * l.t * l.t);
            size(&mut c.ctx, n * l.d);
            size(&mut c.mid, n * l.d);
            size(&mut c.ff, n * l.f);
        }
        size(&mut self.pooled, b * l.d);
        size(&mut self.head_h, b * l.hid);
        size(&mut self.out, b * l.a);
        size(&mut self.dx, n * l.d);
        size(&mut self.dmid, n * l.d);
        size(&mut self.dy, n * l.d);
        size(&mut self.dqkv, n * 3 * l.d);
        size(&mut self.dctx, n * l.d);
        size(&mut self.dff, n * l.f);
        size(&mut self.dpooled, b * l.d);
        size(&mut self.dhid, b * l.hid.max(l.d));
    }
}

fn ln_forward(x: &[f32], d: usize, g: &[f32], beta: &[f32], c: &mut LnCache) {
    let inv_d = 1.0 / d as f32;
    for (r, row) in x.chunks_exact(d).enumerate() {
        let mean = sum(row) * inv_d;
        let xh = &mut c.xhat[r * d..(r + 1) * d];
        for (h, v) in xh.iter_mut().zip(row) {
            *h = v - mean;
        }
        let var = dot(xh, xh) * inv_d;
        let rstd = 1.0 / (var + LN_EPS).sqrt();
        c.rstd[r] = rstd;
        let y = &mut c.y[r * d..(r + 1) * d];
        for j in 0..d {
            xh[j] *= rstd;
            y[j] = xh[j] * g[j] + beta[j];
        }
    }
}

/// Adds the layer norm's input gradient to `dx` and writes its parameters' gradients.
fn ln_backward(dy: &[f32], d: usize, g: &[f32], c: &LnCache, dx: &mut [f32], dg: &mut [f32], db: &mut [f32]) {
    dg.fill(0.0);
    db.fill(0.0);
    let inv_d = 1.0 / d as f32;
    let mut gy = vec![0.0f32; d];
    for r in 0..c.rstd.len() {
        let dyr = &dy[r * d..(r + 1) * d];
        let xh = &c.xhat[r * d..(r + 1) * d];
        for j in 0..d {
            dg[j] += dyr[j] * xh[j];
            db[j] += dyr[j];
            gy[j] = dyr[j] * g[j];
        }
        let (m1, m2) = (sum(&gy) * inv_d, dot(&gy, xh) * inv_d);
        let rstd = c.rstd[r];
        let dxr = &mut dx[r * d..(r + 1) * d];
        for j in 0..d {
            dxr[j] += rstd * (gy[j] - m1 - xh[j] * m2);
        }
    }
}

/// The network on a batch of `b` observations; `inputs` are its parts' inputs (lidar,
/// target and, with the mask token, the mask), row-major. The outputs land in `c.out`.
fn forward(l: &Layout, p: &[f32], inputs: &[&[f32]], b: usize, c: &mut Cache) {
    c.ensure(l, b);
    let (t, d, heads, hid) = (l.t, l.d, l.heads, l.hid);
    let n = b * t;
    let dk = d / heads;
    let scale = 1.0 / (dk as f32).sqrt();
    // Tokens.
    for (ti, (m, x)) in l.parts.iter().zip(inputs).enumerate() {
        let h = &mut c.part_h[ti];
        matmul(View::new(x, b, m.a.i), View::new(&p[m.a.w..], m.a.i, hid), h, hid, false);
        bias_act(h, b, hid, &p[m.a.b..m.a.b + hid], true);
        let x0 = &mut c.xs[0][ti * d..];
        matmul(View::new(h, b, hid), View::new(&p[m.b.w..], hid, d), x0, t * d, false);
        let (bias, ty) = (&p[m.b.b..m.b.b + d], &p[l.token_type + ti * d..l.token_type + (ti + 1) * d]);
        for r in 0..b {
            let row = &mut x0[r * t * d..r * t * d + d];
            for j in 0..d {
                row[j] += bias[j] + ty[j];
            }
        }
    }
    // Encoder.
    for (li, layer) in l.layers.iter().enumerate() {
        let (before, after) = c.xs.split_at_mut(li + 1);
        let x = &before[li];
        let next = &mut after[0];
        let lc = &mut c.layers[li];
        ln_forward(
            x,
            d,
            &p[layer.ln_attn.g..layer.ln_attn.g + d],
            &p[layer.ln_attn.b..layer.ln_attn.b + d],
            &mut lc.ln_attn,
        );
        for (k, lin) in [layer.q, layer.k, layer.v].iter().enumerate() {
            let out = &mut lc.qkv[k * d..];
            matmul(View::new(&lc.ln_attn.y, n, d), View::new(&p[lin.w..], d, d), out, 3 * d, false);
            bias_act(out, n, 3 * d, &p[lin.b..lin.b + d], false);
        }
        attention(&lc.qkv, b, t, d, heads, scale, &mut lc.probs, &mut lc.ctx);
        lc.mid.copy_from_slice(x);
        matmul(View::new(&lc.ctx, n, d), View::new(&p[layer.o.w..], d, d), &mut lc.mid, d, true);
        bias_act(&mut lc.mid, n, d, &p[layer.o.b..layer.o.b + d], false);
        ln_forward(
            &lc.mid,
            d,
            &p[layer.ln_ff.g..layer.ln_ff.g + d],
            &p[layer.ln_ff.b..layer.ln_ff.b + d],
            &mut lc.ln_ff,
        );
        let f = l.f;
        matmul(View::new(&lc.ln_ff.y, n, d), View::new(&p[layer.ff1.w..], d, f), &mut lc.ff, f, false);
        bias_act(&mut lc.ff, n, f, &p[layer.ff1.b..layer.ff1.b + f], true);
        next.copy_from_slice(&lc.mid);
        matmul(View::new(&lc.ff, n, f), View::new(&p[layer.ff2.w..], f, d), next, d, true);
        bias_act(next, n, d, &p[layer.ff2.b..layer.ff2.b + d], false);
    }
    // Mean over the tokens, then the head.
    let last = &c.xs[l.layers.len()];
    for r in 0..b {
        let pooled = &mut c.pooled[r * d..(r + 1) * d];
        pooled.fill(0.0);
        for ti in 0..t {
            for (o, v) in pooled.iter_mut().zip(&last[(r * t + ti) * d..(r * t + ti + 1) * d]) {
                *o += v;
            }
        }
        for o in pooled.iter_mut() {
            *o /= t as f32;
        }
    }
    let h = l.head;
    matmul(View::new(&c.pooled, b, d), View::new(&p[h.a.w..], d, hid), &mut c.head_h, hid, false);
    bias_act(&mut c.head_h, b, hid, &p[h.a.b..h.a.b + hid], true);
    matmul(View::new(&c.head_h, b, hid), View::new(&p[h.b.w..], hid, l.a), &mut c.out, l.a, false);
    bias_act(&mut c.out, b, l.a, &p[h.b.b..h.b.b + l.a], false);
}

/// Self-attention over `t` tokens: `qkv` [B*T, 3D] -> weights [B, heads, T, T] and the
/// context [B*T, D], head h on columns h*dk..(h+1)*dk (burn's split).
#[allow(clippy::too_many_arguments)]
fn attention(
    qkv: &[f32],
    b: usize,
    t: usize,
    d: usize,
    heads: usize,
    scale: f32,
    probs: &mut [f32],
    ctx: &mut [f32],
) {
    let dk = d / heads;
    let row = |bi: usize, i: usize, which: usize, h: usize| {
        let at = (bi * t + i) * 3 * d + which * d + h * dk;
        &qkv[at..at + dk]
    };
    for bi in 0..b {
        for h in 0..heads {
            for i in 0..t {
                let q = row(bi, i, 0, h);
                let pr = &mut probs[((bi * heads + h) * t + i) * t..][..t];
                let mut max = f32::NEG_INFINITY;
                for (j, s) in pr.iter_mut().enumerate() {
                    let k = row(bi, j, 1, h);
                    *s = dot(q, k) * scale;
                    max = max.max(*s);
                }
                let mut z = 0.0;
                for s in pr.iter_mut() {
                    *s = (*s - max).exp();
                    z += *s;
                }
                for s in pr.iter_mut() {
                    *s /= z;
                }
                let out = &mut ctx[(bi * t + i) * d + h * dk..][..dk];
                out.fill(0.0);
                for (j, &pj) in pr.iter().enumerate() {
                    for (o, v) in out.iter_mut().zip(row(bi, j, 2, h)) {
                        *o += pj * v;
                    }
                }
            }
        }
    }
}

/// The attention's backward pass: `dctx` [B*T, D] -> `dqkv` [B*T, 3D].
#[allow(clippy::too_many_arguments)]
fn attention_backward(
    qkv: &[f32],
    probs: &[f32],
    dctx: &[f32],
    b: usize,
    t: usize,
    d: usize,
    heads: usize,
    scale: f32,
    dqkv: &mut [f32],
) {
    let dk = d / heads;
    let at = |bi: usize, i: usize, which: usize, h: usize| (bi * t + i) * 3 * d + which * d + h * dk;
    dqkv.fill(0.0);
    let mut dp = vec![0.0f32; t];
    for bi in 0..b {
        for h in 0..heads {
            for i in 0..t {
                let pr = &probs[((bi * heads + h) * t + i) * t..][..t];
                let dc = &dctx[(bi * t + i) * d + h * dk..][..dk];
                for j in 0..t {
                    let v = &qkv[at(bi, j, 2, h)..][..dk];
                    dp[j] = dot(dc, v);
                    let dv = &mut dqkv[at(bi, j, 2, h)..][..dk];
                    for (o, c) in dv.iter_mut().zip(dc) {
                        *o += pr[j] * c;
                    }
                }
                let s: f32 = pr.iter().zip(&dp).map(|(p, g)| p * g).sum();
                for j in 0..t {
                    let ds = pr[j] * (dp[j] - s) * scale;
                    if ds == 0.0 {
                        continue;
                    }
                    let (qi, kj) = (at(bi, i, 0, h), at(bi, j, 1, h));
                    for (o, k) in dqkv[qi..qi + dk].iter_mut().zip(&qkv[kj..kj + dk]) {
                        *o += ds * k;
                    }
                    for (o, q) in dqkv[kj..kj + dk].iter_mut().zip(&qkv[qi..qi + dk]) {
                        *o += ds * q;
                    }
                }
            }
        }
    }
}

/// The backward pass of the last [`forward`] in `c`, from the outputs' gradient `dout`
/// [B, outputs]; the parameters' gradient is written to `g` (every entry).
fn backward(l: &Layout, p: &[f32], inputs: &[&[f32]], dout: &[f32], c: &mut Cache, g: &mut Vec<f32>) {
    g.resize(l.len, 0.0);
    let b = c.rows;
    let (t, d, heads, hid, f) = (l.t, l.d, l.heads, l.hid, l.f);
    let n = b * t;
    let dk = d / heads;
    let scale = 1.0 / (dk as f32).sqrt();
    // Head.
    let h = l.head;
    matmul(View::new(&c.head_h, b, hid).t(), View::new(dout, b, l.a), &mut g[h.b.w..], l.a, false);
    colsum(dout, b, l.a, &mut g[h.b.b..h.b.b + l.a]);
    let dh = &mut c.dhid[..b * hid];
    matmul(View::new(dout, b, l.a), View::new(&p[h.b.w..], hid, l.a).t(), dh, hid, false);
    relu_back(dh, &c.head_h);
    matmul(View::new(&c.pooled, b, d).t(), View::new(dh, b, hid), &mut g[h.a.w..], hid, false);
    colsum(dh, b, hid, &mut g[h.a.b..h.a.b + hid]);
    matmul(View::new(dh, b, hid), View::new(&p[h.a.w..], d, hid).t(), &mut c.dpooled, d, false);
    // Mean pooling.
    let inv_t = 1.0 / t as f32;
    for r in 0..b {
        let dp = &c.dpooled[r * d..(r + 1) * d];
        for ti in 0..t {
            for (o, v) in c.dx[(r * t + ti) * d..(r * t + ti + 1) * d].iter_mut().zip(dp) {
                *o = v * inv_t;
            }
        }
    }
    // Encoder, last layer first; `dx` is the gradient of the stream leaving the layer.
    for (li, layer) in l.layers.iter().enumerate().rev() {
        let lc = &c.layers[li];
        // Feed-forward: next = mid + relu(ln_ff(mid) W1 + b1) W2 + b2.
        matmul(View::new(&lc.ff, n, f).t(), View::new(&c.dx, n, d), &mut g[layer.ff2.w..], d, false);
        colsum(&c.dx, n, d, &mut g[layer.ff2.b..layer.ff2.b + d]);
        matmul(View::new(&c.dx, n, d), View::new(&p[layer.ff2.w..], f, d).t(), &mut c.dff, f, false);
        relu_back(&mut c.dff, &lc.ff);
        matmul(View::new(&lc.ln_ff.y, n, d).t(), View::new(&c.dff, n, f), &mut g[layer.ff1.w..], f, false);
        colsum(&c.dff, n, f, &mut g[layer.ff1.b..layer.ff1.b + f]);
        matmul(View::new(&c.dff, n, f), View::new(&p[layer.ff1.w..], d, f).t(), &mut c.dy, d, false);
        c.dmid.copy_from_slice(&c.dx);
        {
            let (gg, gb) = split_two(g, layer.ln_ff.g, layer.ln_ff.b, d);
            ln_backward(&c.dy, d, &p[layer.ln_ff.g..layer.ln_ff.g + d], &lc.ln_ff, &mut c.dmid, gg, gb);
        }
        // Attention: mid = x + attention(ln_attn(x)) Wo + bo.
        matmul(View::new(&lc.ctx, n, d).t(), View::new(&c.dmid, n, d), &mut g[layer.o.w..], d, false);
        colsum(&c.dmid, n, d, &mut g[layer.o.b..layer.o.b + d]);
        matmul(View::new(&c.dmid, n, d), View::new(&p[layer.o.w..], d, d).t(), &mut c.dctx, d, false);
        attention_backward(&lc.qkv, &lc.probs, &c.dctx, b, t, d, heads, scale, &mut c.dqkv);
        for (k, lin) in [layer.q, layer.k, layer.v].iter().enumerate() {
            let dpart = View::strided(&c.dqkv[k * d..], n, d, 3 * d);
            matmul(View::new(&lc.ln_attn.y, n, d).t(), dpart, &mut g[lin.w..], d, false);
            colsum(&c.dqkv[k * d..], n, 3 * d, &mut g[lin.b..lin.b + d]);
            matmul(dpart, View::new(&p[lin.w..], d, d).t(), &mut c.dy, d, k > 0);
        }
        c.dx.copy_from_slice(&c.dmid);
        let (gg, gb) = split_two(g, layer.ln_attn.g, layer.ln_attn.b, d);
        ln_backward(&c.dy, d, &p[layer.ln_attn.g..layer.ln_attn.g + d], &lc.ln_attn, &mut c.dx, gg, gb);
    }
    // Tokens.
    {
        let gt = &mut g[l.token_type..l.token_type + t * d];
        gt.fill(0.0);
        for r in 0..b {
            for (o, v) in gt.iter_mut().zip(&c.dx[r * t * d..(r + 1) * t * d]) {
                *o += v;
            }
        }
    }
    for (ti, (m, x)) in l.parts.iter().zip(inputs).enumerate() {
        let dtok = View::strided(&c.dx[ti * d..], b, d, t * d);
        let hp = &c.part_h[ti];
        matmul(View::new(hp, b, hid).t(), dtok, &mut g[m.b.w..], d, false);
        colsum(&c.dx[ti * d..], b, t * d, &mut g[m.b.b..m.b.b + d]);
        let dh = &mut c.dhid[..b * hid];
        matmul(dtok, View::new(&p[m.b.w..], hid, d).t(), dh, hid, false);
        relu_back(dh, hp);
        matmul(View::new(x, b, m.a.i).t(), View::new(dh, b, hid), &mut g[m.a.w..], hid, false);
        colsum(dh, b, hid, &mut g[m.a.b..m.a.b + hid]);
    }
}

/// Two disjoint `len`-long windows of `g`, at `a` and at `b > a`.
fn split_two(g: &mut [f32], a: usize, b: usize, len: usize) -> (&mut [f32], &mut [f32]) {
    let (lo, hi) = g.split_at_mut(b);
    (&mut lo[a..a + len], &mut hi[..len])
}

// ---------------------------------------------------------------------------------------
// One network, its parameters read out of burn.

/// A network's parameters as one flat vector, with where each came from.
pub struct Net {
    layout: Layout,
    params: Vec<f32>,
    entries: Vec<Entry>,
}

impl Net {
    /// `net`'s parameters now; `None` where it has a part this module does not compute.
    pub fn read(net: &PolicyNet, config: &PolicyConfig, shape: &ObservationShape) -> Option<Self> {
        Self::read_into(net, config, shape, Vec::new())
    }

    fn read_into(
        net: &PolicyNet,
        config: &PolicyConfig,
        shape: &ObservationShape,
        mut params: Vec<f32>,
    ) -> Option<Self> {
        if !supports(config) {
            return None;
        }
        let layout = Layout::new(config, shape);
        let entries = flatten(net, &mut params)?;
        (params.len() == layout.len).then_some(Self { layout, params, entries })
    }

    /// The outputs for `b` rows of `inputs` ([lidar, target, mask]), left in `cache.out`.
    pub fn forward(&self, inputs: [&[f32]; 3], b: usize, cache: &mut Cache) {
        let parts = &inputs[..self.layout.parts.len()];
        forward(&self.layout, &self.params, parts, b, cache);
    }

    /// The parameters' gradient, into `grad`, of the last [`Net::forward`] in `cache`, from
    /// the outputs' gradient `dout`.
    pub fn backward(&self, inputs: [&[f32]; 3], dout: &[f32], cache: &mut Cache, grad: &mut Vec<f32>) {
        let parts = &inputs[..self.layout.parts.len()];
        backward(&self.layout, &self.params, parts, dout, cache, grad);
    }

    /// `grad` (from [`Net::backward`]) as burn gradients of this network's parameters on
    /// `device`.
    pub fn register(&self, grad: &[f32], grads: &mut GradientsParams, device: &Device) {
        register(grads, &self.entries, grad, device);
    }
}

// ---------------------------------------------------------------------------------------
// The SAC losses on host vectors: the same terms as crate::sac.

/// `(pi, log pi)` of `logits` [B, A], invalid actions (`mask <= 0`, with `masking`) at
/// probability 0, as [`crate::sac::masked_policy`].
pub fn masked_policy(logits: &[f32], mask: &[f32], a: usize, masking: bool) -> (Vec<f32>, Vec<f32>) {
    let mut p = vec![0.0; logits.len()];
    let mut lp = vec![0.0; logits.len()];
    for ((l, m), (pr, lpr)) in logits
        .chunks_exact(a)
        .zip(mask.chunks_exact(a))
        .zip(p.chunks_exact_mut(a).zip(lp.chunks_exact_mut(a)))
    {
        for j in 0..a {
            lpr[j] = if masking && m[j] <= 0.0 { crate::sac::INVALID_LOGIT } else { l[j] };
        }
        let max = lpr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut z = 0.0;
        for j in 0..a {
            pr[j] = (lpr[j] - max).exp();
            z += pr[j];
        }
        let lz = z.ln();
        for j in 0..a {
            pr[j] /= z;
            lpr[j] = lpr[j] - max - lz;
        }
    }
    (p, lp)
}

/// Per-row ratio * ln(max(valid actions, 1)), as [`crate::sac::target_entropy`].
pub fn target_entropy(mask: &[f32], a: usize, masking: bool, ratio: f32) -> Vec<f32> {
    mask.chunks_exact(a)
        .map(|m| {
            let count = if masking { m.iter().filter(|v| **v > 0.0).count() } else { a };
            (count.max(1) as f32).ln() * ratio
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;

    #[test]
    fn the_layout_is_the_networks_parameter_count() {
        for config in [PolicyConfig::default(), PolicyConfig::paper()] {
            let shape = ObservationShape { beams: 500, target: 5, actions: 42 };
            let device = Device::flex();
            let net = PolicyNet::new(&config, &shape, &device);
            let fused = Net::read(&net, &config, &shape).expect("supported");
            assert_eq!(fused.layout.len, net.num_params());
            // Every entry is where the layout expects it: the head's last bias ends the vector.
            let last = fused.entries.last().unwrap();
            assert_eq!(last.offset, fused.layout.head.b.b);
            assert_eq!(last.offset + last.len, fused.layout.len);
        }
    }

    #[test]
    fn matmul_handles_transposed_and_strided_views() {
        // a [2, 3], b [3, 2] stored transposed ([2, 3]).
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let bt = [1.0, 0.0, -1.0, 2.0, 1.0, 0.5];
        let mut out = [0.0; 6];
        matmul(View::new(&a, 2, 3), View::new(&bt, 2, 3).t(), &mut out, 3, false);
        assert_eq!([out[0], out[1], out[3], out[4]], [-2.0, 5.5, -2.0, 16.0]);
        matmul(View::new(&a, 2, 3), View::new(&bt, 2, 3).t(), &mut out, 3, true);
        assert_eq!([out[0], out[1], out[3], out[4]], [-4.0, 11.0, -4.0, 32.0]);
    }
}

// ---------------------------------------------------------------------------------------
// The update.

/// What the update keeps between calls: the five networks' flat parameters, the forward
/// caches and the gradients, so that an update allocates little.
#[derive(Default)]
pub struct Scratch {
    actor: Option<Net>,
    q1: Option<Net>,
    q2: Option<Net>,
    t1: Option<Net>,
    t2: Option<Net>,
    c_q1: Cache,
    c_q2: Cache,
    c_actor: Cache,
    c_next: Cache,
    g_actor: Vec<f32>,
    g_q1: Vec<f32>,
    g_q2: Vec<f32>,
}

/// Reads `net` into `slot`, reusing its buffer.
fn refresh(
    slot: &mut Option<Net>,
    net: &PolicyNet,
    config: &PolicyConfig,
    shape: &ObservationShape,
) -> Option<()> {
    let params = slot.take().map(|n| n.params).unwrap_or_default();
    *slot = Some(Net::read_into(net, config, shape, params)?);
    Some(())
}

/// What the critics' side hands the actor's side once its forward passes are done.
struct Handover<'s> {
    /// min(Q1, Q2) on the batch's states, for the actor's loss.
    q_min: Vec<f32>,
    /// The second critic and its forward pass: its backward pass runs on the actor's side.
    q2: &'s Net,
    c_q2: &'s mut Cache,
    /// The actor's forward pass on the batch's states, run on the critics' side.
    c_actor: &'s mut Cache,
}

/// `(0.5 mean (Q(s, a) - y)^2, its gradient at Q)`.
fn critic_loss(q: &[f32], action: &[i64], y: &[f32], a: usize) -> (f32, Vec<f32>) {
    let b = y.len();
    let mut dout = vec![0.0f32; b * a];
    let mut sum = 0.0f32;
    for r in 0..b {
        let at = r * a + action[r] as usize;
        let e = q[at] - y[r];
        sum += e * e;
        dout[at] = e / b as f32;
    }
    (0.5 * sum / b as f32, dout)
}

/// Why [`update`] left an update to the autodiff path (nothing changed by it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fallback {
    /// The batch is not of the shape the networks take: a buffer of another length, or an
    /// action outside `0..actions`.
    Batch,
    /// A network is not one these passes read (GELU, dropout, another layout).
    Networks,
}

impl std::fmt::Display for Fallback {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Fallback::Batch => {
                "the batch is not of the networks' shape (a buffer of another length, or an action out of range)"
            }
            Fallback::Networks => "a network is not one the fused passes read (GELU, dropout or another layout)",
        })
    }
}

/// One SAC update of `sac` on `batch` with the gradients computed here, the optimisers'
/// steps, the temperature's and the Polyak averaging as in [`crate::sac::Sac::update_autodiff`].
/// An error (nothing changed) where this module does not cover the networks or the batch is
/// not of the shape they take: the caller then takes the autodiff path.
pub fn update(
    sac: &mut crate::sac::Sac,
    batch: &crate::batch::Batch,
) -> Result<crate::sac::UpdateStats, Fallback> {
    run(sac, batch, true).map(|(stats, _)| stats)
}

/// Whether `batch` has the lengths and the actions networks of `shape` take.
fn fits(shape: &ObservationShape, batch: &crate::batch::Batch) -> bool {
    let (b, a) = (batch.size, shape.actions);
    b > 0
        && batch.lidar.len() == b * shape.beams
        && batch.next_lidar.len() == b * shape.beams
        && batch.target.len() == b * shape.target
        && batch.next_target.len() == b * shape.target
        && batch.mask.len() == b * a
        && batch.next_mask.len() == b * a
        && batch.reward.len() == b
        && batch.terminated.len() == b
        && batch.action.len() == b
        && batch.action.iter().all(|&x| x >= 0 && (x as usize) < a)
}

/// The gradients one update would step with, the networks unchanged.
pub struct Gradients {
    /// Both critics' (one optimiser steps them).
    pub critics: GradientsParams,
    pub actor: GradientsParams,
    pub temperature: GradientsParams,
}

/// What [`update`] would do to `sac` on `batch`, without doing it: its gradients and its
/// figures (for tests against burn's autodiff).
pub fn gradients(
    sac: &mut crate::sac::Sac,
    batch: &crate::batch::Batch,
) -> Option<(crate::sac::UpdateStats, Gradients)> {
    let (stats, grads) = run(sac, batch, false).ok()?;
    Some((stats, grads?))
}

/// [`run_fitted`] on a batch of the networks' shape; an error, nothing changed, otherwise or
/// where a network is not one these passes read.
fn run(
    sac: &mut crate::sac::Sac,
    batch: &crate::batch::Batch,
    step: bool,
) -> Result<(crate::sac::UpdateStats, Option<Gradients>), Fallback> {
    if !fits(&sac.shape, batch) {
        return Err(Fallback::Batch);
    }
    run_fitted(sac, batch, step).ok_or(Fallback::Networks)
}

/// The update, split over two threads so that both cores stay busy. The critics' side
/// runs both critics' forward passes and the actor's on the batch's states while the actor's
/// side runs the three on the next states for the TD target; then the critics' side runs the
/// first critic's backward pass, the critics' optimiser step and the targets' averaging, and
/// the actor's side the second critic's backward pass (from the forward pass the critics'
/// side handed over), then the actor's and the temperature's. Both sides do about the same
/// work; the order of operations on each network is that of the sequential update. `batch`
/// has passed [`fits`]; `None` (nothing changed) where a network is not one these passes read.
fn run_fitted(
    sac: &mut crate::sac::Sac,
    batch: &crate::batch::Batch,
    step: bool,
) -> Option<(crate::sac::UpdateStats, Option<Gradients>)> {
    use crate::sac::{Critics, UpdateStats, polyak};
    let (b, shape, cfg) = (batch.size, sac.shape, sac.config.clone());
    let a = shape.actions;
    // A config this module does not cover stops at the first read below.
    let device = Device::flex();
    let alpha = sac.temperature.alpha();
    let s = &mut sac.scratch;
    // Both sides run the actor: read it first.
    refresh(&mut s.actor, &sac.actor, &cfg, &shape)?;
    let Scratch { actor, q1, q2, t1, t2, c_q1, c_q2, c_actor, c_next, g_actor, g_q1, g_q2 } = s;
    let actor: &Net = actor.as_ref()?;
    let now = [&batch.lidar[..], &batch.target[..], &batch.mask[..]];
    let next = [&batch.next_lidar[..], &batch.next_target[..], &batch.next_mask[..]];
    let (hand_tx, hand_rx) = std::sync::mpsc::sync_channel::<Handover>(1);
    let (y_tx, y_rx) = std::sync::mpsc::sync_channel::<Vec<f32>>(1);
    let (back_tx, back_rx) = std::sync::mpsc::sync_channel::<(&mut Vec<f32>, f32)>(1);
    let targets = &sac.targets;
    let (critics, critic_opt) = (&mut sac.critics, &mut sac.critic_opt);
    let (actor_net, actor_opt) = (&mut sac.actor, &mut sac.actor_opt);
    let (temperature, alpha_opt) = (&mut sac.temperature, &mut sac.alpha_opt);
    let (cfg, dev_c, dev_a) = (&cfg, device.clone(), device);

    let (critic_side, actor_side) = std::thread::scope(|scope| {
        let critic_side = scope.spawn(move || {
            // Each side reads the parameters it uses (burn's tensors into flat vectors).
            refresh(q1, &critics.q1, cfg, &shape)?;
            refresh(q2, &critics.q2, cfg, &shape)?;
            let q1: &Net = q1.as_ref()?;
            let q2: &Net = (*q2).as_ref()?;
            q1.forward(now, b, c_q1);
            q2.forward(now, b, c_q2);
            let q_mean = c_q1.out.iter().sum::<f32>() / (b * a) as f32;
            let q_min: Vec<f32> = c_q1.out.iter().zip(&c_q2.out).map(|(x, y)| x.min(*y)).collect();
            actor.forward(now, b, c_actor);
            // The other side waits for this; if it has gone (a panic there), the join
            // reports it.
            hand_tx.send(Handover { q_min, q2, c_q2, c_actor }).ok()?;
            let y = y_rx.recv().ok()?;
            let (loss1, dout) = critic_loss(&c_q1.out, &batch.action, &y, a);
            q1.backward(now, &dout, c_q1, g_q1);
            let (g_q2, loss2) = back_rx.recv().ok()?;
            let mut grads = GradientsParams::new();
            q1.register(g_q1, &mut grads, &dev_c);
            q2.register(g_q2, &mut grads, &dev_c);
            if !step {
                return Some((loss1 + loss2, q_mean, Some(grads), None));
            }
            *critics = critic_opt.step(cfg.lr, critics.clone(), grads);
            let averaged = Critics {
                q1: polyak(targets.q1.clone(), &critics.q1, cfg.tau),
                q2: polyak(targets.q2.clone(), &critics.q2, cfg.tau),
            };
            Some((loss1 + loss2, q_mean, None, Some(averaged)))
        });
        let actor_side = scope.spawn(move || {
            refresh(t1, &targets.q1, cfg, &shape)?;
            refresh(t2, &targets.q2, cfg, &shape)?;
            let (t1, t2) = (t1.as_ref()?, t2.as_ref()?);
            // Target: y = r + gamma (1 - terminated) V(s'), no gradient.
            actor.forward(next, b, c_next);
            let (np, nlp) = masked_policy(&c_next.out, &batch.next_mask, a, cfg.masking);
            t1.forward(next, b, c_next);
            let tq1 = c_next.out.clone();
            t2.forward(next, b, c_next);
            let mut y = Vec::with_capacity(b);
            for r in 0..b {
                let mut v = 0.0f32;
                for j in r * a..(r + 1) * a {
                    v += np[j] * (tq1[j].min(c_next.out[j]) - alpha * nlp[j]);
                }
                y.push(batch.reward[r] + (1.0 - batch.terminated[r]) * v * cfg.gamma);
            }
            let _ = y_tx.send(y.clone());
            let hand = hand_rx.recv().ok()?;

            // The second critic's backward pass.
            let (loss2, dout) = critic_loss(&hand.c_q2.out, &batch.action, &y, a);
            hand.q2.backward(now, &dout, hand.c_q2, g_q2);
            back_tx.send((g_q2, loss2)).ok()?;

            // Actor: mean sum_a pi (alpha log pi - min Q), against the critics before their
            // step; d/dlogit_j = pi_j (f_j - sum_a pi_a f_a) / B with f = alpha log pi - Q,
            // 0 at the masked actions (their logits are constants).
            let (p, lp) = masked_policy(&hand.c_actor.out, &batch.mask, a, cfg.masking);
            let q_min = &hand.q_min;
            let mut dlogits = vec![0.0f32; b * a];
            let (mut loss, mut h_sum, mut gap) = (0.0f32, 0.0f32, 0.0f32);
            let h_target = target_entropy(&batch.mask, a, cfg.masking, cfg.target_entropy_ratio);
            for (r, h_target) in h_target.iter().enumerate() {
                let row = r * a..(r + 1) * a;
                let (mut lb, mut h) = (0.0f32, 0.0f32);
                for j in row.clone() {
                    lb += p[j] * (alpha * lp[j] - q_min[j]);
                    h -= p[j] * lp[j];
                }
                for j in row {
                    if !cfg.masking || batch.mask[j] > 0.0 {
                        dlogits[j] = p[j] * ((alpha * lp[j] - q_min[j]) - lb) / b as f32;
                    }
                }
                loss += lb;
                h_sum += h;
                gap += h - h_target;
            }
            actor.backward(now, &dlogits, hand.c_actor, g_actor);
            let mut actor_grads = GradientsParams::new();
            actor.register(g_actor, &mut actor_grads, &dev_a);
            // The temperature: d/dlog_alpha of log_alpha mean(H - H_target).
            let mut alpha_grads = GradientsParams::new();
            alpha_grads.register::<1>(
                temperature.log_alpha.id,
                Tensor::from_data(TensorData::new(vec![gap / b as f32], [1]), &dev_a),
            );
            let grads = if step {
                *actor_net = actor_opt.step(cfg.lr, actor_net.clone(), actor_grads);
                *temperature = alpha_opt.step(cfg.lr, temperature.clone(), alpha_grads);
                None
            } else {
                Some((actor_grads, alpha_grads))
            };
            Some((loss / b as f32, h_sum / b as f32, grads))
        });
        (critic_side.join(), actor_side.join())
    });
    let critic_side = critic_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
    let actor_side = actor_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
    // A side stops early only where a network has a part this module does not compute,
    // before either side has stepped: the caller then takes the autodiff path.
    let ((c_value, q_mean, critic_grads, averaged), (a_value, h_mean, actor_grads)) =
        critic_side.zip(actor_side)?;
    let stats = UpdateStats { critic_loss: c_value, actor_loss: a_value, alpha, entropy: h_mean, q_mean };
    if !step {
        let (critics, (actor, temperature)) = critic_grads.zip(actor_grads)?;
        return Some((stats, Some(Gradients { critics, actor, temperature })));
    }
    sac.targets = averaged?;
    sac.updates += 1;
    Some((stats, None))
}
