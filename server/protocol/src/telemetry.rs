//! The service's Prometheus metrics (`GET /metrics`, text format), recorded with the
//! `metrics` facade: one place that names and describes every series. Nothing here is
//! called from the control tick; the machine thread records the loop's figures from its
//! telemetry, the actor the passes and e-stops, the API its requests.

use metrics::{
    Unit, counter, describe_counter, describe_gauge, describe_histogram, gauge, histogram,
};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

use excavator_rt::TickTelemetry;

pub const LOOP_LATENESS: &str = "excavator_loop_lateness_seconds";
pub const LOOP_PERIOD: &str = "excavator_loop_period_seconds";
pub const LOOP_MISSED: &str = "excavator_loop_missed_deadlines_total";
pub const CAN_FRAMES: &str = "excavator_can_frames_total";
pub const CAN_BUS_LOAD: &str = "excavator_can_bus_load_ratio";
pub const PASSES: &str = "excavator_passes_total";
pub const TRENCHES: &str = "excavator_trenches_total";
pub const ESTOPS: &str = "excavator_estops_total";
pub const ESTOP_LATENCY: &str = "excavator_estop_latency_seconds";
pub const ESTOP_LATENCY_TICKS: &str = "excavator_estop_latency_ticks";
pub const LAST_PASS_DXY: &str = "excavator_last_pass_dxy_rms_meters";
pub const HTTP_REQUESTS: &str = "excavator_http_requests_total";
pub const HTTP_LATENCY: &str = "excavator_http_request_duration_seconds";
pub const HTTP_IN_FLIGHT: &str = "excavator_http_requests_in_flight";
pub const WS_CLIENTS: &str = "excavator_ws_clients";
pub const WS_DROPPED: &str = "excavator_ws_dropped_clients_total";
pub const WS_REFUSED: &str = "excavator_ws_refused_clients_total";
pub const DB_QUEUE_DEPTH: &str = "excavator_db_write_queue_depth";
pub const DB_WRITE_ERRORS: &str = "excavator_db_write_errors_total";
pub const DB_WRITES_REFUSED: &str = "excavator_db_writes_refused_total";
pub const DB_WRITES_LOST: &str = "excavator_db_writes_lost_total";
pub const AUDIT_DROPPED: &str = "excavator_audit_records_dropped_total";
pub const ALARM_ACTIVE: &str = "excavator_alarm_active";
pub const DB_WRITE_LONGEST: &str = "excavator_db_write_longest_seconds";
pub const DISK_FREE_BYTES: &str = "excavator_disk_free_bytes";
pub const DISK_FREE_RATIO: &str = "excavator_disk_free_ratio";
pub const DB_BYTES: &str = "excavator_db_bytes";
pub const RECORDINGS_BYTES: &str = "excavator_recordings_bytes";
pub const SAMPLES_PRUNED: &str = "excavator_samples_pruned_total";
pub const RECORDINGS_PRUNED: &str = "excavator_recordings_pruned_total";

/// The upper bounds of the loop-lateness histogram, s: fine below the deadline slack
/// (2.5 ms), 1 ms apart up to 10 ms, so that a p99 read from the buckets is within a
/// millisecond where a machine's lateness lives (the load test compares p99s 1 ms
/// apart), then 2.5 ms apart up to two periods and coarse to five.
pub const LOOP_LATENESS_BUCKETS_S: [f64; 23] = [
    25e-6, 50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 1.5e-3, 2e-3, 2.5e-3, 3e-3, 4e-3, 5e-3, 6e-3, 7e-3,
    8e-3, 9e-3, 10e-3, 12.5e-3, 15e-3, 17.5e-3, 20e-3, 30e-3, 50e-3,
];

/// The upper bounds of the e-stop latency histogram in ticks: the promise is neutral
/// within two ticks of the request.
pub const ESTOP_LATENCY_TICKS_BUCKETS: [f64; 7] = [0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 25.0];

/// The outcomes a pass is counted by (`excavator_passes_total{outcome}`).
pub const PASS_OUTCOMES: [&str; 2] = ["completed", "aborted"];
/// The outcomes a trench is counted by (`excavator_trenches_total{outcome}`).
pub const TRENCH_OUTCOMES: [&str; 3] = ["completed", "stopped", "aborted"];
/// Where an e-stop came from (`excavator_estops_total{source}`).
pub const ESTOP_SOURCES: [&str; 2] = ["api", "radio"];

/// Registers every counter and histogram whose labels are known in advance, so that
/// `/metrics` shows them at 0 from start-up (a series that appears only at its first
/// increment breaks `rate()` and `absent()` alerts). Series labelled by what happens
/// (an HTTP route, a CAN message kind) appear with their first sample.
fn export_at_zero() {
    for name in [
        LOOP_MISSED,
        WS_DROPPED,
        WS_REFUSED,
        DB_WRITE_ERRORS,
        DB_WRITES_REFUSED,
        DB_WRITES_LOST,
        AUDIT_DROPPED,
        SAMPLES_PRUNED,
        RECORDINGS_PRUNED,
    ] {
        counter!(name).absolute(0);
    }
    for source in ESTOP_SOURCES {
        counter!(ESTOPS, "source" => source).absolute(0);
    }
    for outcome in TRENCH_OUTCOMES {
        counter!(TRENCHES, "outcome" => outcome).absolute(0);
    }
    for outcome in PASS_OUTCOMES {
        for controller in control_core::controller::ControllerKind::ALL {
            counter!(PASSES, "outcome" => outcome, "controller" => controller.as_str()).absolute(0);
        }
    }
    for name in [
        LOOP_LATENESS,
        LOOP_PERIOD,
        ESTOP_LATENCY,
        ESTOP_LATENCY_TICKS,
    ] {
        // Registering the histogram exports it with no samples (count 0).
        let _ = histogram!(name);
    }
}

/// Installs the Prometheus recorder (once per process) and describes every series.
pub fn install() -> Result<PrometheusHandle, metrics_exporter_prometheus::BuildError> {
    let handle = PrometheusBuilder::new()
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Full(LOOP_LATENESS.into()),
            &LOOP_LATENESS_BUCKETS_S,
        )?
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Full(LOOP_PERIOD.into()),
            &[
                0.009, 0.0095, 0.0099, 0.01, 0.0101, 0.0105, 0.011, 0.015, 0.02,
            ],
        )?
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Full(ESTOP_LATENCY.into()),
            &[0.001, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1],
        )?
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Full(ESTOP_LATENCY_TICKS.into()),
            &ESTOP_LATENCY_TICKS_BUCKETS,
        )?
        .set_buckets(&[
            0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0,
        ])?
        .install_recorder()?;
    describe_histogram!(
        LOOP_LATENESS,
        Unit::Seconds,
        "How late each control tick woke after its absolute deadline."
    );
    describe_histogram!(
        LOOP_PERIOD,
        Unit::Seconds,
        "The measured period handed to the controller."
    );
    describe_counter!(LOOP_MISSED, "Control ticks that missed their deadline.");
    describe_counter!(
        CAN_FRAMES,
        "CAN frames by direction, kind and result (received: accepted, corrupt, repeated, lost per message; rejected in all)."
    );
    describe_gauge!(
        CAN_BUS_LOAD,
        "Bus load of our frames at 100 Hz (worst-case bit stuffing, from the DBC)."
    );
    describe_counter!(PASSES, "Passes by outcome and controller.");
    describe_counter!(TRENCHES, "Trenches by outcome.");
    describe_counter!(ESTOPS, "E-stops by source (api, radio).");
    describe_histogram!(
        ESTOP_LATENCY,
        Unit::Seconds,
        "API e-stop request to the tick that commanded neutral."
    );
    describe_histogram!(
        ESTOP_LATENCY_TICKS,
        Unit::Count,
        "API e-stop request to the tick that commanded neutral, in control ticks (10 ms)."
    );
    describe_gauge!(
        LAST_PASS_DXY,
        "The last completed pass's bucket-tip RMS error d_xy (eq 3.3)."
    );
    describe_counter!(HTTP_REQUESTS, "HTTP requests by route, method and status.");
    describe_histogram!(
        HTTP_LATENCY,
        Unit::Seconds,
        "HTTP request latency by route."
    );
    describe_gauge!(
        HTTP_IN_FLIGHT,
        "HTTP requests being handled now, by route and method (one waiting for the database counts)."
    );
    describe_gauge!(WS_CLIENTS, "Clients of the WebSocket stream.");
    describe_counter!(WS_DROPPED, "Stream clients dropped for being slow.");
    describe_counter!(
        WS_REFUSED,
        "Stream clients refused because the stream had its maximum of clients."
    );
    describe_gauge!(
        DB_QUEUE_DEPTH,
        "Writes waiting in the database writer's queue."
    );
    describe_counter!(
        DB_WRITE_ERRORS,
        "Failed database write attempts (retried, unless the database refused the row outright)."
    );
    describe_counter!(
        DB_WRITES_REFUSED,
        "Writes refused because the queue was full."
    );
    describe_counter!(
        DB_WRITES_LOST,
        "Writes given up after their last retry, or at once when the database refused them (never stored)."
    );
    describe_counter!(
        AUDIT_DROPPED,
        "Audit records dropped to keep the write queue's reserve for the machine's records."
    );
    describe_gauge!(
        DB_WRITE_LONGEST,
        "The longest single database write since start-up (a pass's row and samples, an event), s: what a prune or a slow disk costs the writer."
    );
    describe_gauge!(
        DISK_FREE_BYTES,
        "Free bytes on the file system of the database or of the recordings (label what)."
    );
    describe_gauge!(
        DISK_FREE_RATIO,
        "Free share (0-1) of the file system of the database or of the recordings (label what)."
    );
    describe_gauge!(DB_BYTES, "The database's files (main and WAL), bytes.");
    describe_gauge!(RECORDINGS_BYTES, "The finished Rerun recordings, bytes.");
    describe_counter!(
        SAMPLES_PRUNED,
        "Passes whose 100 Hz samples the retention deleted (their metrics are kept)."
    );
    describe_counter!(
        RECORDINGS_PRUNED,
        "Rerun recordings the retention deleted, oldest first."
    );
    describe_gauge!(
        ALARM_ACTIVE,
        "1 while the alarm of this code is raised (as in /api/v1/status), 0 once it cleared."
    );
    gauge!(CAN_BUS_LOAD).set(excavator_rt::can::codec::bus_load(
        excavator_rt::can::codec::BITRATE_BPS,
    ));
    export_at_zero();
    Ok(handle)
}

/// The loop's figures from telemetry samples (machine thread, 100 Hz), with every
/// series' handle looked up once. `counter!`/`histogram!` find a series by hashing its
/// name and labels in the recorder's registry on every call; the ~30 series of a tick
/// looked up that way each sample were the machine thread's largest cost at
/// `--sim-speed 0` (a trench digs ≈ 45,000 ticks in seconds). Make it after the
/// recorder is installed ([`install`]): handles made before bind to no recorder.
#[derive(Debug)]
pub struct TickMetrics {
    lateness: metrics::Histogram,
    period: metrics::Histogram,
    missed: metrics::Counter,
    /// Received accepted, received rejected, sent failed.
    frames: [metrics::Counter; 3],
    /// By [`excavator_rt::control_loop::RX_KINDS`]: accepted, corrupt, repeated, lost.
    rx_by_kind: [[metrics::Counter; 4]; excavator_rt::control_loop::RX_KINDS.len()],
    /// Every tick sends the controller heartbeat and the arm and drive commands.
    sent_each_tick: [metrics::Counter; 3],
}

impl TickMetrics {
    /// Looks up (registers) every series a tick records.
    pub fn new() -> Self {
        let rx = |kind: &'static str, result: &'static str| counter!(CAN_FRAMES, "direction" => "received", "kind" => kind, "result" => result);
        Self {
            lateness: histogram!(LOOP_LATENESS),
            period: histogram!(LOOP_PERIOD),
            missed: counter!(LOOP_MISSED),
            frames: [
                counter!(CAN_FRAMES, "direction" => "received", "result" => "accepted"),
                counter!(CAN_FRAMES, "direction" => "received", "result" => "rejected"),
                counter!(CAN_FRAMES, "direction" => "sent", "result" => "failed"),
            ],
            // The same by message: accepted, and rejected as corrupt (checksum, DLC,
            // range) or repeated (a repeated or out-of-sequence counter: replayed,
            // stale or reordered), and inferred lost from counter jumps.
            rx_by_kind: excavator_rt::control_loop::RX_KINDS.map(|kind| {
                let kind = kind.label();
                ["accepted", "corrupt", "repeated", "lost"].map(|result| rx(kind, result))
            }),
            sent_each_tick: [
                "controller_heartbeat",
                "valve_command_arm",
                "valve_command_drive",
            ]
            .map(|kind| counter!(CAN_FRAMES, "direction" => "sent", "kind" => kind)),
        }
    }

    /// Records one telemetry sample.
    pub fn record(&self, t: &TickTelemetry) {
        self.lateness.record(t.lateness_ns as f64 * 1e-9);
        self.period.record(t.period_s);
        if t.missed_deadlines > 0 {
            self.missed.increment(u64::from(t.missed_deadlines));
        }
        let [accepted, rejected, failed] = &self.frames;
        accepted.absolute(t.rx_accepted);
        rejected.absolute(t.rx_rejected);
        failed.absolute(t.tx_failed);
        for (counters, rx) in self.rx_by_kind.iter().zip(&t.rx_by_kind) {
            for (counter, n) in counters
                .iter()
                .zip([rx.accepted, rx.corrupt, rx.repeated, rx.lost])
            {
                counter.absolute(n);
            }
        }
        for counter in &self.sent_each_tick {
            counter.increment(1);
        }
    }
}

impl Default for TickMetrics {
    fn default() -> Self {
        Self::new()
    }
}
