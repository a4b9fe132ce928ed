//! Welch power spectral density, matching `scipy.signal.welch(x, fs, nperseg=n)` with
//! all other arguments at their defaults: periodic Hann window (`get_window('hann', n)`,
//! i.e. `0.5 − 0.5 cos(2π k / n)`), `noverlap = n / 2` (integer division),
//! `nfft = n`, per-segment constant detrend (mean removal), one-sided spectrum for real
//! input (bins 1..nfft/2 doubled, except the Nyquist bin for even `n`), `scaling='density'`
//! (units²/Hz, scale `1 / (fs Σ w²)`), segments averaged by mean.
//!
//! Difference from scipy, on purpose: scipy *shrinks* `nperseg` to `len(x)` with a
//! warning when the signal is shorter than a segment; here that is an error
//! (`ParamError::TooShort`), since silently changing the frequency resolution would
//! change every integral computed from the PSD.

use rustfft::FftPlanner;
use rustfft::num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::PI;

use crate::error::{ParamError, positive};

/// One-sided power spectral density.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Psd {
    /// Bin frequencies `k fs / nperseg`, k = 0..=nperseg/2, Hz.
    pub freq_hz: Vec<f64>,
    /// Density, (signal unit)²/Hz.
    pub density: Vec<f64>,
}

/// Welch PSD of `x` sampled at `fs_hz` with segments of `nperseg` samples (see the
/// module doc for the exact scipy defaults reproduced).
///
/// Errors: `fs_hz` not finite and positive; `nperseg < 2`; `nperseg > x.len()`;
/// any sample NaN or infinite.
pub fn welch(x: &[f64], fs_hz: f64, nperseg: usize) -> Result<Psd, ParamError> {
    positive("fs_hz", fs_hz)?;
    if nperseg < 2 {
        return Err(ParamError::OutOfRange {
            name: "nperseg",
            value: nperseg as f64,
            min: 2.0,
            max: x.len() as f64,
        });
    }
    if x.len() < nperseg {
        return Err(ParamError::TooShort {
            name: "x",
            len: x.len(),
            min: nperseg,
        });
    }
    if let Some(&bad) = x.iter().find(|v| !v.is_finite()) {
        return Err(ParamError::NotFinite {
            name: "x",
            value: bad,
        });
    }

    let n = nperseg;
    let noverlap = n / 2;
    let step = n - noverlap;
    let segments = (x.len() - noverlap) / step;
    let window: Vec<f64> = (0..n)
        .map(|k| 0.5 - 0.5 * (2.0 * PI * k as f64 / n as f64).cos())
        .collect();
    let scale = 1.0 / (fs_hz * window.iter().map(|w| w * w).sum::<f64>());
    let bins = n / 2 + 1;

    let fft = FftPlanner::<f64>::new().plan_fft_forward(n);
    let mut buffer = vec![Complex64::new(0.0, 0.0); n];
    let mut scratch = vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()];
    let mut acc = vec![0.0; bins];
    for s in 0..segments {
        let seg = &x[s * step..s * step + n];
        let mean = seg.iter().sum::<f64>() / n as f64;
        for ((b, &v), &w) in buffer.iter_mut().zip(seg).zip(&window) {
            *b = Complex64::new((v - mean) * w, 0.0);
        }
        fft.process_with_scratch(&mut buffer, &mut scratch);
        for (a, b) in acc.iter_mut().zip(&buffer) {
            *a += b.norm_sqr();
        }
    }
    // One-sided: double every bin but DC and (for even n) the Nyquist bin.
    let last_doubled = if n.is_multiple_of(2) { bins - 1 } else { bins };
    let density: Vec<f64> = acc
        .iter()
        .enumerate()
        .map(|(k, &p)| {
            let one_sided = if k > 0 && k < last_doubled { 2.0 } else { 1.0 };
            p * scale * one_sided / segments as f64
        })
        .collect();
    let freq_hz = (0..bins).map(|k| k as f64 * fs_hz / n as f64).collect();
    Ok(Psd { freq_hz, density })
}
