//! Small continuous-time LTI toolkit for the analysis: rational transfer functions,
//! their frequency response, a controllable-canonical state-space realisation and its
//! exact zero-order-hold discretisation (matrix exponential of the augmented matrix
//! `[[A, B], [0, 0]]·h`, via nalgebra).

use nalgebra::{DMatrix, DVector};
use rustfft::num_complex::Complex64;
use serde::Serialize;

use crate::error::{ParamError, positive};

/// `G(s) = num(s) / den(s)`, coefficients highest power first.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransferFunction {
    pub num: Vec<f64>,
    pub den: Vec<f64>,
}

/// Magnitude and phase of a frequency response on a grid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrequencyResponse {
    pub omega_rad_per_s: Vec<f64>,
    /// |G(jω)|, linear.
    pub magnitude: Vec<f64>,
    /// arg G(jω), unwrapped along the grid, rad.
    pub phase_rad: Vec<f64>,
}

impl FrequencyResponse {
    /// 20 log10 |G(jω)|, dB.
    pub fn magnitude_db(&self) -> Vec<f64> {
        self.magnitude.iter().map(|m| 20.0 * m.log10()).collect()
    }
}

fn polyval(c: &[f64], s: Complex64) -> Complex64 {
    c.iter()
        .fold(Complex64::new(0.0, 0.0), |acc, &ci| acc * s + ci)
}

impl TransferFunction {
    /// Validated transfer function: finite coefficients, non-zero leading denominator
    /// coefficient, proper (deg num ≤ deg den).
    pub fn new(num: Vec<f64>, den: Vec<f64>) -> Result<Self, ParamError> {
        crate::error::min_len("den", den.len(), 1)?;
        crate::error::min_len("num", num.len(), 1)?;
        for &c in num.iter().chain(&den) {
            crate::error::finite("coefficient", c)?;
        }
        if den[0] == 0.0 {
            return Err(ParamError::Degenerate(
                "leading denominator coefficient is zero",
            ));
        }
        if num.len() > den.len() {
            return Err(ParamError::Degenerate(
                "transfer function is improper (deg num > deg den)",
            ));
        }
        Ok(Self { num, den })
    }

    /// G(s) at a complex s.
    pub fn eval(&self, s: Complex64) -> Complex64 {
        polyval(&self.num, s) / polyval(&self.den, s)
    }

    /// G(jω).
    pub fn at_omega(&self, omega_rad_per_s: f64) -> Complex64 {
        self.eval(Complex64::new(0.0, omega_rad_per_s))
    }

    /// Magnitude and unwrapped phase over `omega_rad_per_s` (ascending grid).
    pub fn frequency_response(&self, omega_rad_per_s: &[f64]) -> FrequencyResponse {
        let values: Vec<Complex64> = omega_rad_per_s.iter().map(|&w| self.at_omega(w)).collect();
        let magnitude = values.iter().map(|g| g.norm()).collect();
        let mut phase_rad = Vec::with_capacity(values.len());
        let mut offset = 0.0;
        let mut prev: Option<f64> = None;
        for g in &values {
            let raw = g.arg();
            if let Some(p) = prev {
                let mut jump = raw + offset - p;
                while jump > std::f64::consts::PI {
                    offset -= 2.0 * std::f64::consts::PI;
                    jump -= 2.0 * std::f64::consts::PI;
                }
                while jump < -std::f64::consts::PI {
                    offset += 2.0 * std::f64::consts::PI;
                    jump += 2.0 * std::f64::consts::PI;
                }
            }
            let unwrapped = raw + offset;
            phase_rad.push(unwrapped);
            prev = Some(unwrapped);
        }
        FrequencyResponse {
            omega_rad_per_s: omega_rad_per_s.to_vec(),
            magnitude,
            phase_rad,
        }
    }

    /// Controllable canonical realisation `ẋ = A x + B u`, `y = C x + D u`
    /// (the form of `scipy.signal.tf2ss`).
    pub fn state_space(&self) -> StateSpace {
        let lead = self.den[0];
        let den: Vec<f64> = self.den.iter().map(|c| c / lead).collect();
        let n = den.len() - 1;
        let mut num = vec![0.0; den.len() - self.num.len()];
        num.extend(self.num.iter().map(|c| c / lead));
        let d = num[0];
        let mut a = DMatrix::zeros(n, n);
        for j in 0..n {
            a[(0, j)] = -den[j + 1];
        }
        for i in 1..n {
            a[(i, i - 1)] = 1.0;
        }
        let mut b = DVector::zeros(n);
        if n > 0 {
            b[0] = 1.0;
        }
        let c = DVector::from_iterator(n, (0..n).map(|j| num[j + 1] - d * den[j + 1]));
        StateSpace { a, b, c, d }
    }
}

/// Single-input single-output state-space model.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub c: DVector<f64>,
    pub d: f64,
}

/// Exact ZOH discretisation `x[k+1] = Φ x[k] + Γ u[k]`, `y[k] = C x[k] + D u[k]`.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscreteStateSpace {
    pub phi: DMatrix<f64>,
    pub gamma: DVector<f64>,
    pub c: DVector<f64>,
    pub d: f64,
    pub period_s: f64,
}

impl StateSpace {
    /// Zero-order-hold discretisation at `period_s`: `exp([[A, B], [0, 0]] h)`
    /// = `[[Φ, Γ], [0, 1]]`.
    pub fn zoh(&self, period_s: f64) -> Result<DiscreteStateSpace, ParamError> {
        positive("period_s", period_s)?;
        let n = self.a.nrows();
        let mut m = DMatrix::zeros(n + 1, n + 1);
        m.view_mut((0, 0), (n, n)).copy_from(&(&self.a * period_s));
        for i in 0..n {
            m[(i, n)] = self.b[i] * period_s;
        }
        let e = m.exp();
        Ok(DiscreteStateSpace {
            phi: e.view((0, 0), (n, n)).into_owned(),
            gamma: DVector::from_iterator(n, (0..n).map(|i| e[(i, n)])),
            c: self.c.clone(),
            d: self.d,
            period_s,
        })
    }

    /// Eigenvalues of A (the poles).
    pub fn poles(&self) -> Vec<Complex64> {
        self.a.complex_eigenvalues().iter().copied().collect()
    }
}

impl DiscreteStateSpace {
    /// Response to a held input sequence from zero state.
    pub fn simulate(&self, u: &[f64]) -> Vec<f64> {
        let mut x = DVector::zeros(self.phi.nrows());
        u.iter()
            .map(|&uk| {
                let y = self.c.dot(&x) + self.d * uk;
                x = &self.phi * &x + &self.gamma * uk;
                y
            })
            .collect()
    }
}

/// `points` logarithmically spaced values from `start` to `stop` inclusive (both > 0).
pub fn log_grid(start: f64, stop: f64, points: usize) -> Result<Vec<f64>, ParamError> {
    positive("start", start)?;
    positive("stop", stop)?;
    crate::error::min_len("points", points, 2)?;
    if stop <= start {
        return Err(ParamError::OutOfRange {
            name: "stop",
            value: stop,
            min: start,
            max: f64::INFINITY,
        });
    }
    let (l0, l1) = (start.log10(), stop.log10());
    Ok((0..points)
        .map(|i| 10f64.powf(l0 + (l1 - l0) * i as f64 / (points - 1) as f64))
        .collect())
}
