//! Typed errors of control-core. Every constructor that takes parameters from a
//! user validates them and says which one is wrong and why.

use thiserror::Error;

/// A parameter, trajectory or data set that control-core refuses to work with.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ParamError {
    /// A value that must be finite is NaN or infinite.
    #[error("{name} must be finite, got {value}")]
    NotFinite { name: &'static str, value: f64 },
    /// A value that must be strictly positive is zero or negative.
    #[error("{name} must be > 0, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    /// A value that must be zero or positive is negative.
    #[error("{name} must be >= 0, got {value}")]
    Negative { name: &'static str, value: f64 },
    /// A value outside the range it may take.
    #[error("{name} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        name: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    /// A sequence that must not be empty is empty, or is too short for the operation.
    #[error("{name} needs at least {min} samples, got {len}")]
    TooShort {
        name: &'static str,
        len: usize,
        min: usize,
    },
    /// Two sequences that must have the same length do not.
    #[error("{name}: length mismatch, expected {expected}, got {got}")]
    LengthMismatch {
        name: &'static str,
        expected: usize,
        got: usize,
    },
    /// A trench shorter than the one cut it would take: the machine would dig the
    /// whole cut anyway.
    #[error(
        "a trench is at least one cut long: length_m = {length_m} m is shorter than the cut's {cut_length_m} m (for less, dig one cut)"
    )]
    ShorterThanACut { length_m: f64, cut_length_m: f64 },
    /// A trench whose length and tram distance make more cuts than allowed.
    #[error(
        "length_m = {length_m} m trammed tram_m = {tram_m} m apart makes {cuts} cuts, at most {max_cuts}: tram_m must be at least {min_tram_m:.3} m for this length"
    )]
    TooManyCuts {
        length_m: f64,
        tram_m: f64,
        cuts: usize,
        max_cuts: usize,
        min_tram_m: f64,
    },
    /// The arm cannot reach a point of the requested path.
    #[error(
        "point ({x_m:.3}, {y_m:.3}) m with bucket angle {theta_rad:.3} rad is out of the arm's reach"
    )]
    Unreachable { x_m: f64, y_m: f64, theta_rad: f64 },
    /// A least-squares problem has no unique solution (e.g. no excitation).
    #[error("{0}")]
    Degenerate(&'static str),
}

/// Check helpers used by every validating constructor.
pub fn finite(name: &'static str, value: f64) -> Result<f64, ParamError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ParamError::NotFinite { name, value })
    }
}

pub fn positive(name: &'static str, value: f64) -> Result<f64, ParamError> {
    finite(name, value)?;
    if value > 0.0 {
        Ok(value)
    } else {
        Err(ParamError::NotPositive { name, value })
    }
}

pub fn non_negative(name: &'static str, value: f64) -> Result<f64, ParamError> {
    finite(name, value)?;
    if value >= 0.0 {
        Ok(value)
    } else {
        Err(ParamError::Negative { name, value })
    }
}

pub fn min_len(name: &'static str, len: usize, min: usize) -> Result<(), ParamError> {
    if len >= min {
        Ok(())
    } else {
        Err(ParamError::TooShort { name, len, min })
    }
}
