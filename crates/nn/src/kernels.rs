//! The two primitives everything else is built from: a strided f32 GEMM
//! (single-threaded per call: parallelism is over windows, one rayon task
//! per chunk) and the fused LSTM cell (gate nonlinearities, cell and hidden
//! update in one pass over a step's gates, in cache).
//!
//! On AVX-512 the cell and the GEMM are written with intrinsics; elsewhere
//! the cell and the forward GEMM are plain loops (autovectorised where the
//! compiler can) and the backward GEMM is the `gemm` crate's AVX2 tiles.
//! The nonlinearities use our own `exp` (Cody–Waite reduction, degree-6
//! polynomial in fused multiply-adds, relative error ~1e-7); on AVX-512 the
//! reciprocal in sigmoid and tanh is the 14-bit estimate refined by one
//! Newton step instead of a division (a division is most of their cost).
//! Results are deterministic on a machine — they depend on neither the
//! thread count nor where a window sits in a batch — and agree across
//! instruction sets within an ulp or two.

use std::sync::OnceLock;

/// `C (m×n) = A (m×k) · B (k×n) (+ C when `acc`)`, each matrix given by a
/// pointer offset into its slice and (row, column) strides in elements.
#[derive(Clone, Copy, Debug)]
pub struct Mat {
    pub off: usize,
    pub rs: isize,
    pub cs: isize,
}

impl Mat {
    /// A row-major matrix with `ld` elements between rows.
    pub const fn rows(off: usize, ld: usize) -> Mat {
        Mat { off, rs: ld as isize, cs: 1 }
    }
    /// The transpose of a row-major matrix with leading dimension `ld`.
    pub const fn t(off: usize, ld: usize) -> Mat {
        Mat { off, rs: 1, cs: ld as isize }
    }
}

/// Largest element touched by a (r × c) view.
fn extent(m: Mat, r: usize, c: usize) -> usize {
    if r == 0 || c == 0 {
        return m.off;
    }
    m.off + (r - 1) * m.rs as usize + (c - 1) * m.cs as usize
}

/// `c[cm] (=|+=) a[am] · b[bm]`, bounds-checked against the slices (a bad
/// view panics here, never reads out of bounds): the backward pass's GEMM.
/// On AVX-512 it runs on [`matmul`]'s tiles — A may have any strides; a B
/// that is not row-major (a transposed weight) is first copied row-major,
/// k·n moves against m·k·n multiply-adds; C must be row-major (`cs` 1), as
/// every gradient buffer is. Elsewhere it is the `gemm` crate, whose AVX2
/// tiles beat [`matmul`]'s scalar fallback. Not the `gemm` crate on AVX-512:
/// its build here has AVX2 tiles only, and it packs B on every call — the
/// recurrent backward calls it once per step with the same R — so a third
/// of training time went to packing and half-width FMAs (docs/driver-training.md, "Speed").
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, n: usize, k: usize, c: &mut [f32], cm: Mat, acc: bool, a: &[f32], am: Mat, b: &[f32], bm: Mat) {
    if m == 0 || n == 0 {
        return;
    }
    assert_eq!(cm.cs, 1, "gemm: C must be row-major");
    assert!(cm.rs >= 0 && am.rs >= 0 && am.cs >= 0 && bm.rs >= 0 && bm.cs >= 0, "gemm: negative stride");
    assert!(extent(cm, m, n) < c.len(), "gemm: C view out of bounds");
    if k > 0 {
        assert!(extent(am, m, k) < a.len(), "gemm: A view out of bounds");
        assert!(extent(bm, k, n) < b.len(), "gemm: B view out of bounds");
    }
    let c_rs = cm.rs as usize;
    if isa() == Isa::Avx512 || k == 0 {
        if bm.cs == 1 || k == 0 {
            return matmul(m, n, k, c, cm.off, c_rs, acc, a, am, b, bm.off, bm.rs as usize);
        }
        let bt = row_major(b, bm, k, n);
        return matmul(m, n, k, c, cm.off, c_rs, acc, a, am, &bt, 0, n);
    }
    // SAFETY: every element the views address is inside its slice (checked
    // above), `c` is borrowed mutably and so aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr().add(cm.off),
            cm.cs,
            cm.rs,
            acc,
            a.as_ptr().add(am.off),
            am.cs,
            am.rs,
            b.as_ptr().add(bm.off),
            bm.cs,
            bm.rs,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// The (r × c) view `m` of `x`, copied row-major.
pub fn row_major(x: &[f32], m: Mat, r: usize, c: usize) -> Vec<f32> {
    let (rs, cs) = (m.rs as usize, m.cs as usize);
    let mut out = Vec::with_capacity(r * c);
    for i in 0..r {
        out.extend((0..c).map(|j| x[m.off + i * rs + j * cs]));
    }
    out
}

/// `C (m×n) (=|+=) A (m×k) · B (k×n)` for the forward pass, with a fixed
/// reduction order: every element is its start value (C's, or 0) followed
/// by one fused multiply-add per k in increasing k. Its bits therefore do
/// not depend on m, on the row's position or on the tile it falls in —
/// which makes a window's prediction independent of the batch it is in, a
/// property the `gemm` crate (the non-AVX-512 fallback of [`gemm`]) does not
/// promise (its small-m paths reorder).
/// A has any strides; B is row-major (`b_ld`), C row-major (`c_rs`).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    m: usize,
    n: usize,
    k: usize,
    c: &mut [f32],
    c_off: usize,
    c_rs: usize,
    acc: bool,
    a: &[f32],
    am: Mat,
    b: &[f32],
    b_off: usize,
    b_ld: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(c_off + (m - 1) * c_rs + n <= c.len(), "matmul: C view out of bounds");
    assert!(k == 0 || extent(am, m, k) < a.len(), "matmul: A view out of bounds");
    assert!(k == 0 || b_off + (k - 1) * b_ld + n <= b.len(), "matmul: B view out of bounds");
    Mm::new(m, n, k, (c_off, c_rs, acc), a, am, (b, b_off, b_ld)).run(c);
}

/// Columns per slab of a [`Packed`] matrix (the tile width).
pub const SLAB: usize = 64;

/// A constant B (k × n, n a multiple of [`SLAB`]) stored slab by slab: each
/// 64-column slab is k rows of 64 contiguous floats. A row-major B whose row
/// length is a multiple of 1 KiB puts a slab's rows 4 KiB-aliased in L1 (a
/// quarter of the sets hold all of it); packed, a slab is 16 KiB of
/// consecutive lines and stays in L1 across every row tile.
#[derive(Clone, Debug, PartialEq)]
pub struct Packed {
    pub k: usize,
    pub n: usize,
    pub data: Vec<f32>,
}

impl Packed {
    /// Pack rows `b[b_off + kk·b_ld ..][..n]`, kk < k; `None` if n is not a
    /// multiple of [`SLAB`].
    pub fn new(b: &[f32], b_off: usize, b_ld: usize, k: usize, n: usize) -> Option<Packed> {
        if n == 0 || !n.is_multiple_of(SLAB) {
            return None;
        }
        let mut data = Vec::with_capacity(k * n);
        for s in 0..n / SLAB {
            for kk in 0..k {
                data.extend_from_slice(&b[b_off + kk * b_ld + s * SLAB..][..SLAB]);
            }
        }
        Some(Packed { k, n, data })
    }
}

/// [`matmul`] with a packed B: the same operations in the same order (the
/// same bits), B read slab by slab. With `init`, every row of C starts from
/// that row (a bias) instead of from C (`acc`) or 0.
#[allow(clippy::too_many_arguments)]
pub fn matmul_packed(m: usize, c: &mut [f32], c_off: usize, c_rs: usize, acc: bool, init: Option<&[f32]>, a: &[f32], am: Mat, b: &Packed) {
    let (n, k) = (b.n, b.k);
    if m == 0 || n == 0 {
        return;
    }
    assert!(c_off + (m - 1) * c_rs + n <= c.len(), "matmul: C view out of bounds");
    assert!(k == 0 || extent(am, m, k) < a.len(), "matmul: A view out of bounds");
    assert_eq!(b.data.len(), k * n, "matmul: packed B of the wrong size");
    assert!(init.is_none_or(|r| r.len() >= n), "matmul: init row shorter than C's");
    Mm { packed: true, init, ..Mm::new(m, n, k, (c_off, c_rs, acc), a, am, (&b.data, 0, SLAB)) }.run(c);
}

/// A checked [`matmul`] problem (C is passed beside it, mutably).
struct Mm<'a> {
    m: usize,
    n: usize,
    k: usize,
    c_off: usize,
    c_rs: usize,
    acc: bool,
    a: &'a [f32],
    aoff: usize,
    ars: usize,
    acs: usize,
    b: &'a [f32],
    b_off: usize,
    b_ld: usize,
    /// B is [`Packed`] (slab-major, `b_ld` = [`SLAB`]).
    packed: bool,
    /// Every row of C starts from this row (length n) instead of C or 0.
    init: Option<&'a [f32]>,
}

impl<'a> Mm<'a> {
    /// A problem with a row-major B: C's (offset, row stride, accumulate),
    /// A and its view, B's (slice, offset, row stride).
    fn new(m: usize, n: usize, k: usize, c: (usize, usize, bool), a: &'a [f32], am: Mat, b: (&'a [f32], usize, usize)) -> Mm<'a> {
        let ((c_off, c_rs, acc), (b, b_off, b_ld)) = (c, b);
        Mm {
            m,
            n,
            k,
            c_off,
            c_rs,
            acc,
            a,
            aoff: am.off,
            ars: am.rs as usize,
            acs: am.cs as usize,
            b,
            b_off,
            b_ld,
            packed: false,
            init: None,
        }
    }

    fn run(&self, c: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        match isa() {
            // SAFETY: the CPU has AVX-512F; the views were bounds-checked by the caller.
            Isa::Avx512 => return unsafe { mm512::matmul(c, self) },
            // No AVX2 tiles yet: the reference order, compiled with FMA. Without
            // it `mul_add` is a software `fmaf` call, some 50× slower (an AVX2
            // machine then spent minutes on what takes seconds).
            // SAFETY: the CPU has AVX2 and FMA.
            Isa::Avx2 => return unsafe { self.edge_fma(c, 0..self.m, 0..self.n) },
            Isa::Base => {}
        }
        self.edge(c, 0..self.m, 0..self.n);
    }

    /// [`Mm::edge`] compiled with FMA (the same `mul_add`s, so the same bits).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn edge_fma(&self, c: &mut [f32], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) {
        self.edge_body(c, rows, cols)
    }

    /// Where B's element (kk, j) is.
    #[inline(always)]
    fn b_at(&self, kk: usize, j: usize) -> usize {
        if self.packed {
            self.b_off + (j / SLAB) * self.k * SLAB + kk * SLAB + j % SLAB
        } else {
            self.b_off + kk * self.b_ld + j
        }
    }

    /// Rows × columns element by element: the reference order (the vector
    /// tiles do the same `mul_add`s, so the bits agree).
    fn edge(&self, c: &mut [f32], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) {
        self.edge_body(c, rows, cols)
    }

    /// The body of [`Mm::edge`], inlined into callers compiled with FMA (so
    /// `mul_add` is one instruction, not a libm call). Rows go 8 at a time:
    /// eight independent accumulation chains (a column of one, as the time-
    /// distributed output is, would otherwise wait on each FMA's latency).
    #[inline(always)]
    fn edge_body(&self, c: &mut [f32], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) {
        let a = |r: usize, kk: usize| self.a[self.aoff + r * self.ars + kk * self.acs];
        let mut r = rows.start;
        while r + 8 <= rows.end {
            for j in cols.clone() {
                let mut x = [0f32; 8];
                if let Some(row) = self.init {
                    x = [row[j]; 8];
                } else if self.acc {
                    for (q, x) in x.iter_mut().enumerate() {
                        *x = c[self.c_off + (r + q) * self.c_rs + j];
                    }
                }
                for kk in 0..self.k {
                    let bv = self.b[self.b_at(kk, j)];
                    for (q, x) in x.iter_mut().enumerate() {
                        *x = a(r + q, kk).mul_add(bv, *x);
                    }
                }
                for (q, x) in x.iter().enumerate() {
                    c[self.c_off + (r + q) * self.c_rs + j] = *x;
                }
            }
            r += 8;
        }
        for r in r..rows.end {
            for j in cols.clone() {
                let ci = self.c_off + r * self.c_rs + j;
                let mut x = match self.init {
                    Some(row) => row[j],
                    None if self.acc => c[ci],
                    None => 0.0,
                };
                for kk in 0..self.k {
                    x = a(r, kk).mul_add(self.b[self.b_at(kk, j)], x);
                }
                c[ci] = x;
            }
        }
    }
}

/// The AVX-512 [`matmul`]: register tiles of up to 6 rows × 64 columns
/// (24 accumulators: per k, 4 loads of B and 6 broadcasts of A feed 24
/// FMAs; 4 rows gave 16 FMAs for 8 loads), one `vfmadd` per (row, column,
/// k) in increasing k.
#[cfg(target_arch = "x86_64")]
mod mm512 {
    use super::{Mm, SLAB};
    /// Rows per register tile.
    const TR: usize = 6;
    use std::arch::x86_64::*;

    /// One tile: rows `R`, 16·`V` columns, at `c`/`a`/`b` (already offset).
    #[inline]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const V: usize>(
        k: usize,
        c: *mut f32,
        c_rs: usize,
        init: *const f32,
        init_rs: usize,
        a: *const f32,
        ars: usize,
        acs: usize,
        b: *const f32,
        b_ld: usize,
    ) {
        // SAFETY (whole body): the caller passes pointers whose R rows × 16V
        // columns (C), R × k (A) and k × 16V (B) are in bounds.
        unsafe {
            // Start values: C itself (accumulate), one row for all (a bias), or 0.
            let mut t = [[_mm512_setzero_ps(); V]; R];
            if !init.is_null() {
                for (r, tr) in t.iter_mut().enumerate() {
                    for (v, x) in tr.iter_mut().enumerate() {
                        *x = _mm512_loadu_ps(init.add(r * init_rs + 16 * v));
                    }
                }
            }
            for kk in 0..k {
                let bp = b.add(kk * b_ld);
                let mut bv = [_mm512_setzero_ps(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(bp.add(16 * v));
                }
                for (r, tr) in t.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(*a.add(r * ars + kk * acs));
                    for (x, bb) in tr.iter_mut().zip(&bv) {
                        *x = _mm512_fmadd_ps(av, *bb, *x);
                    }
                }
            }
            for (r, tr) in t.iter().enumerate() {
                for (v, x) in tr.iter().enumerate() {
                    _mm512_storeu_ps(c.add(r * c_rs + 16 * v), *x);
                }
            }
        }
    }

    /// # Safety
    /// The CPU has AVX-512F and `mm`'s views are in bounds of `c`, `a`, `b`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn matmul(c: &mut [f32], mm: &Mm) {
        let (cp, ap, bp) = (c.as_mut_ptr(), mm.a.as_ptr(), mm.b.as_ptr());
        // Column slabs outside, row tiles inside: a slab of B (k × 64) stays
        // in L1 while every row tile uses it.
        let mut j0 = 0;
        while j0 + 16 <= mm.n {
            let v = if j0 + SLAB <= mm.n { 4 } else { 1 };
            let mut i0 = 0;
            while i0 < mm.m {
                let rows = TR.min(mm.m - i0);
                // SAFETY: i0 + rows <= m and j0 + 16·v <= n: the tile is in the views.
                unsafe {
                    let cc = cp.add(mm.c_off + i0 * mm.c_rs + j0);
                    let aa = ap.add(mm.aoff + i0 * mm.ars);
                    let bb = bp.add(mm.b_at(0, j0));
                    let (k, c_rs, ars, acs, b_ld) = (mm.k, mm.c_rs, mm.ars, mm.acs, mm.b_ld);
                    let (ip, irs) = match mm.init {
                        Some(row) => (row.as_ptr().add(j0), 0),
                        None if mm.acc => (cc as *const f32, c_rs),
                        None => (std::ptr::null(), 0),
                    };
                    macro_rules! go {
                        ($v:literal) => {
                            match rows {
                                6 => tile::<6, $v>(k, cc, c_rs, ip, irs, aa, ars, acs, bb, b_ld),
                                5 => tile::<5, $v>(k, cc, c_rs, ip, irs, aa, ars, acs, bb, b_ld),
                                4 => tile::<4, $v>(k, cc, c_rs, ip, irs, aa, ars, acs, bb, b_ld),
                                3 => tile::<3, $v>(k, cc, c_rs, ip, irs, aa, ars, acs, bb, b_ld),
                                2 => tile::<2, $v>(k, cc, c_rs, ip, irs, aa, ars, acs, bb, b_ld),
                                _ => tile::<1, $v>(k, cc, c_rs, ip, irs, aa, ars, acs, bb, b_ld),
                            }
                        };
                    }
                    if v == 4 {
                        go!(4)
                    } else {
                        go!(1)
                    }
                }
                i0 += TR;
            }
            j0 += 16 * v;
        }
        // The last columns (fewer than 16), with hardware FMA.
        mm.edge_body(c, 0..mm.m, j0..mm.n);
    }
}

// ---------------------------------------------------------------- math --

/// e^x for x in about [-87, 88]; inputs are clamped there (the callers only
/// need the saturated ends of sigmoid and tanh to be right).
#[inline(always)]
fn exp(x: f32) -> f32 {
    // Clamps written so that a NaN passes through (as in the vector code).
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    exp_in_range(x)
}

/// The round-to-nearest constant: adding 1.5·2^23 leaves n = round(x·log2 e)
/// in the low mantissa bits, branch- and call-free so that it vectorises.
const MAGIC: f32 = 12_582_912.0;
/// ln 2 split in two (Cody–Waite): HI has few mantissa bits, so n·HI is exact.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// e^r ≈ 1 + r·(C1 + C2 r + C3 r² + C4 r³ + C5 r⁴) on |r| ≤ ln2/2: a
/// near-minimax fit of the relative error (1.5e-7 in f32, about an ulp),
/// one FMA fewer than the degree-6 Taylor polynomial it replaces.
const EXP_C: [f32; 5] = [0.999_999_7, 0.499_991_5, 0.166_676_36, 0.041_897_93, 0.008_290_315];

/// e^x for x already in [-87, 88] (no clamp: [`tanh`] clamps tighter).
#[inline(always)]
fn exp_in_range(x: f32) -> f32 {
    let t = x.mul_add(std::f32::consts::LOG2_E, MAGIC);
    let n = t - MAGIC;
    // x = n ln2 + r, |r| <= ln2/2.
    let r = n.mul_add(-LN2_HI, x);
    let r = n.mul_add(-LN2_LO, r);
    let mut p = EXP_C[4];
    for k in [3, 2, 1, 0] {
        p = p.mul_add(r, EXP_C[k]);
    }
    let q = r.mul_add(p, 1.0);
    // 2^n from the integer in t's low bits, moved into the exponent field
    // (exact, as the vector code's `scalef`).
    let pow2 = f32::from_bits((t.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127)) << 23);
    q * pow2
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    // 1 - 2/(e^{2x}+1): exact at the saturated ends, and for small |x| the
    // cancellation costs at most a few ulps of 1 (ample for 1e-5 parity).
    let x = if x < -9.0 { -9.0 } else { x };
    let x = if x > 9.0 { 9.0 } else { x };
    1.0 - 2.0 / (exp_in_range(2.0 * x) + 1.0)
}

/// `x ← sigmoid(x)` over a slice: AVX-512 when the CPU has it, with the
/// same operations in the same order as the scalar [`sigmoid`] (same bits).
pub fn sigmoid_slice(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 {
        // SAFETY: the CPU has AVX-512F (checked by `isa`).
        return unsafe { avx512::map_sigmoid(xs) };
    }
    xs.iter_mut().for_each(|x| *x = sigmoid(*x));
}

/// `x ← tanh(x)` over a slice (see [`sigmoid_slice`]).
pub fn tanh_slice(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 {
        // SAFETY: as above.
        return unsafe { avx512::map_tanh(xs) };
    }
    xs.iter_mut().for_each(|x| *x = tanh(*x));
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn c(v: f32) -> __m512 {
        _mm512_set1_ps(v)
    }

    /// [`super::exp`], 16 lanes, operation for operation (same bits).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn exp16(x: __m512) -> __m512 {
        let x = _mm512_max_ps(c(-87.0), x);
        let x = _mm512_min_ps(c(88.0), x);
        exp16_in_range(x)
    }

    /// [`super::exp_in_range`], 16 lanes. 2^n by `scalef` (one instruction
    /// for the scalar code's four integer operations and multiply).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn exp16_in_range(x: __m512) -> __m512 {
        use super::{EXP_C, LN2_HI, LN2_LO, MAGIC};
        let t = _mm512_fmadd_ps(x, c(std::f32::consts::LOG2_E), c(MAGIC));
        let n = _mm512_sub_ps(t, c(MAGIC));
        let r = _mm512_fmadd_ps(n, c(-LN2_HI), x);
        let r = _mm512_fmadd_ps(n, c(-LN2_LO), r);
        let mut p = c(EXP_C[4]);
        for k in [3, 2, 1, 0] {
            p = _mm512_fmadd_ps(p, r, c(EXP_C[k]));
        }
        _mm512_scalef_ps(_mm512_fmadd_ps(r, p, c(1.0)), n)
    }

    /// 1/d: the 14-bit reciprocal estimate and one Newton step (error
    /// ~2^-28, below f32's ulp), a fifth of a division's cost here.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn recip16(d: __m512) -> __m512 {
        let r = _mm512_rcp14_ps(d);
        _mm512_fmadd_ps(r, _mm512_fnmadd_ps(d, r, c(1.0)), r)
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn sigmoid16(x: __m512) -> __m512 {
        let neg = _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(x), _mm512_set1_epi32(i32::MIN)));
        recip16(_mm512_add_ps(c(1.0), exp16(neg)))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn tanh16(x: __m512) -> __m512 {
        let x = _mm512_max_ps(c(-9.0), x);
        let x = _mm512_min_ps(c(9.0), x);
        let e = exp16_in_range(_mm512_mul_ps(c(2.0), x));
        _mm512_fnmadd_ps(c(2.0), recip16(_mm512_add_ps(e, c(1.0))), c(1.0))
    }

    /// Load 16 lanes (all, or masked by `m`).
    #[inline(always)]
    unsafe fn ld<const FULL: bool>(m: __mmask16, p: *const f32) -> __m512 {
        // SAFETY: the caller keeps the lanes read inside the buffer.
        unsafe {
            if FULL {
                _mm512_loadu_ps(p)
            } else {
                _mm512_maskz_loadu_ps(m, p)
            }
        }
    }

    /// Store 16 lanes (all, or masked by `m`).
    #[inline(always)]
    unsafe fn st<const FULL: bool>(m: __mmask16, p: *mut f32, v: __m512) {
        // SAFETY: as for `ld`.
        unsafe {
            if FULL {
                _mm512_storeu_ps(p, v)
            } else {
                _mm512_mask_storeu_ps(p, m, v)
            }
        }
    }

    /// 16 lanes of the cell at `j` (mask `m` unless `FULL`): activations
    /// stored in place, c and y stored.
    #[inline(always)]
    unsafe fn lanes<const FULL: bool>(gp: *mut f32, h: usize, j: usize, m: __mmask16, cp: Option<*const f32>, co: *mut f32, yo: *mut f32) {
        // SAFETY: the caller keeps lanes j..j+16 (masked) inside each block.
        unsafe {
            let i = sigmoid16(ld::<FULL>(m, gp.add(j)));
            let o = sigmoid16(ld::<FULL>(m, gp.add(h + j)));
            let f = sigmoid16(ld::<FULL>(m, gp.add(2 * h + j)));
            let cc = tanh16(ld::<FULL>(m, gp.add(3 * h + j)));
            let c = match cp {
                Some(p) => _mm512_add_ps(_mm512_mul_ps(f, ld::<FULL>(m, p.add(j))), _mm512_mul_ps(i, cc)),
                None => _mm512_mul_ps(i, cc),
            };
            st::<FULL>(m, gp.add(j), i);
            st::<FULL>(m, gp.add(h + j), o);
            st::<FULL>(m, gp.add(2 * h + j), f);
            st::<FULL>(m, gp.add(3 * h + j), cc);
            st::<FULL>(m, co.add(j), c);
            st::<FULL>(m, yo.add(j), _mm512_mul_ps(tanh16(c), o));
        }
    }

    /// The LSTM cell for `rows` rows (see `cell_body`), all in one call:
    /// 16 lanes at a time, the tail of a row masked.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub fn cell_rows(
        rows: usize,
        h: usize,
        g: &mut [f32],
        g_rs: usize,
        c_prev: Option<&[f32]>,
        c_out: &mut [f32],
        y: &mut [f32],
        y_rs: usize,
    ) {
        if rows == 0 {
            return;
        }
        let last = rows - 1;
        assert!(g.len() >= last * g_rs + 4 * h && c_out.len() >= rows * h && y.len() >= last * y_rs + h);
        assert!(c_prev.is_none_or(|c| c.len() >= rows * h));
        let tail: __mmask16 = if h.is_multiple_of(16) { 0 } else { ((1u32 << (h % 16)) - 1) as u16 };
        let full = h - h % 16;
        for r in 0..rows {
            // SAFETY: row r's blocks are inside the slices (asserted above);
            // lanes run to `full`, then the masked tail.
            unsafe {
                let gp = g.as_mut_ptr().add(r * g_rs);
                let cp = c_prev.map(|c| c.as_ptr().add(r * h));
                let (co, yo) = (c_out.as_mut_ptr().add(r * h), y.as_mut_ptr().add(r * y_rs));
                let mut j = 0;
                while j < full {
                    lanes::<true>(gp, h, j, 0xFFFF, cp, co, yo);
                    j += 16;
                }
                if tail != 0 {
                    lanes::<false>(gp, h, j, tail, cp, co, yo);
                }
            }
        }
    }

    macro_rules! map {
        ($name:ident, $f:ident) => {
            /// Apply the function to every element, 16 at a time (tail masked).
            #[target_feature(enable = "avx512f")]
            pub fn $name(xs: &mut [f32]) {
                let n = xs.len();
                let p = xs.as_mut_ptr();
                let mut i = 0;
                // SAFETY: every access is within xs (i + 16 <= n, or masked to n).
                unsafe {
                    while i + 16 <= n {
                        _mm512_storeu_ps(p.add(i), $f(_mm512_loadu_ps(p.add(i))));
                        i += 16;
                    }
                    if i < n {
                        let m: __mmask16 = ((1u32 << (n - i)) - 1) as u16;
                        let v = _mm512_maskz_loadu_ps(m, p.add(i));
                        _mm512_mask_storeu_ps(p.add(i), m, $f(v));
                    }
                }
            }
        };
    }
    map!(map_sigmoid, sigmoid16);
    map!(map_tanh, tanh16);
}

/// One step of the LSTM cell for `rows` windows: `g` holds each row's gate
/// pre-activations (i, o, f, c blocks of `h`, row stride `g_rs`) and gets
/// their activations; `c_prev` (`None`: zero) and `c_out` are the cell
/// states (rows of `h`, contiguous), `y` the hidden output (row stride `y_rs`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn cell_body(rows: usize, h: usize, g: &mut [f32], g_rs: usize, c_prev: Option<&[f32]>, c_out: &mut [f32], y: &mut [f32], y_rs: usize) {
    #[cfg(target_arch = "x86_64")]
    if isa() == Isa::Avx512 {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { avx512::cell_rows(rows, h, g, g_rs, c_prev, c_out, y, y_rs) };
    }
    for r in 0..rows {
        let gr = &mut g[r * g_rs..r * g_rs + 4 * h];
        let (gi, rest) = gr.split_at_mut(h);
        let (go, rest) = rest.split_at_mut(h);
        let (gf, gc) = rest.split_at_mut(h);
        let co = &mut c_out[r * h..r * h + h];
        let yo = &mut y[r * y_rs..r * y_rs + h];
        // Short passes over contiguous slices, each of which vectorises
        // (one fused loop with five outputs does not).
        sigmoid_slice(gi);
        sigmoid_slice(go);
        sigmoid_slice(gf);
        tanh_slice(gc);
        match c_prev {
            Some(c) => {
                for (((co, &f), &p), (&i, &cc)) in co.iter_mut().zip(&*gf).zip(&c[r * h..r * h + h]).zip(gi.iter().zip(&*gc)) {
                    *co = f * p + i * cc;
                }
            }
            None => {
                for (co, (&i, &cc)) in co.iter_mut().zip(gi.iter().zip(&*gc)) {
                    *co = i * cc;
                }
            }
        }
        yo.copy_from_slice(co);
        tanh_slice(yo);
        for (yo, &o) in yo.iter_mut().zip(&*go) {
            *yo *= o;
        }
    }
}

/// The backward of [`cell_body`] for one step: `g` holds the activations and
/// gets the pre-activation gradients; `c`/`c_prev` are the step's and the
/// previous step's cell states (`None`: zero), `dy` dL/dh of the step (row
/// stride `dy_rs`), `dc` the running dL/dc (in: from step t+1, out: to t-1).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn cell_back_body(
    rows: usize,
    h: usize,
    g: &mut [f32],
    g_rs: usize,
    c: &[f32],
    c_prev: Option<&[f32]>,
    dy: &[f32],
    dy_rs: usize,
    dc: &mut [f32],
) {
    for r in 0..rows {
        let gr = &mut g[r * g_rs..r * g_rs + 4 * h];
        let (gi, rest) = gr.split_at_mut(h);
        let (go, rest) = rest.split_at_mut(h);
        let (gf, gc) = rest.split_at_mut(h);
        let cr = &c[r * h..r * h + h];
        let dyr = &dy[r * dy_rs..r * dy_rs + h];
        let dcr = &mut dc[r * h..r * h + h];
        let zeros = [0f32; 0];
        let cp: &[f32] = match c_prev {
            Some(c) => &c[r * h..r * h + h],
            None => &zeros,
        };
        let mut tcs = [0f32; 64];
        for l0 in (0..h).step_by(64) {
            let len = 64.min(h - l0);
            let tc = &mut tcs[..len];
            tc.copy_from_slice(&cr[l0..l0 + len]);
            tanh_slice(tc);
            for (q, &tc) in tc.iter().enumerate() {
                let l = l0 + q;
                let (i, o, f, cc) = (gi[l], go[l], gf[l], gc[l]);
                let dh = dyr[l];
                let d_c = dcr[l] + dh * o * (1.0 - tc * tc);
                let prev = if cp.is_empty() { 0.0 } else { cp[l] };
                gi[l] = d_c * cc * (i * (1.0 - i));
                go[l] = dh * tc * (o * (1.0 - o));
                gf[l] = d_c * prev * (f * (1.0 - f));
                gc[l] = d_c * i * (1.0 - cc * cc);
                dcr[l] = d_c * f;
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isa {
    Avx512,
    Avx2,
    Base,
}

fn isa() -> Isa {
    static I: OnceLock<Isa> = OnceLock::new();
    *I.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Base
    })
}

/// The vector extension the cell kernels run with (`avx512f`, `avx2`, `baseline`).
pub fn isa_name() -> &'static str {
    match isa() {
        Isa::Avx512 => "avx512f",
        Isa::Avx2 => "avx2+fma",
        Isa::Base => "baseline",
    }
}

macro_rules! dispatch {
    ($name:ident, $body:ident, ($($arg:ident : $ty:ty),*)) => {
        #[allow(clippy::too_many_arguments)]
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide($($arg: $ty),*) { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn mid($($arg: $ty),*) { $body($($arg),*) }
                match isa() {
                    // SAFETY: the CPU was checked to have the features.
                    Isa::Avx512 => return unsafe { wide($($arg),*) },
                    Isa::Avx2 => return unsafe { mid($($arg),*) },
                    Isa::Base => {}
                }
            }
            $body($($arg),*)
        }
    };
}

dispatch!(cell, cell_body, (rows: usize, h: usize, g: &mut [f32], g_rs: usize, c_prev: Option<&[f32]>, c_out: &mut [f32], y: &mut [f32], y_rs: usize));
dispatch!(cell_back, cell_back_body, (rows: usize, h: usize, g: &mut [f32], g_rs: usize, c: &[f32], c_prev: Option<&[f32]>, dy: &[f32], dy_rs: usize, dc: &mut [f32]));

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_sigmoid_tanh_are_accurate() {
        let mut worst = (0f64, 0f64, 0f64);
        for i in -20000..=20000 {
            let x = i as f32 * 1e-3;
            let e = (x as f64).exp();
            worst.0 = worst.0.max(((exp(x) as f64 - e) / e).abs());
            worst.1 = worst.1.max((sigmoid(x) as f64 - 1.0 / (1.0 + (-x as f64).exp())).abs());
            worst.2 = worst.2.max((tanh(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst.0 < 5e-7, "exp relative error {}", worst.0);
        assert!(worst.1 < 3e-7, "sigmoid error {}", worst.1);
        assert!(worst.2 < 6e-7, "tanh error {}", worst.2);
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) == 1.0);
        assert!((tanh(50.0) - 1.0).abs() < 1e-7 && (tanh(-50.0) + 1.0).abs() < 1e-7);
    }

    #[test]
    fn gemm_views_transpose_and_accumulate() {
        // A 2×3, B 3×2 → C 2×2, then C += Aᵀᵀ·B through transposed views.
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [7.0, 8.0, 9.0, 10.0, 11.0, 12.0];
        let mut c = [0f32; 4];
        gemm(2, 2, 3, &mut c, Mat::rows(0, 2), false, &a, Mat::rows(0, 3), &b, Mat::rows(0, 2));
        assert_eq!(c, [58.0, 64.0, 139.0, 154.0]);
        let at = [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]; // Aᵀ stored row-major (3×2)
        gemm(2, 2, 3, &mut c, Mat::rows(0, 2), true, &at, Mat::t(0, 2), &b, Mat::rows(0, 2));
        assert_eq!(c, [116.0, 128.0, 278.0, 308.0]);
    }

    #[test]
    fn gemm_is_the_reference_order_for_every_view() {
        // Every view the backward pass uses (A plain or transposed, B plain
        // or transposed, C a strided row block), accumulating or not, against
        // one mul_add per k in increasing k: bitwise where the tiles run,
        // within rounding where the `gemm` crate does.
        let mut x = 7u64;
        let mut rnd = || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        for &(m, n, k) in &[(16, 64, 256), (64, 256, 49), (7, 33, 5), (1, 1, 1), (9, 18, 70)] {
            let a: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rnd()).collect();
            let c0: Vec<f32> = (0..m * (n + 3)).map(|_| rnd()).collect();
            for (at, bt, acc) in [(false, false, false), (true, false, true), (false, true, true), (true, true, false)] {
                let (am, bm) = (if at { Mat::t(0, m) } else { Mat::rows(0, k) }, if bt { Mat::t(0, k) } else { Mat::rows(0, n) });
                // Stored so that the view reads the same logical A (m × k) and B (k × n).
                let a_st: Vec<f32> = if at { (0..k * m).map(|i| a[(i % m) * k + i / m]).collect() } else { a.clone() };
                let b_st: Vec<f32> = if bt { (0..n * k).map(|i| b[(i % k) * n + i / k]).collect() } else { b.clone() };
                let mut c = c0.clone();
                gemm(m, n, k, &mut c, Mat::rows(2, n + 3), acc, &a_st, am, &b_st, bm);
                for i in 0..m {
                    for j in 0..n {
                        let mut r = if acc { c0[2 + i * (n + 3) + j] } else { 0.0 };
                        for kk in 0..k {
                            r = a[i * k + kk].mul_add(b[kk * n + j], r);
                        }
                        let got = c[2 + i * (n + 3) + j];
                        if isa() == Isa::Avx512 {
                            assert_eq!(got.to_bits(), r.to_bits(), "({m}, {n}, {k}) {at} {bt} {acc} at ({i}, {j})");
                        } else {
                            assert!((got - r).abs() < 1e-4, "({m}, {n}, {k}) {at} {bt} {acc} at ({i}, {j})");
                        }
                    }
                }
                // Outside the C view nothing moved.
                for (q, (v, w)) in c.iter().zip(&c0).enumerate() {
                    let (i, j) = ((q as isize - 2).div_euclid((n + 3) as isize), (q as isize - 2).rem_euclid((n + 3) as isize));
                    if i < 0 || i >= m as isize || j >= n as isize {
                        assert_eq!(v, w, "element {q} outside the view");
                    }
                }
            }
        }
    }

    #[test]
    fn matmul_bits_do_not_depend_on_rows_or_tiles() {
        let (m, n, k) = (9, 70, 13);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 53) % 97) as f32 / 48.0 - 1.0).collect();
        let c0: Vec<f32> = (0..m * n).map(|i| (i % 11) as f32 / 10.0).collect();
        let mut all = c0.clone();
        matmul(m, n, k, &mut all, 0, n, true, &a, Mat::rows(0, k), &b, 0, n);
        for i in 0..m {
            let mut one = c0[i * n..(i + 1) * n].to_vec();
            matmul(1, n, k, &mut one, 0, n, true, &a, Mat::rows(i * k, k), &b, 0, n);
            assert_eq!(one, all[i * n..(i + 1) * n], "row {i}");
            // Against f64.
            for j in 0..n {
                let want: f64 = c0[i * n + j] as f64 + (0..k).map(|q| a[i * k + q] as f64 * b[q * n + j] as f64).sum::<f64>();
                assert!((all[i * n + j] as f64 - want).abs() < 1e-5);
            }
        }
        let mut base = c0.clone();
        let mm = Mm::new(m, n, k, (0, n, true), &a, Mat::rows(0, k), (&b, 0, n));
        mm.edge(&mut base, 0..m, 0..n);
        assert_eq!(base, all, "the scalar reference gives other bits");
    }

    #[test]
    fn vector_sigmoid_and_tanh_agree_with_the_scalar_ones() {
        let xs: Vec<f32> = (0..4001).map(|i| (i as f32 - 2000.0) * 0.013).chain([f32::NAN, 1e30, -1e30, 0.0, -0.0]).collect();
        let (mut s, mut t) = (xs.clone(), xs.clone());
        sigmoid_slice(&mut s);
        tanh_slice(&mut t);
        for (k, &x) in xs.iter().enumerate().filter(|(_, x)| !x.is_nan()) {
            assert!((s[k] - sigmoid(x)).abs() <= 2.5e-7, "sigmoid({x}): {} vs {}", s[k], sigmoid(x));
            assert!((t[k] - tanh(x)).abs() <= 4e-7, "tanh({x}): {} vs {}", t[k], tanh(x));
        }
        // Against f64.
        for (k, &x) in xs.iter().enumerate().take(4001) {
            assert!((s[k] as f64 - 1.0 / (1.0 + (-x as f64).exp())).abs() < 3e-7, "sigmoid({x})");
            assert!((t[k] as f64 - (x as f64).tanh()).abs() < 6e-7, "tanh({x})");
        }
        assert!(s[4001].is_nan() && t[4001].is_nan(), "NaN must propagate");
    }

    #[test]
    fn packed_b_gives_the_same_bits() {
        let (m, n, k) = (11, 128, 9);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
        let b: Vec<f32> = (0..k * (n + 3)).map(|i| ((i * 53) % 97) as f32 / 48.0 - 1.0).collect();
        let mut plain = vec![0.5f32; m * n];
        let mut packed = plain.clone();
        matmul(m, n, k, &mut plain, 0, n, true, &a, Mat::rows(0, k), &b, 3, n + 3);
        let p = Packed::new(&b, 3, n + 3, k, n).unwrap();
        matmul_packed(m, &mut packed, 0, n, true, None, &a, Mat::rows(0, k), &p);
        assert_eq!(plain, packed);
        // A bias row as the start value = the bias copied into C first.
        let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.01).collect();
        let mut copied: Vec<f32> = (0..m).flat_map(|_| bias.clone()).collect();
        matmul(m, n, k, &mut copied, 0, n, true, &a, Mat::rows(0, k), &b, 3, n + 3);
        let mut from_row = vec![f32::NAN; m * n];
        matmul_packed(m, &mut from_row, 0, n, false, Some(&bias), &a, Mat::rows(0, k), &p);
        assert_eq!(copied, from_row);
        assert!(Packed::new(&b, 0, n, k, 100).is_none(), "100 columns are not whole slabs");
    }

    #[test]
    fn dispatched_cell_matches_the_scalar_definition() {
        let h = 37; // a lane remainder too
        let rows = 3;
        let mut g: Vec<f32> = (0..rows * 4 * h).map(|i| ((i * 7919) % 1000) as f32 / 125.0 - 4.0).collect();
        let cp: Vec<f32> = (0..rows * h).map(|i| ((i * 31) % 100) as f32 / 25.0 - 2.0).collect();
        let mut g2 = g.clone();
        let (mut c1, mut y1, mut c2, mut y2) = (vec![0.0; rows * h], vec![0.0; rows * h], vec![0.0; rows * h], vec![0.0; rows * h]);
        cell(rows, h, &mut g, 4 * h, Some(&cp), &mut c1, &mut y1, h);
        // The scalar definition, element by element.
        for r in 0..rows {
            for l in 0..h {
                let b = r * 4 * h;
                let (i, o, f, cc) = (sigmoid(g2[b + l]), sigmoid(g2[b + h + l]), sigmoid(g2[b + 2 * h + l]), tanh(g2[b + 3 * h + l]));
                let c = f * cp[r * h + l] + i * cc;
                (g2[b + l], g2[b + h + l], g2[b + 2 * h + l], g2[b + 3 * h + l]) = (i, o, f, cc);
                c2[r * h + l] = c;
                y2[r * h + l] = tanh(c) * o;
            }
        }
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-6);
        assert!(close(&g, &g2) && close(&c1, &c2) && close(&y1, &y2));
    }
}
