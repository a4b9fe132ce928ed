//! The virtual PLC: the simulated excavator (`excavator_sim::Excavator`) behind a
//! model of the thesis's Moog M2000 PLCs and safety cards (Appendix A), speaking the
//! frames of `deploy/excavator.dbc` on any [`CanBus`] — the mock hardware of
//! ros2_control, so the whole realtime path runs without a machine.
//!
//! Every cycle (100 Hz, at its own phase of the period): receive and validate the
//! controller's frames (stale, repeated and corrupt ones rejected and counted by the
//! [`Receiver`]); decide whether the valves may be driven; apply the commanded
//! currents (or neutral) to the simulator for one period; then send the status,
//! encoder and pressure frames of the new state.
//!
//! Like the real PLC and safety cards, it drives the valves only while
//! - the controller heartbeat and the arm command are fresh (received within the
//!   command timeout, 100 ms: the PLC holds the last command that long, then
//!   neutralises on its own and reports `FaultCommandTimeout` — the controller process
//!   may have died),
//! - the heartbeat asks for `ValveEnableRequest` and not `EStopRequest`,
//! - the radio e-stop is not pressed ([`PlcControl::press_radio_estop`]): pressing it
//!   neutralises the valves at the next cycle and asserts safety lines A–D in the
//!   status frame. The simulator models line C (spools centred); depressurising (A),
//!   locking (B) and stopping the engine (D) are reported but not simulated.
//!
//! For tests it can also fall silent, wholly or per message ([`PlcControl`]), and
//! have its frames corrupted, replayed or reordered either way ([`faults`]: the
//! [`FaultyBus`] that [`rig`] puts on its end of the bus). What it does — valves
//! driven, currents applied, the controller's frames it accepted and rejected — it
//! reports through [`PlcControl::readout`], and to the API as the
//! `excavator_protocol::sim::SimControl` it implements (`control.rs`).
//!
//! [`rig`] wires it to the realtime loop ([`VirtualRig`]); [`bench`](mod@bench) measures
//! the loop's lateness on it.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

pub use faults::{FaultyBus, FrameFaultSettings, FrameFaults, InjectedCounts};

use excavator_sim::{Excavator, SensorReadings, TruthState};
use serde::Serialize;

use excavator_rt::can::{
    ArmValveCommand, BoomStickPressures, BucketSwingPressures, BusError, BusStats, CanBus,
    ControllerHeartbeat, Direction, DriveValveCommand, EncoderFeedback, Message, MessageKind,
    PlcFaults, PlcFeedback, PlcStatus, Receiver, ReceiverStats, RxStats, SafetyLines, TxCounters,
    ValveCommands,
};
use excavator_rt::clock::{self, Cadence, Clock, NS_PER_US, Periodic};
use excavator_rt::sched::{RtPolicy, RtStatus};
use excavator_rt::{PERIOD_NS, PLC_PHASE_NS};

pub mod bench;
mod control;
pub mod faults;
pub mod rig;

pub use rig::{VirtualMachine, VirtualReport, VirtualRig, virtual_setup};

/// Supply pressure below which the PLC reports `FaultSupplyPressureLow`: the
/// accumulator pre-charge (Table A.2).
pub const SUPPLY_PRESSURE_LOW_PA: f64 = 7.0e6;

/// Timing of the virtual PLC.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct PlcConfig {
    /// Cycle period, ns (10 ms).
    pub period_ns: u64,
    /// Offset of the cycles within the period, ns (after the loop's commands).
    pub phase_ns: u64,
    /// Commands older than this are not applied: valves neutral, µs (100 ms).
    pub command_timeout_us: u64,
    /// Most frames read per cycle.
    pub rx_budget: usize,
}

impl Default for PlcConfig {
    fn default() -> Self {
        Self {
            period_ns: PERIOD_NS,
            phase_ns: PLC_PHASE_NS,
            command_timeout_us: 100_000,
            rx_budget: 32,
        }
    }
}

/// Buttons and fault injection of the virtual PLC, shared with any thread, and what
/// the PLC reports of itself.
#[derive(Debug)]
pub struct PlcControl {
    radio_estop: AtomicBool,
    mute_all: AtomicBool,
    mute_encoders: AtomicBool,
    mute_status: AtomicBool,
    shutdown: AtomicBool,
    commands: FrameFaults,
    feedback: FrameFaults,
    readout: PlcReadout,
    /// Where the simulated machine stands, m above its start (f64 bits).
    stand_height_m_bits: AtomicU64,
}

impl Default for PlcControl {
    fn default() -> Self {
        Self {
            radio_estop: AtomicBool::new(false),
            mute_all: AtomicBool::new(false),
            mute_encoders: AtomicBool::new(false),
            mute_status: AtomicBool::new(false),
            shutdown: AtomicBool::new(false),
            commands: FrameFaults::new(Direction::ControllerToPlc),
            feedback: FrameFaults::new(Direction::PlcToController),
            readout: PlcReadout::default(),
            stand_height_m_bits: AtomicU64::new(0.0_f64.to_bits()),
        }
    }
}

/// The controller → PLC messages, in the order of [`PlcReadout`]'s counters.
pub const COMMAND_KINDS: [MessageKind; 3] = [
    MessageKind::ControllerHeartbeat,
    MessageKind::ValveCommandArm,
    MessageKind::ValveCommandDrive,
];

/// What the virtual PLC did in its last cycle, updated every cycle (atomics: read it
/// from any thread; the fields are each current, not one snapshot).
#[derive(Debug, Default)]
pub struct PlcReadout {
    cycles: AtomicU64,
    valves_enabled: AtomicBool,
    command_timeout: AtomicBool,
    /// Currents applied, mA, as f64 bits: boom, stick, bucket, swing, left, right track.
    applied_ma_bits: [AtomicU64; 6],
    /// Per [`COMMAND_KINDS`]: accepted, corrupt, repeated, lost.
    rx: [[AtomicU64; 4]; 3],
    timeout_cycles: AtomicU64,
}

/// A [`PlcReadout`] read at once.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlcReading {
    /// Cycles run.
    pub cycles: u64,
    /// Whether the valves were driven in the last cycle.
    pub valves_enabled: bool,
    /// Whether the last cycle found no fresh command (neutralised on its own).
    pub command_timeout: bool,
    /// The currents applied in the last cycle, mA.
    pub applied: ValveCommands,
    /// Receive counters of the controller's messages, per [`COMMAND_KINDS`].
    pub received: [RxStats; 3],
    /// Cycles that neutralised the valves because no valid command was fresh.
    pub timeout_cycles: u64,
}

impl PlcReadout {
    fn update(
        &self,
        cycles: u64,
        status: &PlcStatus,
        applied: &ValveCommands,
        rx: &ReceiverStats,
        timeout_cycles: u64,
    ) {
        let a = applied;
        let currents = [
            a.boom_ma,
            a.stick_ma,
            a.bucket_ma,
            a.swing_ma,
            a.track_left_ma,
            a.track_right_ma,
        ];
        for (slot, v) in self.applied_ma_bits.iter().zip(currents) {
            slot.store(v.to_bits(), Ordering::Release);
        }
        for (slots, kind) in self.rx.iter().zip(COMMAND_KINDS) {
            let s = rx.kind(kind);
            for (slot, v) in slots
                .iter()
                .zip([s.accepted, s.corrupt, s.repeated, s.lost])
            {
                slot.store(v, Ordering::Release);
            }
        }
        self.valves_enabled
            .store(status.valves_enabled, Ordering::Release);
        self.command_timeout
            .store(status.faults.command_timeout, Ordering::Release);
        self.timeout_cycles.store(timeout_cycles, Ordering::Release);
        self.cycles.store(cycles, Ordering::Release);
    }

    /// The counters and the last cycle's figures.
    pub fn read(&self) -> PlcReading {
        let ma = |i: usize| f64::from_bits(self.applied_ma_bits[i].load(Ordering::Acquire));
        let mut received = [RxStats::default(); 3];
        for (r, slots) in received.iter_mut().zip(&self.rx) {
            let [accepted, corrupt, repeated, lost] =
                [0, 1, 2, 3].map(|i| slots[i].load(Ordering::Acquire));
            *r = RxStats {
                accepted,
                repeated,
                lost,
                corrupt,
            };
        }
        PlcReading {
            cycles: self.cycles.load(Ordering::Acquire),
            valves_enabled: self.valves_enabled.load(Ordering::Acquire),
            command_timeout: self.command_timeout.load(Ordering::Acquire),
            applied: ValveCommands {
                boom_ma: ma(0),
                stick_ma: ma(1),
                bucket_ma: ma(2),
                swing_ma: ma(3),
                track_left_ma: ma(4),
                track_right_ma: ma(5),
            },
            received,
            timeout_cycles: self.timeout_cycles.load(Ordering::Acquire),
        }
    }
}

impl PlcControl {
    /// Faults injected into the controller's frames before the PLC reads them.
    pub fn command_frames(&self) -> &FrameFaults {
        &self.commands
    }

    /// Faults injected into the PLC's frames as it sends them.
    pub fn feedback_frames(&self) -> &FrameFaults {
        &self.feedback
    }

    /// What the PLC did in its last cycle and what it received.
    pub fn readout(&self) -> PlcReading {
        self.readout.read()
    }

    /// Stands the simulated machine `height_m` above where it started from the next
    /// cycle (the operator drove it onto a mound or to the edge of a pit; see
    /// `Excavator::set_stand_height_m`): how `tune --sim-speed` digs its free-motion
    /// passes in the air. Set it only while the bucket is clear of the ground.
    pub fn set_stand_height_m(&self, height_m: f64) {
        if height_m.is_finite() {
            self.stand_height_m_bits
                .store(height_m.to_bits(), Ordering::Release);
        }
    }

    fn stand_height_m(&self) -> f64 {
        f64::from_bits(self.stand_height_m_bits.load(Ordering::Acquire))
    }

    /// Presses the radio e-stop (stays pressed until released).
    pub fn press_radio_estop(&self) {
        self.radio_estop.store(true, Ordering::Release);
    }

    /// Releases the radio e-stop (the controller stays latched until its reset).
    pub fn release_radio_estop(&self) {
        self.radio_estop.store(false, Ordering::Release);
    }

    /// Whether the radio e-stop is pressed.
    pub fn is_radio_estop_pressed(&self) -> bool {
        self.radio_estop.load(Ordering::Acquire)
    }

    /// Stops (or resumes) sending every frame: a PLC that died or a cut bus.
    pub fn set_silent(&self, silent: bool) {
        self.mute_all.store(silent, Ordering::Release);
    }

    /// Stops (or resumes) sending the encoder frame only.
    pub fn set_encoders_muted(&self, muted: bool) {
        self.mute_encoders.store(muted, Ordering::Release);
    }

    /// Stops (or resumes) sending the status frame (the PLC heartbeat) only.
    pub fn set_status_muted(&self, muted: bool) {
        self.mute_status.store(muted, Ordering::Release);
    }

    /// Whether the PLC sends nothing.
    pub fn is_silent(&self) -> bool {
        self.mute_all.load(Ordering::Acquire)
    }

    /// Whether the encoder frames are muted.
    pub fn encoders_muted(&self) -> bool {
        self.mute_encoders.load(Ordering::Acquire)
    }

    /// Whether the status frame is muted.
    pub fn status_muted(&self) -> bool {
        self.mute_status.load(Ordering::Acquire)
    }

    /// Asks the PLC thread to return at its next wake-up.
    pub fn shutdown(&self) {
        self.shutdown.store(true, Ordering::Release);
    }
}

/// Ground truth of the simulated machine for the supervisor of a simulated run (what a
/// survey would measure: never seen by the controller). Updated every cycle.
#[derive(Debug, Default)]
pub struct PlcProbe {
    cycles: AtomicU64,
    sim_time_s_bits: AtomicU64,
    dumped_m3_bits: AtomicU64,
    valves_enabled: AtomicBool,
    /// The terrain profile (world x, height), refreshed every [`TERRAIN_EVERY_CYCLES`].
    terrain: std::sync::Mutex<Arc<Vec<[f64; 2]>>>,
}

/// The terrain snapshot is refreshed this often, cycles (1 s of machine time).
pub const TERRAIN_EVERY_CYCLES: u64 = 100;
/// Spacing of the terrain snapshot's points, columns of the simulated ground (5 cm).
const TERRAIN_STRIDE: usize = 5;

impl PlcProbe {
    fn update(&self, truth: &TruthState, valves_enabled: bool) {
        self.sim_time_s_bits
            .store(truth.time_s.to_bits(), Ordering::Release);
        self.dumped_m3_bits
            .store(truth.dumped_m3.to_bits(), Ordering::Release);
        self.valves_enabled.store(valves_enabled, Ordering::Release);
        self.cycles.fetch_add(1, Ordering::AcqRel);
    }

    /// Refreshes the terrain snapshot from `machine` (the PLC thread, once a second;
    /// skipped rather than waited for when a reader holds it).
    fn update_terrain(&self, machine: &Excavator) {
        let points: Vec<[f64; 2]> = machine
            .ground()
            .profile()
            .step_by(TERRAIN_STRIDE)
            .map(|(x, h)| [x, h])
            .collect();
        if let Ok(mut t) = self.terrain.try_lock() {
            *t = Arc::new(points);
        }
    }

    /// The latest terrain profile: (world x, height) points, m.
    pub fn terrain(&self) -> Arc<Vec<[f64; 2]>> {
        self.terrain
            .lock()
            .map(|t| Arc::clone(&t))
            .unwrap_or_default()
    }

    /// Cycles run.
    pub fn cycles(&self) -> u64 {
        self.cycles.load(Ordering::Acquire)
    }

    /// Simulated time of the machine, s.
    pub fn sim_time_s(&self) -> f64 {
        f64::from_bits(self.sim_time_s_bits.load(Ordering::Acquire))
    }

    /// Bank volume dumped since the start, m³.
    pub fn dumped_m3(&self) -> f64 {
        f64::from_bits(self.dumped_m3_bits.load(Ordering::Acquire))
    }

    /// Whether the valves were driven in the last cycle.
    pub fn valves_enabled(&self) -> bool {
        self.valves_enabled.load(Ordering::Acquire)
    }
}

/// What one cycle did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlcCycle {
    /// Currents applied to the valves during the cycle, mA.
    pub applied: ValveCommands,
    /// The status sent after it.
    pub status: PlcStatus,
}

/// What a PLC thread reports when it returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PlcSummary {
    /// Cycles run.
    pub cycles: u64,
    /// Controller frames accepted.
    pub commands_accepted: u64,
    /// Controller frames rejected (repeated, corrupt, unknown, wrong direction).
    pub commands_rejected: u64,
    /// Cycles that neutralised the valves because commands had stopped.
    pub timeout_cycles: u64,
    /// Realtime scheduling obtained.
    pub rt: RtStatus,
}

/// The virtual PLC over a bus `B` (see the module doc).
#[derive(Debug)]
pub struct VirtualPlc<B: CanBus> {
    config: PlcConfig,
    bus: B,
    machine: Excavator,
    receiver: Receiver,
    tx: TxCounters,
    control: Arc<PlcControl>,
    probe: Arc<PlcProbe>,
    heartbeat: Option<ControllerHeartbeat>,
    arm: Option<ArmValveCommand>,
    drive: Option<DriveValveCommand>,
    applied: ValveCommands,
    status: PlcStatus,
    rejected_seen: u64,
    cycles: u64,
    timeout_cycles: u64,
}

fn rejected(stats: &ReceiverStats) -> u64 {
    let t = stats.total();
    t.repeated + t.corrupt + stats.unknown_id + stats.wrong_direction + stats.not_data
}

impl<B: CanBus> VirtualPlc<B> {
    /// A PLC driving `machine` on `bus`.
    pub fn new(bus: B, machine: Excavator, config: PlcConfig) -> Self {
        Self::with_control(bus, machine, config, Arc::new(PlcControl::default()))
    }

    /// A PLC driving `machine` on `bus`, with `control` as its buttons (shared with a
    /// [`FaultyBus`] under it).
    pub fn with_control(
        bus: B,
        machine: Excavator,
        config: PlcConfig,
        control: Arc<PlcControl>,
    ) -> Self {
        Self {
            config,
            bus,
            machine,
            receiver: Receiver::for_plc(),
            tx: TxCounters::new(),
            control,
            probe: Arc::new(PlcProbe::default()),
            heartbeat: None,
            arm: None,
            drive: None,
            applied: ValveCommands::NEUTRAL,
            status: PlcStatus::default(),
            rejected_seen: 0,
            cycles: 0,
            timeout_cycles: 0,
        }
    }

    /// The buttons and fault injection.
    pub fn control(&self) -> Arc<PlcControl> {
        Arc::clone(&self.control)
    }

    /// The ground-truth probe.
    pub fn probe(&self) -> Arc<PlcProbe> {
        Arc::clone(&self.probe)
    }

    /// The simulated machine.
    pub fn machine(&self) -> &Excavator {
        &self.machine
    }

    /// The currents applied in the last cycle.
    pub fn applied(&self) -> ValveCommands {
        self.applied
    }

    /// The last status sent.
    pub fn last_status(&self) -> PlcStatus {
        self.status
    }

    /// Receive counters.
    pub fn receiver_stats(&self) -> ReceiverStats {
        self.receiver.stats()
    }

    /// Transport counters.
    pub fn bus_stats(&self) -> BusStats {
        self.bus.stats()
    }

    fn receive(&mut self, now_us: u64) {
        for _ in 0..self.config.rx_budget.max(1) {
            match self.bus.try_recv() {
                Ok(Some(frame)) => match self.receiver.receive(&frame, now_us) {
                    Ok(Message::ControllerHeartbeat(m)) => self.heartbeat = Some(m),
                    Ok(Message::ValveCommandArm(m)) => self.arm = Some(m),
                    Ok(Message::ValveCommandDrive(m)) => self.drive = Some(m),
                    Ok(_) | Err(_) => {}
                },
                // A gone controller is handled like a silent one (command timeout).
                Ok(None) | Err(BusError::Disconnected) => break,
                Err(_) => {}
            }
        }
    }

    fn fresh(&self, kind: MessageKind, now_us: u64) -> bool {
        !self
            .receiver
            .monitor(kind)
            .is_stale(now_us, self.config.command_timeout_us)
    }

    fn status_for(&self, now_us: u64, supply_pa: f64) -> PlcStatus {
        let radio = self.control.is_radio_estop_pressed();
        let commands_fresh = self.fresh(MessageKind::ControllerHeartbeat, now_us)
            && self.fresh(MessageKind::ValveCommandArm, now_us);
        let requested = self
            .heartbeat
            .is_some_and(|h| h.valve_enable_request && !h.estop_request);
        let rejected_now = rejected(&self.receiver.stats());
        PlcStatus {
            radio_estop_pressed: radio,
            safety_lines: SafetyLines {
                a_depressurise: radio,
                b_lock_joints: radio,
                c_disable_valves: radio,
                d_stop_engine: radio,
            },
            valves_enabled: !radio && commands_fresh && requested,
            faults: PlcFaults {
                command_timeout: !commands_fresh,
                command_rejected: rejected_now > self.rejected_seen,
                supply_pressure_low: supply_pa < SUPPLY_PRESSURE_LOW_PA,
                ..PlcFaults::default()
            },
            supply_pressure_pa: supply_pa,
            counter: 0,
        }
    }

    /// Senses the machine and sends status, encoders and pressures (unless muted).
    pub fn publish(&mut self, now_us: u64) {
        let sensors = self.machine.read_sensors();
        let status = self.status_for(now_us, sensors.supply_pressure_pa);
        self.send_feedback(status, &sensors);
    }

    fn send_feedback(&mut self, status: PlcStatus, sensors: &SensorReadings) {
        self.status = status;
        self.rejected_seen = rejected(&self.receiver.stats());
        let [c0, c1, c2] = sensors.encoder_counts;
        let p = sensors.port_pressure_pa;
        let feedback = PlcFeedback {
            status,
            encoders: EncoderFeedback {
                boom_count: c0,
                stick_count: c1,
                bucket_count: c2,
                counter: 0,
            },
            boom_stick: BoomStickPressures {
                boom_a_pa: p[0][0],
                boom_b_pa: p[0][1],
                stick_a_pa: p[1][0],
                stick_b_pa: p[1][1],
                counter: 0,
            },
            // The simulator has no swing motor: its ports read tank pressure.
            bucket_swing: BucketSwingPressures {
                bucket_a_pa: p[2][0],
                bucket_b_pa: p[2][1],
                swing_a_pa: 0.0,
                swing_b_pa: 0.0,
                counter: 0,
            },
        };
        if self.control.mute_all.load(Ordering::Acquire) {
            return;
        }
        let mute_status = self.control.mute_status.load(Ordering::Acquire);
        let mute_encoders = self.control.mute_encoders.load(Ordering::Acquire);
        // `plc_frames` order: status, encoders, boom/stick and bucket/swing pressures.
        let muted = [mute_status, mute_encoders, false, false];
        for (frame, muted) in self.tx.plc_frames(&feedback).iter().zip(muted) {
            if !muted {
                // A full or gone bus drops the frame (counted by the transport).
                let _ = self.bus.send(frame);
            }
        }
    }

    /// One cycle at `now_us`: receive, decide, apply for one period, sense, send.
    pub fn cycle(&mut self, now_us: u64) -> PlcCycle {
        self.receive(now_us);
        let supply_pa = self.machine.truth().supply_pressure_pa;
        let status = self.status_for(now_us, supply_pa);
        self.applied = if status.valves_enabled {
            match self.arm {
                Some(arm) => {
                    let drive = self
                        .drive
                        .filter(|_| self.fresh(MessageKind::ValveCommandDrive, now_us))
                        .unwrap_or_default();
                    ValveCommands::from_frames(&arm, &drive)
                }
                None => ValveCommands::NEUTRAL,
            }
        } else {
            ValveCommands::NEUTRAL
        };
        if status.faults.command_timeout {
            self.timeout_cycles += 1;
        }
        let period_s = self.config.period_ns as f64 / 1e9;
        let stand_height_m = self.control.stand_height_m();
        if stand_height_m != self.machine.stand_height_m() {
            self.machine.set_stand_height_m(stand_height_m);
        }
        // The tracks: travel speed proportional to the mean track command (the
        // simulator has no track hydraulics; Table A.2's 1.8 km/h at full command).
        let track_ma = 0.5 * (self.applied.track_left_ma + self.applied.track_right_ma);
        if track_ma != 0.0 {
            let speed_m_per_s = self.machine.spec().travel_speed_m_per_s
                * (track_ma / control_core::VALVE_LIMIT_MA).clamp(-1.0, 1.0);
            self.machine.travel(speed_m_per_s * period_s);
        }
        self.machine.step(
            [
                self.applied.boom_ma,
                self.applied.stick_ma,
                self.applied.bucket_ma,
            ],
            period_s,
        );
        let sensors = self.machine.read_sensors();
        let status = PlcStatus {
            supply_pressure_pa: sensors.supply_pressure_pa,
            ..status
        };
        self.send_feedback(status, &sensors);
        self.cycles += 1;
        self.probe
            .update(&self.machine.truth(), status.valves_enabled);
        self.control.readout.update(
            self.cycles,
            &status,
            &self.applied,
            &self.receiver.stats(),
            self.timeout_cycles,
        );
        PlcCycle {
            applied: self.applied,
            status,
        }
    }

    /// The PLC thread's body: feedback of the initial state at once, then a cycle
    /// every period at absolute deadlines until [`PlcControl::shutdown`].
    pub fn run<C: Clock>(self, clock: C, policy: RtPolicy) -> PlcSummary
    where
        B: Send + 'static,
    {
        let summary = Arc::new(OnceLock::new());
        let task = self.into_task(clock.now_ns(), Arc::clone(&summary));
        clock::drive(Box::new(task), clock, &policy, "virtual-plc");
        summary.get().copied().unwrap_or_default()
    }

    /// The PLC as a periodic task from `now_ns`: sends the feedback of the initial state
    /// at once, then cycles at its deadlines (its thread's body without the thread, for
    /// [`Clock::attach`] or [`clock::drive`]); its summary goes to `summary` at the end.
    pub fn into_task(mut self, now_ns: u64, summary: Arc<OnceLock<PlcSummary>>) -> PlcTask<B> {
        let cadence = Cadence::after(now_ns, self.config.period_ns, self.config.phase_ns);
        self.publish(now_ns / NS_PER_US);
        self.probe
            .update(&self.machine.truth(), self.status.valves_enabled);
        self.probe.update_terrain(&self.machine);
        PlcTask {
            cadence,
            plc: self,
            summary,
        }
    }
}

/// The virtual PLC as a [`Periodic`] task: a cycle at each deadline of its period, on
/// its own thread ([`VirtualPlc::run`]) or inline on a simulated clock.
#[derive(Debug)]
pub struct PlcTask<B: CanBus> {
    plc: VirtualPlc<B>,
    cadence: Cadence,
    summary: Arc<OnceLock<PlcSummary>>,
}

impl<B: CanBus + Send + 'static> Periodic for PlcTask<B> {
    fn next_deadline_ns(&self) -> u64 {
        self.cadence.deadline_ns
    }

    fn wake(&mut self, woke_ns: u64) -> bool {
        let plc = &mut self.plc;
        if plc.control.shutdown.load(Ordering::Acquire) {
            return false;
        }
        plc.cycle(woke_ns / NS_PER_US);
        if plc.cycles.is_multiple_of(TERRAIN_EVERY_CYCLES) {
            plc.probe.update_terrain(&plc.machine);
        }
        // A cycle woken more than a period late skips the periods it missed.
        self.cadence.woke(woke_ns);
        true
    }

    fn finish(self: Box<Self>, rt: RtStatus) {
        let plc = &self.plc;
        let stats = plc.receiver.stats();
        let _ = self.summary.set(PlcSummary {
            cycles: plc.cycles,
            commands_accepted: stats.total().accepted,
            commands_rejected: rejected(&stats),
            timeout_cycles: plc.timeout_cycles,
            rt,
        });
    }
}
