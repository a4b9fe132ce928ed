//! Rerun recordings of the service (issue 10): `serve --rerun-save DIR` writes one `.rrd`
//! per trench; it downloads from the API, Rerun's own CLI (`rerun rrd verify`, from
//! PyPI's rerun-sdk of the same version) accepts it, and `rerun rrd print` lists the
//! entities a person looks for.

#![allow(clippy::unwrap_used)]

use std::process::Command;
use std::time::Duration;

use excavator_e2e::{Server, exclusive, scratch};
use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trench_recording_verifies_with_rerun_and_lists_its_entities() {
    if !test_support::oracle::require_program("rerun", "pip install rerun-sdk==0.36.3") {
        return;
    }
    let _turn = exclusive().await;
    let dir = scratch("rerun");
    let rrd_dir = dir.join("rrd");
    let server = Server::start(
        &dir.join("r.db"),
        // 10x: the recorder keeps up with every telemetry frame (faster, it skips
        // frames it falls behind on, by design).
        &[
            "--sim-speed",
            "10",
            "--rerun-save",
            rrd_dir.to_str().unwrap(),
        ],
    )
    .await
    .unwrap();
    server.reset().await;
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/commands/auto-trench",
            Some(json!({"length_m": 1.2, "max_passes_per_cut": 2})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    let id = body["trench_id"].as_i64().unwrap();
    server.wait_idle(Duration::from_secs(120)).await;
    let mut trench = Value::Null;
    for _ in 0..500 {
        trench = server
            .get(server.operator(), &format!("/api/v1/trenches/{id}"))
            .await
            .1;
        if trench["status"] != "running" && trench["recording"].is_string() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let url = trench["recording"]
        .as_str()
        .unwrap_or_else(|| panic!("no recording: {trench}"));
    assert_eq!(url, format!("/api/v1/trenches/{id}/recording.rrd"));
    // Wait for the recorder to close the file (the trench's end is its last message).
    tokio::time::sleep(Duration::from_millis(500)).await;
    let bytes = server
        .http
        .get(format!("{}{url}", server.base))
        .bearer_auth(server.operator())
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let rrd = dir.join("downloaded.rrd");
    std::fs::write(&rrd, &bytes).unwrap();
    let verify = Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(
        verify.status.success(),
        "rerun rrd verify: {}{}",
        String::from_utf8_lossy(&verify.stdout),
        String::from_utf8_lossy(&verify.stderr)
    );
    let print = Command::new("rerun")
        .args(["rrd", "print"])
        .arg(&rrd)
        .output()
        .unwrap();
    let listing = format!(
        "{}{}",
        String::from_utf8_lossy(&print.stdout),
        String::from_utf8_lossy(&print.stderr)
    );
    for entity in [
        "/arm",
        "/terrain",
        "/cut/desired",
        "/tip",
        "/joints/boom/command",
        "/joints/stick/dob",
        "/joints/bucket/ilc",
        "/joints/boom/limit_max",
        "/metrics/dxy_rms_m",
        "/events",
    ] {
        assert!(
            listing.contains(entity),
            "{entity} missing from `rerun rrd print`:\n{}",
            &listing[..listing.len().min(4000)]
        );
    }
    assert!(listing.contains("/passes/"), "no pass tip trace");
}
