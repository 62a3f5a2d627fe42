//! A trained [`DriverNet`] as an ONNX file in the driver-model contract, and
//! back (for `--init` fine-tuning from a shipped model).
//!
//! The graph uses ONNX's own `LSTM` op (opset 17) with a symbolic batch
//! dimension — about 30 nodes — built from the protobuf types `onnx-ir`
//! re-exports (no protoc). Weight layout: `W[dirs, 4H, in]`,
//! `R[dirs, 4H, H]`, `B[dirs, 8H] = [Wb, Rb]`, gates i, o, f, c, which is
//! [`model::Lstm`]'s layout transposed.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use onnx_ir::{AttributeProto, AttributeType, GraphProto, Message, ModelProto, NodeProto, TensorProto, ValueInfoProto};

use super::model::{Dense, DriverNet, Lstm};

pub const OPSET: i64 = 17;
const FLOAT: i32 = 1;
const INT64: i32 = 7;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
}

fn floats(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap_or_default()
}

struct G {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
}

impl G {
    fn init_f(&mut self, name: &str, dims: &[usize], data: Vec<f32>) {
        let mut t = TensorProto::new();
        t.name = name.into();
        t.data_type = FLOAT;
        t.dims = dims.iter().map(|&d| d as i64).collect();
        t.float_data = data;
        self.inits.push(t);
    }
    fn init_i(&mut self, name: &str, data: Vec<i64>) {
        let mut t = TensorProto::new();
        t.name = name.into();
        t.data_type = INT64;
        t.dims = vec![data.len() as i64];
        t.int64_data = data;
        self.inits.push(t);
    }
    fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<AttributeProto>) {
        let mut n = NodeProto::new();
        n.op_type = op.into();
        n.name = format!("{op}_{}", self.nodes.len());
        n.input = inputs.iter().map(|s| s.to_string()).collect();
        n.output = outputs.iter().map(|s| s.to_string()).collect();
        n.attribute = attrs;
        self.nodes.push(n);
    }
    /// ONNX LSTM over `x` (T, N, d_in): one or two directions.
    fn lstm(&mut self, name: &str, x: &str, dirs: &[&Lstm], initial_h: Option<&str>) {
        let h = dirs[0].hidden;
        let d_in = dirs[0].w.dims()[0];
        let (mut w, mut r, mut b) = (Vec::new(), Vec::new(), Vec::new());
        for l in dirs {
            w.extend(floats(l.w.val().transpose()));
            r.extend(floats(l.r.val().transpose()));
            b.extend(l.b.val().into_data().try_to_vec::<f32>().unwrap_or_default());
            b.extend(std::iter::repeat_n(0f32, 4 * h));
        }
        let nd = dirs.len();
        self.init_f(&format!("{name}_W"), &[nd, 4 * h, d_in], w);
        self.init_f(&format!("{name}_R"), &[nd, 4 * h, h], r);
        self.init_f(&format!("{name}_B"), &[nd, 8 * h], b);
        let (wn, rn, bn) = (format!("{name}_W"), format!("{name}_R"), format!("{name}_B"));
        let mut inputs = vec![x, wn.as_str(), rn.as_str(), bn.as_str()];
        if let Some(h0) = initial_h {
            inputs.extend(["", h0]);
        }
        let attrs = vec![
            attr_i("hidden_size", h as i64),
            attr_s("direction", if nd == 2 { "bidirectional" } else { "forward" }),
        ];
        self.node("LSTM", &inputs, &[&format!("{name}_Y"), &format!("{name}_Yh")], attrs);
    }
    fn dense(&mut self, name: &str, d: &Dense) {
        let [i, o] = d.w.dims();
        self.init_f(&format!("{name}_W"), &[i, o], floats(d.w.val()));
        self.init_f(&format!("{name}_b"), &[o], d.b.val().into_data().try_to_vec::<f32>().unwrap_or_default());
    }
}

fn attr_i(name: &str, v: i64) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = AttributeType::INT.into();
    a.i = v;
    a
}
fn attr_s(name: &str, v: &str) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = AttributeType::STRING.into();
    a.s = v.as_bytes().to_vec().into();
    a
}
fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = AttributeType::INTS.into();
    a.ints = v.to_vec();
    a
}

fn io(name: &str, steps: usize, feat: usize) -> ValueInfoProto {
    let mut v = ValueInfoProto::new();
    v.name = name.into();
    let tt = v.type_.mut_or_insert_default().mut_tensor_type();
    tt.elem_type = FLOAT;
    let shape = tt.shape.mut_or_insert_default();
    shape.dim.push_default_like().set_dim_param("N".into());
    for d in [steps, feat] {
        let x = shape.dim.push_default_like();
        x.set_dim_value(d as i64);
    }
    v
}

/// `Vec::push(Default::default())` returning the new element (the element
/// types of nested protobuf messages are not nameable from here).
trait PushDefault<T> {
    fn push_default_like(&mut self) -> &mut T;
}
impl<T: Default> PushDefault<T> for Vec<T> {
    fn push_default_like(&mut self) -> &mut T {
        self.push(T::default());
        self.last_mut().unwrap()
    }
}

/// The ONNX model of `net` with `meta` (the `bev_batch.*` keys) for windows
/// of `past_steps` and `future_steps` rows.
pub fn to_onnx(net: &DriverNet, past_steps: usize, future_steps: usize, meta: &BTreeMap<String, String>) -> ModelProto {
    let n_road = net.n_road();
    let mut g = G { nodes: Vec::new(), inits: Vec::new() };
    g.node("Transpose", &["past"], &["past_t"], vec![attr_ints("perm", &[1, 0, 2])]);
    g.node("Transpose", &["future"], &["fut_t"], vec![attr_ints("perm", &[1, 0, 2])]);
    g.lstm("enc_p", "past_t", &[&net.enc_p_fw, &net.enc_p_bw], None);
    g.lstm("enc_f", "fut_t", &[&net.enc_f_fw, &net.enc_f_bw], None);
    g.init_i("flat", vec![0, -1]);
    for e in ["enc_p", "enc_f"] {
        g.node("Transpose", &[&format!("{e}_Yh")], &[&format!("{e}_hb")], vec![attr_ints("perm", &[1, 0, 2])]);
        g.node("Reshape", &[&format!("{e}_hb"), "flat"], &[&format!("{e}_h")], vec![]);
    }
    g.node("Concat", &["enc_p_h", "enc_f_h"], &["fused_in"], vec![attr_i("axis", 1)]);
    g.dense("fuse1", &net.fuse1);
    g.node("Gemm", &["fused_in", "fuse1_W", "fuse1_b"], &["fuse1_lin"], vec![]);
    g.node("Relu", &["fuse1_lin"], &["fuse1_out"], vec![]);
    g.dense("fuse2", &net.fuse2);
    g.node("Gemm", &["fuse1_out", "fuse2_W", "fuse2_b"], &["fuse2_lin"], vec![]);
    g.node("Tanh", &["fuse2_lin"], &["h_d"], vec![]);
    g.init_i("ax0", vec![0]);
    g.init_i("ax1", vec![1]);
    g.node("Unsqueeze", &["h_d", "ax0"], &["h_d0"], vec![]);
    g.init_i("fed_shape", vec![future_steps as i64, 1, 1]);
    g.node("Expand", &["h_d0", "fed_shape"], &["fed"], vec![]);
    g.node("Concat", &["fut_t", "fed"], &["dec_in"], vec![attr_i("axis", 2)]);
    g.lstm("dec", "dec_in", &[&net.dec], Some("h_d0"));
    g.node("Squeeze", &["dec_Y", "ax1"], &["dec_seq"], vec![]);
    g.lstm("post", "dec_seq", &[&net.post_fw, &net.post_bw], None);
    g.node("Transpose", &["post_Y"], &["post_b"], vec![attr_ints("perm", &[2, 0, 1, 3])]);
    g.init_i("seq_flat", vec![0, 0, -1]);
    g.node("Reshape", &["post_b", "seq_flat"], &["post_seq"], vec![]);
    g.dense("td", &net.td);
    g.node("MatMul", &["post_seq", "td_W"], &["td_out"], vec![]);
    g.node("Add", &["td_out", "td_b"], &["speed"], vec![]);

    let mut graph = GraphProto::new();
    graph.name = "bev_batch_driver".into();
    graph.node = g.nodes;
    graph.initializer = g.inits;
    graph.input = vec![io("past", past_steps, 2 + n_road), io("future", future_steps, n_road)];
    graph.output = vec![io("speed", future_steps, 1)];
    let mut m = ModelProto::new();
    m.ir_version = 8;
    m.producer_name = "bev-batch train".into();
    m.producer_version = env!("CARGO_PKG_VERSION").into();
    let op = m.opset_import.push_default_like();
    op.domain = String::new();
    op.version = OPSET;
    m.graph = Some(graph).into();
    for (k, v) in meta {
        let e = m.metadata_props.push_default_like();
        e.key = k.clone();
        e.value = v.clone();
    }
    m
}

pub fn write(path: &Path, m: &ModelProto) -> Result<(), ExportError> {
    let bytes = m.write_to_bytes().map_err(|e| ExportError::Format { path: path.display().to_string(), message: e.to_string() })?;
    crate::output::write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(&bytes).map_err(|e| crate::output::OutputError::Io { path: path.into(), source: e })
    })
    .map_err(|e| ExportError::Io { path: path.display().to_string(), message: e.to_string() })
}

/// The metadata of an ONNX file.
pub fn metadata(path: &Path) -> Result<BTreeMap<String, String>, ExportError> {
    let m = read_model(path)?;
    Ok(m.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect())
}

fn read_model(path: &Path) -> Result<ModelProto, ExportError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ExportError::Io { path: p.clone(), message: e.to_string() })?;
    ModelProto::parse_from_bytes(&bytes).map_err(|e| ExportError::Format { path: p, message: format!("not an ONNX model: {e}") })
}

/// Rebuild the network from a model written by [`to_onnx`] (weights only;
/// the caller checks the contract). A model of another architecture — an
/// analytic persona, say — is refused with the tensor it lacks.
pub fn from_onnx(path: &Path, device: &Device) -> Result<DriverNet, ExportError> {
    let m = read_model(path)?;
    let p = path.display().to_string();
    let bad = |message: String| ExportError::Format { path: p.clone(), message };
    let graph = m.graph.as_ref().ok_or_else(|| bad("no graph".into()))?;
    let mut t: BTreeMap<&str, (Vec<usize>, Vec<f32>)> = BTreeMap::new();
    for i in &graph.initializer {
        let data = if !i.float_data.is_empty() {
            i.float_data.clone()
        } else {
            i.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        };
        t.insert(i.name.as_str(), (i.dims.iter().map(|&d| d as usize).collect(), data));
    }
    let get = |name: &str| -> Result<&(Vec<usize>, Vec<f32>), ExportError> {
        t.get(name).ok_or_else(|| bad(format!("tensor `{name}` not found: not a model written by `bev-batch train`")))
    };
    let tensor2 = |dims: [usize; 2], data: Vec<f32>| Tensor::<2>::from_data(TensorData::new(data, dims), device);
    let lstm = |name: &str, dir: usize| -> Result<Lstm, ExportError> {
        let (wd, w) = get(&format!("{name}_W"))?;
        let (_, r) = get(&format!("{name}_R"))?;
        let (_, b) = get(&format!("{name}_B"))?;
        let (h4, d_in) = (wd[1], wd[2]);
        let h = h4 / 4;
        let ws = &w[dir * h4 * d_in..(dir + 1) * h4 * d_in];
        let rs = &r[dir * h4 * h..(dir + 1) * h4 * h];
        let bs = &b[dir * 8 * h..dir * 8 * h + 4 * h];
        let rb = &b[dir * 8 * h + 4 * h..(dir + 1) * 8 * h];
        let bias: Vec<f32> = bs.iter().zip(rb).map(|(a, b)| a + b).collect();
        Ok(Lstm {
            w: Param::from_tensor(tensor2([h4, d_in], ws.to_vec()).transpose()),
            r: Param::from_tensor(tensor2([h4, h], rs.to_vec()).transpose()),
            b: Param::from_tensor(Tensor::from_data(TensorData::new(bias, [h4]), device)),
            hidden: h,
        })
    };
    let dense = |name: &str| -> Result<Dense, ExportError> {
        let (wd, w) = get(&format!("{name}_W"))?;
        let (_, b) = get(&format!("{name}_b"))?;
        Ok(Dense {
            w: Param::from_tensor(tensor2([wd[0], wd[1]], w.clone())),
            b: Param::from_tensor(Tensor::from_data(TensorData::new(b.clone(), [wd[1]]), device)),
        })
    };
    let mut net = DriverNet::new(get("enc_f_W")?.0[2], device);
    net.enc_p_fw = lstm("enc_p", 0)?;
    net.enc_p_bw = lstm("enc_p", 1)?;
    net.enc_f_fw = lstm("enc_f", 0)?;
    net.enc_f_bw = lstm("enc_f", 1)?;
    net.fuse1 = dense("fuse1")?;
    net.fuse2 = dense("fuse2")?;
    net.dec = lstm("dec", 0)?;
    net.post_fw = lstm("post", 0)?;
    net.post_bw = lstm("post", 1)?;
    net.td = dense("td")?;
    Ok(net)
}
