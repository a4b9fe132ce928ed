//! Benchmark of the CAN codec on one 100 Hz tick (deploy/excavator.dbc): encoding and
//! decoding the controller's three frames and the PLC's four, and the full receive
//! path through the validating `Receiver`. Target: well under 10 µs per tick. Run with
//! `cargo bench -p excavator --bench codec`.
#![allow(clippy::unwrap_used)]

use excavator::can;

use can::{
    BoomStickPressures, BucketSwingPressures, ControllerHeartbeat, ControllerState,
    EncoderFeedback, Message, PlcFeedback, PlcStatus, Receiver, TxCounters, ValveCommands,
};
use divan::{Bencher, black_box};

fn main() {
    divan::main();
}

fn commands() -> ValveCommands {
    ValveCommands {
        boom_ma: 3.25,
        stick_ma: -7.5,
        bucket_ma: 0.125,
        swing_ma: -0.5,
        track_left_ma: 0.0,
        track_right_ma: 0.0,
    }
}

fn heartbeat() -> ControllerHeartbeat {
    ControllerHeartbeat {
        valve_enable_request: true,
        estop_request: false,
        state: ControllerState::Running,
        counter: 0,
    }
}

fn feedback() -> PlcFeedback {
    PlcFeedback {
        status: PlcStatus {
            valves_enabled: true,
            supply_pressure_pa: 12.5e6,
            ..PlcStatus::default()
        },
        encoders: EncoderFeedback {
            boom_count: 1234,
            stick_count: 2000,
            bucket_count: 3000,
            counter: 0,
        },
        boom_stick: BoomStickPressures {
            boom_a_pa: 8.0e6,
            ..BoomStickPressures::default()
        },
        bucket_swing: BucketSwingPressures {
            swing_b_pa: 3.0e6,
            ..BucketSwingPressures::default()
        },
    }
}

/// Encode all 7 frames of a tick, then decode them all.
#[divan::bench]
fn encode_and_decode_one_tick(bencher: Bencher) {
    let mut tx = TxCounters::new();
    let (commands, heartbeat, feedback) = (commands(), heartbeat(), feedback());
    bencher.bench_local(|| {
        let out = tx.controller_frames(black_box(heartbeat), black_box(&commands));
        let back = tx.plc_frames(black_box(&feedback));
        let mut sum = 0u32;
        for frame in out.iter().chain(back.iter()) {
            let m = Message::decode(black_box(frame)).unwrap();
            sum += u32::from(m.counter());
        }
        sum
    });
}

/// Encode only (7 frames).
#[divan::bench]
fn encode_one_tick(bencher: Bencher) {
    let mut tx = TxCounters::new();
    let (commands, heartbeat, feedback) = (commands(), heartbeat(), feedback());
    bencher.bench_local(|| {
        (
            tx.controller_frames(black_box(heartbeat), black_box(&commands)),
            tx.plc_frames(black_box(&feedback)),
        )
    });
}

/// Decode only (7 frames).
#[divan::bench]
fn decode_one_tick(bencher: Bencher) {
    let mut tx = TxCounters::new();
    let mut frames = tx.controller_frames(heartbeat(), &commands()).to_vec();
    frames.extend(tx.plc_frames(&feedback()));
    bencher.bench_local(|| {
        for frame in &frames {
            black_box(Message::decode(black_box(frame)).unwrap());
        }
    });
}

/// The controller's and the PLC's receive path (decode + counter check) for a tick:
/// fresh counters each iteration, so nothing is rejected as repeated.
#[divan::bench]
fn receive_one_tick(bencher: Bencher) {
    let mut tx = TxCounters::new();
    let mut plc_rx = Receiver::for_plc();
    let mut controller_rx = Receiver::for_controller();
    let (commands, heartbeat, feedback) = (commands(), heartbeat(), feedback());
    let mut now_us = 0u64;
    bencher.bench_local(|| {
        now_us += 10_000;
        for frame in tx.controller_frames(heartbeat, &commands) {
            black_box(plc_rx.receive(&frame, now_us).unwrap());
        }
        for frame in tx.plc_frames(&feedback) {
            black_box(controller_rx.receive(&frame, now_us).unwrap());
        }
    });
}
