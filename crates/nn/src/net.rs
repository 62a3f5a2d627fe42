//! The paper's driver network on the native kernels: forward for
//! inference, forward with a tape + backward for training.
//!
//! ```text
//! past (N, s_P+1, 2+n_r) ─ BiLSTM enc ─┐ final hidden states, both directions
//! future (N, s_F, n_r) ── BiLSTM enc ─┴─ concat 4·enc → fusion dense layers
//!     (ReLU + dropout …, last tanh, dec units) = h^D
//! encoders' final cell states ─ concat 4·enc → dense (tanh, dec units) = c^D
//!     (the cell-state path; without it the decoder's cell starts at zero)
//! decoder LSTM dec: initial state h^D (and c^D), fed [future ; h^D] (or
//!     future alone) → BiLSTM dec → time-distributed dense → speed (N, s_F, 1)
//! ```
//!
//! All parameters live in one flat vector (`DriverNet::p`) whose layout
//! [`Layout`] derives from the [`Arch`]; gradients and Adam moments use the
//! same layout, so the optimizer and checkpoints are flat loops and files.
//! The decoder's constant input h^D is projected once per window and added
//! to every step's gates instead of being repeated over the 100 steps.

use rayon::prelude::*;

use crate::kernels::{gemm, matmul, Mat, Packed};
use crate::lstm::{self, col_sums, Init, InitGrad, LstmRef};

/// Activation of a fusion layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Relu,
    Tanh,
}

/// The architecture family: the sizes and the two variants seen in the
/// models we run (`bev-batch train`'s two-layer fusion with h^D fed to the
/// decoder; the single-layer fusion with future-only decoder input).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Arch {
    pub n_road: usize,
    pub enc: usize,
    pub dec: usize,
    /// Fusion layers (units, activation); the last has `dec` units, tanh.
    pub fusion: Vec<(usize, Act)>,
    /// The decoder is fed [future ; h^D] (else future alone).
    pub feed_hd: bool,
    /// The paper's cell-state path: the decoder's cell starts at c^D, a
    /// dense tanh layer over the encoders' final cell states (else at zero).
    pub cell_path: bool,
}

impl Arch {
    /// The network `bev-batch train` makes (the paper's sizes).
    pub fn paper(n_road: usize) -> Arch {
        Arch { n_road, enc: 32, dec: 64, fusion: vec![(64, Act::Relu), (64, Act::Tanh)], feed_hd: true, cell_path: false }
    }
    /// [`Arch::paper`] with the cell-state path (c^D) on or off.
    pub fn with_cell_path(mut self, on: bool) -> Arch {
        self.cell_path = on;
        self
    }
    pub fn n_past(&self) -> usize {
        self.n_road + 2
    }
}

/// Offsets of one LSTM direction's tensors in the flat parameter vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LstmSlot {
    pub d_in: usize,
    pub h: usize,
    pub w: usize,
    pub r: usize,
    pub b: usize,
}

/// Offsets of a dense layer: `w` (d_in, d_out), `b` (d_out).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DenseSlot {
    pub d_in: usize,
    pub d_out: usize,
    pub w: usize,
    pub b: usize,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    pub enc_p: [LstmSlot; 2],
    pub enc_f: [LstmSlot; 2],
    pub fusion: Vec<DenseSlot>,
    pub dec: LstmSlot,
    pub post: [LstmSlot; 2],
    pub td: DenseSlot,
    /// The c^D layer (4·enc → dec), last in the vector so that a network
    /// without it has the same layout as before the path existed.
    pub cd: Option<DenseSlot>,
    pub len: usize,
}

impl Layout {
    pub fn new(a: &Arch) -> Layout {
        let mut at = 0usize;
        let mut lstm = |d_in: usize, h: usize| {
            let s = LstmSlot { d_in, h, w: at, r: at + d_in * 4 * h, b: at + (d_in + h) * 4 * h };
            at = s.b + 4 * h;
            s
        };
        let enc_p = [lstm(a.n_past(), a.enc), lstm(a.n_past(), a.enc)];
        let enc_f = [lstm(a.n_road, a.enc), lstm(a.n_road, a.enc)];
        let dec = lstm(a.n_road + if a.feed_hd { a.dec } else { 0 }, a.dec);
        let post = [lstm(a.dec, a.dec), lstm(a.dec, a.dec)];
        let mut dense = |d_in: usize, d_out: usize| {
            let s = DenseSlot { d_in, d_out, w: at, b: at + d_in * d_out };
            at = s.b + d_out;
            s
        };
        let mut fusion = Vec::new();
        let mut d_in = 4 * a.enc;
        for &(u, _) in &a.fusion {
            fusion.push(dense(d_in, u));
            d_in = u;
        }
        let td = dense(2 * a.dec, 1);
        let cd = a.cell_path.then(|| dense(4 * a.enc, a.dec));
        Layout { enc_p, enc_f, fusion, dec, post, td, cd, len: at }
    }
}

/// A network: its architecture, layout and parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct DriverNet {
    pub arch: Arch,
    pub layout: Layout,
    pub p: Vec<f32>,
}

/// Dropout after every fusion layer but the last (training only).
#[derive(Clone, Copy, Debug)]
pub struct Dropout {
    pub rate: f32,
    pub seed: u64,
}

fn lref<'a>(p: &'a [f32], s: &LstmSlot) -> LstmRef<'a> {
    let h4 = 4 * s.h;
    LstmRef { d_in: s.d_in, h: s.h, w: &p[s.w..s.r], r: &p[s.r..s.b], b: &p[s.b..s.b + h4] }
}

/// Everything the backward pass needs from the forward pass of one chunk.
pub struct Tape {
    n: usize,
    tp: usize,
    tf: usize,
    enc_p: [Dir; 2],
    enc_f: [Dir; 2],
    fused: Vec<f32>,
    /// Per fusion layer: its output after activation (and dropout), and the
    /// dropout scale per element (1 where none).
    fusion_out: Vec<Vec<f32>>,
    fusion_mask: Vec<Vec<f32>>,
    /// The encoders' final cell states (n, 4·enc) and c^D (n, dec), with the
    /// cell-state path (empty without).
    fused_c: Vec<f32>,
    cd: Vec<f32>,
    dec: Dir,
    post: [Dir; 2],
    pub out: Vec<f32>,
}

impl Drop for Dir {
    fn drop(&mut self) {
        for v in [&mut self.g, &mut self.c, &mut self.y] {
            give(std::mem::take(v));
        }
    }
}

/// Zeroed buffers from a per-thread free list: the tape's and the backward
/// pass's buffers are megabytes, and fresh allocations of that size are
/// fresh pages (a page fault per 4 KiB) on every step.
fn take(n: usize) -> Vec<f32> {
    let v = FREE.with(|f| {
        let mut f = f.borrow_mut();
        let i = f.iter().position(|v| v.capacity() >= n)?;
        Some(f.swap_remove(i))
    });
    match v {
        Some(mut v) => {
            v.clear();
            v.resize(n, 0.0);
            v
        }
        None => vec![0.0; n],
    }
}

/// Return a buffer to this thread's free list (at most 64 kept).
fn give(v: Vec<f32>) {
    if v.capacity() > 0 {
        FREE.with(|f| {
            let mut f = f.borrow_mut();
            if f.len() < 64 {
                f.push(v);
            }
        });
    }
}

thread_local! {
    static FREE: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One direction's recorded state: gates (activations), cells, hidden states.
struct Dir {
    g: Vec<f32>,
    c: Vec<f32>,
    y: Vec<f32>,
}

impl Dir {
    fn new(n: usize, t: usize, h: usize) -> Dir {
        Dir { g: take(n * t * 4 * h), c: take(n * t * h), y: take(n * t * h) }
    }
}

/// Steps whose gates are projected at once at inference (see
/// `lstm::forward_blocked`): one full 6-row register tile per window (8
/// left a 2-row tile per block; 12 and 24 were no faster in `cargo bench -p
/// bev-nn --bench lstm`). The bits do not depend on it.
const BLOCK: usize = 6;

/// Windows per inference task on the rayon pool: small enough that a task's
/// activations stay in the core's L2, large enough to amortise a step's
/// GEMM, and a multiple of the GEMM's 6-row tiles (24 beat 16 and 48 by
/// 3–5 % in `cargo bench -p bev-nn --bench lstm`). A window's result does not
/// depend on it (nor on the thread count).
pub const PREDICT_CHUNK: usize = 24;

/// One LSTM direction's input and recurrent weights, packed (when their
/// width allows).
type PackedLstm = (Option<Packed>, Option<Packed>);

/// Per-thread buffers of [`DriverNet::forward_infer`].
#[derive(Default)]
struct Workspace {
    g: Vec<f32>,
    c: Vec<f32>,
    y: Vec<f32>,
    dec: Vec<f32>,
    post_f: Vec<f32>,
    post_b: Vec<f32>,
    fused: Vec<f32>,
    fused_c: Vec<f32>,
    cd: Vec<f32>,
    z: Vec<Vec<f32>>,
    gh: Vec<f32>,
}

thread_local! {
    static WS: std::cell::RefCell<Workspace> = std::cell::RefCell::new(Workspace::default());
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// SplitMix64 finalizer: the dropout mask of (seed, window, element).
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl DriverNet {
    /// Glorot-uniform weights and forget-gate bias 1 (as Keras), seeded.
    pub fn init(arch: Arch, seed: u64) -> DriverNet {
        let layout = Layout::new(&arch);
        let mut p = vec![0f32; layout.len];
        let mut k = 0u64;
        let mut fill = |p: &mut [f32], fan_in: usize, fan_out: usize| {
            let lim = (6.0 / (fan_in + fan_out) as f64).sqrt();
            for v in p {
                k += 1;
                let u = (mix(seed ^ k.wrapping_mul(0x2545_F491_4F6C_DD1D)) >> 11) as f64 / (1u64 << 53) as f64;
                *v = ((2.0 * u - 1.0) * lim) as f32;
            }
        };
        let mut slots: Vec<LstmSlot> = layout.enc_p.to_vec();
        slots.extend(layout.enc_f);
        slots.push(layout.dec);
        slots.extend(layout.post);
        for s in &slots {
            let h4 = 4 * s.h;
            fill(&mut p[s.w..s.r], s.d_in, h4);
            fill(&mut p[s.r..s.b], s.h, h4);
            p[s.b + 2 * s.h..s.b + 3 * s.h].fill(1.0);
        }
        for d in layout.fusion.iter().chain([&layout.td]).chain(layout.cd.as_ref()) {
            fill(&mut p[d.w..d.b], d.d_in, d.d_out);
        }
        DriverNet { arch, layout, p }
    }

    /// Multiply-adds × 2 of one window, as the graph states them (the
    /// decoder's h^D input counted at every step, as ONNX runs it).
    pub fn flops_per_window(&self, tp: usize, tf: usize) -> f64 {
        let l = |s: &LstmSlot, t: usize| 2.0 * t as f64 * ((s.d_in + s.h) * 4 * s.h) as f64;
        let dense: f64 = self.layout.fusion.iter().chain(self.layout.cd.as_ref()).map(|d| 2.0 * (d.d_in * d.d_out) as f64).sum();
        2.0 * l(&self.layout.enc_p[0], tp)
            + 2.0 * l(&self.layout.enc_f[0], tf)
            + l(&self.layout.dec, tf)
            + 2.0 * l(&self.layout.post[0], tf)
            + dense
            + 2.0 * tf as f64 * self.layout.td.d_in as f64
    }

    /// Forward over one chunk of `n` windows (`past` (n, tp, n_past),
    /// `future` (n, tf, n_road), row-major); the tape keeps what backward
    /// needs. `dropout` applies only when given (training).
    pub fn forward_tape(&self, past: &[f32], future: &[f32], n: usize, tp: usize, tf: usize, dropout: Option<(Dropout, usize)>) -> Tape {
        let (a, l, p) = (&self.arch, &self.layout, &self.p[..]);
        let (np, nr, e, d) = (a.n_past(), a.n_road, a.enc, a.dec);
        let run = |slot: &LstmSlot, x: &[f32], ld: usize, k: usize, t: usize, init: Init, extra: Option<&[f32]>, rev: bool| {
            let w = lref(p, slot);
            let mut dir = Dir::new(n, t, slot.h);
            match extra {
                Some(gh) => lstm::project_from(&w, n, t, x, ld, k, gh, &mut dir.g),
                None => lstm::project(&w, n * t, x, 0, ld, k, &mut dir.g),
            }
            lstm::forward(&w, n, t, &mut dir.g, init.h0, init.c0, &mut dir.y, &mut dir.c, rev);
            dir
        };
        let none = Init::default();
        let enc_p = [run(&l.enc_p[0], past, np, np, tp, none, None, false), run(&l.enc_p[1], past, np, np, tp, none, None, true)];
        let enc_f = [run(&l.enc_f[0], future, nr, nr, tf, none, None, false), run(&l.enc_f[1], future, nr, nr, tf, none, None, true)];
        // Final states: forward at the last step, backward at the first.
        let mut fused = vec![0f32; n * 4 * e];
        for w in 0..n {
            let row = &mut fused[w * 4 * e..(w + 1) * 4 * e];
            row[..e].copy_from_slice(&enc_p[0].y[(w * tp + tp - 1) * e..(w * tp + tp) * e]);
            row[e..2 * e].copy_from_slice(&enc_p[1].y[w * tp * e..(w * tp + 1) * e]);
            row[2 * e..3 * e].copy_from_slice(&enc_f[0].y[(w * tf + tf - 1) * e..(w * tf + tf) * e]);
            row[3 * e..].copy_from_slice(&enc_f[1].y[w * tf * e..(w * tf + 1) * e]);
        }
        // Final cells (step-major: forward at step t−1, backward at step 0) → c^D.
        let (mut fused_c, mut cd) = (Vec::new(), Vec::new());
        if let Some(s) = &l.cd {
            fused_c = vec![0f32; n * 4 * e];
            for (j, (dir, t)) in [(&enc_p[0], tp), (&enc_p[1], tp), (&enc_f[0], tf), (&enc_f[1], tf)].into_iter().enumerate() {
                let step = if j % 2 == 0 { t - 1 } else { 0 };
                for w in 0..n {
                    fused_c[w * 4 * e + j * e..w * 4 * e + (j + 1) * e].copy_from_slice(&dir.c[(step * n + w) * e..(step * n + w + 1) * e]);
                }
            }
            cd = vec![0f32; n * d];
            dense(p, s, Act::Tanh, n, &fused_c, &mut cd);
        }
        let (mut fusion_out, mut fusion_mask) = (Vec::new(), Vec::new());
        let last = l.fusion.len() - 1;
        for (k, (s, &(_, act))) in l.fusion.iter().zip(&a.fusion).enumerate() {
            let x = if k == 0 { &fused } else { &fusion_out[k - 1] };
            let mut z = vec![0f32; n * s.d_out];
            dense(p, s, act, n, x, &mut z);
            let mut mask = Vec::new();
            if let (Some((dr, first)), true) = (dropout, k < last) {
                let keep = 1.0 - dr.rate;
                mask = vec![0f32; z.len()];
                for (i, (v, m)) in z.iter_mut().zip(&mut mask).enumerate() {
                    let (w, j) = (first + i / s.d_out, i % s.d_out);
                    let u = (mix(dr.seed ^ mix(((w as u64) << 20) ^ ((k as u64) << 16) ^ j as u64)) >> 40) as f32 / (1u64 << 24) as f32;
                    *m = if u < keep { 1.0 / keep } else { 0.0 };
                    *v *= *m;
                }
            }
            fusion_out.push(z);
            fusion_mask.push(mask);
        }
        let hd = &fusion_out[last];
        let gh = a.feed_hd.then(|| {
            let s = &l.dec;
            let mut gh = vec![0f32; n * 4 * d];
            matmul(n, 4 * d, d, &mut gh, 0, 4 * d, false, hd, Mat::rows(0, d), p, s.w + nr * 4 * d, 4 * d);
            gh
        });
        let dec_init = Init { h0: Some(hd), c0: l.cd.is_some().then_some(&cd[..]) };
        let dec = run(&l.dec, future, nr, nr, tf, dec_init, gh.as_deref(), false);
        let post = [run(&l.post[0], &dec.y, d, d, tf, none, None, false), run(&l.post[1], &dec.y, d, d, tf, none, None, true)];
        let td = &l.td;
        let mut out = vec![p[td.b]; n * tf];
        matmul(n * tf, 1, d, &mut out, 0, 1, true, &post[0].y, Mat::rows(0, d), p, td.w, 1);
        matmul(n * tf, 1, d, &mut out, 0, 1, true, &post[1].y, Mat::rows(0, d), p, td.w + d, 1);
        Tape { n, tp, tf, enc_p, enc_f, fused, fusion_out, fusion_mask, fused_c, cd, dec, post, out }
    }

    /// Outputs (n, tf) of `n` windows, in chunks of `chunk` windows run in
    /// parallel on the current rayon pool (at most 16 when `chunk` would give
    /// a thread fewer than four: batch 64 on 2 threads ran at 6 100 windows/s
    /// in tasks of 24, 5 400 in tasks of 12, 8 000 in tasks of 16). A
    /// window's output depends only on its own inputs (not on the batch or
    /// the thread count).
    pub fn predict(&self, past: &[f32], future: &[f32], n: usize, tp: usize, tf: usize, chunk: usize) -> Vec<f32> {
        let (np, nr) = (self.arch.n_past(), self.arch.n_road);
        let chunk = if n >= 4 * chunk * rayon::current_num_threads() { chunk } else { chunk.min(16) }.max(1);
        let packs = self.packed();
        let mut out = vec![0f32; n * tf];
        out.par_chunks_mut(chunk * tf).enumerate().for_each(|(c, o)| {
            let (a, b) = (c * chunk, ((c + 1) * chunk).min(n));
            WS.with(|ws| {
                let mut ws = ws.borrow_mut();
                self.forward_infer(&past[a * tp * np..b * tp * np], &future[a * tf * nr..b * tf * nr], b - a, tp, tf, &packs, &mut ws, o)
            })
        });
        out
    }

    /// The LSTM weights packed for the forward GEMM (per slot in the order
    /// enc_p, enc_f, dec, post; the decoder's W only for its road inputs).
    /// Packing all of them takes well under a millisecond, once per call.
    fn packed(&self) -> Vec<PackedLstm> {
        let (l, p, nr) = (&self.layout, &self.p, self.arch.n_road);
        let pack = |s: &LstmSlot, k: usize| {
            let h4 = 4 * s.h;
            (Packed::new(p, s.w, h4, k, h4), Packed::new(p, s.r, h4, s.h, h4))
        };
        let mut v: Vec<PackedLstm> = l.enc_p.iter().chain(&l.enc_f).map(|s| pack(s, s.d_in)).collect();
        v.push(pack(&l.dec, nr));
        v.extend(l.post.iter().map(|s| pack(s, s.d_in)));
        v
    }

    /// The inference forward of one chunk into `out` (n, tf): the same
    /// arithmetic as [`DriverNet::forward_tape`] (same bits), with the
    /// intermediate buffers taken from a per-thread workspace (no
    /// allocation once it has grown) and no tape.
    #[allow(clippy::too_many_arguments)]
    fn forward_infer(
        &self,
        past: &[f32],
        future: &[f32],
        n: usize,
        tp: usize,
        tf: usize,
        packs: &[PackedLstm],
        ws: &mut Workspace,
        out: &mut [f32],
    ) {
        let (a, l, p) = (&self.arch, &self.layout, &self.p[..]);
        let (np, nr, e, d) = (a.n_past(), a.n_road, a.enc, a.dec);
        let t_max = tp.max(tf);
        let h_max = e.max(d);
        grow(&mut ws.g, n * BLOCK * 4 * h_max);
        grow(&mut ws.c, 2 * n * h_max);
        grow(&mut ws.y, n * t_max * h_max);
        for v in [&mut ws.dec, &mut ws.post_f, &mut ws.post_b] {
            grow(v, n * tf * d);
        }
        grow(&mut ws.fused, n * 4 * e);
        grow(&mut ws.fused_c, n * 4 * e);
        grow(&mut ws.cd, n * d);
        grow(&mut ws.gh, n * 4 * d);
        let Workspace { g, c, y, dec, post_f, post_b, fused, fused_c, cd, z, gh } = ws;
        #[allow(clippy::too_many_arguments)]
        fn run(
            p: &[f32],
            slot: &LstmSlot,
            pk: &PackedLstm,
            n: usize,
            x: &[f32],
            k: usize,
            t: usize,
            init: Init,
            extra: Option<&[f32]>,
            rev: bool,
            g: &mut [f32],
            c: &mut [f32],
            y: &mut [f32],
        ) {
            let w = lref(p, slot);
            lstm::forward_blocked(
                &w,
                n,
                t,
                x,
                k,
                k,
                extra,
                init,
                &mut y[..n * t * slot.h],
                c,
                g,
                rev,
                BLOCK,
                (pk.0.as_ref(), pk.1.as_ref()),
            );
        }
        let none = Init::default();
        // Encoders: only their final states are kept.
        for (e_i, (slots, x, k, t, col)) in [(&l.enc_p, past, np, tp, 0), (&l.enc_f, future, nr, tf, 2)].into_iter().enumerate() {
            for (j, s) in slots.iter().enumerate() {
                run(p, s, &packs[2 * e_i + j], n, x, k, t, none, None, j == 1, g, c, y);
                let step = if j == 0 { t - 1 } else { 0 };
                // The last step's cells are in the ring's slot (t − 1) % 2.
                let ring = ((t - 1) % 2) * n * e;
                for w in 0..n {
                    let o = w * 4 * e + (col + j) * e;
                    fused[o..o + e].copy_from_slice(&y[(w * t + step) * e..(w * t + step + 1) * e]);
                    if l.cd.is_some() {
                        fused_c[o..o + e].copy_from_slice(&c[ring + w * e..ring + (w + 1) * e]);
                    }
                }
            }
        }
        let last = l.fusion.len() - 1;
        if z.len() < l.fusion.len() {
            z.resize_with(l.fusion.len(), Vec::new);
        }
        for (k, (s, &(_, act))) in l.fusion.iter().zip(&a.fusion).enumerate() {
            let (done, rest) = z.split_at_mut(k);
            let x: &[f32] = if k == 0 { &fused[..n * 4 * e] } else { &done[k - 1][..n * s.d_in] };
            grow(&mut rest[0], n * s.d_out);
            dense(p, s, act, n, x, &mut rest[0][..n * s.d_out]);
        }
        let hd = &z[last][..n * d];
        let gh = if a.feed_hd {
            let s = &l.dec;
            let gh = &mut gh[..n * 4 * d];
            matmul(n, 4 * d, d, gh, 0, 4 * d, false, hd, Mat::rows(0, d), p, s.w + nr * 4 * d, 4 * d);
            Some(&gh[..])
        } else {
            None
        };
        let c0 = match &l.cd {
            Some(s) => {
                dense(p, s, Act::Tanh, n, &fused_c[..n * 4 * e], &mut cd[..n * d]);
                Some(&cd[..n * d])
            }
            None => None,
        };
        let dec = &mut dec[..n * tf * d];
        run(p, &l.dec, &packs[4], n, future, nr, tf, Init { h0: Some(hd), c0 }, gh, false, g, c, dec);
        run(p, &l.post[0], &packs[5], n, dec, d, tf, none, None, false, g, c, &mut post_f[..n * tf * d]);
        run(p, &l.post[1], &packs[6], n, dec, d, tf, none, None, true, g, c, &mut post_b[..n * tf * d]);
        let td = &l.td;
        let out = &mut out[..n * tf];
        out.fill(p[td.b]);
        matmul(n * tf, 1, d, out, 0, 1, true, &post_f[..n * tf * d], Mat::rows(0, d), p, td.w, 1);
        matmul(n * tf, 1, d, out, 0, 1, true, &post_b[..n * tf * d], Mat::rows(0, d), p, td.w + d, 1);
    }

    /// Backward of one chunk given dL/dout (n, tf); adds the parameter
    /// gradients into `grad` (the layout of `p`).
    pub fn backward(&self, tape: &mut Tape, past: &[f32], future: &[f32], dout: &[f32], grad: &mut [f32]) {
        let (a, l, p) = (&self.arch, &self.layout, &self.p[..]);
        let (n, tp, tf) = (tape.n, tape.tp, tape.tf);
        let (np, nr, e, d) = (a.n_past(), a.n_road, a.enc, a.dec);
        let mut dc = take(n * d.max(e));
        // Time-distributed dense.
        let td = l.td;
        {
            let (gw, gb) = grad[td.w..td.b + 1].split_at_mut(td.b - td.w);
            gemm(d, 1, n * tf, gw, Mat::rows(0, 1), true, &tape.post[0].y, Mat::t(0, d), dout, Mat::rows(0, 1));
            gemm(d, 1, n * tf, &mut gw[d..], Mat::rows(0, 1), true, &tape.post[1].y, Mat::t(0, d), dout, Mat::rows(0, 1));
            gb[0] += dout.iter().sum::<f32>();
        }
        let mut dyf = take(n * tf * d);
        let mut dyb = take(n * tf * d);
        gemm(n * tf, d, 1, &mut dyf, Mat::rows(0, d), false, dout, Mat::rows(0, 1), &p[td.w..td.w + d], Mat::rows(0, d));
        gemm(n * tf, d, 1, &mut dyb, Mat::rows(0, d), false, dout, Mat::rows(0, 1), &p[td.w + d..td.b], Mat::rows(0, d));
        // Post BiLSTM → d(dec.y).
        let mut ddec = take(n * tf * d);
        for (k, dy) in [(0usize, &mut dyf), (1, &mut dyb)] {
            let s = l.post[k];
            let dir = &mut tape.post[k];
            let (gw, gr, gb) = split3(grad, &s);
            lstm::backward(
                &lref(p, &s),
                n,
                tf,
                &mut dir.g,
                &dir.c,
                &dir.y,
                Init::default(),
                dy,
                InitGrad::default(),
                None,
                gr,
                k == 1,
                &mut dc,
            );
            lstm::project_back(4 * d, n * tf, &tape.dec.y, 0, d, d, &dir.g, gw, gb);
            gemm(n * tf, d, 4 * d, &mut ddec, Mat::rows(0, d), true, &dir.g, Mat::rows(0, 4 * d), &p[s.w..s.r], Mat::t(0, 4 * d));
        }
        // Decoder, started from h^D (and fed it).
        let hd_i = l.fusion.len() - 1;
        let mut dhd = vec![0f32; n * d];
        let mut dcd = vec![0f32; if l.cd.is_some() { n * d } else { 0 }];
        {
            let s = l.dec;
            let (gw, gr, gb) = split3(grad, &s);
            let hd = &tape.fusion_out[hd_i];
            let cell_path = l.cd.is_some();
            lstm::backward(
                &lref(p, &s),
                n,
                tf,
                &mut tape.dec.g,
                &tape.dec.c,
                &tape.dec.y,
                Init { h0: Some(hd), c0: cell_path.then_some(&tape.cd[..]) },
                &mut ddec,
                InitGrad { dh0: Some(&mut dhd), dc0: cell_path.then_some(&mut dcd[..]) },
                None,
                gr,
                false,
                &mut dc,
            );
            lstm::project_back(4 * d, n * tf, future, 0, nr, nr, &tape.dec.g, gw, gb);
            if a.feed_hd {
                // The h^D input is the same at every step: Σ_t dG_t once.
                let mut sg = vec![0f32; n * 4 * d];
                for (acc, win) in sg.chunks_exact_mut(4 * d).zip(tape.dec.g.chunks_exact(tf * 4 * d)) {
                    col_sums(tf, 4 * d, win, acc);
                }
                gemm(d, 4 * d, n, &mut gw[nr * 4 * d..], Mat::rows(0, 4 * d), true, hd, Mat::t(0, d), &sg, Mat::rows(0, 4 * d));
                gemm(n, d, 4 * d, &mut dhd, Mat::rows(0, d), true, &sg, Mat::rows(0, 4 * d), &p[s.w + nr * 4 * d..s.r], Mat::t(0, 4 * d));
            }
        }
        // Fusion layers, last to first.
        let mut dz = dhd;
        for k in (0..l.fusion.len()).rev() {
            let s = l.fusion[k];
            let out = &tape.fusion_out[k];
            let mask = &tape.fusion_mask[k];
            match a.fusion[k].1 {
                Act::Tanh => dz.iter_mut().zip(out).for_each(|(g, y)| *g *= 1.0 - y * y),
                // out = relu(z)·m: the gradient passes where out > 0, scaled by m.
                Act::Relu => dz
                    .iter_mut()
                    .enumerate()
                    .for_each(|(i, g)| *g = if out[i] > 0.0 { *g * if mask.is_empty() { 1.0 } else { mask[i] } } else { 0.0 }),
            }
            let x = if k == 0 { &tape.fused } else { &tape.fusion_out[k - 1] };
            {
                let (gw, gb) = grad[s.w..s.b + s.d_out].split_at_mut(s.b - s.w);
                gemm(s.d_in, s.d_out, n, gw, Mat::rows(0, s.d_out), true, x, Mat::t(0, s.d_in), &dz, Mat::rows(0, s.d_out));
                col_sums(n, s.d_out, &dz, gb);
            }
            let mut dx = vec![0f32; n * s.d_in];
            gemm(n, s.d_in, s.d_out, &mut dx, Mat::rows(0, s.d_in), false, &dz, Mat::rows(0, s.d_out), &p[s.w..s.b], Mat::t(0, s.d_out));
            dz = dx;
        }
        // The c^D layer: dL/d(final encoder cells), (n, 4·enc).
        let dfused_c = l.cd.map(|s| {
            dcd.iter_mut().zip(&tape.cd).for_each(|(g, y)| *g *= 1.0 - y * y);
            let (gw, gb) = grad[s.w..s.b + s.d_out].split_at_mut(s.b - s.w);
            gemm(s.d_in, s.d_out, n, gw, Mat::rows(0, s.d_out), true, &tape.fused_c, Mat::t(0, s.d_in), &dcd, Mat::rows(0, s.d_out));
            col_sums(n, s.d_out, &dcd, gb);
            let mut dx = vec![0f32; n * s.d_in];
            gemm(n, s.d_in, s.d_out, &mut dx, Mat::rows(0, s.d_in), false, &dcd, Mat::rows(0, s.d_out), &p[s.w..s.b], Mat::t(0, s.d_out));
            dx
        });
        // Encoders: only their final states reach the fusion (and c^D).
        let dfused = dz;
        let mut dc_last = take(n * e);
        for (k, (slots, dirs, x, t, k_in)) in
            [(l.enc_p, &mut tape.enc_p, past, tp, np), (l.enc_f, &mut tape.enc_f, future, tf, nr)].into_iter().enumerate()
        {
            for (j, (s, dir)) in slots.iter().zip(dirs.iter_mut()).enumerate() {
                let mut dy = take(n * t * e);
                let col = (2 * k + j) * e;
                for w in 0..n {
                    let step = if j == 0 { t - 1 } else { 0 };
                    dy[(w * t + step) * e..(w * t + step + 1) * e].copy_from_slice(&dfused[w * 4 * e + col..w * 4 * e + col + e]);
                }
                if let Some(dfc) = &dfused_c {
                    for w in 0..n {
                        dc_last[w * e..(w + 1) * e].copy_from_slice(&dfc[w * 4 * e + col..w * 4 * e + col + e]);
                    }
                }
                let (gw, gr, gb) = split3(grad, s);
                let seed = dfused_c.is_some().then_some(&dc_last[..]);
                lstm::backward(
                    &lref(p, s),
                    n,
                    t,
                    &mut dir.g,
                    &dir.c,
                    &dir.y,
                    Init::default(),
                    &mut dy,
                    InitGrad::default(),
                    seed,
                    gr,
                    j == 1,
                    &mut dc,
                );
                lstm::project_back(4 * e, n * t, x, 0, k_in, k_in, &dir.g, gw, gb);
                give(dy);
            }
        }
        for v in [dc, dyf, dyb, ddec, dc_last] {
            give(v);
        }
    }
}

impl DriverNet {
    /// Mean squared error over a batch of `n` windows and its gradient: the
    /// batch is cut into sub-batches of `sub` windows whose forward +
    /// backward run in parallel on the current rayon pool; their gradients
    /// are added in sub-batch order, so the result does not depend on the
    /// thread count (only on `sub`).
    #[allow(clippy::too_many_arguments)]
    pub fn loss_and_grad(
        &self,
        past: &[f32],
        future: &[f32],
        target: &[f32],
        n: usize,
        tp: usize,
        tf: usize,
        dropout: Option<Dropout>,
        sub: usize,
    ) -> (f64, Vec<f32>) {
        let (np, nr) = (self.arch.n_past(), self.arch.n_road);
        let sub = sub.max(1);
        let parts: Vec<(f64, Vec<f32>)> = (0..n.div_ceil(sub))
            .into_par_iter()
            .map(|k| {
                let (lo, hi) = (k * sub, ((k + 1) * sub).min(n));
                let (p, f) = (&past[lo * tp * np..hi * tp * np], &future[lo * tf * nr..hi * tf * nr]);
                let mut tape = self.forward_tape(p, f, hi - lo, tp, tf, dropout.map(|d| (d, lo)));
                let (sum, dout) = mse_grad(&tape.out, &target[lo * tf..hi * tf], n * tf);
                let mut g = take(self.p.len());
                self.backward(&mut tape, p, f, &dout, &mut g);
                (sum, g)
            })
            .collect();
        let mut grad = vec![0f32; self.p.len()];
        let mut sum = 0.0;
        for (s, g) in parts {
            sum += s;
            grad.iter_mut().zip(&g).for_each(|(a, b)| *a += b);
            give(g);
        }
        (sum / (n * tf).max(1) as f64, grad)
    }
}

/// `out (n, d_out) = act(x (n, d_in) · W + b)`: one fusion layer (forward).
fn dense(p: &[f32], s: &DenseSlot, act: Act, n: usize, x: &[f32], out: &mut [f32]) {
    for row in out.chunks_exact_mut(s.d_out) {
        row.copy_from_slice(&p[s.b..s.b + s.d_out]);
    }
    matmul(n, s.d_out, s.d_in, out, 0, s.d_out, true, x, Mat::rows(0, s.d_in), p, s.w, s.d_out);
    match act {
        Act::Relu => out.iter_mut().for_each(|v| *v = v.max(0.0)),
        Act::Tanh => out.iter_mut().for_each(|v| *v = crate::kernels::tanh(*v)),
    }
}

/// The (w, r, b) gradient slices of one LSTM direction.
fn split3<'a>(grad: &'a mut [f32], s: &LstmSlot) -> (&'a mut [f32], &'a mut [f32], &'a mut [f32]) {
    let seg = &mut grad[s.w..s.b + 4 * s.h];
    let (w, rest) = seg.split_at_mut(s.r - s.w);
    let (r, b) = rest.split_at_mut(s.b - s.r);
    (w, r, b)
}

/// MSE over `n` windows' outputs, the per-element gradient scaled by
/// `1 / total` (the element count of the whole batch, so chunks add up).
pub fn mse_grad(out: &[f32], target: &[f32], total: usize) -> (f64, Vec<f32>) {
    let s = 2.0 / total as f32;
    let mut sum = 0f64;
    let g = out
        .iter()
        .zip(target)
        .map(|(o, t)| {
            let e = o - t;
            sum += (e as f64) * (e as f64);
            e * s
        })
        .collect();
    (sum, g)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs(n: usize, tp: usize, tf: usize, a: &Arch, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let r = |k: u64| ((mix(seed ^ k) >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0;
        let past = (0..n * tp * a.n_past()).map(|i| r(i as u64)).collect();
        let fut = (0..n * tf * a.n_road).map(|i| r(1 << 30 | i as u64)).collect();
        let tgt = (0..n * tf).map(|i| r(1 << 40 | i as u64)).collect();
        (past, fut, tgt)
    }

    fn loss(net: &DriverNet, past: &[f32], fut: &[f32], tgt: &[f32], n: usize, tp: usize, tf: usize) -> f64 {
        let t = net.forward_tape(past, fut, n, tp, tf, None);
        t.out.iter().zip(tgt).map(|(o, t)| ((o - t) as f64).powi(2)).sum::<f64>() / (n * tf) as f64
    }

    /// Every parameter's gradient against central differences of the loss
    /// (both variants of the family, with and without the cell-state path, a
    /// tiny network, no dropout).
    #[test]
    fn gradients_match_finite_differences() {
        for arch in [
            Arch { n_road: 3, enc: 3, dec: 4, fusion: vec![(5, Act::Relu), (4, Act::Tanh)], feed_hd: true, cell_path: false },
            Arch { n_road: 2, enc: 2, dec: 3, fusion: vec![(3, Act::Tanh)], feed_hd: false, cell_path: false },
            Arch { n_road: 3, enc: 3, dec: 4, fusion: vec![(5, Act::Relu), (4, Act::Tanh)], feed_hd: true, cell_path: true },
            Arch { n_road: 2, enc: 2, dec: 3, fusion: vec![(3, Act::Tanh)], feed_hd: false, cell_path: true },
        ] {
            let mut net = DriverNet::init(arch.clone(), 3);
            // Non-zero biases so that no ReLU sits at its kink.
            for (i, v) in net.p.iter_mut().enumerate() {
                *v += 0.05 * ((i % 7) as f32 - 3.0) / 3.0;
            }
            let (n, tp, tf) = (3, 4, 5);
            let (past, fut, tgt) = inputs(n, tp, tf, &arch, 9);
            let mut tape = net.forward_tape(&past, &fut, n, tp, tf, None);
            let (_, dout) = mse_grad(&tape.out, &tgt, n * tf);
            let mut grad = vec![0f32; net.p.len()];
            net.backward(&mut tape, &past, &fut, &dout, &mut grad);
            let mut worst = 0f64;
            #[allow(clippy::needless_range_loop)]
            for i in 0..net.p.len() {
                let p0 = net.p[i];
                let h = 1e-2f32;
                net.p[i] = p0 + h;
                let lp = loss(&net, &past, &fut, &tgt, n, tp, tf);
                net.p[i] = p0 - h;
                let lm = loss(&net, &past, &fut, &tgt, n, tp, tf);
                net.p[i] = p0;
                let fd = (lp - lm) / (2.0 * h as f64);
                let err = (fd - grad[i] as f64).abs() / (fd.abs().max(grad[i].abs() as f64) + 1e-3);
                worst = worst.max(err);
                assert!(err < 2e-2, "{arch:?}: parameter {i}: backward {} vs finite difference {fd}", grad[i]);
            }
            assert!(worst > 0.0);
            if let Some(cd) = net.layout.cd {
                // The path is live: the loss depends on c^D's weights.
                assert!(grad[cd.w..cd.b].iter().any(|g| g.abs() > 1e-6), "{arch:?}: no gradient reaches c^D");
            }
        }
    }

    #[test]
    fn outputs_do_not_depend_on_chunking_or_batch_position() {
        for cell_path in [false, true] {
            chunking_and_position(Arch::paper(4).with_cell_path(cell_path));
        }
    }

    fn chunking_and_position(arch: Arch) {
        let net = DriverNet::init(arch.clone(), 5);
        let (tp, tf) = (11, 13);
        let n = 37;
        let (past, fut, _) = inputs(n, tp, tf, &arch, 2);
        let whole = net.predict(&past, &fut, n, tp, tf, 64);
        assert_eq!(whole, net.forward_tape(&past, &fut, n, tp, tf, None).out, "inference and training forward give other bits");
        for chunk in [1, 5, 16] {
            assert_eq!(net.predict(&past, &fut, n, tp, tf, chunk), whole, "chunk {chunk}");
        }
        // Window 20 alone gives the same bits as inside the batch.
        let (np, nr) = (arch.n_past(), arch.n_road);
        let one = net.predict(&past[20 * tp * np..21 * tp * np], &fut[20 * tf * nr..21 * tf * nr], 1, tp, tf, 64);
        assert_eq!(one, whole[20 * tf..21 * tf]);
    }

    #[test]
    fn dropout_masks_depend_on_the_window_not_the_chunk() {
        let arch = Arch::paper(3);
        let net = DriverNet::init(arch.clone(), 5);
        let (n, tp, tf) = (6, 4, 5);
        let (past, fut, _) = inputs(n, tp, tf, &arch, 4);
        let d = Dropout { rate: 0.25, seed: 77 };
        let all = net.forward_tape(&past, &fut, n, tp, tf, Some((d, 10))).out;
        let (np, nr) = (arch.n_past(), arch.n_road);
        let tail = net.forward_tape(&past[3 * tp * np..], &fut[3 * tf * nr..], 3, tp, tf, Some((d, 13))).out;
        assert_eq!(&all[3 * tf..], &tail[..]);
        let plain = net.forward_tape(&past, &fut, n, tp, tf, None).out;
        assert_ne!(all, plain, "dropout changed nothing");
    }
}
