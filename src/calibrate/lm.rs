//! Levenberg–Marquardt on a central-difference Jacobian, each damped step
//! solved by nalgebra's SVD (see the parent module's doc).

use nalgebra::{DMatrix, DVector};

/// Stopping options of [`levenberg_marquardt`].
#[derive(Clone, Debug)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Stop when ‖δ‖ ≤ xtol·(xtol + ‖u‖).
    pub xtol: f64,
    /// Stop when an accepted step lowers the cost by ≤ ftol·cost.
    pub ftol: f64,
    /// Stop when ‖Jᵀr‖∞ ≤ gtol.
    pub gtol: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions { max_iterations: 200, xtol: 1e-12, ftol: 1e-15, gtol: 1e-15 }
    }
}

/// Why the solver stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    ZeroResidual,
    SmallStep,
    SmallDecrease,
    SmallGradient,
    /// Even a heavily damped step does not lower the cost: a minimum to the
    /// precision of the finite-difference Jacobian.
    NoDescent,
    MaxIterations,
}

impl Stop {
    pub fn converged(self) -> bool {
        self != Stop::MaxIterations
    }
    pub fn describe(self) -> &'static str {
        match self {
            Stop::ZeroResidual => "converged (zero residual)",
            Stop::SmallStep => "converged (step below tolerance)",
            Stop::SmallDecrease => "converged (cost decrease below tolerance)",
            Stop::SmallGradient => "converged (gradient below tolerance)",
            Stop::NoDescent => "converged (no step lowers the cost further)",
            Stop::MaxIterations => "NOT converged (iteration limit)",
        }
    }
}

/// The result of [`levenberg_marquardt`].
#[derive(Clone, Debug)]
pub struct LmFit {
    pub u: DVector<f64>,
    pub residuals: DVector<f64>,
    pub iterations: usize,
    pub stop: Stop,
}

/// Minimize ½‖r(u)‖² by Levenberg–Marquardt with a central-difference
/// Jacobian. Each trial step solves the damped linear least-squares problem
/// `[J; √λ·D] δ ≈ [−r; 0]` by SVD; λ shrinks after an accepted step and
/// grows after a rejected one.
pub fn levenberg_marquardt<F>(f: F, u0: DVector<f64>, o: &LmOptions) -> Result<LmFit, String>
where
    F: Fn(&DVector<f64>) -> Result<DVector<f64>, String>,
{
    let n = u0.len();
    let mut u = u0;
    let mut r = f(&u)?;
    let mut cost = 0.5 * r.norm_squared();
    if !cost.is_finite() {
        return Err(format!("the residuals at the start are not finite: {r}"));
    }
    let m = r.len();
    let mut lambda: f64 = 1e-3;
    for it in 1..=o.max_iterations {
        if cost <= 1e-30 {
            return Ok(LmFit { u, residuals: r, iterations: it - 1, stop: Stop::ZeroResidual });
        }
        let j = jacobian(&f, &u, m)?;
        if (j.transpose() * &r).amax() <= o.gtol {
            return Ok(LmFit { u, residuals: r, iterations: it - 1, stop: Stop::SmallGradient });
        }
        let scale: Vec<f64> = (0..n).map(|c| j.column(c).norm().max(1e-12)).collect();
        loop {
            let mut a = DMatrix::zeros(m + n, n);
            a.view_mut((0, 0), (m, n)).copy_from(&j);
            for c in 0..n {
                a[(m + c, c)] = lambda.sqrt() * scale[c];
            }
            let mut b = DVector::zeros(m + n);
            b.rows_mut(0, m).copy_from(&(-&r));
            let delta = a.svd(true, true).solve(&b, 1e-15).map_err(|e| format!("SVD solve: {e}"))?;
            let u_new = &u + &delta;
            let r_new = f(&u_new)?;
            let cost_new = 0.5 * r_new.norm_squared();
            if cost_new.is_finite() && cost_new < cost {
                let small_step = delta.norm() <= o.xtol * (o.xtol + u.norm());
                let small_decrease = cost - cost_new <= o.ftol * cost;
                (u, r, cost) = (u_new, r_new, cost_new);
                lambda = (lambda / 3.0).max(1e-12);
                if small_step {
                    return Ok(LmFit { u, residuals: r, iterations: it, stop: Stop::SmallStep });
                }
                if small_decrease {
                    return Ok(LmFit { u, residuals: r, iterations: it, stop: Stop::SmallDecrease });
                }
                break;
            }
            lambda *= 4.0;
            if lambda > 1e16 {
                return Ok(LmFit { u, residuals: r, iterations: it, stop: Stop::NoDescent });
            }
        }
    }
    Ok(LmFit { u, residuals: r, iterations: o.max_iterations, stop: Stop::MaxIterations })
}

/// ∂r/∂u by central differences (step 1e-6·max(1, |u_j|)).
fn jacobian<F>(f: &F, u: &DVector<f64>, m: usize) -> Result<DMatrix<f64>, String>
where
    F: Fn(&DVector<f64>) -> Result<DVector<f64>, String>,
{
    let mut j = DMatrix::zeros(m, u.len());
    for c in 0..u.len() {
        let h = 1e-6 * u[c].abs().max(1.0);
        let (mut up, mut dn) = (u.clone(), u.clone());
        up[c] += h;
        dn[c] -= h;
        j.set_column(c, &((f(&up)? - f(&dn)?) / (2.0 * h)));
    }
    Ok(j)
}
