//! The policy as an ONNX model, written by the project itself: the subset of `onnx.proto`
//! (ONNX 1.x, IR version 8) that a feed-forward graph needs, as prost messages, and a small
//! graph builder. burn cannot export ONNX; a converter through another framework would
//! make the exported file depend on a second implementation of the network. Here the graph
//! is built from the same parameters, op for op as [`crate::network::PolicyNet::forward`]
//! computes them (docs/ONROBOT.md; the agreement with `escape serve` is checked by
//! `tests/onnx.rs` through onnxruntime).
//!
//! Opset 17 (LayerNormalization is in it; every runtime of the last years reads it).

use crate::config::{Activation, ObservationShape, PolicyConfig};
use crate::network::{PolicyNet, TokenMlp};
use burn::module::Param;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;
use prost::Message;

/// The opset the graphs use.
pub const OPSET: i64 = 17;
/// The IR version that goes with opset 17.
pub const IR_VERSION: i64 = 8;

// ---------------------------------------------------------------------------------------
// onnx.proto, the fields used (numbers as in onnx/onnx.proto).

#[derive(Clone, PartialEq, Message)]
pub struct ModelProto {
    #[prost(int64, tag = "1")]
    pub ir_version: i64,
    #[prost(message, repeated, tag = "8")]
    pub opset_import: Vec<OperatorSetIdProto>,
    #[prost(string, tag = "2")]
    pub producer_name: String,
    #[prost(string, tag = "3")]
    pub producer_version: String,
    #[prost(string, tag = "4")]
    pub domain: String,
    #[prost(int64, tag = "5")]
    pub model_version: i64,
    #[prost(string, tag = "6")]
    pub doc_string: String,
    #[prost(message, optional, tag = "7")]
    pub graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "14")]
    pub metadata_props: Vec<StringStringEntryProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    pub domain: String,
    #[prost(int64, tag = "2")]
    pub version: i64,
}

#[derive(Clone, PartialEq, Message)]
pub struct StringStringEntryProto {
    #[prost(string, tag = "1")]
    pub key: String,
    #[prost(string, tag = "2")]
    pub value: String,
}

#[derive(Clone, PartialEq, Message)]
pub struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    pub node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    pub name: String,
    #[prost(message, repeated, tag = "5")]
    pub initializer: Vec<TensorProto>,
    #[prost(string, tag = "10")]
    pub doc_string: String,
    #[prost(message, repeated, tag = "11")]
    pub input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    pub output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    #[prost(string, tag = "3")]
    pub name: String,
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    pub attribute: Vec<AttributeProto>,
}

/// `AttributeProto.AttributeType`.
const ATTR_FLOAT: i32 = 1;
const ATTR_INT: i32 = 2;
const ATTR_INTS: i32 = 7;

#[derive(Clone, PartialEq, Message)]
pub struct AttributeProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(int32, tag = "20")]
    pub r#type: i32,
    #[prost(float, tag = "2")]
    pub f: f32,
    #[prost(int64, tag = "3")]
    pub i: i64,
    #[prost(int64, repeated, tag = "8")]
    pub ints: Vec<i64>,
}

/// `TensorProto.DataType`.
pub const FLOAT: i32 = 1;
pub const INT64: i32 = 7;
pub const BOOL: i32 = 9;

#[derive(Clone, PartialEq, Message)]
pub struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    pub dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    pub data_type: i32,
    #[prost(string, tag = "8")]
    pub name: String,
    /// Little-endian values.
    #[prost(bytes = "vec", tag = "9")]
    pub raw_data: Vec<u8>,
}

#[derive(Clone, PartialEq, Message)]
pub struct ValueInfoProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(message, optional, tag = "2")]
    pub r#type: Option<TypeProto>,
    #[prost(string, tag = "3")]
    pub doc_string: String,
}

#[derive(Clone, PartialEq, Message)]
pub struct TypeProto {
    #[prost(message, optional, tag = "1")]
    pub tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    pub elem_type: i32,
    #[prost(message, optional, tag = "2")]
    pub shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    pub dim: Vec<Dimension>,
}

#[derive(Clone, PartialEq, Message)]
pub struct Dimension {
    #[prost(int64, optional, tag = "1")]
    pub dim_value: Option<i64>,
    #[prost(string, optional, tag = "2")]
    pub dim_param: Option<String>,
}

// ---------------------------------------------------------------------------------------
// Building a graph.

/// A dimension of a graph input or output: a fixed size or a named, free one (the batch).
#[derive(Debug, Clone)]
pub enum Dim {
    Fixed(usize),
    Named(&'static str),
}

/// A graph under construction: nodes in order, initializers, inputs, outputs.
#[derive(Default)]
pub struct Graph {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    next: usize,
}

/// An attribute of a node.
pub enum Attr {
    Int(&'static str, i64),
    Ints(&'static str, Vec<i64>),
    Float(&'static str, f32),
}

fn value_info(name: &str, elem_type: i32, dims: &[Dim], doc: &str) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| match d {
            Dim::Fixed(n) => Dimension { dim_value: Some(*n as i64), dim_param: None },
            Dim::Named(s) => Dimension { dim_value: None, dim_param: Some((*s).into()) },
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto { elem_type, shape: Some(TensorShapeProto { dim }) }),
        }),
        doc_string: doc.into(),
    }
}

impl Graph {
    pub fn input(&mut self, name: &str, elem_type: i32, dims: &[Dim], doc: &str) -> String {
        self.inputs.push(value_info(name, elem_type, dims, doc));
        name.into()
    }

    /// Marks `value` as the graph output `name` (an Identity node renames it).
    pub fn output(&mut self, value: &str, name: &str, dims: &[Dim], doc: &str) {
        self.node_named("Identity", &[value], vec![], name);
        self.outputs.push(value_info(name, FLOAT, dims, doc));
    }

    /// A float constant.
    pub fn constant(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        assert_eq!(
            dims.iter().product::<usize>(),
            data.len(),
            "{name}: dims {dims:?} against {} values",
            data.len()
        );
        let raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.push_initializer(name, dims, FLOAT, raw_data)
    }

    /// An int64 constant (shapes, axes).
    pub fn constant_i64(&mut self, name: &str, data: &[i64]) -> String {
        let raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.push_initializer(name, &[data.len()], INT64, raw_data)
    }

    fn push_initializer(&mut self, name: &str, dims: &[usize], data_type: i32, raw_data: Vec<u8>) -> String {
        self.initializers.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type,
            name: name.into(),
            raw_data,
        });
        name.into()
    }

    /// A node with one output, named after the op and a counter.
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>) -> String {
        self.next += 1;
        let out = format!("{}_{}", op.to_lowercase(), self.next);
        self.node_named(op, inputs, attrs, &out);
        out
    }

    fn node_named(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>, out: &str) {
        let attribute = attrs
            .into_iter()
            .map(|a| match a {
                Attr::Int(n, i) => {
                    AttributeProto { name: n.into(), r#type: ATTR_INT, i, ..Default::default() }
                }
                Attr::Ints(n, ints) => {
                    AttributeProto { name: n.into(), r#type: ATTR_INTS, ints, ..Default::default() }
                }
                Attr::Float(n, f) => {
                    AttributeProto { name: n.into(), r#type: ATTR_FLOAT, f, ..Default::default() }
                }
            })
            .collect();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            name: format!("n{}_{op}", self.nodes.len()),
            op_type: op.into(),
            attribute,
        });
    }

    /// The model: this graph, opset [`OPSET`], `metadata` as the model's metadata_props.
    pub fn model(self, name: &str, doc: &str, version: u64, metadata: &[(String, String)]) -> ModelProto {
        ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
            producer_name: "escape".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            domain: "ai.escape".into(),
            model_version: version as i64,
            doc_string: doc.into(),
            graph: Some(GraphProto {
                node: self.nodes,
                name: name.into(),
                initializer: self.initializers,
                doc_string: doc.into(),
                input: self.inputs,
                output: self.outputs,
            }),
            metadata_props: metadata
                .iter()
                .map(|(k, v)| StringStringEntryProto { key: k.clone(), value: v.clone() })
                .collect(),
        }
    }
}

impl ModelProto {
    pub fn to_bytes(&self) -> Vec<u8> {
        self.encode_to_vec()
    }
}

// ---------------------------------------------------------------------------------------
// The policy network.

#[expect(clippy::expect_used, reason = "the network's parameters are f32 tensors")]
fn values<const D: usize>(p: &Param<Tensor<D>>) -> (Vec<usize>, Vec<f32>) {
    let data = p.val().into_data();
    let shape = data.shape().to_vec();
    let v = data.try_to_vec::<f32>().expect("network parameters are f32");
    (shape, v)
}

struct Builder {
    g: Graph,
    activation: Activation,
}

impl Builder {
    fn param<const D: usize>(&mut self, name: &str, p: &Param<Tensor<D>>) -> String {
        let (shape, v) = values(p);
        self.g.constant(name, &shape, &v)
    }

    /// x W + b (burn's Linear: weight [in, out]).
    fn linear(&mut self, name: &str, l: &Linear, x: &str) -> String {
        let w = self.param(&format!("{name}.weight"), &l.weight);
        let y = self.g.op("MatMul", &[x, &w], vec![]);
        match &l.bias {
            Some(b) => {
                let b = self.param(&format!("{name}.bias"), b);
                self.g.op("Add", &[&y, &b], vec![])
            }
            None => y,
        }
    }

    fn act(&mut self, x: &str) -> String {
        match self.activation {
            Activation::Relu => self.g.op("Relu", &[x], vec![]),
            // burn's GELU is the exact one: x / 2 (1 + erf(x / sqrt 2)) (Gelu is an op from
            // opset 20 only).
            Activation::Gelu => {
                let s = self.g.op("Mul", &[x, "gelu_inv_sqrt2"], vec![]);
                let e = self.g.op("Erf", &[&s], vec![]);
                let e1 = self.g.op("Add", &[&e, "one"], vec![]);
                let xe = self.g.op("Mul", &[x, &e1], vec![]);
                self.g.op("Mul", &[&xe, "half"], vec![])
            }
        }
    }

    fn mlp(&mut self, name: &str, m: &TokenMlp, x: &str) -> String {
        let h = self.linear(&format!("{name}.a"), &m.a, x);
        let h = self.act(&h);
        self.linear(&format!("{name}.b"), &m.b, &h)
    }

    fn norm(&mut self, name: &str, n: &LayerNorm, x: &str) -> String {
        let gamma = self.param(&format!("{name}.gamma"), &n.gamma);
        let beta = match &n.beta {
            Some(b) => self.param(&format!("{name}.beta"), b),
            None => {
                let d = n.gamma.val().dims()[0];
                self.g.constant(&format!("{name}.beta"), &[d], &vec![0.0; d])
            }
        };
        self.g.op(
            "LayerNormalization",
            &[x, &gamma, &beta],
            vec![Attr::Int("axis", -1), Attr::Float("epsilon", crate::fused::LN_EPS)],
        )
    }
}

/// The inputs, outputs and their documentation, shared by the docs and the test.
pub const POLICY_INPUTS: [&str; 3] = ["lidar", "target", "mask"];
pub const POLICY_OUTPUTS: [&str; 2] = ["logits", "probabilities"];

/// The actor network as an ONNX model: inputs `lidar` [batch, beams] (range / range_max),
/// `target` [batch, 5] and `mask` [batch, actions] (the mask's fractions); outputs `logits`
/// [batch, actions] (invalid actions at -1e9 when the config masks) and `probabilities`
/// (their softmax, every entry 0 where the mask allows no action, as `escape serve`
/// answers). Returns an error for an encoder layer this writer does not know (post-norm or
/// A network the ONNX writer does not write.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OnnxError {
    #[error("encoder layer {layer}: only pre-norm layers with the usual softmax are written")]
    Layer { layer: usize },
}

/// quiet softmax; the project's networks have neither).
pub fn actor_model(
    net: &PolicyNet,
    config: &PolicyConfig,
    shape: &ObservationShape,
    version: u64,
    metadata: &[(String, String)],
) -> Result<ModelProto, OnnxError> {
    let mut b = Builder { g: Graph::default(), activation: config.activation };
    if config.activation == Activation::Gelu {
        b.g.constant("gelu_inv_sqrt2", &[], &[std::f32::consts::FRAC_1_SQRT_2]);
        b.g.constant("half", &[], &[0.5]);
        b.g.constant("one", &[], &[1.0]);
    }
    let batch = Dim::Named("batch");
    let lidar = b.g.input(
        "lidar",
        FLOAT,
        &[batch.clone(), Dim::Fixed(shape.beams)],
        "ranges / range_max, beam 0 ahead, counter-clockwise",
    );
    let target = b.g.input(
        "target",
        FLOAT,
        &[batch.clone(), Dim::Fixed(shape.target)],
        "(d / distance_scale, cos bearing, sin bearing, cos heading, sin heading) in the robot frame",
    );
    let mask = b.g.input(
        "mask",
        FLOAT,
        &[batch.clone(), Dim::Fixed(shape.actions)],
        "fraction of the interval each action may run (0 = masked)",
    );
    let d = config.d_model;
    let (_, token_type) = values(&net.token_type);
    let axis1 = b.g.constant_i64("axes_1", &[1]);
    let mut toks = Vec::new();
    let names = ["lidar", "target", "mask"];
    let inputs = [&lidar, &target, &mask];
    for (ti, part) in net.parts().enumerate() {
        let x = b.mlp(&format!("{}_mlp", names[ti]), part, inputs[ti]);
        let ty = b.g.constant(&format!("token_type.{ti}"), &[d], &token_type[ti * d..(ti + 1) * d]);
        let x = b.g.op("Add", &[&x, &ty], vec![]);
        toks.push(b.g.op("Unsqueeze", &[&x, &axis1], vec![]));
    }
    let refs: Vec<&str> = toks.iter().map(String::as_str).collect();
    let mut x = b.g.op("Concat", &refs, vec![Attr::Int("axis", 1)]);
    let heads = config.heads;
    let dk = d / heads;
    let split = b.g.constant_i64("shape_heads", &[0, 0, heads as i64, dk as i64]);
    let merge = b.g.constant_i64("shape_merge", &[0, 0, d as i64]);
    let scale = b.g.constant("attention_scale", &[], &[1.0 / (dk as f32).sqrt()]);
    for (li, layer) in net.encoder.layers.iter().enumerate() {
        if !layer.norm_first || layer.mha.quiet_softmax {
            return Err(OnnxError::Layer { layer: li });
        }
        let p = format!("encoder.{li}");
        let n = b.norm(&format!("{p}.norm_2"), &layer.norm_2, &x);
        let q = b.linear(&format!("{p}.mha.query"), &layer.mha.query, &n);
        let k = b.linear(&format!("{p}.mha.key"), &layer.mha.key, &n);
        let v = b.linear(&format!("{p}.mha.value"), &layer.mha.value, &n);
        let heads_of = |b: &mut Builder, t: &str, perm: Vec<i64>| {
            let r = b.g.op("Reshape", &[t, &split], vec![]);
            b.g.op("Transpose", &[&r], vec![Attr::Ints("perm", perm)])
        };
        let q = heads_of(&mut b, &q, vec![0, 2, 1, 3]); // [B, H, T, dk]
        let k = heads_of(&mut b, &k, vec![0, 2, 3, 1]); // [B, H, dk, T]
        let v = heads_of(&mut b, &v, vec![0, 2, 1, 3]);
        let s = b.g.op("MatMul", &[&q, &k], vec![]);
        let s = b.g.op("Mul", &[&s, &scale], vec![]);
        let w = b.g.op("Softmax", &[&s], vec![Attr::Int("axis", -1)]);
        let c = b.g.op("MatMul", &[&w, &v], vec![]);
        let c = b.g.op("Transpose", &[&c], vec![Attr::Ints("perm", vec![0, 2, 1, 3])]);
        let c = b.g.op("Reshape", &[&c, &merge], vec![]);
        let o = b.linear(&format!("{p}.mha.output"), &layer.mha.output, &c);
        let x1 = b.g.op("Add", &[&x, &o], vec![]);
        let n1 = b.norm(&format!("{p}.norm_1"), &layer.norm_1, &x1);
        let f = b.linear(&format!("{p}.pwff.linear_inner"), &layer.pwff.linear_inner, &n1);
        let f = b.act(&f);
        let f = b.linear(&format!("{p}.pwff.linear_outer"), &layer.pwff.linear_outer, &f);
        x = b.g.op("Add", &[&x1, &f], vec![]);
    }
    let pooled = b.g.op("ReduceMean", &[&x], vec![Attr::Ints("axes", vec![1]), Attr::Int("keepdims", 0)]);
    let logits = b.mlp("head", &net.head, &pooled);
    let zero = b.g.constant("zero", &[], &[0.0]);
    let valid = b.g.op("Greater", &[&mask, &zero], vec![]);
    let logits = if config.masking {
        let invalid = b.g.constant("invalid_logit", &[], &[crate::sac::INVALID_LOGIT]);
        b.g.op("Where", &[&valid, &logits, &invalid], vec![])
    } else {
        logits
    };
    let probs = b.g.op("Softmax", &[&logits], vec![Attr::Int("axis", 1)]);
    // Where no action is valid, serve answers every probability 0 (and a stop).
    let any = b.g.op("Cast", &[&valid], vec![Attr::Int("to", FLOAT as i64)]);
    let any = b.g.op("ReduceMax", &[&any], vec![Attr::Ints("axes", vec![1]), Attr::Int("keepdims", 1)]);
    let probs = b.g.op("Mul", &[&probs, &any], vec![]);
    let a = Dim::Fixed(shape.actions);
    b.g.output(&logits, "logits", &[batch.clone(), a.clone()], "one per action; -1e9 where masked");
    b.g.output(
        &probs,
        "probabilities",
        &[batch, a],
        "pi(a | observation); all 0 where every action is masked (stop)",
    );
    Ok(b.g.model(
        "escape_policy",
        "escape's actor: lidar, target and mask to a distribution over the action set (docs/ONROBOT.md)",
        version,
        metadata,
    ))
}

/// The action mask as an ONNX model, from the mask table's thresholds laid out
/// `[action][substep - 1][beam]` (metres, margin included; 0 = no constraint): input
/// `ranges` [batch, beams] in metres (the mask's reading of the scan, docs/ONROBOT.md),
/// output `mask` [batch, actions], the fraction of the interval each action may run: the
/// number of sub-steps k for which every beam reads beyond its threshold, over K (the
/// thresholds grow with k, so these are the first k, as `escape_sim::MaskTable` counts).
pub fn mask_model(
    thresholds: &[f32],
    actions: usize,
    substeps: usize,
    beams: usize,
    metadata: &[(String, String)],
) -> ModelProto {
    let mut g = Graph::default();
    let batch = Dim::Named("batch");
    let ranges = g.input(
        "ranges",
        FLOAT,
        &[batch.clone(), Dim::Fixed(beams)],
        "metres, beam 0 ahead, counter-clockwise",
    );
    let t = g.constant("thresholds", &[1, actions, substeps, beams], thresholds);
    let shape = g.constant_i64("shape_ranges", &[-1, 1, 1, beams as i64]);
    let r = g.op("Reshape", &[&ranges, &shape], vec![]);
    let clear = g.op("Greater", &[&r, &t], vec![]);
    let clear = g.op("Cast", &[&clear], vec![Attr::Int("to", FLOAT as i64)]);
    let all = g.op("ReduceMin", &[&clear], vec![Attr::Ints("axes", vec![3]), Attr::Int("keepdims", 0)]);
    let fraction = g.op("ReduceMean", &[&all], vec![Attr::Ints("axes", vec![2]), Attr::Int("keepdims", 0)]);
    g.output(
        &fraction,
        "mask",
        &[batch, Dim::Fixed(actions)],
        "fraction of the interval each action may run",
    );
    g.model(
        "escape_mask",
        "escape's action mask: a scan's ranges to each action's safe fraction (docs/ONROBOT.md)",
        0,
        metadata,
    )
}
