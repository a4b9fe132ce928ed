//! The simulated machine's controls as the API sees them: the fault injection a client
//! asks for ([`SimFaults`]), the state it reads back ([`SimFaultState`]), and
//! [`SimControl`], the interface the virtual PLC implements and the API is handed. The
//! API names no PLC and no simulator: the binary wires the virtual PLC in (a real
//! machine has none, and the routes answer 404).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The simulated machine's controls, behind which the virtual PLC sits.
pub trait SimControl: Send + Sync + std::fmt::Debug {
    /// The injected faults, the radio e-stop and what the PLC did in its last cycle.
    fn state(&self) -> SimFaultState;

    /// Applies `faults` (absent fields stay as they are) and returns the new state;
    /// an invalid value is refused, naming its field, with nothing changed.
    fn inject(&self, faults: &SimFaults) -> Result<SimFaultState, InvalidSimFaults>;
}

/// A fault injection refused: what is wrong, naming the field (nothing was changed).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct InvalidSimFaults(pub String);

/// The simulated machine's fault injection (the virtual PLC's buttons). Every field
/// is optional: what is absent stays as it is.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SimFaults {
    /// Press (true) or release (false) the radio e-stop.
    pub radio_estop: Option<bool>,
    /// The PLC falls silent: no frame at all.
    pub plc_silent: Option<bool>,
    /// The encoder feedback frames stop.
    pub encoders_muted: Option<bool>,
    /// The PLC status frame (its heartbeat) stops.
    pub status_muted: Option<bool>,
    /// Faults in the controller's command frames on their way into the PLC
    /// (controller_heartbeat, valve_command_arm, valve_command_drive): the PLC's
    /// receiver rejects them, and neutralises the valves when no valid command has
    /// arrived for 100 ms.
    pub command_frames: Option<FrameFaultsBody>,
    /// Faults in the PLC's feedback frames on their way to the controller (plc_status,
    /// encoder_feedback, pressures_boom_stick, pressures_bucket_swing): the loop's
    /// receiver rejects and counts them (`/metrics`), and latches a fault when a
    /// message has had no valid frame for more than 5 ticks.
    pub feedback_frames: Option<FrameFaultsBody>,
}

/// The largest frame count a fault takes (10,000 s of one message at 100 Hz).
pub const MAX_FRAME_COUNT: u32 = 1_000_000;

/// Frame faults of one direction. Counts are per message: "every Nth frame" is every
/// Nth frame of each message. Absent fields stay as they are; 0 turns a fault off.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameFaultsBody {
    /// Corrupt the checksum (CRC) of every Nth frame (0: off; 1: every frame, a
    /// sustained stream of bad frames).
    #[schema(maximum = 1_000_000)]
    pub corrupt_every: Option<u32>,
    /// Corrupt the checksum of the next N frames (a burst; counts down as they pass,
    /// replacing a burst under way).
    #[schema(maximum = 1_000_000)]
    pub corrupt_burst: Option<u32>,
    /// After every Nth frame, send an old frame of the same message again (a replay;
    /// 0: off).
    #[schema(maximum = 1_000_000)]
    pub replay_every: Option<u32>,
    /// How old a replayed frame is, in frames of its message: 0 repeats the frame just
    /// sent (a duplicate), at most 8 (a 4-bit rolling counter cannot tell older frames
    /// from lost ones). Default 3.
    #[schema(maximum = 8)]
    pub replay_age: Option<u32>,
    /// Hold back every Nth frame and deliver it right after the next frame of its
    /// message (two frames out of order; 0: off).
    #[schema(maximum = 1_000_000)]
    pub reorder_every: Option<u32>,
    /// Only this message (its snake_case name, e.g. `encoder_feedback`), or `all`
    /// (the default) for every message of the direction.
    pub message: Option<String>,
}

/// What is injected into one direction's frames, and how many so far.
#[derive(Debug, Serialize, ToSchema)]
pub struct FrameFaultsView {
    pub corrupt_every: u32,
    /// Frames of the burst still to corrupt.
    pub corrupt_burst: u32,
    pub replay_every: u32,
    pub replay_age: u32,
    pub reorder_every: u32,
    /// The message affected, or `all`.
    pub message: String,
    /// Frames injected so far.
    pub injected: InjectedView,
}

/// Frames injected so far in one direction.
#[derive(Debug, Serialize, ToSchema)]
pub struct InjectedView {
    /// Sent with a corrupt checksum.
    pub corrupted: u64,
    /// Old frames sent again.
    pub replayed: u64,
    /// Frames delivered after the next one of their message.
    pub reordered: u64,
}

/// Currents, mA.
#[derive(Debug, Serialize, ToSchema)]
pub struct ValvesView {
    pub boom_ma: f64,
    pub stick_ma: f64,
    pub bucket_ma: f64,
    pub swing_ma: f64,
    pub track_left_ma: f64,
    pub track_right_ma: f64,
}

/// Receive counters of one message.
#[derive(Debug, Serialize, ToSchema)]
pub struct RxView {
    pub accepted: u64,
    /// Rejected: bad checksum, length or value.
    pub corrupt: u64,
    /// Rejected: a repeated or out-of-sequence rolling counter (replayed, reordered).
    pub repeated: u64,
    /// Inferred lost from counter jumps.
    pub lost: u64,
}

/// What the controller's messages did at the PLC.
#[derive(Debug, Serialize, ToSchema)]
pub struct PlcReceivedView {
    pub controller_heartbeat: RxView,
    pub valve_command_arm: RxView,
    pub valve_command_drive: RxView,
}

/// What the virtual PLC does (its last cycle), as its own instruments see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct PlcView {
    /// Cycles run.
    pub cycles: u64,
    /// The valves were driven in the last cycle.
    pub valves_enabled: bool,
    /// The currents applied to the valves in the last cycle (all 0: neutral).
    pub applied: ValvesView,
    /// No valid command was fresh in the last cycle: the PLC neutralised the valves.
    pub command_timeout: bool,
    /// Cycles neutralised for that reason so far.
    pub timeout_cycles: u64,
    /// The controller's frames it received.
    pub received: PlcReceivedView,
}

/// The virtual PLC's fault state.
#[derive(Debug, Serialize, ToSchema)]
pub struct SimFaultState {
    pub radio_estop: bool,
    pub plc_silent: bool,
    pub encoders_muted: bool,
    pub status_muted: bool,
    pub command_frames: FrameFaultsView,
    pub feedback_frames: FrameFaultsView,
    pub plc: PlcView,
}
