//! First-order Butterworth low-pass with zero-phase forward–backward
//! filtering, on signals sampled once per metre.
//!
//! The same result as `scipy.signal.filtfilt(*butter(1, 2·fc), x)`: bilinear
//! first-order section, odd extension of 3·max(len(a), len(b)) = 6 samples at
//! both ends, and steady-state initial conditions scaled by the first sample
//! of each pass. Filtering forward then backward cancels the phase lag, so
//! a stop predicted at a signal stays at the signal.

/// Coefficients `(b0, b1, a1)` of the digital filter for a cutoff of
/// `fc_per_m` cycles per metre (sample spacing 1 m; Nyquist 0.5 /m).
pub fn butter1(fc_per_m: f64) -> (f64, f64, f64) {
    let k = (std::f64::consts::PI * fc_per_m).tan();
    let b0 = k / (1.0 + k);
    (b0, b0, (k - 1.0) / (k + 1.0))
}

/// One causal pass in transposed direct form II, from steady state at `x[0]`.
fn lfilter(b0: f64, b1: f64, a1: f64, x: &mut [f64]) {
    let Some(&x0) = x.first() else { return };
    // lfilter_zi · x0: the state that holds y = x0 for a constant input (DC gain 1).
    let mut z = (b1 - a1) * x0;
    for v in x.iter_mut() {
        let xi = *v;
        let y = b0 * xi + z;
        z = b1 * xi - a1 * y;
        *v = y;
    }
}

/// scipy's default padding for a first-order section: 3·max(len(a), len(b)).
const PAD: usize = 6;

/// Zero-phase low-pass of `x` (sampled every metre) at `fc_per_m`.
pub fn filtfilt(x: &[f64], fc_per_m: f64) -> Vec<f64> {
    let n = x.len();
    // scipy refuses signals not longer than its padding; they pass unfiltered.
    if n <= PAD {
        return x.to_vec();
    }
    let (b0, b1, a1) = butter1(fc_per_m);
    let pad = PAD;
    let mut ext = Vec::with_capacity(n + 2 * pad);
    ext.extend((1..=pad).rev().map(|j| 2.0 * x[0] - x[j]));
    ext.extend_from_slice(x);
    ext.extend((1..=pad).map(|j| 2.0 * x[n - 1] - x[n - 1 - j]));
    lfilter(b0, b1, a1, &mut ext);
    ext.reverse();
    lfilter(b0, b1, a1, &mut ext);
    ext.reverse();
    ext[pad..pad + n].to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_a_constant_exactly_and_has_unit_dc_gain() {
        let y = filtfilt(&[7.5; 40], 0.05);
        assert!(y.iter().all(|v| (v - 7.5).abs() < 1e-12), "{y:?}");
        let (b0, b1, a1) = butter1(0.05);
        assert!(((b0 + b1) / (1.0 + a1) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn matches_scipy_coefficients() {
        // scipy.signal.butter(1, 0.1): b = [0.13672874, 0.13672874], a = [1, -0.72654253]
        let (b0, b1, a1) = butter1(0.05);
        assert!((b0 - 0.13672874).abs() < 1e-8 && (b1 - b0).abs() < 1e-15 && (a1 + 0.72654253).abs() < 1e-8);
    }

    #[test]
    fn a_delayed_step_stays_aligned() {
        // Zero phase: the filtered step crosses its midpoint at the step and is
        // odd-symmetric around it; delaying the input delays the output exactly.
        let step = |at: usize| (0..400).map(|i| if i >= at { 10.0 } else { 0.0 }).collect::<Vec<f64>>();
        let y = filtfilt(&step(200), 0.05);
        let y2 = filtfilt(&step(230), 0.05);
        for j in 1..60 {
            let (a, b) = (y[200 - j], y[199 + j]);
            assert!((a + b - 10.0).abs() < 1e-6, "asymmetric at ±{j}: {a} + {b}");
            assert!((y2[230 - j] - y[200 - j]).abs() < 1e-9);
        }
        assert!((y[199] + y[200] - 10.0).abs() < 1e-6 && y[199] < 5.0 && y[200] > 5.0);
        // A causal (single-pass) filter would lag: the midpoint crossing moves right.
        let mut causal = step(200);
        let (b0, b1, a1) = butter1(0.05);
        lfilter(b0, b1, a1, &mut causal);
        let cross = causal.iter().position(|&v| v >= 5.0).unwrap();
        assert!(cross >= 202, "causal crossing at {cross}");
    }
}
