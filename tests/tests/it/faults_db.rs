//! The database failing under the service (docs/service.md "Persistence": a failing or full
//! disk raises an alarm and control goes on): a full file system (a 4 MiB tmpfs that
//! the test fills) and the database locked by another process (an exclusive
//! transaction held from here). In both: passes run, an e-stop latches within 2 ticks,
//! the alarm shows in `/api/v1/status` and `/metrics`, writes resume once they can,
//! and everything the API acknowledged is stored. An e-stop never waits behind
//! requests that wait for the database.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::str::FromStr as _;
use std::time::{Duration, Instant};

use excavator::store::Store;
use excavator_e2e::{Server, Tmpfs, alarm, binary, exclusive, fill, scratch};
use serde_json::{Value, json};
use sqlx::Connection as _;
use sqlx::sqlite::{SqliteConnectOptions, SqliteConnection};

const LONG: Duration = Duration::from_secs(120);

/// A service on a fresh database (`name` in the scratch directory), at simulated real
/// time, reset and digging a pass: the database, the service and the pass's id.
async fn digging(name: &str) -> (PathBuf, Server, i64) {
    let db = scratch(name).join(format!("{name}.db"));
    let server = Server::start(&db, &["--sim-speed", "1"]).await.unwrap();
    server.reset().await;
    let pass = server.dig_pass().await;
    server
        .wait_for(LONG, "digging", |s| s["state"] == "digging")
        .await;
    (db, server, pass)
}

/// An API e-stop; the status says estopped at once and the loop latched.
async fn estop(server: &Server, reason: &str) {
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/estop",
            Some(json!({"reason": reason})),
        )
        .await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["latched"], true, "{body}");
    server
        .wait_for(LONG, "estopped", |s| s["state"] == "estopped")
        .await;
}

/// Another process's connection to `db` holding its write lock (an exclusive transaction)
/// until [`release`].
async fn hold_write_lock(db: &Path) -> SqliteConnection {
    let options = SqliteConnectOptions::from_str("sqlite://")
        .unwrap()
        .filename(db)
        .busy_timeout(Duration::from_secs(10));
    let mut holder = SqliteConnection::connect_with(&options).await.unwrap();
    sqlx::query("BEGIN EXCLUSIVE")
        .execute(&mut holder)
        .await
        .unwrap();
    holder
}

async fn release(mut holder: SqliteConnection) {
    sqlx::query("COMMIT").execute(&mut holder).await.unwrap();
    holder.close().await.unwrap();
}

/// The writer's failed attempts so far.
async fn write_errors(server: &Server) -> f64 {
    server
        .metrics()
        .await
        .count("excavator_db_write_errors_total", &[])
}

/// While the database cannot be written: an alarm, counted errors, a pass that runs to
/// the end and an e-stop that latches. Returns the ids of the passes acknowledged.
async fn control_goes_on_without_the_database(server: &Server) -> Vec<i64> {
    let first = server.dig_pass().await;
    let s = server
        .wait_for(LONG, "the database alarm", |s| {
            alarm(s, "db_write_failed").is_some()
        })
        .await;
    let a = alarm(&s, "db_write_failed").unwrap();
    assert!(a["message"].as_str().unwrap().contains("retrying"), "{a}");
    assert!(write_errors(server).await >= 1.0);
    // The pass runs to its end all the same (the machine never waits for the disk).
    let s = server.wait_idle(LONG).await;
    assert!(alarm(&s, "db_write_failed").is_some(), "{s}");
    // Another pass, e-stopped mid-way: the e-stop wins as ever.
    let second = server.dig_pass().await;
    server
        .wait_for(LONG, "digging", |s| s["state"] == "digging")
        .await;
    estop(server, "test: e-stop while the database is unwritable").await;
    // Control does not wait for the disk: reset and dig again.
    server.reset().await;
    let third = server.dig_pass().await;
    let s = server.wait_idle(LONG).await;
    assert!(
        alarm(&s, "db_write_failed").is_some(),
        "the database came back by itself: {s}"
    );
    let m = server.metrics().await;
    assert!(
        m.count("excavator_db_write_errors_total", &[]) >= 2.0,
        "{}",
        m.text
    );
    assert!(
        m.count("excavator_db_write_queue_depth", &[]) >= 1.0,
        "{}",
        m.text
    );
    assert_eq!(
        m.value("excavator_alarm_active", &[("code", "db_write_failed")]),
        Some(1.0),
        "{}",
        m.text
    );
    vec![first, second, third]
}

/// Once the database can be written again: the alarm clears, and every pass, the
/// e-stop (with its latency) and the audit of each command are stored.
async fn nothing_acknowledged_is_lost(server: &Server, manager: &str, passes: &[i64], digs: usize) {
    server
        .wait_for(LONG, "the alarm to clear", |s| {
            alarm(s, "db_write_failed").is_none()
        })
        .await;
    let outcomes: Vec<(String, Option<String>)> = {
        let mut v = Vec::new();
        for id in passes {
            let p = server.pass_ended(LONG, *id).await;
            v.push((
                p["outcome"].as_str().unwrap().to_owned(),
                p["abort_reason"].as_str().map(str::to_owned),
            ));
        }
        v
    };
    let completed = ("completed".to_owned(), None);
    assert_eq!(
        outcomes,
        [
            completed.clone(),
            ("aborted".to_owned(), Some("estop".to_owned())),
            completed
        ]
    );
    // The completed passes' samples were stored with them.
    for id in [passes[0], passes[2]] {
        let r = server
            .http
            .get(format!("{}/api/v1/passes/{id}/samples.csv", server.base))
            .bearer_auth(server.operator())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "samples of pass {id}");
        assert!(r.text().await.unwrap().lines().count() > 100);
    }
    // The e-stop, with its latency: within 2 ticks.
    let e = server
        .wait_event(LONG, "estop", |e| e["source"] == "api")
        .await;
    let ticks = e["latency_ticks"].as_u64().unwrap();
    assert!(ticks <= 2, "e-stop latency {ticks} ticks: {e}");
    server
        .wait_event(LONG, "estop_requested", |e| {
            e["message"]
                .as_str()
                .unwrap()
                .contains("database is unwritable")
        })
        .await;
    // The alarm is in the event log, each change at the time it happened, though
    // nothing could be written then: raised before the e-stop, cleared after it.
    let raised = server
        .wait_event(LONG, "alarm", |e| e["code"] == "db_write_failed")
        .await;
    let cleared = server
        .wait_event(LONG, "alarm_cleared", |e| e["code"] == "db_write_failed")
        .await;
    assert!(
        raised["message"]
            .as_str()
            .unwrap()
            .contains("database writes are failing"),
        "{raised}"
    );
    let at = |v: &Value| {
        time::OffsetDateTime::parse(
            v["at"].as_str().unwrap(),
            &time::format_description::well_known::Rfc3339,
        )
        .unwrap()
    };
    assert!(
        at(&raised) < at(&e) && at(&e) < at(&cleared),
        "alarm {raised}, e-stop {e}, cleared {cleared}"
    );
    // Every command the API answered is in the audit log.
    let (code, audit) = server.get(manager, "/api/v1/audit?limit=500").await;
    assert_eq!(code, 200, "{audit}");
    let count = |route: &str| {
        audit
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| a["route"] == route && a["status"].as_u64().unwrap() < 300)
            .count()
    };
    assert_eq!(count("/api/v1/commands/dig-pass"), digs, "{audit}");
    assert_eq!(count("/api/v1/estop"), 1, "{audit}");
    assert_eq!(count("/api/v1/estop/reset"), 2, "{audit}");
    let m = server.metrics().await;
    assert_eq!(m.count("excavator_db_writes_refused_total", &[]), 0.0);
    assert_eq!(m.count("excavator_db_writes_lost_total", &[]), 0.0);
    assert_eq!(
        m.value("excavator_alarm_active", &[("code", "db_write_failed")]),
        Some(0.0),
        "{}",
        m.text
    );
    // The file is sound.
    let store = Store::open(&server.db).await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_raises_an_alarm_control_goes_on_and_nothing_acknowledged_is_lost() {
    let _turn = exclusive().await;
    let Some(mount) = Tmpfs::mount_for_test("disk-full", "4m") else {
        return;
    };
    let db = mount.0.join("full.db");
    // The log elsewhere: it must not be what fills up, nor be lost.
    let log = scratch("disk-full-log").join("full.log");
    let server = Server::start_logging(&binary(), &db, &log, &["--sim-speed", "5"])
        .await
        .unwrap();
    let manager = server.create_token("manager", "site manager");
    server.reset().await;
    // A pass while there is room.
    let warm = server.dig_pass().await;
    server.wait_idle(LONG).await;
    assert_eq!(server.pass_ended(LONG, warm).await["outcome"], "completed");

    let filler = mount.0.join("filler");
    let filled = fill(&filler);
    assert!(filled > 0, "nothing written: the disk was full already");
    let passes = control_goes_on_without_the_database(&server).await;
    // Room again: the writer's next attempt succeeds.
    std::fs::remove_file(&filler).unwrap();
    nothing_acknowledged_is_lost(&server, &manager, &passes, 4).await;
    assert!(
        server.log().contains("database write failed"),
        "{}",
        server.log()
    );
    drop(server);
    drop(mount);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_locked_by_another_process_raises_an_alarm_and_nothing_is_lost() {
    let _turn = exclusive().await;
    let dir = scratch("db-locked");
    let db = dir.join("locked.db");
    let server = Server::start(&db, &["--sim-speed", "5"]).await.unwrap();
    let manager = server.create_token("manager", "site manager");
    server.reset().await;

    // Another process (this one) takes the write lock and keeps it.
    let holder = hold_write_lock(&db).await;
    let locked_at = Instant::now();
    let passes = control_goes_on_without_the_database(&server).await;
    // Held over several of the writer's attempts (each waits 2 s for the lock), the
    // alarm up all along.
    let what = "three failed writes behind the lock";
    test_support::wait::until(LONG, what, || async {
        let n = write_errors(&server).await;
        if n >= 3.0 { Ok(()) } else { Err(n) }
    })
    .await;
    assert!(
        locked_at.elapsed() >= Duration::from_secs(4),
        "three writes failed within {:?} of a 2 s busy timeout",
        locked_at.elapsed()
    );
    assert!(alarm(&server.status().await, "db_write_failed").is_some());
    release(holder).await;
    nothing_acknowledged_is_lost(&server, &manager, &passes, 3).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_estop_does_not_wait_behind_requests_that_wait_for_the_database() {
    let _turn = exclusive().await;
    let (db, server, pass) = digging("db-estop-first").await;
    let manager = server.create_token("manager", "site manager");

    // Another process takes the write lock; token creations then wait for it, each
    // holding one of the service's few database connections, and more than it has.
    let holder = hold_write_lock(&db).await;
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let waiting: Vec<_> = (0..8)
        .map(|k| {
            let (http, url, manager, answered) = (
                server.http.clone(),
                format!("{}/api/v1/tokens", server.base),
                manager.clone(),
                answered.clone(),
            );
            tokio::spawn(async move {
                let r = http
                    .post(url)
                    .bearer_auth(manager)
                    .json(&json!({"name": format!("tablet {k}"), "role": "viewer"}))
                    .send()
                    .await;
                answered.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                r.map(|r| r.status().as_u16()).unwrap_or(0)
            })
        })
        .collect();
    // All eight inside the service (its in-flight gauge) before the e-stop; each waits
    // there at least the 2 s busy timeout, so this is seen well within the deadline.
    let what = "the eight token creations waiting inside the service";
    test_support::wait::until(Duration::from_secs(10), what, || async {
        let n = server.metrics().await.count(
            "excavator_http_requests_in_flight",
            &[("route", "/api/v1/tokens"), ("method", "POST")],
        );
        let done = answered.load(std::sync::atomic::Ordering::SeqCst);
        if n >= 8.0 {
            Ok(())
        } else {
            Err(format!("{n} in flight, {done} answered"))
        }
    })
    .await;
    assert_eq!(
        answered.load(std::sync::atomic::Ordering::SeqCst),
        0,
        "the lock did not hold them"
    );

    // The e-stop is answered while every one of them still waits (they wait at least
    // the service's 2 s busy timeout), and the machine is stopped.
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/estop",
            Some(json!({"reason": "behind a locked database"})),
        )
        .await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(
        answered.load(std::sync::atomic::Ordering::SeqCst),
        0,
        "the e-stop waited behind requests that wait for the database"
    );
    assert_eq!(body["latched"], true, "{body}");
    assert_eq!(body["state"], "estopped", "{body}");

    release(holder).await;
    for w in waiting {
        let code = w.await.unwrap();
        assert!(code == 201 || code == 503, "a waiting creation got {code}");
    }
    // The e-stop and the pass it ended are stored once the database is free.
    let ended = server.pass_ended(LONG, pass).await;
    assert_eq!(ended["outcome"], "aborted", "{ended}");
    let stored = server
        .wait_event(LONG, "estop_requested", |e| {
            e["message"] == "e-stop: behind a locked database"
        })
        .await;
    assert_eq!(stored["kind"], "estop_requested");
}

/// `systemctl stop` while another process holds the database: the valves go neutral at
/// once, the service still exits well inside `TimeoutStopSec` instead of waiting on the
/// file for as long as the writer would retry, and its log says that the last records
/// were not stored. The next start marks the pass it could not finish aborted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stop_while_the_database_is_locked_exits_in_time_and_says_what_was_not_stored() {
    let _turn = exclusive().await;
    let (db, mut server, pass) = digging("db-locked-stop").await;
    let holder = hold_write_lock(&db).await;
    let start = Instant::now();
    let exit = server.terminate().await;
    let took = start.elapsed();
    let log = server.log();
    release(holder).await;
    let exit = exit.unwrap_or_else(|| panic!("no exit within 20 s of SIGTERM\n{log}"));
    assert!(exit.success(), "{exit:?}\n{log}");
    assert!(
        took < Duration::from_secs(20),
        "stopping took {took:?}\n{log}"
    );
    assert!(
        log.contains("did not take the last records in time"),
        "the log does not say what was lost\n{log}"
    );
    // The file is sound; the pass's end was not stored, and the next start's recovery
    // marks it aborted.
    let store = Store::open(&db).await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    assert_eq!(
        store
            .pass(excavator::protocol::PassId(pass))
            .await
            .unwrap()
            .unwrap()
            .outcome,
        None
    );
    assert_eq!(store.recover().await.unwrap().passes, 1);
    let p = store
        .pass(excavator::protocol::PassId(pass))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(p.outcome.as_deref(), Some("aborted"));
    assert_eq!(p.abort_reason.as_deref(), Some("restart"));
    store.close().await;
}
