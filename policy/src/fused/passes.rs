//! The network's forward and backward passes, on the flat parameters of a [`Layout`]: the
//! token MLPs, the token-type embedding, the pre-norm encoder, mean pooling and the head, each
//! step as the kernels and operations it is made of. The backward pass is the chain rule
//! written out for that one network, last step first.

use super::kernels::{View, bias_act, colsum, matmul, relu_back};
use super::layout::Layout;
use super::ops::{LnCache, attention, attention_backward, ln_backward, ln_forward};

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
    pub(super) fn ensure(&mut self, l: &Layout, b: usize) {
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

/// The network on a batch of `b` observations; `inputs` are its parts' inputs (lidar,
/// target and, with the mask token, the mask), row-major. The outputs land in `c.out`.
pub(super) fn forward(l: &Layout, p: &[f32], inputs: &[&[f32]], b: usize, c: &mut Cache) {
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

/// The backward pass of the last [`forward`] in `c`, from the outputs' gradient `dout`
/// [B, outputs]; the parameters' gradient is written to `g` (every entry).
pub(super) fn backward(
    l: &Layout,
    p: &[f32],
    inputs: &[&[f32]],
    dout: &[f32],
    c: &mut Cache,
    g: &mut Vec<f32>,
) {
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
