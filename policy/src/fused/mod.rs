//! The policy network's forward and backward passes written out by hand for the CPU.
//!
//! burn's autodiff records every tensor operation of a pass and replays it backwards: on the
//! paper-sized network that is a few hundred small operations per pass, each allocating its
//! output, and half of a SAC update's time went to work around the matrix products
//! (allocation, zeroing, element-wise kernels, the bookkeeping of the graph). Here the same
//! network ([`crate::network::PolicyNet`]) runs as matrix products through `gemm` with every
//! element-wise step fused into one pass, into buffers kept from one call to the next, and
//! the backward pass is the chain rule written out for that one network.
//!
//! - [`kernels`]: the matrix products and the element-wise steps around them;
//! - [`ops`]: the layer norm and the attention, forward and backward, each checked against
//!   finite differences on its own;
//! - [`layout`]: where each parameter lies in the flat vector, and the structural check that
//!   refuses a network the passes do not compute exactly;
//! - [`passes`]: the network's forward and backward passes.
//!
//! It knows networks, not losses: [`crate::sac::fused`] builds the SAC update on it (the
//! losses are [`crate::sac::losses`], the same equations as the autodiff path's), and hands
//! the gradients to the same burn optimisers, so the parameters, the optimiser states and
//! the checkpoint format are exactly those of the autodiff path, which stays the reference
//! (`policy/tests/fused.rs` compares the two, gradient by gradient) and the path for what
//! this does not cover: a GPU device, GELU, dropout.

mod kernels;
mod layout;
mod ops;
mod passes;

use crate::config::{Activation, ObservationShape, PolicyConfig};
use crate::network::PolicyNet;
use burn::optim::GradientsParams;
use burn::tensor::Device;
pub use layout::Unsupported;
use layout::{Entry, Layout, flatten, register};
pub use passes::Cache;

/// burn's layer-norm epsilon (the encoder's default, which the network keeps).
pub(crate) const LN_EPS: f32 = 1e-5;

/// Whether the passes can compute networks of `config`: ReLU, no dropout (the defaults).
/// [`Net::read`] checks each network itself, part by part.
pub fn supports(config: &PolicyConfig) -> bool {
    config.activation == Activation::Relu && config.dropout == 0.0
}

/// A network's parameters as one flat vector, with where each came from.
pub struct Net {
    layout: Layout,
    params: Vec<f32>,
    entries: Vec<Entry>,
}

impl Net {
    /// `net`'s parameters now; an error where it is not a network these passes compute.
    pub fn read(
        net: &PolicyNet,
        config: &PolicyConfig,
        shape: &ObservationShape,
    ) -> Result<Self, Unsupported> {
        Self::read_into(net, config, shape, Vec::new())
    }

    /// [`Net::read`] into the buffer of an earlier read.
    pub fn read_into(
        net: &PolicyNet,
        config: &PolicyConfig,
        shape: &ObservationShape,
        mut params: Vec<f32>,
    ) -> Result<Self, Unsupported> {
        if !supports(config) {
            return Err(Unsupported(format!(
                "the config asks for {:?} and dropout {} (the passes: ReLU, no dropout)",
                config.activation, config.dropout
            )));
        }
        let layout = Layout::new(config, shape);
        let entries = flatten(&layout, net, &mut params)?;
        Ok(Self { layout, params, entries })
    }

    /// Gives back the parameter buffer, for the next [`Net::read_into`].
    pub fn into_buffer(self) -> Vec<f32> {
        self.params
    }

    /// The outputs for `b` rows of `inputs` ([lidar, target, mask]), left in `cache.out`.
    pub fn forward(&self, inputs: [&[f32]; 3], b: usize, cache: &mut Cache) {
        let parts = &inputs[..self.layout.parts.len()];
        passes::forward(&self.layout, &self.params, parts, b, cache);
    }

    /// The parameters' gradient, into `grad`, of the last [`Net::forward`] in `cache`, from
    /// the outputs' gradient `dout`.
    pub fn backward(&self, inputs: [&[f32]; 3], dout: &[f32], cache: &mut Cache, grad: &mut Vec<f32>) {
        let parts = &inputs[..self.layout.parts.len()];
        passes::backward(&self.layout, &self.params, parts, dout, cache, grad);
    }

    /// `grad` (from [`Net::backward`]) as burn gradients of this network's parameters on
    /// `device`.
    pub fn register(&self, grad: &[f32], grads: &mut GradientsParams, device: &Device) {
        register(grads, &self.entries, grad, device);
    }
}

/// Gradient checks against central differences, for the kernels' and the operations' tests.
#[cfg(test)]
mod gradcheck {
    use rand::Rng;
    use rand_chacha::ChaCha8Rng;

    pub(super) fn random(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// The loss `sum(w * f(x))` for a fixed random `w`, in f64.
    fn loss(w: &[f32], y: &[f32]) -> f64 {
        w.iter().zip(y).map(|(a, b)| *a as f64 * *b as f64).sum()
    }

    /// Central differences of `sum(w * f(x))` at `x`, one coordinate at a time, against
    /// `analytic`; the worst relative error over the gradient (its norm as the scale).
    pub(super) fn check(x: &[f32], w: &[f32], f: impl Fn(&[f32]) -> Vec<f32>, analytic: &[f32]) -> f64 {
        let h = 1e-2f32;
        let mut num = vec![0.0f64; x.len()];
        for i in 0..x.len() {
            let (mut up, mut down) = (x.to_vec(), x.to_vec());
            up[i] += h;
            down[i] -= h;
            num[i] = (loss(w, &f(&up)) - loss(w, &f(&down))) / (2.0 * h as f64);
        }
        let diff: f64 = num.iter().zip(analytic).map(|(n, a)| (n - *a as f64).powi(2)).sum::<f64>().sqrt();
        let norm: f64 = num.iter().map(|n| n * n).sum::<f64>().sqrt();
        assert!(norm > 1e-3, "a gradient of all zeros checks nothing");
        diff / norm
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::activation::{Activation as BurnActivation, Gelu};

    const SHAPE: ObservationShape = ObservationShape { beams: 500, target: 5, actions: 42 };

    #[test]
    fn the_layout_is_the_networks_parameter_count() {
        for config in [PolicyConfig::default(), PolicyConfig::paper()] {
            let net = PolicyNet::new(&config, &SHAPE, &Device::flex());
            let fused = Net::read(&net, &config, &SHAPE).unwrap();
            assert_eq!(fused.layout.len, net.num_params());
            // Every entry is where the layout expects it: the head's last bias ends the vector.
            let last = fused.entries.last().unwrap();
            assert_eq!(last.offset, fused.layout.head.b.b);
            assert_eq!(last.offset + last.len, fused.layout.len);
        }
    }

    /// Networks with the default's parameter count that compute something else: each is
    /// refused, with what differs.
    #[test]
    fn a_network_the_passes_do_not_compute_is_refused_by_its_structure() {
        let config = PolicyConfig::default();
        let fresh = || PolicyNet::new(&config, &SHAPE, &Device::flex());
        let refused = |net: PolicyNet, expect: &str| {
            let count = net.num_params();
            let e = Net::read(&net, &config, &SHAPE).err().unwrap_or_else(|| panic!("read: {expect}"));
            assert!(e.0.contains(expect), "{e} (expected {expect:?})");
            assert_eq!(count, fresh().num_params(), "the same parameter count");
        };
        let mut net = fresh();
        net.encoder.layers[0].norm_first = false;
        refused(net, "post-norm");
        let mut net = fresh();
        let mha = &mut net.encoder.layers[0].mha;
        (mha.n_heads, mha.d_k) = (2, 32);
        refused(net, "2 heads of 32");
        let mut net = fresh();
        net.encoder.layers[0].pwff.activation = BurnActivation::Gelu(Gelu::new());
        refused(net, "feed-forward is not ReLU");
        let mut net = fresh();
        net.encoder.layers[0].mha.dropout.prob = 0.1;
        refused(net, "dropout");
        // The lidar's and the target's token MLPs swapped: the same parameters in another
        // place.
        let mut net = fresh();
        std::mem::swap(&mut net.lidar, &mut net.target);
        refused(net, "token MLP 0's first layer's weight has shape [5, 64]");
        // The config's own refusal.
        let gelu = PolicyConfig { activation: Activation::Gelu, ..config.clone() };
        assert!(Net::read(&fresh(), &gelu, &SHAPE).is_err());
        assert!(Net::read(&fresh(), &config, &SHAPE).is_ok());
    }
}
