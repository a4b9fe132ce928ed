//! Digital filters: a Butterworth low-pass designed exactly as `scipy.signal.butter`
//! does (analog prototype, frequency prewarping, bilinear transform, transfer-function
//! form `b`, `a`), causal filtering (`lfilter`) and zero-phase forward–backward
//! filtering with scipy's `filtfilt` defaults.
//!
//! Used by the ILC Q-filter (eq 5.1: the disturbance estimate of pass j is low-passed
//! at about 3 Hz, zero-phase, before it is fed forward at pass j+1; section 5.4.2) and by
//! reference smoothing. Zero phase matters there: a causal filter would delay the
//! learned disturbance and the ILC would compensate it late at every pass.
//!
//! Pure and IO-free. `lowpass` and `filtfilt` allocate (they run between passes, not
//! in the 100 Hz loop).
//!
//! Numerical note: like scipy's `output='ba'`, coefficients are kept in transfer-function
//! form, which is well conditioned for the low orders used here (2 and 4). Orders up to 8
//! are designed exactly as scipy does, but high orders at cut-offs far below Nyquist lose
//! precision in transfer-function form (in scipy too).

use nalgebra::{DMatrix, DVector};
use rustfft::num_complex::Complex64;
use std::f64::consts::PI;

use crate::error::{ParamError, finite, positive};

/// Highest Butterworth order `lowpass` accepts.
pub const MAX_ORDER: usize = 8;

/// A digital Butterworth low-pass filter in transfer-function form,
/// `H(z) = (b0 + b1 z⁻¹ + … + bN z⁻ᴺ) / (1 + a1 z⁻¹ + … + aN z⁻ᴺ)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Butterworth {
    order: usize,
    cutoff_hz: f64,
    sample_rate_hz: f64,
    b: Vec<f64>,
    a: Vec<f64>,
}

impl Butterworth {
    /// Designs an order-`order` low-pass with −3 dB point at `cutoff_hz`, sampled at
    /// `sample_rate_hz`, identical to `scipy.signal.butter(order, cutoff_hz,
    /// fs=sample_rate_hz)`.
    ///
    /// Errors: order outside `1..=8`, non-finite or non-positive rates, cut-off not
    /// strictly inside `(0, fs/2)`.
    pub fn lowpass(order: usize, cutoff_hz: f64, sample_rate_hz: f64) -> Result<Self, ParamError> {
        if !(1..=MAX_ORDER).contains(&order) {
            return Err(ParamError::OutOfRange {
                name: "order",
                value: order as f64,
                min: 1.0,
                max: MAX_ORDER as f64,
            });
        }
        positive("sample_rate_hz", sample_rate_hz)?;
        finite("cutoff_hz", cutoff_hz)?;
        let nyquist_hz = sample_rate_hz / 2.0;
        if !(cutoff_hz > 0.0 && cutoff_hz < nyquist_hz) {
            return Err(ParamError::OutOfRange {
                name: "cutoff_hz",
                value: cutoff_hz,
                min: 0.0,
                max: nyquist_hz,
            });
        }
        let (b, a) = design_lowpass(order, cutoff_hz / nyquist_hz);
        Ok(Self {
            order,
            cutoff_hz,
            sample_rate_hz,
            b,
            a,
        })
    }

    /// The ILC Q-filter of eq (5.1) / section 5.4.2: 2nd order, 3 Hz, at the 100 Hz
    /// control rate (applied forward–backward, so the effective order is 4).
    pub fn ilc_q_filter() -> Self {
        Self::lowpass(2, 3.0, crate::CONTROL_RATE_HZ)
            .expect("3 Hz at 100 Hz is a valid Butterworth design")
    }

    pub fn order(&self) -> usize {
        self.order
    }

    pub fn cutoff_hz(&self) -> f64 {
        self.cutoff_hz
    }

    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// Numerator coefficients, `b[0]` first (length order + 1).
    pub fn b(&self) -> &[f64] {
        &self.b
    }

    /// Denominator coefficients, `a[0] = 1` first (length order + 1).
    pub fn a(&self) -> &[f64] {
        &self.a
    }

    /// Edge padding `filtfilt` uses (scipy default `3 * max(len(a), len(b))`); the
    /// signal must be strictly longer than this.
    pub fn padlen(&self) -> usize {
        3 * self.a.len().max(self.b.len())
    }

    /// Causal filtering from zero initial state (`scipy.signal.lfilter(b, a, x)`).
    /// Non-finite samples propagate (no error): use `filtfilt` for validated input.
    pub fn lfilter(&self, x: &[f64]) -> Vec<f64> {
        let mut state = vec![0.0; self.a.len().max(self.b.len()) - 1];
        lfilter_owned(&self.b, &self.a, x.to_vec(), &mut state)
    }

    /// Steady-state initial conditions of the transposed direct form II state for a
    /// unit step input (`scipy.signal.lfilter_zi(b, a)`).
    pub fn lfilter_zi(&self) -> Vec<f64> {
        lfilter_zi(&self.b, &self.a)
    }

    /// Zero-phase forward–backward filtering with scipy's `filtfilt` defaults:
    /// odd extension of `padlen` samples at both ends, initial state `lfilter_zi`
    /// scaled by the first sample of each pass, output trimmed back to `x.len()`.
    ///
    /// Errors: `x` not longer than `padlen()` (`TooShort`), or any sample NaN/infinite.
    pub fn filtfilt(&self, x: &[f64]) -> Result<Vec<f64>, ParamError> {
        let edge = self.padlen();
        if x.len() <= edge {
            return Err(ParamError::TooShort {
                name: "x",
                len: x.len(),
                min: edge + 1,
            });
        }
        if let Some(&bad) = x.iter().find(|v| !v.is_finite()) {
            return Err(ParamError::NotFinite {
                name: "x",
                value: bad,
            });
        }
        let n = x.len();
        // Odd extension: 2 x[0] − x[edge..1], x, 2 x[n−1] − x[n−2..n−edge−1].
        let mut ext = Vec::with_capacity(n + 2 * edge);
        ext.extend((1..=edge).rev().map(|i| 2.0 * x[0] - x[i]));
        ext.extend_from_slice(x);
        ext.extend((1..=edge).map(|i| 2.0 * x[n - 1] - x[n - 1 - i]));

        let zi = self.lfilter_zi();
        let x0 = ext[0];
        let mut state: Vec<f64> = zi.iter().map(|z| z * x0).collect();
        let mut y = lfilter_owned(&self.b, &self.a, ext, &mut state);
        y.reverse();
        let y0 = y[0];
        state = zi.iter().map(|z| z * y0).collect();
        let mut y = lfilter_owned(&self.b, &self.a, y, &mut state);
        y.reverse();
        Ok(y[edge..edge + n].to_vec())
    }

    /// Complex frequency response `H(e^{jω})` at `freq_hz`.
    pub fn response(&self, freq_hz: f64) -> Complex64 {
        let w = 2.0 * PI * freq_hz / self.sample_rate_hz;
        let zinv = Complex64::from_polar(1.0, -w);
        let eval = |c: &[f64]| {
            c.iter()
                .rev()
                .fold(Complex64::new(0.0, 0.0), |acc, &ci| acc * zinv + ci)
        };
        eval(&self.b) / eval(&self.a)
    }
}

/// scipy's `butter(N, Wn)` for a low-pass, `Wn` normalised to Nyquist (0 < Wn < 1).
/// Follows `iirfilter`: `buttap` → `lp2lp_zpk` → `bilinear_zpk` (fs = 2) → `zpk2tf`,
/// in the same order of operations, so the coefficients agree to rounding.
fn design_lowpass(order: usize, wn: f64) -> (Vec<f64>, Vec<f64>) {
    let n = order as f64;
    // Analog prototype poles: p = −exp(jπ m / 2N), m = −N+1, −N+3, …, N−1; k = 1.
    let fs = 2.0;
    let warped = 2.0 * fs * (PI * wn / fs).tan();
    let poles: Vec<Complex64> = (0..order)
        .map(|i| {
            let m = -(n - 1.0) + 2.0 * i as f64;
            -Complex64::from_polar(1.0, PI * m / (2.0 * n)) * warped
        })
        .collect();
    let k_analog = warped.powi(order as i32);
    // Bilinear transform with fs2 = 2 fs: p_z = (fs2 + p)/(fs2 − p), N zeros at z = −1.
    let fs2 = 2.0 * fs;
    let poles_z: Vec<Complex64> = poles.iter().map(|&p| (fs2 + p) / (fs2 - p)).collect();
    let denom = poles
        .iter()
        .fold(Complex64::new(1.0, 0.0), |acc, &p| acc * (fs2 - p));
    let k_z = k_analog * (Complex64::new(1.0, 0.0) / denom).re;
    let zeros_z = vec![Complex64::new(-1.0, 0.0); order];
    let b: Vec<f64> = poly(&zeros_z).iter().map(|c| k_z * c.re).collect();
    let a: Vec<f64> = poly(&poles_z).iter().map(|c| c.re).collect();
    (b, a)
}

/// Monic polynomial with the given roots, highest power first (`numpy.poly`).
fn poly(roots: &[Complex64]) -> Vec<Complex64> {
    let mut c = vec![Complex64::new(1.0, 0.0)];
    for &r in roots {
        let mut next = vec![Complex64::new(0.0, 0.0); c.len() + 1];
        for (i, &ci) in c.iter().enumerate() {
            next[i] += ci;
            next[i + 1] -= ci * r;
        }
        c = next;
    }
    c
}

/// Transposed direct form II, as `scipy.signal.lfilter` (a[0] normalised to 1).
/// `state` (length max(len a, len b) − 1) is updated; the buffer is filtered in place
/// and returned.
fn lfilter_owned(b: &[f64], a: &[f64], mut x: Vec<f64>, state: &mut [f64]) -> Vec<f64> {
    let a0 = a[0];
    let m = state.len();
    for sample in x.iter_mut() {
        let xn = *sample;
        let yn = (b[0] * xn) / a0 + if m > 0 { state[0] } else { 0.0 };
        for i in 0..m {
            let next = if i + 1 < m { state[i + 1] } else { 0.0 };
            let bi = b.get(i + 1).copied().unwrap_or(0.0) / a0;
            let ai = a.get(i + 1).copied().unwrap_or(0.0) / a0;
            state[i] = bi * xn - ai * yn + next;
        }
        *sample = yn;
    }
    x
}

/// `scipy.signal.lfilter_zi`: solve `(I − Aᵀ) zi = b[1:] − a[1:] b[0]` where A is the
/// companion matrix of `a`.
fn lfilter_zi(b: &[f64], a: &[f64]) -> Vec<f64> {
    let n = a.len().max(b.len());
    let a0 = a[0];
    let pad = |c: &[f64]| -> Vec<f64> {
        let mut v: Vec<f64> = c.iter().map(|x| x / a0).collect();
        v.resize(n, 0.0);
        v
    };
    let (b, a) = (pad(b), pad(a));
    let m = n - 1;
    if m == 0 {
        return Vec::new();
    }
    // companion(a).T: first column −a[1:], ones on the super-diagonal.
    let mut i_minus_a = DMatrix::<f64>::identity(m, m);
    for i in 0..m {
        i_minus_a[(i, 0)] += a[i + 1];
        if i + 1 < m {
            i_minus_a[(i, i + 1)] -= 1.0;
        }
    }
    let rhs = DVector::from_iterator(m, (0..m).map(|i| b[i + 1] - a[i + 1] * b[0]));
    match i_minus_a.lu().solve(&rhs) {
        Some(zi) => zi.iter().copied().collect(),
        // Singular only for a pole at z = 1 (never for a Butterworth low-pass).
        None => vec![0.0; m],
    }
}
