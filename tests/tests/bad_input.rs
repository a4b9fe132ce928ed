//! Every JSON body the API accepts, fed random and mangled input: never a 5xx, always a
//! 4xx (or the command's own answer) with the JSON error, and the service keeps running.

#![allow(clippy::unwrap_used)]

use excavator_e2e::{Server, exclusive, scratch};
use serde_json::{Value, json};

/// A small deterministic generator (xorshift), so a failure replays.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[(self.next() % items.len() as u64) as usize]
    }
}

fn random_value(rng: &mut Rng, depth: u32) -> Value {
    match rng.next() % if depth > 2 { 6 } else { 8 } {
        0 => Value::Null,
        1 => json!(rng.next().is_multiple_of(2)),
        2 => json!(*rng.pick(&[0.0, -1.0, 1e308, -1e-9, 0.05, 3.6, 12.0, 1e6])),
        3 => json!(*rng.pick(&[0i64, -1, 1, 12, 101, i64::MAX, i64::MIN])),
        4 => json!(*rng.pick(&[
            "",
            "p",
            "p-dob-ilc",
            "PID",
            "\u{0}",
            "operator",
            "manager",
            "🦀"
        ])),
        5 => json!("x".repeat((rng.next() % 300) as usize)),
        6 => Value::Array(
            (0..rng.next() % 4)
                .map(|_| random_value(rng, depth + 1))
                .collect(),
        ),
        _ => random_object(rng, depth + 1),
    }
}

fn random_object(rng: &mut Rng, depth: u32) -> Value {
    let keys = [
        "controller",
        "rms_target_m",
        "max_passes",
        "length_m",
        "tram_m",
        "max_passes_per_cut",
        "reason",
        "dx_m",
        "name",
        "role",
        "radio_estop",
        "plc_silent",
        "encoders_muted",
        "status_muted",
        "extra",
        "",
    ];
    let mut map = serde_json::Map::new();
    for _ in 0..rng.next() % 5 {
        map.insert((*rng.pick(&keys)).to_owned(), random_value(rng, depth));
    }
    Value::Object(map)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_bodies_get_a_4xx_json_error_and_never_a_5xx() {
    let _turn = exclusive().await;
    let dir = scratch("fuzz");
    let server = Server::start(&dir.join("f.db"), &["--sim-speed", "1"])
        .await
        .unwrap();
    let manager = server.create_token("manager", "fuzzer");
    let routes = [
        "/api/v1/commands/dig-pass",
        "/api/v1/commands/auto-cut",
        "/api/v1/commands/auto-trench",
        "/api/v1/commands/tram",
        "/api/v1/commands/stop",
        "/api/v1/commands/abort",
        "/api/v1/estop/reset",
        "/api/v1/tokens",
        "/api/v1/sim/faults",
    ];
    let mut rng = Rng(0x5eed_1234_abcd_0001);
    let mut statuses = std::collections::BTreeMap::new();
    for k in 0..1500 {
        let route = *rng.pick(&routes);
        let body: Vec<u8> = match rng.next() % 4 {
            // Well-formed JSON of any shape.
            0 | 1 => random_value(&mut rng, 0).to_string().into_bytes(),
            // An object with the route's field names and random values.
            2 => random_object(&mut rng, 0).to_string().into_bytes(),
            // Mangled bytes.
            _ => {
                let mut b = random_object(&mut rng, 0).to_string().into_bytes();
                let n = b.len().max(1);
                for _ in 0..(rng.next() % 4) {
                    let i = (rng.next() as usize) % n;
                    if i < b.len() {
                        b[i] = (rng.next() % 256) as u8;
                    }
                }
                b
            }
        };
        let (status, answer) = server
            .post_raw(&manager, route, "application/json", body.clone())
            .await;
        *statuses.entry(status).or_insert(0) += 1;
        assert!(
            status < 500,
            "#{k} {route} {}: {status} {answer}",
            String::from_utf8_lossy(&body)
        );
        if status >= 400 {
            assert!(
                answer["error"]["code"].is_string() && answer["error"]["message"].is_string(),
                "#{k} {route}: {status} {answer}"
            );
        }
        // A command that was accepted must not leave the machine busy for the next one.
        if (200..300).contains(&status) {
            server.post(&manager, "/api/v1/estop", None).await;
            server
                .post(&manager, "/api/v1/sim/faults", Some(json!({"radio_estop": false, "plc_silent": false, "encoders_muted": false, "status_muted": false})))
                .await;
        }
    }
    eprintln!("statuses over 1500 random bodies: {statuses:?}");
    // Still serving.
    assert_eq!(server.get(&manager, "/api/v1/status").await.0, 200);
}
