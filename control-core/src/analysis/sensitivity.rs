//! Sensitivity-like function, sensitivity integral and the "ILC channel" capacity.
//!
//! - Eq (2.22): `S_de(ω) = sqrt(F_e(ω) / F_d(ω))`, with F the Welch PSD of the plant
//!   input `e` and of the disturbance `d` (Martins et al. 2007's sensitivity-like
//!   function: it includes what a preview did to `e`, not only feedback).
//! - Eq (2.4)/(2.23): the sensitivity integral `∫_{−π}^{π} log|S(e^{jω})| dω` over the
//!   normalised frequency ω = 2π f / F_s. The spectra of real signals are even, so it is
//!   computed as twice the trapezoidal integral over the one-sided bins [0, π].
//! - Eq (6.2): capacity of the channel whose "noise" is the prediction error
//!   `c = d̂ − d`: `C_cont = ∫ ½ log2(1 + PSD(d)/PSD(d̂ − d)) df` bits/s and
//!   `C_p = C_cont / F_s` bits/message. The integral runs over the two-sided band
//!   [−F_s/2, F_s/2] (computed as twice the one-sided one): that is the reading under
//!   which white noise gives back eq (2.26), `C_p = ½ log2(1 + σ_d²/σ_n²)`, since
//!   `F_s · ½ log2(1 + SNR) = ∫_{−F_s/2}^{F_s/2} ½ log2(1 + SNR) df`.
//! - Eq (6.3) / Table 6.2: attenuation `∫ log2|S_de| dω` against the lower bound `−2π C_p`.

use serde::Serialize;
use std::f64::consts::PI;

use super::psd::{Psd, welch};
use crate::error::{ParamError, positive};

/// Logarithm used by a sensitivity integral.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LogBase {
    /// Natural log (nats), as in the Bode integral eq (2.4).
    Natural,
    /// Base 2 (bits), as in eq (2.23), (2.26) and Tables 2.1, 6.2, 6.3.
    Two,
}

impl LogBase {
    /// `log_base(x)`.
    pub fn log(self, x: f64) -> f64 {
        match self {
            LogBase::Natural => x.ln(),
            LogBase::Two => x.log2(),
        }
    }
}

/// A sensitivity-like function sampled at the Welch bins.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensitivityLike {
    pub freq_hz: Vec<f64>,
    /// |S_de| = sqrt(F_e/F_d) (eq 2.22), dimensionless.
    pub magnitude: Vec<f64>,
    /// Sample rate the spectra were computed at, Hz.
    pub fs_hz: f64,
}

impl SensitivityLike {
    /// Normalised frequency ω = 2π f / F_s of each bin, rad/sample.
    pub fn omega_rad_per_sample(&self) -> Vec<f64> {
        self.freq_hz
            .iter()
            .map(|f| 2.0 * PI * f / self.fs_hz)
            .collect()
    }

    /// `∫_{−π}^{π} log|S_de| dω` in the given base (see [`sensitivity_integral`]).
    pub fn integral(&self, base: LogBase) -> Result<f64, ParamError> {
        sensitivity_integral(&self.freq_hz, &self.magnitude, self.fs_hz, base)
    }
}

fn same_len(name: &'static str, expected: usize, got: usize) -> Result<(), ParamError> {
    if expected == got {
        Ok(())
    } else {
        Err(ParamError::LengthMismatch {
            name,
            expected,
            got,
        })
    }
}

/// Element-wise PSD ratio `num/den`, refusing zero or non-finite power.
fn psd_ratio(num: &Psd, den: &Psd) -> Result<Vec<f64>, ParamError> {
    num.density
        .iter()
        .zip(&den.density)
        .map(|(&n, &d)| {
            let r = n / d;
            if d > 0.0 && n > 0.0 && r.is_finite() {
                Ok(r)
            } else {
                Err(ParamError::Degenerate(
                    "a power spectral density is zero at some frequency: the ratio is undefined",
                ))
            }
        })
        .collect()
}

/// Eq (2.22): `S_de = sqrt(F_e / F_d)` from the plant input `e` and the disturbance `d`
/// (same length, same rate), both through [`welch`] with `nperseg`.
pub fn sensitivity_like(
    e: &[f64],
    d: &[f64],
    fs_hz: f64,
    nperseg: usize,
) -> Result<SensitivityLike, ParamError> {
    same_len("e", d.len(), e.len())?;
    let fe = welch(e, fs_hz, nperseg)?;
    let fd = welch(d, fs_hz, nperseg)?;
    let magnitude = psd_ratio(&fe, &fd)?.into_iter().map(f64::sqrt).collect();
    Ok(SensitivityLike {
        freq_hz: fe.freq_hz,
        magnitude,
        fs_hz,
    })
}

/// Sensitivity integral `∫_{−π}^{π} log|S(e^{jω})| dω` (eq 2.4 without its 1/2π, eq
/// 2.23) from |S| sampled at one-sided frequencies `freq_hz` (0 … F_s/2): twice the
/// trapezoidal integral over ω = 2π f / F_s. Natural log gives nats, base 2 bits.
///
/// Errors: length mismatch, fewer than 2 points, non-positive `fs_hz`, a magnitude
/// that is not finite and > 0, frequencies not increasing.
pub fn sensitivity_integral(
    freq_hz: &[f64],
    magnitude: &[f64],
    fs_hz: f64,
    base: LogBase,
) -> Result<f64, ParamError> {
    positive("fs_hz", fs_hz)?;
    same_len("magnitude", freq_hz.len(), magnitude.len())?;
    crate::error::min_len("freq_hz", freq_hz.len(), 2)?;
    if magnitude.iter().any(|m| !(m.is_finite() && *m > 0.0)) {
        return Err(ParamError::Degenerate(
            "sensitivity magnitude must be finite and > 0 at every frequency",
        ));
    }
    if freq_hz.iter().any(|f| !f.is_finite()) || freq_hz.windows(2).any(|w| w[1] <= w[0]) {
        return Err(ParamError::Degenerate(
            "frequencies must be strictly increasing",
        ));
    }
    let to_omega = 2.0 * PI / fs_hz;
    let half: f64 = freq_hz
        .windows(2)
        .zip(magnitude.windows(2))
        .map(|(f, m)| 0.5 * (base.log(m[0]) + base.log(m[1])) * (f[1] - f[0]) * to_omega)
        .sum();
    Ok(2.0 * half)
}

/// Capacity of the "ILC channel" (eq 6.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ChannelCapacity {
    /// C_cont, bits/s.
    pub capacity_bits_per_s: f64,
    /// C_p = C_cont / F_s, bits/message (one message per control sample).
    pub capacity_bits_per_message: f64,
}

/// Eq (6.2): capacity of a preview `d_hat` of the disturbance `d`, treating the
/// prediction error `d_hat − d` as coloured additive noise: the SNR
/// `PSD(d)/PSD(d̂ − d)` is integrated over the two-sided band (see module doc).
pub fn channel_capacity(
    d: &[f64],
    d_hat: &[f64],
    fs_hz: f64,
    nperseg: usize,
) -> Result<ChannelCapacity, ParamError> {
    same_len("d_hat", d.len(), d_hat.len())?;
    let noise: Vec<f64> = d_hat.iter().zip(d).map(|(p, t)| p - t).collect();
    let fd = welch(d, fs_hz, nperseg)?;
    let fc = welch(&noise, fs_hz, nperseg)?;
    let snr = psd_ratio(&fd, &fc)?;
    let integrand: Vec<f64> = snr.iter().map(|s| 0.5 * (1.0 + s).log2()).collect();
    let one_sided: f64 = fd
        .freq_hz
        .windows(2)
        .zip(integrand.windows(2))
        .map(|(f, c)| 0.5 * (c[0] + c[1]) * (f[1] - f[0]))
        .sum();
    let capacity_bits_per_s = 2.0 * one_sided;
    Ok(ChannelCapacity {
        capacity_bits_per_s,
        capacity_bits_per_message: capacity_bits_per_s / fs_hz,
    })
}

/// Table 6.2 row: what a preview achieved against what its channel allowed (eq 6.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AttenuationReport {
    /// `∫_{−π}^{π} log2|S_de(ω)| dω` (left side of eq 6.3); negative = attenuation.
    pub attenuation_bits_per_message: f64,
    /// `−2π C_p` (right side of eq 6.3), the most negative value the left side can take.
    pub lower_bound_bits_per_message: f64,
    /// The eq (6.2) capacity behind the bound.
    pub capacity: ChannelCapacity,
}

impl AttenuationReport {
    /// Fraction of the bound achieved (the thesis quotes 89 % boom, 79 % bucket).
    pub fn fraction_of_bound(&self) -> f64 {
        self.attenuation_bits_per_message / self.lower_bound_bits_per_message
    }
}

/// Table 6.2 for one joint: attenuation of the sensitivity-like function of the plant
/// input `e` with respect to the disturbance `d` (eq 2.22, 6.3) and its lower bound
/// from the capacity of the ILC prediction `d_hat` (eq 6.2). All three signals are
/// in the same unit (mA at the valve), sampled at `fs_hz`.
pub fn attenuation_vs_bound(
    d: &[f64],
    d_hat: &[f64],
    e: &[f64],
    fs_hz: f64,
    nperseg: usize,
) -> Result<AttenuationReport, ParamError> {
    let s = sensitivity_like(e, d, fs_hz, nperseg)?;
    let attenuation_bits_per_message = s.integral(LogBase::Two)?;
    let capacity = channel_capacity(d, d_hat, fs_hz, nperseg)?;
    Ok(AttenuationReport {
        attenuation_bits_per_message,
        lower_bound_bits_per_message: -2.0 * PI * capacity.capacity_bits_per_message,
        capacity,
    })
}
