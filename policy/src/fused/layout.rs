//! Where each parameter of the network lies in the passes' flat parameter vector, and the
//! structural check that a [`PolicyNet`] is the network the passes compute.

use crate::config::{ObservationShape, PolicyConfig};
use crate::network::{PolicyNet, TokenMlp};
use burn::module::{Param, ParamId};
use burn::nn::activation::Activation;
use burn::nn::{LayerNorm, Linear};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

#[derive(Clone, Copy, Debug)]
pub(super) struct Lin {
    pub(super) w: usize,
    pub(super) b: usize,
    /// Input and output widths.
    pub(super) i: usize,
    pub(super) o: usize,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Mlp {
    pub(super) a: Lin,
    pub(super) b: Lin,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Ln {
    pub(super) g: usize,
    pub(super) b: usize,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Layer {
    /// burn's `norm_2`: before the attention when `norm_first`.
    pub(super) ln_attn: Ln,
    pub(super) q: Lin,
    pub(super) k: Lin,
    pub(super) v: Lin,
    pub(super) o: Lin,
    /// burn's `norm_1`: before the feed-forward when `norm_first`.
    pub(super) ln_ff: Ln,
    pub(super) ff1: Lin,
    pub(super) ff2: Lin,
}

/// The layout of one network's parameters, in the order [`flatten`] writes them: the network
/// these passes compute, and what [`flatten`] holds a [`PolicyNet`] against.
#[derive(Clone, Debug)]
pub(super) struct Layout {
    pub(super) parts: Vec<Mlp>,
    pub(super) token_type: usize,
    pub(super) layers: Vec<Layer>,
    pub(super) head: Mlp,
    pub(super) len: usize,
    /// Token count, model width, heads, feed-forward width, MLP width, outputs.
    pub(super) t: usize,
    pub(super) d: usize,
    pub(super) heads: usize,
    pub(super) f: usize,
    pub(super) hid: usize,
    pub(super) a: usize,
}

/// Hands out consecutive offsets, in [`flatten`]'s visiting order.
struct Alloc(usize);

impl Alloc {
    fn take(&mut self, n: usize) -> usize {
        self.0 += n;
        self.0 - n
    }

    fn lin(&mut self, i: usize, o: usize) -> Lin {
        Lin { w: self.take(i * o), b: self.take(o), i, o }
    }

    fn mlp(&mut self, i: usize, hid: usize, o: usize) -> Mlp {
        Mlp { a: self.lin(i, hid), b: self.lin(hid, o) }
    }

    fn ln(&mut self, d: usize) -> Ln {
        Ln { g: self.take(d), b: self.take(d) }
    }
}

impl Layout {
    pub(super) fn new(config: &PolicyConfig, shape: &ObservationShape) -> Self {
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
pub(super) struct Entry {
    id: ParamId,
    shape: Vec<usize>,
    pub(super) offset: usize,
    pub(super) len: usize,
}

/// Why a network is not the one [`Layout`] describes: the passes would compute something
/// else than its `forward`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the fused passes do not compute this network: {0}")]
pub struct Unsupported(pub String);

/// Appends `net`'s parameters to `out` in [`Layout`]'s order and returns their entries,
/// after checking that `net` is, part by part, the network `l` describes: each parameter at
/// its offset with its shape, every bias there, every layer pre-norm with the plain softmax,
/// `l.heads` heads, no dropout and ReLU wherever the passes apply one. A parameter count
/// would pass a network with the same sizes and another computation (two heads of 64 for
/// four of 32, a post-norm layer, GELU in the feed-forward); this refuses each.
pub(super) fn flatten(l: &Layout, net: &PolicyNet, out: &mut Vec<f32>) -> Result<Vec<Entry>, Unsupported> {
    struct Reader<'a> {
        out: &'a mut Vec<f32>,
        entries: Vec<Entry>,
    }
    impl Reader<'_> {
        fn push<const D: usize>(
            &mut self,
            what: &str,
            p: &Param<Tensor<D>>,
            at: usize,
            shape: &[usize],
        ) -> Result<(), Unsupported> {
            let data = p.val().into_data();
            let got = data.shape().as_slice();
            if got != shape {
                return Err(Unsupported(format!("{what} has shape {got:?}, the passes take {shape:?}")));
            }
            if self.out.len() != at {
                return Err(Unsupported(format!(
                    "{what} would lie at {}, the passes read it at {at}",
                    self.out.len()
                )));
            }
            let v = data.as_slice::<f32>().map_err(|e| Unsupported(format!("{what}: not f32 ({e:?})")))?;
            self.entries.push(Entry { id: p.id, shape: shape.to_vec(), offset: at, len: v.len() });
            self.out.extend_from_slice(v);
            Ok(())
        }
        fn linear(&mut self, what: &str, lin: &Linear, at: Lin) -> Result<(), Unsupported> {
            self.push(&format!("{what}'s weight"), &lin.weight, at.w, &[at.i, at.o])?;
            let bias = lin.bias.as_ref().ok_or_else(|| Unsupported(format!("{what} has no bias")))?;
            self.push(&format!("{what}'s bias"), bias, at.b, &[at.o])
        }
        fn norm(&mut self, what: &str, n: &LayerNorm, at: Ln, d: usize) -> Result<(), Unsupported> {
            self.push(&format!("{what}'s gamma"), &n.gamma, at.g, &[d])?;
            let beta = n.beta.as_ref().ok_or_else(|| Unsupported(format!("{what} has no beta")))?;
            self.push(&format!("{what}'s beta"), beta, at.b, &[d])
        }
        fn mlp(&mut self, what: &str, m: &TokenMlp, at: Mlp) -> Result<(), Unsupported> {
            if !m.is_relu() {
                return Err(Unsupported(format!("{what} is not a ReLU MLP")));
            }
            self.linear(&format!("{what}'s first layer"), &m.a, at.a)?;
            self.linear(&format!("{what}'s second layer"), &m.b, at.b)
        }
    }
    out.clear();
    let mut r = Reader { out, entries: Vec::new() };
    let parts: Vec<&TokenMlp> = net.parts().collect();
    if parts.len() != l.parts.len() {
        return Err(Unsupported(format!("{} token MLPs, the passes take {}", parts.len(), l.parts.len())));
    }
    for (i, (m, at)) in parts.iter().zip(&l.parts).enumerate() {
        r.mlp(&format!("token MLP {i}"), m, *at)?;
    }
    r.push("the token-type embedding", &net.token_type, l.token_type, &[l.t, l.d])?;
    if net.encoder.layers.len() != l.layers.len() {
        return Err(Unsupported(format!(
            "{} encoder layers, the passes take {}",
            net.encoder.layers.len(),
            l.layers.len()
        )));
    }
    for (i, (layer, at)) in net.encoder.layers.iter().zip(&l.layers).enumerate() {
        let what = format!("encoder layer {i}");
        if !layer.norm_first {
            return Err(Unsupported(format!("{what} is post-norm")));
        }
        if layer.mha.quiet_softmax {
            return Err(Unsupported(format!("{what} uses the quiet softmax")));
        }
        if layer.mha.n_heads != l.heads || layer.mha.d_k * l.heads != l.d {
            return Err(Unsupported(format!(
                "{what} has {} heads of {}, the passes take {} of {}",
                layer.mha.n_heads,
                layer.mha.d_k,
                l.heads,
                l.d / l.heads
            )));
        }
        if [layer.dropout.prob, layer.mha.dropout.prob, layer.pwff.dropout.prob].iter().any(|p| *p != 0.0) {
            return Err(Unsupported(format!("{what} has dropout")));
        }
        if !matches!(layer.pwff.activation, Activation::Relu(_)) {
            return Err(Unsupported(format!("{what}'s feed-forward is not ReLU")));
        }
        r.norm(&format!("{what}'s attention norm"), &layer.norm_2, at.ln_attn, l.d)?;
        for (name, lin, at) in [
            ("query", &layer.mha.query, at.q),
            ("key", &layer.mha.key, at.k),
            ("value", &layer.mha.value, at.v),
            ("output", &layer.mha.output, at.o),
        ] {
            r.linear(&format!("{what}'s {name}"), lin, at)?;
        }
        r.norm(&format!("{what}'s feed-forward norm"), &layer.norm_1, at.ln_ff, l.d)?;
        r.linear(&format!("{what}'s inner feed-forward"), &layer.pwff.linear_inner, at.ff1)?;
        r.linear(&format!("{what}'s outer feed-forward"), &layer.pwff.linear_outer, at.ff2)?;
    }
    r.mlp("the head", &net.head, l.head)?;
    if r.out.len() != l.len {
        return Err(Unsupported(format!("{} parameters, the passes take {}", r.out.len(), l.len)));
    }
    Ok(r.entries)
}

/// `grad` (laid out as `entries`) as burn gradients on `device`, added to `grads`.
pub(super) fn register(grads: &mut GradientsParams, entries: &[Entry], grad: &[f32], device: &Device) {
    for e in entries {
        let g = grad[e.offset..e.offset + e.len].to_vec();
        let data = TensorData::new(g, e.shape.clone());
        match e.shape.len() {
            1 => grads.register::<1>(e.id, Tensor::from_data(data, device)),
            _ => grads.register::<2>(e.id, Tensor::from_data(data, device)),
        }
    }
}
