//! The machine interface's realtime side (docs/service.md "Realtime thread"): one control
//! loop thread at 100 Hz — read feedback → controller step → write commands — talking
//! to the bus only through `CanBus`, with everything it needs prepared off-thread.
//!
//! ```text
//!  supervisor thread (PassRunner)            realtime thread (ControlLoop)      virtual PLC thread
//!  plans: reference, u_ff, ILC  ──SPSC──▶    read → update → write  ◀──CAN──▶  simulator + safety
//!  PassRecord, ILC update, metrics ◀─SPSC─   telemetry ring, used plans back
//!  e-stop / reset / abort  ──atomics──▶      (no alloc, lock, log, IO)         ─▶ candump writer
//! ```
//!
//! - [`can`]: our CAN protocol (`deploy/excavator.dbc`): codec, receive checks,
//!   transports, candump logs.
//! - [`clock`]: the injected clock (real `CLOCK_MONOTONIC`, or simulated time at a
//!   speed factor).
//! - [`control_loop`]: the loop, its watchdogs and e-stop ([`ControlLoop`],
//!   [`LoopControl`], [`TickTelemetry`]).
//! - [`plan`]: plans and how they are built ([`PlanContext`]).
//! - [`runner`]: the supervisor side of a pass ([`PassRunner`]).
//! - [`rig`]: wiring of loop, recorder, runner and a peer thread on a clock ([`Rig`]);
//!   the virtual PLC's wiring is `excavator_plc::VirtualRig`, in a crate of its own:
//!   this one never names the simulator.
//! - [`record`], [`replay`]: candump recording (`--candump`) and replay.
//! - [`spsc`], [`watchdog`], [`sched`]: bounded queues, the missed-deadline policy,
//!   SCHED_FIFO and memory locking.
//!
//! On the real clock the loop and the virtual PLC each have their thread, as drawn. On a
//! simulated clock they are inline tasks of the clock ([`clock::Periodic`]), run on the
//! supervisor's thread whenever its sleep passes their deadlines — the same events in the
//! same order, without a thread hand-off at each.
//!
//! Phases within each 10 ms period, the same on the real and the simulated clock:
//! the PLC cycles at 5 ms (commands in, one period of the machine, feedback out), the
//! loop ticks at 2.5 ms (feedback of the PLC's last cycle in, commands out), the
//! supervisor wakes at 7.5 ms. So the loop always reads the PLC's newest feedback and
//! the PLC applies the command computed from it — the order of a lockstep simulation.

pub mod can;
pub mod clock;
pub mod control_loop;
pub mod plan;
pub mod record;
pub mod replay;
pub mod rig;
pub mod runner;
pub mod sched;
pub mod spsc;
mod sync;
pub mod watchdog;

pub use control_loop::{
    ControlLoop, EStopSource, LoopConfig, LoopControl, LoopEvent, LoopFault, LoopState, Requests,
    ResetRefusal, TickInput, TickTelemetry, Wakeup, channels,
};
pub use plan::{LoopPlan, PlanContext, PlanKind, PlanSpec, Waypoint};
pub use rig::{Peer, Rig, RigConfig, RigReport, RunOrigin};
pub use runner::{GroundTruth, PassReport, PassRunner, RunError};

/// The control period, ns (100 Hz, thesis Table A.2).
pub const PERIOD_NS: u64 = control_core::CONTROL_PERIOD_NS;
/// The loop's ticks within the period, ns.
pub const LOOP_PHASE_NS: u64 = PERIOD_NS / 4;
/// The virtual PLC's cycles within the period, ns.
pub const PLC_PHASE_NS: u64 = PERIOD_NS / 2;
/// The supervisor's wake-ups within the period, ns.
pub const SUPERVISOR_PHASE_NS: u64 = 3 * PERIOD_NS / 4;
