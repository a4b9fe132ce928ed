//! The service against a client on the site network that means harm: a flood of idle
//! and half-sent connections never holds the e-stop out, a connection that sends
//! nothing is closed, one peer cannot take every place, the dashboard cannot be framed
//! or run injected script, and an unknown API path is the API's JSON 404 whatever else
//! is served.

#![allow(clippy::unwrap_used)]

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use excavator_e2e::{Server, beside, binary, exclusive, scratch};
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};

const LONG: Duration = Duration::from_secs(60);

/// Raises this process's own open-file limit to its hard limit (the flood holds more
/// sockets than the usual soft limit of 1024); the limit it has now.
fn raise_own_nofile() -> u64 {
    let hard = nofile_limit("Max open files", 2);
    let _ = std::process::Command::new("prlimit")
        .args([
            "--pid",
            &std::process::id().to_string(),
            &format!("--nofile={hard}:{hard}"),
        ])
        .status();
    nofile_limit("Max open files", 1)
}

/// A field of /proc/self/limits' "Max open files" line (1: soft, 2: hard).
fn nofile_limit(name: &str, field: usize) -> u64 {
    let limits = std::fs::read_to_string("/proc/self/limits").unwrap();
    let line = limits.lines().find(|l| l.starts_with(name)).unwrap();
    let values: Vec<&str> = line[name.len()..].split_whitespace().collect();
    values[field - 1].parse().unwrap_or(u64::MAX)
}

/// A script that runs the service under `ulimit -n 1024`, the soft limit a systemd
/// service gets without `LimitNOFILE` (as the probe that found the flood ran it).
fn under_default_ulimit(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let script = dir.join("excavator-ulimit-1024");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\nexec prlimit --nofile=1024:1024 -- {} \"$@\"\n",
            binary().display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    script
}

fn config(dir: &Path, text: &str) -> String {
    let path = dir.join("excavator.toml");
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

/// A TCP connection to `to` from the loopback address `from` (all of 127.0.0.0/8 is
/// this host: each address is another peer to the service).
async fn connect_from(from: Ipv4Addr, to: SocketAddr) -> std::io::Result<TcpStream> {
    let socket = TcpSocket::new_v4()?;
    socket.bind(SocketAddr::new(IpAddr::V4(from), 0))?;
    socket.connect(to).await
}

/// Whether the service closes `conn` within `within` (a read that ends or fails).
async fn closed_within(conn: &mut TcpStream, within: Duration) -> bool {
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline.into(), conn.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0) | Err(_)) => return true,
            // An answer (a 408, say) before the close.
            Ok(Ok(_)) => {}
        }
    }
}

/// The file descriptors the server's process holds.
fn fds_of(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(Iterator::count)
        .unwrap_or(0)
}

fn peer(a: u8, b: u8, c: u8) -> Ipv4Addr {
    Ipv4Addr::new(127, a, b, c)
}

/// The probe's flood, and more: the service runs under `ulimit -n 1024`; 200
/// slowloris connections (a header line every half second, never finished) and
/// 10,000 idle ones come from 120 addresses, with a header read timeout long enough
/// that the general listener stays full for the whole test. The e-stop through the
/// reserve still latches within 2 ticks and `/healthz` answers; the service never runs
/// out of descriptors.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_idle_and_slowloris_connections_never_holds_the_estop_out() {
    let _turn = exclusive().await;
    let own_limit = raise_own_nofile();
    assert!(
        own_limit >= 11_000,
        "the test needs 11,000 descriptors of its own (raise the hard limit): it has {own_limit}"
    );
    let dir = scratch("security-flood");
    let cfg = config(&dir, "header_read_timeout_s = 120.0\n");
    let server = Server::start_binary(
        &under_default_ulimit(&dir),
        &dir.join("excavator.db"),
        // Simulated time at real speed: the ticks are 10 ms as on the machine, and a
        // loaded test machine's late wake-ups are not a fault.
        &["--sim-speed", "1", "--config", &cfg],
    )
    .await
    .unwrap();
    server.reset().await;
    let pid = server.pid().unwrap();
    let general: SocketAddr = server.addr.parse().unwrap();
    let reserve: SocketAddr = server
        .reserve
        .as_deref()
        .expect("the e-stop reserve listens by default")
        .parse()
        .unwrap();
    let viewer = server.create_token("viewer", "flood-watcher");
    let fds_before = fds_of(pid);

    // 200 slowloris connections from 20 addresses: a request line and a header line
    // every half second, never the blank line that ends the head.
    let mut slow = Vec::new();
    for i in 0..200u16 {
        let from = peer(2, 0, 1 + (i / 10) as u8);
        let mut conn = connect_from(from, general).await.unwrap();
        let _ = conn
            .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
            .await;
        slow.push(conn);
    }
    let slowloris = tokio::spawn(async move {
        let mut n = 0u64;
        loop {
            // The attack's pace (the scenario, not a synchronisation).
            tokio::time::sleep(Duration::from_millis(500)).await;
            n += 1;
            for conn in &mut slow {
                let _ = conn.write_all(format!("X-{n}: y\r\n").as_bytes()).await;
            }
        }
    });
    // 10,000 idle connections from 100 addresses, 100 each.
    let started = Instant::now();
    let mut idle = Vec::with_capacity(10_000);
    for ip in 0..100u16 {
        let from = peer(1, (ip / 250) as u8, 1 + (ip % 250) as u8);
        let batch: Vec<_> = (0..100).map(|_| connect_from(from, general)).collect();
        for conn in futures_util::future::join_all(batch).await {
            idle.push(conn.expect("connecting"));
        }
    }
    let opened_in = started.elapsed();
    let sockets_opened = idle.len() + 200;

    // The general listener is full: a new connection is closed at once, not held.
    let mut probe = connect_from(peer(0, 0, 1), general).await.unwrap();
    assert!(
        closed_within(&mut probe, Duration::from_secs(5)).await,
        "a connection past the general listener's places was held open"
    );
    // How many of the flood's sockets the service holds open (each a descriptor): the
    // refused ones are closed by now.
    let fds_during = fds_of(pid);
    let mut held = 0usize;
    for conn in &mut idle {
        let mut buf = [0u8; 1];
        match conn.try_read(&mut buf) {
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => held += 1,
            _ => {}
        }
    }

    // Through the reserve: /healthz, then the e-stop, each answered.
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap();
    let t = Instant::now();
    let health = client
        .get(format!("http://{reserve}/healthz"))
        .send()
        .await
        .expect("/healthz through the reserve under the flood");
    let healthz_ms = t.elapsed().as_secs_f64() * 1000.0;
    assert_eq!(health.status(), 200);
    let before: Value = client
        .get(format!("http://{reserve}/api/v1/status"))
        .bearer_auth(&viewer)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        before["state"], "idle",
        "the machine is idle before the e-stop: {before}"
    );
    let t = Instant::now();
    let estop = client
        .post(format!("http://{reserve}/api/v1/estop"))
        .bearer_auth(&viewer)
        .header("content-type", "application/json")
        .body(json!({"reason": "flood test"}).to_string())
        .send()
        .await
        .expect("the e-stop through the reserve under the flood");
    let estop_ms = t.elapsed().as_secs_f64() * 1000.0;
    let code = estop.status().as_u16();
    let body: Value = estop.json().await.unwrap();
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["latched"], true, "{body}");
    let status: Value = client
        .get(format!("http://{reserve}/api/v1/status"))
        .bearer_auth(&viewer)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(status["state"], "estopped", "{status}");

    slowloris.abort();
    drop(idle);
    drop(probe);
    // The flood gone, the general listener answers again.
    test_support::wait::until(LONG, "the general listener recovering", || async {
        let answer = client.get(format!("{}/healthz", server.base)).send().await;
        match answer {
            Ok(r) if r.status() == 200 => Ok(()),
            other => Err(format!("{other:?}")),
        }
    })
    .await;
    let e = server
        .wait_event(LONG, "estop", |e| e["source"] == "api")
        .await;
    let ticks = e["latency_ticks"].as_u64().unwrap();
    let log = server.log();
    eprintln!(
        "flood: {sockets_opened} sockets opened in {:.1} s ({} idle, 200 slowloris, from 120 addresses); \
         the service held {held} of the idle ones and {fds_during} descriptors ({fds_before} before, its limit 1024); \
         /healthz through the reserve {healthz_ms:.1} ms; e-stop answered in {estop_ms:.1} ms, \
         latched {ticks} tick(s) after the request ({} ms)",
        opened_in.as_secs_f64(),
        sockets_opened - 200,
        e["latency_ms"]
    );
    assert!(
        ticks <= 2,
        "the e-stop took {ticks} ticks under the flood: {e}"
    );
    assert!(
        fds_during < 1000,
        "the service held {fds_during} descriptors under a limit of 1024"
    );
    assert!(
        !log.contains("Too many open files"),
        "the service ran out of descriptors:\n{log}"
    );
    assert!(
        log.contains("connections refused"),
        "the refusals are logged:\n{log}"
    );
}

/// A silent connection, a half-sent header and an idle keep-alive are each closed
/// after the header read timeout (the probe found each open after 70 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_half_sent_and_idle_keep_alive_connections_are_closed() {
    let _turn = exclusive().await;
    let dir = scratch("security-timeouts");
    let cfg = config(&dir, "header_read_timeout_s = 1.0\n");
    let server = Server::start(&dir.join("excavator.db"), &["--config", &cfg])
        .await
        .unwrap();
    let addr: SocketAddr = server.addr.parse().unwrap();
    let within = Duration::from_secs(8);

    let mut silent = TcpStream::connect(addr).await.unwrap();
    let mut half = TcpStream::connect(addr).await.unwrap();
    half.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        .await
        .unwrap();
    let mut keep_alive = TcpStream::connect(addr).await.unwrap();
    keep_alive
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut buf = [0u8; 1024];
    let n = keep_alive.read(&mut buf).await.unwrap();
    assert!(
        String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&buf[..n])
    );
    let t = Instant::now();
    for (what, conn) in [
        ("a silent connection", &mut silent),
        ("a half-sent header", &mut half),
        ("an idle keep-alive", &mut keep_alive),
    ] {
        assert!(
            closed_within(conn, within).await,
            "{what} was still open after {within:?}"
        );
    }
    eprintln!(
        "timeouts: all three closed within {:.1} s of a 1 s header read timeout",
        t.elapsed().as_secs_f64()
    );
    // A trickled body is cut too: the head complete, the body never.
    let mut body = TcpStream::connect(addr).await.unwrap();
    body.write_all(
        format!(
            "POST /api/v1/estop HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{{",
            server.operator()
        )
        .as_bytes(),
    )
    .await
    .unwrap();
    assert!(
        closed_within(&mut body, Duration::from_secs(30)).await,
        "a request whose body never arrives held its connection"
    );
}

/// One peer holds at most its share of the places: the next is closed at once, and
/// another peer is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_peer_cannot_take_every_place() {
    let _turn = exclusive().await;
    let dir = scratch("security-peer");
    let server = Server::start(
        &dir.join("excavator.db"),
        &["--max-connections-per-peer", "8"],
    )
    .await
    .unwrap();
    let addr: SocketAddr = server.addr.parse().unwrap();
    let mut held = Vec::new();
    for _ in 0..8 {
        held.push(connect_from(peer(0, 9, 1), addr).await.unwrap());
    }
    let mut ninth = connect_from(peer(0, 9, 1), addr).await.unwrap();
    assert!(
        closed_within(&mut ninth, Duration::from_secs(5)).await,
        "a ninth connection from one peer was held"
    );
    for conn in &mut held {
        assert!(
            !closed_within(conn, Duration::from_millis(50)).await,
            "a connection within the peer's places was closed"
        );
    }
    let client = reqwest::Client::builder()
        .local_address(IpAddr::V4(peer(0, 9, 2)))
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap();
    let r = client
        .get(format!("{}/healthz", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "another peer is served");
    // The reserve bounds its own peers too.
    let reserve: SocketAddr = server.reserve.as_deref().unwrap().parse().unwrap();
    let mut on_reserve = Vec::new();
    for _ in 0..4 {
        on_reserve.push(connect_from(peer(0, 9, 3), reserve).await.unwrap());
    }
    let mut fifth = connect_from(peer(0, 9, 3), reserve).await.unwrap();
    assert!(
        closed_within(&mut fifth, Duration::from_secs(5)).await,
        "a fifth connection from one peer to the reserve was held"
    );
    // The reserve serves only the e-stop, the status and /healthz.
    let r = reqwest::get(format!("http://{reserve}/api/v1/trenches"))
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
}

fn assert_security_headers(r: &reqwest::Response, what: &str) {
    let h = r.headers();
    let csp = h
        .get("content-security-policy")
        .unwrap_or_else(|| panic!("{what}: no CSP"))
        .to_str()
        .unwrap();
    assert!(csp.contains("default-src 'self'"), "{what}: {csp}");
    assert!(csp.contains("frame-ancestors 'none'"), "{what}: {csp}");
    assert!(!csp.contains("unsafe-inline"), "{what}: {csp}");
    assert_eq!(h["x-frame-options"], "DENY", "{what}");
    assert_eq!(h["x-content-type-options"], "nosniff", "{what}");
    assert_eq!(h["referrer-policy"], "no-referrer", "{what}");
}

/// The dashboard's files come with a strict CSP, never framed, `nosniff` and no
/// referrer; an unknown `/api` path is the API's JSON 404 with or without `--web`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_is_served_with_strict_headers_and_api_paths_never_fall_through() {
    let _turn = exclusive().await;
    let dir = scratch("security-headers");
    let web = dir.join("web");
    std::fs::create_dir_all(&web).unwrap();
    std::fs::write(
        web.join("index.html"),
        "<!doctype html><title>dashboard</title>",
    )
    .unwrap();
    for extra in [vec!["--web", web.to_str().unwrap()], vec![]] {
        let db = dir.join(format!("excavator-{}.db", extra.len()));
        let server = Server::start(&db, &extra).await.unwrap();
        let what = if extra.is_empty() {
            "without --web"
        } else {
            "with --web"
        };
        let r = server
            .http
            .get(format!("{}/", server.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{what}");
        assert_security_headers(&r, what);
        if !extra.is_empty() {
            // A dashboard route (the web app's fallback) too.
            let r = server
                .http
                .get(format!("{}/history/3", server.base))
                .send()
                .await
                .unwrap();
            assert_security_headers(&r, "a dashboard route");
        }
        for (method, path) in [
            ("GET", "/api/v1/status/"),
            ("POST", "/api/v1/estopp"),
            ("GET", "/api/v2/status"),
            ("DELETE", "/api/nothing"),
        ] {
            let r = server
                .http
                .request(method.parse().unwrap(), format!("{}{path}", server.base))
                .bearer_auth(server.operator())
                .send()
                .await
                .unwrap();
            let code = r.status().as_u16();
            assert_security_headers(&r, path);
            let body: Value = serde_json::from_str(&r.text().await.unwrap())
                .unwrap_or_else(|e| panic!("{method} {path} {what}: not JSON ({e})"));
            assert!(
                code == 404 || code == 405,
                "{method} {path} {what}: {code} {body}"
            );
            assert!(body["error"]["code"].is_string(), "{method} {path}: {body}");
        }
    }
}

/// The unit gives the service more descriptors than its listeners may hold.
#[test]
fn the_unit_allows_more_descriptors_than_the_listeners_hold() {
    let _quiet = beside();
    let unit = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/excavator.service"),
    )
    .unwrap();
    let limit: usize = unit
        .lines()
        .find_map(|l| l.strip_prefix("LimitNOFILE="))
        .expect("LimitNOFILE in deploy/excavator.service")
        .trim()
        .parse()
        .unwrap();
    use excavator::api::listen::ConnLimits;
    let held = ConnLimits::GENERAL.max_total + ConnLimits::RESERVE.max_total;
    assert!(
        limit >= 2 * held,
        "LimitNOFILE={limit} leaves too little above the listeners' {held} connections"
    );
}

/// The probe's race, 100 rounds: a viewer e-stops an idle machine and ten operator
/// resets follow it 0–5 ms later, each naming the latch its sender last saw (the one
/// before the e-stop). None clears the e-stop: every round ends latched, on a latch
/// newer than the one the resets named, and only a reset naming that latch clears it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reset_never_clears_a_latch_its_sender_did_not_name() {
    let _turn = exclusive().await;
    let dir = scratch("security-reset-race");
    let server = Server::start(&dir.join("excavator.db"), &[]).await.unwrap();
    let viewer = server.create_token("viewer", "race-viewer");
    let operator = server.operator().to_owned();
    let start = server.status().await;
    assert_eq!(start["state"], "estopped", "{start}");
    let first = start["estop"]["latch_id"].as_u64().expect("estop.latch_id");
    // An older latch is refused, naming the reason.
    let (code, body) = server
        .post(
            &operator,
            "/api/v1/estop/reset",
            Some(json!({"latch_id": first.saturating_sub(1)})),
        )
        .await;
    assert_eq!(code, 409, "{body}");
    assert_eq!(body["error"]["reason"], "stale_latch", "{body}");
    server.reset().await;
    let mut refused = std::collections::BTreeMap::<String, u32>::new();
    for round in 0..100u32 {
        let seen = server.status().await;
        assert_eq!(seen["state"], "idle", "round {round}: {seen}");
        let named = seen["estop"]["latch_id"].as_u64().unwrap();
        let estop = {
            let server = &server;
            let viewer = &viewer;
            async move {
                server
                    .post(
                        viewer,
                        "/api/v1/estop",
                        Some(json!({"reason": format!("race round {round}")})),
                    )
                    .await
            }
        };
        let resets = (0..10u64).map(|i| {
            let server = &server;
            let operator = &operator;
            async move {
                // Staggered over 5 ms around the e-stop: the race is the scenario.
                tokio::time::sleep(Duration::from_micros(i * 500)).await;
                server
                    .post(
                        operator,
                        "/api/v1/estop/reset",
                        Some(json!({"latch_id": named})),
                    )
                    .await
            }
        });
        let ((code, body), answers) = tokio::join!(estop, futures_util::future::join_all(resets));
        assert_eq!(code, 200, "round {round}: {body}");
        for (code, body) in answers {
            assert_eq!(
                code, 409,
                "round {round}: a reset of latch {named} answered {body}"
            );
            let reason = body["error"]["reason"].as_str().unwrap_or("?").to_owned();
            assert!(
                reason == "stale_latch" || reason == "nothing_to_do" || reason == "reset_not_yet",
                "round {round}: {body}"
            );
            *refused.entry(reason).or_default() += 1;
        }
        let after = server
            .wait_for(LONG, "the e-stop's latch", |s| {
                s["state"] == "estopped" && s["reset_pending"] == false
            })
            .await;
        let latch = after["estop"]["latch_id"].as_u64().unwrap();
        assert!(latch > named, "round {round}: latch {latch} after {named}");
        // The e-stop's event names its latch.
        let e = server
            .wait_event(LONG, "estop_requested", |e| {
                e["message"]
                    .as_str()
                    .is_some_and(|m| m.contains(&format!("race round {round}")))
            })
            .await;
        assert_eq!(e["latch_id"], latch, "{e}");
        // Only the latch it shows clears it.
        server.reset().await;
    }
    eprintln!(
        "reset race: 100 rounds, every one ended latched; the resets were refused {refused:?}"
    );
    // The deprecated form still resets, and the log says so.
    let (code, body) = server
        .post(&viewer, "/api/v1/estop", Some(json!({"reason": "last"})))
        .await;
    assert_eq!(code, 200, "{body}");
    server
        .wait_for(LONG, "estopped", |s| {
            s["state"] == "estopped" && s["reset_pending"] == false
        })
        .await;
    let body = test_support::wait::until(LONG, "a reset without a latch id accepted", || async {
        let (code, body) = server.post(&operator, "/api/v1/estop/reset", None).await;
        if code == 200 {
            return Ok(body);
        }
        assert_eq!(body["error"]["reason"], "reset_not_yet", "{body}");
        Err(body)
    })
    .await;
    assert_eq!(body["state"], "idle", "{body}");
    assert!(
        server
            .log()
            .contains("deprecated: a reset without a latch_id"),
        "{}",
        server.log()
    );
}

/// What a client sets never forges a log line or reaches a log raw: an e-stop reason
/// with a newline and a fake line after it, a token name with control characters (in
/// the log's `by=` and in `token list`); and a token in the stream's URL never reaches
/// the log, even at debug level.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_client_text_forges_a_log_line_and_no_token_reaches_the_log() {
    use std::os::unix::fs::PermissionsExt;
    let _turn = exclusive().await;
    let dir = scratch("security-logs");
    let script = dir.join("excavator-debug-log");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\nEXCAVATOR_LOG=debug NO_COLOR=1 exec {} \"$@\"\n",
            binary().display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    let db = dir.join("excavator.db");
    let server = Server::start_binary(&script, &db, &[]).await.unwrap();
    let forger = server.create_token("operator", "evil\u{1b}[2J\nname");
    let forged = "2026-12-21T23:04:00.000000Z  INFO excavator::supervisor::actor: e-stop reset; the machine is idle by=\"site manager\" role=manager";
    let (code, body) = server
        .post(
            &forger,
            "/api/v1/estop",
            Some(json!({"reason": format!("x\n{forged}\r\0\u{1b}[31m")})),
        )
        .await;
    assert_eq!(code, 200, "{body}");
    // The stream, as a browser opens it: the token in the URL.
    let url = format!(
        "ws://{}/api/v1/stream?token={}",
        server.addr,
        server.operator()
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
    let _ = futures_util::StreamExt::next(&mut ws).await;
    drop(ws);
    server
        .wait_event(LONG, "estop_requested", |e| {
            e["message"].as_str().is_some_and(|m| m.contains("x\n2026"))
        })
        .await;
    let log = server.log();
    assert!(
        log.contains("x\\n2026-12-21T23:04:00"),
        "the reason is in the log, escaped:\n{log}"
    );
    for line in log.lines() {
        assert!(
            !line.starts_with("2026-12-21T23:04:00"),
            "a forged line: {line:?}"
        );
        assert!(
            !line.contains('\u{1b}') && !line.contains('\0') && !line.contains('\r'),
            "{line:?}"
        );
    }
    assert!(
        log.contains("evil\\u{1b}[2J\\nname"),
        "the token's name, escaped:\n{log}"
    );
    assert!(
        log.contains("token=REDACTED"),
        "the stream's URL is logged redacted:\n{log}"
    );
    for token in [server.operator(), forger.as_str()] {
        assert!(!log.contains(token), "a token reached the log:\n{log}");
    }
    let out = std::process::Command::new(binary())
        .args(["token", "list", "--db"])
        .arg(&db)
        .output()
        .unwrap();
    let list = String::from_utf8_lossy(&out.stdout);
    assert!(list.contains("evil\\u{1b}[2J\\nname"), "{list}");
    assert!(!list.contains('\u{1b}'), "{list:?}");
    assert_eq!(list.lines().count(), 2, "one line a token: {list:?}");
}

/// A revoked operator's presence ends with the revoke, not at the presence timeout:
/// an auto trench running on that operator's heartbeats pauses within a second or two
/// of it, well inside a 10 s timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoke_ends_the_operators_presence_at_once() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let _turn = exclusive().await;
    let dir = scratch("security-revoke-presence");
    let server = Server::start(
        &dir.join("excavator.db"),
        &["--presence-timeout-s", "10", "--sim-speed", "1"],
    )
    .await
    .unwrap();
    let manager = server.create_token("manager", "site manager");
    let operator = server.create_token("operator", "tablet");
    server.reset().await;
    let mut req = format!("ws://{}/api/v1/stream", server.addr)
        .into_client_request()
        .unwrap();
    req.headers_mut().insert(
        "authorization",
        format!("Bearer {operator}").parse().unwrap(),
    );
    let (ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    let beats = tokio::spawn(async move {
        let (mut sink, mut stream) = ws.split();
        let mut every = tokio::time::interval(Duration::from_millis(300));
        loop {
            tokio::select! {
                _ = every.tick() => {
                    if sink.send(Message::text(r#"{"type":"heartbeat"}"#)).await.is_err() {
                        return;
                    }
                }
                msg = stream.next() => if !matches!(msg, Some(Ok(_))) { return },
            }
        }
    });
    server
        .wait_for(LONG, "the operator present", |s| {
            s["presence"]["present"] == true
        })
        .await;
    let (code, body) = server
        .post(
            &operator,
            "/api/v1/commands/auto-trench",
            Some(json!({"length_m": 1.8})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    server
        .wait_for(LONG, "digging", |s| s["state"] == "digging")
        .await;
    let (_, tokens) = server.get(&manager, "/api/v1/tokens").await;
    let id = tokens
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "tablet")
        .unwrap()["id"]
        .clone();
    let revoked_at = Instant::now();
    let r = server
        .http
        .delete(format!("{}/api/v1/tokens/{id}", server.base))
        .bearer_auth(&manager)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    server
        .wait_for(LONG, "presence lost", |s| s["presence"]["present"] == false)
        .await;
    let lost_after = revoked_at.elapsed();
    server
        .wait_for(LONG, "paused", |s| s["state"] == "paused")
        .await;
    beats.abort();
    eprintln!(
        "revoke: presence lost {:.0} ms after the revoke (timeout 10 s)",
        lost_after.as_secs_f64() * 1000.0
    );
    assert!(
        lost_after < Duration::from_secs(3),
        "presence outlived the revoke by {lost_after:?}"
    );
}

/// The size of the database's file and of its WAL, bytes.
fn db_bytes(db: &Path) -> (u64, u64) {
    let size = |suffix: &str| {
        std::fs::metadata(format!("{}{suffix}", db.display()))
            .map(|m| m.len())
            .unwrap_or(0)
    };
    (size(""), size("-wal"))
}

/// SQLite checkpoints its WAL back to the start once it holds 1000 pages of 4 KiB:
/// under any steady writing the WAL's file reaches about this, and no more.
const WAL_CHECKPOINT_BYTES: u64 = 1000 * 4096;

async fn refused_rows(db: &Path) -> i64 {
    use sqlx::sqlite::SqliteConnectOptions;
    let opts = SqliteConnectOptions::new().filename(db).read_only(true);
    let pool = sqlx::SqlitePool::connect_with(opts).await.unwrap();
    let (n,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM audit WHERE status IN (401, 403, 429)")
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    n
}

/// The probe's bogus requests, 100,000 of them from four addresses: the database's
/// file grows by less than 1 MiB and its WAL stays within SQLite's checkpoint size (the
/// probe's 5,000 grew the two by 4.5 MB, and every further request more), the
/// refusals are logged at info with the peer, a flooding peer's e-stop still goes
/// through, and the refused rows kept are bounded by the configured retention.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_bogus_requests_cannot_grow_the_disk() {
    let _turn = exclusive().await;
    let dir = scratch("security-audit");
    let db = dir.join("excavator.db");
    let cfg = config(&dir, "audit_refused_max_rows = 100\n");
    let server = Server::start(&db, &["--config", &cfg, "--sim-speed", "1"])
        .await
        .unwrap();
    let viewer = server.create_token("viewer", "flooded");
    server.reset().await;
    // The start-up's and the reset's records stored before the baseline.
    server.wait_event(LONG, "reset", |_| true).await;
    server.writes_drained(LONG).await;
    let before = db_bytes(&db);
    let path = format!("/api/v1/tokens/{}", "9".repeat(500));
    let started = Instant::now();
    // Pipelined on 25 connections from the four addresses, 100 requests at a time: the
    // client's own cost stays far below the service's.
    let addr: SocketAddr = server.addr.parse().unwrap();
    let request =
        format!("DELETE {path} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer bogus\r\n\r\n");
    let tasks: Vec<_> = (0..25u8)
        .map(|c| {
            let request = request.clone();
            tokio::spawn(async move {
                let mut conn = connect_from(peer(0, 7, 1 + c % 4), addr).await.unwrap();
                let batch = request.repeat(100);
                let mut codes = std::collections::BTreeMap::<u16, u64>::new();
                let mut pending = String::new();
                let mut buf = vec![0u8; 64 * 1024];
                for _ in 0..100_000 / 25 / 100 {
                    conn.write_all(batch.as_bytes()).await.unwrap();
                    let mut answered = 0;
                    while answered < 100 {
                        let n = conn.read(&mut buf).await.unwrap();
                        assert!(n > 0, "the service closed a flooding connection");
                        pending.push_str(&String::from_utf8_lossy(&buf[..n]));
                        // Whole responses: a status line, headers, a JSON body.
                        while let Some(head_end) = pending.find("\r\n\r\n") {
                            let head = &pending[..head_end];
                            let length: usize = head
                                .lines()
                                .find_map(|l| {
                                    l.to_ascii_lowercase()
                                        .strip_prefix("content-length: ")
                                        .map(|v| v.trim().parse().unwrap())
                                })
                                .unwrap_or(0);
                            if pending.len() < head_end + 4 + length {
                                break;
                            }
                            let code: u16 = head[9..12].parse().unwrap();
                            *codes.entry(code).or_default() += 1;
                            pending.drain(..head_end + 4 + length);
                            answered += 1;
                        }
                    }
                }
                codes
            })
        })
        .collect();
    let mut codes = std::collections::BTreeMap::<u16, u64>::new();
    for t in tasks {
        for (code, n) in t.await.unwrap() {
            *codes.entry(code).or_default() += n;
        }
    }
    let clients: Vec<reqwest::Client> = (1..=4u8)
        .map(|i| {
            reqwest::Client::builder()
                .local_address(IpAddr::V4(peer(0, 7, i)))
                .timeout(Duration::from_secs(30))
                .build()
                .unwrap()
        })
        .collect();
    let took = started.elapsed();
    assert_eq!(codes.values().sum::<u64>(), 100_000);
    assert!(
        codes.keys().all(|c| *c == 401 || *c == 429),
        "only refusals: {codes:?}"
    );
    // The flooding peer's e-stop is never limited.
    let (code, body) = {
        let r = clients[0]
            .post(format!("{}/api/v1/estop", server.base))
            .bearer_auth(&viewer)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.text().await.unwrap())
    };
    assert_eq!(code, 200, "{body}");
    // Everything queued is stored (the status and the e-stop's events behind the rows).
    server
        .wait_event(LONG, "estop_requested", |e| e["by"] == "flooded")
        .await;
    server.writes_drained(LONG).await;
    let after = db_bytes(&db);
    let grown = after.0.saturating_sub(before.0);
    let kept = refused_rows(&db).await;
    let log = server.log();
    let lines = log
        .lines()
        .filter(|l| l.contains("refused request(s) from this peer"))
        .count();
    eprintln!(
        "audit flood: 100000 bogus requests in {:.1} s ({codes:?}); the database's file grew {grown} bytes \
         ({} to {}), its WAL {} to {} bytes; {kept} refused rows kept (retention 100); {lines} log lines of refusals",
        took.as_secs_f64(),
        before.0,
        after.0,
        before.1,
        after.1,
    );
    assert!(grown < 1 << 20, "the database's file grew {grown} bytes");
    assert!(
        after.1 <= WAL_CHECKPOINT_BYTES + (256 << 10),
        "the WAL grew past SQLite's checkpoint size: {} bytes",
        after.1
    );
    assert!(
        kept <= 100 + 100,
        "{kept} refused rows kept past the retention of 100"
    );
    assert!(
        log.contains("refused request(s) from this peer") && log.contains("peer=127.0.7.1"),
        "the refusals are logged with the peer:\n{log}"
    );
    // One line per peer every 10 s at most (and each peer's first).
    let most = 4 * (took.as_secs() / 10 + 2);
    assert!(
        lines as u64 <= most,
        "the refusals' lines are rate limited: {lines} in {took:?} from 4 peers"
    );
}

/// One HTTP/1.1 request with the given `Host`, written by hand (a client library sets
/// its own): the status and the body.
async fn with_host(
    addr: &str,
    method: &str,
    path: &str,
    host: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let mut conn = TcpStream::connect(addr).await.unwrap();
    let mut request = format!("{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n");
    for (name, value) in headers {
        request.push_str(&format!("{name}: {value}\r\n"));
    }
    if !body.is_empty() {
        request.push_str(&format!(
            "Content-Type: application/json\r\nContent-Length: {}\r\n",
            body.len()
        ));
    }
    request.push_str("\r\n");
    request.push_str(body);
    conn.write_all(request.as_bytes()).await.unwrap();
    let mut response = Vec::new();
    // Until the service closes the connection (`Connection: close`), or, for a WebSocket
    // upgrade (which stays open), until its head is complete.
    let read = async {
        let mut chunk = [0u8; 4096];
        loop {
            let n = conn.read(&mut chunk).await.unwrap_or(0);
            if n == 0 {
                break;
            }
            response.extend_from_slice(&chunk[..n]);
            let head_done = response.windows(4).any(|w| w == b"\r\n\r\n");
            if head_done && response.starts_with(b"HTTP/1.1 101") {
                break;
            }
        }
    };
    let answered = tokio::time::timeout(Duration::from_secs(10), read)
        .await
        .is_ok();
    let text = String::from_utf8_lossy(&response).into_owned();
    assert!(
        answered,
        "{method} {path} Host {host}: no whole answer within 10 s: {text:?}"
    );
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{method} {path} Host {host}: no status in {text:?}"));
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    (status, body)
}

/// A page on another name that resolves to the machine (DNS rebinding) reaches neither
/// the API nor the stream, whatever its Origin says; the machine's addresses,
/// `localhost` and the `--allow-origin` names do; the e-stop and the health check
/// answer whatever the Host.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_on_another_name_cannot_reach_the_api_or_the_stream() {
    let _turn = exclusive().await;
    let dir = scratch("security-host");
    let db = dir.join("excavator.db");
    let server = Server::start(&db, &["--allow-origin", "http://excavator-7.site"])
        .await
        .unwrap();
    let addr = server.addr.clone();
    let port = addr.rsplit(':').next().unwrap().to_owned();
    let bearer = format!("Bearer {}", server.operator());
    let auth = [("Authorization", bearer.as_str())];
    let rebound = format!("rebound.example:{port}");
    let (code, body) = with_host(&addr, "GET", "/api/v1/status", &rebound, &auth, "").await;
    assert_eq!(code, 421, "status through a foreign name: {body}");
    let body: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(body["error"]["code"], "misdirected", "{body}");
    let origin = format!("http://{rebound}");
    let upgrade = [
        ("Authorization", bearer.as_str()),
        ("Origin", origin.as_str()),
        ("Upgrade", "websocket"),
        ("Connection", "Upgrade"),
        ("Sec-WebSocket-Version", "13"),
        ("Sec-WebSocket-Key", "dGhlIHNhbXBsZSBub25jZQ=="),
    ];
    let (code, body) = with_host(&addr, "GET", "/api/v1/stream", &rebound, &upgrade, "").await;
    assert_eq!(
        code, 421,
        "the stream through a foreign name and its own Origin: {body}"
    );
    for host in [
        addr.clone(),
        format!("localhost:{port}"),
        format!("excavator-7.site:{port}"),
    ] {
        let (code, body) = with_host(&addr, "GET", "/api/v1/status", &host, &auth, "").await;
        assert_eq!(code, 200, "status through Host {host}: {body}");
    }
    let (code, body) = with_host(&addr, "GET", "/healthz", &rebound, &[], "").await;
    assert_eq!(code, 200, "healthz through a foreign name: {body}");
    let (code, body) = with_host(
        &addr,
        "POST",
        "/api/v1/estop",
        &rebound,
        &auth,
        r#"{"reason":"from any name"}"#,
    )
    .await;
    assert!(
        (200..300).contains(&code),
        "an e-stop through a foreign name: {code} {body}"
    );
}
