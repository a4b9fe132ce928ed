//! The virtual machine wired to the realtime path: the simulated excavator built for a
//! pass setup, behind the [`VirtualPlc`] on an in-process bus, on its own thread, with
//! the loop's [`Rig`] on the near end, and the frame fault injection
//! ([`FaultyBus`]) on the PLC's end. This is the one place that puts a simulator
//! behind the loop; `excavator_rt` only ever sees the bus and a [`Peer`] thread.

use std::sync::{Arc, OnceLock};

use excavator_sim::lockstep::Setup;
use excavator_sim::soil::SoilSpec;
use excavator_sim::{Excavator, MachineSpec};
use serde::Serialize;

use super::{FaultyBus, PlcConfig, PlcControl, PlcProbe, PlcSummary, VirtualPlc};
use excavator_rt::can::MemoryBus;
use excavator_rt::clock::Clock;
use excavator_rt::rig::RigError;
use excavator_rt::runner::GroundTruth;
use excavator_rt::sched::RtPolicy;
use excavator_rt::{PassRunner, Peer, Rig, RigConfig, RigReport, RunOrigin};

impl GroundTruth for PlcProbe {
    fn dumped_m3(&self) -> f64 {
        PlcProbe::dumped_m3(self)
    }

    fn terrain_m(&self) -> Option<Arc<Vec<[f64; 2]>>> {
        Some(self.terrain())
    }
}

/// The simulated machine behind the virtual PLC: its spec, the soil and its seed.
#[derive(Clone, Debug)]
pub struct VirtualMachine {
    /// The machine (geometry, hydraulics, encoders…).
    pub machine: MachineSpec,
    /// The soil.
    pub soil: SoilSpec,
    /// The soil's name (a preset's, or a file's), kept in a recording's metadata.
    pub soil_name: String,
    /// The soil's seed.
    pub seed: u64,
    /// The virtual PLC's timing.
    pub plc_config: PlcConfig,
    /// Realtime scheduling of the virtual PLC thread (real clock only).
    pub plc_policy: RtPolicy,
}

impl VirtualMachine {
    /// The machine and soil of a lockstep setup (named `soil_name`).
    pub fn of(setup: &Setup, soil_name: &str) -> Self {
        Self {
            machine: setup.machine,
            soil: setup.soil.clone(),
            soil_name: soil_name.to_owned(),
            seed: setup.seed,
            plc_config: PlcConfig::default(),
            plc_policy: RtPolicy::PLC,
        }
    }

    /// The loop's configuration for the pass of `setup` on this machine: its encoder
    /// calibration, and the seed and soil as the run's origin.
    pub fn rig_config(&self, setup: &Setup) -> RigConfig {
        let mut config = RigConfig::new(setup.pass(), self.machine.encoders());
        config.origin = RunOrigin {
            seed: self.seed,
            soil: self.soil_name.clone(),
        };
        config
    }
}

/// A lockstep setup as a rig on the virtual machine (marulan-named soil unless the
/// caller renames it): the loop's configuration and the machine.
pub fn virtual_setup(setup: &Setup) -> (RigConfig, VirtualMachine) {
    let machine = VirtualMachine::of(setup, "marulan");
    (machine.rig_config(setup), machine)
}

/// What a finished virtual rig reports.
#[derive(Clone, Debug, Serialize)]
pub struct VirtualReport {
    /// The loop side.
    #[serde(flatten)]
    pub rig: RigReport,
    /// The PLC thread's summary.
    pub plc_summary: Option<PlcSummary>,
    /// Simulated time of the machine at the end, s.
    pub sim_time_s: f64,
}

/// A rig whose bus ends at the virtual PLC (see the module doc).
#[derive(Debug)]
pub struct VirtualRig<C: Clock + 'static> {
    rig: Rig<C>,
    control: Arc<PlcControl>,
    probe: Arc<PlcProbe>,
    summary: Arc<OnceLock<PlcSummary>>,
}

impl<C: Clock + 'static> VirtualRig<C> {
    /// Builds the machine parked at the end of the cut reference (as the lockstep
    /// simulation does) and starts the PLC and the loop on `clock`.
    pub fn start(config: RigConfig, machine: VirtualMachine, clock: C) -> Result<Self, RigError> {
        let reference = config
            .pass
            .reference()
            .map_err(excavator_rt::plan::PlanError::from)?;
        let park = reference.joints.angles(reference.len() - 1);
        let excavator = Excavator::new(
            machine.machine,
            machine.soil,
            park,
            0.0,
            config.pass.cut.surface_y_m,
            machine.seed,
        )?;
        let (loop_bus, plc_bus) = MemoryBus::pair();
        // The fault injection of `POST /sim/faults` sits on the PLC's end of the bus.
        let control = Arc::new(PlcControl::default());
        let plc_bus = FaultyBus::new(plc_bus, Arc::clone(&control));
        let plc = VirtualPlc::with_control(plc_bus, excavator, machine.plc_config, control);
        let control = plc.control();
        let probe = plc.probe();
        // The terrain is known before anyone asks for it.
        probe.update_terrain(plc.machine());
        let summary = Arc::new(OnceLock::new());
        let stop = Arc::clone(&control);
        let peer = Peer {
            name: "virtual-plc",
            task: Box::new(plc.into_task(clock.now_ns(), Arc::clone(&summary))),
            policy: machine.plc_policy,
            stop: Arc::new(move || stop.shutdown()),
            truth: Some(Arc::clone(&probe) as Arc<dyn GroundTruth>),
        };
        let rig = Rig::start(config, clock, loop_bus, Some(peer))?;
        Ok(Self {
            rig,
            control,
            probe,
            summary,
        })
    }

    /// The supervisor side: reset, passes.
    pub fn runner(&mut self) -> &mut PassRunner<C> {
        self.rig.runner()
    }

    /// The loop side.
    pub fn rig(&self) -> &Rig<C> {
        &self.rig
    }

    /// The loop side, mutably.
    pub fn rig_mut(&mut self) -> &mut Rig<C> {
        &mut self.rig
    }

    /// The loop's shared flags (e-stop from any thread).
    pub fn control(&self) -> &Arc<excavator_rt::LoopControl> {
        self.rig.control()
    }

    /// The virtual PLC's buttons (radio e-stop) and fault injection.
    pub fn plc_control(&self) -> &Arc<PlcControl> {
        &self.control
    }

    /// The simulated machine's ground truth.
    pub fn probe(&self) -> &Arc<PlcProbe> {
        &self.probe
    }

    /// Records the speed factor of a simulated clock in the metadata.
    pub fn set_sim_speed(&mut self, speed: Option<f64>) {
        self.rig.set_sim_speed(speed);
    }

    /// Stops every thread (loop and PLC), finishes the recording.
    pub fn finish(self) -> Result<VirtualReport, RigError> {
        let rig = self.rig.finish()?;
        Ok(VirtualReport {
            rig,
            plc_summary: self.summary.get().copied(),
            sim_time_s: self.probe.sim_time_s(),
        })
    }
}
