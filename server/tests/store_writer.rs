//! The one writer under a locked database: writes fail, an alarm is raised (and shown
//! on the stream), nothing queued is lost, and writes resume when the lock goes.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use excavator::store::{Alarms, Store, WriteOp, Writer};
use sqlx::Connection;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_locked_database_raises_an_alarm_and_loses_nothing() {
    let dir = std::env::temp_dir().join(format!("excavator-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("w.db");
    let store = Store::open(&path).await.unwrap();
    let alarms = Alarms::default();
    let (stream, mut seen) = tokio::sync::broadcast::channel(16);
    let (writer, writes) = Writer::new(store.clone(), alarms.clone());
    let task = tokio::spawn(writer.announce_to(stream).run());

    // Another process holds the write lock.
    let mut other = sqlx::SqliteConnection::connect(&format!("sqlite://{}", path.display()))
        .await
        .unwrap();
    sqlx::query("BEGIN EXCLUSIVE")
        .execute(&mut other)
        .await
        .unwrap();

    for k in 0..3 {
        writes.push(WriteOp::Event {
            kind: "test".into(),
            message: format!("event {k}"),
            details: serde_json::json!({}),
            trench_id: None,
            cut_id: None,
            pass_id: None,
        });
    }
    // The first write waits out the busy timeout, fails, and raises the alarm.
    let mut raised = false;
    for _ in 0..100 {
        if alarms.list().iter().any(|a| a.code == "db_write_failed") {
            raised = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(raised, "no alarm while the database is locked");
    let msg = tokio::time::timeout(Duration::from_secs(5), seen.recv())
        .await
        .unwrap()
        .unwrap();
    assert!(msg.contains("\"alarm\""), "{msg}");

    sqlx::query("ROLLBACK").execute(&mut other).await.unwrap();
    tokio::time::timeout(Duration::from_secs(10), writes.flush())
        .await
        .unwrap();
    assert!(
        alarms.list().is_empty(),
        "the alarm clears when writes resume"
    );
    let events = store.events(Some("test"), 10, None).await.unwrap();
    assert_eq!(events.len(), 3, "nothing queued was lost");
    assert!(
        writes
            .stats()
            .errors
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 1
    );
    drop(writes);
    task.await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
}
