//! The virtual PLC behind the API's `/sim/faults` routes: [`PlcControl`] is the
//! [`SimControl`] the binary hands the API, which names neither the PLC nor the
//! simulator. Every value is checked before anything changes.

use excavator_protocol::sim::{
    FrameFaultsBody, FrameFaultsView, InjectedView, InvalidSimFaults, MAX_FRAME_COUNT,
    PlcReceivedView, PlcView, RxView, SimControl, SimFaultState, SimFaults, ValvesView,
};
use excavator_rt::can::{MessageKind, RxStats};

use super::faults::MAX_REPLAY_AGE;
use super::{FrameFaults, PlcControl};

impl SimControl for PlcControl {
    fn state(&self) -> SimFaultState {
        fault_state(self)
    }

    fn inject(&self, body: &SimFaults) -> Result<SimFaultState, InvalidSimFaults> {
        // Everything is checked before anything changes.
        let frames = [
            (
                "command_frames",
                self.command_frames(),
                &body.command_frames,
            ),
            (
                "feedback_frames",
                self.feedback_frames(),
                &body.feedback_frames,
            ),
        ]
        .into_iter()
        .filter_map(|(field, faults, body)| {
            body.as_ref()
                .map(|body| check_frame_faults(field, faults, body))
        })
        .collect::<Result<Vec<_>, _>>()?;
        for update in &frames {
            update.apply();
        }
        match body.radio_estop {
            Some(true) => self.press_radio_estop(),
            Some(false) => self.release_radio_estop(),
            None => {}
        }
        if let Some(v) = body.plc_silent {
            self.set_silent(v);
        }
        if let Some(v) = body.encoders_muted {
            self.set_encoders_muted(v);
        }
        if let Some(v) = body.status_muted {
            self.set_status_muted(v);
        }
        Ok(fault_state(self))
    }
}

fn frame_faults_view(f: &FrameFaults) -> FrameFaultsView {
    let s = f.settings();
    let i = f.injected();
    FrameFaultsView {
        corrupt_every: s.corrupt_every,
        corrupt_burst: s.corrupt_burst,
        replay_every: s.replay_every,
        replay_age: s.replay_age,
        reorder_every: s.reorder_every,
        message: s.message.map_or("all", |k| k.label()).to_owned(),
        injected: InjectedView {
            corrupted: i.corrupted,
            replayed: i.replayed,
            reordered: i.reordered,
        },
    }
}

fn rx_view(s: RxStats) -> RxView {
    RxView {
        accepted: s.accepted,
        corrupt: s.corrupt,
        repeated: s.repeated,
        lost: s.lost,
    }
}

fn fault_state(plc: &PlcControl) -> SimFaultState {
    let r = plc.readout();
    let a = r.applied;
    let [heartbeat, arm, drive] = r.received;
    SimFaultState {
        radio_estop: plc.is_radio_estop_pressed(),
        plc_silent: plc.is_silent(),
        encoders_muted: plc.encoders_muted(),
        status_muted: plc.status_muted(),
        command_frames: frame_faults_view(plc.command_frames()),
        feedback_frames: frame_faults_view(plc.feedback_frames()),
        plc: PlcView {
            cycles: r.cycles,
            valves_enabled: r.valves_enabled,
            applied: ValvesView {
                boom_ma: a.boom_ma,
                stick_ma: a.stick_ma,
                bucket_ma: a.bucket_ma,
                swing_ma: a.swing_ma,
                track_left_ma: a.track_left_ma,
                track_right_ma: a.track_right_ma,
            },
            command_timeout: r.command_timeout,
            timeout_cycles: r.timeout_cycles,
            received: PlcReceivedView {
                controller_heartbeat: rx_view(heartbeat),
                valve_command_arm: rx_view(arm),
                valve_command_drive: rx_view(drive),
            },
        },
    }
}

/// A checked [`FrameFaultsBody`] for the direction of `faults`.
#[derive(Debug)]
struct FrameFaultsUpdate<'a> {
    faults: &'a FrameFaults,
    body: &'a FrameFaultsBody,
    message: Option<Option<MessageKind>>,
}

fn check_frame_faults<'a>(
    field: &str,
    faults: &'a FrameFaults,
    body: &'a FrameFaultsBody,
) -> Result<FrameFaultsUpdate<'a>, InvalidSimFaults> {
    if let Some(age) = body.replay_age
        && age > MAX_REPLAY_AGE
    {
        return Err(InvalidSimFaults(format!(
            "{field}.replay_age must be at most {MAX_REPLAY_AGE} frames, got {age}"
        )));
    }
    for (name, n) in [
        ("corrupt_every", body.corrupt_every),
        ("corrupt_burst", body.corrupt_burst),
        ("replay_every", body.replay_every),
        ("reorder_every", body.reorder_every),
    ] {
        if let Some(n) = n
            && n > MAX_FRAME_COUNT
        {
            return Err(InvalidSimFaults(format!(
                "{field}.{name} must be at most {MAX_FRAME_COUNT} frames, got {n}"
            )));
        }
    }
    let names = || {
        MessageKind::ALL
            .into_iter()
            .filter(|k| k.direction() == faults.direction())
            .map(MessageKind::label)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let message = match body.message.as_deref() {
        None => None,
        Some("all") => Some(None),
        Some(name) => match MessageKind::from_label(name) {
            Some(k) if k.direction() == faults.direction() => Some(Some(k)),
            _ => {
                return Err(InvalidSimFaults(format!(
                    "{field}.message must be all or one of {}, got {name:?}",
                    names()
                )));
            }
        },
    };
    Ok(FrameFaultsUpdate {
        faults,
        body,
        message,
    })
}

impl FrameFaultsUpdate<'_> {
    fn apply(&self) {
        let (f, b) = (self.faults, self.body);
        // The filter first, so that the new faults never touch another message.
        if let Some(message) = self.message {
            f.set_message(message);
        }
        if let Some(age) = b.replay_age {
            f.set_replay_age(age);
        }
        if let Some(n) = b.corrupt_every {
            f.set_corrupt_every(n);
        }
        if let Some(n) = b.corrupt_burst {
            f.set_corrupt_burst(n);
        }
        if let Some(n) = b.replay_every {
            f.set_replay_every(n);
        }
        if let Some(n) = b.reorder_every {
            f.set_reorder_every(n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_invalid_injection_names_its_field_and_changes_nothing() {
        let plc = PlcControl::default();
        let body = SimFaults {
            radio_estop: Some(true),
            command_frames: Some(FrameFaultsBody {
                corrupt_every: Some(2),
                ..FrameFaultsBody::default()
            }),
            feedback_frames: Some(FrameFaultsBody {
                replay_age: Some(MAX_REPLAY_AGE + 1),
                ..FrameFaultsBody::default()
            }),
            ..SimFaults::default()
        };
        let err = plc.inject(&body).err();
        assert_eq!(
            err.map(|e| e.to_string()).as_deref(),
            Some("feedback_frames.replay_age must be at most 8 frames, got 9")
        );
        let state = plc.state();
        assert!(!state.radio_estop);
        assert_eq!(state.command_frames.corrupt_every, 0);
        let wrong_way = SimFaults {
            command_frames: Some(FrameFaultsBody {
                message: Some("encoder_feedback".into()),
                ..FrameFaultsBody::default()
            }),
            ..SimFaults::default()
        };
        let err = plc.inject(&wrong_way).err().map(|e| e.to_string());
        assert!(
            err.as_deref().is_some_and(|e| e
                .starts_with("command_frames.message must be all or one of controller_heartbeat")),
            "{err:?}"
        );
    }

    #[test]
    fn an_injection_reads_back_as_set() {
        let plc = PlcControl::default();
        let state = plc
            .inject(&SimFaults {
                radio_estop: Some(true),
                encoders_muted: Some(true),
                feedback_frames: Some(FrameFaultsBody {
                    message: Some("encoder_feedback".into()),
                    reorder_every: Some(4),
                    ..FrameFaultsBody::default()
                }),
                ..SimFaults::default()
            })
            .ok();
        let state = state.as_ref();
        assert_eq!(state.map(|s| s.radio_estop), Some(true));
        assert_eq!(state.map(|s| s.encoders_muted), Some(true));
        assert_eq!(state.map(|s| s.plc_silent), Some(false));
        assert_eq!(
            state.map(|s| (
                s.feedback_frames.message.as_str(),
                s.feedback_frames.reorder_every
            )),
            Some(("encoder_feedback", 4))
        );
        assert!(plc.is_radio_estop_pressed() && plc.encoders_muted());
    }
}
