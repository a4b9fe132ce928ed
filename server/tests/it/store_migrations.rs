//! Upgrading a database: one written by an earlier release (only the first migration
//! applied, with trenches, passes and their samples) is migrated on open without losing
//! a row or a reference, and then stores what the new release needs (a pass aborted for
//! `presence_lost`, the machine profile of every pass).

#![allow(clippy::unwrap_used)]

use std::path::Path;

use excavator::store::{MIGRATION_1_BEFORE_ITS_COMMENT_EDIT, Store};
use sqlx::{Connection, Row};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_of_the_first_release_upgrades_without_losing_anything() {
    let dir = std::env::temp_dir().join(format!("excavator-migrate-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("v1")).unwrap();
    std::fs::copy(
        Path::new(ROOT).join("../migrations/0001_history.sql"),
        dir.join("v1/0001_history.sql"),
    )
    .unwrap();
    let path = dir.join("old.db");
    let url = format!("sqlite://{}?mode=rwc", path.display());
    {
        let mut old = sqlx::SqliteConnection::connect(&url).await.unwrap();
        sqlx::query("PRAGMA foreign_keys = ON")
            .execute(&mut old)
            .await
            .unwrap();
        sqlx::migrate::Migrator::new(dir.join("v1"))
            .await
            .unwrap()
            .run(&mut old)
            .await
            .unwrap();
        for sql in [
            "INSERT INTO trenches VALUES (1, 'completed', 'p-dob-ilc', 1.2, 0.9, 0.05, 12, 1, '2026-01-01T00:00:00Z', '2026-01-01T00:10:00Z', NULL)",
            "INSERT INTO cuts VALUES (1, 1, 1, 'p-dob-ilc', 0.05, 12, 'reached_target', 0.04, '2026-01-01T00:00:00Z', '2026-01-01T00:10:00Z', NULL)",
            "INSERT INTO passes VALUES (1, 1, 1, 1, 'p-dob-ilc', 1, 'completed', NULL, 0.08, 0.1, 0.01, 0.2, 0.1, 0.3, 14.0, 0.02, '2026-01-01T00:00:00Z', '2026-01-01T00:01:00Z')",
            "INSERT INTO passes VALUES (2, 1, 1, 2, 'p-dob-ilc', 0, 'aborted', 'estop', 0.3, 0.2, 0.0, 0.1, 0.1, 0.1, 3.0, 0.01, '2026-01-01T00:02:00Z', '2026-01-01T00:02:03Z')",
            "INSERT INTO pass_samples VALUES (1, 0.01, 'a,b', 2, x'0000803f00000040')",
            "INSERT INTO events (at, kind, message, pass_id) VALUES ('2026-01-01T00:02:03Z', 'estop', 'e-stop', 2)",
        ] {
            sqlx::query(sql).execute(&mut old).await.unwrap();
        }
        old.close().await.unwrap();
    }

    let store = Store::open(&path).await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    let pool = store.pool();
    let broken = sqlx::query("PRAGMA foreign_key_check")
        .fetch_all(pool)
        .await
        .unwrap();
    assert!(broken.is_empty(), "dangling references after the upgrade");
    let rows = sqlx::query("SELECT id, outcome, abort_reason, dxy_rms_m FROM passes ORDER BY id")
        .fetch_all(pool)
        .await
        .unwrap();
    let passes: Vec<(i64, String, Option<String>, f64)> = rows
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
        .collect();
    assert_eq!(
        passes,
        vec![
            (1, "completed".into(), None, 0.08),
            (2, "aborted".into(), Some("estop".into()), 0.3)
        ]
    );
    let samples: (i64, Vec<u8>) = sqlx::query_as("SELECT rows, data FROM pass_samples")
        .fetch_one(pool)
        .await
        .unwrap();
    assert_eq!(samples, (2, vec![0, 0, 0x80, 0x3f, 0, 0, 0, 0x40]));
    // The samples still belong to their pass: a sample of a pass that is not there is
    // refused (foreign keys are on again).
    assert!(
        sqlx::query("INSERT INTO pass_samples VALUES (99, 0.01, 'a', 0, x'')")
            .execute(pool)
            .await
            .is_err()
    );
    // What the new release stores.
    sqlx::query("UPDATE passes SET abort_reason = 'presence_lost' WHERE id = 2")
        .execute(pool)
        .await
        .unwrap();
    assert!(
        sqlx::query("UPDATE passes SET abort_reason = 'bogus' WHERE id = 2")
            .execute(pool)
            .await
            .is_err(),
        "the CHECK constraint is kept"
    );
    // Passes stored before machine profiles ran with the thesis's parameters.
    let profiles: Vec<String> = sqlx::query_scalar("SELECT machine_profile FROM passes")
        .fetch_all(pool)
        .await
        .unwrap();
    assert_eq!(profiles, vec!["thesis", "thesis"]);
    // Rows stored before machine ids existed take the id the service is configured
    // with, and the old history waits in the outbox for a site database, in the order
    // it was made.
    let store = store.with_machine_id("digger-7").unwrap();
    assert_eq!(store.claim_rows().await.unwrap(), [1, 1, 2, 1]);
    let machines: Vec<String> = sqlx::query_scalar(
        "SELECT machine_id FROM trenches UNION ALL SELECT machine_id FROM cuts
         UNION ALL SELECT machine_id FROM passes UNION ALL SELECT machine_id FROM events",
    )
    .fetch_all(store.pool())
    .await
    .unwrap();
    assert_eq!(machines, vec!["digger-7"; 5]);
    assert_eq!(store.claim_rows().await.unwrap(), [0; 4], "claimed once");
    let outbox: Vec<(String, i64)> =
        sqlx::query_as("SELECT kind, local_id FROM outbox ORDER BY seq")
            .fetch_all(store.pool())
            .await
            .unwrap();
    let outbox: Vec<(&str, i64)> = outbox.iter().map(|(k, i)| (k.as_str(), *i)).collect();
    assert_eq!(
        outbox,
        [
            ("trench", 1),
            ("cut", 1),
            ("pass", 1),
            ("pass", 2),
            ("event", 1)
        ]
    );
    assert!(
        store.clone().with_machine_id("bad id").is_err(),
        "a machine id with a space is refused"
    );
    drop(store);
    // Opening again migrates nothing more.
    let again = Store::open(&path).await.unwrap();
    assert_eq!(again.integrity_check().await.unwrap(), "ok");
}

/// A database that recorded migration 1 with the checksum of the file's earlier text (its
/// first comment line has been edited since; the SQL is the same): it opens, keeps its rows
/// and records the current checksum. One that recorded any other checksum for it (a
/// migration edited beyond that) is still refused, with sqlx's reason.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_migrated_before_the_first_migrations_comment_edit_still_opens() {
    let dir = std::env::temp_dir().join(format!("excavator-comment-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("v1")).unwrap();
    std::fs::copy(
        Path::new(ROOT).join("../migrations/0001_history.sql"),
        dir.join("v1/0001_history.sql"),
    )
    .unwrap();
    let earlier_text = MIGRATION_1_BEFORE_ITS_COMMENT_EDIT.to_vec();
    let other_text = vec![0xab_u8; 48];
    for (name, recorded, opens) in [
        ("earlier", earlier_text, true),
        ("other", other_text, false),
    ] {
        let path = dir.join(format!("{name}.db"));
        let url = format!("sqlite://{}?mode=rwc", path.display());
        let mut old = sqlx::SqliteConnection::connect(&url).await.unwrap();
        sqlx::migrate::Migrator::new(dir.join("v1"))
            .await
            .unwrap()
            .run(&mut old)
            .await
            .unwrap();
        for query in [
            sqlx::query("UPDATE _sqlx_migrations SET checksum = ? WHERE version = 1")
                .bind(recorded),
            sqlx::query(
                "INSERT INTO trenches VALUES (1, 'completed', 'p-dob-ilc', 1.2, 0.9, 0.05, 12, 1, '2026-01-01T00:00:00Z', '2026-01-01T00:10:00Z', NULL)",
            ),
        ] {
            query.execute(&mut old).await.unwrap();
        }
        old.close().await.unwrap();
        match Store::open(&path).await {
            Ok(store) => {
                assert!(
                    opens,
                    "{name}: a migration edited beyond its comment was accepted"
                );
                let trenches: i64 = sqlx::query_scalar("SELECT count(*) FROM trenches")
                    .fetch_one(store.pool())
                    .await
                    .unwrap();
                assert_eq!(trenches, 1, "{name}: the trench was lost");
                drop(store);
                // And again: the checksum it now records is the current one.
                Store::open(&path).await.unwrap();
            }
            Err(err) => {
                assert!(!opens, "{name}: refused: {err}");
                assert!(
                    err.to_string().contains("modified"),
                    "{name}: not sqlx's reason: {err}"
                );
            }
        }
    }
}
