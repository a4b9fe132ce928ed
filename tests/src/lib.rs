//! The harness of the end-to-end tests: the real `excavator` binary started with
//! `serve` on port 0 against a fresh database, the simulated machine at high speed,
//! and HTTP and WebSocket clients (mini-redis style: the service as a user runs it).
//!
//! A server at `--sim-speed 0` keeps a core busy while it digs (idle, it runs at real
//! time and costs next to nothing), so at most [`TURNS`] tests that start services run at
//! once ([`exclusive`]): one a core. Every test is a module of one test binary
//! (`tests/it/`), so they share one process: a test that measures timing takes the
//! machine to itself ([`alone`]), and a test that starts no service but does work
//! (scripts, `excavator sim`) runs beside the others but never beside such a test
//! ([`beside`]).

#![allow(clippy::unwrap_used)]

pub mod fanout;
pub mod load;
pub mod viewer;

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde_json::Value;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

/// Tests with services that may run at once: one a core of the 2-core machine the suite
/// is sized for (`EXCAVATOR_E2E_TURNS` sets another number; 1 runs them one by one).
pub const TURNS: u32 = 2;
static TURN_COUNT: std::sync::LazyLock<u32> = std::sync::LazyLock::new(|| {
    std::env::var("EXCAVATOR_E2E_TURNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n| n >= 1)
        .unwrap_or(TURNS)
});
static TURN: std::sync::LazyLock<tokio::sync::Semaphore> =
    std::sync::LazyLock::new(|| tokio::sync::Semaphore::new(*TURN_COUNT as usize));
/// Read by the [`beside`] tests, written by the [`alone`] ones.
static QUIET: tokio::sync::RwLock<()> = tokio::sync::RwLock::const_new(());

/// A live stream client.
pub type Stream =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Reads `ws` until the service closes it (at most `within`): its close frame. Panics
/// if the stream stays open or ends without one.
pub async fn close_frame(
    ws: &mut Stream,
    within: Duration,
) -> tokio_tungstenite::tungstenite::protocol::CloseFrame {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let close = tokio::time::timeout(within, async {
        loop {
            match ws.next().await {
                Some(Ok(Message::Close(frame))) => break frame,
                Some(Ok(_)) => {}
                other => panic!("the stream ended without a close frame: {other:?}"),
            }
        }
    })
    .await
    .expect("the stream stayed open");
    close.expect("a close frame with a reason")
}

/// A turn to run services ([`TURNS`] tests hold one at once).
pub async fn exclusive() -> tokio::sync::SemaphorePermit<'static> {
    TURN.acquire().await.expect("the turns are never closed")
}

/// The machine to a test that measures timing (the load run, CPU hogs): every turn
/// [`exclusive`] gives, once every [`beside`] test running has finished; none starts
/// until it is dropped.
#[derive(Debug)]
pub struct Alone {
    _turns: tokio::sync::SemaphorePermit<'static>,
    _quiet: tokio::sync::RwLockWriteGuard<'static, ()>,
}

/// Waits for the machine to itself ([`Alone`]): every turn.
pub async fn alone() -> Alone {
    let turns = TURN
        .acquire_many(*TURN_COUNT)
        .await
        .expect("the turns are never closed");
    let quiet = QUIET.write().await;
    Alone {
        _turns: turns,
        _quiet: quiet,
    }
}

/// For a (synchronous) test that starts no service: it may run beside any other test
/// but one that holds the machine [`alone`], which it waits for.
pub fn beside() -> tokio::sync::RwLockReadGuard<'static, ()> {
    QUIET.blocking_read()
}

/// The `excavator` binary of this build: the one next to this test binary, brought up
/// to date by cargo once per test process (a no-op when it already is), so that a
/// test never runs an older build than the code it tests (the binary is another
/// package's, so cargo does not build it for these tests by itself);
/// `EXCAVATOR_E2E_BINARY` names another.
pub fn binary() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    // Another build (say, main's, to see a test fail before a fix).
    if let Some(bin) = std::env::var_os("EXCAVATOR_E2E_BINARY") {
        return PathBuf::from(bin);
    }
    BUILT
        .get_or_init(|| {
            let exe = std::env::current_exe().unwrap();
            // Test binaries live in target/<profile>/deps, the binary in target/<profile>.
            let dir = exe.parent().and_then(Path::parent).unwrap().to_owned();
            let mut build = std::process::Command::new(env!("CARGO"));
            build.args(["build", "--quiet", "-p", "excavator", "--bin", "excavator"]);
            if dir.file_name().is_some_and(|p| p == "release") {
                build.arg("--release");
            }
            let status = build.status().unwrap();
            assert!(
                status.success(),
                "building the excavator binary for this test run failed"
            );
            dir.join("excavator")
        })
        .clone()
}

/// A scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("excavator-e2e-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A running `excavator serve`.
#[derive(Debug)]
pub struct Server {
    child: Option<Child>,
    pub base: String,
    pub addr: String,
    /// The e-stop reserve's address (`--estop-listen`), when it listens.
    pub reserve: Option<String>,
    /// The operator token printed on the first start (None on a restart).
    pub token: Option<String>,
    pub db: PathBuf,
    pub http: reqwest::Client,
    log: PathBuf,
}

impl Server {
    /// Starts the service on a fresh or existing database `db`, at `--sim-speed 0`
    /// unless `extra` says otherwise, and with `--no-presence` unless `extra` gives
    /// `--presence-timeout-s`.
    pub async fn start(db: &Path, extra: &[&str]) -> anyhow::Result<Self> {
        Self::start_binary(&binary(), db, extra).await
    }

    /// [`Server::start`] with another build of the binary; `--sim-speed real` in
    /// `extra` runs the simulated machine on the real clock.
    pub async fn start_binary(bin: &Path, db: &Path, extra: &[&str]) -> anyhow::Result<Self> {
        Self::start_logging(bin, db, &db.with_extension("log"), extra).await
    }

    /// [`Server::start_binary`] with its log (stderr) in `log` rather than beside the
    /// database (e.g. when the database's file system is to fill up).
    pub async fn start_logging(
        bin: &Path,
        db: &Path,
        log: &Path,
        extra: &[&str],
    ) -> anyhow::Result<Self> {
        let mut args = vec![
            "serve".to_owned(),
            "--listen".into(),
            "127.0.0.1:0".into(),
            "--db".into(),
            db.display().to_string(),
        ];
        let real = extra.windows(2).any(|w| w == ["--sim-speed", "real"]);
        if !extra.contains(&"--sim-speed") {
            args.extend(["--sim-speed".into(), "0".into()]);
        }
        // Operator presence is off unless a test asks for it with a timeout: programs
        // drive these servers, not an operator at a dashboard.
        if !extra.contains(&"--presence-timeout-s") {
            args.push("--no-presence".into());
        }
        let mut skip = false;
        for (i, a) in extra.iter().enumerate() {
            if skip {
                skip = false;
                continue;
            }
            if real && *a == "--sim-speed" && extra.get(i + 1) == Some(&"real") {
                skip = true;
                continue;
            }
            args.push((*a).to_owned());
        }
        let log = log.to_owned();
        let stderr = std::fs::File::create(&log)?;
        let mut child = Command::new(bin)
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(stderr)
            .kill_on_drop(true)
            .spawn()
            .context("starting excavator serve")?;
        let stdout = child.stdout.take().context("no stdout")?;
        let mut lines = BufReader::new(stdout).lines();
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut reserve = None;
        let addr = loop {
            let line = tokio::time::timeout_at(deadline.into(), lines.next_line())
                .await
                .context("the server did not print its address in time")??;
            let Some(line) = line else {
                bail!(
                    "the server exited: {}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                );
            };
            if let Some(a) = line.strip_prefix("e-stop reserve on http://") {
                reserve = Some(a.trim().to_owned());
            }
            if let Some(a) = line.strip_prefix("listening on http://") {
                break a.trim().to_owned();
            }
        };
        // On a first start the line saying where the token URL is follows at once (stdout
        // is no terminal here: the token itself is never printed); a restart prints none.
        let token = match tokio::time::timeout(Duration::from_millis(500), lines.next_line()).await
        {
            Ok(Ok(Some(l))) if l.starts_with("first start") => {
                assert!(
                    !l.contains("token="),
                    "the first start printed its token to a pipe: {l}"
                );
                let path = l
                    .split_once("is in ")
                    .and_then(|(_, rest)| rest.split(" (").next())
                    .unwrap_or_else(|| panic!("no file named in {l:?}"));
                let mode = std::os::unix::fs::PermissionsExt::mode(
                    &std::fs::metadata(path)
                        .unwrap_or_else(|e| panic!("{path}: {e}"))
                        .permissions(),
                );
                assert_eq!(mode & 0o077, 0, "{path} is readable by others: {mode:o}");
                std::fs::read_to_string(path)
                    .ok()
                    .and_then(|url| url.trim().split("token=").nth(1).map(str::to_owned))
            }
            _ => None,
        };
        // Keep draining stdout so the server never blocks on it.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        Ok(Self {
            child: Some(child),
            base: format!("http://{addr}"),
            addr,
            reserve,
            token,
            db: db.to_owned(),
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(30))
                .build()?,
            log,
        })
    }

    /// The operator token of the first start.
    pub fn operator(&self) -> &str {
        self.token.as_deref().unwrap_or("")
    }

    /// The server's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// GET `path` with `token`; (status, JSON or text as a string value).
    pub async fn get(&self, token: &str, path: &str) -> (u16, Value) {
        answer(
            self.http
                .get(format!("{}{path}", self.base))
                .bearer_auth(token),
        )
        .await
    }

    /// POST `body` (JSON) to `path` with `token`.
    pub async fn post(&self, token: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let mut req = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(token);
        if let Some(body) = body {
            req = req
                .header("content-type", "application/json")
                .body(body.to_string());
        }
        answer(req).await
    }

    /// POST raw bytes with a content type.
    pub async fn post_raw(
        &self,
        token: &str,
        path: &str,
        content_type: &str,
        body: Vec<u8>,
    ) -> (u16, Value) {
        let req = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(token)
            .header("content-type", content_type)
            .body(body);
        answer(req).await
    }

    /// Opens the live stream with `token` (as a program does: a bearer header).
    pub async fn open_stream(&self, token: &str) -> anyhow::Result<Stream> {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://{}/api/v1/stream", self.addr).into_client_request()?;
        req.headers_mut()
            .insert("authorization", format!("Bearer {token}").parse()?);
        let (ws, _) = tokio_tungstenite::connect_async(req).await?;
        Ok(ws)
    }

    /// The status.
    pub async fn status(&self) -> Value {
        self.get(self.operator(), "/api/v1/status").await.1
    }

    /// Resets the latch the status shows (the start-up latch, at first).
    pub async fn reset(&self) {
        let latch_id = self.status().await["estop"]["latch_id"].clone();
        let (code, body) = self
            .post(
                self.operator(),
                "/api/v1/estop/reset",
                Some(serde_json::json!({ "latch_id": latch_id })),
            )
            .await;
        assert_eq!(code, 200, "reset: {body}");
        assert_eq!(body["state"], "idle", "{body}");
    }

    /// Asks for a lone pass as the operator (`POST /api/v1/commands/dig-pass` with
    /// `body`): the status and the answer.
    pub async fn ask_dig_pass(&self, body: Value) -> (u16, Value) {
        self.post(self.operator(), "/api/v1/commands/dig-pass", Some(body))
            .await
    }

    /// A lone pass asked for with `body`, accepted (202): its id.
    pub async fn dig_pass_with(&self, body: Value) -> i64 {
        let (code, answer) = self.ask_dig_pass(body).await;
        assert_eq!(code, 202, "dig-pass: {answer}");
        answer["pass_id"]
            .as_i64()
            .unwrap_or_else(|| panic!("dig-pass answered without a pass_id: {answer}"))
    }

    /// A lone pass with the defaults, accepted (202): its id.
    pub async fn dig_pass(&self) -> i64 {
        self.dig_pass_with(serde_json::json!({})).await
    }

    /// [`Server::dig_pass_with`], once the status says digging and the control loop
    /// has run `ticks` ticks into the pass (at most `timeout`): its id.
    pub async fn digging_with(&self, body: Value, timeout: Duration, ticks: u64) -> i64 {
        let id = self.dig_pass_with(body).await;
        self.wait_for(timeout, "digging", |s| s["state"] == "digging")
            .await;
        self.ticks_past(timeout, ticks).await;
        id
    }

    /// [`Server::digging_with`] the defaults.
    pub async fn digging(&self, timeout: Duration, ticks: u64) -> i64 {
        self.digging_with(serde_json::json!({}), timeout, ticks)
            .await
    }

    /// Waits until `f` holds of the status (at most `timeout`); panics naming `what`.
    pub async fn wait_for(
        &self,
        timeout: Duration,
        what: &str,
        f: impl Fn(&Value) -> bool,
    ) -> Value {
        let seen = test_support::wait::try_until(timeout, || async {
            let s = self.status().await;
            if f(&s) { Ok(s) } else { Err(s) }
        })
        .await;
        seen.unwrap_or_else(|s| panic!("timed out waiting for {what}; status {s}\n{}", self.log()))
    }

    /// Waits until `f` holds of the answer to `GET path` (any status code; at most
    /// `timeout`): the body. Panics naming `what` with the last answer.
    pub async fn get_until(
        &self,
        timeout: Duration,
        what: &str,
        path: &str,
        f: impl Fn(u16, &Value) -> bool,
    ) -> Value {
        let seen = test_support::wait::try_until(timeout, || async {
            let (code, body) = self.get(self.operator(), path).await;
            if f(code, &body) {
                Ok(body)
            } else {
                Err(format!("{code} {body}"))
            }
        })
        .await;
        seen.unwrap_or_else(|last| {
            panic!(
                "timed out waiting for {what}; GET {path}: {last}\n{}",
                self.log()
            )
        })
    }

    /// The control loop's ticks so far, as the machine thread has counted them (the
    /// count of `excavator_loop_period_seconds`).
    pub async fn ticks(&self) -> f64 {
        self.metrics()
            .await
            .value("excavator_loop_period_seconds", &[])
            .unwrap_or(0.0)
    }

    /// Waits until the control loop has run `n` more ticks than now (at most
    /// `timeout`): the positive signal of a check that nothing happened, that the
    /// machine's time has moved past the point where it would have.
    pub async fn ticks_past(&self, timeout: Duration, n: u64) {
        let from = self.ticks().await;
        let target = from + n as f64;
        let seen = test_support::wait::try_until(timeout, || async {
            let t = self.ticks().await;
            if t >= target { Ok(()) } else { Err(t) }
        })
        .await;
        if let Err(t) = seen {
            panic!(
                "the control loop did not run {n} ticks (from {from}, at {t})\n{}",
                self.log()
            );
        }
    }

    /// Waits until the machine is idle again.
    pub async fn wait_idle(&self, timeout: Duration) -> Value {
        self.wait_for(timeout, "idle", |s| s["state"] == "idle")
            .await
    }

    /// Creates a token with the CLI (works while the server runs).
    pub fn create_token(&self, role: &str, name: &str) -> String {
        let out = std::process::Command::new(binary())
            .args(["token", "create", "--db"])
            .arg(&self.db)
            .args(["--role", role, "--name", name])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .last()
            .unwrap_or_default()
            .trim()
            .to_owned()
    }

    /// `GET /metrics`, parsed.
    pub async fn metrics(&self) -> Metrics {
        let text = self
            .http
            .get(format!("{}/metrics", self.base))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        Metrics::parse(&text)
    }

    /// The events of `kind`, newest first.
    pub async fn events(&self, kind: &str) -> Vec<Value> {
        let (code, events) = self
            .get(
                self.operator(),
                &format!("/api/v1/events?kind={kind}&limit=500"),
            )
            .await;
        assert_eq!(code, 200, "{events}");
        events.as_array().cloned().unwrap_or_default()
    }

    /// Waits for an event of `kind` that `f` accepts (at most `timeout`).
    pub async fn wait_event(
        &self,
        timeout: Duration,
        kind: &str,
        f: impl Fn(&Value) -> bool,
    ) -> Value {
        let seen = test_support::wait::try_until(timeout, || async {
            let events = self.events(kind).await;
            events.iter().find(|e| f(e)).cloned().ok_or(events.len())
        })
        .await;
        seen.unwrap_or_else(|n| {
            panic!(
                "timed out waiting for a {kind} event ({n} others)\n{}",
                self.log()
            )
        })
    }

    /// Waits until the API shows at least `n` events of `kind` (the writer stores them
    /// a moment after the state changes): the events, newest first.
    pub async fn events_at_least(&self, timeout: Duration, kind: &str, n: usize) -> Vec<Value> {
        let seen = test_support::wait::try_until(timeout, || async {
            let events = self.events(kind).await;
            if events.len() >= n {
                Ok(events)
            } else {
                Err(events)
            }
        })
        .await;
        seen.unwrap_or_else(|events| {
            panic!(
                "timed out waiting for {n} {kind} events: {events:?}\n{}",
                self.log()
            )
        })
    }

    /// Waits until the writer's queue is empty (`excavator_db_write_queue_depth` 0):
    /// what was queued before is stored, or being stored.
    pub async fn writes_drained(&self, timeout: Duration) {
        let seen = test_support::wait::try_until(timeout, || async {
            let depth = self
                .metrics()
                .await
                .count("excavator_db_write_queue_depth", &[]);
            if depth == 0.0 { Ok(()) } else { Err(depth) }
        })
        .await;
        if let Err(depth) = seen {
            panic!("the writer's queue never emptied ({depth})\n{}", self.log());
        }
    }

    /// Starts an auto trench with `body` (`POST /api/v1/commands/auto-trench`, answered
    /// 202); the trench's id.
    pub async fn auto_trench(&self, body: Value) -> i64 {
        let (code, answer) = self
            .post(self.operator(), "/api/v1/commands/auto-trench", Some(body))
            .await;
        assert_eq!(code, 202, "auto-trench: {answer}");
        answer["trench_id"]
            .as_i64()
            .unwrap_or_else(|| panic!("auto-trench answered without a trench_id: {answer}"))
    }

    /// Waits until trench `id` has stored its end (its status is no longer `running`);
    /// the trench. The state goes idle a moment before the writer commits the end, so a
    /// test that compares stored trenches waits on this, not on idle.
    pub async fn trench_ended(&self, timeout: Duration, id: i64) -> Value {
        self.trench_stored(timeout, id, |_| true).await
    }

    /// Waits until pass `id` has an outcome; the pass.
    pub async fn pass_ended(&self, timeout: Duration, id: i64) -> Value {
        self.get_until(
            timeout,
            &format!("pass {id} to end"),
            &format!("/api/v1/passes/{id}"),
            |code, p| code == 200 && !p["outcome"].is_null(),
        )
        .await
    }

    /// Waits until trench `id` reads ended in the history (the writer stores its end a
    /// moment after the live state moves on), and `f` holds of it; the trench.
    pub async fn trench_stored(
        &self,
        timeout: Duration,
        id: i64,
        f: impl Fn(&Value) -> bool,
    ) -> Value {
        self.get_until(
            timeout,
            &format!("trench {id} to read ended"),
            &format!("/api/v1/trenches/{id}"),
            |code, t| code == 200 && t["status"].as_str().is_some_and(|s| s != "running") && f(t),
        )
        .await
    }

    /// The server's process id.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().and_then(Child::id)
    }

    /// SIGKILL.
    pub async fn kill9(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.start_kill();
            let _ = child.wait().await;
        }
    }

    /// SIGTERM, and waits for the exit (at most 20 s).
    pub async fn terminate(&mut self) -> Option<std::process::ExitStatus> {
        let mut child = self.child.take()?;
        let pid = child.id()?;
        if let Ok(pid) = i32::try_from(pid) {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid),
                nix::sys::signal::Signal::SIGTERM,
            );
        }
        tokio::time::timeout(Duration::from_secs(20), child.wait())
            .await
            .ok()?
            .ok()
    }
}

/// Sends `req`: the status and the body as JSON (or as a JSON string when it is not).
async fn answer(req: reqwest::RequestBuilder) -> (u16, Value) {
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

/// The alarm `code` in a status document (`GET /api/v1/status`), if it is raised.
pub fn alarm<'a>(status: &'a Value, code: &str) -> Option<&'a Value> {
    status["alarms"]
        .as_array()
        .and_then(|alarms| alarms.iter().find(|a| a["code"] == code))
}

/// The number after `name` on the command line (`--passes 1000`), or `default` when the
/// option is not given: the benchmark tools' options.
pub fn number_arg(name: &str, default: f64) -> anyhow::Result<f64> {
    let args: Vec<String> = std::env::args().collect();
    match args.iter().position(|a| a == name) {
        Some(i) => args
            .get(i + 1)
            .with_context(|| format!("{name} needs a value"))?
            .parse()
            .with_context(|| format!("{name} expects a number")),
        None => Ok(default),
    }
}

/// `excavator` with `args`, its stdout as JSON.
pub fn cli_json(args: &[&str]) -> Value {
    let out = std::process::Command::new(binary())
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// A scrape of `/metrics`.
#[derive(Debug)]
pub struct Metrics {
    pub text: String,
    scrape: prometheus_parse::Scrape,
}

impl Metrics {
    /// Parses the Prometheus text format.
    pub fn parse(text: &str) -> Self {
        Self {
            text: text.to_owned(),
            scrape: prometheus_parse::Scrape::parse(text.lines().map(|l| Ok(l.to_owned())))
                .unwrap(),
        }
    }

    /// The value of the first series of `metric` with (at least) `labels`; a
    /// histogram's count.
    pub fn value(&self, metric: &str, labels: &[(&str, &str)]) -> Option<f64> {
        use prometheus_parse::Value as V;
        self.scrape
            .samples
            .iter()
            .filter(|x| x.metric == metric)
            .find(|x| labels.iter().all(|(k, v)| x.labels.get(k) == Some(*v)))
            .map(|x| match &x.value {
                V::Counter(v) | V::Gauge(v) | V::Untyped(v) => *v,
                V::Histogram(buckets) => buckets.last().map_or(0.0, |b| b.count),
                V::Summary(_) => f64::NAN,
            })
    }

    /// [`Metrics::value`], 0 when the series is absent (a counter not yet counted).
    pub fn count(&self, metric: &str, labels: &[(&str, &str)]) -> f64 {
        self.value(metric, labels).unwrap_or(0.0)
    }

    /// Frames the control loop received of `kind` with `result` (accepted, corrupt,
    /// repeated, lost).
    pub fn received(&self, kind: &str, result: &str) -> f64 {
        self.count(
            "excavator_can_frames_total",
            &[
                ("direction", "received"),
                ("kind", kind),
                ("result", result),
            ],
        )
    }
}

/// The messages the PLC sends the controller.
pub const FEEDBACK_KINDS: [&str; 4] = [
    "plc_status",
    "encoder_feedback",
    "pressures_boom_stick",
    "pressures_bucket_swing",
];

/// The messages the controller sends the PLC.
pub const COMMAND_KINDS: [&str; 3] = [
    "controller_heartbeat",
    "valve_command_arm",
    "valve_command_drive",
];

/// A tmpfs of `size` mounted on a fresh directory; unmounted when dropped.
#[derive(Debug)]
pub struct Tmpfs(pub PathBuf);

impl Tmpfs {
    /// A tmpfs of `size` for the test `name`, which needs root to mount: `None` (the
    /// test returns) when not root and not under CI; under CI the test fails.
    #[track_caller]
    pub fn mount_for_test(name: &str, size: &str) -> Option<Self> {
        let mount = Self::mount(name, size);
        test_support::oracle::require(
            "a tmpfs mount (mount -t tmpfs needs root)",
            mount.is_some(),
            "run the tests as root",
        )
        .then_some(mount)
        .flatten()
    }

    pub fn mount(name: &str, size: &str) -> Option<Self> {
        let dir = scratch(name).join("mnt");
        std::fs::create_dir_all(&dir).unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&dir)
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Self(dir))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

/// Fills the file system of `dir` with `file` until a write fails (no space left).
pub fn fill(file: &Path) -> u64 {
    use std::io::Write as _;
    let mut f = std::fs::File::create(file).unwrap();
    let chunk = vec![0xA5u8; 4096];
    let mut written = 0;
    while f.write_all(&chunk).is_ok() {
        written += chunk.len() as u64;
    }
    let _ = f.flush();
    // What a partial last chunk left is freed again by nobody: the disk stays full.
    written
}
