//! The step's rules, and its invariants property-tested.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use control_core::controller::ControllerKind;
use excavator_store::EventKind;

use super::*;
use excavator_protocol::{CutId, TrenchId};
use proptest::prelude::*;

fn idle() -> State {
    let mut s = State::start(NextIds::default());
    s = step(&s, Input::Command(Command::Reset { latch_id: None })).state;
    step(&s, Input::ResetAnswered(Ok(()))).state
}

fn reset(latch_id: u64) -> Input {
    Input::Command(Command::Reset {
        latch_id: Some(latch_id),
    })
}

fn estop() -> Input {
    Input::Command(Command::EStop {
        reason: "test".into(),
    })
}

fn api_latch() -> Input {
    Input::Latched(Latch::EStop {
        message: "neutral".into(),
        from_api: true,
    })
}

fn refusal(r: &Step) -> Option<Refusal> {
    match &r.reply {
        Some(Reply::Refused { kind, .. }) => Some(*kind),
        _ => None,
    }
}

#[test]
fn a_reset_names_its_latch_and_an_older_one_is_stale() {
    let s = State::start(NextIds {
        latch: 41,
        ..NextIds::default()
    });
    // The start-up latch is above every earlier run's.
    assert_eq!(s.latch_id, 42);
    assert_eq!(refusal(&step(&s, reset(41))), Some(Refusal::StaleLatch));
    let r = step(&s, reset(42));
    assert_eq!(r.reply, Some(Reply::Deferred));
    let s = step(&r.state, Input::ResetAnswered(Ok(()))).state;
    assert_eq!(s.mode, Mode::Idle);
    // One press, one latch, whichever of the command and the loop's report comes
    // first.
    let command_first = step(&step(&s, estop()).state, api_latch()).state;
    let report_first = step(&step(&s, api_latch()).state, estop()).state;
    assert_eq!(command_first.latch_id, 43);
    assert_eq!(report_first.latch_id, 43);
    // A reset of the latch before refuses; a press while latched is a new latch.
    assert_eq!(
        refusal(&step(&command_first, reset(42))),
        Some(Refusal::StaleLatch)
    );
    let again = step(&command_first, estop()).state;
    assert_eq!(again.latch_id, 44);
    assert_eq!(refusal(&step(&again, reset(43))), Some(Refusal::StaleLatch));
    // A fault is a latch of its own.
    let fault = step(
        &s,
        Input::Latched(Latch::Fault {
            message: "feedback stale".into(),
        }),
    )
    .state;
    assert_eq!(fault.latch_id, 43);
    assert_eq!(fault.mode, Mode::Fault);
}

#[test]
fn an_estop_while_a_reset_is_on_its_way_stays_latched() {
    let s = step(&step(&idle(), estop()).state, api_latch()).state;
    let latch = s.latch_id;
    let s = step(&s, reset(latch)).state;
    assert!(s.reset_pending);
    // Pressed again before the machine answered the reset.
    let s = step(&s, estop()).state;
    assert_eq!(s.latch_id, latch + 1);
    // The loop took the reset before it saw the new flag: still latched.
    let r = step(&s, Input::ResetAnswered(Ok(())));
    assert_eq!(r.state.mode, Mode::Estopped);
    assert!(
        r.effects.iter().any(|e| matches!(
            e,
            Effect::Event {
                kind: EventKind::ResetRefused,
                ..
            }
        )),
        "{:?}",
        r.effects
    );
    // Its latch on the new flag confirms the new press, not another latch.
    assert_eq!(
        refusal(&step(&r.state, reset(latch + 1))),
        Some(Refusal::ResetNotYet)
    );
    let s = step(&r.state, api_latch()).state;
    assert_eq!(s.latch_id, latch + 1);
    let s = step(
        &step(&s, reset(latch + 1)).state,
        Input::ResetAnswered(Ok(())),
    )
    .state;
    assert_eq!(s.mode, Mode::Idle);
}

/// The running pass ends with `dxy_rms_m`.
fn end_pass(s: &State, dxy_rms_m: f64) -> Step {
    let id = s.activity.and_then(|a| a.pass_id()).unwrap();
    step(
        s,
        Input::PassEnded {
            pass_id: id,
            error: None,
            end: PassEnd::Completed { dxy_rms_m },
        },
    )
}

fn plan() -> CutPlan {
    CutPlan {
        rms_target_m: 0.05,
        max_passes: 3,
    }
}

fn trench(cuts: u32) -> TrenchPlan {
    TrenchPlan {
        length_m: 3.6,
        tram_m: 0.9,
        cuts,
    }
}

fn starts(fx: &[Effect]) -> usize {
    fx.iter()
        .filter(|e| matches!(e, Effect::StartPass { .. } | Effect::Tram { .. }))
        .count()
}

#[test]
fn starts_latched_and_a_reset_brings_it_idle() {
    let s = State::start(NextIds::default());
    assert_eq!(s.mode, Mode::Estopped);
    let r = step(
        &s,
        Input::Command(Command::DigPass {
            controller: ControllerKind::P,
        }),
    );
    assert!(matches!(r.reply, Some(Reply::Refused { .. })));
    assert!(r.effects.is_empty());
    let r = step(&s, Input::Command(Command::Reset { latch_id: None }));
    assert_eq!(r.reply, Some(Reply::Deferred));
    assert_eq!(r.effects, vec![Effect::ResetMachine]);
    let r = step(&r.state, Input::ResetAnswered(Ok(())));
    assert_eq!(r.state.mode, Mode::Idle);
}

#[test]
fn a_refused_reset_stays_latched() {
    let s = State::start(NextIds::default());
    let s = step(&s, Input::Command(Command::Reset { latch_id: None })).state;
    let r = step(
        &s,
        Input::ResetAnswered(Err("the radio e-stop is pressed".into())),
    );
    assert_eq!(r.state.mode, Mode::Estopped);
    assert!(!r.state.reset_pending);
}

#[test]
fn a_second_command_while_digging_is_refused_not_queued() {
    let s = idle();
    let r = step(
        &s,
        Input::Command(Command::DigPass {
            controller: ControllerKind::PDobIlc,
        }),
    );
    assert_eq!(r.reply, Some(Reply::Accepted { id: Some(1) }));
    assert_eq!(r.state.mode, Mode::Digging);
    let r2 = step(
        &r.state,
        Input::Command(Command::AutoCut {
            controller: ControllerKind::P,
            plan: plan(),
        }),
    );
    match r2.reply {
        Some(Reply::Refused { reason, kind }) => {
            assert!(reason.contains("dig pass"), "{reason}");
            assert_eq!(kind, Refusal::Busy);
        }
        other => panic!("{other:?}"),
    }
    assert!(r2.effects.is_empty());
    assert_eq!(r2.state, r.state);
}

#[test]
fn auto_cut_stops_at_the_target_or_the_limit() {
    let s = idle();
    let r = step(
        &s,
        Input::Command(Command::AutoCut {
            controller: ControllerKind::PIlc,
            plan: plan(),
        }),
    );
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::StartPass {
            ilc_reset: true,
            ..
        }
    )));
    let mut s = r.state;
    for (k, dxy) in [0.2, 0.1].into_iter().enumerate() {
        let r = end_pass(&s, dxy);
        assert_eq!(starts(&r.effects), 1, "pass {}", k + 2);
        assert!(
            r.effects.iter().any(|e| matches!(
                e,
                Effect::StartPass {
                    ilc_reset: false,
                    ..
                }
            )),
            "the ILC keeps learning"
        );
        s = r.state;
    }
    let r = end_pass(&s, 0.09);
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::CutEnded {
            end: CutEnd::PassLimit,
            ..
        }
    )));
    assert_eq!(r.state.mode, Mode::Idle);
    assert_eq!(r.state.activity, None);

    let r = step(
        &idle(),
        Input::Command(Command::AutoCut {
            controller: ControllerKind::PIlc,
            plan: plan(),
        }),
    );
    let r = end_pass(&r.state, 0.04);
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::CutEnded {
            end: CutEnd::ReachedTarget,
            ..
        }
    )));
}

#[test]
fn a_trench_trams_back_and_resets_the_ilc_at_each_cut() {
    let mut s = step(
        &idle(),
        Input::Command(Command::AutoTrench {
            controller: ControllerKind::PDobIlc,
            plan: plan(),
            trench: trench(2),
        }),
    )
    .state;
    let r = end_pass(&s, 0.01);
    assert_eq!(r.state.mode, Mode::Tramming);
    assert!(r.effects.contains(&Effect::Tram { dx_m: -0.9 }));
    s = r.state;
    let r = step(
        &s,
        Input::TramEnded {
            ok: true,
            travelled_m: -0.9,
        },
    );
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::StartPass {
            ilc_reset: true,
            index: 1,
            ..
        }
    )));
    assert!(
        r.effects
            .iter()
            .any(|e| matches!(e, Effect::CutStarted { index: 2, .. }))
    );
    let r = end_pass(&r.state, 0.01);
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::TrenchEnded {
            end: TrenchEnd::Completed,
            ..
        }
    )));
    assert_eq!(r.state.mode, Mode::Idle);
}

#[test]
fn estop_mid_trench_aborts_it_and_a_reset_does_not_resume() {
    let s = step(
        &idle(),
        Input::Command(Command::AutoTrench {
            controller: ControllerKind::PDobIlc,
            plan: plan(),
            trench: trench(4),
        }),
    )
    .state;
    let r = step(
        &s,
        Input::Command(Command::EStop {
            reason: "test".into(),
        }),
    );
    assert_eq!(r.effects[0], Effect::EStopMachine);
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::TrenchEnded {
            end: TrenchEnd::Aborted,
            reason: Some(AbortReason::Estop),
            ..
        }
    )));
    assert_eq!(r.state.mode, Mode::Estopped);
    assert_eq!(r.state.activity, None);
    let s = step(&r.state, Input::Command(Command::Reset { latch_id: None })).state;
    let r = step(&s, Input::ResetAnswered(Ok(())));
    assert_eq!(r.state.mode, Mode::Idle);
    assert_eq!(starts(&r.effects), 0);
    // The pass that was running reports its end after the latch: nothing restarts.
    let r = step(
        &r.state,
        Input::PassEnded {
            pass_id: PassId(1),
            error: None,
            end: PassEnd::Aborted {
                reason: AbortReason::Estop,
            },
        },
    );
    assert_eq!(starts(&r.effects), 0);
    assert_eq!(r.state.mode, Mode::Idle);
}

#[test]
fn a_trench_or_tram_off_the_ground_is_refused_and_position_follows_the_trams() {
    let mut s = State::start_within(NextIds::default(), (-10.0, 1.5));
    s = step(&s, Input::Command(Command::Reset { latch_id: None })).state;
    s = step(&s, Input::ResetAnswered(Ok(()))).state;
    let r = step(&s, Input::Command(Command::Tram { dx_m: 2.0 }));
    assert!(
        matches!(r.reply, Some(Reply::Refused { .. })),
        "{:?}",
        r.reply
    );
    let r = step(&s, Input::Command(Command::Tram { dx_m: -8.0 }));
    assert_eq!(r.effects, vec![Effect::Tram { dx_m: -8.0 }]);
    // "Stop after the pass" has no pass to wait for: refused, saying what does stop.
    let stop = step(&r.state, Input::Command(Command::Stop));
    match stop.reply {
        Some(Reply::Refused { reason, kind }) => {
            assert!(reason.contains("abort it"), "{reason}");
            assert_eq!(kind, Refusal::NotStoppable);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(stop.state, r.state);
    let s = step(
        &r.state,
        Input::TramEnded {
            ok: true,
            travelled_m: -8.0,
        },
    )
    .state;
    assert_eq!(s.position_m, -8.0);
    assert_eq!(s.mode, Mode::Idle);
    // A 3.6 m trench needs 2.7 m more behind it.
    let r = step(
        &s,
        Input::Command(Command::AutoTrench {
            controller: ControllerKind::P,
            plan: plan(),
            trench: trench(4),
        }),
    );
    match r.reply {
        Some(Reply::Refused { reason, kind }) => {
            assert!(reason.contains("tram forward"), "{reason}");
            assert_eq!(kind, Refusal::OutOfTravel);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_reset_waits_until_the_loop_has_latched_for_the_estop() {
    let s = idle();
    let s = step(&s, Input::Command(Command::EStop { reason: "x".into() })).state;
    let r = step(&s, Input::Command(Command::Reset { latch_id: None }));
    assert!(
        matches!(r.reply, Some(Reply::Refused { .. })),
        "{:?}",
        r.reply
    );
    assert!(r.effects.is_empty());
    let s = step(
        &s,
        Input::Latched(Latch::EStop {
            message: "api".into(),
            from_api: true,
        }),
    )
    .state;
    let r = step(&s, Input::Command(Command::Reset { latch_id: None }));
    assert_eq!(r.reply, Some(Reply::Deferred));
}

#[test]
fn an_estop_keeps_who_pressed_it_when_the_loop_reports_first() {
    let press = |s: &State, reason: &str| {
        step(
            s,
            Input::Command(Command::EStop {
                reason: reason.into(),
            }),
        )
    };
    let loop_latched = |s: &State, message: &str, from_api: bool| {
        step(
            s,
            Input::Latched(Latch::EStop {
                message: message.into(),
                from_api,
            }),
        )
        .state
    };
    // The API sets the loop's flag before it queues the command, so the loop's
    // report of the latch can reach the supervisor first.
    let s = step(
        &idle(),
        Input::Command(Command::DigPass {
            controller: ControllerKind::P,
        }),
    )
    .state;
    let s = loop_latched(&s, "e-stop from the API: neutral at tick 9", true);
    assert_eq!(s.mode, Mode::Estopped);
    assert_eq!(s.activity, None);
    let r = press(&s, "Escape key in the dashboard (first operator)");
    assert_eq!(
        r.state.latch_reason.as_deref(),
        Some("Escape key in the dashboard (first operator)")
    );
    assert!(r.effects.contains(&Effect::Event {
        kind: EventKind::EstopRequested,
        message: "e-stop: Escape key in the dashboard (first operator)".into(),
    }));
    // A second press is one, and keeps the reason.
    let again = press(&r.state, "E-stop button");
    assert_eq!(again.state.latch_reason, r.state.latch_reason);
    assert!(again.effects.contains(&Effect::Event {
        kind: EventKind::EstopRequested,
        message: "e-stop pressed while latched: E-stop button".into(),
    }));
    // The radio's e-stop has no command: a press after it does not take its place.
    let radio = press(
        &loop_latched(&idle(), "e-stop from the radio", false),
        "E-stop button",
    );
    assert_eq!(
        radio.state.latch_reason.as_deref(),
        Some("e-stop from the radio")
    );
}

fn dig_pass(s: &State) -> State {
    step(
        s,
        Input::Command(Command::DigPass {
            controller: ControllerKind::P,
        }),
    )
    .state
}

/// The machine reports pass `pass_id` stopped early for `reason` (saying `error`).
fn pass_aborted(s: &State, pass_id: PassId, reason: AbortReason, error: Option<&str>) -> Step {
    step(
        s,
        Input::PassEnded {
            pass_id,
            error: error.map(str::to_owned),
            end: PassEnd::Aborted { reason },
        },
    )
}

fn recorded(r: &Step) -> FinishedPass {
    match r.effects.first() {
        Some(Effect::RecordPass(f)) => f.clone(),
        other => panic!("the pass's record comes first: {other:?}"),
    }
}

#[test]
fn the_estop_latency_is_the_steps_measured_on_the_clock_or_counted_in_ticks() {
    let report = |requested_at| EStopReport {
        origin: EStopSource::Api,
        requested_tick: 100,
        latched_tick: 102,
        requested_at,
        latched_at: Duration::from_micros(1_015_000),
    };
    let r = step(
        &dig_pass(&idle()),
        Input::EStopLatched(report(Some(Duration::from_secs(1)))),
    );
    assert_eq!(r.state.mode, Mode::Estopped);
    let latency = r.effects.iter().find_map(|e| match e {
        Effect::EStopLatched { message, latency } => Some((message.clone(), *latency)),
        _ => None,
    });
    let (message, latency) = latency.expect("the latch's event");
    assert_eq!(
        message,
        "e-stop from the API: neutral at tick 102, 2 tick(s) after the request"
    );
    assert_eq!(latency.ticks, 2);
    assert!(latency.measured);
    assert_eq!(latency.took, Duration::from_millis(15), "{latency:?}");
    // A request time after the latch (another run's clock) is not a measurement.
    let fallback = report(Some(Duration::from_secs(2))).latency();
    assert!(!fallback.measured);
    assert_eq!(
        fallback.took,
        Duration::from_millis(20),
        "two 10 ms periods"
    );
    // The latch ended the pass: its events belong to it.
    assert_eq!(r.ids, (None, None, Some(PassId(1))));
}

#[test]
fn a_shutdowns_own_stop_is_no_estop_and_ends_what_runs_for_the_shutdown() {
    let s = step(&idle(), auto_trench(3)).state;
    let s = step(&s, Input::ShutdownBegun).state;
    // The loop latched on the shutdown's flag before the shutdown's message came.
    let r = step(
        &s,
        Input::EStopLatched(EStopReport {
            origin: EStopSource::Api,
            requested_tick: 5,
            latched_tick: 6,
            requested_at: None,
            latched_at: Duration::ZERO,
        }),
    );
    assert!(r.effects.is_empty(), "{:?}", r.effects);
    assert_eq!(r.state, s);
    // Commands other than the e-stop are refused from now on.
    let refused = step(&s, Input::Command(Command::Stop));
    assert_eq!(refusal(&refused), Some(Refusal::ShuttingDown));
    let r = step(&s, Input::Shutdown);
    assert!(r.effects.contains(&Effect::TrenchEnded {
        id: TrenchId(1),
        end: TrenchEnd::Aborted,
        reason: Some(AbortReason::Shutdown),
    }));
    // The pass the loop stopped reports an e-stop: recorded as the shutdown.
    let r = pass_aborted(&r.state, PassId(1), AbortReason::Estop, Some("e-stopped"));
    let f = recorded(&r);
    assert_eq!(f.abort_reason, Some(AbortReason::Shutdown));
    assert_eq!((f.trench_id, f.cut_id), (Some(TrenchId(1)), Some(CutId(1))));
    assert_eq!(
        f.error_event,
        Some((
            EventKind::PassAborted,
            "pass 1: stopped for the service's shutdown".into()
        ))
    );
}

#[test]
fn a_pass_stopped_for_presence_lost_is_recorded_so_and_one_a_latch_ended_keeps_its_cut() {
    let s = step(&supervised(), auto_trench(2)).state;
    let s = step(&s, Input::Presence { present: false }).state;
    let r = pass_aborted(&s, PassId(1), AbortReason::Operator, Some("aborted"));
    let f = recorded(&r);
    assert_eq!(f.abort_reason, Some(AbortReason::PresenceLost));
    assert_eq!(f.controller, Some(ControllerKind::PDobIlc));
    assert_eq!(r.state.mode, Mode::Paused);

    // A fault ends the trench; the pass's end, after it, still belongs to its cut.
    let s = step(&supervised(), auto_trench(2)).state;
    let r = step(
        &s,
        Input::Latched(Latch::Fault {
            message: "feedback stale".into(),
        }),
    );
    assert_eq!(r.state.activity, None);
    assert_eq!(r.state.interrupted.map(|a| a.id()), Some(1));
    let r = pass_aborted(&r.state, PassId(1), AbortReason::Fault, None);
    let f = recorded(&r);
    assert_eq!(
        (f.trench_id, f.cut_id, f.index),
        (Some(TrenchId(1)), Some(CutId(1)), 1)
    );
    assert!(!f.final_for_cut);
    assert_eq!(f.abort_reason, Some(AbortReason::Fault));
}

#[test]
fn the_answer_to_a_reset_is_the_steps() {
    let s = step(&step(&idle(), estop()).state, api_latch()).state;
    let latch = s.latch_id;
    let pending = step(&s, reset(latch)).state;
    let ok = step(&pending, Input::ResetAnswered(Ok(())));
    assert_eq!(ok.reset_reply, Some(Reply::Accepted { id: None }));
    let no = step(
        &pending,
        Input::ResetAnswered(Err("radio e-stop held".into())),
    );
    assert_eq!(
        no.reset_reply,
        Some(Reply::Refused {
            reason: "reset refused: radio e-stop held".into(),
            kind: Refusal::ResetRefused,
        })
    );
    // Pressed again while it was on its way: stale.
    let again = step(&pending, estop()).state;
    let stale = step(&again, Input::ResetAnswered(Ok(())));
    assert!(
        matches!(
            stale.reset_reply,
            Some(Reply::Refused {
                kind: Refusal::StaleLatch,
                ..
            })
        ),
        "{:?}",
        stale.reset_reply
    );
    // The loop's report of the press that latched it belongs to what it ended.
    let pressed = step(&dig_pass(&idle()), estop()).state;
    let r = step(&pressed, api_latch());
    assert_eq!(r.ids, (None, None, Some(PassId(1))));
}

/// Idle, presence required, an operator present.
fn supervised() -> State {
    let mut s = idle().with_presence_required(true);
    s = step(&s, Input::Presence { present: true }).state;
    s
}

fn auto_trench(cuts: u32) -> Input {
    Input::Command(Command::AutoTrench {
        controller: ControllerKind::PDobIlc,
        plan: plan(),
        trench: trench(cuts),
    })
}

#[test]
fn an_auto_trench_is_refused_without_an_operator_present() {
    let s = idle().with_presence_required(true);
    let r = step(&s, auto_trench(2));
    match r.reply {
        Some(Reply::Refused { reason, kind }) => {
            assert!(reason.contains("no operator"), "{reason}");
            assert_eq!(kind, Refusal::NoOperator);
        }
        other => panic!("{other:?}"),
    }
    assert!(r.effects.is_empty());
    // A dig pass is one supervised motion the operator just asked for.
    let r = step(
        &s,
        Input::Command(Command::DigPass {
            controller: ControllerKind::P,
        }),
    );
    assert!(matches!(r.reply, Some(Reply::Accepted { .. })));
    // Without the requirement (serve --no-presence) it runs.
    let r = step(&idle(), auto_trench(2));
    assert!(matches!(r.reply, Some(Reply::Accepted { .. })));
}

#[test]
fn presence_lost_mid_pass_stops_in_neutral_and_only_a_resume_goes_on() {
    let s = step(&supervised(), auto_trench(2)).state;
    let pass = s.activity.unwrap().pass_id().unwrap();
    let r = step(&s, Input::Presence { present: false });
    assert!(r.effects.contains(&Effect::AbortMotion));
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::Event {
            kind: EventKind::PresenceLost,
            ..
        }
    )));
    // The aborted pass ends; the trench waits, paused, its cut still open.
    let r = step(
        &r.state,
        Input::PassEnded {
            pass_id: pass,
            error: None,
            end: PassEnd::Aborted {
                reason: AbortReason::Operator,
            },
        },
    );
    assert_eq!(r.state.mode, Mode::Paused);
    assert_eq!(starts(&r.effects), 0);
    assert!(
        !r.effects
            .iter()
            .any(|e| matches!(e, Effect::CutEnded { .. } | Effect::TrenchEnded { .. }))
    );
    // The operator comes back: still paused, nothing moves.
    let back = step(&r.state, Input::Presence { present: true });
    assert_eq!(back.state.mode, Mode::Paused);
    assert_eq!(starts(&back.effects), 0);
    // New commands are refused while paused.
    let r2 = step(&back.state, Input::Command(Command::Tram { dx_m: 0.5 }));
    assert!(matches!(r2.reply, Some(Reply::Refused { .. })));
    // Resume: the next pass of the same cut, learning kept (no ILC reset).
    let r = step(&back.state, Input::Command(Command::Resume));
    assert!(matches!(r.reply, Some(Reply::Accepted { .. })));
    assert_eq!(r.state.mode, Mode::Digging);
    let started: Vec<_> = r
        .effects
        .iter()
        .filter_map(|e| match e {
            Effect::StartPass {
                cut_id, ilc_reset, ..
            } => Some((*cut_id, *ilc_reset)),
            _ => None,
        })
        .collect();
    assert_eq!(started, vec![(s.activity.unwrap().cut_id(), true)]);
}

#[test]
fn a_resume_needs_an_operator_present() {
    let s = step(&supervised(), auto_trench(2)).state;
    let pass = s.activity.unwrap().pass_id().unwrap();
    let s = step(&s, Input::Presence { present: false }).state;
    let s = end_pass(&s, 0.2).state;
    assert_eq!(s.mode, Mode::Paused);
    let r = step(&s, Input::Command(Command::Resume));
    assert!(matches!(r.reply, Some(Reply::Refused { .. })), "{r:?}");
    assert_ne!(pass, PassId(0));
    // Stop ends the paused trench as stopped.
    let r = step(&s, Input::Command(Command::Stop));
    assert_eq!(r.state.mode, Mode::Idle);
    assert!(r.state.activity.is_none());
    assert!(r.effects.iter().any(|e| matches!(
        e,
        Effect::TrenchEnded {
            end: TrenchEnd::Stopped,
            ..
        }
    )));
}

#[test]
fn presence_lost_while_tramming_resumes_the_rest_of_the_way() {
    let mut s = step(&supervised(), auto_trench(2)).state;
    // The first cut reaches its target: the machine trams back 0.9 m.
    s = end_pass(&s, 0.01).state;
    assert_eq!(s.mode, Mode::Tramming);
    s = step(&s, Input::Presence { present: false }).state;
    let r = step(
        &s,
        Input::TramEnded {
            ok: false,
            travelled_m: -0.3,
        },
    );
    assert_eq!(r.state.mode, Mode::Paused);
    assert!((r.state.position_m + 0.3).abs() < 1e-9);
    let s = step(&r.state, Input::Presence { present: true }).state;
    let r = step(&s, Input::Command(Command::Resume));
    assert_eq!(r.state.mode, Mode::Tramming);
    let tram: Vec<f64> = r
        .effects
        .iter()
        .filter_map(|e| match e {
            Effect::Tram { dx_m } => Some(*dx_m),
            _ => None,
        })
        .collect();
    assert_eq!(tram.len(), 1);
    assert!((tram[0] + 0.6).abs() < 1e-9, "{tram:?}");
    // Arrived: the second cut starts.
    let r = step(
        &r.state,
        Input::TramEnded {
            ok: true,
            travelled_m: -0.6,
        },
    );
    assert_eq!(r.state.mode, Mode::Digging);
    assert_eq!(r.state.activity.unwrap().cut_index(), 2);
}

#[test]
fn a_lone_dig_pass_does_not_stop_for_presence() {
    let s = step(
        &supervised(),
        Input::Command(Command::DigPass {
            controller: ControllerKind::P,
        }),
    )
    .state;
    let r = step(&s, Input::Presence { present: false });
    assert!(r.effects.is_empty());
    assert_eq!(r.state.mode, Mode::Digging);
}

fn arb_input() -> impl Strategy<Value = Input> {
    let controller = prop_oneof![Just(ControllerKind::P), Just(ControllerKind::PDobIlc),];
    prop_oneof![
        controller
            .clone()
            .prop_map(|c| Input::Command(Command::DigPass { controller: c })),
        (controller.clone(), 1u32..4).prop_map(|(c, n)| Input::Command(Command::AutoCut {
            controller: c,
            plan: CutPlan {
                rms_target_m: 0.05,
                max_passes: n
            },
        })),
        (controller, 1u32..4, 1u32..4).prop_map(|(c, n, cuts)| Input::Command(
            Command::AutoTrench {
                controller: c,
                plan: CutPlan {
                    rms_target_m: 0.05,
                    max_passes: n
                },
                trench: TrenchPlan {
                    length_m: 3.6,
                    tram_m: 0.9,
                    cuts
                },
            }
        )),
        (-3.0f64..3.0).prop_map(|dx_m| Input::Command(Command::Tram { dx_m })),
        Just(Input::Command(Command::Stop)),
        Just(Input::Command(Command::Abort)),
        Just(Input::Command(Command::EStop { reason: "p".into() })),
        Just(Input::Command(Command::Reset { latch_id: None })),
        (0i64..12, 0.0f64..0.2).prop_map(|(id, d)| Input::PassEnded {
            pass_id: PassId(id),
            error: None,
            end: PassEnd::Completed { dxy_rms_m: d },
        }),
        (0i64..12).prop_map(|id| Input::PassEnded {
            pass_id: PassId(id),
            error: None,
            end: PassEnd::Aborted {
                reason: AbortReason::Operator
            },
        }),
        any::<bool>().prop_map(|ok| Input::TramEnded {
            ok,
            travelled_m: if ok { -0.9 } else { -0.3 }
        }),
        Just(Input::ResetAnswered(Ok(()))),
        Just(Input::ResetAnswered(Err("radio".into()))),
        Just(Input::Latched(Latch::Fault {
            message: "stale".into()
        })),
        Just(Input::Latched(Latch::EStop {
            message: "radio".into(),
            from_api: false,
        })),
        any::<bool>().prop_map(|api| Input::EStopLatched(EStopReport {
            origin: if api {
                EStopSource::Api
            } else {
                EStopSource::Radio
            },
            requested_tick: 10,
            latched_tick: 11,
            requested_at: api.then_some(Duration::from_millis(100)),
            latched_at: Duration::from_millis(110),
        })),
        any::<bool>().prop_map(|present| Input::Presence { present }),
        Just(Input::Command(Command::Resume)),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]
    #[test]
    fn never_motion_while_latched_one_activity_and_reset_never_resumes(
        inputs in proptest::collection::vec(arb_input(), 1..60),
        presence_required in any::<bool>(),
    ) {
        let mut s = State::start(NextIds::default()).with_presence_required(presence_required);
        for input in inputs {
            let before = s.clone();
            let is_reset_answer = matches!(input, Input::ResetAnswered(_));
            let is_resume = matches!(input, Input::Command(Command::Resume));
            let r = step(&s, input);
            // Paused (or pausing) for presence lost: only a resume moves it again,
            // and only with an operator present; auto activities move only with one.
            let pausing = before.mode == Mode::Paused
                || before.activity.is_some_and(|a| a.pause_requested());
            if pausing && !is_resume {
                prop_assert_eq!(starts(&r.effects), 0, "{:?} -> {:?}", before, r.effects);
            }
            if presence_required
                && !r.state.operator_present
                && r.state.activity.is_some_and(|a| a.needs_presence())
            {
                prop_assert_eq!(starts(&r.effects), 0, "{:?} -> {:?}", before, r.effects);
            }
            // Nothing moves while latched, before or after the step.
            if r.state.mode.is_latched() || (before.mode.is_latched() && !is_reset_answer) {
                prop_assert_eq!(starts(&r.effects), 0, "{:?} -> {:?}", before, r.effects);
            }
            // A reset never resumes: after it, no activity and nothing started.
            if is_reset_answer && before.mode.is_latched() {
                prop_assert!(r.state.activity.is_none());
                prop_assert_eq!(starts(&r.effects), 0);
            }
            // At most one activity, and motion only with one.
            prop_assert!(starts(&r.effects) <= 1);
            if starts(&r.effects) == 1 {
                prop_assert!(r.state.activity.is_some());
            }
            // Latched and an activity never coexist.
            if r.state.mode.is_latched() {
                prop_assert!(r.state.activity.is_none());
            }
            // Idle and busy agree with the activity.
            if matches!(r.state.mode, Mode::Digging | Mode::Tramming | Mode::Paused) {
                prop_assert!(r.state.activity.is_some());
            }
            // A refused command changes nothing.
            if let Some(Reply::Refused { .. }) = r.reply {
                prop_assert_eq!(&r.state, &before);
                prop_assert!(r.effects.is_empty());
            }
            s = r.state;
        }
    }
}

#[test]
fn the_words_stored_and_reported_are_the_serde_names_and_never_change() {
    let serde_word = |v: serde_json::Value| v.as_str().unwrap().to_owned();
    for mode in [
        Mode::Estopped,
        Mode::Idle,
        Mode::Digging,
        Mode::Tramming,
        Mode::Fault,
        Mode::Paused,
    ] {
        assert_eq!(
            mode.as_str(),
            serde_word(serde_json::to_value(mode).unwrap())
        );
    }
    // Stored words: as_str, serde's name and the word itself agree.
    fn same<T: serde::Serialize + Copy>(pairs: &[(T, &str)], as_str: fn(T) -> &'static str) {
        for &(value, word) in pairs {
            assert_eq!(as_str(value), word);
            assert_eq!(
                serde_json::to_value(value).unwrap(),
                serde_json::json!(word)
            );
        }
    }
    same(
        &[
            (AbortReason::Estop, "estop"),
            (AbortReason::Fault, "fault"),
            (AbortReason::Operator, "operator"),
            (AbortReason::Shutdown, "shutdown"),
            (AbortReason::Restart, "restart"),
            (AbortReason::PresenceLost, "presence_lost"),
        ],
        AbortReason::as_str,
    );
    same(
        &[
            (CutEnd::ReachedTarget, "reached_target"),
            (CutEnd::PassLimit, "pass_limit"),
            (CutEnd::Stopped, "stopped"),
            (CutEnd::Aborted, "aborted"),
        ],
        CutEnd::as_str,
    );
    same(
        &[
            (TrenchEnd::Completed, "completed"),
            (TrenchEnd::Stopped, "stopped"),
            (TrenchEnd::Aborted, "aborted"),
        ],
        TrenchEnd::as_str,
    );
    // The API's `error.reason`: programs match on these.
    let refusals = [
        (Refusal::Latched, "latched"),
        (Refusal::Busy, "busy"),
        (Refusal::Paused, "paused"),
        (Refusal::NothingToDo, "nothing_to_do"),
        (Refusal::ResetNotYet, "reset_not_yet"),
        (Refusal::ResetRefused, "reset_refused"),
        (Refusal::StaleLatch, "stale_latch"),
        (Refusal::NoOperator, "no_operator"),
        (Refusal::OutOfTravel, "out_of_travel"),
        (Refusal::NotStoppable, "not_stoppable"),
        (Refusal::ShuttingDown, "shutting_down"),
    ];
    for (refusal, word) in refusals {
        assert_eq!(refusal.as_str(), word);
    }
}
