//! Offline frequency-domain analysis of chapters 2, 4 and 6 (allocation is fine here;
//! nothing in this module runs in the 100 Hz loop). Pure, IO-free.
//!
//! - [`psd`]: Welch power spectral density, matching `scipy.signal.welch` defaults.
//! - [`sensitivity`]: the sensitivity-like function S_de = sqrt(F_e/F_d) (eq 2.22), the
//!   sensitivity integral ∫ log|S| dω (eq 2.4, 2.23), the capacity of the "ILC channel"
//!   (eq 6.2) and the attenuation-versus-bound comparison of eq (6.3) / Table 6.2.
//! - [`lti`]: transfer functions, frequency responses, exact (ZOH) discretisation.
//! - [`observer`]: frequency response of the linear DOB (G_DOBu, section 4.2.2,
//!   Fig 4.14) and of the P-controller sensitivity S = 1/(1 + K P), and the DOB report
//!   (cut-off, settling, stability) behind `excavator analyze dob`.
//! - [`noisy_channel`](mod@noisy_channel): the remote-preview example of section 2.2.3 (eq 2.24–2.26,
//!   Table 2.1), with the table's conventions spelled out.
//!
//! # Conventions (log base and factors)
//! Frequencies are normalised as ω = 2π f / F_s ∈ [−π, π] (rad/sample); the integral
//! over [−π, π] of a real signal's (even) log-spectrum is twice the one over [0, π].
//! The thesis uses two different scalings of the same inequality (eq 2.25 ≡ eq 6.3,
//! `∫ log2|S_de| dω ≥ −2π C_p`):
//! - Table 6.2 / eq (6.3): signed, as the inequality reads — "attenuation"
//!   `∫_{−π}^{π} log2|S_de(ω)| dω` (negative when disturbances are attenuated) against the
//!   "lower bound" `−2π C_p` (see [`sensitivity::attenuation_vs_bound`]).
//! - Table 2.1: unsigned and doubled on both sides — attenuation
//!   `−∫_{−π}^{π} log2(F_e/F_d) dω = −2 ∫ log2|S_de| dω` and bound
//!   `2π log2(1 + σ_d²/σ_n²) = 2 · 2π C_p` (see [`noisy_channel`](mod@noisy_channel)).

pub mod lti;
pub mod noisy_channel;
pub mod observer;
pub mod psd;
pub mod sensitivity;

pub use lti::{FrequencyResponse, TransferFunction, log_grid};
pub use noisy_channel::{NoisyChannelParams, NoisyChannelResult, Table21Row, noisy_channel};
pub use observer::{
    DobReport, dob_frequency_response, dob_report, dob_step_response, dob_transfer,
    sensitivity_p_response, sensitivity_p_transfer, thesis_kp_ma_per_rad,
};
pub use psd::{Psd, welch};
pub use sensitivity::{
    AttenuationReport, ChannelCapacity, LogBase, SensitivityLike, attenuation_vs_bound,
    channel_capacity, sensitivity_integral, sensitivity_like,
};
