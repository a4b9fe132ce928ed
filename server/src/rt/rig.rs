//! Wiring of one machine: the control loop on its thread, the virtual PLC with the
//! simulator on another (or a real bus and no PLC), the candump recorder, and the
//! [`PassRunner`] on the calling thread — all on one injected clock.
//!
//! Clock participants are made before any thread starts; on [`Rig::finish`] (or drop)
//! the threads are told to stop, the runner leaves the clock, and the threads are
//! joined, in that order (a simulated clock only advances while every participant
//! sleeps).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use control_core::ParamError;
use control_core::sim::Excavator;
use control_core::sim::lockstep::Setup;
use serde::Serialize;
use thiserror::Error;

use super::control_loop::{ControlLoop, LoopConfig, LoopControl, LoopSummary, channels};
use super::plan::{PlanContext, PlanError, Waypoint};
use super::record::{CandumpRecorder, META_FORMAT, RecordError, RecordStats, RunMeta, meta_path};
use super::runner::PassRunner;
use super::sched::RtPolicy;
use crate::can::{CanBus, MemoryBus};
use crate::clock::Clock;
use crate::plc::{PlcConfig, PlcControl, PlcProbe, PlcSummary, VirtualPlc};

/// Everything a rig needs.
#[derive(Clone, Debug)]
pub struct RigConfig {
    /// Controller, cut, soil, machine and seed.
    pub setup: Setup,
    /// The soil preset's name (kept in a recording's metadata).
    pub soil_name: String,
    /// The loop's timing and watchdogs.
    pub loop_config: LoopConfig,
    /// The virtual PLC's timing.
    pub plc_config: PlcConfig,
    /// Realtime scheduling of the loop thread (real clock only).
    pub loop_policy: RtPolicy,
    /// Realtime scheduling of the virtual PLC thread (real clock only).
    pub plc_policy: RtPolicy,
    /// Record every frame to this candump file (and its `.meta.json` sidecar).
    pub candump: Option<PathBuf>,
    /// Interface name written in the candump file.
    pub iface: String,
}

impl RigConfig {
    /// The thesis's setup of `setup`, on the marulan soil, default timing, realtime
    /// scheduling on a real clock, no recording.
    pub fn new(setup: Setup) -> Self {
        Self {
            setup,
            soil_name: "marulan".to_owned(),
            loop_config: LoopConfig::default(),
            plc_config: PlcConfig::default(),
            loop_policy: RtPolicy::CONTROL,
            plc_policy: RtPolicy::PLC,
            candump: None,
            iface: "vcan0".to_owned(),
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
}

/// What a finished rig reports.
#[derive(Clone, Debug, Serialize)]
pub struct RigReport {
    /// The loop thread's summary.
    pub loop_summary: Option<LoopSummary>,
    /// The PLC thread's summary (virtual PLC only).
    pub plc_summary: Option<PlcSummary>,
    /// The recording (with `--candump`).
    pub recording: Option<RecordStats>,
    /// The candump file.
    pub candump: Option<PathBuf>,
    /// Its metadata sidecar.
    pub meta: Option<PathBuf>,
    /// Simulated time of the machine at the end, s (virtual PLC only).
    pub sim_time_s: Option<f64>,
}

/// A running machine (see the module doc).
#[derive(Debug)]
pub struct Rig<C: Clock + 'static> {
    runner: PassRunner<C>,
    control: Arc<LoopControl>,
    loop_thread: Option<JoinHandle<LoopSummary>>,
    plc_thread: Option<JoinHandle<PlcSummary>>,
    plc_control: Option<Arc<PlcControl>>,
    probe: Option<Arc<PlcProbe>>,
    recorder: Option<CandumpRecorder>,
    meta: Option<RunMeta>,
}

impl<C: Clock + 'static> Rig<C> {
    /// The simulated excavator behind the virtual PLC, on an in-process bus; the
    /// machine starts parked at the end of the cut reference, as in the lockstep
    /// simulation.
    pub fn start_virtual(config: RigConfig, clock: C) -> Result<Self, RigError> {
        let (loop_bus, plc_bus) = MemoryBus::pair();
        let context = PlanContext::new(config.setup.clone())?;
        let setup = &config.setup;
        let machine = Excavator::new(
            setup.machine,
            setup.soil.clone(),
            context.waypoint(Waypoint::Park),
            0.0,
            setup.cut.surface_y_m,
            setup.seed,
        )?;
        let plc = VirtualPlc::new(plc_bus, machine, config.plc_config);
        Self::start(config, clock, loop_bus, Some(plc), context)
    }

    /// The loop on an external bus (SocketCAN to real PLCs): no virtual PLC.
    pub fn start_on_bus<B: CanBus + Send + 'static>(
        config: RigConfig,
        clock: C,
        bus: B,
    ) -> Result<Self, RigError> {
        let context = PlanContext::new(config.setup.clone())?;
        Self::start::<B>(config, clock, bus, None, context)
    }

    fn start<B: CanBus + Send + 'static>(
        config: RigConfig,
        clock: C,
        bus: B,
        plc: Option<VirtualPlc<MemoryBus>>,
        context: PlanContext,
    ) -> Result<Self, RigError> {
        let (loop_ends, supervisor_ends) = channels();
        let control = Arc::clone(&loop_ends.control);
        let mut control_loop = ControlLoop::new(
            bus,
            config.loop_config,
            config.setup.controller,
            config.setup.machine,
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
                controller: config.setup.controller.kind,
                seed: config.setup.seed,
                soil: config.soil_name.clone(),
                period_us: config.loop_config.period_us(),
                clock: if clock.is_simulated() { "sim" } else { "real" }.to_owned(),
                sim_speed: None,
                candump_dropped: 0,
                candump_frames: 0,
                events: Vec::new(),
            });
        }
        // Every participant exists before any thread runs.
        let loop_clock = clock.participant();
        let plc_clock = plc.as_ref().map(|_| clock.participant());
        let probe = plc.as_ref().map(VirtualPlc::probe);
        let plc_control = plc.as_ref().map(VirtualPlc::control);
        let plc_thread = match (plc, plc_clock) {
            (Some(plc), Some(plc_clock)) => {
                let policy = config.plc_policy;
                Some(
                    std::thread::Builder::new()
                        .name("virtual-plc".into())
                        .spawn(move || plc.run(plc_clock, policy))
                        .map_err(|e| RigError::Spawn("virtual PLC", e))?,
                )
            }
            _ => None,
        };
        let policy = config.loop_policy;
        let loop_thread = std::thread::Builder::new()
            .name("rt-loop".into())
            .spawn(move || control_loop.run(loop_clock, policy));
        let loop_thread = match loop_thread {
            Ok(t) => t,
            Err(e) => {
                if let Some(c) = &plc_control {
                    c.shutdown();
                }
                return Err(RigError::Spawn("control loop", e));
            }
        };
        let period_ns = config.loop_config.period_ns;
        let runner = PassRunner::new(clock, supervisor_ends, context, probe.clone(), period_ns);
        Ok(Self {
            runner,
            control,
            loop_thread: Some(loop_thread),
            plc_thread,
            plc_control,
            probe,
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

    /// The virtual PLC's buttons (radio e-stop) and fault injection.
    pub fn plc_control(&self) -> Option<&Arc<PlcControl>> {
        self.plc_control.as_ref()
    }

    /// The simulated machine's ground truth.
    pub fn probe(&self) -> Option<&Arc<PlcProbe>> {
        self.probe.as_ref()
    }

    /// Where the recording goes.
    pub fn candump_path(&self) -> Option<&Path> {
        self.recorder.as_ref().map(CandumpRecorder::path)
    }

    fn stop_threads(&mut self) -> (Option<LoopSummary>, Option<PlcSummary>, bool) {
        self.control.shutdown();
        if let Some(c) = &self.plc_control {
            c.shutdown();
        }
        self.runner.release_clock();
        let mut panicked = false;
        let loop_summary = self.loop_thread.take().and_then(|t| {
            let r = t.join().ok();
            panicked |= r.is_none();
            r
        });
        let plc_summary = self.plc_thread.take().and_then(|t| {
            let r = t.join().ok();
            panicked |= r.is_none();
            r
        });
        (loop_summary, plc_summary, panicked)
    }

    /// Stops the threads, finishes the recording and writes its metadata.
    pub fn finish(mut self) -> Result<RigReport, RigError> {
        let (loop_summary, plc_summary, panicked) = self.stop_threads();
        let sim_time_s = self.probe.as_ref().map(|p| p.sim_time_s());
        let mut report = RigReport {
            loop_summary,
            plc_summary,
            recording: None,
            candump: None,
            meta: None,
            sim_time_s,
        };
        if let Some(recorder) = self.recorder.take() {
            let path = recorder.path().to_owned();
            let dropped = loop_summary.map_or(0, |s| s.recording_dropped);
            let stats = recorder.finish(dropped)?;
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
            return Err(RigError::Panicked("control loop or virtual PLC"));
        }
        Ok(report)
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
        if self.loop_thread.is_some() || self.plc_thread.is_some() {
            let _ = self.stop_threads();
        }
    }
}
