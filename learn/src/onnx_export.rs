//! Writes an [`MlpWeights`] as an ONNX model, from Rust, without protoc: the few ONNX messages the model needs
//! are declared by hand below with the field numbers of `onnx.proto` (ONNX 1.x; the file ships in the PyPI
//! `onnx` package) and encoded with `prost`.
//!
//! The graph (opset 17, IR version 8; every tensor f32):
//!
//! ```text
//! input [batch, in] -> Sub(in_mean) -> Div(in_std)
//!     -> (Gemm(W_i, b_i, transB = 1) -> Relu) for every layer but the last
//!     -> Gemm(W_last, b_last, transB = 1) -> Mul(out_std) -> Add(out_mean) -> output [batch, out]
//! ```
//!
//! `batch` is a symbolic dimension (`dim_param`), so one call can evaluate many rows. The weights are
//! initializers with raw little-endian data. Metadata goes to `ModelProto.metadata_props`; see
//! [`crate::onnx_model`] for the keys an FKD / IKD model must carry ([`crate::onnx_model::fkd_metadata`]).

use std::path::Path;

use prost::Message;

use crate::features::Prior;
use crate::mlp::{Dense, MlpWeights};

/// The ONNX IR version written (ONNX 1.10+; ONNX Runtime reads it).
pub const IR_VERSION: i64 = 8;
/// The default-domain operator set written.
pub const OPSET: i64 = 17;
/// The graph's input and output names.
pub const INPUT_NAME: &str = "input";
pub const OUTPUT_NAME: &str = "output";
/// The symbolic batch dimension.
pub const BATCH_DIM: &str = "batch";

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("cannot export the MLP: {0}")]
    Weights(String),
    #[error("cannot export the MLP: metadata key `{0}` is given twice")]
    DuplicateMetadata(String),
    #[error("cannot write the ONNX model to {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("cannot read the weights of {path}: {reason} (expected an MLP written by fkd-train / fkd-export)")]
    Read { path: String, reason: String },
}

/// The messages of `onnx.proto` that an MLP needs, with its field numbers. Fields that are absent here are
/// never written (and skipped when decoding).
pub mod proto {
    /// `TensorProto.DataType.FLOAT`.
    pub const FLOAT: i32 = 1;
    /// `TensorProto.DataType.INT64`.
    pub const INT64: i32 = 7;
    /// `AttributeProto.AttributeType.INT`.
    pub const ATTR_INT: i32 = 2;

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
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
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
        #[prost(message, repeated, tag = "14")]
        pub metadata_props: Vec<StringStringEntryProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct StringStringEntryProto {
        #[prost(string, tag = "1")]
        pub key: String,
        #[prost(string, tag = "2")]
        pub value: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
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

    #[derive(Clone, PartialEq, prost::Message)]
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
        #[prost(string, tag = "7")]
        pub domain: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct AttributeProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(float, optional, tag = "2")]
        pub f: Option<f32>,
        #[prost(int64, optional, tag = "3")]
        pub i: Option<i64>,
        /// `AttributeType` (INT = 2, FLOAT = 1, ...).
        #[prost(int32, tag = "20")]
        pub r#type: i32,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(string, tag = "8")]
        pub name: String,
        /// Little-endian values, row-major.
        #[prost(bytes = "vec", tag = "9")]
        pub raw_data: Vec<u8>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
        #[prost(string, tag = "3")]
        pub doc_string: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        #[prost(oneof = "type_proto::Value", tags = "1")]
        pub value: Option<type_proto::Value>,
    }

    pub mod type_proto {
        #[derive(Clone, PartialEq, prost::Oneof)]
        pub enum Value {
            #[prost(message, tag = "1")]
            TensorType(Tensor),
        }

        #[derive(Clone, PartialEq, prost::Message)]
        pub struct Tensor {
            #[prost(int32, tag = "1")]
            pub elem_type: i32,
            #[prost(message, optional, tag = "2")]
            pub shape: Option<super::TensorShapeProto>,
        }
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<tensor_shape_proto::Dimension>,
    }

    pub mod tensor_shape_proto {
        #[derive(Clone, PartialEq, prost::Message)]
        pub struct Dimension {
            #[prost(oneof = "dimension::Value", tags = "1, 2")]
            pub value: Option<dimension::Value>,
        }

        pub mod dimension {
            #[derive(Clone, PartialEq, prost::Oneof)]
            pub enum Value {
                #[prost(int64, tag = "1")]
                DimValue(i64),
                #[prost(string, tag = "2")]
                DimParam(String),
            }
        }
    }
}

use proto::tensor_shape_proto::{dimension, Dimension};
use proto::*;

fn tensor(name: &str, dims: &[usize], values: &[f32]) -> TensorProto {
    raw_tensor(name, dims, FLOAT, values.len(), values.iter().flat_map(|v| v.to_le_bytes()).collect())
}

fn tensor_i64(name: &str, dims: &[usize], values: &[i64]) -> TensorProto {
    raw_tensor(name, dims, INT64, values.len(), values.iter().flat_map(|v| v.to_le_bytes()).collect())
}

fn raw_tensor(name: &str, dims: &[usize], data_type: i32, n: usize, raw_data: Vec<u8>) -> TensorProto {
    debug_assert_eq!(dims.iter().product::<usize>(), n);
    TensorProto { dims: dims.iter().map(|&d| d as i64).collect(), data_type, name: name.into(), raw_data }
}

/// The nodes and constants of [`Prior::Unicycle`] over the graph's input: `prior.states` `[batch, 60]`, the
/// same arithmetic as [`crate::features::unicycle_prior`] (a cumulative sum over the 10 steps).
fn unicycle_nodes(init: &mut Vec<TensorProto>, nodes: &mut Vec<NodeProto>) -> &'static str {
    let c0 = crate::features::CONTROLS.start as i64;
    init.extend([
        tensor_i64("prior.v_start", &[1], &[c0]),
        tensor_i64("prior.omega_start", &[1], &[c0 + 1]),
        tensor_i64("prior.end", &[1], &[crate::features::CONTROLS.end as i64]),
        tensor_i64("prior.axis1", &[1], &[1]),
        tensor_i64("prior.step2", &[1], &[2]),
        tensor_i64("prior.cumsum_axis", &[], &[1]),
        tensor_i64("prior.axis2", &[1], &[2]),
        tensor_i64("prior.shape", &[2], &[-1, crate::features::FKD_OUT as i64]),
        tensor("prior.tau", &[1], &[crate::onnx_model::TAU_S as f32]),
        tensor("prior.half", &[1], &[0.5]),
        tensor("prior.zero", &[1], &[0.0]),
    ]);
    let n = |op: &str, out: &str, ins: &[&str]| node(op, out, ins, out, vec![]);
    nodes.extend([
        n("Slice", "prior.v", &[INPUT_NAME, "prior.v_start", "prior.end", "prior.axis1", "prior.step2"]),
        n("Slice", "prior.omega", &[INPUT_NAME, "prior.omega_start", "prior.end", "prior.axis1", "prior.step2"]),
        n("Mul", "prior.dtheta", &["prior.omega", "prior.tau"]),
        n("CumSum", "prior.theta", &["prior.dtheta", "prior.cumsum_axis"]),
        n("Mul", "prior.half_dtheta", &["prior.dtheta", "prior.half"]),
        n("Sub", "prior.mid", &["prior.theta", "prior.half_dtheta"]),
        n("Cos", "prior.cos", &["prior.mid"]),
        n("Sin", "prior.sin", &["prior.mid"]),
        n("Mul", "prior.ds", &["prior.v", "prior.tau"]),
        n("Mul", "prior.dx", &["prior.ds", "prior.cos"]),
        n("Mul", "prior.dy", &["prior.ds", "prior.sin"]),
        n("CumSum", "prior.x", &["prior.dx", "prior.cumsum_axis"]),
        n("CumSum", "prior.y", &["prior.dy", "prior.cumsum_axis"]),
        n("Mul", "prior.vy", &["prior.v", "prior.zero"]),
    ]);
    let cols = ["prior.x", "prior.y", "prior.theta", "prior.v", "prior.vy", "prior.omega"];
    let mut stacked = Vec::new();
    for c in cols {
        let u = format!("{c}.column");
        nodes.push(node("Unsqueeze", &u, &[c, "prior.axis2"], &u, vec![]));
        stacked.push(u);
    }
    let refs: Vec<&str> = stacked.iter().map(|s| s.as_str()).collect();
    nodes.push(node("Concat", "prior.steps", &refs, "prior.steps", vec![int_attr("axis", 2)]));
    nodes.push(node("Reshape", "prior.states", &["prior.steps", "prior.shape"], "prior.states", vec![]));
    "prior.states"
}

/// [`Prior::FadedUnicycle`]: `states` (the unicycle's, `[batch, 60]`) times [`crate::features::fade_weight`] of each
/// row's commanded speeds (`prior.v`, `[batch, 10]`), the same arithmetic.
fn fade_nodes(init: &mut Vec<TensorProto>, nodes: &mut Vec<NodeProto>, states: &str) -> &'static str {
    use crate::features::{FADE_FROM_MPS, FADE_TO_MPS};
    use crate::model::CHUNK;
    init.extend([
        tensor("prior.mean_of_steps", &[CHUNK, 1], &[1.0 / CHUNK as f32; CHUNK]),
        tensor("prior.fade_to", &[1], &[FADE_TO_MPS]),
        tensor("prior.fade_per_mps", &[1], &[1.0 / (FADE_TO_MPS - FADE_FROM_MPS)]),
        tensor("prior.fade_min", &[], &[0.0]),
        tensor("prior.fade_max", &[], &[1.0]),
    ]);
    nodes.extend([
        node("Abs", "prior.speed", &["prior.v"], "prior.speed", vec![]),
        node("MatMul", "prior.mean_speed", &["prior.speed", "prior.mean_of_steps"], "prior.mean_speed", vec![]),
        node("Sub", "prior.below_fade_to", &["prior.fade_to", "prior.mean_speed"], "prior.below_fade_to", vec![]),
        node("Mul", "prior.fade_ramp", &["prior.below_fade_to", "prior.fade_per_mps"], "prior.fade_ramp", vec![]),
        node("Clip", FADE_NODE, &["prior.fade_ramp", "prior.fade_min", "prior.fade_max"], FADE_NODE, vec![]),
        node("Mul", "prior.faded_states", &[states, FADE_NODE], "prior.faded_states", vec![]),
    ]);
    "prior.faded_states"
}

/// The node whose presence marks a [`Prior::FadedUnicycle`] graph (read back by [`read_weights`]).
const FADE_NODE: &str = "prior.fade";

fn batch_input(name: &str, width: usize) -> ValueInfoProto {
    let dims = vec![
        Dimension { value: Some(dimension::Value::DimParam(BATCH_DIM.into())) },
        Dimension { value: Some(dimension::Value::DimValue(width as i64)) },
    ];
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: FLOAT,
                shape: Some(TensorShapeProto { dim: dims }),
            })),
        }),
        doc_string: String::new(),
    }
}

fn node(op: &str, name: &str, inputs: &[&str], output: &str, attrs: Vec<AttributeProto>) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        name: name.into(),
        op_type: op.into(),
        attribute: attrs,
        domain: String::new(),
    }
}

fn int_attr(name: &str, v: i64) -> AttributeProto {
    AttributeProto { name: name.into(), i: Some(v), r#type: ATTR_INT, ..Default::default() }
}

/// Checks what [`MlpWeights::validate`] checks, and that every number is finite; names the first problem.
pub fn check_weights(w: &MlpWeights) -> Result<(), ExportError> {
    w.validate().map_err(ExportError::Weights)?;
    let mut named: Vec<(String, &[f32])> = Vec::new();
    for (i, l) in w.layers.iter().enumerate() {
        named.push((format!("layer {i} weight"), &l.weight));
        named.push((format!("layer {i} bias"), &l.bias));
    }
    for (n, v) in [("in_mean", &w.in_mean), ("in_std", &w.in_std), ("out_mean", &w.out_mean), ("out_std", &w.out_std)] {
        named.push((n.to_string(), v));
    }
    for (name, v) in named {
        if let Some(k) = v.iter().position(|x| !x.is_finite()) {
            return Err(ExportError::Weights(format!("{name}[{k}] is {} (not finite)", v[k])));
        }
    }
    Ok(())
}

/// The ONNX model of `w` with `metadata` as its `metadata_props`, as a [`ModelProto`].
pub fn model_proto(w: &MlpWeights, metadata: &[(String, String)]) -> Result<ModelProto, ExportError> {
    check_weights(w)?;
    check_metadata(metadata)?;
    let (mut init, mut nodes) = (Vec::new(), Vec::new());
    let out = if w.prior == Prior::None { OUTPUT_NAME } else { "y_network" };
    network_nodes(w, "", out, &mut init, &mut nodes);
    prior_nodes(w.prior, &mut init, &mut nodes);
    let sizes: Vec<String> =
        std::iter::once(w.inputs()).chain(w.layers.iter().map(|l| l.outputs)).map(|n| n.to_string()).collect();
    let doc = format!("MLP {} (ReLU), normalization inside the graph{}", sizes.join(" -> "), prior_doc(w.prior));
    Ok(graph_model(w, "mlp", doc, init, nodes, metadata))
}

/// The ONNX model of an ensemble: every member's network (its own normalization: members may be trained on
/// different splits) on the same input, the output the mean of theirs, plus the members' common prior
/// (`output = mean_k net_k(x) + prior(x)`, the mean of the members' predictions). Member `k`'s initializers and
/// nodes are named as a single model's with the prefix `member{k}.` ([`read_members`] reads them back). The
/// members must share their input and output widths and their prior; at least two.
pub fn ensemble_proto(members: &[MlpWeights], metadata: &[(String, String)]) -> Result<ModelProto, ExportError> {
    if members.len() < 2 {
        return Err(ExportError::Weights(format!("an ensemble needs at least 2 members, got {}", members.len())));
    }
    let w0 = &members[0];
    for (k, w) in members.iter().enumerate() {
        check_weights(w).map_err(|e| ExportError::Weights(format!("member {k}: {e}")))?;
        if (w.inputs(), w.outputs(), w.prior) != (w0.inputs(), w0.outputs(), w0.prior) {
            return Err(ExportError::Weights(format!(
                "member {k} is {} -> {} with prior {:?}, member 0 {} -> {} with prior {:?}: the members of an ensemble \
                 must share their inputs, outputs and prior",
                w.inputs(),
                w.outputs(),
                w.prior,
                w0.inputs(),
                w0.outputs(),
                w0.prior
            )));
        }
    }
    check_metadata(metadata)?;
    let (mut init, mut nodes) = (Vec::new(), Vec::new());
    let outs: Vec<String> = (0..members.len()).map(|k| format!("member{k}.y_network")).collect();
    for (k, w) in members.iter().enumerate() {
        network_nodes(w, &format!("member{k}."), &outs[k], &mut init, &mut nodes);
    }
    init.push(tensor(ENSEMBLE_SCALE, &[1], &[1.0 / members.len() as f32]));
    let refs: Vec<&str> = outs.iter().map(|s| s.as_str()).collect();
    nodes.push(node("Sum", "ensemble.sum", &refs, "ensemble.sum", vec![]));
    let out = if w0.prior == Prior::None { OUTPUT_NAME } else { "y_network" };
    nodes.push(node("Mul", ENSEMBLE_MEAN, &["ensemble.sum", ENSEMBLE_SCALE], out, vec![]));
    prior_nodes(w0.prior, &mut init, &mut nodes);
    let hidden: Vec<String> = w0.layers.iter().map(|l| l.outputs.to_string()).collect();
    let doc = format!(
        "mean of {} MLPs {} -> {} (ReLU), each with its normalization inside the graph{}",
        members.len(),
        w0.inputs(),
        hidden.join(" -> "),
        prior_doc(w0.prior)
    );
    Ok(graph_model(w0, "ensemble", doc, init, nodes, metadata))
}

/// The node that averages an ensemble's members (its presence marks an ensemble) and its constant.
const ENSEMBLE_MEAN: &str = "ensemble.mean";
const ENSEMBLE_SCALE: &str = "ensemble.one_over_members";

fn check_metadata(metadata: &[(String, String)]) -> Result<(), ExportError> {
    for (i, (k, _)) in metadata.iter().enumerate() {
        if metadata[..i].iter().any(|(k2, _)| k2 == k) {
            return Err(ExportError::DuplicateMetadata(k.clone()));
        }
    }
    Ok(())
}

/// One network's initializers and nodes, named with the prefix `p` (empty for a single model), from the graph
/// input to `out`: normalization, the layers, denormalization (no prior).
fn network_nodes(w: &MlpWeights, p: &str, out: &str, init: &mut Vec<TensorProto>, nodes: &mut Vec<NodeProto>) {
    let (ni, no) = (w.inputs(), w.outputs());
    let n = |s: &str| format!("{p}{s}");
    init.extend([
        tensor(&n("in_mean"), &[ni], &w.in_mean),
        tensor(&n("in_std"), &[ni], &w.in_std),
        tensor(&n("out_std"), &[no], &w.out_std),
        tensor(&n("out_mean"), &[no], &w.out_mean),
    ]);
    nodes.push(node("Sub", &n("normalize_sub"), &[INPUT_NAME, &n("in_mean")], &n("x_centered"), vec![]));
    nodes.push(node("Div", &n("normalize_div"), &[&n("x_centered"), &n("in_std")], &n("x_normalized"), vec![]));
    let mut h = n("x_normalized");
    let last = w.layers.len() - 1;
    for (i, l) in w.layers.iter().enumerate() {
        let (wn, bn) = (n(&format!("layer{i}.weight")), n(&format!("layer{i}.bias")));
        init.push(tensor(&wn, &[l.outputs, l.inputs], &l.weight));
        init.push(tensor(&bn, &[l.outputs], &l.bias));
        let y = if i == last { n("y_normalized") } else { n(&format!("layer{i}.linear")) };
        nodes.push(node("Gemm", &n(&format!("layer{i}.gemm")), &[&h, &wn, &bn], &y, vec![int_attr("transB", 1)]));
        h = if i == last {
            y
        } else {
            let a = n(&format!("layer{i}.relu"));
            nodes.push(node("Relu", &a, &[&y], &a, vec![]));
            a
        };
    }
    nodes.push(node("Mul", &n("denormalize_mul"), &[&h, &n("out_std")], &n("y_scaled"), vec![]));
    nodes.push(node("Add", &n("denormalize_add"), &[&n("y_scaled"), &n("out_mean")], out, vec![]));
}

/// `prior`'s nodes: `output = y_network + prior(input)` (nothing for [`Prior::None`], whose network writes the
/// output itself).
fn prior_nodes(prior: Prior, init: &mut Vec<TensorProto>, nodes: &mut Vec<NodeProto>) {
    if prior == Prior::None {
        return;
    }
    let mut p = unicycle_nodes(init, nodes);
    if prior == Prior::FadedUnicycle {
        p = fade_nodes(init, nodes, p);
    }
    nodes.push(node("Add", "prior_add", &["y_network", p], OUTPUT_NAME, vec![]));
}

fn prior_doc(prior: Prior) -> &'static str {
    match prior {
        Prior::None => "",
        Prior::Unicycle => ", plus the unicycle prior of the commanded controls",
        Prior::FadedUnicycle => ", plus the unicycle prior of the commanded controls, faded out with speed",
    }
}

fn graph_model(
    w: &MlpWeights,
    name: &str,
    doc: String,
    init: Vec<TensorProto>,
    nodes: Vec<NodeProto>,
    metadata: &[(String, String)],
) -> ModelProto {
    ModelProto {
        ir_version: IR_VERSION,
        producer_name: "fkd-learn".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: String::new(),
        model_version: 1,
        doc_string: doc,
        graph: Some(GraphProto {
            node: nodes,
            name: name.into(),
            initializer: init,
            doc_string: String::new(),
            input: vec![batch_input(INPUT_NAME, w.inputs())],
            output: vec![batch_input(OUTPUT_NAME, w.outputs())],
        }),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        metadata_props: metadata
            .iter()
            .map(|(k, v)| StringStringEntryProto { key: k.clone(), value: v.clone() })
            .collect(),
    }
}

/// The ONNX model of `w` as bytes (the content of a `.onnx` file).
pub fn export_onnx(w: &MlpWeights, metadata: &[(String, String)]) -> Result<Vec<u8>, ExportError> {
    Ok(model_proto(w, metadata)?.encode_to_vec())
}

/// [`export_onnx`] to a file (written to `<path>.tmp` first, then renamed: a reader never sees half a model).
pub fn write_onnx(path: impl AsRef<Path>, w: &MlpWeights, metadata: &[(String, String)]) -> Result<(), ExportError> {
    write_bytes(path.as_ref(), &export_onnx(w, metadata)?)
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), ExportError> {
    let io = |source| ExportError::Io { path: path.display().to_string(), source };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// The weights of an MLP this module wrote, read back from the ONNX bytes (the inverse of [`export_onnx`]):
/// the normalization and layer initializers by name, the prior from the graph (a `prior_add` node). `path`
/// only names the model in errors. For training on from a model (`fkd-train --init`). An ensemble
/// ([`ensemble_proto`]) is refused by name: [`read_members`] reads it.
pub fn read_weights(bytes: &[u8], path: &str) -> Result<MlpWeights, ExportError> {
    single(read_members(bytes, path)?, path)
}

/// The networks of a model this module wrote: one for a single MLP, the members in order for an ensemble
/// ([`ensemble_proto`]).
pub fn read_members(bytes: &[u8], path: &str) -> Result<Vec<MlpWeights>, ExportError> {
    members_of(&decode(bytes, path)?, path)
}

fn single(mut members: Vec<MlpWeights>, path: &str) -> Result<MlpWeights, ExportError> {
    if members.len() != 1 {
        return Err(ExportError::Read {
            path: path.to_string(),
            reason: format!(
                "it is an ensemble of {} networks (fkd-export --ensemble), and this takes one network: pass one of \
                 the members' models",
                members.len()
            ),
        });
    }
    Ok(members.remove(0))
}

/// [`read_weights`] of a file.
pub fn read_onnx(path: impl AsRef<Path>) -> Result<MlpWeights, ExportError> {
    Ok(read_onnx_with_metadata(path)?.0)
}

/// [`read_onnx`] and the model's metadata (`metadata_props`, in file order), e.g. to carry a model's description
/// over to a model made from it (`fkd-export --blend`).
pub fn read_onnx_with_metadata(path: impl AsRef<Path>) -> Result<(MlpWeights, Vec<(String, String)>), ExportError> {
    let display = path.as_ref().display().to_string();
    let (members, meta) = read_members_onnx(path)?;
    Ok((single(members, &display)?, meta))
}

/// [`read_members`] of a file, and its metadata (`metadata_props`, in file order).
pub fn read_members_onnx(path: impl AsRef<Path>) -> Result<(Vec<MlpWeights>, Vec<(String, String)>), ExportError> {
    let (file, path) = (path.as_ref(), path.as_ref().display().to_string());
    let bytes = std::fs::read(file).map_err(|e| ExportError::Read { path: path.clone(), reason: e.to_string() })?;
    let m = decode(&bytes, &path)?;
    let w = members_of(&m, &path)?;
    Ok((w, m.metadata_props.into_iter().map(|p| (p.key, p.value)).collect()))
}

fn decode(bytes: &[u8], path: &str) -> Result<ModelProto, ExportError> {
    ModelProto::decode(bytes)
        .map_err(|e| ExportError::Read { path: path.to_string(), reason: format!("not an ONNX model ({e})") })
}

fn members_of(m: &ModelProto, path: &str) -> Result<Vec<MlpWeights>, ExportError> {
    let g = m.graph.as_ref().ok_or_else(|| ExportError::Read { path: path.to_string(), reason: "no graph".into() })?;
    if !g.node.iter().any(|n| n.name == ENSEMBLE_MEAN) {
        return Ok(vec![weights_of(g, "", path)?]);
    }
    let mut members = Vec::new();
    while g.initializer.iter().any(|t| t.name == format!("member{}.in_mean", members.len())) {
        members.push(weights_of(g, &format!("member{}.", members.len()), path)?);
    }
    if members.len() < 2 {
        return Err(ExportError::Read {
            path: path.to_string(),
            reason: format!("an ensemble graph with {} member(s) (`member<k>.in_mean`)", members.len()),
        });
    }
    Ok(members)
}

/// The network whose initializers are named with the prefix `p`.
fn weights_of(g: &GraphProto, p: &str, path: &str) -> Result<MlpWeights, ExportError> {
    let err = |reason: String| ExportError::Read { path: path.to_string(), reason };
    let floats = |name: &str| -> Result<(Vec<usize>, Vec<f32>), ExportError> {
        let name = format!("{p}{name}");
        let t = g.initializer.iter().find(|t| t.name == name).ok_or_else(|| err(format!("no initializer `{name}`")))?;
        if t.data_type != FLOAT || t.raw_data.len() % 4 != 0 {
            return Err(err(format!("initializer `{name}` is not raw f32 data (data type {})", t.data_type)));
        }
        let v: Vec<f32> = t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let dims: Vec<usize> = t.dims.iter().map(|&d| d.max(0) as usize).collect();
        if dims.iter().product::<usize>() != v.len() {
            return Err(err(format!("initializer `{name}`: dims {dims:?} but {} values", v.len())));
        }
        Ok((dims, v))
    };
    let mut layers = Vec::new();
    while g.initializer.iter().any(|t| t.name == format!("{p}layer{}.weight", layers.len())) {
        let i = layers.len();
        let (dims, weight) = floats(&format!("layer{i}.weight"))?;
        let (_, bias) = floats(&format!("layer{i}.bias"))?;
        if dims.len() != 2 {
            return Err(err(format!("{p}layer{i}.weight has dims {dims:?}, expected [outputs, inputs]")));
        }
        layers.push(Dense { inputs: dims[1], outputs: dims[0], weight, bias });
    }
    let w = MlpWeights {
        layers,
        in_mean: floats("in_mean")?.1,
        in_std: floats("in_std")?.1,
        out_mean: floats("out_mean")?.1,
        out_std: floats("out_std")?.1,
        prior: match (g.node.iter().any(|n| n.name == "prior_add"), g.node.iter().any(|n| n.name == FADE_NODE)) {
            (false, _) => Prior::None,
            (true, false) => Prior::Unicycle,
            (true, true) => Prior::FadedUnicycle,
        },
    };
    w.validate().map_err(|e| err(format!("{p}{e}")))?;
    Ok(w)
}

/// The reference forward pass of an ensemble ([`ensemble_proto`]) on one row: the mean of the members'.
pub fn ensemble_forward(members: &[MlpWeights], x: &[f32]) -> Vec<f32> {
    let mut y = vec![0f32; members.first().map_or(0, |w| w.outputs())];
    for w in members {
        y.iter_mut().zip(w.forward(x)).for_each(|(a, b)| *a += b);
    }
    y.iter_mut().for_each(|a| *a /= members.len() as f32);
    y
}

/// [`ensemble_proto`] to a file (through `<path>.tmp`, like [`write_onnx`]).
pub fn write_ensemble_onnx(
    path: impl AsRef<Path>,
    members: &[MlpWeights],
    metadata: &[(String, String)],
) -> Result<(), ExportError> {
    write_bytes(path.as_ref(), &ensemble_proto(members, metadata)?.encode_to_vec())
}

/// One network as [`write_onnx`] writes it, several as their ensemble ([`write_ensemble_onnx`]).
pub fn write_members_onnx(
    path: impl AsRef<Path>,
    members: &[MlpWeights],
    metadata: &[(String, String)],
) -> Result<(), ExportError> {
    match members {
        [one] => write_onnx(path, one, metadata),
        _ => write_ensemble_onnx(path, members, metadata),
    }
}

/// The value of an ensemble's `ensemble` metadata key: its number of members and, where known, the models they
/// came from.
pub fn ensemble_metadata(members: usize, from: &[String]) -> String {
    let mut v = serde_json::json!({ "members": members });
    if !from.is_empty() {
        v["from"] = serde_json::json!(from);
    }
    v.to_string()
}

/// A seeded MLP with random weights (He-uniform) and random normalization, `sizes[0] -> ... -> sizes[last]`:
/// for tests and benchmarks of the export and the runtime.
pub fn random_mlp(sizes: &[usize], seed: u64) -> MlpWeights {
    use rand::{Rng, SeedableRng};
    assert!(sizes.len() >= 2, "random_mlp: at least an input and an output size");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let layers = sizes
        .windows(2)
        .map(|io| {
            let (inputs, outputs) = (io[0], io[1]);
            let a = (6.0 / inputs as f32).sqrt();
            Dense {
                inputs,
                outputs,
                weight: (0..inputs * outputs).map(|_| rng.random_range(-a..a)).collect(),
                bias: (0..outputs).map(|_| rng.random_range(-0.1..0.1)).collect(),
            }
        })
        .collect();
    let (ni, no) = (sizes[0], sizes[sizes.len() - 1]);
    let mut vals = |n: usize, lo: f32, hi: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..hi)).collect() };
    MlpWeights {
        layers,
        in_mean: vals(ni, -1.0, 1.0),
        in_std: vals(ni, 0.5, 2.0),
        out_mean: vals(no, -0.5, 0.5),
        out_std: vals(no, 0.1, 1.0),
        prior: Default::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> MlpWeights {
        MlpWeights {
            layers: vec![
                Dense { inputs: 2, outputs: 3, weight: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], bias: vec![0.1, 0.2, 0.3] },
                Dense { inputs: 3, outputs: 1, weight: vec![1.0, -1.0, 0.5], bias: vec![0.0] },
            ],
            in_mean: vec![0.0, 1.0],
            in_std: vec![1.0, 2.0],
            out_mean: vec![5.0],
            out_std: vec![3.0],
            prior: Default::default(),
        }
    }

    #[test]
    fn the_graph_is_sub_div_gemm_relu_gemm_mul_add() {
        let m = model_proto(&tiny(), &[("tau_s".into(), "0.05".into())]).unwrap();
        assert_eq!((m.ir_version, m.opset_import[0].version), (8, 17));
        let g = m.graph.as_ref().unwrap();
        let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, ["Sub", "Div", "Gemm", "Relu", "Gemm", "Mul", "Add"]);
        assert_eq!(g.node[0].input[0], "input");
        assert_eq!(g.node.last().unwrap().output[0], "output");
        for n in g.node.iter().filter(|n| n.op_type == "Gemm") {
            assert_eq!(n.attribute, vec![int_attr("transB", 1)]);
        }
        let w0 = g.initializer.iter().find(|t| t.name == "layer0.weight").unwrap();
        assert_eq!(w0.dims, [3, 2]);
        assert_eq!(&w0.raw_data[4..8], &2.0f32.to_le_bytes());
        let dims = match &g.input[0].r#type.as_ref().unwrap().value {
            Some(type_proto::Value::TensorType(t)) => t.shape.clone().unwrap().dim,
            None => panic!(),
        };
        assert_eq!(dims[0].value, Some(dimension::Value::DimParam("batch".into())));
        assert_eq!(dims[1].value, Some(dimension::Value::DimValue(2)));
        assert_eq!(m.metadata_props[0].key, "tau_s");
    }

    #[test]
    fn bytes_decode_back_to_the_same_model() {
        let md = [("a".to_string(), "1".to_string())];
        let bytes = export_onnx(&tiny(), &md).unwrap();
        assert_eq!(ModelProto::decode(bytes.as_slice()).unwrap(), model_proto(&tiny(), &md).unwrap());
        // ModelProto field 1 (ir_version, varint) comes first: 0x08 0x08.
        assert_eq!(&bytes[..2], &[0x08, 0x08]);
    }

    #[test]
    fn weights_read_back_from_the_bytes_with_their_prior() {
        for prior in [Prior::None, Prior::Unicycle, Prior::FadedUnicycle] {
            let mut w = random_mlp(&[80, 16, 16, 60], 3);
            w.prior = prior;
            let bytes = export_onnx(&w, &[]).unwrap();
            assert_eq!(read_weights(&bytes, "m.onnx").unwrap(), w);
        }
        let e = read_weights(b"not a model", "x.onnx").unwrap_err().to_string();
        assert!(e.contains("x.onnx") && e.contains("not an ONNX model"), "{e}");
        let mut m = model_proto(&tiny(), &[]).unwrap();
        m.graph.as_mut().unwrap().initializer.retain(|t| t.name != "in_std");
        let e = read_weights(&m.encode_to_vec(), "y.onnx").unwrap_err().to_string();
        assert!(e.contains("no initializer `in_std`"), "{e}");
    }

    #[test]
    fn bad_weights_and_metadata_are_named() {
        let mut w = tiny();
        w.layers[1].inputs = 4;
        let e = export_onnx(&w, &[]).unwrap_err().to_string();
        assert!(e.contains("layer 1"), "{e}");
        let mut w = tiny();
        w.layers[0].bias[2] = f32::NAN;
        let e = export_onnx(&w, &[]).unwrap_err().to_string();
        assert!(e.contains("layer 0 bias[2] is NaN"), "{e}");
        let mut w = tiny();
        w.out_std[0] = 0.0;
        let e = export_onnx(&w, &[]).unwrap_err().to_string();
        assert!(e.contains("standard deviation"), "{e}");
        let e = export_onnx(&tiny(), &[("k".into(), "1".into()), ("k".into(), "2".into())]).unwrap_err().to_string();
        assert!(e.contains("`k` is given twice"), "{e}");
        let e = export_onnx(&MlpWeights { layers: vec![], ..tiny() }, &[]).unwrap_err().to_string();
        assert!(e.contains("no layers"), "{e}");
    }

    #[test]
    fn write_onnx_names_the_path_it_cannot_write() {
        let e = write_onnx("/nonexistent-dir/m.onnx", &tiny(), &[]).unwrap_err().to_string();
        assert!(e.contains("/nonexistent-dir/m.onnx"), "{e}");
    }
}

/// The metadata that describes how a model was made, from a training summary (`summary.json` of
/// `fkd-train`): `training_data`, `training_config`, `training_seconds`, `validation` (JSON values), for the
/// FKD also its loss history's final values. Keys do not collide with the contract's.
pub fn training_metadata(summary: &serde_json::Value, model: &str) -> Vec<(String, String)> {
    let mut m = Vec::new();
    let mut put = |k: &str, v: Option<&serde_json::Value>| {
        if let Some(v) = v {
            m.push((k.to_string(), v.to_string()));
        }
    };
    put("training_data", summary.get("data"));
    put("dataset_config", summary.get("dataset_config"));
    put("training_config", summary.get("train_config"));
    put("training_seconds", summary.get(model).and_then(|s| s.get("seconds")));
    put("training_iterations", summary.get(model).and_then(|s| s.get("iterations")));
    put("final_train_loss", summary.get(model).and_then(|s| s.get("final_train_loss")));
    put("final_val_loss", summary.get(model).and_then(|s| s.get("final_val_loss")));
    if model == "fkd" {
        put("validation", summary.get("validation"));
    } else {
        put("validation_rmse_v", summary.get("ikd_val_rmse_v"));
        put("validation_rmse_omega", summary.get("ikd_val_rmse_omega"));
        put("candidates_val_loss", summary.get("ikd_candidates_val_loss"));
    }
    m
}

/// Writes `dir/fkd.onnx` and (when given) `dir/ikd.onnx` from trained weights: the contract metadata of each
/// plus [`training_metadata`] of `summary`. Returns the paths written.
pub fn export_trained(
    dir: &Path,
    fkd: &MlpWeights,
    ikd: Option<&MlpWeights>,
    summary: &serde_json::Value,
) -> Result<(std::path::PathBuf, Option<std::path::PathBuf>), ExportError> {
    export_trained_members(dir, std::slice::from_ref(fkd), ikd, summary)
}

/// [`export_trained`] of an FKD of one or more members: more than one is written as their ensemble
/// ([`ensemble_proto`]), with the metadata of one plus `ensemble` (the number of members).
pub fn export_trained_members(
    dir: &Path,
    fkds: &[MlpWeights],
    ikd: Option<&MlpWeights>,
    summary: &serde_json::Value,
) -> Result<(std::path::PathBuf, Option<std::path::PathBuf>), ExportError> {
    let fkd = fkds.first().ok_or_else(|| ExportError::Weights("no FKD to export".into()))?;
    let out = (dir.join("fkd.onnx"), dir.join("ikd.onnx"));
    // The layout follows from the network's input width (v1: 80, v2: 100 with the past controls).
    let layout = crate::features::FkdLayout::from_inputs(fkd.inputs()).ok_or_else(|| {
        ExportError::Weights(format!(
            "the FKD network takes {} inputs: no FKD layout has that many (v1: {}, v2: {})",
            fkd.inputs(),
            crate::features::FKD_IN,
            crate::features::FKD_IN_V2
        ))
    })?;
    let mut meta = crate::onnx_model::fkd_metadata_for(layout);
    meta.push(("prior".into(), fkd.prior.metadata().into()));
    meta.extend(training_metadata(summary, "fkd"));
    if fkds.len() > 1 {
        meta.push(("ensemble".into(), ensemble_metadata(fkds.len(), &[])));
    }
    write_members_onnx(&out.0, fkds, &meta)?;
    let Some(ikd) = ikd else { return Ok((out.0, None)) };
    let mut meta = crate::onnx_model::ikd_metadata();
    meta.extend(training_metadata(summary, "ikd"));
    write_onnx(&out.1, ikd, &meta)?;
    Ok((out.0, Some(out.1)))
}
