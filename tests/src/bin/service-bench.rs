//! `cargo run --release -p excavator-e2e --bin service-bench [-- --trials N]`: the
//! service's figures, measured on the release binary:
//! - e-stop: API request → the tick that commands neutral, over N trials, in ticks and
//!   ms (real clock; the service measures each one and stores it with the event);
//! - `GET /api/v1/status` latency with 20 clients polling while an auto cut runs;
//! - a whole 3.6 m auto trench at `--sim-speed 0`, in seconds;
//! - the server's resident memory after each of 10 trenches;
//! - with `--load [SECONDS]` only: the service under load (`excavator_e2e::load`, 50
//!   WebSocket clients and 20 REST requests/s for 60 s while an auto trench runs, then
//!   200 e-stops with the load still on);
//! - with `--trench` only: the trenches at `--sim-speed 0` and the memory;
//! - `--bin PATH` measures that binary (a debug build, or another commit's) instead of
//!   building and measuring the release one;
//! - with `--fanout [SECONDS]` only: WebSocket fan-out (`excavator_e2e::fanout`), 1, 10,
//!   50, 100 and 200 stream clients for SECONDS (10) each while an auto trench runs:
//!   messages per client and in all per second, telemetry delivery delay p50/p99/max.
//!
//! Prints a JSON report on stdout, a summary on stderr.

use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use excavator_e2e::load::{cpu_s, percentile, rss_kib};
use excavator_e2e::{Server, scratch};
use serde_json::{Value, json};

fn summary(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    json!({
        "n": v.len(),
        "p50": percentile(&v, 50.0),
        "p99": percentile(&v, 99.0),
        "max": v.last().copied().unwrap_or(f64::NAN),
    })
}

async fn estop_trials(bin: &std::path::Path, trials: usize) -> anyhow::Result<Value> {
    let dir = scratch("bench-estop");
    let server = Server::start_binary(bin, &dir.join("b.db"), &["--sim-speed", "real"]).await?;
    let token = server.operator().to_owned();
    for k in 0..trials {
        // A reset is refused until the loop has latched for the last e-stop.
        let mut attempts = 0;
        loop {
            let (code, body) = server.post(&token, "/api/v1/estop/reset", None).await;
            match code {
                200 => break,
                409 if attempts < 100 => {
                    attempts += 1;
                    // Retry interval of a bounded retry (the reset is refused until
                    // the latch is reported).
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
                _ => bail!("reset {k}: {code} {body}"),
            }
        }
        // Let the reset settle into an idle tick or two, as an operator would.
        server.ticks_past(Duration::from_secs(5), 2).await;
        let (code, body) = server
            .post(&token, "/api/v1/estop", Some(json!({"reason": "bench"})))
            .await;
        if code != 200 {
            bail!("estop {k}: {code} {body}");
        }
        // The loop confirms within a tick or two; wait for it before the next reset.
        server
            .wait_for(Duration::from_secs(5), "latched", |s| {
                s["state"] == "estopped" && s["reset_pending"] == false
            })
            .await;
    }
    // Every e-stop's event stored before they are read.
    server.writes_drained(Duration::from_secs(10)).await;
    let mut ticks = Vec::new();
    let mut ms = Vec::new();
    let mut before: Option<i64> = None;
    loop {
        let path = match before {
            Some(b) => format!("/api/v1/events?kind=estop&limit=500&before={b}"),
            None => "/api/v1/events?kind=estop&limit=500".to_owned(),
        };
        let (_, events) = server.get(&token, &path).await;
        let events = events.as_array().context("events")?.clone();
        if events.is_empty() {
            break;
        }
        for e in &events {
            if e["source"] == "api" {
                ticks.push(e["latency_ticks"].as_f64().unwrap_or(f64::NAN));
                ms.push(e["latency_ms"].as_f64().unwrap_or(f64::NAN));
            }
        }
        before = events.last().and_then(|e| e["id"].as_i64());
    }
    Ok(
        json!({"trials": trials, "recorded": ticks.len(), "ticks": summary(ticks), "ms": summary(ms)}),
    )
}

async fn status_under_load(bin: &std::path::Path) -> anyhow::Result<Value> {
    let dir = scratch("bench-status");
    let server = Server::start_binary(bin, &dir.join("b.db"), &["--sim-speed", "real"]).await?;
    server.reset().await;
    let token = server.operator().to_owned();
    let (code, body) = server
        .post(
            &token,
            "/api/v1/commands/auto-cut",
            Some(json!({"max_passes": 3})),
        )
        .await;
    if code != 202 {
        bail!("auto-cut: {code} {body}");
    }
    let url = format!("{}/api/v1/status", server.base);
    let stop = Instant::now() + Duration::from_secs(15);
    let mut tasks = Vec::new();
    for _ in 0..20 {
        let (http, url, token) = (server.http.clone(), url.clone(), token.clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            while Instant::now() < stop {
                let t = Instant::now();
                let ok = http
                    .get(&url)
                    .bearer_auth(&token)
                    .send()
                    .await
                    .is_ok_and(|r| r.status().is_success());
                if ok {
                    lat.push(t.elapsed().as_secs_f64() * 1000.0);
                }
            }
            lat
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await?);
    }
    let n = all.len();
    Ok(
        json!({"clients": 20, "seconds": 15, "requests": n, "requests_per_s": n as f64 / 15.0, "latency_ms": summary(all)}),
    )
}

async fn trenches(bin: &std::path::Path) -> anyhow::Result<Value> {
    let dir = scratch("bench-trench");
    let server = Server::start_binary(bin, &dir.join("b.db"), &["--sim-speed", "0"]).await?;
    server.reset().await;
    let token = server.operator().to_owned();
    let pid = server.pid().context("pid")?;
    let rss_start = rss_kib(pid);
    let mut seconds = Vec::new();
    let mut cpu = Vec::new();
    let mut rss = Vec::new();
    let mut passes = Vec::new();
    for k in 0..10 {
        let t = Instant::now();
        let cpu_before = cpu_s(pid);
        let (code, body) = server
            .post(
                &token,
                "/api/v1/commands/auto-trench",
                Some(json!({"controller": "p-dob-ilc", "length_m": 3.6})),
            )
            .await;
        if code != 202 {
            bail!("trench {k}: {code} {body}");
        }
        let id = body["trench_id"].as_i64().context("trench id")?;
        server.wait_idle(Duration::from_secs(600)).await;
        seconds.push(t.elapsed().as_secs_f64());
        cpu.push(cpu_s(pid).zip(cpu_before).map_or(f64::NAN, |(a, b)| a - b));
        rss.push(rss_kib(pid).unwrap_or(0));
        // The history follows the live state once the writer has committed.
        let tr = server.trench_ended(Duration::from_secs(5), id).await;
        passes.push(tr["cuts"].as_array().map_or(0, |c| {
            c.iter()
                .map(|c| c["passes"].as_array().map_or(0, Vec::len))
                .sum::<usize>()
        }));
        // Back to the start for the next one (it redigs the same ground).
        let back = -server.status().await["position_m"].as_f64().unwrap_or(0.0);
        if back > 0.0 {
            let (code, body) = server
                .post(&token, "/api/v1/commands/tram", Some(json!({"dx_m": back})))
                .await;
            if code != 202 {
                bail!("tram back: {code} {body}");
            }
            server.wait_idle(Duration::from_secs(600)).await;
        }
    }
    Ok(json!({
        "first_trench_s": seconds[0],
        "trench_s": summary(seconds.clone()),
        // The server's CPU time (every thread) during each trench, s: unlike the wall
        // time, not inflated by whatever else runs on the machine.
        "first_trench_cpu_s": cpu[0],
        "trench_cpu_s": summary(cpu),
        "passes": passes,
        "rss_kib_start": rss_start,
        "rss_kib_after_each": rss,
    }))
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let trials = std::env::args()
        .skip_while(|a| a != "--trials")
        .nth(1)
        .map(|n| n.parse())
        .transpose()
        .context("--trials N")?
        .unwrap_or(1000usize);
    let given_bin = std::env::args()
        .skip_while(|a| a != "--bin")
        .nth(1)
        .map(std::path::PathBuf::from);
    if given_bin.is_none() {
        let status = std::process::Command::new(env!("CARGO"))
            .args([
                "build",
                "--release",
                "-p",
                "excavator",
                "--bin",
                "excavator",
            ])
            .status()?;
        if !status.success() {
            bail!("building the release binary failed");
        }
    }
    let load_seconds = std::env::args()
        .skip_while(|a| a != "--load")
        .nth(1)
        .map(|n| n.parse())
        .transpose()
        .context("--load SECONDS")?
        .or_else(|| std::env::args().any(|a| a == "--load").then_some(60.0));
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let target =
        std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root.join("target"), Into::into);
    let bin = given_bin.unwrap_or_else(|| target.join("release").join("excavator"));
    if !bin.is_file() {
        bail!("no excavator binary at {}", bin.display());
    }
    let fanout_seconds = std::env::args()
        .skip_while(|a| a != "--fanout")
        .nth(1)
        .map(|n| n.parse())
        .transpose()
        .context("--fanout SECONDS")?
        .or_else(|| std::env::args().any(|a| a == "--fanout").then_some(10.0));
    if let Some(seconds) = fanout_seconds {
        let dir = scratch("bench-fanout");
        let server =
            Server::start_binary(&bin, &dir.join("b.db"), &["--sim-speed", "real"]).await?;
        let report = excavator_e2e::fanout::run(
            &server,
            &excavator_e2e::fanout::FanoutOptions {
                clients: vec![1, 10, 50, 100, 200],
                seconds,
            },
        )
        .await?;
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"fanout": report}))?
        );
        return Ok(());
    }
    if let Some(seconds) = load_seconds {
        let dir = scratch("bench-load");
        let server =
            Server::start_binary(&bin, &dir.join("b.db"), &["--sim-speed", "real"]).await?;
        let report = excavator_e2e::load::run(
            &server,
            excavator_e2e::load::LoadOptions {
                seconds,
                ws_clients: 50,
                rest_per_s: 20.0,
                estop_trials: 200,
            },
        )
        .await?;
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"load": report}))?
        );
        return Ok(());
    }
    if std::env::args().any(|a| a == "--trench") {
        let trench = trenches(&bin).await?;
        eprintln!("trenches at --sim-speed 0: {trench}");
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"trench": trench}))?
        );
        return Ok(());
    }
    let estop = estop_trials(&bin, trials).await?;
    eprintln!("e-stop over {trials} trials: {estop}");
    let status = status_under_load(&bin).await?;
    eprintln!("GET /status with 20 clients: {status}");
    let trench = trenches(&bin).await?;
    eprintln!("trenches at --sim-speed 0: {trench}");
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({"estop": estop, "status": status, "trench": trench}))?
    );
    Ok(())
}
