//! What the people running the site watch: `GET /metrics` in the Prometheus
//! text format, read with a parser; and the structured logs (`--log-format json`).

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use excavator_e2e::{Server, exclusive, scratch};
use prometheus_parse::{Scrape, Value};
use serde_json::json;

fn scrape(text: &str) -> Scrape {
    Scrape::parse(text.lines().map(|l| Ok(l.to_owned()))).unwrap()
}

fn value(s: &Scrape, metric: &str, labels: &[(&str, &str)]) -> Option<f64> {
    s.samples
        .iter()
        .filter(|x| x.metric == metric)
        .find(|x| labels.iter().all(|(k, v)| x.labels.get(k) == Some(*v)))
        .map(|x| match &x.value {
            Value::Counter(v) | Value::Gauge(v) | Value::Untyped(v) => *v,
            Value::Histogram(buckets) => buckets.last().map_or(0.0, |b| b.count),
            Value::Summary(_) => f64::NAN,
        })
}

async fn metrics_text(server: &Server) -> String {
    let r = server
        .http
        .get(format!("{}/metrics", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    r.text().await.unwrap()
}

/// Every counter and histogram whose labels are known is in `/metrics` from start-up,
/// at 0, before anything happened (`rate()` and `absent()` alerts need the series).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_counter_and_histogram_is_exported_at_zero_from_start_up() {
    let _turn = exclusive().await;
    let dir = scratch("metrics-zero");
    let server = Server::start(&dir.join("m.db"), &["--sim-speed", "0"])
        .await
        .unwrap();
    let text = metrics_text(&server).await;
    let s = scrape(&text);
    for counter in [
        "excavator_loop_missed_deadlines_total",
        "excavator_ws_dropped_clients_total",
        "excavator_ws_refused_clients_total",
        "excavator_db_write_errors_total",
        "excavator_db_writes_refused_total",
        "excavator_db_writes_lost_total",
        "excavator_audit_records_dropped_total",
    ] {
        assert_eq!(value(&s, counter, &[]), Some(0.0), "{counter}:\n{text}");
    }
    for source in ["api", "radio"] {
        assert_eq!(
            value(&s, "excavator_estops_total", &[("source", source)]),
            Some(0.0),
            "{source}:\n{text}"
        );
    }
    for outcome in ["completed", "stopped", "aborted"] {
        assert_eq!(
            value(&s, "excavator_trenches_total", &[("outcome", outcome)]),
            Some(0.0),
            "{outcome}:\n{text}"
        );
    }
    for controller in ["p", "pi", "p-dob", "p-ilc", "p-dob-ilc"] {
        for outcome in ["completed", "aborted"] {
            assert_eq!(
                value(
                    &s,
                    "excavator_passes_total",
                    &[("outcome", outcome), ("controller", controller)]
                ),
                Some(0.0),
                "{controller} {outcome}:\n{text}"
            );
        }
    }
    // The e-stop latency, in seconds and in ticks: exported with no sample yet.
    for histogram in [
        "excavator_estop_latency_seconds",
        "excavator_estop_latency_ticks",
    ] {
        assert_eq!(value(&s, histogram, &[]), Some(0.0), "{histogram}:\n{text}");
    }
    drop(server);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_scrape_cleanly_and_count_what_happened() {
    let _turn = exclusive().await;
    let dir = scratch("metrics");
    let server = Server::start(
        &dir.join("m.db"),
        &["--sim-speed", "0", "--log-format", "json"],
    )
    .await
    .unwrap();
    server.reset().await;
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/commands/dig-pass",
            Some(json!({"controller": "p-dob-ilc"})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    server.wait_idle(Duration::from_secs(120)).await;
    let (code, _) = server.post(server.operator(), "/api/v1/estop", None).await;
    assert_eq!(code, 200);
    server
        .wait_for(Duration::from_secs(10), "estopped", |s| {
            s["state"] == "estopped"
        })
        .await;
    // The actor counts the e-stop when the loop reports its latch, after the state
    // changed: wait for the count, not for a time.
    let what = "the e-stop counted in /metrics";
    test_support::wait::until(Duration::from_secs(10), what, || async {
        let text = metrics_text(&server).await;
        match value(
            &scrape(&text),
            "excavator_estops_total",
            &[("source", "api")],
        ) {
            Some(1.0) => Ok(()),
            other => Err(format!("{other:?}")),
        }
    })
    .await;

    let r = server
        .http
        .get(format!("{}/metrics", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain")
    );
    let text = r.text().await.unwrap();
    let s = scrape(&text);
    // The loop's period and lateness histograms, fed every tick.
    assert!(
        value(&s, "excavator_loop_lateness_seconds", &[]).unwrap() > 1000.0,
        "{text}"
    );
    assert!(value(&s, "excavator_loop_period_seconds", &[]).unwrap() > 1000.0);
    // CAN frames by direction and result; the DBC's bus load.
    assert!(
        value(
            &s,
            "excavator_can_frames_total",
            &[("direction", "received"), ("result", "accepted")]
        )
        .unwrap()
            > 1000.0
    );
    assert!(
        value(
            &s,
            "excavator_can_frames_total",
            &[("direction", "sent"), ("kind", "valve_command_arm")]
        )
        .unwrap()
            > 1000.0
    );
    let load = value(&s, "excavator_can_bus_load_ratio", &[]).unwrap();
    assert!((0.2..0.5).contains(&load), "{load}");
    // The pass, its RMS, the e-stop and its latency.
    assert_eq!(
        value(
            &s,
            "excavator_passes_total",
            &[("outcome", "completed"), ("controller", "p-dob-ilc")]
        ),
        Some(1.0)
    );
    let dxy = value(&s, "excavator_last_pass_dxy_rms_meters", &[]).unwrap();
    assert!(dxy > 0.0 && dxy < 1.0, "{dxy}");
    assert_eq!(
        value(&s, "excavator_estops_total", &[("source", "api")]),
        Some(1.0)
    );
    assert_eq!(value(&s, "excavator_estop_latency_seconds", &[]), Some(1.0));
    // The same latency in control ticks: neutral within two ticks of the request.
    assert_eq!(value(&s, "excavator_estop_latency_ticks", &[]), Some(1.0));
    let within_two = s
        .samples
        .iter()
        .find(|x| x.metric == "excavator_estop_latency_ticks")
        .and_then(|x| match &x.value {
            Value::Histogram(buckets) => {
                buckets.iter().find(|b| b.less_than == 2.0).map(|b| b.count)
            }
            _ => None,
        });
    assert_eq!(within_two, Some(1.0), "{text}");
    // The API by route (the pattern, not the raw path) and status.
    assert!(
        value(
            &s,
            "excavator_http_requests_total",
            &[("route", "/api/v1/status"), ("status", "200")]
        )
        .unwrap()
            >= 1.0
    );
    assert!(
        value(
            &s,
            "excavator_http_requests_total",
            &[("route", "/api/v1/commands/dig-pass"), ("status", "202")]
        )
        .is_some()
    );
    assert!(
        value(
            &s,
            "excavator_http_request_duration_seconds",
            &[("route", "/api/v1/estop")]
        )
        .is_some()
    );
    // Requests being handled: this scrape, and no status request any more.
    assert_eq!(
        value(
            &s,
            "excavator_http_requests_in_flight",
            &[("route", "/metrics"), ("method", "GET")]
        ),
        Some(1.0),
        "{text}"
    );
    assert_eq!(
        value(
            &s,
            "excavator_http_requests_in_flight",
            &[("route", "/api/v1/status"), ("method", "GET")]
        ),
        Some(0.0),
        "{text}"
    );
    // The stream's clients and the writer's queue.
    assert_eq!(value(&s, "excavator_ws_clients", &[]), Some(0.0));
    assert!(value(&s, "excavator_db_write_queue_depth", &[]).is_some());
    assert_eq!(value(&s, "excavator_db_write_errors_total", &[]), Some(0.0));

    // Logs: one JSON object a line; a line per command with its outcome; the pass's
    // lines carry its id.
    let log = server.log();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert!(lines.len() > 5, "{log}");
    let command = lines
        .iter()
        .find(|l| l["fields"]["command"] == "dig_pass")
        .unwrap_or_else(|| panic!("no command line in {log}"));
    assert_eq!(command["fields"]["outcome"], "accepted");
    assert_eq!(command["fields"]["by"], "first operator");
    let done = lines
        .iter()
        .find(|l| l["fields"]["message"] == "pass completed")
        .unwrap_or_else(|| panic!("no pass line in {log}"));
    assert_eq!(done["span"]["pass_id"], 1, "{done}");
}
