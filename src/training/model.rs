//! The paper's driver network in burn, written so that every weight has the
//! layout of the ONNX graph it is exported to (`export.rs`).
//!
//! past (N, s_P+1, 2+n_r) ─ BiLSTM 32 ─┐ final hidden states, both directions
//! future (N, s_F, n_r) ── BiLSTM 32 ─┴─ concat 128 → dense 2·u_e = 64 (ReLU,
//! dropout 0.25) → dense u_d = 64 (tanh) = h^D
//! decoder LSTM 64: initial state h^D, fed [future road features ; h^D] at
//! every step → BiLSTM 64 → time-distributed dense → speed (N, s_F, 1).
//!
//! The LSTM is our own (not `burn::nn::Lstm`): gates are computed with one
//! input matmul over all steps and one recurrent matmul per step, in ONNX's
//! gate order i, o, f, c, so export is a transpose and the autodiff graph
//! has a quarter of the nodes of a per-gate cell.

use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig, Initializer};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{s, Device, Tensor, TensorData};

/// Sizes of the paper's network.
pub const ENC_UNITS: usize = 32;
pub const DEC_UNITS: usize = 64;
pub const FUSION_UNITS: usize = 2 * ENC_UNITS;
pub const DROPOUT: f64 = 0.25;

/// One LSTM direction: `w` (d_in, 4H), `r` (H, 4H), `b` (4H), gates i, o, f, c.
#[derive(Module, Debug)]
pub struct Lstm {
    pub w: Param<Tensor<2>>,
    pub r: Param<Tensor<2>>,
    pub b: Param<Tensor<1>>,
    pub hidden: usize,
}

impl Lstm {
    /// Glorot-uniform input and recurrent weights, forget-gate bias 1 (as Keras).
    pub fn new(d_in: usize, hidden: usize, device: &Device) -> Lstm {
        let init = Initializer::XavierUniform { gain: 1.0 };
        let mut b = vec![0f32; 4 * hidden];
        b[2 * hidden..3 * hidden].fill(1.0);
        Lstm {
            w: init.init_with([d_in, 4 * hidden], Some(d_in), Some(4 * hidden), device),
            r: init.init_with([hidden, 4 * hidden], Some(hidden), Some(4 * hidden), device),
            b: Param::from_tensor(Tensor::from_data(TensorData::new(b, [4 * hidden]), device)),
            hidden,
        }
    }

    /// Run over `x` (N, T, d_in) forwards or backwards from state `h0`
    /// (zero when `None`; the cell starts at zero). Returns every step's
    /// hidden state in time order (N, T, H) and the last one computed (N, H).
    pub fn forward(&self, x: Tensor<3>, h0: Option<Tensor<2>>, reverse: bool) -> (Tensor<3>, Tensor<2>) {
        let [n, t, d] = x.dims();
        let h4 = 4 * self.hidden;
        let hd = self.hidden;
        let xw = x.reshape([n * t, d]).matmul(self.w.val()).reshape([n, t, h4]) + self.b.val().reshape([1, 1, h4]);
        let device = xw.device();
        let mut h = h0.unwrap_or_else(|| Tensor::zeros([n, hd], &device));
        let mut c = Tensor::<2>::zeros([n, hd], &device);
        let r = self.r.val();
        let mut outs: Vec<Option<Tensor<2>>> = vec![None; t];
        let steps: Vec<usize> = if reverse { (0..t).rev().collect() } else { (0..t).collect() };
        for k in steps {
            let g = xw.clone().slice(s![.., k..k + 1, ..]).reshape([n, h4]) + h.clone().matmul(r.clone());
            let i = sigmoid(g.clone().slice(s![.., 0..hd]));
            let o = sigmoid(g.clone().slice(s![.., hd..2 * hd]));
            let f = sigmoid(g.clone().slice(s![.., 2 * hd..3 * hd]));
            let cc = g.slice(s![.., 3 * hd..4 * hd]).tanh();
            c = f * c + i * cc;
            h = o * c.clone().tanh();
            outs[k] = Some(h.clone());
        }
        let seq: Vec<Tensor<3>> = outs.into_iter().map(|x| x.expect("every step ran").unsqueeze_dim(1)).collect();
        (Tensor::cat(seq, 1), h)
    }
}

/// A dense layer with weight (d_in, d_out), as ONNX Gemm/MatMul take it.
#[derive(Module, Debug)]
pub struct Dense {
    pub w: Param<Tensor<2>>,
    pub b: Param<Tensor<1>>,
}

impl Dense {
    pub fn new(d_in: usize, d_out: usize, device: &Device) -> Dense {
        let init = Initializer::XavierUniform { gain: 1.0 };
        Dense {
            w: init.init_with([d_in, d_out], Some(d_in), Some(d_out), device),
            b: Param::from_tensor(Tensor::zeros([d_out], device)),
        }
    }
    pub fn forward2(&self, x: Tensor<2>) -> Tensor<2> {
        let d = self.b.dims()[0];
        x.matmul(self.w.val()) + self.b.val().reshape([1, d])
    }
    pub fn forward3(&self, x: Tensor<3>) -> Tensor<3> {
        let [n, t, k] = x.dims();
        let d = self.b.dims()[0];
        self.forward2(x.reshape([n * t, k])).reshape([n, t, d])
    }
}

/// The whole network.
#[derive(Module, Debug)]
pub struct DriverNet {
    pub enc_p_fw: Lstm,
    pub enc_p_bw: Lstm,
    pub enc_f_fw: Lstm,
    pub enc_f_bw: Lstm,
    pub fuse1: Dense,
    pub fuse2: Dense,
    pub dropout: Dropout,
    pub dec: Lstm,
    pub post_fw: Lstm,
    pub post_bw: Lstm,
    pub td: Dense,
}

impl DriverNet {
    /// A freshly initialised network for `n_road` road features.
    pub fn new(n_road: usize, device: &Device) -> DriverNet {
        let n_past = 2 + n_road;
        DriverNet {
            enc_p_fw: Lstm::new(n_past, ENC_UNITS, device),
            enc_p_bw: Lstm::new(n_past, ENC_UNITS, device),
            enc_f_fw: Lstm::new(n_road, ENC_UNITS, device),
            enc_f_bw: Lstm::new(n_road, ENC_UNITS, device),
            fuse1: Dense::new(4 * ENC_UNITS, FUSION_UNITS, device),
            fuse2: Dense::new(FUSION_UNITS, DEC_UNITS, device),
            dropout: DropoutConfig::new(DROPOUT).init(),
            dec: Lstm::new(n_road + DEC_UNITS, DEC_UNITS, device),
            post_fw: Lstm::new(DEC_UNITS, DEC_UNITS, device),
            post_bw: Lstm::new(DEC_UNITS, DEC_UNITS, device),
            td: Dense::new(2 * DEC_UNITS, 1, device),
        }
    }

    pub fn n_road(&self) -> usize {
        self.enc_f_fw.w.dims()[0]
    }

    /// past (N, s_P+1, 2+n_r), future (N, s_F, n_r) → standardized speed (N, s_F, 1).
    pub fn forward(&self, past: Tensor<3>, future: Tensor<3>) -> Tensor<3> {
        let [_, t_f, _] = future.dims();
        let (_, pf) = self.enc_p_fw.forward(past.clone(), None, false);
        let (_, pb) = self.enc_p_bw.forward(past, None, true);
        let (_, ff) = self.enc_f_fw.forward(future.clone(), None, false);
        let (_, fb) = self.enc_f_bw.forward(future.clone(), None, true);
        let fused = Tensor::cat(vec![pf, pb, ff, fb], 1);
        let z = self.dropout.forward(relu(self.fuse1.forward2(fused)));
        let h_d = self.fuse2.forward2(z).tanh();
        let fed = h_d.clone().unsqueeze_dim::<3>(1).repeat_dim(1, t_f);
        let (dec, _) = self.dec.forward(Tensor::cat(vec![future, fed], 2), Some(h_d), false);
        let (qf, _) = self.post_fw.forward(dec.clone(), None, false);
        let (qb, _) = self.post_bw.forward(dec, None, true);
        self.td.forward3(Tensor::cat(vec![qf, qb], 2))
    }
}
