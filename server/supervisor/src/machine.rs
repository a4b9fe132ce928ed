//! The machine thread: owns the [`Machine`] the binary handed it (the control loop
//! thread on a bus, the pass runner; SocketCAN to the PLCs or the virtual PLC, which
//! this crate never sees) and runs the supervisor's jobs on it, one at a time,
//! through the realtime path only. Between jobs it keeps draining the loop's
//! telemetry. It publishes live frames (decimated to 25 Hz) for the stream and
//! reports what the supervisor must know: a job's end, and every latch of the loop.
//!
//! E-stop and abort never wait for this thread: the API sets the loop's atomic flags
//! directly ([`MachineHandle::estop`], [`MachineHandle::abort`]); the next control
//! tick acts on them.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, sync_channel};
use std::thread::JoinHandle;

use control_core::controller::{ControllerKind, TickStatus};
use control_core::kinematics::ArmGeometry;
use control_core::metrics::PassRecord;
use control_core::sequence::PassOutcome;
pub use excavator_protocol::{LiveFrame, LiveJoint, SceneView, TerrainView};
use tokio::sync::{broadcast, mpsc, oneshot};

use super::transitions::AbortReason;
use excavator_protocol::{CutId, PassId, TrenchId};
use excavator_rt::clock::{Clock, RealClock};
use excavator_rt::{
    LoopControl, LoopEvent, LoopFault, LoopState, PassRunner, Rig, RigConfig, RunError,
    TickTelemetry,
};

/// Jobs the machine queue holds (the supervisor runs one activity at a time).
pub const JOB_QUEUE_CAPACITY: usize = 8;
/// Reports the supervisor's queue holds.
pub const REPORT_QUEUE_CAPACITY: usize = 64;
/// Live frames the stream's ring holds (slow clients lag behind and are dropped).
pub const LIVE_CAPACITY: usize = 256;
/// One live frame every this many ticks (25 Hz at 100 Hz).
pub const LIVE_EVERY_TICKS: u64 = 4;

/// What the machine is asked to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Job {
    /// Operator reset of the latched loop.
    Reset,
    /// One pass with `controller`, after forgetting what the ILC learned if `ilc_reset`.
    Pass {
        pass_id: PassId,
        cut_id: Option<CutId>,
        trench_id: Option<TrenchId>,
        controller: ControllerKind,
        ilc_reset: bool,
    },
    /// Tram by `dx_m` (negative: backwards).
    Tram { dx_m: f64 },
}

/// How a pass job ended.
#[derive(Clone, Debug)]
pub struct PassDone {
    pub pass_id: PassId,
    /// Metrics (complete pass, or up to a latch); `None` when it never started.
    pub outcome: Option<PassOutcome>,
    /// The samples (when it ran).
    pub record: Option<PassRecord>,
    /// Why it stopped early.
    pub aborted: Option<AbortReason>,
    /// What went wrong, for the event log.
    pub error: Option<String>,
}

/// What the machine thread tells the supervisor.
#[derive(Clone, Debug)]
pub enum Report {
    /// A reset was answered.
    ResetAnswered(Result<(), String>),
    /// A pass job ended.
    PassDone(Box<PassDone>),
    /// A tram job ended, having travelled `travelled_m`.
    TramDone {
        result: Result<(), String>,
        travelled_m: f64,
    },
    /// The loop latched (any cause), at loop tick `tick`, time `time_us`.
    Latched {
        fault: LoopFault,
        tick: u64,
        time_us: u64,
    },
    /// The machine thread stopped (the rig failed); the loop is gone.
    Stopped(String),
}

/// What the machine thread publishes for the stream: its `telemetry`, `terrain` and
/// `scene` messages.
pub type Live = excavator_protocol::StreamMessage;

/// The latest `scene` and `terrain` stream messages, as sent: written by the machine
/// thread itself, so a client that connects later (or a relay that fell behind) always
/// finds them.
#[derive(Debug, Default)]
pub struct SceneCache {
    pub scene: Option<crate::actor::StreamText>,
    pub terrain: Option<crate::actor::StreamText>,
}

impl SceneCache {
    /// The messages a new client needs to draw the side view, in order.
    pub fn messages(&self) -> Vec<crate::actor::StreamText> {
        self.scene
            .iter()
            .chain(self.terrain.iter())
            .cloned()
            .collect()
    }
}

/// What the service says of the machine it was handed: the bus and the clock it runs on.
#[derive(Clone, Debug)]
pub struct MachineInfo {
    /// Human description of what is behind the bus ("virtual PLC", "SocketCAN can0").
    pub transport: String,
    /// Simulated-time speed factor, if the machine runs on a simulated clock.
    pub sim_speed: Option<f64>,
    /// The loop's clock when it is the real one: API e-stop requests are stamped on it,
    /// for the e-stop latency.
    pub realtime: Option<RealClock>,
}

/// A started machine: the loop on a bus, whatever is behind it. The binary picks the bus
/// (SocketCAN, or the virtual PLC and its simulator) and hands the supervisor one of
/// these; the supervisor never knows which.
pub trait Machine {
    /// The clock the loop runs on.
    type Clock: Clock;
    /// The supervisor side: reset, passes, trams.
    fn runner(&mut self) -> &mut PassRunner<Self::Clock>;
    /// Stops every thread of the machine.
    fn stop(self);
}

impl<C: Clock + 'static> Machine for Rig<C> {
    type Clock = C;
    fn runner(&mut self) -> &mut PassRunner<C> {
        Rig::runner(self)
    }
    fn stop(self) {
        if let Err(err) = self.finish() {
            tracing::error!(%err, "stopping the machine");
        }
    }
}

/// The async side's handle on the machine thread.
#[derive(Debug)]
pub struct MachineHandle {
    jobs: SyncSender<Job>,
    control: Arc<LoopControl>,
    /// When the last API e-stop was requested, µs on the loop clock (real clock only).
    estop_requested_us: Arc<AtomicU64>,
    /// Reports the supervisor has finished reacting to (see [`Worker::await_answers`]).
    reports_handled: Arc<AtomicU64>,
    realtime: Option<RealClock>,
    thread: Option<JoinHandle<()>>,
    /// Human description of what is behind the bus.
    pub transport: String,
    /// Simulated-time speed factor, if any.
    pub sim_speed: Option<f64>,
}

impl MachineHandle {
    /// Emergency stop now: the loop's next tick commands neutral (no queue between).
    pub fn estop(&self) {
        (self.estop_fn())();
    }

    /// [`MachineHandle::estop`] as a function any thread may call.
    pub fn estop_fn(&self) -> Arc<dyn Fn() + Send + Sync> {
        let control = Arc::clone(&self.control);
        let stamp = Arc::clone(&self.estop_requested_us);
        let clock = self.realtime;
        Arc::new(move || {
            if let Some(clock) = &clock {
                stamp.store(clock.now_ns() / 1000, Ordering::Release);
            }
            control.estop();
        })
    }

    /// Abort the running plan now (controlled stop).
    pub fn abort(&self) {
        self.control.abort();
    }

    /// The loop's flags.
    pub fn control(&self) -> &Arc<LoopControl> {
        &self.control
    }

    /// When the last API e-stop was requested on the loop clock, µs (real clock).
    pub fn estop_requested_us(&self) -> Option<u64> {
        self.realtime
            .map(|_| self.estop_requested_us.load(Ordering::Acquire))
    }

    /// The supervisor has carried out everything a report asked of it (the jobs it
    /// queued are in the queue): on a simulated clock the machine thread holds simulated
    /// time until it has heard this for every report it sent.
    pub fn report_handled(&self) {
        self.reports_handled.fetch_add(1, Ordering::Release);
    }

    /// Queues a job; false if the machine thread is gone or its queue is full.
    pub fn submit(&self, job: Job) -> bool {
        self.jobs.try_send(job).is_ok()
    }

    /// Stops the machine thread (after its current job) and joins it.
    pub fn shutdown(mut self) {
        self.control.estop();
        self.control.shutdown();
        drop(self.jobs);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts the machine thread, which starts the machine with `open` (on that thread: a
/// rig's threads and clock participants belong to it); returns when the machine runs
/// (or failed to start).
pub async fn start<M, F>(
    info: MachineInfo,
    open: F,
    config: RigConfig,
    reports: mpsc::Sender<Report>,
    live: broadcast::Sender<Live>,
    scene: Arc<std::sync::Mutex<SceneCache>>,
) -> anyhow::Result<MachineHandle>
where
    M: Machine,
    F: FnOnce(RigConfig) -> anyhow::Result<M> + Send + 'static,
{
    let (jobs_tx, jobs_rx) = sync_channel(JOB_QUEUE_CAPACITY);
    let (ready_tx, ready_rx) = oneshot::channel::<Result<Arc<LoopControl>, String>>();
    let estop_requested_us = Arc::new(AtomicU64::new(0));
    let reports_handled = Arc::new(AtomicU64::new(0));
    let handled = Arc::clone(&reports_handled);
    let simulated = info.sim_speed.is_some();
    let lockstep = info.sim_speed == Some(0.0);
    let geometry = config.pass.geometry;
    let thread = std::thread::Builder::new()
        .name("machine".into())
        .spawn(move || match open(config) {
            Ok(mut rig) => {
                let control = Arc::clone(rig.runner().control());
                if ready_tx.send(Ok(control)).is_err() {
                    // Nobody waits for it any more.
                    rig.stop();
                    return;
                }
                Worker {
                    jobs: jobs_rx,
                    reports,
                    live,
                    geometry,
                    odometer_m: 0.0,
                    scene,
                    metrics: excavator_protocol::telemetry::TickMetrics::new(),
                    simulated,
                    idle_paced: lockstep.then(IdlePace::default),
                    reports_sent: 0,
                    reports_handled: handled,
                }
                .run(rig);
            }
            Err(err) => {
                tracing::error!("machine thread: {err:#}");
                let _ = ready_tx.send(Err(format!("{err:#}")));
            }
        })?;
    let control = ready_rx
        .await
        .map_err(|_| anyhow::anyhow!("the machine thread ended before it started"))?
        .map_err(|e| anyhow::anyhow!("the machine could not start: {e}"))?;
    Ok(MachineHandle {
        jobs: jobs_tx,
        control,
        estop_requested_us,
        reports_handled,
        realtime: info.realtime,
        thread: Some(thread),
        transport: info.transport,
        sim_speed: info.sim_speed,
    })
}

struct Worker {
    jobs: Receiver<Job>,
    reports: mpsc::Sender<Report>,
    live: broadcast::Sender<Live>,
    geometry: ArmGeometry,
    odometer_m: f64,
    scene: Arc<std::sync::Mutex<SceneCache>>,
    metrics: excavator_protocol::telemetry::TickMetrics,
    /// The machine runs on a simulated clock.
    simulated: bool,
    /// As fast as possible (`--sim-speed 0`): idle periods paced to the wall clock.
    idle_paced: Option<IdlePace>,
    /// Reports sent to the supervisor, and those it has finished reacting to.
    reports_sent: u64,
    reports_handled: Arc<AtomicU64>,
}

/// How long the machine thread holds simulated time for the supervisor's answer to a
/// report before it lets time run on regardless (a supervisor that never answers must
/// not stop the machine; it answers in microseconds).
const ANSWER_WAIT: std::time::Duration = std::time::Duration::from_secs(2);
/// An idle period's length on the wall clock at `--sim-speed 0` (the control period).
const IDLE_PERIOD: std::time::Duration =
    std::time::Duration::from_nanos(control_core::CONTROL_PERIOD_NS);

/// When the next idle period may run, at `--sim-speed 0`. As fast as possible is for
/// the work (passes, trams, resets): a machine with none would otherwise simulate idle
/// time at tens of thousands of periods a second and keep a core busy doing so. Idle,
/// it runs at real time: telemetry, an e-stop or a fault's latch still come within a
/// period, and a job starts the moment it is queued.
#[derive(Debug, Default)]
struct IdlePace {
    next: Option<std::time::Instant>,
}

/// How often a held machine thread looks again for the supervisor's answer.
const ANSWER_POLL: std::time::Duration = std::time::Duration::from_millis(1);

impl Worker {
    fn report(&mut self, report: Report) {
        // The supervisor drains its queue continuously; waiting here is bounded by it.
        if self.reports.blocking_send(report).is_ok() {
            self.reports_sent += 1;
        }
    }

    /// On a simulated clock, holds simulated time (does not poll) until the supervisor
    /// has reacted to every report sent — so that the next pass of a cut or a trench
    /// starts at the same simulated time, from the same state of the machine, however
    /// long the supervisor took in wall time; a run at `--sim-speed 0` is then the same
    /// from run to run. Returns the job that came meanwhile. On the real clock time
    /// runs regardless: nothing to hold.
    fn await_answers(&self, control: &LoopControl) -> Option<Job> {
        if !self.simulated {
            return None;
        }
        let until = std::time::Instant::now() + ANSWER_WAIT;
        while self.reports_handled.load(Ordering::Acquire) < self.reports_sent
            && !control.is_shutdown()
        {
            match self.jobs.recv_timeout(ANSWER_POLL) {
                Ok(job) => return Some(job),
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return None,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
            if std::time::Instant::now() >= until {
                tracing::warn!(
                    sent = self.reports_sent,
                    handled = self.reports_handled.load(Ordering::Acquire),
                    "the supervisor has not answered the machine's reports; simulated time runs on"
                );
                return None;
            }
        }
        None
    }

    /// Looks at one telemetry sample: metrics, live frame, latch report.
    fn observe(&mut self, t: &TickTelemetry) {
        self.metrics.record(t);
        for event in t.events.iter() {
            if let LoopEvent::Latched { fault } = event {
                self.report(Report::Latched {
                    fault: *fault,
                    tick: t.tick,
                    time_us: t.time_us,
                });
            }
        }
        // Dead reckoning at the nominal period (the tracks have no odometer).
        let dt = control_core::CONTROL_PERIOD_S;
        let tracks = [t.valves.track_left_ma, t.valves.track_right_ma];
        let track = 0.5 * (tracks[0] + tracks[1]);
        if track != 0.0 {
            self.odometer_m += control_core::sequence::TRAVEL_SPEED_M_PER_S
                * (track / control_core::VALVE_LIMIT_MA)
                * dt;
        }
        if !t.tick.is_multiple_of(LIVE_EVERY_TICKS) && t.events.is_empty() {
            return;
        }
        let j = t.command.joints;
        let measured = j.map(|s| s.measured_rad);
        let tip = self.geometry.forward(&measured);
        let [elbow, wrist, tooth] = self.geometry.joint_positions(&measured);
        let running = matches!(t.command.status, TickStatus::Running { .. });
        let tip_desired = running.then(|| {
            let p = self.geometry.forward(&j.map(|s| s.reference_rad));
            [p.x_m, p.y_m]
        });
        let frame = LiveFrame {
            tick: t.tick,
            time_s: t.time_us as f64 * 1e-6,
            loop_state: match t.state {
                LoopState::Latched { .. } => "latched",
                LoopState::Idle => "idle",
                LoopState::Running { .. } => "running",
            },
            plan: match t.state {
                LoopState::Running { kind, .. } => Some(match kind {
                    excavator_rt::PlanKind::Transit => "transit",
                    excavator_rt::PlanKind::Pass => "pass",
                    excavator_rt::PlanKind::Experiment => "experiment",
                }),
                _ => None,
            },
            sample: match t.command.status {
                TickStatus::Running { sample } => Some(sample),
                _ => None,
            },
            joints: j.map(|s| LiveJoint {
                reference_rad: s.reference_rad,
                measured_rad: s.measured_rad,
                command_ma: s.valve_ma,
                dob_ma: s.dob_ma,
                ilc_ma: s.ilc_ma,
                saturated: s.saturated,
            }),
            tip_m: [tip.x_m, tip.y_m],
            arm_m: [[0.0, 0.0], elbow, wrist, tooth],
            tip_desired_m: tip_desired,
            odometer_m: self.odometer_m,
            tracks_ma: tracks,
            lateness_us: t.lateness_ns as f64 * 1e-3,
            missed_deadlines: t.missed_deadlines,
        };
        // No receiver is fine (nobody watching).
        let _ = self.live.send(Live::Telemetry(Arc::new(frame)));
    }

    /// Publishes a scene or terrain message and keeps it as the latest.
    fn publish_lasting(&self, live: Live) {
        let text: crate::actor::StreamText =
            Arc::from(serde_json::to_string(&live).unwrap_or_default());
        if let Ok(mut cache) = self.scene.lock() {
            match live {
                Live::Scene(_) => cache.scene = Some(text),
                Live::Terrain(_) => cache.terrain = Some(text),
                _ => {}
            }
        }
        let _ = self.live.send(live);
    }

    /// Publishes the scene (desired cut, links) of the runner's cut.
    fn publish_scene<C: Clock>(&self, runner: &PassRunner<C>) {
        let reference = runner.context().reference();
        let scene = SceneView {
            cut_desired_m: reference
                .tip
                .iter()
                .step_by(5)
                .map(|p| [p.x_m, p.y_m])
                .collect(),
            surface_y_m: reference.spec.surface_y_m,
            links_m: [
                self.geometry.boom_m,
                self.geometry.stick_m,
                self.geometry.bucket_m,
            ],
        };
        self.publish_lasting(Live::Scene(Arc::new(scene)));
    }

    /// Publishes the terrain, where the machine knows it.
    fn publish_terrain<C: Clock>(&self, runner: &PassRunner<C>) {
        if let Some(points_m) = runner
            .ground_truth()
            .and_then(|t| t.terrain_m())
            .filter(|p| !p.is_empty())
        {
            self.publish_lasting(Live::Terrain(Arc::new(TerrainView {
                base_x_m: self.odometer_m,
                points_m,
            })));
        }
    }

    /// At `--sim-speed 0`, with nothing to do: waits for a job until the next idle
    /// period is due on the wall clock ([`IdlePace`]); the job, if one came.
    fn idle_wait(&mut self) -> Option<Job> {
        let pace = self.idle_paced.as_mut()?;
        let now = std::time::Instant::now();
        let due = pace.next.unwrap_or(now);
        if due > now {
            match self.jobs.recv_timeout(due - now) {
                Ok(job) => {
                    pace.next = None;
                    return Some(job);
                }
                // The next `try_recv` sees it and ends the thread.
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return None,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
        // Late (a slow poll): the next period is one from now, not a burst to catch up.
        pace.next = Some(due.max(now) + IDLE_PERIOD);
        None
    }

    /// The thread's body over a started rig.
    fn run<M: Machine>(mut self, mut rig: M) {
        self.publish_scene(rig.runner());
        self.publish_terrain(rig.runner());
        let control = Arc::clone(rig.runner().control());
        loop {
            let next = match self.jobs.try_recv() {
                Ok(job) => Ok(job),
                Err(TryRecvError::Empty) => self
                    .await_answers(&control)
                    .or_else(|| self.idle_wait())
                    .ok_or(TryRecvError::Empty),
                Err(e) => Err(e),
            };
            match next {
                Ok(job) => {
                    let r = rig.runner();
                    self.job(r, job);
                    self.publish_terrain(r);
                    if let Some(pace) = &mut self.idle_paced {
                        pace.next = None;
                    }
                }
                Err(TryRecvError::Empty) => {
                    let r = rig.runner();
                    if r.control().is_shutdown() {
                        break;
                    }
                    match r.poll_batch() {
                        Ok(batch) => {
                            for t in batch {
                                self.observe(t);
                            }
                        }
                        Err(err) => {
                            self.report(Report::Stopped(err.to_string()));
                            break;
                        }
                    }
                }
                Err(TryRecvError::Disconnected) => break,
            }
        }
        rig.stop();
    }

    fn job<C: Clock>(&mut self, runner: &mut PassRunner<C>, job: Job) {
        match job {
            Job::Reset => {
                let answer = runner.reset().map_err(|e| e.to_string());
                self.report(Report::ResetAnswered(answer));
            }
            Job::Pass {
                pass_id,
                cut_id,
                trench_id,
                controller,
                ilc_reset,
            } => {
                let span = tracing::info_span!(
                    "pass",
                    pass_id = pass_id.get(),
                    cut_id = cut_id.map(CutId::get),
                    trench_id = trench_id.map(TrenchId::get),
                    %controller
                );
                let _span = span.enter();
                tracing::info!(ilc_reset, "pass starting");
                if ilc_reset {
                    runner.reset_learning();
                }
                runner.set_controller(controller);
                let result = runner.run_pass_observed(Some(&mut |t, _| self.observe(t)));
                let done = match result {
                    Ok(report) => PassDone {
                        pass_id,
                        aborted: report.fault.map(|f| abort_reason(&f)),
                        error: report.fault.map(|f| f.to_string()),
                        record: runner.last_record().cloned(),
                        outcome: Some(report.outcome),
                    },
                    Err(err) => PassDone {
                        pass_id,
                        outcome: None,
                        record: None,
                        aborted: Some(match &err {
                            RunError::Latched { fault, .. } => abort_reason(fault),
                            RunError::Aborted(_) => AbortReason::Operator,
                            _ => AbortReason::Fault,
                        }),
                        error: Some(err.to_string()),
                    },
                };
                match (&done.outcome, done.aborted) {
                    (Some(o), None) => {
                        tracing::info!(dxy_rms_m = o.metrics.dxy_rms_m, "pass completed")
                    }
                    (_, reason) => {
                        tracing::warn!(?reason, error = done.error.as_deref(), "pass aborted")
                    }
                }
                self.report(Report::PassDone(Box::new(done)));
            }
            Job::Tram { dx_m } => {
                let span = tracing::info_span!("tram", dx_m);
                let _span = span.enter();
                let start_m = self.odometer_m;
                let mut result = runner
                    .tram(dx_m, Some(&mut |t, _| self.observe(t)))
                    .map_err(|e| e.to_string());
                if result.is_ok() && runner.control().is_estopped() {
                    result = Err("e-stopped".into());
                }
                self.report(Report::TramDone {
                    result,
                    travelled_m: self.odometer_m - start_m,
                });
            }
        }
    }
}

fn abort_reason(fault: &LoopFault) -> AbortReason {
    match fault {
        LoopFault::EStop { .. } => AbortReason::Estop,
        _ => AbortReason::Fault,
    }
}
