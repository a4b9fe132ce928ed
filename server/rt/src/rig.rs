//! Wiring of one machine: the control loop on its thread over any [`CanBus`], the
//! candump recorder, the [`PassRunner`] on the calling thread, and optionally a
//! [`Peer`] thread on the far side of the bus run by this process (the virtual PLC,
//! which `excavator_plc::VirtualRig` wires in) — all on one injected clock. This module
//! knows the bus, never what is behind it.
//!
//! On a simulated clock the loop and the peer have no threads: they run inline, on
//! the runner's thread whenever its sleep passes their deadlines (`clock::Periodic`),
//! in the same order and at the same simulated times as threads of their own would.
//! On the real clock each gets a thread. Clock participants are made before any
//! thread starts; on [`Rig::finish`] (or drop) the loop and the peer are told to stop,
//! the runner leaves the clock (which ends inline tasks), and the threads are joined, in
//! that order (a simulated clock only advances while every participant sleeps).

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;

use control_core::ParamError;
use control_core::sensors::EncoderCalibration;
use control_core::sequence::PassSetup;
use serde::Serialize;
use thiserror::Error;

use super::control_loop::{ControlLoop, LoopConfig, LoopControl, LoopSummary, channels};
use super::plan::{PlanContext, PlanError};
use super::record::{CandumpRecorder, META_FORMAT, RecordError, RecordStats, RunMeta, meta_path};
use super::runner::{GroundTruth, MAX_META_EVENTS, PassRunner};
use super::sched::RtPolicy;
use crate::can::CanBus;
use crate::clock::{Clock, Periodic, drive};

/// Where a recorded run came from, kept in its metadata (the seed and soil of a
/// simulated machine; a real one has none).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RunOrigin {
    /// The simulated soil's seed.
    pub seed: u64,
    /// The soil preset's name.
    pub soil: String,
}

/// Everything a rig needs.
#[derive(Clone, Debug)]
pub struct RigConfig {
    /// Controller, filter, cut and arm geometry.
    pub pass: PassSetup,
    /// How the loop reads the machine's encoders.
    pub encoders: EncoderCalibration,
    /// Where the run comes from (kept in a recording's metadata).
    pub origin: RunOrigin,
    /// The loop's timing and watchdogs.
    pub loop_config: LoopConfig,
    /// Realtime scheduling of the loop thread (real clock only).
    pub loop_policy: RtPolicy,
    /// Record every frame to this candump file (and its `.meta.json` sidecar).
    pub candump: Option<PathBuf>,
    /// Interface name written in the candump file.
    pub iface: String,
}

impl RigConfig {
    /// A pass setup on a machine read with `encoders`: default timing, realtime
    /// scheduling on a real clock, no recording.
    pub fn new(pass: PassSetup, encoders: EncoderCalibration) -> Self {
        Self {
            pass,
            encoders,
            origin: RunOrigin::default(),
            loop_config: LoopConfig::default(),
            loop_policy: RtPolicy::CONTROL,
            candump: None,
            iface: "vcan0".to_owned(),
        }
    }
}

/// What runs on the far side of the bus in this process (the virtual PLC): its body as a
/// periodic task, run inline on a simulated clock ([`Clock::attach`]) or on a thread of
/// its own, and how to ask it to stop.
pub struct Peer {
    /// The thread's name (when it gets one).
    pub name: &'static str,
    /// Its body, made at the clock's present time.
    pub task: Box<dyn Periodic>,
    /// Realtime scheduling of its thread (real clock only).
    pub policy: RtPolicy,
    /// Asks it to return at its next wake-up.
    pub stop: Arc<dyn Fn() + Send + Sync>,
    /// Ground truth the supervisor may read between passes.
    pub truth: Option<Arc<dyn GroundTruth>>,
}

impl std::fmt::Debug for Peer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Peer").field("name", &self.name).finish()
    }
}

/// A started peer: its thread, if it has one.
struct PeerRun {
    thread: Option<JoinHandle<()>>,
    stop: Arc<dyn Fn() + Send + Sync>,
}

impl std::fmt::Debug for PeerRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PeerRun")
            .field("thread", &self.thread.is_some())
            .finish_non_exhaustive()
    }
}

/// Runs `task` inline on `clock` if it can, else on a new thread named `name` with a
/// participant of its own (made here, before the thread starts).
fn start_task<C: Clock + 'static>(
    clock: &C,
    task: Box<dyn Periodic>,
    policy: RtPolicy,
    name: &'static str,
) -> std::io::Result<Option<JoinHandle<()>>> {
    match clock.attach(task) {
        Ok(()) => Ok(None),
        Err(task) => {
            let own = clock.participant();
            std::thread::Builder::new()
                .name(name.into())
                .spawn(move || drive(task, own, &policy, name))
                .map(Some)
        }
    }
}

/// A rig could not start or stop cleanly.
#[derive(Debug, Error)]
pub enum RigError {
    /// The setup is infeasible.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// A parameter is invalid.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The recording failed.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// A thread could not be started.
    #[error("cannot start the {0} thread: {1}")]
    Spawn(&'static str, std::io::Error),
    /// A thread panicked.
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
    /// The recording saw more of the loop's inputs than its metadata keeps: the frames
    /// were written, the metadata was not (a replay of the frames would differ).
    #[error(
        "the recording {candump} saw more than {limit} loop inputs (plans, resets, \
         e-stops, late ticks; {dropped} not kept): its frames were written but not its \
         metadata, so it cannot be replayed; record shorter runs"
    )]
    MetaEventsOverflow {
        /// The candump file (complete).
        candump: PathBuf,
        /// The runner's limit ([`MAX_META_EVENTS`] unless changed).
        limit: usize,
        /// Inputs not kept.
        dropped: u64,
    },
}

/// What a finished rig reports.
#[derive(Clone, Debug, Serialize)]
pub struct RigReport {
    /// The loop thread's summary.
    pub loop_summary: Option<LoopSummary>,
    /// The recording (with `--candump`).
    pub recording: Option<RecordStats>,
    /// The candump file.
    pub candump: Option<PathBuf>,
    /// Its metadata sidecar.
    pub meta: Option<PathBuf>,
}

/// A running machine (see the module doc).
#[derive(Debug)]
pub struct Rig<C: Clock + 'static> {
    runner: PassRunner<C>,
    control: Arc<LoopControl>,
    /// The loop's thread, unless it runs inline on a simulated clock.
    loop_thread: Option<JoinHandle<()>>,
    loop_summary: Arc<OnceLock<LoopSummary>>,
    /// Whether the loop and the peer are still to be stopped.
    running: bool,
    peer: Option<PeerRun>,
    recorder: Option<CandumpRecorder>,
    meta: Option<RunMeta>,
}

impl<C: Clock + 'static> Rig<C> {
    /// The loop on `bus` (SocketCAN to real PLCs, or the near end of a virtual PLC's
    /// bus with `peer` its thread).
    pub fn start<B: CanBus + Send + 'static>(
        config: RigConfig,
        clock: C,
        bus: B,
        peer: Option<Peer>,
    ) -> Result<Self, RigError> {
        let context = PlanContext::new(config.pass)?;
        let (loop_ends, supervisor_ends) = channels();
        let control = Arc::clone(&loop_ends.control);
        let mut control_loop = ControlLoop::new(
            bus,
            config.loop_config,
            config.pass.controller,
            config.encoders,
            loop_ends,
        )?;
        let mut recorder = None;
        let mut meta = None;
        if let Some(path) = &config.candump {
            let (rec, tap) = CandumpRecorder::start(path, &config.iface, clock.unix_epoch_us())?;
            control_loop = control_loop.with_tap(tap);
            recorder = Some(rec);
            meta = Some(RunMeta {
                format: META_FORMAT.to_owned(),
                controller: config.pass.controller.kind,
                pass: Some(config.pass),
                seed: config.origin.seed,
                soil: config.origin.soil.clone(),
                encoder_offset_rad: config.encoders.offset_rad,
                period_us: config.loop_config.period_us(),
                loop_config: Some(config.loop_config),
                clock: if clock.is_simulated() { "sim" } else { "real" }.to_owned(),
                sim_speed: None,
                candump_dropped: 0,
                candump_frames: 0,
                events: Vec::new(),
            });
        }
        // Every participant exists before any thread runs (a task that runs inline needs
        // none; one on a thread gets its own before the thread starts).
        let mut truth = None;
        let peer = match peer {
            Some(peer) => {
                truth = peer.truth;
                let thread = start_task(&clock, peer.task, peer.policy, peer.name)
                    .map_err(|e| RigError::Spawn(peer.name, e))?;
                Some(PeerRun {
                    thread,
                    stop: peer.stop,
                })
            }
            None => None,
        };
        let loop_summary = Arc::new(OnceLock::new());
        let task = control_loop.into_task(
            clock.now_ns(),
            clock.is_simulated(),
            Arc::clone(&loop_summary),
        );
        let loop_thread = match start_task(&clock, Box::new(task), config.loop_policy, "rt-loop") {
            Ok(t) => t,
            Err(e) => {
                if let Some(peer) = peer {
                    (peer.stop)();
                    if let Some(thread) = peer.thread {
                        let _ = thread.join();
                    }
                }
                return Err(RigError::Spawn("control loop", e));
            }
        };
        let period_ns = config.loop_config.period_ns;
        let mut runner = PassRunner::new(clock, supervisor_ends, context, truth, period_ns);
        if meta.is_some() {
            // Before the first poll: every input of the loop is kept from its start.
            runner.keep_meta_events(MAX_META_EVENTS);
        }
        Ok(Self {
            runner,
            control,
            loop_thread,
            loop_summary,
            running: true,
            peer,
            recorder,
            meta,
        })
    }

    /// The supervisor side: reset, passes.
    pub fn runner(&mut self) -> &mut PassRunner<C> {
        &mut self.runner
    }

    /// The loop's shared flags (e-stop from any thread).
    pub fn control(&self) -> &Arc<LoopControl> {
        &self.control
    }

    /// Where the recording goes.
    pub fn candump_path(&self) -> Option<&Path> {
        self.recorder.as_ref().map(CandumpRecorder::path)
    }

    fn stop_threads(&mut self) -> (Option<LoopSummary>, bool) {
        self.running = false;
        self.control.shutdown();
        if let Some(peer) = &self.peer {
            (peer.stop)();
        }
        // Inline tasks end with the clock's last participant: this one, here.
        self.runner.release_clock();
        let mut panicked = false;
        if let Some(t) = self.loop_thread.take() {
            panicked |= t.join().is_err();
        }
        if let Some(thread) = self.peer.take().and_then(|p| p.thread) {
            panicked |= thread.join().is_err();
        }
        (self.loop_summary.get().copied(), panicked)
    }

    /// Stops the threads, finishes the recording and writes its metadata — unless the
    /// runner could not keep every input of the loop for it
    /// ([`RigError::MetaEventsOverflow`]; the candump file is complete all the same).
    pub fn finish(mut self) -> Result<RigReport, RigError> {
        let (loop_summary, panicked) = self.stop_threads();
        let mut report = RigReport {
            loop_summary,
            recording: None,
            candump: None,
            meta: None,
        };
        let mut overflow = None;
        if let Some(recorder) = self.recorder.take() {
            let path = recorder.path().to_owned();
            let dropped = loop_summary.map_or(0, |s| s.recording_dropped);
            let stats = recorder.finish(dropped)?;
            let meta_dropped = self.runner.meta_events_dropped();
            if meta_dropped > 0 {
                self.meta = None;
                // No sidecar of an earlier run may pair with these frames.
                let mpath = meta_path(&path);
                if let Err(source) = std::fs::remove_file(&mpath)
                    && source.kind() != std::io::ErrorKind::NotFound
                {
                    return Err(RecordError::Io {
                        path: mpath,
                        source,
                    }
                    .into());
                }
                overflow = Some(RigError::MetaEventsOverflow {
                    candump: path.clone(),
                    limit: self.runner.meta_events_limit().unwrap_or(MAX_META_EVENTS),
                    dropped: meta_dropped,
                });
            }
            if let Some(mut meta) = self.meta.take() {
                meta.candump_dropped = stats.dropped;
                meta.candump_frames = stats.frames;
                meta.events = self.runner.meta_events().to_vec();
                let mpath = meta_path(&path);
                meta.write(&mpath)?;
                report.meta = Some(mpath);
            }
            report.recording = Some(stats);
            report.candump = Some(path);
        }
        if panicked {
            return Err(RigError::Panicked("control loop or its peer"));
        }
        match overflow {
            Some(err) => Err(err),
            None => Ok(report),
        }
    }

    /// Records the speed factor of a simulated clock in the metadata.
    pub fn set_sim_speed(&mut self, speed: Option<f64>) {
        if let Some(meta) = &mut self.meta {
            meta.sim_speed = speed;
        }
    }
}

impl<C: Clock + 'static> Drop for Rig<C> {
    fn drop(&mut self) {
        if self.running {
            let _ = self.stop_threads();
        }
    }
}
