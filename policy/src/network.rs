//! The network of the paper's "RL Network": each observation part (lidar, target, mask)
//! through its own MLP to a token of width d_model, a learned token-type embedding, a
//! pre-norm transformer encoder, mean pooling and an MLP head with one output per action.
//! The actor reads the outputs as logits, each critic as Q-values.

use crate::config::{Activation, ObservationShape, PolicyConfig};
use burn::module::{Module, Param};
use burn::nn::activation::{self, ActivationConfig};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Distribution, Tensor};

/// Two linear layers with the configured nonlinearity between: one observation part to one
/// token.
#[derive(Module, Debug)]
pub struct TokenMlp {
    pub(crate) a: Linear,
    pub(crate) b: Linear,
    /// Stateless, so not in the record (as in burn's own feed-forward layer): weights
    /// written before `activation` existed load unchanged.
    #[module(skip)]
    activation: activation::Activation,
}

/// burn's config of `activation`, for the token MLPs and the transformer alike.
fn burn_activation(activation: Activation) -> ActivationConfig {
    match activation {
        Activation::Relu => ActivationConfig::Relu,
        Activation::Gelu => ActivationConfig::Gelu,
    }
}

impl TokenMlp {
    fn new(input: usize, hidden: usize, output: usize, activation: Activation, device: &Device) -> Self {
        Self {
            a: LinearConfig::new(input, hidden).init(device),
            b: LinearConfig::new(hidden, output).init(device),
            activation: burn_activation(activation).init(device),
        }
    }

    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.b.forward(self.activation.forward(self.a.forward(x)))
    }

    /// Whether its nonlinearity is the ReLU (what the fused passes compute).
    pub(crate) fn is_relu(&self) -> bool {
        matches!(self.activation, activation::Activation::Relu(_))
    }
}

/// Lidar, target and (optionally) mask -> one value per action.
#[derive(Module, Debug)]
pub struct PolicyNet {
    pub(crate) lidar: TokenMlp,
    pub(crate) target: TokenMlp,
    pub(crate) mask: Option<TokenMlp>,
    /// One learned embedding per token type, added to its token.
    pub(crate) token_type: Param<Tensor<2>>,
    pub(crate) encoder: TransformerEncoder,
    pub(crate) head: TokenMlp,
}

impl PolicyNet {
    /// One output per action (the actor's logits, a critic's Q-values).
    pub fn new(config: &PolicyConfig, shape: &ObservationShape, device: &Device) -> Self {
        Self::with_outputs(config, shape, shape.actions, device)
    }

    /// `outputs` values per observation (1 for a state-value network).
    pub fn with_outputs(
        config: &PolicyConfig,
        shape: &ObservationShape,
        outputs: usize,
        device: &Device,
    ) -> Self {
        let d = config.d_model;
        let tokens = if config.mask_input { 3 } else { 2 };
        let encoder = TransformerEncoderConfig::new(d, config.d_ff, config.heads, config.layers)
            .with_norm_first(true)
            .with_dropout(config.dropout)
            .with_activation(burn_activation(config.activation))
            .init(device);
        let act = config.activation;
        Self {
            lidar: TokenMlp::new(shape.beams, config.hidden, d, act, device),
            target: TokenMlp::new(shape.target, config.hidden, d, act, device),
            mask: config.mask_input.then(|| TokenMlp::new(shape.actions, config.hidden, d, act, device)),
            token_type: Param::from_tensor(Tensor::random(
                [tokens, d],
                Distribution::Normal(0.0, 0.02),
                device,
            )),
            encoder,
            head: TokenMlp::new(d, config.hidden, outputs, act, device),
        }
    }

    /// The token MLPs in token order (lidar, target, then the mask's where it has one).
    pub(crate) fn parts(&self) -> impl Iterator<Item = &TokenMlp> {
        [Some(&self.lidar), Some(&self.target), self.mask.as_ref()].into_iter().flatten()
    }

    /// `lidar` [B, beams], `target` [B, 5], `mask` [B, actions] -> [B, outputs].
    pub fn forward(&self, lidar: Tensor<2>, target: Tensor<2>, mask: Tensor<2>) -> Tensor<2> {
        let tokens: Vec<Tensor<2>> =
            self.parts().zip([lidar, target, mask]).map(|(m, x)| m.forward(x)).collect();
        let x: Tensor<3> = Tensor::stack(tokens, 1);
        let x = x + self.token_type.val().unsqueeze_dim(0);
        let y = self.encoder.forward(TransformerEncoderInput::new(x));
        let [b, _, d] = y.dims();
        let pooled: Tensor<2> = y.mean_dim(1).reshape([b, d]);
        self.head.forward(pooled)
    }
}
