//! What the supervisor reacts to: commands, and what the machine reports.

use std::time::Duration;

use control_core::controller::ControllerKind;
use excavator_protocol::PassId;
use excavator_rt::EStopSource;

use super::{AbortReason, CutPlan, TrenchPlan};

/// What a command asks.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    /// One pass with `controller`.
    DigPass { controller: ControllerKind },
    /// Passes until the target or the limit.
    AutoCut {
        controller: ControllerKind,
        plan: CutPlan,
    },
    /// Cuts until the length is covered.
    AutoTrench {
        controller: ControllerKind,
        plan: CutPlan,
        trench: TrenchPlan,
    },
    /// Stop after the current pass.
    Stop,
    /// Abort now (controlled stop to neutral).
    Abort,
    /// Travel by `dx_m` along the trench line (negative: backwards).
    Tram { dx_m: f64 },
    /// Emergency stop.
    EStop { reason: String },
    /// Operator reset of a latched machine: of latch `latch_id` (`None`: whatever is
    /// latched, the deprecated form without a body).
    Reset { latch_id: Option<u64> },
    /// Resume an auto cut or trench paused for presence lost.
    Resume,
}

impl Command {
    /// The command's name in logs.
    pub fn name(&self) -> &'static str {
        match self {
            Command::DigPass { .. } => "dig_pass",
            Command::AutoCut { .. } => "auto_cut",
            Command::AutoTrench { .. } => "auto_trench",
            Command::Stop => "stop",
            Command::Abort => "abort",
            Command::Tram { .. } => "tram",
            Command::EStop { .. } => "estop",
            Command::Reset { .. } => "reset",
            Command::Resume => "resume",
        }
    }
}

/// Why the loop latched, as the machine reports it.
#[derive(Clone, Debug, PartialEq)]
pub enum Latch {
    /// An e-stop (API or radio) took effect.
    EStop {
        message: String,
        /// Set through the API (its command brings the reason), not the radio.
        from_api: bool,
    },
    /// A fault (watchdog, bus, controller).
    Fault { message: String },
}

/// An e-stop the loop latched on, as it reports it: when it was asked and when it took
/// effect. The supervisor turns it into the latch, its event and its latency.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EStopReport {
    /// The API or the PLC's radio e-stop.
    pub origin: EStopSource,
    /// The tick that saw the request.
    pub requested_tick: u64,
    /// The tick that commanded neutral.
    pub latched_tick: u64,
    /// When the API asked, on the loop's clock (since its start; none for the radio).
    pub requested_at: Option<Duration>,
    /// When the loop latched, on the same clock.
    pub latched_at: Duration,
}

/// How long an e-stop took, from the request to the tick that commanded neutral.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EStopLatency {
    pub origin: EStopSource,
    pub requested_tick: u64,
    pub latched_tick: u64,
    pub ticks: u64,
    /// Measured on the loop's clock when the request's time is known, else the ticks
    /// times the control period.
    pub took: Duration,
    /// `took` was measured (not derived from the ticks).
    pub measured: bool,
}

impl EStopReport {
    /// The latency, measured when the request's time is known (and not after the
    /// latch: the clocks of an earlier run do not count).
    pub fn latency(&self) -> EStopLatency {
        let ticks = self.latched_tick.saturating_sub(self.requested_tick);
        let measured = self
            .requested_at
            .and_then(|at| self.latched_at.checked_sub(at));
        EStopLatency {
            origin: self.origin,
            requested_tick: self.requested_tick,
            latched_tick: self.latched_tick,
            ticks,
            took: measured.unwrap_or_else(|| {
                Duration::from_nanos(ticks.saturating_mul(control_core::CONTROL_PERIOD_NS))
            }),
            measured: measured.is_some(),
        }
    }
}

/// How a pass ended, as the machine reports it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PassEnd {
    /// Every sample ran; its d_xy RMS.
    Completed { dxy_rms_m: f64 },
    /// It stopped early.
    Aborted { reason: AbortReason },
}

/// Everything the supervisor reacts to.
#[derive(Clone, Debug, PartialEq)]
pub enum Input {
    /// An operator's (or any role's, for e-stop) command.
    Command(Command),
    /// The machine finished a pass job (`error`: what stopped it early, if anything).
    PassEnded {
        pass_id: PassId,
        end: PassEnd,
        error: Option<String>,
    },
    /// The machine finished a tram job (`ok` false: it did not complete), having
    /// travelled `travelled_m`.
    TramEnded { ok: bool, travelled_m: f64 },
    /// The machine answered a reset (`Err`: refused, with the reason).
    ResetAnswered(Result<(), String>),
    /// The loop latched on its own (radio e-stop, watchdog, fault) or for our e-stop.
    Latched(Latch),
    /// The loop latched on an e-stop (API or radio), with its timing.
    EStopLatched(EStopReport),
    /// A shutdown has begun (its stop is on its way to the loop); `Shutdown` follows.
    ShutdownBegun,
    /// The service is shutting down.
    Shutdown,
    /// Whether an operator is present (heartbeats within the timeout), when it changes.
    Presence { present: bool },
}
