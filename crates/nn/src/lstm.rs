//! One LSTM direction over a chunk of windows, forward and backward (BPTT).
//!
//! Layout (row-major, `n` windows × `t` steps): gates `g` (n, t, 4H) and
//! hidden states `y` (n, t, H) are window-major, like the inputs, so the
//! input projection of every step is one GEMM over all n·t rows and the
//! next layer reads `y` as it is; cell states `c` are step-major (t, n, H),
//! so a step reads the previous step's block while writing its own. Per
//! step the work is one recurrent GEMM (n × H · H × 4H, accumulated into
//! the projected gates) and one fused cell pass: no allocation in the loop.
//! Gate order is ONNX's: i, o, f, c.

use crate::kernels::{cell, cell_back, gemm, matmul, matmul_packed, row_major, Mat, Packed};

/// Weights of one direction: `w` (d_in, 4H), `r` (H, 4H), `b` (4H).
#[derive(Clone, Copy, Debug)]
pub struct LstmRef<'a> {
    pub d_in: usize,
    pub h: usize,
    pub w: &'a [f32],
    pub r: &'a [f32],
    pub b: &'a [f32],
}

/// Gradient buffers of one direction, same layout as [`LstmRef`].
pub struct LstmGrad<'a> {
    pub w: &'a mut [f32],
    pub r: &'a mut [f32],
    pub b: &'a mut [f32],
}

/// Step `s` of `t` in processing order → time index.
#[inline]
fn at(s: usize, t: usize, reverse: bool) -> usize {
    if reverse {
        t - 1 - s
    } else {
        s
    }
}

/// `g (rows, 4H) = x (rows, k; row stride x_ld) · w[0..k] + b`: the input
/// projection of every step at once (`k` ≤ d_in: the decoder's extra inputs
/// are added separately).
pub fn project(p: &LstmRef, rows: usize, x: &[f32], x_off: usize, x_ld: usize, k: usize, g: &mut [f32]) {
    let h4 = 4 * p.h;
    for row in g[..rows * h4].chunks_exact_mut(h4) {
        row.copy_from_slice(p.b);
    }
    times_w(p, rows, k, g, x, Mat::rows(x_off, x_ld));
}

/// `g (rows, 4H) += x · w[0..k]`, W packed first (see [`Packed`]: a 1 KiB
/// row stride aliases in L1) when 4H allows — the same bits either way.
fn times_w(p: &LstmRef, rows: usize, k: usize, g: &mut [f32], x: &[f32], xm: Mat) {
    let h4 = 4 * p.h;
    match Packed::new(p.w, 0, h4, k, h4) {
        Some(wp) if rows > 1 => matmul_packed(rows, g, 0, h4, true, None, x, xm, &wp),
        _ => matmul(rows, h4, k, g, 0, h4, true, x, xm, p.w, 0, h4),
    }
}

/// [`project`] for `n` windows of `t` steps whose gates start from the bias
/// plus a per-window row `extra` (n, 4H) — the decoder's constant input h^D
/// projected once — instead of the bias alone.
#[allow(clippy::too_many_arguments)]
pub fn project_from(p: &LstmRef, n: usize, t: usize, x: &[f32], x_ld: usize, k: usize, extra: &[f32], g: &mut [f32]) {
    let h4 = 4 * p.h;
    for (win, e) in g[..n * t * h4].chunks_exact_mut(t * h4).zip(extra.chunks_exact(h4)) {
        let (first, others) = win.split_at_mut(h4);
        first.iter_mut().zip(p.b).zip(e).for_each(|((s, b), x)| *s = b + x);
        for row in others.chunks_exact_mut(h4) {
            row.copy_from_slice(first);
        }
    }
    times_w(p, n * t, k, g, x, Mat::rows(0, x_ld));
}

/// Run the recurrence over projected gates `g` (n, t, 4H): `g` ends holding
/// the gate activations, `c` (t, n, H) the cell states, `y` (n, t, H) the
/// hidden states. `h0` and `c0` (n, H) are the initial hidden and cell
/// states (zero if `None`).
#[allow(clippy::too_many_arguments)]
pub fn forward(
    p: &LstmRef,
    n: usize,
    t: usize,
    g: &mut [f32],
    h0: Option<&[f32]>,
    c0: Option<&[f32]>,
    y: &mut [f32],
    c: &mut [f32],
    reverse: bool,
) {
    let (h, h4) = (p.h, 4 * p.h);
    // R packed once for all t steps (same bits as unpacked; see `Packed`).
    let rp = Packed::new(p.r, 0, h4, h, h4);
    let rec = |g: &mut [f32], a: &[f32], am: Mat, tt: usize| match &rp {
        Some(rp) => matmul_packed(n, g, tt * h4, t * h4, true, None, a, am, rp),
        None => matmul(n, h4, h, g, tt * h4, t * h4, true, a, am, p.r, 0, h4),
    };
    for s in 0..t {
        let tt = at(s, t, reverse);
        if s > 0 {
            let prev = at(s - 1, t, reverse);
            rec(g, y, Mat { off: prev * h, rs: (t * h) as isize, cs: 1 }, tt);
        } else if let Some(h0) = h0 {
            rec(g, h0, Mat::rows(0, h), tt);
        }
        let nh = n * h;
        let (c_prev, c_out): (Option<&[f32]>, &mut [f32]) = if s == 0 {
            (c0, &mut c[tt * nh..(tt + 1) * nh])
        } else {
            let prev = at(s - 1, t, reverse);
            if prev < tt {
                let (lo, hi) = c.split_at_mut(tt * nh);
                (Some(&lo[prev * nh..(prev + 1) * nh]), &mut hi[..nh])
            } else {
                let (lo, hi) = c.split_at_mut(prev * nh);
                (Some(&hi[..nh]), &mut lo[tt * nh..(tt + 1) * nh])
            }
        };
        cell(n, h, &mut g[tt * h4..], t * h4, c_prev, c_out, &mut y[tt * h..], t * h);
    }
}

/// Backward of [`forward`]: `g` holds the activations and ends holding the
/// pre-activation gradients dG (n, t, 4H); `dy` (n, t, H) holds dL/dy from
/// the layer above and gets the recurrent part added (it is scratch after).
/// Accumulates dR into `dr` and, with `init.h0`, dL/dh0 into `grad.dh0`
/// (with `init.c0`, dL/dc0 into `grad.dc0`). `dc_last` (n, H) is dL/dc of
/// the last step processed, when the cell state itself feeds a later layer
/// (the encoders' final cells do, through the c^D path). dW, db and dx
/// follow from dG by the caller (one GEMM each over all rows).
#[allow(clippy::too_many_arguments)]
pub fn backward(
    p: &LstmRef,
    n: usize,
    t: usize,
    g: &mut [f32],
    c: &[f32],
    y: &[f32],
    init: Init,
    dy: &mut [f32],
    grad: InitGrad,
    dc_last: Option<&[f32]>,
    dr: &mut [f32],
    reverse: bool,
    dc: &mut [f32],
) {
    let (h, h4, nh) = (p.h, 4 * p.h, n * p.h);
    let Init { h0, c0 } = init;
    let InitGrad { mut dh0, dc0 } = grad;
    match dc_last {
        Some(d) => dc[..nh].copy_from_slice(&d[..nh]),
        None => dc[..nh].fill(0.0),
    }
    // dL/dh_{t-1} += dG_t · Rᵀ every step: Rᵀ (4H, H) made row-major once,
    // not once per step.
    let rt = row_major(p.r, Mat::t(0, h4), h4, h);
    for s in (0..t).rev() {
        let tt = at(s, t, reverse);
        let c_prev = if s > 0 {
            let prev = at(s - 1, t, reverse);
            Some(&c[prev * nh..(prev + 1) * nh])
        } else {
            c0
        };
        cell_back(n, h, &mut g[tt * h4..], t * h4, &c[tt * nh..(tt + 1) * nh], c_prev, &dy[tt * h..], t * h, dc);
        let gv = Mat { off: tt * h4, rs: (t * h4) as isize, cs: 1 };
        if s > 0 {
            let prev = at(s - 1, t, reverse);
            gemm(n, h, h4, dy, Mat { off: prev * h, rs: (t * h) as isize, cs: 1 }, true, g, gv, &rt, Mat::rows(0, h));
        } else if let Some(d) = dh0.as_deref_mut() {
            gemm(n, h, h4, d, Mat::rows(0, h), true, g, gv, &rt, Mat::rows(0, h));
        }
    }
    // dR = Σ h_{t-1}ᵀ dG_t over every (window, step) at once: row (w, s) of
    // `prev` is the state step s of window w started from — the previous
    // step's y, or h0 (zero without one) at the first step — so one GEMM
    // over n·t rows replaces n small ones and the h0 term.
    let mut prev = vec![0f32; n * t * h];
    for w in 0..n {
        for s in 0..t {
            let tt = at(s, t, reverse);
            let row = &mut prev[(w * t + tt) * h..][..h];
            if s > 0 {
                row.copy_from_slice(&y[(w * t + at(s - 1, t, reverse)) * h..][..h]);
            } else if let Some(h0) = h0 {
                row.copy_from_slice(&h0[w * h..(w + 1) * h]);
            }
        }
    }
    gemm(h, h4, n * t, dr, Mat::rows(0, h4), true, &prev, Mat::t(0, h), g, Mat::rows(0, h4));
    // After the first step's cell pass, `dc` holds dL/dc0.
    if let Some(d) = dc0 {
        d[..nh].iter_mut().zip(&dc[..nh]).for_each(|(a, b)| *a += b);
    }
}

/// A direction's initial states (`None`: zero).
#[derive(Clone, Copy, Default)]
pub struct Init<'a> {
    pub h0: Option<&'a [f32]>,
    pub c0: Option<&'a [f32]>,
}

/// Where [`backward`] adds dL/dh0 and dL/dc0 (`None`: not wanted).
#[derive(Default)]
pub struct InitGrad<'a> {
    pub dh0: Option<&'a mut [f32]>,
    pub dc0: Option<&'a mut [f32]>,
}

/// `dw[0..k] += xᵀ · dG` and `db += Σ dG` over `rows` rows (the parameter
/// gradients of the input projection [`project`] made).
#[allow(clippy::too_many_arguments)]
pub fn project_back(h4: usize, rows: usize, x: &[f32], x_off: usize, x_ld: usize, k: usize, dg: &[f32], dw: &mut [f32], db: &mut [f32]) {
    gemm(k, h4, rows, dw, Mat::rows(0, h4), true, x, Mat::t(x_off, x_ld), dg, Mat::rows(0, h4));
    col_sums(rows, h4, dg, db);
}

/// `out[j] += Σ_r m[r][j]` for a row-major (rows, cols) matrix.
pub fn col_sums(rows: usize, cols: usize, m: &[f32], out: &mut [f32]) {
    for row in m[..rows * cols].chunks_exact(cols) {
        for (o, v) in out[..cols].iter_mut().zip(row) {
            *o += v;
        }
    }
}

/// Inference form of [`project`] + [`forward`] in one: the input projection
/// is done `block` steps at a time, just before the recurrence uses them, so
/// the gates in flight are n × block × 4H (in L2) instead of n × t × 4H, and
/// the cell states live in a two-step ring (after the last step, its cell
/// states are `ring[((t - 1) % 2) · nH ..][..nH]`). Same operations in the same
/// order as [`project_from`] then [`forward`] (same bits): per window the
/// block's gates start from the bias plus `extra` (the decoder's h^D part),
/// get x·W, then per step h·R and the cell.
#[allow(clippy::too_many_arguments)]
pub fn forward_blocked(
    p: &LstmRef,
    n: usize,
    t: usize,
    x: &[f32],
    x_ld: usize,
    k: usize,
    extra: Option<&[f32]>,
    init: Init,
    y: &mut [f32],
    ring: &mut [f32],
    gb: &mut [f32],
    reverse: bool,
    block: usize,
    packed: (Option<&Packed>, Option<&Packed>),
) {
    let (h, h4, nh) = (p.h, 4 * p.h, n * p.h);
    let Init { h0, c0 } = init;
    let block = block.max(1);
    let (wp, rp) = packed;
    let mut start_row = vec![0f32; if extra.is_some() { h4 } else { 0 }];
    let mut s0 = 0;
    while s0 < t {
        let s1 = (s0 + block).min(t);
        let len = s1 - s0;
        let lo = if reverse { t - s1 } else { s0 };
        for w in 0..n {
            let rows = &mut gb[w * block * h4..(w * block + len) * h4];
            let xm = Mat::rows((w * t + lo) * x_ld, x_ld);
            // The start value of window w's gates: the bias (+ its `extra`).
            let start: &[f32] = match extra {
                Some(e) => {
                    start_row.iter_mut().zip(p.b).zip(&e[w * h4..(w + 1) * h4]).for_each(|((s, b), x)| *s = b + x);
                    &start_row[..]
                }
                None => p.b,
            };
            match wp {
                // Tiles start from that row: the same value as copying it in first.
                Some(wp) => matmul_packed(len, rows, 0, h4, false, Some(start), x, xm, wp),
                None => {
                    for row in rows.chunks_exact_mut(h4) {
                        row.copy_from_slice(start);
                    }
                    matmul(len, h4, k, rows, 0, h4, true, x, xm, p.w, 0, h4)
                }
            }
        }
        for s in s0..s1 {
            let tt = at(s, t, reverse);
            let row = tt - lo;
            let rec = |gb: &mut [f32], a: &[f32], am: Mat| match rp {
                Some(rp) => matmul_packed(n, gb, row * h4, block * h4, true, None, a, am, rp),
                None => matmul(n, h4, h, gb, row * h4, block * h4, true, a, am, p.r, 0, h4),
            };
            if s > 0 {
                let prev = at(s - 1, t, reverse);
                rec(gb, y, Mat { off: prev * h, rs: (t * h) as isize, cs: 1 });
            } else if let Some(h0) = h0 {
                rec(gb, h0, Mat::rows(0, h));
            }
            let (a, b) = ring[..2 * nh].split_at_mut(nh);
            let (cur, prev) = if s % 2 == 0 { (a, b) } else { (b, a) };
            let c_prev = if s > 0 { Some(&*prev) } else { c0 };
            cell(n, h, &mut gb[row * h4..], block * h4, c_prev, cur, &mut y[tt * h..], t * h);
        }
        s0 = s1;
    }
}
