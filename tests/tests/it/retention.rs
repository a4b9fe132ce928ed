//! Bounded storage (docs/operations.md "Storage and retention"): with a retention scaled
//! to seconds, many passes leave the database and the recordings under their bounds and
//! every pass's metrics in place; a disk near full raises `disk_low`, then refuses new
//! digging with 409 `disk_low` while an e-stop still latches, and allows it again once
//! there is room.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::time::{Duration, Instant};

use excavator::store::Store;
use excavator_e2e::{Server, Tmpfs, alarm, alone, exclusive, scratch};
use serde_json::json;
use test_support::wait::until;

const LONG: Duration = Duration::from_secs(120);

fn config(dir: &Path, text: &str) -> String {
    let path = dir.join("excavator.toml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

/// One pass, to its end; its id.
async fn dig_one(server: &Server) -> i64 {
    let id = server.dig_pass().await;
    let pass = server.pass_ended(LONG, id).await;
    assert_eq!(pass["outcome"], "completed", "{pass}");
    server.wait_idle(LONG).await;
    id
}

fn rrd_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.path().extension().is_some_and(|x| x == "rrd"))
        .map(|e| e.metadata().unwrap().len())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scaled_retention_bounds_samples_and_recordings_and_keeps_every_pass_s_metrics() {
    // Timing: the newest pass must still have its samples when it is looked at, within
    // the 3 s the scaled retention keeps them; another service digging beside this one
    // could push that look past them.
    let _alone = alone().await;
    let dir = scratch("retention-scaled");
    let db = dir.join("excavator.db");
    let recordings = dir.join("recordings");
    std::fs::create_dir_all(&recordings).unwrap();
    // Samples older than 3 s and recordings past 2 MB go, checked twice a second.
    let cfg = config(
        &dir,
        "[retention]\nsamples_days = 0.0000347\nrecordings_max_gb = 0.002\nevery_s = 0.5\n",
    );
    let server = Server::start(
        &db,
        &[
            "--sim-speed",
            "0",
            "--config",
            &cfg,
            "--rerun-save",
            recordings.to_str().unwrap(),
        ],
    )
    .await
    .unwrap();
    let store = Store::open(&db).await.unwrap();
    assert_eq!(
        store.auto_vacuum().await.unwrap(),
        2,
        "auto_vacuum INCREMENTAL"
    );
    server.reset().await;
    let mut passes = Vec::new();
    let started = Instant::now();
    while passes.len() < 12 || started.elapsed() < Duration::from_secs(6) {
        passes.push(dig_one(&server).await);
        assert!(passes.len() < 400, "the passes never took 6 s");
    }
    // The newest passes keep their samples; those past the retention lose them (the
    // housekeeper's next rounds), and their recordings go oldest first.
    let newest = *passes.last().unwrap();
    let oldest = passes[0];
    until(
        LONG,
        "the oldest pass's samples and the oldest recordings pruned",
        || async {
            let (code, _) = server
                .get(
                    server.operator(),
                    &format!("/api/v1/passes/{oldest}/samples.csv"),
                )
                .await;
            let m = server.metrics().await;
            if code == 404 && m.count("excavator_recordings_pruned_total", &[]) > 0.0 {
                Ok(())
            } else {
                Err(format!("samples.csv {code}; {}", m.text))
            }
        },
    )
    .await;
    let (code, _) = server
        .get(
            server.operator(),
            &format!("/api/v1/passes/{newest}/samples.csv"),
        )
        .await;
    assert_eq!(code, 200, "the newest pass lost its samples");
    // Every pass keeps its row and its metrics.
    for id in &passes {
        let (code, pass) = server
            .get(server.operator(), &format!("/api/v1/passes/{id}"))
            .await;
        assert_eq!(code, 200, "pass {id}: {pass}");
        assert!(pass["dxy_rms_m"].as_f64().is_some(), "pass {id}: {pass}");
        assert_eq!(pass["outcome"], "completed", "pass {id}: {pass}");
    }
    // The recordings: within their bound (the housekeeper rounds every 0.5 s, a pass's
    // file is about 0.7 MB: one more may have landed since its last round).
    until(LONG, "the recordings within 2 MB", || async {
        match rrd_bytes(&recordings) {
            n if n <= 2_000_000 => Ok(()),
            n => Err(format!("{n} bytes")),
        }
    })
    .await;
    // The database's file gave the pruned pages back: what it holds is about what the
    // kept samples need.
    let kept: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM pass_samples")
        .fetch_one(store.pool())
        .await
        .unwrap();
    let file_bytes = std::fs::metadata(&db).unwrap().len();
    let bound = 1_048_576 + kept as u64 * 200_000;
    assert!(
        (kept as usize) < passes.len() && file_bytes <= bound,
        "{} passes, {kept} with samples: the file is {file_bytes} bytes (bound {bound})",
        passes.len()
    );
    let m = server.metrics().await;
    for gauge in [
        "excavator_db_bytes",
        "excavator_recordings_bytes",
        "excavator_db_write_longest_seconds",
    ] {
        assert!(m.value(gauge, &[]).is_some(), "{gauge}: {}", m.text);
    }
    assert!(
        m.value("excavator_disk_free_ratio", &[("what", "database")])
            .is_some_and(|r| r > 0.0 && r <= 1.0),
        "{}",
        m.text
    );
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_disk_near_full_warns_then_refuses_new_digging_while_an_estop_still_latches() {
    let _turn = exclusive().await;
    let Some(mount) = Tmpfs::mount_for_test("retention-disk", "16m") else {
        return;
    };
    let db = mount.0.join("excavator.db");
    let log = scratch("retention-disk-log").join("serve.log");
    let cfg = config(
        &scratch("retention-disk-cfg"),
        "[retention]\nevery_s = 0.2\n",
    );
    let server = Server::start_logging(
        &excavator_e2e::binary(),
        &db,
        &log,
        &["--sim-speed", "0", "--config", &cfg],
    )
    .await
    .unwrap();
    server.reset().await;
    dig_one(&server).await;
    let free = |path: &Path| {
        let s = nix::sys::statvfs::statvfs(path).unwrap();
        let block = s.fragment_size() as u64;
        (
            s.blocks_available() as u64 * block,
            s.blocks() as u64 * block,
        )
    };
    // Leave `share` of the file system free, growing one filler file (never freeing
    // space on the way, which the disk watch would see).
    let filler = mount.0.join("filler");
    let leave = |share: f64| {
        use std::io::Write as _;
        let (available, total) = free(&mount.0);
        let keep = (share * total as f64) as u64;
        let write = available.saturating_sub(keep);
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&filler)
            .unwrap();
        file.write_all(&vec![0x5Au8; write as usize]).unwrap();
    };

    leave(0.06);
    let status = server
        .wait_for(LONG, "the disk_low alarm", |s| {
            alarm(s, "disk_low").is_some()
        })
        .await;
    let message = alarm(&status, "disk_low").unwrap()["message"].to_string();
    assert!(
        message.contains("the database uses"),
        "the alarm names what uses the space: {message}"
    );
    assert!(alarm(&status, "disk_floor").is_none(), "{status}");
    // Still above the floor: digging goes on.
    dig_one(&server).await;

    leave(0.01);
    server
        .wait_for(LONG, "the disk_floor alarm", |s| {
            alarm(s, "disk_floor").is_some()
        })
        .await;
    for (path, body) in [
        ("/api/v1/commands/auto-trench", json!({"length_m": 1.8})),
        ("/api/v1/commands/auto-cut", json!({})),
        ("/api/v1/commands/dig-pass", json!({})),
    ] {
        let (code, body) = server.post(server.operator(), path, Some(body)).await;
        assert_eq!(code, 409, "{path}: {body}");
        assert_eq!(body["error"]["reason"], "disk_low", "{path}: {body}");
    }
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/estop",
            Some(json!({"reason": "disk full drill"})),
        )
        .await;
    assert!(
        (200..300).contains(&code),
        "an e-stop on a full disk: {code} {body}"
    );
    server
        .wait_for(LONG, "latched", |s| s["state"] == "estopped")
        .await;

    // Room again: both alarms clear and digging is allowed.
    std::fs::remove_file(&filler).unwrap();
    server
        .wait_for(LONG, "the disk alarms cleared", |s| {
            alarm(s, "disk_low").is_none() && alarm(s, "disk_floor").is_none()
        })
        .await;
    server.reset().await;
    dig_one(&server).await;
    let cleared = server.events("alarm_cleared").await;
    assert!(
        cleared.iter().any(|e| e["code"] == "disk_floor"),
        "{cleared:?}"
    );
}

/// With a site database that has not taken the history (here: one that never answers),
/// the retention deletes no sample of a pass still waiting in the outbox, and says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn samples_the_site_database_has_not_taken_are_never_pruned() {
    let _turn = exclusive().await;
    let dir = scratch("retention-outbox");
    let db = dir.join("excavator.db");
    // Samples older than 1 s would go, checked five times a second.
    let cfg = config(
        &dir,
        "[retention]\nsamples_days = 0.0000116\nevery_s = 0.2\n",
    );
    // Nothing listens on port 9 (discard): the site stays unreachable.
    let server = Server::start(
        &db,
        &[
            "--sim-speed",
            "0",
            "--config",
            &cfg,
            "--site-db",
            "postgres://excavator@127.0.0.1:9/site",
        ],
    )
    .await
    .unwrap();
    server.reset().await;
    let first = dig_one(&server).await;
    dig_one(&server).await;
    // Past the retention, and the housekeeper has looked (it says what it holds).
    until(
        LONG,
        "the retention saying it holds unreplicated samples",
        || async {
            let log = server.log();
            if log.contains("kept until the site database has their passes") {
                Ok(())
            } else {
                Err(log)
            }
        },
    )
    .await;
    let (code, _) = server
        .get(
            server.operator(),
            &format!("/api/v1/passes/{first}/samples.csv"),
        )
        .await;
    assert_eq!(code, 200, "an unreplicated pass lost its samples");
    let m = server.metrics().await;
    assert_eq!(
        m.count("excavator_samples_pruned_total", &[]),
        0.0,
        "{}",
        m.text
    );
}
