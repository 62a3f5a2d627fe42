//! A [`DriverNet`] as an ONNX graph and back.
//!
//! Export writes ONNX's own `LSTM` op (opset 17) with a symbolic batch
//! dimension, so ONNX Runtime — the reference — runs every model we write.
//! Weight layout there: `W[dirs, 4H, in]`, `R[dirs, 4H, H]`,
//! `B[dirs, 8H] = [Wb, Rb]`, gates i, o, f, c: our layout transposed.
//!
//! Import *recognises* the architecture: for each variant of the family it
//! builds the graph export would write and compares it with the file's node
//! by node — op types, attributes, integer constants, tensor shapes and the
//! wiring between nodes, ignoring value and node names — and only then reads
//! the weights from the initializers. Anything else (an analytic persona, a
//! graph with one extra node) is reported as not recognised, and the caller
//! runs it on ONNX Runtime instead.

use std::collections::{BTreeMap, HashMap};

use crate::net::{Act, Arch, DriverNet, LstmSlot};
use crate::proto::*;

pub const OPSET: i64 = 17;

struct G {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
}

fn attr_i(name: &str, v: i64) -> AttributeProto {
    AttributeProto { name: name.into(), i: v, r#type: ATTR_INT, ..Default::default() }
}
fn attr_s(name: &str, v: &str) -> AttributeProto {
    AttributeProto { name: name.into(), s: v.as_bytes().to_vec(), r#type: ATTR_STRING, ..Default::default() }
}
fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto { name: name.into(), ints: v.to_vec(), r#type: ATTR_INTS, ..Default::default() }
}

/// `m` (rows, cols) row-major, transposed.
fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; m.len()];
    for i in 0..rows {
        for j in 0..cols {
            t[j * rows + i] = m[i * cols + j];
        }
    }
    t
}

impl G {
    fn init_f(&mut self, name: &str, dims: &[usize], data: Vec<f32>) {
        self.inits.push(TensorProto {
            name: name.into(),
            data_type: FLOAT,
            dims: dims.iter().map(|&d| d as i64).collect(),
            float_data: data,
            ..Default::default()
        });
    }
    fn init_i(&mut self, name: &str, data: Vec<i64>) {
        self.inits.push(TensorProto {
            name: name.into(),
            data_type: INT64,
            dims: vec![data.len() as i64],
            int64_data: data,
            ..Default::default()
        });
    }
    fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attribute: Vec<AttributeProto>) {
        self.nodes.push(NodeProto {
            op_type: op.into(),
            name: format!("{op}_{}", self.nodes.len()),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute,
            domain: String::new(),
        });
    }
    /// An `LSTM` node; `initial` its initial (h, c) inputs, `yc` whether its
    /// final cell states are an output too (`{name}_Yc`).
    fn lstm(&mut self, name: &str, x: &str, p: &[f32], dirs: &[LstmSlot], initial: (Option<&str>, Option<&str>), yc: bool) {
        let (h, d_in) = (dirs[0].h, dirs[0].d_in);
        let (mut w, mut r, mut b) = (Vec::new(), Vec::new(), Vec::new());
        for s in dirs {
            w.extend(transpose(&p[s.w..s.r], d_in, 4 * h));
            r.extend(transpose(&p[s.r..s.b], h, 4 * h));
            b.extend_from_slice(&p[s.b..s.b + 4 * h]);
            b.extend(std::iter::repeat_n(0f32, 4 * h));
        }
        let nd = dirs.len();
        let (wn, rn, bn) = (format!("{name}_W"), format!("{name}_R"), format!("{name}_B"));
        self.init_f(&wn, &[nd, 4 * h, d_in], w);
        self.init_f(&rn, &[nd, 4 * h, h], r);
        self.init_f(&bn, &[nd, 8 * h], b);
        let mut inputs = vec![x, wn.as_str(), rn.as_str(), bn.as_str()];
        match initial {
            (Some(h0), Some(c0)) => inputs.extend(["", h0, c0]),
            (Some(h0), None) => inputs.extend(["", h0]),
            (None, Some(c0)) => inputs.extend(["", "", c0]),
            (None, None) => {}
        }
        let attrs = vec![attr_i("hidden_size", h as i64), attr_s("direction", if nd == 2 { "bidirectional" } else { "forward" })];
        let (y, yh, ycn) = (format!("{name}_Y"), format!("{name}_Yh"), format!("{name}_Yc"));
        let outputs: Vec<&str> = if yc { vec![&y, &yh, &ycn] } else { vec![&y, &yh] };
        self.node("LSTM", &inputs, &outputs, attrs);
    }
    fn dense(&mut self, name: &str, p: &[f32], w: usize, b: usize, d_in: usize, d_out: usize) {
        self.init_f(&format!("{name}_W"), &[d_in, d_out], p[w..b].to_vec());
        self.init_f(&format!("{name}_b"), &[d_out], p[b..b + d_out].to_vec());
    }
}

fn io(name: &str, dims: &[Option<usize>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| match d {
            Some(v) => Dimension { dim_value: Some(*v as i64), dim_param: None },
            None => Dimension { dim_value: None, dim_param: Some("N".into()) },
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto { tensor_type: Some(TypeProtoTensor { elem_type: FLOAT, shape: Some(TensorShapeProto { dim }) }) }),
    }
}

/// The graph of `net` for windows of `tp` past and `tf` future rows.
pub fn graph(net: &DriverNet, tp: usize, tf: usize) -> GraphProto {
    let (a, l, p) = (&net.arch, &net.layout, &net.p[..]);
    let mut g = G { nodes: Vec::new(), inits: Vec::new() };
    g.node("Transpose", &["past"], &["past_t"], vec![attr_ints("perm", &[1, 0, 2])]);
    g.node("Transpose", &["future"], &["fut_t"], vec![attr_ints("perm", &[1, 0, 2])]);
    let cell_path = l.cd.is_some();
    g.lstm("enc_p", "past_t", p, &l.enc_p, (None, None), cell_path);
    g.lstm("enc_f", "fut_t", p, &l.enc_f, (None, None), cell_path);
    g.init_i("flat", vec![0, -1]);
    for e in ["enc_p", "enc_f"] {
        g.node("Transpose", &[&format!("{e}_Yh")], &[&format!("{e}_hb")], vec![attr_ints("perm", &[1, 0, 2])]);
        g.node("Reshape", &[&format!("{e}_hb"), "flat"], &[&format!("{e}_h")], vec![]);
    }
    g.node("Concat", &["enc_p_h", "enc_f_h"], &["fused_in"], vec![attr_i("axis", 1)]);
    // The cell-state path: the encoders' final cells (same order) → c^D.
    if let Some(s) = &l.cd {
        for e in ["enc_p", "enc_f"] {
            g.node("Transpose", &[&format!("{e}_Yc")], &[&format!("{e}_cb")], vec![attr_ints("perm", &[1, 0, 2])]);
            g.node("Reshape", &[&format!("{e}_cb"), "flat"], &[&format!("{e}_c")], vec![]);
        }
        g.node("Concat", &["enc_p_c", "enc_f_c"], &["fused_c"], vec![attr_i("axis", 1)]);
        g.dense("fuse_c", p, s.w, s.b, s.d_in, s.d_out);
        g.node("Gemm", &["fused_c", "fuse_c_W", "fuse_c_b"], &["fuse_c_lin"], vec![]);
        g.node("Tanh", &["fuse_c_lin"], &["c_d"], vec![]);
    }
    let mut x = "fused_in".to_string();
    for (k, (s, &(_, act))) in l.fusion.iter().zip(&a.fusion).enumerate() {
        let name = format!("fuse{}", k + 1);
        g.dense(&name, p, s.w, s.b, s.d_in, s.d_out);
        let lin = format!("{name}_lin");
        g.node("Gemm", &[&x, &format!("{name}_W"), &format!("{name}_b")], &[&lin], vec![]);
        let out = if k + 1 == l.fusion.len() { "h_d".to_string() } else { format!("{name}_out") };
        g.node(if act == Act::Relu { "Relu" } else { "Tanh" }, &[&lin], &[&out], vec![]);
        x = out;
    }
    g.init_i("ax0", vec![0]);
    g.init_i("ax1", vec![1]);
    g.node("Unsqueeze", &["h_d", "ax0"], &["h_d0"], vec![]);
    if cell_path {
        g.node("Unsqueeze", &["c_d", "ax0"], &["c_d0"], vec![]);
    }
    let dec_in = if a.feed_hd {
        g.init_i("fed_shape", vec![tf as i64, 1, 1]);
        g.node("Expand", &["h_d0", "fed_shape"], &["fed"], vec![]);
        g.node("Concat", &["fut_t", "fed"], &["dec_in"], vec![attr_i("axis", 2)]);
        "dec_in"
    } else {
        "fut_t"
    };
    g.lstm("dec", dec_in, p, &[l.dec], (Some("h_d0"), cell_path.then_some("c_d0")), false);
    g.node("Squeeze", &["dec_Y", "ax1"], &["dec_seq"], vec![]);
    g.lstm("post", "dec_seq", p, &l.post, (None, None), false);
    g.node("Transpose", &["post_Y"], &["post_b"], vec![attr_ints("perm", &[2, 0, 1, 3])]);
    g.init_i("seq_flat", vec![0, 0, -1]);
    g.node("Reshape", &["post_b", "seq_flat"], &["post_seq"], vec![]);
    g.dense("td", p, l.td.w, l.td.b, l.td.d_in, 1);
    g.node("MatMul", &["post_seq", "td_W"], &["td_out"], vec![]);
    g.node("Add", &["td_out", "td_b"], &["speed"], vec![]);
    GraphProto {
        node: g.nodes,
        name: "bev_batch_driver".into(),
        initializer: g.inits,
        input: vec![io("past", &[None, Some(tp), Some(a.n_past())]), io("future", &[None, Some(tf), Some(a.n_road)])],
        output: vec![io("speed", &[None, Some(tf), Some(1)])],
    }
}

/// The whole model: graph, opset, producer and `meta` as metadata.
pub fn to_model(net: &DriverNet, tp: usize, tf: usize, meta: &BTreeMap<String, String>) -> ModelProto {
    ModelProto {
        ir_version: 8,
        producer_name: "bev-batch train".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph(net, tp, tf)),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        metadata_props: meta.iter().map(|(k, v)| StringStringEntryProto { key: k.clone(), value: v.clone() }).collect(),
    }
}

/// A recognised model: its network and the window it takes.
#[derive(Clone, Debug)]
pub struct Imported {
    pub net: DriverNet,
    pub past_steps: usize,
    pub future_steps: usize,
}

fn dims_of(v: &ValueInfoProto) -> Vec<Option<i64>> {
    v.r#type
        .as_ref()
        .and_then(|t| t.tensor_type.as_ref())
        .and_then(|t| t.shape.as_ref())
        .map(|s| s.dim.iter().map(|d| d.dim_value).collect())
        .unwrap_or_default()
}

/// An attribute's name, type and value, comparable.
type AttrKey = (String, i32, i64, Vec<u8>, Vec<i64>, u32);

fn attrs_key(a: &[AttributeProto]) -> Vec<AttrKey> {
    let mut k: Vec<_> = a.iter().map(|a| (a.name.clone(), a.r#type, a.i, a.s.clone(), a.ints.clone(), a.f.to_bits())).collect();
    k.sort();
    k
}

/// Compare `cand` with the template graph `tpl`, modulo names; on a match,
/// the candidate's initializer for each of the template's float tensors.
fn matches<'a>(tpl: &GraphProto, cand: &'a GraphProto) -> Result<HashMap<String, &'a TensorProto>, String> {
    if tpl.node.len() != cand.node.len() {
        return Err(format!("{} nodes, the architecture has {}", cand.node.len(), tpl.node.len()));
    }
    let t_init: HashMap<&str, &TensorProto> = tpl.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    let c_init: HashMap<&str, &TensorProto> = cand.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    let mut names: HashMap<String, String> = HashMap::new();
    for v in ["past", "future", ""] {
        names.insert(v.into(), v.into());
    }
    let mut weights = HashMap::new();
    for (i, (t, c)) in tpl.node.iter().zip(&cand.node).enumerate() {
        let at = || format!("node {i} ({})", c.op_type);
        if t.op_type != c.op_type || !c.domain.is_empty() {
            return Err(format!("{}: expected {}", at(), t.op_type));
        }
        if attrs_key(&t.attribute) != attrs_key(&c.attribute) {
            return Err(format!("{}: attributes differ", at()));
        }
        if t.input.len() != c.input.len() || t.output.len() != c.output.len() {
            return Err(format!("{}: inputs or outputs differ", at()));
        }
        for (ti, ci) in t.input.iter().zip(&c.input) {
            if let Some(tt) = t_init.get(ti.as_str()) {
                let ct = c_init.get(ci.as_str()).ok_or_else(|| format!("{}: `{ci}` is not a constant", at()))?;
                if tt.data_type != ct.data_type || tt.dims != ct.dims {
                    return Err(format!("{}: `{ci}` has shape {:?}, expected {:?}", at(), ct.dims, tt.dims));
                }
                if tt.data_type == INT64 && tt.int64s() != ct.int64s() {
                    return Err(format!("{}: `{ci}` is {:?}, expected {:?}", at(), ct.int64s(), tt.int64s()));
                }
                if tt.data_type == FLOAT {
                    weights.insert(ti.clone(), *ct);
                }
            } else if names.get(ti) != Some(ci) {
                return Err(format!("{}: input `{ci}` is wired differently", at()));
            }
        }
        for (to, co) in t.output.iter().zip(&c.output) {
            names.insert(to.clone(), co.clone());
        }
    }
    if cand.output.len() != 1 || names.get("speed") != Some(&cand.output[0].name) {
        return Err("the graph output is not the last node's".into());
    }
    Ok(weights)
}

/// The network of a model of the family, or why it is not one.
pub fn import(m: &ModelProto) -> Result<Imported, String> {
    let g = m.graph.as_ref().ok_or("no graph")?;
    let input = |name: &str| g.input.iter().find(|v| v.name == name).map(dims_of);
    let (Some(pd), Some(fd)) = (input("past"), input("future")) else {
        return Err("no `past` and `future` inputs".into());
    };
    let (Some(&Some(tp)), Some(&Some(np)), Some(&Some(tf)), Some(&Some(nr))) = (pd.get(1), pd.get(2), fd.get(1), fd.get(2)) else {
        return Err("the inputs' window sizes are not fixed".into());
    };
    let (tp, tf, n_road) = (tp as usize, tf as usize, nr as usize);
    if np as usize != n_road + 2 {
        return Err(format!("`past` has {np} features, expected 2 + {n_road}"));
    }
    let size = |name: &str, k: usize| -> Option<usize> {
        g.initializer.iter().find(|t| t.name == name).and_then(|t| t.dims.get(k)).map(|&d| d as usize)
    };
    // Sizes from the encoders' and decoder's recurrent weights when named
    // as we name them; else the paper's.
    let enc = size("enc_p_R", 2).unwrap_or(32);
    let dec = size("dec_R", 2).unwrap_or(64);
    let cell_path = g.initializer.iter().any(|t| t.name == "fuse_c_W");
    let variants = [
        Arch { n_road, enc, dec, fusion: vec![(2 * enc, Act::Relu), (dec, Act::Tanh)], feed_hd: true, cell_path },
        Arch { n_road, enc, dec, fusion: vec![(dec, Act::Tanh)], feed_hd: false, cell_path },
        Arch { n_road, enc, dec, fusion: vec![(dec, Act::Tanh)], feed_hd: true, cell_path },
        Arch { n_road, enc, dec, fusion: vec![(2 * enc, Act::Relu), (dec, Act::Tanh)], feed_hd: false, cell_path },
    ];
    let mut why = Vec::new();
    for arch in variants {
        let mut net = DriverNet::init(arch, 0);
        let tpl = graph(&net, tp, tf);
        match matches(&tpl, g) {
            Ok(w) => {
                read_weights(&mut net, &w)?;
                return Ok(Imported { net, past_steps: tp, future_steps: tf });
            }
            Err(e) => why.push(e),
        }
    }
    Err(format!("not the paper's architecture family ({})", why[0]))
}

fn read_weights(net: &mut DriverNet, w: &HashMap<String, &TensorProto>) -> Result<(), String> {
    let get = |name: &str| -> Result<Vec<f32>, String> {
        let t = w.get(name).ok_or_else(|| format!("tensor `{name}` missing"))?;
        let v = t.floats();
        let want: i64 = t.dims.iter().product();
        if v.len() as i64 != want {
            return Err(format!("tensor `{name}` has {} values for shape {:?}", v.len(), t.dims));
        }
        Ok(v)
    };
    let l = net.layout.clone();
    let p = &mut net.p;
    let mut lstm = |name: &str, slots: &[LstmSlot]| -> Result<(), String> {
        let (wv, rv, bv) = (get(&format!("{name}_W"))?, get(&format!("{name}_R"))?, get(&format!("{name}_B"))?);
        for (dir, s) in slots.iter().enumerate() {
            let (h4, d) = (4 * s.h, s.d_in);
            p[s.w..s.r].copy_from_slice(&transpose(&wv[dir * h4 * d..(dir + 1) * h4 * d], h4, d));
            p[s.r..s.b].copy_from_slice(&transpose(&rv[dir * h4 * s.h..(dir + 1) * h4 * s.h], h4, s.h));
            for k in 0..h4 {
                p[s.b + k] = bv[dir * 2 * h4 + k] + bv[dir * 2 * h4 + h4 + k];
            }
        }
        Ok(())
    };
    lstm("enc_p", &l.enc_p)?;
    lstm("enc_f", &l.enc_f)?;
    lstm("dec", &[l.dec])?;
    lstm("post", &l.post)?;
    for (k, s) in l.fusion.iter().enumerate() {
        let name = format!("fuse{}", k + 1);
        p[s.w..s.b].copy_from_slice(&get(&format!("{name}_W"))?);
        p[s.b..s.b + s.d_out].copy_from_slice(&get(&format!("{name}_b"))?);
    }
    p[l.td.w..l.td.b].copy_from_slice(&get("td_W")?);
    p[l.td.b] = get("td_b")?[0];
    if let Some(s) = l.cd {
        p[s.w..s.b].copy_from_slice(&get("fuse_c_W")?);
        p[s.b..s.b + s.d_out].copy_from_slice(&get("fuse_c_b")?);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn export_then_import_gives_the_same_network() {
        for arch in [
            Arch::paper(5),
            Arch::paper(5).with_cell_path(true),
            Arch { n_road: 3, enc: 4, dec: 6, fusion: vec![(6, Act::Tanh)], feed_hd: false, cell_path: false },
        ] {
            let net = DriverNet::init(arch, 11);
            let m = to_model(&net, 7, 9, &BTreeMap::new());
            let back = import(&decode(&encode(&m)).unwrap()).unwrap();
            assert_eq!(back.net.arch, net.arch);
            assert_eq!((back.past_steps, back.future_steps), (7, 9));
            for (a, b) in back.net.p.iter().zip(&net.p) {
                assert!((a - b).abs() <= 1e-7, "{a} vs {b}");
            }
        }
    }

    #[test]
    fn a_graph_with_one_node_changed_is_not_recognised() {
        let net = DriverNet::init(Arch::paper(4), 1);
        let mut m = to_model(&net, 5, 6, &BTreeMap::new());
        let g = m.graph.as_mut().unwrap();
        let k = g.node.iter().position(|n| n.op_type == "Relu").unwrap();
        g.node[k].op_type = "Sigmoid".into();
        let e = import(&m).unwrap_err();
        assert!(e.contains("not the paper's architecture family"), "{e}");
        // A changed constant (the Expand shape) is caught too.
        let mut m = to_model(&net, 5, 6, &BTreeMap::new());
        let g = m.graph.as_mut().unwrap();
        g.initializer.iter_mut().find(|t| t.name == "fed_shape").unwrap().int64_data = vec![3, 1, 1];
        assert!(import(&m).is_err());
    }
}
