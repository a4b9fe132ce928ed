//! The realtime control loop: one thread, every period (10 ms) at an absolute
//! deadline, **read → update → write** (ros2_control's controller manager):
//!
//! 1. *read*: drain the bus (at most `rx_budget` frames) through the validating
//!    [`Receiver`] — stale, repeated and corrupt frames are rejected and counted;
//! 2. *update*: safety first (e-stop flag, PLC radio e-stop, bus, missed deadlines,
//!    PLC heartbeat, feedback staleness, the PLC reporting that no valid command
//!    reaches it — any of them latches a [`LoopFault`] and commands neutral), then an
//!    operator reset or abort, then the controller step with the measured period;
//! 3. *write*: the controller heartbeat (valve enable, e-stop request, state) and the
//!    arm and drive valve commands;
//!
//! then one [`TickTelemetry`] into the telemetry ring. Plans arrive prepared through a
//! bounded queue and leave, used, through another, so the tick never allocates or
//! frees; nothing in it locks, logs or touches a database (a test counts allocations).
//!
//! Architecture invariant: [`ControlLoop::tick`] is a pure function of its inputs —
//! the frames read, the queued plans, the [`LoopControl`] flags and the
//! [`TickInput`] — so a recorded run can be replayed tick for tick.
//!
//! States: the loop starts **latched** (docs/service.md: "on start-up the machine is latched
//! until reset"); an operator reset brings it **idle** when it is safe (no e-stop, the
//! PLC's status and the encoders fresh); an idle loop takes the next queued plan and
//! **runs** it, then holds neutral for the plan's settle ticks. A fault or an e-stop
//! latches: the plan is unloaded, queued plans are discarded, and a reset never resumes
//! them.

use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};

use arrayvec::ArrayVec;
use control_core::controller::{
    ArmCommand, ArmController, ControllerConfig, ControllerKind, Fault, JointSample, PassPlan,
    TickStatus, check_measurement,
};
use control_core::experiment::Experiment;
use control_core::sensors::EncoderCalibration;
use control_core::{ParamError, VALVE_LIMIT_MA};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::plan::{LoopPlan, PlanKind};
use super::record::FrameTap;
use super::sched::{RtPolicy, RtStatus};
use super::spsc::{self, Consumer, Producer};
use super::watchdog::{DeadlinePolicy, DeadlineWatchdog};
use super::{LOOP_PHASE_NS, PERIOD_NS};
use crate::can::{
    BusError, BusStats, CanBus, ControllerHeartbeat, ControllerState, EncoderFeedback, Message,
    MessageKind, PlcStatus, Receiver, ReceiverStats, RxStats, TxCounters, ValveCommands,
};
use crate::clock::{self, Cadence, Clock, NS_PER_US, Periodic};
use crate::sync::{AtomicBool, AtomicU64};

/// Queued plans the loop accepts: an approach, a pass and room to spare.
pub const PLAN_QUEUE_CAPACITY: usize = 4;
/// Used plans on their way back to be freed off the realtime thread.
pub const RETIRED_QUEUE_CAPACITY: usize = 16;
/// Telemetry samples the ring holds: 40 s at 100 Hz.
pub const TELEMETRY_CAPACITY: usize = 4096;
/// Events one tick can report (more are counted in [`Events::overflow`]).
pub const EVENTS_PER_TICK: usize = 12;
/// Consecutive PLC status frames reporting its command timeout before the loop latches
/// [`LoopFault::PlcCommandTimeout`] (or refuses a reset for it): the status the PLC sent
/// before it heard the loop's first frames says so once, at start-up.
pub const PLC_TIMEOUT_REPORTS: u32 = 2;
/// The messages the loop receives, in the order of [`TickTelemetry::rx_by_kind`].
pub const RX_KINDS: [MessageKind; 4] = [
    MessageKind::PlcStatus,
    MessageKind::EncoderFeedback,
    MessageKind::PressuresBoomStick,
    MessageKind::PressuresBucketSwing,
];

/// Timing and watchdog parameters of the loop (recorded with a candump recording:
/// a replay runs the watchdog the recorded loop ran).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopConfig {
    /// Tick period, ns (10 ms: 100 Hz, thesis Table A.2).
    pub period_ns: u64,
    /// Offset of the ticks within the period, ns (after the PLC's feedback).
    pub phase_ns: u64,
    /// Feedback (encoders, PLC status) older than this many ticks is stale: fault.
    pub stale_after_ticks: u32,
    /// A tick that wakes later than this after its deadline missed it, ns.
    pub deadline_slack_ns: u64,
    /// When missed deadlines become a fault.
    pub deadlines: DeadlinePolicy,
    /// Most frames read per tick (bounds the read phase).
    pub rx_budget: usize,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            period_ns: PERIOD_NS,
            phase_ns: LOOP_PHASE_NS,
            stale_after_ticks: 5,
            // A command later than a quarter period reaches the PLC after its cycle.
            deadline_slack_ns: PERIOD_NS / 4,
            deadlines: DeadlinePolicy::default(),
            rx_budget: 32,
        }
    }
}

impl LoopConfig {
    /// Period, µs.
    pub const fn period_us(&self) -> u64 {
        self.period_ns / NS_PER_US
    }

    /// Age beyond which feedback is stale, µs: more than `stale_after_ticks` ticks
    /// (half a period of margin for jitter of the tick times).
    pub const fn stale_after_us(&self) -> u64 {
        self.stale_after_ticks as u64 * self.period_us() + self.period_us() / 2
    }
}

/// Where an e-stop came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EStopSource {
    /// The API or any thread ([`LoopControl::estop`]).
    Api,
    /// The PLC's radio e-stop (reported in its status frame).
    Radio,
}

impl std::fmt::Display for EStopSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            EStopSource::Api => "API",
            EStopSource::Radio => "radio e-stop",
        })
    }
}

/// Why the loop latched to neutral. Cleared only by an operator reset.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Error)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LoopFault {
    /// Emergency stop.
    #[error(
        "e-stop from the {origin} (requested at tick {requested_tick}, neutral at tick {latched_tick})"
    )]
    EStop {
        /// API or radio.
        origin: EStopSource,
        /// The loop tick current when it was requested (the tick itself for radio).
        requested_tick: u64,
        /// The first tick that commanded neutral for it.
        latched_tick: u64,
    },
    /// No accepted encoder frame for more than `stale_after_ticks` ticks.
    #[error("encoder feedback stale: {}", age_text(*age_us))]
    FeedbackStale {
        /// Time since the last accepted frame, µs (`None`: never received).
        age_us: Option<u64>,
    },
    /// No accepted PLC status frame for more than `stale_after_ticks` ticks.
    #[error("PLC heartbeat lost: {}", age_text(*age_us))]
    PlcHeartbeatLost {
        /// Time since the last accepted status frame, µs.
        age_us: Option<u64>,
    },
    /// The PLC's status says, [`PLC_TIMEOUT_REPORTS`] times in a row, that it
    /// neutralised the valves because no valid command reached it for its command
    /// timeout (our frames are lost or rejected on the way: corrupt, repeated, out of
    /// sequence), although the loop sends them every tick.
    #[error("the PLC receives no valid command: it neutralised the valves (command timeout)")]
    PlcCommandTimeout,
    /// Repeated missed deadlines.
    #[error("missed deadlines: {consecutive} in a row, {in_window} in the window")]
    DeadlinesMissed {
        /// Consecutive misses.
        consecutive: u32,
        /// Misses in the window.
        in_window: u32,
    },
    /// The controller refused a measurement or period.
    #[error("controller fault: {fault}")]
    Controller {
        /// The controller's fault.
        fault: Fault,
    },
    /// The bus is gone.
    #[error("CAN bus disconnected")]
    BusDisconnected,
}

fn age_text(age_us: Option<u64>) -> String {
    match age_us {
        Some(us) => format!("no accepted frame for {} ms", us / 1000),
        None => "no frame ever accepted".to_owned(),
    }
}

/// Why a reset was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Error)]
#[serde(rename_all = "snake_case")]
pub enum ResetRefusal {
    /// The e-stop flag is still set.
    #[error("the e-stop is still requested")]
    EStopActive,
    /// The PLC reports the radio e-stop pressed.
    #[error("the radio e-stop is pressed")]
    RadioEStopPressed,
    /// Encoder feedback is stale.
    #[error("encoder feedback is stale")]
    FeedbackStale,
    /// The PLC's status is stale.
    #[error("the PLC's heartbeat is lost")]
    PlcHeartbeatLost,
    /// The PLC reports that no valid command reaches it.
    #[error("the PLC receives no valid command (command timeout)")]
    PlcCommandTimeout,
    /// The bus is gone.
    #[error("the CAN bus is disconnected")]
    BusDisconnected,
}

/// What the loop is doing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum LoopState {
    /// Neutral, valves disabled, until an operator reset (`fault` is `None` at
    /// start-up).
    Latched {
        /// What latched it.
        fault: Option<LoopFault>,
    },
    /// Neutral, valves enabled, waiting for a plan.
    Idle,
    /// Running (or settling after) a plan.
    Running {
        /// The plan.
        plan_id: u64,
        /// Which controller.
        kind: PlanKind,
    },
}

impl LoopState {
    /// The state as the heartbeat frame reports it.
    pub const fn controller_state(&self) -> ControllerState {
        match self {
            LoopState::Latched { fault: None } => ControllerState::Latched,
            LoopState::Latched { fault: Some(_) } => ControllerState::Fault,
            LoopState::Idle => ControllerState::Idle,
            LoopState::Running { .. } => ControllerState::Running,
        }
    }

    /// Whether the loop is latched.
    pub const fn is_latched(&self) -> bool {
        matches!(self, LoopState::Latched { .. })
    }
}

/// Something that happened in a tick.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum LoopEvent {
    /// A plan was loaded and ran its first sample.
    PlanLoaded {
        /// The plan.
        plan_id: u64,
    },
    /// A plan finished (after its settle ticks).
    PlanDone {
        /// The plan.
        plan_id: u64,
    },
    /// A plan was unloaded or dropped from the queue unfinished (latch, abort).
    PlanDiscarded {
        /// The plan.
        plan_id: u64,
    },
    /// The loop latched.
    Latched {
        /// Why.
        fault: LoopFault,
    },
    /// An operator reset was seen (`accepted` false: refused, see `refusal`).
    Reset {
        /// Whether the loop is now idle.
        accepted: bool,
        /// Why it was refused.
        refusal: Option<ResetRefusal>,
    },
    /// An abort was seen.
    Aborted,
    /// The e-stop flag changed.
    EStopFlag {
        /// Set or cleared.
        set: bool,
    },
}

/// What one tick commanded: its plan, the controller's command, the valves and the
/// heartbeat it sent.
#[derive(Debug)]
struct Commanded {
    plan_id: Option<u64>,
    command: ArmCommand,
    valves: ValveCommands,
    heartbeat: ControllerHeartbeat,
}

/// The events of one tick (fixed capacity, inline: no allocation).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Events {
    items: ArrayVec<LoopEvent, EVENTS_PER_TICK>,
    /// Events that did not fit.
    pub overflow: u32,
}

impl Events {
    fn push(&mut self, event: LoopEvent) {
        if self.items.try_push(event).is_err() {
            self.overflow += 1;
        }
    }

    /// The events in order.
    pub fn iter(&self) -> impl Iterator<Item = &LoopEvent> {
        self.items.iter()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// Everything one tick did, for the supervisor (drained from the telemetry ring).
#[derive(Clone, Debug, PartialEq)]
pub struct TickTelemetry {
    /// Loop tick index, from 0.
    pub tick: u64,
    /// The tick's time on the loop clock, µs.
    pub time_us: u64,
    /// The measured period handed to the controller, s.
    pub period_s: f64,
    /// How late the tick woke, ns.
    pub lateness_ns: u64,
    /// Deadlines missed at this tick (see [`super::watchdog`]).
    pub missed_deadlines: u32,
    /// State after the tick.
    pub state: LoopState,
    /// The plan that produced `command` (running or settling), if any.
    pub plan_id: Option<u64>,
    /// The controller's output (neutral when latched or idle).
    pub command: ArmCommand,
    /// What was sent to the valves.
    pub valves: ValveCommands,
    /// The heartbeat sent.
    pub heartbeat: ControllerHeartbeat,
    /// The latest accepted encoder frame.
    pub encoders: Option<EncoderFeedback>,
    /// The latest accepted PLC status.
    pub plc_status: Option<PlcStatus>,
    /// What happened.
    pub events: Events,
    /// Frames accepted since start.
    pub rx_accepted: u64,
    /// Frames rejected since start (stale counter, corrupt, unknown, wrong direction).
    pub rx_rejected: u64,
    /// Receive counters since start of each PLC → controller message, in the order
    /// of [`RX_KINDS`] (accepted, corrupt, repeated or out of sequence, lost).
    pub rx_by_kind: [RxStats; RX_KINDS.len()],
    /// Frames that could not be sent since start.
    pub tx_failed: u64,
    /// Telemetry samples dropped since start (ring full).
    pub telemetry_dropped: u64,
}

/// Flags shared between the loop and any thread (API, supervisor): lock-free.
#[derive(Debug, Default)]
pub struct LoopControl {
    estop: AtomicBool,
    /// E-stops asked so far: an e-stop that a reset cleared before any tick saw the
    /// flag still latches the next tick.
    estop_requests: AtomicU64,
    estop_request_tick: AtomicU64,
    reset_seq: AtomicU64,
    abort_seq: AtomicU64,
    shutdown: AtomicBool,
    tick: AtomicU64,
}

impl LoopControl {
    /// Emergency stop: the next tick commands neutral and asks the PLC to disable the
    /// valves; latched until [`LoopControl::reset`].
    pub fn estop(&self) {
        self.estop_request_tick
            .store(self.tick.load(Ordering::Acquire), Ordering::Release);
        self.estop.store(true, Ordering::Release);
        self.estop_requests.fetch_add(1, Ordering::AcqRel);
    }

    /// Whether the e-stop flag is set.
    pub fn is_estopped(&self) -> bool {
        self.estop.load(Ordering::Acquire)
    }

    /// Operator reset: clears the e-stop flag and asks the loop to leave its latched
    /// state (refused while unsafe; a reset never resumes a pass).
    pub fn reset(&self) {
        self.estop.store(false, Ordering::Release);
        self.reset_seq.fetch_add(1, Ordering::AcqRel);
    }

    /// Abort the running plan now (controlled stop to neutral, not a fault).
    pub fn abort(&self) {
        self.abort_seq.fetch_add(1, Ordering::AcqRel);
    }

    /// Replay only: sets the raw e-stop flag as a recording saw it (it cannot clear a
    /// latched e-stop: that takes a reset).
    pub(crate) fn replay_estop_flag(&self, set: bool) {
        self.estop.store(set, Ordering::Release);
    }

    /// Replay only: a reset request without touching the e-stop flag.
    pub(crate) fn replay_reset(&self) {
        self.reset_seq.fetch_add(1, Ordering::AcqRel);
    }

    /// Ask the loop thread to return at its next wake-up.
    pub fn shutdown(&self) {
        self.shutdown.store(true, Ordering::Release);
    }

    /// Whether a shutdown was asked.
    pub fn is_shutdown(&self) -> bool {
        self.shutdown.load(Ordering::Acquire)
    }

    /// The index of the tick last started.
    pub fn tick(&self) -> u64 {
        self.tick.load(Ordering::Acquire)
    }

    /// What a tick reads of the operator's e-stop and reset, in the order their rules
    /// need. The reset sequence comes before the e-stop flag: `reset` clears the flag
    /// before it counts, so a reset seen here is never refused for a flag it has
    /// already cleared. `seen_estop_requests` is the count of e-stops the loop has
    /// seen: one asked since counts even if a reset already cleared its flag (the
    /// e-stop wins). `tests/loom.rs` checks both rules in every interleaving.
    pub fn requests(&self, seen_estop_requests: &mut u64) -> Requests {
        let reset_seq = self.reset_seq.load(Ordering::Acquire);
        let estop_requests = self.estop_requests.load(Ordering::Acquire);
        let unseen_estop = estop_requests != *seen_estop_requests;
        *seen_estop_requests = estop_requests;
        Requests {
            reset_seq,
            estop: self.estop.load(Ordering::Acquire) || unseen_estop,
        }
    }
}

/// The operator's requests as one tick saw them ([`LoopControl::requests`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Requests {
    /// Resets asked so far.
    pub reset_seq: u64,
    /// The e-stop holds: its flag is set, or one was asked since the last tick.
    pub estop: bool,
}

/// The loop's ends of its queues.
#[derive(Debug)]
pub struct LoopEnds {
    /// Prepared plans in.
    pub plans: Consumer<LoopPlan>,
    /// Used plans out (id, plan), to be freed off-thread.
    pub retired: Producer<(u64, PassPlan)>,
    /// Telemetry out.
    pub telemetry: Producer<TickTelemetry>,
    /// Shared flags.
    pub control: Arc<LoopControl>,
}

/// The supervisor's ends of the loop's queues.
#[derive(Debug)]
pub struct SupervisorEnds {
    /// Prepared plans to the loop.
    pub plans: Producer<LoopPlan>,
    /// Used plans back (dropping them frees their memory here).
    pub retired: Consumer<(u64, PassPlan)>,
    /// Telemetry from the loop.
    pub telemetry: Consumer<TickTelemetry>,
    /// Shared flags.
    pub control: Arc<LoopControl>,
}

/// The queues between a loop and its supervisor.
pub fn channels() -> (LoopEnds, SupervisorEnds) {
    let (plans_tx, plans_rx) = spsc::channel(PLAN_QUEUE_CAPACITY);
    let (retired_tx, retired_rx) = spsc::channel(RETIRED_QUEUE_CAPACITY);
    let (telemetry_tx, telemetry_rx) = spsc::channel(TELEMETRY_CAPACITY);
    let control = Arc::new(LoopControl::default());
    (
        LoopEnds {
            plans: plans_rx,
            retired: retired_tx,
            telemetry: telemetry_tx,
            control: Arc::clone(&control),
        },
        SupervisorEnds {
            plans: plans_tx,
            retired: retired_rx,
            telemetry: telemetry_rx,
            control,
        },
    )
}

/// The inputs of one tick besides the bus and the queues.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickInput {
    /// The tick's time, µs on any monotonic base (the loop clock, or a log's).
    pub now_us: u64,
    /// How late the tick woke, ns (telemetry only).
    pub lateness_ns: u64,
    /// Deadlines missed since the previous tick (0: on time).
    pub missed_deadlines: u32,
}

/// What a loop thread reports when it returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LoopSummary {
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed.
    pub missed_deadlines: u64,
    /// Telemetry samples dropped (ring full).
    pub telemetry_dropped: u64,
    /// Used plans freed on the loop thread because their queue was full.
    pub retire_overflow: u64,
    /// Realtime scheduling obtained.
    pub rt: RtStatus,
    /// Frames dropped by the recording tap.
    pub recording_dropped: u64,
}

/// The plan being run.
#[derive(Clone, Copy, Debug)]
struct Active {
    id: u64,
    kind: PlanKind,
    settle_ticks: u32,
    finished_ticks: u32,
    tracks_ma: [f64; 2],
}

/// The realtime loop over a bus `B` (see the module doc).
#[derive(Debug)]
pub struct ControlLoop<B: CanBus> {
    config: LoopConfig,
    calibration: EncoderCalibration,
    bus: B,
    receiver: Receiver,
    tx: TxCounters,
    pass: ArmController,
    transit: ArmController,
    /// The identification experiment of an experiment plan, while one runs, and the
    /// angles its last tick measured (the jump check).
    experiment: Option<Experiment>,
    experiment_last_rad: Option<[f64; 3]>,
    state: LoopState,
    active: Option<Active>,
    encoders: Option<EncoderFeedback>,
    status: Option<PlcStatus>,
    /// Consecutive accepted status frames reporting the PLC's command timeout.
    plc_timeout_reports: u32,
    watchdog: DeadlineWatchdog,
    ends: LoopEnds,
    tap: Option<FrameTap>,
    seen_reset: u64,
    seen_abort: u64,
    seen_estop_requests: u64,
    estop_seen: bool,
    bus_disconnected: bool,
    tick: u64,
    last_time_us: Option<u64>,
    rx_errors: u64,
    tx_failed: u64,
    retire_overflow: u64,
}

impl<B: CanBus> ControlLoop<B> {
    /// A loop for `controller` on `bus`, reading encoders with `encoders`. It starts
    /// latched.
    pub fn new(
        bus: B,
        config: LoopConfig,
        controller: ControllerConfig,
        encoders: EncoderCalibration,
        ends: LoopEnds,
    ) -> Result<Self, ParamError> {
        let pass = ArmController::new(controller)?;
        let transit = ArmController::new(ControllerConfig {
            kind: ControllerKind::P,
            ..controller
        })?;
        let seen_reset = ends.control.reset_seq.load(Ordering::Acquire);
        let seen_abort = ends.control.abort_seq.load(Ordering::Acquire);
        let seen_estop_requests = ends.control.estop_requests.load(Ordering::Acquire);
        Ok(Self {
            config,
            calibration: encoders,
            bus,
            receiver: Receiver::for_controller(),
            tx: TxCounters::new(),
            pass,
            transit,
            experiment: None,
            experiment_last_rad: None,
            state: LoopState::Latched { fault: None },
            active: None,
            encoders: None,
            status: None,
            plc_timeout_reports: 0,
            watchdog: DeadlineWatchdog::new(config.deadlines),
            ends,
            tap: None,
            seen_reset,
            seen_abort,
            seen_estop_requests,
            estop_seen: false,
            bus_disconnected: false,
            tick: 0,
            last_time_us: None,
            rx_errors: 0,
            tx_failed: 0,
            retire_overflow: 0,
        })
    }

    /// Records every frame read and sent through `tap`.
    pub fn with_tap(mut self, tap: FrameTap) -> Self {
        self.tap = Some(tap);
        self
    }

    /// The state.
    pub fn state(&self) -> LoopState {
        self.state
    }

    /// Ticks run.
    pub fn ticks(&self) -> u64 {
        self.tick
    }

    /// The timing parameters.
    pub fn config(&self) -> &LoopConfig {
        &self.config
    }

    /// The shared flags.
    pub fn control(&self) -> &Arc<LoopControl> {
        &self.ends.control
    }

    /// The bus.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// The bus, mutably (replay feeds it).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    /// Receive counters.
    pub fn receiver_stats(&self) -> ReceiverStats {
        self.receiver.stats()
    }

    /// Transport counters.
    pub fn bus_stats(&self) -> BusStats {
        self.bus.stats()
    }

    /// Deadlines missed since start.
    pub fn missed_deadlines(&self) -> u64 {
        self.watchdog.total()
    }

    fn measured_rad(&self) -> [f64; 3] {
        match self.encoders {
            Some(e) => self
                .calibration
                .angles_rad([e.boom_count, e.stick_count, e.bucket_count]),
            // Never stepped into a controller: the loop cannot leave the latched state
            // without fresh encoder feedback.
            None => [f64::NAN; 3],
        }
    }

    fn retire(&mut self, id: u64, plan: Option<PassPlan>) {
        if let Some(plan) = plan
            && let Err(plan) = self.ends.retired.try_push((id, plan))
        {
            // The queue is sized so that this does not happen (the supervisor drains it
            // every period). Freeing the plan here would be a trip to the allocator on
            // the realtime thread, so it is leaked instead — bounded by how many plans
            // the supervisor can ever queue — and counted.
            std::mem::forget(plan);
            self.retire_overflow += 1;
        }
    }

    fn discard_queued(&mut self, events: &mut Events) {
        for _ in 0..PLAN_QUEUE_CAPACITY {
            let Some(plan) = self.ends.plans.pop() else {
                break;
            };
            events.push(LoopEvent::PlanDiscarded { plan_id: plan.id });
            self.retire(plan.id, Some(plan.plan));
        }
    }

    fn unload_active(&mut self, events: &mut Events, discarded: bool) {
        if let Some(active) = self.active.take() {
            let plan = match active.kind {
                PlanKind::Transit => self.transit.unload(),
                PlanKind::Pass => self.pass.unload(),
                PlanKind::Experiment => {
                    self.experiment = None;
                    None
                }
            };
            if discarded {
                events.push(LoopEvent::PlanDiscarded { plan_id: active.id });
            }
            self.retire(active.id, plan);
        }
    }

    fn latch(&mut self, fault: LoopFault, events: &mut Events) {
        self.unload_active(events, true);
        self.discard_queued(events);
        self.state = LoopState::Latched { fault: Some(fault) };
        events.push(LoopEvent::Latched { fault });
    }

    fn read(&mut self, now_us: u64) {
        for _ in 0..self.config.rx_budget.max(1) {
            match self.bus.try_recv() {
                Ok(Some(frame)) => {
                    if let Some(tap) = &mut self.tap {
                        tap.record(now_us, &frame);
                    }
                    match self.receiver.receive(&frame, now_us) {
                        Ok(Message::EncoderFeedback(e)) => self.encoders = Some(e),
                        Ok(Message::PlcStatus(s)) => {
                            self.plc_timeout_reports = if s.faults.command_timeout {
                                self.plc_timeout_reports.saturating_add(1)
                            } else {
                                0
                            };
                            self.status = Some(s);
                        }
                        // Pressures are telemetry for the supervisor's plots (not used by
                        // the arm controller); rejections are counted by the receiver.
                        Ok(_) | Err(_) => {}
                    }
                }
                Ok(None) => break,
                Err(BusError::Disconnected) => {
                    self.bus_disconnected = true;
                    break;
                }
                Err(_) => self.rx_errors += 1,
            }
        }
    }

    fn reset_refusal(&self, now_us: u64, estop_flag: bool) -> Option<ResetRefusal> {
        let stale_us = self.config.stale_after_us();
        if estop_flag {
            Some(ResetRefusal::EStopActive)
        } else if self.bus_disconnected {
            Some(ResetRefusal::BusDisconnected)
        } else if self
            .receiver
            .monitor(MessageKind::PlcStatus)
            .is_stale(now_us, stale_us)
        {
            Some(ResetRefusal::PlcHeartbeatLost)
        } else if self.status.is_some_and(|s| s.radio_estop_pressed) {
            Some(ResetRefusal::RadioEStopPressed)
        } else if self
            .receiver
            .monitor(MessageKind::EncoderFeedback)
            .is_stale(now_us, stale_us)
        {
            Some(ResetRefusal::FeedbackStale)
        } else if self.plc_timeout_reports >= PLC_TIMEOUT_REPORTS {
            Some(ResetRefusal::PlcCommandTimeout)
        } else {
            None
        }
    }

    fn check_faults(
        &self,
        now_us: u64,
        estop_flag: bool,
        deadline_trip: Option<super::watchdog::DeadlineTrip>,
    ) -> Option<LoopFault> {
        let stale_us = self.config.stale_after_us();
        let status = self.receiver.monitor(MessageKind::PlcStatus);
        let encoders = self.receiver.monitor(MessageKind::EncoderFeedback);
        if estop_flag {
            Some(LoopFault::EStop {
                origin: EStopSource::Api,
                requested_tick: self
                    .ends
                    .control
                    .estop_request_tick
                    .load(Ordering::Acquire)
                    .min(self.tick),
                latched_tick: self.tick,
            })
        } else if self.status.is_some_and(|s| s.radio_estop_pressed) {
            Some(LoopFault::EStop {
                origin: EStopSource::Radio,
                requested_tick: self.tick,
                latched_tick: self.tick,
            })
        } else if self.bus_disconnected {
            Some(LoopFault::BusDisconnected)
        } else if let Some(t) = deadline_trip {
            // Before staleness: a loop that did not run for a while finds its feedback
            // old too, but the cause is that it did not run.
            Some(LoopFault::DeadlinesMissed {
                consecutive: t.consecutive,
                in_window: t.in_window,
            })
        } else if status.is_stale(now_us, stale_us) {
            Some(LoopFault::PlcHeartbeatLost {
                age_us: status.age_us(now_us),
            })
        } else if encoders.is_stale(now_us, stale_us) {
            Some(LoopFault::FeedbackStale {
                age_us: encoders.age_us(now_us),
            })
        } else if self.plc_timeout_reports >= PLC_TIMEOUT_REPORTS {
            // The loop sends every tick, latched or not: a fresh status saying again
            // that nothing valid arrived for 100 ms means our frames do not get
            // through, and the valves no longer follow the plan.
            Some(LoopFault::PlcCommandTimeout)
        } else {
            None
        }
    }

    /// One tick of an experiment plan: its command while it runs, then neutral
    /// (`Finished`) through the plan's settle ticks; and whether it still runs. The
    /// measurement is checked as a controller's tick checks it (`check_measurement`
    /// with the loop's limits): a bad angle faults the tick, and the loop latches.
    fn experiment_tick(
        experiment: &mut Option<Experiment>,
        last_rad: &mut Option<[f64; 3]>,
        limits: &ControllerConfig,
        measured_rad: [f64; 3],
        period_s: f64,
    ) -> (ArmCommand, bool) {
        match experiment {
            Some(e) if !e.is_done() => {
                if let Some(fault) =
                    check_measurement(limits, last_rad.as_ref(), &measured_rad, period_s)
                {
                    *experiment = None;
                    return (
                        Self::neutral(TickStatus::Faulted(fault), measured_rad),
                        false,
                    );
                }
                *last_rad = Some(measured_rad);
                let sample = e.ticks_run() as usize;
                let reference = e.reference_rad();
                let valve_ma = e.step(measured_rad);
                let joints = std::array::from_fn(|i| JointSample {
                    reference_rad: reference[i],
                    measured_rad: measured_rad[i],
                    demand_ma: valve_ma[i],
                    valve_ma: valve_ma[i],
                    saturated: valve_ma[i].abs() >= VALVE_LIMIT_MA,
                    ..JointSample::default()
                });
                let command = ArmCommand {
                    valve_ma,
                    status: TickStatus::Running { sample },
                    joints,
                };
                (command, true)
            }
            _ => (Self::neutral(TickStatus::Finished, measured_rad), false),
        }
    }

    fn neutral(status: TickStatus, measured_rad: [f64; 3]) -> ArmCommand {
        ArmCommand {
            valve_ma: [0.0; 3],
            status,
            joints: measured_rad.map(|m| JointSample {
                measured_rad: m,
                ..JointSample::default()
            }),
        }
    }

    /// One tick: read → update → write, then telemetry. Allocation-free, and so is
    /// each of its steps.
    pub fn tick(&mut self, input: TickInput) {
        let now_us = input.now_us;
        let period_s = match self.last_time_us {
            Some(t) => now_us.saturating_sub(t) as f64 / 1e6,
            None => self.config.period_ns as f64 / 1e9,
        };
        self.last_time_us = Some(now_us);
        self.ends.control.tick.store(self.tick, Ordering::Release);
        let mut events = Events::default();

        // 1. read
        self.read(now_us);
        // 2. safety, operator requests
        let estop_flag = self.safety(now_us, input.missed_deadlines, &mut events);
        // 3. update
        let (command, plan_id) = self.update(period_s, &mut events);
        // 4. write
        let (valves, heartbeat) = self.write(now_us, &command, estop_flag);
        // 5. telemetry
        self.telemetry(
            &input,
            period_s,
            Commanded {
                plan_id,
                command,
                valves,
                heartbeat,
            },
            events,
        );
        self.tick += 1;
    }

    /// The tick's safety step: the operator's e-stop, reset and abort (read in the
    /// order [`LoopControl::requests`] gives), the watchdogs and the fault checks.
    /// Returns whether the e-stop holds.
    fn safety(&mut self, now_us: u64, missed_deadlines: u32, events: &mut Events) -> bool {
        let control = Arc::clone(&self.ends.control);
        let Requests {
            reset_seq,
            estop: estop_flag,
        } = control.requests(&mut self.seen_estop_requests);
        if estop_flag != self.estop_seen {
            self.estop_seen = estop_flag;
            events.push(LoopEvent::EStopFlag { set: estop_flag });
        }
        let mut deadline_trip = self.watchdog.record(missed_deadlines);
        if reset_seq != self.seen_reset {
            self.seen_reset = reset_seq;
            if self.state.is_latched() {
                let refusal = self.reset_refusal(now_us, estop_flag);
                if refusal.is_none() {
                    // Both were unloaded when the loop latched; nothing comes back.
                    let pass = self.pass.clear_fault();
                    self.retire(0, pass);
                    let transit = self.transit.clear_fault();
                    self.retire(0, transit);
                    // The reset forgives the misses that latched it, including the
                    // trip just counted from them: else a reset within a second of
                    // a stall would latch again at once.
                    self.watchdog.clear();
                    deadline_trip = None;
                    self.state = LoopState::Idle;
                }
                events.push(LoopEvent::Reset {
                    accepted: refusal.is_none(),
                    refusal,
                });
            }
        }
        if !self.state.is_latched()
            && let Some(fault) = self.check_faults(now_us, estop_flag, deadline_trip)
        {
            self.latch(fault, events);
        }
        let abort_seq = control.abort_seq.load(Ordering::Acquire);
        if abort_seq != self.seen_abort {
            self.seen_abort = abort_seq;
            if !self.state.is_latched() {
                self.unload_active(events, true);
                self.discard_queued(events);
                self.state = LoopState::Idle;
                events.push(LoopEvent::Aborted);
            }
        }

        estop_flag
    }

    /// The tick's update step: the next plan loaded if none runs, the active one
    /// stepped (neutral while latched or idle). Returns the command and its plan.
    fn update(&mut self, period_s: f64, events: &mut Events) -> (ArmCommand, Option<u64>) {
        let measured = self.measured_rad();
        let mut plan_id = None;
        let command = if self.state.is_latched() {
            // Plans queued while latched never run (a reset never resumes a pass).
            self.discard_queued(events);
            Self::neutral(TickStatus::Idle, measured)
        } else {
            if self.active.is_none()
                && let Some(plan) = self.ends.plans.pop()
            {
                // Another controller for this pass: built here without allocating (its
                // configuration was validated when the plan was built; an invalid one
                // keeps the loop's).
                if let Some(config) = plan.controller
                    && plan.kind == PlanKind::Pass
                    && *self.pass.config() != config
                    && let Ok(controller) = ArmController::new(config)
                {
                    let old = self.pass.unload();
                    self.retire(0, old);
                    self.pass = controller;
                }
                let old = match plan.kind {
                    PlanKind::Transit => self.transit.load(plan.plan, measured),
                    PlanKind::Pass => self.pass.load(plan.plan, measured),
                    // The experiment is the plan; its hold reference goes straight back.
                    PlanKind::Experiment => {
                        self.experiment = plan.experiment;
                        self.experiment_last_rad = None;
                        Some(plan.plan)
                    }
                };
                self.retire(plan.id, old);
                self.active = Some(Active {
                    id: plan.id,
                    kind: plan.kind,
                    settle_ticks: plan.settle_ticks,
                    finished_ticks: 0,
                    tracks_ma: plan.tracks_ma,
                });
                self.state = LoopState::Running {
                    plan_id: plan.id,
                    kind: plan.kind,
                };
                events.push(LoopEvent::PlanLoaded { plan_id: plan.id });
            }
            match self.active {
                Some(mut active) => {
                    plan_id = Some(active.id);
                    let (command, still_running) = match active.kind {
                        PlanKind::Transit => {
                            let command = self.transit.step(measured, period_s);
                            (command, self.transit.is_running())
                        }
                        PlanKind::Pass => {
                            let command = self.pass.step(measured, period_s);
                            (command, self.pass.is_running())
                        }
                        PlanKind::Experiment => Self::experiment_tick(
                            &mut self.experiment,
                            &mut self.experiment_last_rad,
                            self.transit.config(),
                            measured,
                            period_s,
                        ),
                    };
                    match command.status {
                        TickStatus::Faulted(fault) => {
                            self.latch(LoopFault::Controller { fault }, events);
                        }
                        TickStatus::Finished => active.finished_ticks += 1,
                        TickStatus::Running { .. } | TickStatus::Idle => {}
                    }
                    if !self.state.is_latched() {
                        if !still_running && active.finished_ticks >= active.settle_ticks {
                            self.unload_active(events, false);
                            events.push(LoopEvent::PlanDone { plan_id: active.id });
                            self.state = LoopState::Idle;
                        } else {
                            self.active = Some(active);
                        }
                    }
                    command
                }
                None => Self::neutral(TickStatus::Idle, measured),
            }
        };

        (command, plan_id)
    }

    /// The tick's write step: the valve commands (neutral unless a plan runs) and the
    /// heartbeat, sent; the frames sent are tapped for the recording.
    fn write(
        &mut self,
        now_us: u64,
        command: &ArmCommand,
        estop_flag: bool,
    ) -> (ValveCommands, ControllerHeartbeat) {
        let valves =
            if matches!(command.status, TickStatus::Running { .. }) && !self.state.is_latched() {
                let tracks_ma = self.active.map_or([0.0; 2], |a| a.tracks_ma);
                ValveCommands {
                    boom_ma: command.valve_ma[0],
                    stick_ma: command.valve_ma[1],
                    bucket_ma: command.valve_ma[2],
                    track_left_ma: tracks_ma[0],
                    track_right_ma: tracks_ma[1],
                    ..ValveCommands::NEUTRAL
                }
            } else {
                ValveCommands::NEUTRAL
            };
        let estop_latched = matches!(
            self.state,
            LoopState::Latched {
                fault: Some(LoopFault::EStop { .. })
            }
        );
        let heartbeat = ControllerHeartbeat {
            valve_enable_request: !self.state.is_latched() && !estop_flag,
            estop_request: estop_flag || estop_latched,
            state: self.state.controller_state(),
            counter: 0,
        };
        for frame in self.tx.controller_frames(heartbeat, &valves) {
            match self.bus.send(&frame) {
                Ok(()) => {
                    if let Some(tap) = &mut self.tap {
                        tap.record(now_us, &frame);
                    }
                }
                Err(BusError::Disconnected) => {
                    self.bus_disconnected = true;
                    self.tx_failed += 1;
                }
                Err(_) => self.tx_failed += 1,
            }
        }

        (valves, heartbeat)
    }

    /// The tick's telemetry, pushed for the supervisor (counted when its ring is full).
    fn telemetry(&mut self, input: &TickInput, period_s: f64, out: Commanded, events: Events) {
        let Commanded {
            plan_id,
            command,
            valves,
            heartbeat,
        } = out;
        let now_us = input.now_us;
        let rx = self.receiver.stats();
        let total = rx.total();
        let telemetry = TickTelemetry {
            tick: self.tick,
            time_us: now_us,
            period_s,
            lateness_ns: input.lateness_ns,
            missed_deadlines: input.missed_deadlines,
            state: self.state,
            plan_id,
            command,
            valves,
            heartbeat,
            encoders: self.encoders,
            plc_status: self.status,
            events,
            rx_accepted: total.accepted,
            rx_rejected: total.repeated
                + total.corrupt
                + rx.unknown_id
                + rx.wrong_direction
                + rx.not_data
                + self.rx_errors,
            rx_by_kind: RX_KINDS.map(|k| rx.kind(k)),
            tx_failed: self.tx_failed,
            telemetry_dropped: self.ends.telemetry.dropped(),
        };
        self.ends.telemetry.push_or_count(telemetry);
    }

    /// The loop thread's body: realtime scheduling when the clock is real (warnings
    /// logged here, before the first tick), then ticks at absolute deadlines until
    /// [`LoopControl::shutdown`].
    pub fn run<C: Clock>(self, clock: C, policy: RtPolicy) -> LoopSummary
    where
        B: Send + 'static,
    {
        let summary = Arc::new(OnceLock::new());
        let task = self.into_task(clock.now_ns(), clock.is_simulated(), Arc::clone(&summary));
        clock::drive(Box::new(task), clock, &policy, "rt-loop");
        summary.get().copied().unwrap_or_default()
    }

    /// The loop as a periodic task starting at `now_ns` (its thread's body without the
    /// thread, for [`Clock::attach`] or [`clock::drive`]); its summary goes to `summary`
    /// when it ends.
    pub fn into_task(
        self,
        now_ns: u64,
        simulated: bool,
        summary: Arc<OnceLock<LoopSummary>>,
    ) -> LoopTask<B> {
        let cadence = Cadence::after(now_ns, self.config.period_ns, self.config.phase_ns);
        tracing::info!(
            period_ns = cadence.period_ns,
            simulated,
            "control loop starting"
        );
        LoopTask {
            cadence,
            slack_ns: self.config.deadline_slack_ns,
            control: Arc::clone(&self.ends.control),
            inner: self,
            summary,
        }
    }

    fn summary(&self, rt: RtStatus) -> LoopSummary {
        LoopSummary {
            ticks: self.tick,
            missed_deadlines: self.watchdog.total(),
            telemetry_dropped: self.ends.telemetry.dropped(),
            retire_overflow: self.retire_overflow,
            rt,
            recording_dropped: self.tap.as_ref().map_or(0, FrameTap::dropped),
        }
    }
}

/// The control loop as a [`Periodic`] task: a tick at each deadline of its period, on
/// its own thread ([`ControlLoop::run`]) or inline on a simulated clock.
#[derive(Debug)]
pub struct LoopTask<B: CanBus> {
    inner: ControlLoop<B>,
    control: Arc<LoopControl>,
    cadence: Cadence,
    slack_ns: u64,
    summary: Arc<OnceLock<LoopSummary>>,
}

impl<B: CanBus + Send + 'static> Periodic for LoopTask<B> {
    fn next_deadline_ns(&self) -> u64 {
        self.cadence.deadline_ns
    }

    fn wake(&mut self, woke_ns: u64) -> bool {
        if self.control.is_shutdown() {
            return false;
        }
        let lateness_ns = self.cadence.woke(woke_ns);
        let wake = Wakeup::after(lateness_ns, self.cadence.period_ns, self.slack_ns);
        self.inner.tick(TickInput {
            now_us: woke_ns / NS_PER_US,
            lateness_ns,
            missed_deadlines: u32::try_from(wake.missed_deadlines).unwrap_or(u32::MAX),
        });
        true
    }

    fn finish(self: Box<Self>, rt: RtStatus) {
        let _ = self.summary.set(self.inner.summary(rt));
    }
}

/// How the loop counts a wake-up `lateness_ns` after its deadline: periods that passed
/// entirely are skipped (each one a missed deadline) and the tick runs for the latest
/// deadline passed, which is itself missed when it is more than the slack late. Public so
/// that a measurement of the platform beside the loop (the load test's probe) counts as
/// the loop does. (The next deadline is [`crate::clock::deadline_after_wake`]'s.)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Wakeup {
    /// Whole periods slept through.
    pub skipped_periods: u64,
    /// The skipped periods, and this tick's own deadline when it is more than the slack
    /// late.
    pub missed_deadlines: u64,
}

impl Wakeup {
    /// The wake-up `lateness_ns` after its deadline, for a loop of `period_ns` that
    /// tolerates `slack_ns` of lateness.
    pub fn after(lateness_ns: u64, period_ns: u64, slack_ns: u64) -> Self {
        let period_ns = period_ns.max(1);
        let skipped_periods = lateness_ns / period_ns;
        let residual_ns = lateness_ns - skipped_periods * period_ns;
        Self {
            skipped_periods,
            missed_deadlines: skipped_periods + u64::from(residual_ns > slack_ns),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wakeup_counts_the_periods_it_slept_through_and_its_own_lateness_beyond_the_slack() {
        let (period, slack) = (10_000_000, 2_500_000);
        let on_time = Wakeup::after(2_500_000, period, slack);
        assert_eq!(on_time.missed_deadlines, 0, "within the slack is on time");
        assert_eq!(Wakeup::after(2_500_001, period, slack).missed_deadlines, 1);
        let stalled = Wakeup::after(22_000_000, period, slack);
        assert_eq!(stalled.skipped_periods, 2);
        assert_eq!(
            stalled.missed_deadlines, 2,
            "2 ms into the third period is on time"
        );
        assert_eq!(Wakeup::after(25_000_000, period, slack).missed_deadlines, 3);
    }
}
