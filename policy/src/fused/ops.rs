//! The two operations of the network that are more than a matrix product and an element-wise
//! step, forward and backward: the layer norm and the self-attention over a few tokens. Each
//! backward pass is checked on its own against finite differences (the tests below), so a
//! wrong term shows here, not as a small drift of a whole update.

use super::LN_EPS;
use super::kernels::{dot, sum};

/// What a layer norm's forward pass keeps for its backward pass: the output, the normalised
/// input and 1 / std per row.
#[derive(Default)]
pub(super) struct LnCache {
    pub(super) y: Vec<f32>,
    pub(super) xhat: Vec<f32>,
    pub(super) rstd: Vec<f32>,
}

/// The layer norm of each `d`-wide row of `x`: `(x - mean) / sqrt(var + eps) * g + beta`.
pub(super) fn ln_forward(x: &[f32], d: usize, g: &[f32], beta: &[f32], c: &mut LnCache) {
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
pub(super) fn ln_backward(
    dy: &[f32],
    d: usize,
    g: &[f32],
    c: &LnCache,
    dx: &mut [f32],
    dg: &mut [f32],
    db: &mut [f32],
) {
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

/// Self-attention over `t` tokens: `qkv` [B*T, 3D] -> weights [B, heads, T, T] and the
/// context [B*T, D], head h on columns h*dk..(h+1)*dk (burn's split).
#[allow(clippy::too_many_arguments)]
pub(super) fn attention(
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
pub(super) fn attention_backward(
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

#[cfg(test)]
mod tests {
    use super::super::gradcheck::{check, random};
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn ln_cache(rows: usize, d: usize) -> LnCache {
        LnCache { y: vec![0.0; rows * d], xhat: vec![0.0; rows * d], rstd: vec![0.0; rows] }
    }

    #[test]
    fn the_layer_norms_gradients_are_its_derivatives() {
        let (rows, d) = (3, 16);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (x, g, beta, w) = (
            random(rows * d, &mut rng),
            random(d, &mut rng),
            random(d, &mut rng),
            random(rows * d, &mut rng),
        );
        let forward = |x: &[f32], g: &[f32], beta: &[f32]| {
            let mut c = ln_cache(rows, d);
            ln_forward(x, d, g, beta, &mut c);
            c.y
        };
        let mut c = ln_cache(rows, d);
        ln_forward(&x, d, &g, &beta, &mut c);
        // ln_backward adds the input's gradient: start it off at 1 to see that it adds.
        let (mut dx, mut dg, mut db) = (vec![1.0; rows * d], vec![9.0; d], vec![9.0; d]);
        ln_backward(&w, d, &g, &c, &mut dx, &mut dg, &mut db);
        dx.iter_mut().for_each(|v| *v -= 1.0);
        for (what, err) in [
            ("input", check(&x, &w, |x| forward(x, &g, &beta), &dx)),
            ("gamma", check(&g, &w, |g| forward(&x, g, &beta), &dg)),
            ("beta", check(&beta, &w, |b| forward(&x, &g, b), &db)),
        ] {
            assert!(err < 1e-3, "the layer norm's {what} gradient is off by {err:.2e}");
        }
    }

    #[test]
    fn the_attentions_gradient_is_its_derivative() {
        // Three tokens and four heads, as the policy's attention.
        let (b, t, d, heads) = (2, 3, 16, 4);
        let scale = 1.0 / ((d / heads) as f32).sqrt();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let qkv: Vec<f32> = random(b * t * 3 * d, &mut rng).iter().map(|v| v * 2.0).collect();
        let w = random(b * t * d, &mut rng);
        let forward = |qkv: &[f32]| {
            let (mut probs, mut ctx) = (vec![0.0; b * heads * t * t], vec![0.0; b * t * d]);
            attention(qkv, b, t, d, heads, scale, &mut probs, &mut ctx);
            ctx
        };
        let (mut probs, mut ctx) = (vec![0.0; b * heads * t * t], vec![0.0; b * t * d]);
        attention(&qkv, b, t, d, heads, scale, &mut probs, &mut ctx);
        for row in probs.chunks_exact(t) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5, "attention weights sum to 1");
        }
        let mut dqkv = vec![0.0; qkv.len()];
        attention_backward(&qkv, &probs, &w, b, t, d, heads, scale, &mut dqkv);
        let err = check(&qkv, &w, forward, &dqkv);
        assert!(err < 1e-3, "the attention's gradient is off by {err:.2e}");
    }
}
