//! The service under load, shared by the test (a shortened run) and
//! `service-bench --load` (the full one): while an auto trench runs on the real clock,
//! `ws_clients` WebSocket clients (one of them never reads: a slow client) and
//! `rest_per_s` REST requests a second for `seconds`; then, load still on, e-stop
//! trials. Measured: the control loop's lateness (from `/metrics`) without and with the
//! load, the e-stop latency in ticks, what each client received, the REST answers and
//! latency, and the server's resident memory.
//!
//! Beside the loop, in each phase, a [`LatenessProbe`] wakes as the loop does and does
//! nothing else: what the platform itself gave a realtime thread in that phase. On a
//! virtual machine the hypervisor's stalls come and go from one minute to the next
//! (this VM's p99 has moved between 0.1 and 10 ms), and they are not the service's
//! load; the probe tells the two apart.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use futures_util::StreamExt;
use prometheus_parse::{Scrape, Value as Prom};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use excavator::clock::{Clock, RealClock, deadline_after_wake, next_deadline_after};
use excavator::rt::PERIOD_NS;
use excavator::rt::sched::{self, RtPolicy};
use excavator::rt::{LoopConfig, Wakeup};
use excavator::telemetry::LOOP_LATENESS_BUCKETS_S;

use crate::Server;

/// How hard and how long.
#[derive(Clone, Copy, Debug)]
pub struct LoadOptions {
    /// The unloaded baseline, then the loaded phase, s each.
    pub seconds: f64,
    pub ws_clients: usize,
    pub rest_per_s: f64,
    pub estop_trials: usize,
}

/// What the e-stop trials measured.
struct EStopTrials {
    /// Per trial, the stored e-stop's latency, ticks.
    latency_ticks: Vec<f64>,
    /// Trials repeated because a fault latched the loop first (see [`estop_trials`]).
    repeated: usize,
}

/// The id of the newest stored event (of `kind`, or of any kind), 0 when none.
async fn newest_event(
    server: &Server,
    token: &str,
    kind: Option<&str>,
) -> anyhow::Result<(i64, Value)> {
    let path = match kind {
        Some(kind) => format!("/api/v1/events?kind={kind}&limit=1"),
        None => "/api/v1/events?limit=1".to_owned(),
    };
    let (code, body) = server.get(token, &path).await;
    if code != 200 {
        bail!("GET {path}: {code} {body}");
    }
    let newest = body.get(0).cloned().unwrap_or(Value::Null);
    Ok((newest["id"].as_i64().unwrap_or(0), newest))
}

/// `trials` e-stops, each of a machine that is not latched, each checked for its own
/// stored `estop` event. Under this load the loop may latch a missed-deadline fault
/// between a trial's reset and its press; the loop is then already neutral, so the press
/// is "an e-stop pressed while latched" with no latency of its own to measure. Such a
/// trial is repeated (at most `trials` times in all); any other missing event is an error.
async fn estop_trials(server: &Server, token: &str, trials: usize) -> anyhow::Result<EStopTrials> {
    let mut out = EStopTrials {
        latency_ticks: Vec::with_capacity(trials),
        repeated: 0,
    };
    while out.latency_ticks.len() < trials {
        let k = out.latency_ticks.len();
        let (before_id, _) = newest_event(server, token, None).await?;
        // The first trial stops the trench; a fault latched under load is reset first.
        let latched = server.status().await["estop"]["latched"] == true;
        if k > 0 || out.repeated > 0 || latched {
            let mut attempts = 0;
            loop {
                let (code, body) = server.post(token, "/api/v1/estop/reset", None).await;
                match code {
                    200 => break,
                    409 if attempts < 200 => {
                        attempts += 1;
                        // Retry interval of a bounded retry (the reset is refused
                        // until the latch is reported).
                        tokio::time::sleep(Duration::from_millis(5)).await;
                    }
                    _ => bail!("reset {k}: {code} {body}"),
                }
            }
            // Into an idle tick or two after the reset, as an operator would be.
            server.ticks_past(Duration::from_secs(5), 2).await;
        }
        let (code, body) = server
            .post(token, "/api/v1/estop", Some(json!({"reason": "load"})))
            .await;
        if code != 200 {
            bail!("estop {k}: {code} {body}");
        }
        server
            .wait_for(Duration::from_secs(10), "latched", |s| {
                s["state"] == "estopped" && s["reset_pending"] == false
            })
            .await;
        // Events reach the database through the writer's queue: wait for this one.
        let waited_until = Instant::now() + Duration::from_secs(5);
        let estop = loop {
            let (id, e) = newest_event(server, token, Some("estop")).await?;
            if id > before_id && e["source"] == "api" {
                break Some(e);
            }
            if Instant::now() > waited_until {
                break None;
            }
            // Poll interval inside the deadline loop (a missing event is counted, not
            // fatal: the load run reports it).
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        match estop {
            Some(e) => out
                .latency_ticks
                .push(e["latency_ticks"].as_f64().unwrap_or(f64::NAN)),
            None => {
                let (fault_id, fault) = newest_event(server, token, Some("fault")).await?;
                if fault_id <= before_id {
                    bail!("estop {k}: latched, but no e-stop event was stored within 5 s");
                }
                if out.repeated >= trials {
                    bail!(
                        "estop {k}: {} trials repeated after faults, the last {fault}",
                        out.repeated
                    );
                }
                out.repeated += 1;
            }
        }
    }
    Ok(out)
}

/// Cumulative counts of a Prometheus histogram by upper bound, s.
fn histogram(metrics: &str, name: &str) -> Vec<(f64, f64)> {
    let scrape = Scrape::parse(metrics.lines().map(|l| Ok(l.to_owned()))).ok();
    scrape
        .into_iter()
        .flat_map(|s| s.samples)
        .find(|s| s.metric == name)
        .map(|s| match s.value {
            Prom::Histogram(b) => b.iter().map(|c| (c.less_than, c.count)).collect(),
            _ => Vec::new(),
        })
        .unwrap_or_default()
}

fn counter(metrics: &str, name: &str) -> f64 {
    let scrape = Scrape::parse(metrics.lines().map(|l| Ok(l.to_owned()))).ok();
    scrape
        .into_iter()
        .flat_map(|s| s.samples)
        .filter(|s| s.metric == name)
        .map(|s| match s.value {
            Prom::Counter(v) | Prom::Gauge(v) | Prom::Untyped(v) => v,
            _ => 0.0,
        })
        .sum()
}

/// The p99 of the ticks between two scrapes, as the upper bound of its bucket, s; and
/// the ticks counted.
fn p99_between(before: &[(f64, f64)], after: &[(f64, f64)]) -> (f64, f64) {
    let delta: Vec<(f64, f64)> = after
        .iter()
        .map(|(le, n)| {
            let was = before
                .iter()
                .find(|(l, _)| l == le)
                .map_or(0.0, |(_, c)| *c);
            (*le, n - was)
        })
        .collect();
    let total = delta.last().map_or(0.0, |(_, n)| *n);
    let p99 = delta
        .iter()
        .find(|(_, n)| *n >= 0.99 * total)
        .map_or(f64::NAN, |(le, _)| *le);
    (p99, total)
}

/// A thread that wakes as the control loop does — the product's clock
/// (`clock_nanosleep` to absolute deadlines a period apart, skipping the periods it
/// slept through) at the loop's `SCHED_FIFO` priority — and does nothing else.
#[derive(Debug)]
pub struct LatenessProbe {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<(bool, Vec<u64>)>>,
}

impl Drop for LatenessProbe {
    /// A run that fails between `start` and `finish` stops its realtime thread too.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl LatenessProbe {
    /// Starts waking at once.
    pub fn start() -> anyhow::Result<Self> {
        let mut clock = RealClock::new()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stopped = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("lateness-probe".into())
            .spawn(move || {
                // The loop's priority; its memory locking would lock this whole test
                // process, and the probe's few pages are touched at once anyway.
                let policy = RtPolicy {
                    lock_memory: false,
                    ..RtPolicy::CONTROL
                };
                let fifo = sched::apply(&policy, "lateness-probe").sched_fifo;
                let mut lateness_ns = Vec::with_capacity(1 << 16);
                let mut deadline = next_deadline_after(clock.now_ns(), PERIOD_NS, 0);
                while !stopped.load(Ordering::Relaxed) {
                    let woke = clock.sleep_until(deadline);
                    lateness_ns.push(woke.saturating_sub(deadline));
                    deadline = deadline_after_wake(deadline, woke, PERIOD_NS);
                }
                (fifo, lateness_ns)
            })?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }

    /// Stops it (within a period) and reports.
    pub fn finish(mut self) -> anyhow::Result<ProbeReport> {
        self.stop.store(true, Ordering::Relaxed);
        let (fifo, mut lateness_ns) = self
            .thread
            .take()
            .context("the lateness probe was finished twice")?
            .join()
            .map_err(|_| anyhow::anyhow!("the lateness probe panicked"))?;
        lateness_ns.sort_unstable();
        let slack_ns = LoopConfig::default().deadline_slack_ns;
        let sorted_s: Vec<f64> = lateness_ns.iter().map(|&ns| ns as f64 * 1e-9).collect();
        Ok(ProbeReport {
            sched_fifo: fifo,
            p99_s: bucket_bound(percentile(&sorted_s, 99.0)),
            ticks: lateness_ns.len() as f64,
            missed_deadlines: lateness_ns
                .iter()
                .map(|&ns| Wakeup::after(ns, PERIOD_NS, slack_ns).missed_deadlines as f64)
                .sum(),
        })
    }
}

/// What a [`LatenessProbe`] saw.
#[derive(Clone, Copy, Debug)]
pub struct ProbeReport {
    pub sched_fifo: bool,
    /// As the loop's histogram would give it: the upper bound of the
    /// [`LOOP_LATENESS_BUCKETS_S`] bucket, infinite beyond the last.
    pub p99_s: f64,
    pub ticks: f64,
    /// Counted as the loop counts its own (a period slept through entirely, or a wake-up
    /// later than the loop's slack).
    pub missed_deadlines: f64,
}

/// The smallest lateness bucket bound at or above `s` (infinite beyond the last; NaN
/// stays NaN).
pub fn bucket_bound(s: f64) -> f64 {
    if s.is_nan() {
        return s;
    }
    LOOP_LATENESS_BUCKETS_S
        .iter()
        .copied()
        .find(|&le| s <= le)
        .unwrap_or(f64::INFINITY)
}

async fn metrics(server: &Server) -> anyhow::Result<String> {
    Ok(server
        .http
        .get(format!("{}/metrics", server.base))
        .send()
        .await?
        .text()
        .await?)
}

/// The resident memory of process `pid`, KiB (`VmRSS`).
pub fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// CPU time a process has used so far (user + system, all its threads), s: fields 14 and
/// 15 of `/proc/PID/stat`, in the kernel's clock ticks (`USER_HZ`, 100 a second on Linux).
/// A figure that, unlike wall time, another build on the machine does not inflate.
pub fn cpu_s(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime + stime) as f64 / 100.0)
}

/// The `p`th percentile (nearest rank) of `sorted`; NaN when empty.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Resets the latched machine, starts a 3.6 m auto trench and waits until it digs: the
/// work the load and fan-out runs measure the service under.
pub async fn start_digging_trench(server: &Server) -> anyhow::Result<()> {
    server.reset().await;
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/commands/auto-trench",
            Some(json!({"length_m": 3.6})),
        )
        .await;
    if code != 202 {
        bail!("auto-trench: {code} {body}");
    }
    server
        .wait_for(Duration::from_secs(30), "digging", |s| {
            s["state"] == "digging"
        })
        .await;
    Ok(())
}

/// Runs the load on `server` (started on the real clock, latched) and reports.
pub async fn run(server: &Server, o: LoadOptions) -> anyhow::Result<Value> {
    let token = server.operator().to_owned();
    let pid = server.pid().context("the server's pid")?;
    start_digging_trench(server).await?;
    let phase = Duration::from_secs_f64(o.seconds);

    // Unloaded: the trench alone.
    let probe = LatenessProbe::start()?;
    let m0 = metrics(server).await?;
    // The measurement window (the run's length, not a synchronisation).
    tokio::time::sleep(phase).await;
    let m1 = metrics(server).await?;
    let probe_idle = probe.finish()?;
    let rss_unloaded = rss_kib(pid);

    // Loaded.
    let stop = Arc::new(AtomicBool::new(false));
    let mut clients = Vec::new();
    for k in 0..o.ws_clients {
        let mut req = format!("ws://{}/api/v1/stream", server.addr).into_client_request()?;
        req.headers_mut()
            .insert("authorization", format!("Bearer {token}").parse()?);
        let slow = k == 0;
        // The slow client's receive buffer is tiny, so that what it does not read
        // backs up into the service within seconds rather than minutes.
        let socket = tokio::net::TcpSocket::new_v4()?;
        if slow {
            socket.set_recv_buffer_size(2048)?;
        }
        let tcp = socket.connect(server.addr.parse()?).await?;
        let (ws, _) = tokio_tungstenite::client_async(req, tcp).await?;
        let received = Arc::new(AtomicU64::new(0));
        let stop = Arc::clone(&stop);
        let count = Arc::clone(&received);
        let task = tokio::spawn(async move {
            let (_sink, mut stream) = ws.split();
            if slow {
                // Never reads: its socket's buffers fill and the service must drop it.
                while !stop.load(Ordering::Relaxed) {
                    // Poll interval: the slow client never reads until it is stopped.
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                // Then drains what was queued: a dropped client finds the end (a close
                // frame or EOF), an open one would keep receiving.
                let until = tokio::time::Instant::now() + Duration::from_secs(5);
                loop {
                    match tokio::time::timeout_at(until, stream.next()).await {
                        Ok(Some(Ok(m))) if m.is_close() => return false,
                        Ok(Some(Ok(_))) => {}
                        Ok(_) => return false,
                        Err(_) => return true,
                    }
                }
            }
            while !stop.load(Ordering::Relaxed) {
                match tokio::time::timeout(Duration::from_millis(200), stream.next()).await {
                    Ok(Some(Ok(_))) => {
                        count.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(_) => return false,
                    Err(_) => {}
                }
            }
            true
        });
        clients.push((slow, received, task));
    }
    let dropped_before = counter(
        &metrics(server).await?,
        "excavator_ws_dropped_clients_total",
    );
    let rest = {
        let (http, base, token, stop) = (
            server.http.clone(),
            server.base.clone(),
            token.clone(),
            Arc::clone(&stop),
        );
        let every = Duration::from_secs_f64(1.0 / o.rest_per_s.max(0.1));
        tokio::spawn(async move {
            let paths = [
                "/api/v1/status",
                "/api/v1/trenches",
                "/api/v1/events?limit=50",
                "/api/v1/passes",
                "/api/v1/scene",
            ];
            let mut tick = tokio::time::interval(every);
            let mut latencies = Vec::new();
            let mut codes = std::collections::BTreeMap::<u16, u64>::new();
            let mut k = 0usize;
            while !stop.load(Ordering::Relaxed) {
                tick.tick().await;
                let t = Instant::now();
                let code = http
                    .get(format!("{base}{}", paths[k % paths.len()]))
                    .bearer_auth(&token)
                    .send()
                    .await
                    .map_or(0, |r| r.status().as_u16());
                latencies.push(t.elapsed().as_secs_f64() * 1000.0);
                *codes.entry(code).or_default() += 1;
                k += 1;
            }
            (latencies, codes)
        })
    };
    let mut rss_max = rss_unloaded.unwrap_or(0);
    let loaded_until = Instant::now() + phase;
    let probe = LatenessProbe::start()?;
    let m2 = metrics(server).await?;
    while Instant::now() < loaded_until {
        // The memory's sampling interval over the measurement window.
        tokio::time::sleep(Duration::from_millis(500)).await;
        rss_max = rss_max.max(rss_kib(pid).unwrap_or(0));
    }
    let m3 = metrics(server).await?;
    let probe_loaded = probe.finish()?;
    let state = server.status().await["state"].clone();
    let still_digging = state == "digging" || state == "tramming";

    // E-stop trials, the clients and requests still on.
    let trials = estop_trials(server, &token, o.estop_trials).await?;
    let m4 = metrics(server).await?;
    stop.store(true, Ordering::Relaxed);
    let (latencies, codes) = rest.await?;
    let mut fast_received = Vec::new();
    let mut slow_open_to_the_end = false;
    for (slow, received, task) in clients {
        let open = task.await.unwrap_or(false);
        if slow {
            slow_open_to_the_end = open;
        } else {
            fast_received.push(received.load(Ordering::Relaxed) as f64);
        }
    }
    let mut estop_ticks = trials.latency_ticks;
    estop_ticks.sort_by(f64::total_cmp);
    fast_received.sort_by(f64::total_cmp);
    let mut lat = latencies;
    lat.sort_by(f64::total_cmp);
    let (idle_p99_s, idle_ticks) = p99_between(
        &histogram(&m0, "excavator_loop_lateness_seconds"),
        &histogram(&m1, "excavator_loop_lateness_seconds"),
    );
    let (loaded_p99_s, loaded_ticks) = p99_between(
        &histogram(&m2, "excavator_loop_lateness_seconds"),
        &histogram(&m3, "excavator_loop_lateness_seconds"),
    );
    let missed = counter(&m3, "excavator_loop_missed_deadlines_total")
        - counter(&m2, "excavator_loop_missed_deadlines_total");
    let dropped = counter(&m4, "excavator_ws_dropped_clients_total") - dropped_before;
    Ok(json!({
        "seconds_per_phase": o.seconds,
        "ws_clients": o.ws_clients,
        "rest_per_s": o.rest_per_s,
        "loop_lateness_p99_s": {"unloaded": idle_p99_s, "loaded": loaded_p99_s,
            "ticks_unloaded": idle_ticks, "ticks_loaded": loaded_ticks,
            "missed_deadlines_loaded": missed,
            "probe_unloaded": probe_idle.p99_s, "probe_loaded": probe_loaded.p99_s,
            "probe_ticks_loaded": probe_loaded.ticks,
            "probe_missed_deadlines_unloaded": probe_idle.missed_deadlines,
            "probe_missed_deadlines_loaded": probe_loaded.missed_deadlines,
            "probe_sched_fifo": probe_idle.sched_fifo && probe_loaded.sched_fifo,
            "resolution": "upper bound of the histogram bucket (the probe's in the same buckets)"},
        "trench_still_digging_after_load": still_digging,
        "estop_ticks": {"trials": o.estop_trials, "recorded": estop_ticks.len(),
            "repeated_after_a_fault": trials.repeated,
            "p50": percentile(&estop_ticks, 50.0), "p99": percentile(&estop_ticks, 99.0),
            "max": estop_ticks.last().copied().unwrap_or(f64::NAN)},
        "ws": {"dropped_clients": dropped, "slow_client_still_open": slow_open_to_the_end,
            "messages_per_fast_client": {"min": fast_received.first(), "max": fast_received.last()}},
        "rest": {"requests": lat.len(), "codes": codes,
            "latency_ms": {"p50": percentile(&lat, 50.0), "p99": percentile(&lat, 99.0), "max": lat.last()}},
        "rss_kib": {"unloaded": rss_unloaded, "max_loaded": rss_max},
    }))
}
