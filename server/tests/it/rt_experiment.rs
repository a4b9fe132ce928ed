//! The tuner's identification experiments through the realtime loop (the path of
//! `excavator tune --can`): the commands the loop sends are the experiment's, the held
//! joints stay put while the driven one moves with its command, an e-stop ends an
//! experiment in neutral like any plan, and a recording of experiments replays.
#![allow(clippy::unwrap_used)]

use crate::rt_common;

use control_core::controller::ControllerKind;
use control_core::experiment::{ExperimentKind, ExperimentSpec};
use control_core::joint::Joint;
use excavator::clock::SimClock;
use excavator::plc::{VirtualRig, virtual_setup};
use excavator::rt::record::{RunMeta, meta_path};
use excavator::rt::replay::replay_file;
use excavator::rt::runner::RunError;
use excavator::rt::sched::RtPolicy;
use excavator::rt::{EStopSource, LoopFault, Waypoint};
use excavator_sim::lockstep::Setup;
use rt_common::plc_feedback;

fn rig(seed: u64, candump: Option<std::path::PathBuf>) -> VirtualRig<SimClock> {
    let (mut config, mut machine) = virtual_setup(&Setup::thesis(ControllerKind::P, seed));
    config.loop_policy = RtPolicy::NONE;
    machine.plc_policy = RtPolicy::NONE;
    config.candump = candump;
    VirtualRig::start(config, machine, SimClock::new(0.0).unwrap()).unwrap()
}

fn steps(joint: Joint) -> ExperimentSpec {
    ExperimentSpec {
        joint,
        kind: ExperimentKind::Steps {
            amplitude_ma: 3.0,
            half_period_ticks: 50,
        },
        ticks: 200,
        hold_kp_ma_per_rad: [631.0, 631.0, 400.0],
    }
}

#[test]
fn a_step_experiment_drives_one_joint_and_holds_the_others() {
    let mut rig = rig(1, None);
    let runner = rig.runner();
    runner.reset().unwrap();
    runner.transit(Waypoint::AboveP1, 2.5).unwrap();
    for joint in Joint::ALL {
        let j = joint.index();
        let record = runner.run_experiment(&steps(joint), None).unwrap();
        assert_eq!(record.measured_rad.len(), 200);
        let u = record.commands(j);
        assert!(u[..50].iter().all(|&v| v == 3.0), "{joint:?}: {u:?}");
        assert!(u[50..100].iter().all(|&v| v == -3.0), "{joint:?}");
        let y = record.angles(j);
        // Each half period moves the joint the way its command pushes it (after the
        // loop's and the spool's lag), by more than a few encoder counts.
        let count = control_core::sensors::ENCODER_RESOLUTION_RAD;
        assert!(y[55] - y[5] > 5.0 * count, "{joint:?} up: {}", y[55] - y[5]);
        assert!(y[105] - y[55] < -5.0 * count, "{joint:?} down");
        // The held joints stay within a few hundredths of a radian: the bucket's steps
        // set the held boom and stick swinging by up to 0.020 and 0.023 rad in their
        // hold loops (the same at 10, 40, 160 and 640 sub-steps; an integration of
        // first order held them still at 10 and 40, an artefact of its step).
        for other in (0..3).filter(|&i| i != j) {
            let held = record.angles(other);
            let drift = held.iter().map(|a| (a - held[0]).abs()).fold(0.0, f64::max);
            assert!(drift < 0.03, "{joint:?} moved joint {other} by {drift} rad");
        }
        // Back above p1 for the next joint.
        runner.transit(Waypoint::AboveP1, 1.0).unwrap();
    }
    rig.finish().unwrap();
}

#[test]
fn an_estop_ends_an_experiment_in_neutral() {
    let mut rig = rig(2, None);
    let runner = rig.runner();
    runner.reset().unwrap();
    runner.transit(Waypoint::AboveP1, 2.5).unwrap();
    let relay = ExperimentSpec {
        joint: Joint::Boom,
        kind: ExperimentKind::Relay {
            amplitude_ma: 2.0,
            hysteresis_rad: 0.003,
        },
        ticks: 600,
        hold_kp_ma_per_rad: [631.0, 631.0, 400.0],
    };
    // Pressed 200 ticks into the experiment.
    let mut running = 0;
    let mut press = |t: &excavator::rt::TickTelemetry, control: &excavator::rt::LoopControl| {
        if matches!(
            t.state,
            excavator::rt::LoopState::Running {
                kind: excavator::rt::PlanKind::Experiment,
                ..
            }
        ) {
            running += 1;
            if running == 200 {
                control.estop();
            }
        }
    };
    let err = runner.run_experiment(&relay, Some(&mut press)).unwrap_err();
    assert_eq!(running, 200, "it ran on after the e-stop");
    assert!(
        matches!(
            err,
            RunError::Latched {
                during: "experiment",
                fault: LoopFault::EStop {
                    origin: EStopSource::Api,
                    ..
                }
            }
        ),
        "{err}"
    );
    let latest = runner.latest().unwrap().clone();
    assert!(latest.state.is_latched());
    assert_eq!(latest.valves, excavator::can::ValveCommands::NEUTRAL);
    rig.finish().unwrap();
}

#[test]
fn a_recording_of_experiments_replays_with_no_command_differing() {
    let dir = std::env::temp_dir().join(format!("excavator-rt-experiment-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("experiments.log");
    let mut rig = rig(3, Some(path.clone()));
    let runner = rig.runner();
    runner.reset().unwrap();
    runner.transit(Waypoint::AboveP1, 2.5).unwrap();
    runner.run_experiment(&steps(Joint::Stick), None).unwrap();
    let check = ExperimentSpec {
        kind: ExperimentKind::ClosedLoopStep {
            kp_ma_per_rad: 300.0,
            step_rad: 0.05,
        },
        ticks: 300,
        ..steps(Joint::Bucket)
    };
    runner.run_experiment(&check, None).unwrap();
    rig.finish().unwrap();
    let meta = RunMeta::read(&meta_path(&path)).unwrap();
    let experiments = meta
        .events
        .iter()
        .filter(|e| {
            matches!(
                e,
                excavator::rt::record::MetaEvent::Plan {
                    plan: excavator::rt::PlanSpec::Experiment { .. },
                    ..
                }
            )
        })
        .count();
    assert_eq!(experiments, 2);
    let report = replay_file(&path).unwrap();
    assert_eq!(report.commands_differing, 0, "{report:?}");
    assert!(report.ticks > 500);
}

/// An experiment's tick checks the encoders as a controller's does: an angle that
/// jumps (a glitch, a slipped encoder) latches the loop in neutral instead of being
/// answered by the relay or the holding gains.
#[test]
fn an_encoder_jump_during_an_experiment_latches_the_loop() {
    use control_core::controller::Fault;
    use excavator::can::{CanBus, MemoryBus, TxCounters, ValveCommands};
    use excavator::rt::control_loop::LoopConfig;
    use excavator::rt::{ControlLoop, LoopPlan, LoopState, PlanContext, PlanSpec, TickInput};

    let setup = Setup::thesis(ControllerKind::P, 1);
    let ctx = PlanContext::new(setup.pass()).unwrap();
    let (loop_bus, mut plc_bus) = MemoryBus::pair();
    let (ends, mut sup) = excavator::rt::channels();
    let control = std::sync::Arc::clone(&ends.control);
    let encoders = setup.machine.encoders();
    let mut lp = ControlLoop::new(
        loop_bus,
        LoopConfig::default(),
        setup.controller,
        encoders,
        ends,
    )
    .unwrap();
    let hold = ctx.waypoint(Waypoint::AboveP1);
    let counts: [u16; 3] = std::array::from_fn(|j| encoders.counts(j, hold[j]));
    let mut tx = TxCounters::new();
    let mut now_us = 0;
    let mut tick = |lp: &mut ControlLoop<MemoryBus>, counts: [u16; 3]| {
        for f in tx.plc_frames(&plc_feedback(counts)) {
            plc_bus.send(&f).unwrap();
        }
        lp.tick(TickInput {
            now_us,
            ..TickInput::default()
        });
        now_us += 10_000;
        while plc_bus.try_recv().unwrap().is_some() {}
        let mut last = None;
        while let Some(t) = sup.telemetry.pop() {
            last = Some(t);
        }
        last.unwrap()
    };
    tick(&mut lp, counts);
    control.reset();
    assert_eq!(tick(&mut lp, counts).state, LoopState::Idle);
    let spec = PlanSpec::Experiment {
        experiment: ExperimentSpec {
            ticks: 300,
            ..steps(Joint::Boom)
        },
        from_tick: 1,
    };
    let measured = std::array::from_fn(|j| encoders.angle_rad(j, counts[j]));
    sup.plans
        .try_push(LoopPlan {
            id: 1,
            kind: spec.kind(),
            settle_ticks: spec.settle_ticks(),
            plan: ctx.build(&spec, measured).unwrap(),
            tracks_ma: [0.0; 2],
            controller: None,
            experiment: PlanContext::experiment(&spec, measured).unwrap(),
        })
        .map_err(|_| ())
        .unwrap();
    for _ in 0..5 {
        let t = tick(&mut lp, counts);
        assert!(
            matches!(t.state, LoopState::Running { .. }),
            "{:?}",
            t.state
        );
        assert_eq!(t.valves.boom_ma, 3.0);
    }
    // 200 counts (0.31 rad) in one tick: more than max_step_rad.
    let jumped = [counts[0] + 200, counts[1], counts[2]];
    let t = tick(&mut lp, jumped);
    assert!(
        matches!(
            t.state,
            LoopState::Latched {
                fault: Some(LoopFault::Controller {
                    fault: Fault::MeasurementJump {
                        joint: Joint::Boom,
                        ..
                    }
                })
            }
        ),
        "{:?}",
        t.state
    );
    assert_eq!(t.valves, ValveCommands::NEUTRAL);
}
