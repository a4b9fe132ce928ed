//! `excavator serve` end to end: the real binary on port 0, the simulated
//! machine at `--sim-speed 0`, driven as an operator, a site manager and a script
//! would drive it.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use excavator_e2e::{Server, cli_json, close_frame, exclusive, scratch};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const LONG: Duration = Duration::from_secs(240);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trench_through_the_service_digs_like_the_lockstep_simulation() {
    let _turn = exclusive().await;
    let dir = scratch("trench");
    let server = Server::start(&dir.join("t.db"), &["--sim-seed", "3"])
        .await
        .unwrap();
    server.reset().await;
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/commands/auto-trench",
            Some(json!({"controller": "p-ilc"})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    let id = body["trench_id"].as_i64().unwrap();
    assert_eq!(body["cuts"], 4);
    let s = server
        .wait_for(LONG, "the trench to finish", |s| s["state"] == "idle")
        .await;
    assert!(s["active"].is_null());
    // Three trams of 0.9 m back, exactly.
    assert!(
        (s["position_m"].as_f64().unwrap() + 2.7).abs() < 1e-9,
        "{s}"
    );
    // The history follows the live state (the writer is asynchronous).
    let t = server.trench_ended(LONG, id).await;
    assert_eq!(t["status"], "completed", "{t}");
    let cuts = t["cuts"].as_array().unwrap();
    assert_eq!(cuts.len(), 4);
    for cut in cuts {
        let passes = cut["passes"].as_array().unwrap();
        let last = passes.last().unwrap();
        // Every cut ends under 5 cm, or its outcome says it hit the pass limit.
        match cut["status"].as_str().unwrap() {
            "reached_target" => assert!(last["dxy_rms_m"].as_f64().unwrap() < 0.05, "{cut}"),
            "pass_limit" => assert_eq!(passes.len(), 12),
            other => panic!("cut ended {other}: {cut}"),
        }
        // The ILC is reset at each cut: its first pass only.
        for (k, p) in passes.iter().enumerate() {
            assert_eq!(p["ilc_reset"], k == 0, "{p}");
            assert_eq!(p["outcome"], "completed");
            assert_eq!(p["index"], k + 1);
        }
        assert_eq!(cut["final_dxy_rms_m"], last["dxy_rms_m"]);
    }
    // The same trench in lockstep on the same seed.
    let sim = cli_json(&[
        "sim",
        "--trench",
        "--controller",
        "p-ilc",
        "--seed",
        "3",
        "--json",
    ]);
    let sim_cuts = sim["cuts"].as_array().unwrap();
    let mut report = Vec::new();
    for (c, s) in cuts.iter().zip(sim_cuts) {
        let ours = c["passes"].as_array().unwrap().len() as i64;
        let theirs = s["passes"].as_i64().unwrap();
        report.push(format!(
            "cut {}: {ours} vs {theirs} passes, final {:.4} vs {:.4} m",
            c["index"],
            c["final_dxy_rms_m"].as_f64().unwrap(),
            s["final_dxy_rms_m"].as_f64().unwrap()
        ));
        assert!((ours - theirs).abs() <= 3, "{report:?}");
    }
    eprintln!(
        "service vs sim --trench (seed 3, p-ilc):\n  {}",
        report.join("\n  ")
    );
    // The samples of a pass download as CSV.
    let pass_id = cuts[0]["passes"][0]["id"].as_i64().unwrap();
    let (code, csv) = server
        .get(
            server.operator(),
            &format!("/api/v1/passes/{pass_id}/samples.csv"),
        )
        .await;
    assert_eq!(code, 200);
    let csv = csv.as_str().unwrap();
    let header = csv.lines().next().unwrap();
    assert!(
        header.starts_with(
            "t_s,boom_reference_rad,boom_measured_rad,boom_command_ma,boom_dob_ma,boom_ilc_ma"
        ),
        "{header}"
    );
    assert!(csv.lines().count() > 1000);
    let (_, list) = server.get(server.operator(), "/api/v1/trenches").await;
    assert_eq!(list[0]["id"], id);
    assert_eq!(list[0]["cuts"], 4);
    // Any reader (the site manager reviewing history) pages back through every pass, two at a time, newest first.
    let stored: usize = cuts
        .iter()
        .map(|c| c["passes"].as_array().unwrap().len())
        .sum();
    let mut paged = Vec::new();
    let mut before = String::new();
    loop {
        let (code, page) = server
            .get(
                server.operator(),
                &format!("/api/v1/passes?limit=2{before}"),
            )
            .await;
        assert_eq!(code, 200, "{page}");
        let page = page.as_array().unwrap();
        paged.extend(page.iter().map(|p| p["id"].as_i64().unwrap()));
        match page.last() {
            Some(last) if page.len() == 2 => before = format!("&before={}", last["id"]),
            _ => break,
        }
        assert!(paged.len() <= stored, "paging does not end: {paged:?}");
    }
    assert_eq!(paged.len(), stored, "{paged:?}");
    assert!(paged.windows(2).all(|w| w[0] > w[1]), "{paged:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_mid_pass_latches_within_two_ticks_and_refuses_commands_until_reset() {
    let _turn = exclusive().await;
    let dir = scratch("estop");
    let server = Server::start(&dir.join("e.db"), &["--sim-speed", "5"])
        .await
        .unwrap();
    let viewer = server.create_token("viewer", "site visitor");
    // Latched at start-up: commands are refused with the reason.
    let (code, body) = server.ask_dig_pass(json!({})).await;
    assert_eq!(code, 409, "{body}");
    assert_eq!(body["error"]["code"], "conflict");
    // For programs, why: the machine is latched.
    assert_eq!(body["error"]["reason"], "latched", "{body}");
    assert!(
        body["error"]["message"].as_str().unwrap().contains("reset"),
        "{body}"
    );
    server.reset().await;
    // Into the pass: half a second of machine time.
    let pass_id = server
        .digging_with(json!({"controller": "p"}), LONG, 50)
        .await;
    // A viewer may press it.
    let (code, body) = server
        .post(
            &viewer,
            "/api/v1/estop",
            Some(json!({"reason": "person in the swing area"})),
        )
        .await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["latched"], true);
    let s = server
        .wait_for(LONG, "estopped", |s| s["state"] == "estopped")
        .await;
    assert_eq!(s["estop"]["latched"], true);
    // The event carries the latency in ticks.
    let e = server.wait_event(LONG, "estop", |_| true).await;
    assert_eq!(e["source"], "api");
    // It belongs to the pass it stopped, whichever reached the supervisor first:
    // the command or the loop's report of the latch.
    assert_eq!(e["pass_id"], pass_id, "{e}");
    let latency = e["latency_ticks"].as_u64().expect("the latency in ticks");
    assert!(latency <= 2, "e-stop took {latency} ticks");
    // Nothing is accepted until an operator resets; the pass is aborted.
    let (code, _) = server.ask_dig_pass(json!({})).await;
    assert_eq!(code, 409);
    let (code, _) = server.post(&viewer, "/api/v1/estop/reset", None).await;
    assert_eq!(code, 403, "a viewer may not reset");
    let pass = server.pass_ended(LONG, pass_id).await;
    assert_eq!(pass["outcome"], "aborted", "{pass}");
    assert_eq!(pass["abort_reason"], "estop");
    server.reset().await;
    // The reset never resumes the pass: a second of machine time later, nothing runs.
    server.ticks_past(LONG, 100).await;
    let s = server.status().await;
    assert_eq!(s["state"], "idle");
    assert!(s["active"].is_null());
    // The reset's event says who reset, as the e-stop's says who pressed it.
    let reset = server
        .wait_event(LONG, "reset", |e| e["by"] == "first operator")
        .await;
    assert_eq!(reset["role"], "operator", "{reset}");
    assert!(
        reset["peer"]
            .as_str()
            .is_some_and(|p| p.starts_with("127.0.0.1")),
        "{reset}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_mid_pass_leaves_a_sound_database_and_a_latched_machine() {
    let _turn = exclusive().await;
    let dir = scratch("service-kill9");
    let db = dir.join("k.db");
    let mut server = Server::start(&db, &["--sim-speed", "20"]).await.unwrap();
    let token = server.operator().to_owned();
    server.reset().await;
    let (code, body) = server
        .post(
            &token,
            "/api/v1/commands/auto-cut",
            Some(json!({"max_passes": 5})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    let cut_id = body["cut_id"].as_i64().unwrap();
    // Wait for the second pass (the first is acknowledged by then).
    server
        .wait_for(LONG, "pass 2", |s| {
            s["active"]["pass_index"].as_u64() == Some(2)
        })
        .await;
    // What the API acknowledges as finished (the writer commits a moment after the
    // live state moves on), and the pass running when the kill lands: the kill waits
    // until the API shows both, so that it falls mid-pass (not between two passes).
    let what = "a pass acknowledged and one running before the kill";
    let (finished, running) = test_support::wait::until(LONG, what, || async {
        let (_, before) = server.get(&token, &format!("/api/v1/cuts/{cut_id}")).await;
        let passes = before["passes"].as_array().unwrap();
        let finished: Vec<i64> = passes
            .iter()
            .filter(|p| p["outcome"] == "completed")
            .map(|p| p["id"].as_i64().unwrap())
            .collect();
        let running = passes
            .iter()
            .find(|p| p["outcome"].is_null())
            .and_then(|p| p["id"].as_i64());
        match running {
            Some(running) if !finished.is_empty() => Ok((finished, running)),
            _ => Err(before),
        }
    })
    .await;
    let killed_at = time::OffsetDateTime::now_utc();
    server.kill9().await;
    // The machine stays off for a few seconds, as after a real power loss: a pass
    // ended at the restart's time would then be seconds late. (A sleep that is the
    // scenario, not a synchronisation: the outage's length.)
    let off = Duration::from_secs(3);
    tokio::time::sleep(off).await;

    let mut server = Server::start(&db, &[]).await.unwrap();
    server.token = Some(token.clone());
    let s = server.status().await;
    assert_eq!(s["state"], "estopped", "the machine starts latched: {s}");
    let (_, cut) = server.get(&token, &format!("/api/v1/cuts/{cut_id}")).await;
    assert_eq!(cut["status"], "aborted");
    assert_eq!(cut["abort_reason"], "restart");
    let passes = cut["passes"].as_array().unwrap();
    for id in &finished {
        let p = passes.iter().find(|p| p["id"] == *id).unwrap();
        assert_eq!(
            p["outcome"], "completed",
            "an acknowledged pass is kept: {p}"
        );
    }
    let interrupted = passes.iter().find(|p| p["id"] == running).unwrap();
    assert_eq!(interrupted["outcome"], "aborted");
    assert_eq!(interrupted["abort_reason"], "restart");
    // It ended when it stopped (its last heartbeat, at most a second before the
    // kill), not when the service came back; the cut with it.
    let at = |v: &Value, field: &str| {
        let text = v[field]
            .as_str()
            .unwrap_or_else(|| panic!("no {field}: {v}"));
        time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc3339)
            .unwrap_or_else(|e| panic!("{field} {text}: {e}"))
    };
    let finished_at = at(interrupted, "finished_at");
    assert!(
        finished_at >= at(interrupted, "started_at")
            && finished_at <= killed_at + Duration::from_millis(200)
            && killed_at - finished_at <= Duration::from_millis(1500),
        "the interrupted pass's finished_at {finished_at} is not its last heartbeat before the kill at {killed_at}: {interrupted}"
    );
    let cut_finished_at = at(&cut, "finished_at");
    assert!(
        cut_finished_at <= killed_at + Duration::from_millis(200),
        "the interrupted cut's finished_at {cut_finished_at} is after the kill at {killed_at}: {cut}"
    );
    let (_, events) = server.get(&token, "/api/v1/events?kind=restart").await;
    assert_eq!(events.as_array().unwrap().len(), 1);
    server.terminate().await;
    // The file is sound.
    let store = excavator::store::Store::open(&db).await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_pass_records_it_aborted_for_shutdown() {
    let _turn = exclusive().await;
    let dir = scratch("sigterm");
    let db = dir.join("s.db");
    let mut server = Server::start(&db, &["--sim-speed", "5"]).await.unwrap();
    let token = server.operator().to_owned();
    server.reset().await;
    let (code, body) = server.post(&token, "/api/v1/commands/dig-pass", None).await;
    assert_eq!(code, 202, "{body}");
    let pass_id = body["pass_id"].as_i64().unwrap();
    server
        .wait_for(LONG, "digging", |s| s["state"] == "digging")
        .await;
    let status = server
        .terminate()
        .await
        .expect("the service exits on SIGTERM");
    assert!(status.success(), "{status:?}\n{}", server.log());
    let store = excavator::store::Store::open(&db).await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    let pass = store
        .pass(excavator::protocol::PassId(pass_id))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(pass.outcome.as_deref(), Some("aborted"));
    assert_eq!(pass.abort_reason.as_deref(), Some("shutdown"));
    // The shutdown's stop is no e-stop: a site manager's history counts none.
    let events = store.events(None, 500, None).await.unwrap();
    let kinds: Vec<&str> = events.iter().map(|e| e.kind.as_str()).collect();
    assert!(kinds.contains(&"shutdown"), "{kinds:?}");
    assert!(!kinds.contains(&"estop"), "{kinds:?}");
    assert!(
        events.iter().all(|e| !e.message.contains("e-stop from")),
        "{events:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_tokens_and_bad_requests() {
    let _turn = exclusive().await;
    let dir = scratch("roles");
    let server = Server::start(&dir.join("r.db"), &["--sim-speed", "1"])
        .await
        .unwrap();
    let operator = server.operator().to_owned();
    let viewer = server.create_token("viewer", "viewer");
    let manager = server.create_token("manager", "manager");
    // No token, a wrong one, a revoked one: 401.
    let r = server
        .http
        .get(format!("{}/api/v1/status", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "unauthorized");
    assert_eq!(server.get("exc_0000", "/api/v1/status").await.0, 401);
    assert_eq!(server.get("Basic abc", "/api/v1/status").await.0, 401);
    assert_eq!(
        server
            .post("exc_forged", "/api/v1/commands/dig-pass", None)
            .await
            .0,
        401
    );
    let doomed = server.create_token("viewer", "doomed");
    assert_eq!(server.get(&doomed, "/api/v1/status").await.0, 200);
    let (_, tokens) = server.get(&manager, "/api/v1/tokens").await;
    let doomed_id = tokens
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "doomed")
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    // A stream the doomed token holds open.
    let mut watching = server.open_stream(&doomed).await.unwrap();
    let r = server
        .http
        .delete(format!("{}/api/v1/tokens/{doomed_id}", server.base))
        .bearer_auth(&manager)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(server.get(&doomed, "/api/v1/status").await.0, 401);
    // Its open stream is closed too, saying why.
    let frame = close_frame(&mut watching, Duration::from_secs(10)).await;
    assert_eq!(u16::from(frame.code), 1008);
    assert_eq!(frame.reason.as_str(), "the access token was revoked");
    // The role matrix.
    for (token, role) in [
        (&viewer, "viewer"),
        (&operator, "operator"),
        (&manager, "manager"),
    ] {
        assert_eq!(server.get(token, "/api/v1/status").await.0, 200, "{role}");
        let (code, me) = server.get(token, "/api/v1/whoami").await;
        assert_eq!(code, 200, "{role}");
        assert_eq!(me["role"], role, "{me}");
        if role != "operator" {
            assert_eq!(me["name"], role, "created with the role as its name: {me}");
        }
        assert_eq!(server.get(token, "/api/v1/trenches").await.0, 200, "{role}");
        let (code, body) = server
            .post(token, "/api/v1/commands/auto-cut", Some(json!({})))
            .await;
        if role == "viewer" {
            assert_eq!(code, 403, "{role}: {body}");
            assert_eq!(body["error"]["code"], "forbidden");
        } else {
            assert_eq!(
                code, 409,
                "{role}: latched, so refused by the state: {body}"
            );
        }
        let (code, _) = server.get(token, "/api/v1/tokens").await;
        assert_eq!(code, if role == "manager" { 200 } else { 403 }, "{role}");
        let (code, _) = server.post(token, "/api/v1/estop", None).await;
        assert_eq!(code, 200, "{role} may e-stop");
    }
    let (code, created) = server
        .post(
            &manager,
            "/api/v1/tokens",
            Some(json!({"name": "night shift", "role": "operator"})),
        )
        .await;
    assert_eq!(code, 201, "{created}");
    assert!(created["token"].as_str().unwrap().starts_with("exc_"));
    let (code, _) = server
        .post(
            &operator,
            "/api/v1/tokens",
            Some(json!({"name": "x", "role": "manager"})),
        )
        .await;
    assert_eq!(code, 403);
    // Bad bodies: every one a 4xx with the JSON error.
    let cases: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        (
            "/api/v1/commands/dig-pass",
            "application/json",
            b"{not json".to_vec(),
            400,
            "malformed_body",
        ),
        (
            "/api/v1/commands/dig-pass",
            "application/json",
            br#"{"controller": "p", "speed": 3}"#.to_vec(),
            422,
            "invalid_body",
        ),
        (
            "/api/v1/commands/dig-pass",
            "application/json",
            br#"{"controller": "pid"}"#.to_vec(),
            422,
            "invalid_body",
        ),
        (
            "/api/v1/commands/auto-cut",
            "application/json",
            br#"{"rms_target_m": -1}"#.to_vec(),
            422,
            "invalid_body",
        ),
        (
            "/api/v1/commands/auto-cut",
            "application/json",
            br#"{"max_passes": 0}"#.to_vec(),
            422,
            "invalid_body",
        ),
        (
            "/api/v1/commands/auto-trench",
            "application/json",
            br#"{"length_m": 1000}"#.to_vec(),
            422,
            "invalid_body",
        ),
        (
            "/api/v1/commands/auto-trench",
            "application/json",
            br#"{"tram_m": "far"}"#.to_vec(),
            422,
            "invalid_body",
        ),
        (
            "/api/v1/commands/dig-pass",
            "text/plain",
            b"hello".to_vec(),
            415,
            "unsupported_media_type",
        ),
        (
            "/api/v1/commands/dig-pass",
            "application/json",
            vec![b' '; 64 * 1024],
            413,
            "payload_too_large",
        ),
        (
            "/api/v1/estop",
            "application/json",
            br#"{"why": "x"}"#.to_vec(),
            422,
            "invalid_body",
        ),
    ];
    for (path, ct, body, status, code) in cases {
        let (got, err) = server.post_raw(&operator, path, ct, body).await;
        assert_eq!(got, status, "{path} {ct}: {err}");
        assert_eq!(err["error"]["code"], code, "{path}: {err}");
        assert!(
            err["error"]["message"]
                .as_str()
                .is_some_and(|m| !m.is_empty())
        );
    }
    // A malformed e-stop still stops, and says so.
    assert_eq!(server.status().await["state"], "estopped");
    let (_, err) = server
        .post_raw(
            &operator,
            "/api/v1/estop",
            "application/json",
            br#"{"why": "x"}"#.to_vec(),
        )
        .await;
    let message = err["error"]["message"].as_str().unwrap_or_default();
    assert!(
        message.starts_with("the e-stop was applied, but its body was refused"),
        "{err}"
    );
    // A trench the machine would not dig as asked is refused, saying why.
    for (body, says) in [
        (
            json!({"length_m": 0.5}),
            "a trench is at least one cut long: length_m = 0.5 m is shorter than the cut's 1.2 m",
        ),
        (
            json!({"length_m": 9, "tram_m": 0.06}),
            "makes 131 cuts, at most 100: tram_m must be at least 0.079 m for this length",
        ),
    ] {
        let (code, err) = server
            .post(
                &operator,
                "/api/v1/commands/auto-trench",
                Some(body.clone()),
            )
            .await;
        assert_eq!(code, 422, "{body}: {err}");
        let message = err["error"]["message"].as_str().unwrap_or_default();
        assert!(message.contains(says), "{body}: {err}");
    }
    assert_eq!(
        server.get(&operator, "/api/v1/trenches?limit=0").await.0,
        400
    );
    assert_eq!(server.get(&operator, "/api/v1/trenches/999").await.0, 404);
    assert_eq!(server.get(&operator, "/api/v1/passes/abc").await.0, 400);
    // Every command, refused ones too, is audited with who and from where. The writer
    // stores the rows after the answers (a commit can take tens of milliseconds on a
    // slow disk), so the log is read until the last command's row is in it.
    assert_eq!(server.get(&operator, "/api/v1/audit").await.0, 403);
    let what = "the last command's audit row";
    let audit = test_support::wait::until(Duration::from_secs(10), what, || async {
        let (code, audit) = server.get(&manager, "/api/v1/audit?limit=500").await;
        assert_eq!(code, 200, "{audit}");
        let rows = audit.as_array().unwrap().clone();
        let last_in = rows
            .iter()
            .any(|a| a["route"] == "/api/v1/commands/auto-trench" && a["status"] == 422);
        if last_in { Ok(rows) } else { Err(audit) }
    })
    .await;
    assert!(
        audit.iter().any(|a| a["token_name"] == "viewer"
            && a["role"] == "viewer"
            && a["route"] == "/api/v1/commands/auto-cut"
            && a["status"] == 403),
        "{audit:?}"
    );
    assert!(
        audit.iter().any(|a| a["token_name"] == "first operator"
            && a["status"] == 409
            && a["message"].as_str().is_some_and(|m| m.contains("reset"))),
        "{audit:?}"
    );
    assert!(
        audit
            .iter()
            .any(|a| a["token_name"].is_null() && a["status"] == 401)
    );
    assert!(audit.iter().filter(|a| a["method"] != "CLI").all(|a| {
        a["peer"]
            .as_str()
            .is_some_and(|p| p.starts_with("127.0.0.1"))
    }));
    // Which token was revoked: the request's own path beside its route's pattern.
    let doomed_path = format!("/api/v1/tokens/{doomed_id}");
    assert!(
        audit.iter().any(|a| a["method"] == "DELETE"
            && a["route"] == "/api/v1/tokens/{id}"
            && a["path"] == doomed_path.as_str()
            && a["status"] == 204),
        "{audit:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_dig_pass_requests_at_once_one_runs_one_is_refused() {
    let _turn = exclusive().await;
    let dir = scratch("race");
    let server = Server::start(&dir.join("d.db"), &["--sim-speed", "5"])
        .await
        .unwrap();
    server.reset().await;
    let a = server.post(
        server.operator(),
        "/api/v1/commands/dig-pass",
        Some(json!({"controller": "p-dob"})),
    );
    let b = server.post(
        server.operator(),
        "/api/v1/commands/dig-pass",
        Some(json!({"controller": "p-ilc"})),
    );
    let ((ca, ba), (cb, bb)) = tokio::join!(a, b);
    let mut codes = [ca, cb];
    codes.sort_unstable();
    assert_eq!(codes, [202, 409], "{ba} {bb}");
    let refused = if ca == 409 { ba } else { bb };
    assert_eq!(refused["error"]["reason"], "busy", "{refused}");
    assert!(
        refused["error"]["message"]
            .as_str()
            .unwrap()
            .contains("busy"),
        "{refused}"
    );
    server
        .post(server.operator(), "/api/v1/commands/abort", None)
        .await;
    server.wait_idle(LONG).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stream_delivers_telemetry_events_and_finished_passes() {
    let _turn = exclusive().await;
    let dir = scratch("stream");
    // 10x: 250 telemetry messages a second, which a client keeps up with on a busy
    // machine (as fast as possible it would be dropped as slow, as designed).
    let server = Server::start(&dir.join("w.db"), &["--sim-speed", "10"])
        .await
        .unwrap();
    let url = format!("ws://{}/api/v1/stream", server.addr);
    // A foreign Origin is refused; no token is refused.
    let mut req = url.as_str().into_client_request().unwrap();
    req.headers_mut().insert(
        "authorization",
        format!("Bearer {}", server.operator()).parse().unwrap(),
    );
    req.headers_mut()
        .insert("origin", "http://evil.example".parse().unwrap());
    assert!(tokio_tungstenite::connect_async(req).await.is_err());
    assert!(
        tokio_tungstenite::connect_async(url.as_str())
            .await
            .is_err()
    );
    // The browser form: ?token=, and the service's own Origin.
    let mut req = format!("{url}?token={}", server.operator())
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("origin", format!("http://{}", server.addr).parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    let first: Value =
        serde_json::from_str(ws.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(first["type"], "state");
    assert_eq!(first["state"], "estopped");
    let (code, scene) = server.get(server.operator(), "/api/v1/scene").await;
    assert_eq!(code, 200);
    assert!(
        scene["scene"]["cut_desired_m"].as_array().unwrap().len() > 100,
        "{scene}"
    );
    assert!(scene["terrain"]["points_m"].as_array().unwrap().len() > 100);
    server.reset().await;
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/commands/dig-pass",
            Some(json!({"controller": "p-dob-ilc"})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    let mut telemetry_times = Vec::new();
    let mut kinds = std::collections::BTreeSet::new();
    let mut finished = None;
    let deadline = tokio::time::Instant::now() + LONG;
    while finished.is_none() {
        let msg = tokio::time::timeout_at(deadline, ws.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        let Ok(text) = msg.to_text() else { continue };
        let v: Value = serde_json::from_str(text).unwrap();
        let kind = v["type"].as_str().unwrap().to_owned();
        if kind == "telemetry" && v["loop_state"] == "running" {
            telemetry_times.push(v["time_s"].as_f64().unwrap());
            assert_eq!(v["joints"].as_array().unwrap().len(), 3);
            for key in [
                "reference_rad",
                "measured_rad",
                "command_ma",
                "dob_ma",
                "ilc_ma",
            ] {
                assert!(v["joints"][0][key].is_number(), "{key}: {v}");
            }
            assert!(v["tip_m"][0].is_number());
            assert_eq!(v["arm_m"].as_array().unwrap().len(), 4);
        }
        if kind == "pass_finished" {
            finished = Some(v.clone());
        }
        kinds.insert(kind);
    }
    let finished = finished.unwrap();
    assert_eq!(finished["pass"]["id"], body["pass_id"]);
    assert_eq!(finished["pass"]["stored"], true);
    assert!(finished["pass"]["dxy_rms_m"].is_number());
    for k in [
        "state",
        "event",
        "pass_started",
        "telemetry",
        "pass_finished",
    ] {
        assert!(kinds.contains(k), "no {k} message: {kinds:?}");
    }
    // At least 10 Hz of machine time while the arm moves.
    assert!(telemetry_times.len() > 100);
    let worst_gap = telemetry_times
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(0.0, f64::max);
    assert!(worst_gap <= 0.1 + 1e-9, "telemetry gap {worst_gap} s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stream_takes_at_most_its_configured_clients_and_frees_a_place_on_close() {
    let _turn = exclusive().await;
    let dir = scratch("stream-cap");
    let server = Server::start(&dir.join("c.db"), &["--max-stream-clients", "2"])
        .await
        .unwrap();
    let connect = || {
        let mut req = format!("ws://{}/api/v1/stream", server.addr)
            .into_client_request()
            .unwrap();
        req.headers_mut().insert(
            "authorization",
            format!("Bearer {}", server.operator()).parse().unwrap(),
        );
        tokio_tungstenite::connect_async(req)
    };
    // Connects once a place is free: a closed client's place frees within a moment.
    // Each attempt refused meanwhile is one more refusal the service counts.
    let refused_retries = std::sync::atomic::AtomicU32::new(0);
    let connect_when_free = async || {
        let what = "a place freed";
        test_support::wait::until(Duration::from_secs(10), what, || async {
            connect().await.map(|(ws, _)| ws).inspect_err(|e| {
                if let tokio_tungstenite::tungstenite::Error::Http(r) = e
                    && r.status().as_u16() == 503
                {
                    refused_retries.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            })
        })
        .await
    };
    let (mut first, _) = connect().await.unwrap();
    let (_second, _) = connect().await.unwrap();
    // The third is refused with the JSON error, saying why.
    let refused = connect().await.unwrap_err();
    let tokio_tungstenite::tungstenite::Error::Http(response) = refused else {
        panic!("expected an HTTP refusal, got {refused:?}");
    };
    assert_eq!(response.status().as_u16(), 503);
    let body: Value = serde_json::from_slice(response.body().as_deref().unwrap()).unwrap();
    assert_eq!(body["error"]["code"], "unavailable", "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("2 clients"),
        "{body}"
    );
    // Those connected are unaffected.
    let hello: Value =
        serde_json::from_str(first.next().await.unwrap().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(hello["type"], "state");
    // A client that leaves frees its place.
    first.close(None).await.unwrap();
    drop(first);
    let third = connect_when_free().await;
    let m = server.metrics().await;
    assert_eq!(m.value("excavator_ws_clients", &[]), Some(2.0));
    let retries = f64::from(refused_retries.load(std::sync::atomic::Ordering::Relaxed));
    assert_eq!(
        m.value("excavator_ws_refused_clients_total", &[]),
        Some(1.0 + retries),
        "the third client, and the {retries} attempts refused while the place was not yet free"
    );
    // A client sending more than a heartbeat's worth (here 64 KiB) loses its stream
    // instead of making the service buffer it; the place it held is freed.
    drop(third);
    let mut big = connect_when_free().await;
    big.send(tokio_tungstenite::tungstenite::Message::text(
        "x".repeat(64 * 1024),
    ))
    .await
    .unwrap();
    let closed = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match big.next().await {
                None | Some(Err(_)) => break,
                Some(Ok(tokio_tungstenite::tungstenite::Message::Close(_))) => break,
                Some(Ok(_)) => {}
            }
        }
    })
    .await;
    assert!(closed.is_ok(), "a 64 KiB message did not close the stream");
    // With the second client still on, a new one gets the place the big one held.
    let _fourth = connect_when_free().await;
    // A cap out of range is refused at start.
    let out = std::process::Command::new(excavator_e2e::binary())
        .args(["serve", "--max-stream-clients", "0", "--db"])
        .arg(dir.join("d.db"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("max_stream_clients must be between 1 and"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Digs one P pass on seed 1 and returns the stored pass.
async fn one_stored_pass(server: &Server) -> Value {
    server.reset().await;
    let (code, body) = server
        .post(
            server.operator(),
            "/api/v1/commands/dig-pass",
            Some(json!({"controller": "p"})),
        )
        .await;
    assert_eq!(code, 202, "{body}");
    server
        .pass_ended(LONG, body["pass_id"].as_i64().unwrap())
        .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_runs_the_machine_profile_it_was_given_and_stores_it_with_every_pass() {
    let _turn = exclusive().await;
    let dir = scratch("service-profile");
    let tuned = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy/machines/pc05-sim.toml")
        .canonicalize()
        .unwrap();
    let tuned = tuned.to_str().unwrap();

    // The default on the simulated machine: its tuned profile, built in.
    let server = Server::start(&dir.join("tuned.db"), &[]).await.unwrap();
    let built_in = server.status().await["machine"]["profile"].clone();
    assert_eq!(built_in["name"], "pc05-sim", "{built_in}");
    assert!(
        built_in["machine"].as_str().unwrap().contains("PC05-7"),
        "{built_in}"
    );
    let pass = one_stored_pass(&server).await;
    assert_eq!(pass["machine_profile"], "pc05-sim", "{pass}");
    drop(server);

    // The thesis's tables: shown, stored, and what the controller ran with (the same
    // pass on the same soil digs differently).
    let server = Server::start(&dir.join("thesis.db"), &["--machine", "thesis"])
        .await
        .unwrap();
    let profile = server.status().await["machine"]["profile"].clone();
    assert_eq!(profile["name"], "thesis", "{profile}");
    assert!(
        profile["source"].as_str().unwrap().contains("thesis"),
        "{profile}"
    );
    let thesis = one_stored_pass(&server).await;
    assert_eq!(thesis["machine_profile"], "thesis", "{thesis}");
    let (t, p) = (
        thesis["dxy_rms_m"].as_f64().unwrap(),
        pass["dxy_rms_m"].as_f64().unwrap(),
    );
    assert!(
        (t - p).abs() > 1e-4,
        "the tuned gains changed nothing: d_xy {t} and {p}"
    );
    drop(server);

    // The shipped file is the built-in profile.
    let server = Server::start(&dir.join("file.db"), &["--machine", tuned])
        .await
        .unwrap();
    let profile = server.status().await["machine"]["profile"].clone();
    assert_eq!(profile["name"], tuned, "{profile}");
    for field in ["machine", "date", "source"] {
        assert_eq!(profile[field], built_in[field], "{field}: {profile}");
    }
    let from_file = one_stored_pass(&server).await;
    assert_eq!(from_file["machine_profile"], tuned, "{from_file}");
    drop(server);

    // An incomplete profile is refused at start, naming what is missing; so is an
    // unknown name.
    let text = std::fs::read_to_string(tuned).unwrap();
    let broken = dir.join("broken.toml");
    std::fs::write(
        &broken,
        text.replace("[q_filter]\norder = 2\n", "[q_filter]\n"),
    )
    .unwrap();
    for (machine, says) in [
        (broken.to_str().unwrap(), "order"),
        ("pc05", "unknown machine profile"),
    ] {
        let out = std::process::Command::new(excavator_e2e::binary())
            .args([
                "serve",
                "--listen",
                "127.0.0.1:0",
                "--machine",
                machine,
                "--db",
            ])
            .arg(dir.join("refused.db"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{machine}: {stderr}");
        assert!(stderr.contains(says), "{machine}: {stderr}");
    }
    assert!(
        !dir.join("refused.db").exists(),
        "a refused start touched the disk"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_lists_every_route() {
    let _turn = exclusive().await;
    let dir = scratch("openapi");
    let server = Server::start(&dir.join("o.db"), &["--sim-speed", "1"])
        .await
        .unwrap();
    let doc: Value = server
        .http
        .get(format!("{}/api/openapi.json", server.base))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    let paths = doc["paths"].as_object().unwrap();
    let expected = [
        ("/healthz", "get"),
        ("/api/openapi.json", "get"),
        ("/api/v1/status", "get"),
        ("/api/v1/whoami", "get"),
        ("/api/v1/config", "get"),
        ("/api/v1/scene", "get"),
        ("/api/v1/commands/dig-pass", "post"),
        ("/api/v1/commands/auto-cut", "post"),
        ("/api/v1/commands/auto-trench", "post"),
        ("/api/v1/commands/tram", "post"),
        ("/api/v1/commands/stop", "post"),
        ("/api/v1/commands/abort", "post"),
        ("/api/v1/commands/resume", "post"),
        ("/api/v1/estop", "post"),
        ("/api/v1/estop/reset", "post"),
        ("/api/v1/trenches", "get"),
        ("/api/v1/trenches.csv", "get"),
        ("/api/v1/trenches/{id}", "get"),
        ("/api/v1/trenches/{id}/recording.rrd", "get"),
        ("/api/v1/trenches/{id}/profile", "get"),
        ("/api/v1/cuts/{id}", "get"),
        ("/api/v1/passes", "get"),
        ("/api/v1/passes/{id}", "get"),
        ("/api/v1/passes/{id}/samples.csv", "get"),
        ("/api/v1/events", "get"),
        ("/api/v1/audit", "get"),
        ("/api/v1/sim/faults", "get"),
        ("/api/v1/sim/faults", "post"),
        ("/api/v1/tokens", "get"),
        ("/api/v1/tokens", "post"),
        ("/api/v1/tokens/{id}", "delete"),
        ("/api/v1/stream", "get"),
    ];
    for (path, method) in expected {
        assert!(
            paths.get(path).and_then(|p| p.get(method)).is_some(),
            "{method} {path} missing from the OpenAPI document"
        );
    }
    assert_eq!(
        paths.len(),
        expected
            .iter()
            .map(|(p, _)| p)
            .collect::<std::collections::BTreeSet<_>>()
            .len(),
        "undocumented paths: {:?}",
        paths.keys().collect::<Vec<_>>()
    );
    let (code, text) = server.get("", "/healthz").await;
    assert_eq!((code, text), (200, Value::String("ok".into())));
}
