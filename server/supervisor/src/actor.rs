//! The supervisor actor: one tokio task owns the [`State`]; commands arrive on a
//! bounded channel, each with a reply; the machine thread's reports arrive on
//! another. Every input goes through [`step`]; the actor carries out the effects —
//! jobs for the machine, rows for the writer, messages for the stream — and publishes
//! the status snapshot the API reads without a round trip.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use control_core::kinematics::ArmGeometry;
use excavator_store::EventKind;
use serde::Serialize;
use serde_json::json;
use tokio::sync::{broadcast, mpsc, oneshot, watch};

use super::machine::{Job, MachineHandle, PassDone, Report};
use super::presence::Presence;
use super::transitions::{
    AbortReason, Activity, ActivityKind, Command, CutEnd, EStopLatency, EStopReport, Effect,
    EventIds, FinishedPass, Input, Latch, Mode, NextIds, PassEnd, Refusal, Reply, State, step,
};
use excavator_rt::{EStopSource, LoopFault};
use excavator_store::{
    Alarms, PassProfile, PassRow, PassView, Samples, Saturation, WriteOp, WriteQueue, now_rfc3339,
};

/// Commands the supervisor's queue holds; senders wait (never long: it only decides).
pub const COMMAND_QUEUE_CAPACITY: usize = 64;
/// How long a shutdown waits for the database to take what is queued: a failing
/// database must not hold the stop past systemd's `TimeoutStopSec` (30 s), so that the
/// Rerun files and the database are still closed, and the log says what was not stored.
pub const SHUTDOWN_WRITES_WAIT: std::time::Duration = std::time::Duration::from_secs(8);

/// Who sent a command (for the event log).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Who {
    pub name: String,
    pub role: String,
    pub peer: String,
}

/// The answer to a command, once it is known.
#[derive(Clone, Debug, PartialEq)]
pub enum Answer {
    /// Accepted; the id of what it started.
    Accepted { id: Option<i64> },
    /// Refused by the state (HTTP 409), with its kind for programs.
    Refused { reason: String, kind: Refusal },
}

enum Msg {
    Command {
        command: Command,
        who: Who,
        reply: oneshot::Sender<Answer>,
    },
    Shutdown {
        done: oneshot::Sender<()>,
    },
}

fn active_view(a: &Activity) -> ActiveView {
    ActiveView {
        kind: match a.kind() {
            ActivityKind::Pass => "pass",
            ActivityKind::Cut => "cut",
            ActivityKind::Trench => "trench",
            ActivityKind::Tram => "tram",
        }
        .to_owned(),
        id: a.id(),
        controller: a.controller().to_string(),
        ids: RecordIds {
            trench_id: a.trench_id(),
            cut_id: a.cut_id(),
            pass_id: a.pass_id(),
        },
        pass_index: a.pass_index(),
        cut_index: a.cut_index(),
        cuts_total: a.trench_plan().map(|t| t.cuts),
        passes_done: a.passes_done(),
        rms_target_m: a.cut_plan().map(|p| p.rms_target_m),
        max_passes: a.cut_plan().map(|p| p.max_passes),
        length_m: a.trench_plan().map(|t| t.length_m),
        tram_m: a.trench_plan().map(|t| t.tram_m),
        stop_requested: a.stop_requested(),
    }
}

/// The API's handle on the supervisor (cheap to clone).
#[derive(Clone)]
pub struct SupervisorHandle {
    tx: mpsc::Sender<Msg>,
    status: watch::Receiver<StatusView>,
    control: Arc<excavator_rt::LoopControl>,
    estop: Arc<dyn Fn() + Send + Sync>,
    presence: Arc<Presence>,
    /// Set before a shutdown's stop, shared with the actor (see [`Self::shutdown`]).
    shutting_down: Arc<AtomicBool>,
}

impl std::fmt::Debug for SupervisorHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SupervisorHandle").finish_non_exhaustive()
    }
}

impl std::fmt::Debug for Msg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Msg::Command { .. } => "Command",
            Msg::Shutdown { .. } => "Shutdown",
        })
    }
}

/// The supervisor is gone (shutting down).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("the supervisor has stopped")]
pub struct Gone;

impl SupervisorHandle {
    /// Sends a command and waits for its answer. An e-stop sets the loop's flag before
    /// anything is queued (the next tick is neutral whatever the queue holds).
    pub async fn command(&self, command: Command, who: Who) -> Result<Answer, Gone> {
        if matches!(command, Command::EStop { .. }) {
            (self.estop)();
        } else if matches!(command, Command::Abort) {
            // Controlled stop at the next tick; the supervisor records it.
            self.control.abort();
        }
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Msg::Command {
                command,
                who,
                reply,
            })
            .await
            .map_err(|_| Gone)?;
        rx.await.map_err(|_| Gone)
    }

    /// An operator's heartbeat (the stream's `{"type": "heartbeat"}` from an operator
    /// or manager token).
    pub fn operator_heartbeat(&self, token_id: i64) {
        self.presence.heartbeat_from(token_id);
    }

    /// Operator token `token_id` was revoked: its presence ends now, not at the
    /// timeout.
    pub fn operator_revoked(&self, token_id: i64) {
        self.presence.revoked(token_id);
    }

    /// The latest status.
    pub fn status(&self) -> StatusView {
        self.status.borrow().clone()
    }

    /// A receiver of status changes.
    pub fn watch(&self) -> watch::Receiver<StatusView> {
        self.status.clone()
    }

    /// Shuts down: e-stop, records closed with reason `shutdown`, machine stopped.
    ///
    /// The stop sets the loop's e-stop flag, as an API e-stop does; the actor is told
    /// first, so that the loop's report of it, whichever message it meets first, is
    /// recorded as the shutdown it is and never as an e-stop somebody pressed.
    pub async fn shutdown(&self) {
        self.shutting_down.store(true, Ordering::Release);
        (self.estop)();
        let (done, rx) = oneshot::channel();
        if self.tx.send(Msg::Shutdown { done }).await.is_ok() {
            let _ = rx.await;
        }
    }
}

pub use excavator_protocol::StreamText;
pub use excavator_protocol::{
    ActiveView, EStopView, MachineView, PresenceView, ProfileView, StatusView,
};
use excavator_protocol::{
    CutFinished, CutId, EventMessage, PassId, PassStarted, RecordIds, StreamMessage,
    TrenchFinished, TrenchId,
};

/// Everything the actor needs.
#[derive(Debug)]
pub struct SupervisorParts {
    pub machine: MachineHandle,
    pub reports: mpsc::Receiver<Report>,
    pub writes: WriteQueue,
    pub alarms: Alarms,
    pub stream: broadcast::Sender<StreamText>,
    pub geometry: ArmGeometry,
    /// The original ground surface, machine frame, m (the cut's): where the as-dug
    /// profile of the passes is measured from.
    pub surface_y_m: f64,
    pub ids: NextIds,
    /// Where the machine may travel along the trench line, m.
    pub travel_range_m: (f64, f64),
    /// Operator presence: the rule and the heartbeats.
    pub presence: Arc<Presence>,
    /// The machine profile the controllers run with.
    pub profile: ProfileView,
    /// The machine's id (`serve --machine-id`), shown in the status.
    pub machine_id: String,
}

/// How often the actor looks at the heartbeats' age.
const PRESENCE_CHECK_EVERY: std::time::Duration = std::time::Duration::from_millis(100);

struct Actor {
    state: State,
    machine: Option<MachineHandle>,
    writes: WriteQueue,
    alarms: Alarms,
    stream: broadcast::Sender<StreamText>,
    status: watch::Sender<StatusView>,
    geometry: ArmGeometry,
    surface_y_m: f64,
    /// The trench under way and its cuts (the event log names a cut "cut k of n").
    trench_cuts: Option<(TrenchId, u32)>,
    /// The cut under way and how the event log names it ("trench 3 → cut 2 of 4").
    cut_name: Option<(CutId, String)>,
    /// Where to send the answer to the reset the machine has yet to answer, and who
    /// asked (for the `reset` event, as an e-stop's names who pressed it). The answer
    /// itself is the step's.
    pending_reset: Option<(oneshot::Sender<Answer>, serde_json::Value)>,
    shutting_down: Arc<AtomicBool>,
    /// Inputs the effects produced (a job the machine did not take): run after the
    /// effects of the step that made them, in order, never in the middle of them.
    follow_ups: VecDeque<Input>,
    /// The machine's report of the pass being recorded: its metrics and samples, for
    /// the step's `RecordPass`.
    finishing: Option<PassDone>,
    machine_view: MachineView,
    presence: Arc<Presence>,
}

/// Starts the actor task; returns its handle and the task.
pub fn spawn(parts: SupervisorParts) -> (SupervisorHandle, tokio::task::JoinHandle<()>) {
    let SupervisorParts {
        machine,
        mut reports,
        writes,
        alarms,
        stream,
        geometry,
        surface_y_m,
        ids,
        travel_range_m,
        presence,
        profile,
        machine_id,
    } = parts;
    let (tx, mut rx) = mpsc::channel(COMMAND_QUEUE_CAPACITY);
    let state =
        State::start_within(ids, travel_range_m).with_presence_required(presence.config().required);
    let machine_view = MachineView {
        id: machine_id,
        transport: machine.transport.clone(),
        sim_speed: machine.sim_speed,
        profile,
    };
    let control = Arc::clone(machine.control());
    let (status_tx, status_rx) = watch::channel(status_of(&state, &machine_view, &presence));
    let estop_machine = machine.estop_fn();
    let shutting_down = Arc::new(AtomicBool::new(false));
    let mut actor = Actor {
        state,
        machine: Some(machine),
        writes,
        alarms,
        stream,
        status: status_tx,
        geometry,
        surface_y_m,
        trench_cuts: None,
        cut_name: None,
        pending_reset: None,
        shutting_down: Arc::clone(&shutting_down),
        follow_ups: VecDeque::new(),
        finishing: None,
        machine_view,
        presence: Arc::clone(&presence),
    };
    let task = tokio::spawn(async move {
        actor.event(
            EventKind::Startup,
            "service started; the machine is latched until an operator resets it".into(),
            json!({}),
            (None, None, None),
        );
        if !actor.presence.config().required {
            actor.event(
                EventKind::PresenceOff,
                "operator presence is OFF (--no-presence): auto cuts and trenches run without an operator watching".into(),
                json!({}),
                (None, None, None),
            );
        }
        let mut presence_check = tokio::time::interval(PRESENCE_CHECK_EVERY);
        presence_check.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = presence_check.tick() => actor.check_presence(),
                msg = rx.recv() => match msg {
                    Some(Msg::Command { command, who, reply }) => actor.command(command, who, reply),
                    Some(Msg::Shutdown { done }) => {
                        actor.shutdown(&mut reports).await;
                        let _ = done.send(());
                        break;
                    }
                    None => break,
                },
                report = reports.recv() => match report {
                    Some(report) => {
                        actor.report(report);
                        // Its jobs are queued: a simulated machine may let time run on.
                        if let Some(machine) = &actor.machine {
                            machine.report_handled();
                        }
                    }
                    None => {
                        actor.report(Report::Stopped("the machine thread ended".into()));
                        // Keep serving commands (refused) until shutdown.
                        while let Some(msg) = rx.recv().await {
                            match msg {
                                Msg::Command { command, who, reply } => actor.command(command, who, reply),
                                Msg::Shutdown { done } => {
                                    actor.shutdown(&mut reports).await;
                                    let _ = done.send(());
                                    return;
                                }
                            }
                        }
                        return;
                    }
                },
            }
        }
    });
    (
        SupervisorHandle {
            tx,
            status: status_rx,
            control,
            estop: estop_machine,
            presence,
            shutting_down,
        },
        task,
    )
}

fn status_of(state: &State, machine: &MachineView, presence: &Presence) -> StatusView {
    StatusView {
        version: 0,
        state: state.mode.as_str().to_owned(),
        estop: EStopView {
            latched: state.mode.is_latched(),
            reason: state.latch_reason.clone(),
            latch_id: state.latch_id,
        },
        active: state.activity.as_ref().map(active_view),
        reset_pending: state.reset_pending,
        machine: machine.clone(),
        position_m: state.position_m,
        travel_range_m: state
            .travel_range_m
            .0
            .is_finite()
            .then_some([state.travel_range_m.0, state.travel_range_m.1]),
        presence: PresenceView {
            required: state.presence_required,
            present: state.operator_present,
            timeout_s: presence.config().timeout.as_secs_f64(),
        },
    }
}

type Ids = EventIds;

fn answer_of(reply: Reply) -> Answer {
    match reply {
        Reply::Accepted { id } => Answer::Accepted { id },
        Reply::Refused { reason, kind } => Answer::Refused { reason, kind },
        // Only a reset is deferred, and its answer comes with the machine's.
        Reply::Deferred => Answer::Accepted { id: None },
    }
}

impl Actor {
    fn event(&self, kind: EventKind, message: String, details: serde_json::Value, ids: Ids) {
        let at = now_rfc3339();
        let message_on_stream = StreamMessage::Event(EventMessage {
            kind,
            message: message.clone(),
            at: at.clone(),
            code: None,
            details: Some(details.clone()),
            ids: ids.into(),
        });
        let _ = self.stream.send(message_on_stream.text());
        tracing::info!(
            kind = kind.as_str(),
            trench_id = ids.0.map(TrenchId::get),
            cut_id = ids.1.map(CutId::get),
            pass_id = ids.2.map(PassId::get),
            "{message}"
        );
        self.writes.push(WriteOp::Event {
            at,
            kind,
            message,
            details,
            trench_id: ids.0,
            cut_id: ids.1,
            pass_id: ids.2,
        });
    }

    fn publish_status(&self) {
        let mut status = status_of(&self.state, &self.machine_view, &self.presence);
        let current = self.status.borrow().version;
        status.version = current;
        let changed = *self.status.borrow() != status;
        if changed {
            status.version = current + 1;
            tracing::debug!(state = %status.state, active = ?status.active.as_ref().map(|a| (a.kind.clone(), a.id, a.pass_index)), "status");
            // The snapshot first, then the broadcast: a stream client subscribes before it
            // reads the snapshot, so it either receives this message or a snapshot that
            // already holds it — never neither.
            let message = StreamMessage::State(status.clone()).text();
            self.status.send_replace(status);
            let _ = self.stream.send(message);
        }
    }

    /// Runs one input through the transition function and carries out its effects;
    /// `details` go with the events it produces. What the effects report back waits
    /// in `follow_ups` (see [`Self::drain`]).
    fn apply(&mut self, input: Input, details: serde_json::Value) -> Option<Reply> {
        let result = step(&self.state, input);
        self.state = result.state;
        for effect in result.effects {
            self.effect(effect, &details, result.ids);
        }
        self.publish_status();
        result.reply.or(result.reset_reply)
    }

    /// Runs the inputs the effects produced, each after the step before it is done.
    fn drain(&mut self) {
        while let Some(input) = self.follow_ups.pop_front() {
            match input {
                Input::ResetAnswered(answer) => self.reset_answered(answer),
                other => {
                    self.apply(other, json!({}));
                }
            }
        }
    }

    /// The machine answered the reset (or could not be asked): the step's answer goes
    /// to the reset's sender.
    fn reset_answered(&mut self, answer: Result<(), String>) {
        let (reply, who) = self.pending_reset.take().unzip();
        let answer = self.apply(
            Input::ResetAnswered(answer),
            who.unwrap_or_else(|| json!({})),
        );
        if let (Some(reply), Some(answer)) = (reply, answer) {
            let _ = reply.send(answer_of(answer));
        }
    }

    /// The handle began a shutdown (its stop may reach the loop before its message
    /// reaches us): the state knows before it reads anything else.
    fn note_shutdown(&mut self) {
        if self.shutting_down() && !self.state.shutting_down {
            self.apply(Input::ShutdownBegun, json!({}));
        }
    }

    fn effect(&mut self, effect: Effect, details: &serde_json::Value, ids: Ids) {
        match effect {
            Effect::EStopMachine => {
                if let Some(m) = &self.machine {
                    m.estop();
                }
            }
            Effect::AbortMotion => {
                if let Some(m) = &self.machine {
                    m.abort();
                }
            }
            Effect::ResetMachine => {
                if !self.machine.as_ref().is_some_and(|m| m.submit(Job::Reset)) {
                    self.follow_ups.push_back(Input::ResetAnswered(Err(
                        "the machine is not running".into(),
                    )));
                }
            }
            Effect::StartPass {
                pass_id,
                cut_id,
                trench_id,
                index,
                controller,
                ilc_reset,
            } => {
                self.writes.push(WriteOp::PassStarted {
                    id: pass_id,
                    cut_id,
                    trench_id,
                    index,
                    controller: controller.to_string(),
                    ilc_reset,
                    machine_profile: self.machine_view.profile.name.clone(),
                });
                // Announced once its row is stored, like the pass's end: a pass the
                // stream reported survives a crash.
                self.writes.push(WriteOp::Announce(
                    StreamMessage::PassStarted(PassStarted {
                        pass_id,
                        cut_id,
                        trench_id,
                        index,
                        controller: controller.to_string(),
                        ilc_reset,
                    })
                    .text(),
                ));
                let job = Job::Pass {
                    pass_id,
                    cut_id,
                    trench_id,
                    controller,
                    ilc_reset,
                };
                if !self.machine.as_ref().is_some_and(|m| m.submit(job)) {
                    self.follow_ups.push_back(Input::PassEnded {
                        pass_id,
                        end: PassEnd::Aborted {
                            reason: AbortReason::Fault,
                        },
                        error: Some("the machine did not take the pass".into()),
                    });
                }
            }
            Effect::Tram { dx_m } => {
                if !self
                    .machine
                    .as_ref()
                    .is_some_and(|m| m.submit(Job::Tram { dx_m }))
                {
                    self.follow_ups.push_back(Input::TramEnded {
                        ok: false,
                        travelled_m: 0.0,
                    });
                }
                self.event(
                    EventKind::Tram,
                    format!("tramming {dx_m:+.2} m along the trench line"),
                    json!({"dx_m": dx_m}),
                    ids,
                );
            }
            Effect::TrenchStarted {
                id,
                controller,
                plan,
                trench,
            } => {
                self.writes.push(WriteOp::TrenchStarted {
                    id,
                    controller: controller.to_string(),
                    length_m: trench.length_m,
                    tram_m: trench.tram_m,
                    rms_target_m: plan.rms_target_m,
                    max_passes_per_cut: plan.max_passes,
                    cuts_planned: trench.cuts,
                });
                self.trench_cuts = Some((id, trench.cuts));
                self.event(
                    EventKind::TrenchStarted,
                    format!(
                        "auto trench {id}: {:.2} m in {} cuts with {controller}",
                        trench.length_m, trench.cuts
                    ),
                    json!({"trench_id": id}),
                    (Some(id), None, None),
                );
            }
            Effect::CutStarted {
                id,
                trench_id,
                index,
                controller,
                plan,
            } => {
                self.writes.push(WriteOp::CutStarted {
                    id,
                    trench_id,
                    index,
                    controller: controller.to_string(),
                    rms_target_m: plan.rms_target_m,
                    max_passes: plan.max_passes,
                });
                // Named by place, trench → cut k of n, the RMS in centimetres (the
                // cut's id is the event's `cut_id`).
                let name = match (trench_id, self.trench_cuts) {
                    (Some(t), Some((tid, n))) if tid == t => {
                        format!("trench {t} → cut {index} of {n}")
                    }
                    (Some(t), _) => format!("trench {t} → cut {index}"),
                    (None, _) => format!("auto cut {id}"),
                };
                self.event(
                    EventKind::CutStarted,
                    format!(
                        "{name}: passes until d_xy RMS is under {:.1} cm, at most {} pass{}",
                        plan.rms_target_m * 100.0,
                        plan.max_passes,
                        if plan.max_passes == 1 { "" } else { "es" }
                    ),
                    json!({}),
                    (trench_id, Some(id), None),
                );
                self.cut_name = Some((id, name));
            }
            Effect::CutEnded { id, end, reason } => {
                self.writes.push(WriteOp::CutEnded {
                    id,
                    status: end.as_str(),
                    abort_reason: reason.map(AbortReason::as_str),
                });
                self.writes.push(WriteOp::Announce(
                    StreamMessage::CutFinished(CutFinished {
                        cut_id: id,
                        status: end.as_str().to_owned(),
                        abort_reason: reason.map(|r| r.as_str().to_owned()),
                    })
                    .text(),
                ));
                let name = match self.cut_name.take() {
                    Some((cut, name)) if cut == id => name,
                    _ => format!("cut {id}"),
                };
                // In words; the stored code is the event's `status` (and `abort_reason`).
                let words = match end {
                    CutEnd::ReachedTarget => "target reached".to_owned(),
                    CutEnd::PassLimit => "pass limit reached, target missed".to_owned(),
                    CutEnd::Stopped => "stopped after a pass".to_owned(),
                    CutEnd::Aborted => match reason {
                        Some(r) => format!(
                            "aborted ({})",
                            match r {
                                AbortReason::Estop => "emergency stop",
                                AbortReason::Fault => "machine fault",
                                AbortReason::Operator => "the operator's abort",
                                AbortReason::Shutdown => "the service's shutdown",
                                AbortReason::Restart => "the service restarted",
                                AbortReason::PresenceLost => "no operator present",
                            }
                        ),
                        None => "aborted".to_owned(),
                    },
                };
                self.event(
                    EventKind::CutFinished,
                    format!("{name}: {words}"),
                    json!({"status": end.as_str()}),
                    (ids.0, Some(id), None),
                );
            }
            Effect::TrenchEnded { id, end, reason } => {
                metrics::counter!(excavator_protocol::telemetry::TRENCHES, "outcome" => end.as_str())
                    .increment(1);
                self.writes.push(WriteOp::TrenchEnded {
                    id,
                    status: end.as_str(),
                    abort_reason: reason.map(AbortReason::as_str),
                });
                self.writes.push(WriteOp::Announce(
                    StreamMessage::TrenchFinished(TrenchFinished {
                        trench_id: id,
                        status: end.as_str().to_owned(),
                        abort_reason: reason.map(|r| r.as_str().to_owned()),
                    })
                    .text(),
                ));
                self.event(
                    EventKind::TrenchFinished,
                    format!("trench {id}: {}", end.as_str()),
                    json!({"status": end.as_str()}),
                    (Some(id), None, None),
                );
            }
            Effect::Event { kind, message } => {
                let mut details = details.clone();
                // The latch an e-stop, a fault or a reset is about.
                if matches!(
                    kind,
                    EventKind::Estop
                        | EventKind::EstopRequested
                        | EventKind::Fault
                        | EventKind::Reset
                        | EventKind::ResetRefused
                ) && let Some(d) = details.as_object_mut()
                {
                    d.insert("latch_id".into(), json!(self.state.latch_id));
                }
                self.event(kind, message, details, ids);
            }
            Effect::RecordPass(finished) => self.record_pass(finished),
            Effect::EStopLatched { message, latency } => {
                self.estop_latched(message, latency, details, ids)
            }
        }
    }

    /// The loop latched on an e-stop: counted, its latency recorded (API e-stops: the
    /// request's time is the API's), and its event.
    fn estop_latched(
        &self,
        message: String,
        latency: EStopLatency,
        details: &serde_json::Value,
        ids: Ids,
    ) {
        let source = match latency.origin {
            EStopSource::Api => "api",
            EStopSource::Radio => "radio",
        };
        metrics::counter!(excavator_protocol::telemetry::ESTOPS, "source" => source).increment(1);
        if latency.origin == EStopSource::Api {
            metrics::histogram!(excavator_protocol::telemetry::ESTOP_LATENCY)
                .record(latency.took.as_secs_f64());
            metrics::histogram!(excavator_protocol::telemetry::ESTOP_LATENCY_TICKS)
                .record(latency.ticks as f64);
        }
        let mut details = details.clone();
        if let Some(d) = details.as_object_mut() {
            for (key, value) in [
                ("source", json!(source)),
                ("latency_ticks", json!(latency.ticks)),
                ("latency_ms", json!(latency.took.as_secs_f64() * 1000.0)),
                ("requested_tick", json!(latency.requested_tick)),
                ("latched_tick", json!(latency.latched_tick)),
                (
                    "clock",
                    json!(if latency.measured {
                        "measured"
                    } else {
                        "ticks"
                    }),
                ),
                ("latch_id", json!(self.state.latch_id)),
            ] {
                d.insert(key.into(), value);
            }
        }
        self.event(EventKind::Estop, message, details, ids);
    }

    /// Tells the supervisor when an operator's presence comes or goes.
    fn check_presence(&mut self) {
        let present = self.presence.present(std::time::Instant::now());
        if present != self.state.operator_present {
            let age_s = self
                .presence
                .age(std::time::Instant::now())
                .map(|a| a.as_secs_f64());
            self.apply(
                Input::Presence { present },
                json!({"last_heartbeat_age_s": age_s, "timeout_s": self.presence.config().timeout.as_secs_f64()}),
            );
            self.drain();
        }
    }

    /// Whether the service is shutting down (set by the handle before its stop).
    fn shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::Acquire)
    }

    fn command(&mut self, command: Command, who: Who, reply: oneshot::Sender<Answer>) {
        // Decided on the presence of now, not of the last periodic look (an operator's
        // first heartbeat may be younger than it).
        self.check_presence();
        self.note_shutdown();
        let details = json!({"by": who.name, "role": who.role, "peer": who.peer});
        let is_reset = matches!(command, Command::Reset { .. });
        let name = command.name();
        let answer = self.apply(Input::Command(command), details.clone());
        // One line per command with its outcome (the audit log has the HTTP side).
        match &answer {
            Some(Reply::Refused { reason, .. }) => {
                tracing::info!(command = name, by = %who.name, role = %who.role, peer = %who.peer, outcome = "refused", reason = %reason, "command")
            }
            Some(Reply::Accepted { id }) => {
                tracing::info!(command = name, by = %who.name, role = %who.role, peer = %who.peer, outcome = "accepted", id, "command")
            }
            Some(Reply::Deferred) | None => {
                tracing::info!(command = name, by = %who.name, role = %who.role, peer = %who.peer, outcome = "pending", "command")
            }
        }
        match answer {
            Some(Reply::Accepted { id }) => {
                let _ = reply.send(Answer::Accepted { id });
            }
            Some(Reply::Refused { reason, kind }) => {
                let _ = reply.send(Answer::Refused { reason, kind });
            }
            Some(Reply::Deferred) if is_reset => {
                if let Some((old, _)) = self.pending_reset.replace((reply, details)) {
                    let _ = old.send(Answer::Refused {
                        reason: "superseded by another reset".into(),
                        kind: Refusal::ResetNotYet,
                    });
                }
            }
            Some(Reply::Deferred) | None => {
                let _ = reply.send(Answer::Accepted { id: None });
            }
        }
        self.drain();
    }

    fn report(&mut self, report: Report) {
        self.note_shutdown();
        match report {
            Report::ResetAnswered(answer) => self.reset_answered(answer),
            Report::Latched {
                fault:
                    LoopFault::EStop {
                        origin,
                        requested_tick,
                        latched_tick,
                    },
                time_us,
                ..
            } => {
                // The loop's clock reads in µs; the report says its unit in its type.
                let requested_at = match origin {
                    EStopSource::Api => self
                        .machine
                        .as_ref()
                        .and_then(|m| m.estop_requested_us())
                        .map(std::time::Duration::from_micros),
                    EStopSource::Radio => None,
                };
                self.apply(
                    Input::EStopLatched(EStopReport {
                        origin,
                        requested_tick,
                        latched_tick,
                        requested_at,
                        latched_at: std::time::Duration::from_micros(time_us),
                    }),
                    json!({}),
                );
            }
            Report::Latched { fault, tick, .. } => {
                let details = json!({"fault": fault, "tick": tick});
                self.apply(
                    Input::Latched(Latch::Fault {
                        message: fault.to_string(),
                    }),
                    details,
                );
            }
            Report::PassDone(done) => self.pass_done(*done),
            Report::TramDone {
                result,
                travelled_m,
            } => {
                if let Err(err) = &result {
                    self.event(
                        EventKind::TramFailed,
                        format!("tram did not complete: {err}"),
                        json!({}),
                        self.state.event_ids(),
                    );
                }
                self.apply(
                    Input::TramEnded {
                        ok: result.is_ok(),
                        travelled_m,
                    },
                    json!({"travelled_m": travelled_m}),
                );
            }
            Report::Stopped(reason) => {
                self.alarms.raise(
                    "machine_stopped",
                    format!("the machine interface stopped: {reason}"),
                );
                self.machine = None;
                self.apply(
                    Input::Latched(Latch::Fault {
                        message: format!("the machine interface stopped: {reason}"),
                    }),
                    json!({}),
                );
            }
        }
        self.drain();
    }

    fn pass_done(&mut self, done: PassDone) {
        let input = Input::PassEnded {
            pass_id: done.pass_id,
            end: match (done.aborted, done.outcome.as_ref()) {
                (Some(reason), _) => PassEnd::Aborted { reason },
                (None, Some(o)) => PassEnd::Completed {
                    dxy_rms_m: o.metrics.dxy_rms_m,
                },
                (None, None) => PassEnd::Completed {
                    dxy_rms_m: f64::NAN,
                },
            },
            error: done.error.clone(),
        };
        self.finishing = Some(done);
        self.apply(input, json!({}));
        self.finishing = None;
    }

    /// Records a finished pass as the step decided (its metrics and samples are the
    /// machine's report's, when it made one).
    fn record_pass(&mut self, finished: FinishedPass) {
        let done = self
            .finishing
            .take()
            .filter(|d| d.pass_id == finished.pass_id);
        let reason = finished.abort_reason;
        let outcome = done.as_ref().and_then(|d| d.outcome.as_ref());
        let metrics = outcome.map(|o| o.metrics);
        let controller = finished.controller.map_or("unknown", |c| c.as_str());
        metrics::counter!(
            excavator_protocol::telemetry::PASSES,
            "outcome" => if reason.is_some() { "aborted" } else { "completed" },
            "controller" => controller
        )
        .increment(1);
        if let (None, Some(m)) = (reason, metrics) {
            metrics::gauge!(excavator_protocol::telemetry::LAST_PASS_DXY).set(m.dxy_rms_m);
        }
        let row = PassRow {
            id: finished.pass_id,
            outcome: if reason.is_some() {
                "aborted"
            } else {
                "completed"
            },
            abort_reason: reason.map(AbortReason::as_str),
            dxy_rms_m: metrics.map_or(f64::NAN, |m| m.dxy_rms_m),
            theta_rms_rad: metrics.map_or(f64::NAN, |m| m.theta_rms_rad),
            overshoot_m: metrics.map_or(f64::NAN, |m| m.overshoot_m),
            saturation: metrics.map_or([f64::NAN; 3], |m| m.saturation),
            duration_s: metrics.map_or(f64::NAN, |m| m.duration_s),
            soil_removed_m3: outcome.map(|o| o.soil_removed_m3).filter(|v| v.is_finite()),
        };
        let samples = done
            .as_ref()
            .and_then(|d| d.record.as_ref())
            .map(|r| Samples::from_record(r, &self.geometry));
        let finite = |x: f64| x.is_finite().then_some(x);
        let view = PassView {
            id: row.id,
            index: i64::from(finished.index),
            cut_id: finished.cut_id,
            trench_id: finished.trench_id,
            controller: finished
                .controller
                .map_or_else(String::new, |c| c.to_string()),
            dxy_rms_m: finite(row.dxy_rms_m),
            theta_rms_rad: finite(row.theta_rms_rad),
            overshoot_m: finite(row.overshoot_m),
            saturation: Saturation {
                boom: finite(row.saturation[0]),
                stick: finite(row.saturation[1]),
                bucket: finite(row.saturation[2]),
            },
            duration_s: finite(row.duration_s),
            soil_removed_m3: row.soil_removed_m3,
            ilc_reset: false,
            outcome: Some(row.outcome.to_owned()),
            abort_reason: row.abort_reason.map(str::to_owned),
            started_at: String::new(),
            finished_at: Some(now_rfc3339()),
            machine_profile: self.machine_view.profile.name.clone(),
            machine_id: self.machine_view.id.clone(),
        };
        // The ground it left along the trench line, from its own tip trace (a pass
        // does not move the machine: it stood where the state says it is).
        let profile = samples
            .as_ref()
            .filter(|_| finished.trench_id.is_some())
            .and_then(|s| PassProfile::from_samples(s, self.state.position_m, self.surface_y_m));
        // Announced only once stored, by the writer in its queue's order: a pass the
        // stream reported is never lost, and a recorder never hears of its end after
        // the next pass's start.
        self.writes.push(WriteOp::PassFinished {
            row,
            samples,
            final_dxy_for_cut: finished.cut_id.filter(|_| finished.final_for_cut),
            announce: Some(Box::new(view)),
        });
        if let Some(profile) = profile {
            self.writes.push(WriteOp::PassProfile {
                pass_id: finished.pass_id,
                trench_id: finished.trench_id,
                cut_id: finished.cut_id,
                profile: Box::new(profile),
            });
        }
        if let Some((kind, message)) = finished.error_event {
            self.event(
                kind,
                message,
                json!({}),
                (finished.trench_id, finished.cut_id, Some(finished.pass_id)),
            );
        }
    }

    async fn shutdown(&mut self, reports: &mut mpsc::Receiver<Report>) {
        self.shutting_down.store(true, Ordering::Release);
        let busy = self.state.activity.and_then(|a| a.pass_id());
        let mode = self.state.mode;
        self.apply(Input::Shutdown, json!({}));
        self.drain();
        // Let the running pass report its end (it ends at the next tick: e-stopped).
        if busy.is_some() || matches!(mode, Mode::Tramming) {
            let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(5);
            while let Ok(Some(report)) = tokio::time::timeout_at(deadline, reports.recv()).await {
                let is_end = matches!(report, Report::PassDone(_) | Report::TramDone { .. });
                self.report(report);
                if is_end {
                    break;
                }
            }
        }
        self.event(
            EventKind::Shutdown,
            "service shutting down: e-stopped, valves neutral".into(),
            json!({}),
            (None, None, None),
        );
        if let Some(machine) = self.machine.take() {
            let _ = tokio::task::spawn_blocking(move || machine.shutdown()).await;
        }
        // The pass's end and the shutdown's rows, if the database takes them in time
        // (`serve` says what it did not).
        let _ = tokio::time::timeout(SHUTDOWN_WRITES_WAIT, self.writes.flush()).await;
    }
}
