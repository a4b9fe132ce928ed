//! The service's history in SQLite (sqlx, WAL): trenches → cuts → passes with their
//! metrics, each pass's 100 Hz samples, events, the audit log and access tokens
//! (docs/service.md "Persistence"; schema in `migrations/`).
//!
//! Writes go through one [`Writer`] task fed by a bounded queue ([`WriteQueue`]):
//! nothing on the control side ever waits for the disk. A failing write (full disk,
//! locked file) raises an alarm and is retried, a bounded number of times, a second
//! apart; control and e-stop go on. A pass is announced as finished only once its row
//! is committed (the writer announces it, in its queue's order), so what the API or
//! the stream reported is never lost. At start-up, whatever a killed process left
//! unfinished is marked aborted with reason `restart`.

mod profile;
mod read;
pub mod retention;
mod samples;
mod tokens;
mod write;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use thiserror::Error;

pub use excavator_protocol::EventKind;
pub use profile::{PassProfile, ProfileCut, STATION_M, TrenchProfileView};
pub use read::{
    AuditView, CutView, EventView, PassView, Saturation, TrenchFilter, TrenchSummary, TrenchView,
};
pub use samples::{SAMPLE_COLUMNS, Samples};
pub use tokens::{Identity, Role, TokenSnapshot, TokenView, new_token_secret, token_hash};
pub use write::{
    ALARM_JOURNAL_CAPACITY, AUDIT_RESERVE, Alarm, AlarmChange, Alarms, AuditRetention,
    OutboxBounds, PassRow, WRITE_QUEUE_CAPACITY, WriteOp, WriteQueue, Writer, WriterStats,
};

/// A database operation failed.
#[derive(Debug, Error)]
pub enum StoreError {
    /// SQLite or sqlx reported an error.
    #[error("{}", sql_text(.0))]
    Sql(#[from] sqlx::Error),
    /// The schema could not be migrated.
    #[error("migrating the database: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A stored value is not what the schema says.
    #[error("corrupt record: {0}")]
    Corrupt(String),
    /// An argument is invalid.
    #[error("{0}")]
    Invalid(String),
}

/// What an operator reads of a database error (alarms, API errors): SQLite's own words
/// and code, e.g. "SQLite: database is locked (code 5)", not sqlx's wrapping of them.
fn sql_text(err: &sqlx::Error) -> String {
    match err {
        sqlx::Error::Database(e) => match e.code() {
            Some(code) => format!("SQLite: {} (code {code})", e.message()),
            None => format!("SQLite: {}", e.message()),
        },
        sqlx::Error::PoolTimedOut => {
            "no database connection came free in time (the database is slow or locked)".to_owned()
        }
        sqlx::Error::Io(e) => format!("the database file: {e}"),
        other => format!("the database: {other}"),
    }
}

/// The current time as stored: RFC 3339, UTC, millisecond precision.
pub fn now_rfc3339() -> String {
    let now = time::OffsetDateTime::now_utc();
    let now = now.replace_millisecond(now.millisecond()).unwrap_or(now);
    now.format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_else(|_| now.unix_timestamp().to_string())
}

/// The database: a pool for reads and for the writer.
#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
    /// The machine every record written through this handle is stored under.
    machine_id: std::sync::Arc<str>,
}

/// Longest machine id.
pub const MAX_MACHINE_ID_LEN: usize = 64;

/// Checks a machine id: 1 to 64 letters, digits, `.`, `_` or `-` (a hostname fits), so
/// that it reads the same in a URL's `?machine=`, a file name and a log line.
pub fn check_machine_id(id: &str) -> Result<(), StoreError> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-');
    if id.is_empty() || id.len() > MAX_MACHINE_ID_LEN || !id.chars().all(ok_char) {
        return Err(StoreError::Invalid(format!(
            "machine id {:?} must be 1 to {MAX_MACHINE_ID_LEN} letters, digits, '.', '_' or '-'",
            escape_control(id)
        )));
    }
    Ok(())
}

/// The machine id when none is configured: the hostname (checked as any id), or
/// `excavator` when the hostname is not a valid id.
pub fn default_machine_id() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_owned())
        .filter(|h| check_machine_id(h).is_ok())
        .unwrap_or_else(|| "excavator".to_owned())
}

/// What start-up found and repaired.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Recovery {
    /// Passes left unfinished by a killed process, now aborted (`restart`).
    pub passes: u64,
    /// Cuts likewise.
    pub cuts: u64,
    /// Trenches likewise.
    pub trenches: u64,
}

/// The highest ids in use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MaxIds {
    pub trench: i64,
    pub cut: i64,
    pub pass: i64,
    pub event: i64,
}

/// `text` with every control character (newline, carriage return, NUL, ESC, …, and
/// the Unicode line and paragraph separators) escaped as Rust writes it (`\n`,
/// `\u{1b}`): what a client set (a reason, a token's name, a path) printed in a text
/// log line or a table can then never start a line of its own or move the cursor.
pub fn escape_control(text: &str) -> std::borrow::Cow<'_, str> {
    let unsafe_char = |c: char| c.is_control() || c == '\u{2028}' || c == '\u{2029}';
    if !text.chars().any(unsafe_char) {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        if unsafe_char(c) {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    std::borrow::Cow::Owned(out)
}

/// The history's schema, `migrations/` at the repository's root.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations");

/// What the first releases recorded as migration 1's checksum (SHA-384 of the file, as
/// sqlx computes it) before its first comment line was edited to point at `docs/` (the SQL
/// itself is unchanged).
pub const MIGRATION_1_BEFORE_ITS_COMMENT_EDIT: [u8; 48] = [
    0x1e, 0x9d, 0x3a, 0xcd, 0x8e, 0x14, 0x01, 0xd6, 0xef, 0xa8, 0xab, 0x88, 0x97, 0x20, 0x4b, 0x44,
    0xfa, 0xc4, 0xf9, 0xee, 0x53, 0x2c, 0x55, 0x86, 0x2c, 0xa5, 0x22, 0x6d, 0x49, 0x9e, 0x49, 0xc6,
    0x0b, 0xb5, 0x50, 0x63, 0x10, 0xe9, 0x82, 0x92, 0xce, 0x8c, 0x43, 0xfb, 0x06, 0x25, 0x12, 0x8b,
];

/// sqlx refuses a database whose applied migration's file has changed since ("migration 1
/// was previously applied but has been modified"), comments included. A database that
/// recorded migration 1 with exactly the checksum of its text before the comment edit
/// gets the current checksum instead; any other difference is still refused.
async fn accept_comment_edits(pool: &sqlx::SqlitePool) -> Result<(), StoreError> {
    let table: Option<i64> = sqlx::query_scalar(
        "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations'",
    )
    .fetch_optional(pool)
    .await?;
    let Some(current) = MIGRATOR.iter().find(|m| m.version == 1) else {
        return Ok(());
    };
    if table.is_some() {
        sqlx::query("UPDATE _sqlx_migrations SET checksum = ? WHERE version = 1 AND checksum = ?")
            .bind(current.checksum.as_ref())
            .bind(&MIGRATION_1_BEFORE_ITS_COMMENT_EDIT[..])
            .execute(pool)
            .await?;
    }
    Ok(())
}

impl Store {
    /// Opens (creating it if needed) and migrates the database at `path`, in WAL mode.
    pub async fn open(path: &Path) -> Result<Self, StoreError> {
        let options = SqliteConnectOptions::from_str("sqlite://")?
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a transaction the writer acknowledged survives a power cut, not
            // only a killed process.
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(2));
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(5))
            .connect_with(options)
            .await?;
        accept_comment_edits(&pool).await?;
        MIGRATOR.run(&pool).await?;
        Ok(Self {
            pool,
            machine_id: default_machine_id().into(),
        })
    }

    /// This handle, writing its records under machine `id` (checked).
    pub fn with_machine_id(mut self, id: &str) -> Result<Self, StoreError> {
        check_machine_id(id)?;
        self.machine_id = id.into();
        Ok(self)
    }

    /// The machine this handle's records are stored under.
    pub fn machine_id(&self) -> &str {
        &self.machine_id
    }

    /// Gives the rows stored before machine identities existed (machine id '') this
    /// handle's machine id; how many rows of each of trenches, cuts, passes and events.
    pub async fn claim_rows(&self) -> Result<[u64; 4], StoreError> {
        let mut tx = self.pool.begin().await?;
        let mut claimed = [0; 4];
        for (n, sql) in claimed.iter_mut().zip([
            "UPDATE trenches SET machine_id = ?1 WHERE machine_id = ''",
            "UPDATE cuts SET machine_id = ?1 WHERE machine_id = ''",
            "UPDATE passes SET machine_id = ?1 WHERE machine_id = ''",
            "UPDATE events SET machine_id = ?1 WHERE machine_id = ''",
        ]) {
            *n = sqlx::query(sql)
                .bind(&*self.machine_id)
                .execute(&mut *tx)
                .await?
                .rows_affected();
        }
        tx.commit().await?;
        Ok(claimed)
    }

    /// This database file's identity (made once, by its migration).
    pub async fn database_id(&self) -> Result<String, StoreError> {
        let (id,): (String,) =
            sqlx::query_as("SELECT database_id FROM machine_database WHERE only_row = 1")
                .fetch_one(&self.pool)
                .await?;
        Ok(id)
    }

    /// The pool (for the writer and tests).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// Marks whatever a killed process left running as aborted (`restart`).
    pub async fn recover(&self) -> Result<Recovery, StoreError> {
        let now = now_rfc3339();
        let mut tx = self.pool.begin().await?;
        // What is marked aborted reaches the site database too.
        for sql in [
            "INSERT INTO outbox (kind, local_id, queued_at)
             SELECT 'pass', id, ?1 FROM passes WHERE outcome IS NULL ORDER BY id",
            "INSERT INTO outbox (kind, local_id, queued_at)
             SELECT 'cut', id, ?1 FROM cuts WHERE status = 'running' ORDER BY id",
            "INSERT INTO outbox (kind, local_id, queued_at)
             SELECT 'trench', id, ?1 FROM trenches WHERE status = 'running' ORDER BY id",
        ] {
            sqlx::query(sql).bind(&now).execute(&mut *tx).await?;
        }
        let mut affected = [0; 3];
        // Each ends when it was last known to run, not now: a pass at its last
        // heartbeat (`alive_at`, or its start if it had none), a cut or a trench at the
        // end of its latest pass (or its start).
        for (n, sql) in affected.iter_mut().zip([
            "UPDATE passes SET outcome = 'aborted', abort_reason = 'restart',
                 finished_at = COALESCE(alive_at, started_at, ?1)
             WHERE outcome IS NULL",
            "UPDATE cuts SET status = 'aborted', abort_reason = 'restart',
                 finished_at = COALESCE(
                     (SELECT MAX(p.finished_at) FROM passes p WHERE p.cut_id = cuts.id),
                     started_at, ?1)
             WHERE status = 'running'",
            "UPDATE trenches SET status = 'aborted', abort_reason = 'restart',
                 finished_at = COALESCE(
                     (SELECT MAX(p.finished_at) FROM passes p WHERE p.trench_id = trenches.id),
                     started_at, ?1)
             WHERE status = 'running'",
        ]) {
            *n = sqlx::query(sql)
                .bind(&now)
                .execute(&mut *tx)
                .await?
                .rows_affected();
        }
        let [passes, cuts, trenches] = affected;
        tx.commit().await?;
        Ok(Recovery {
            passes,
            cuts,
            trenches,
        })
    }

    /// The highest ids in use (the supervisor continues from them).
    pub async fn max_ids(&self) -> Result<MaxIds, StoreError> {
        let (trench, cut, pass, event): (i64, i64, i64, i64) = sqlx::query_as(
            "SELECT (SELECT COALESCE(MAX(id), 0) FROM trenches),
                    (SELECT COALESCE(MAX(id), 0) FROM cuts),
                    (SELECT COALESCE(MAX(id), 0) FROM passes),
                    (SELECT COALESCE(MAX(id), 0) FROM events)",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok(MaxIds {
            trench,
            cut,
            pass,
            event,
        })
    }

    /// Deletes the audit rows of refused requests (401, 403, 429) older than
    /// `retention.max_age` or past the newest `retention.max_rows` of them; how many.
    pub async fn prune_refused_audit(
        &self,
        retention: write::AuditRetention,
    ) -> Result<u64, StoreError> {
        let cutoff = time::OffsetDateTime::now_utc()
            - time::Duration::try_from(retention.max_age).unwrap_or(time::Duration::MAX);
        let cutoff = cutoff
            .format(&time::format_description::well_known::Rfc3339)
            .unwrap_or_default();
        let keep = i64::try_from(retention.max_rows).unwrap_or(i64::MAX);
        let done = sqlx::query(
            "DELETE FROM audit WHERE status IN (401, 403, 429) AND (at < ?1 OR id <= COALESCE(
                 (SELECT id FROM audit WHERE status IN (401, 403, 429)
                  ORDER BY id DESC LIMIT 1 OFFSET ?2), 0))",
        )
        .bind(cutoff)
        .bind(keep)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    /// Deletes the outbox rows older than `bounds.max_age` or past the newest
    /// `bounds.max_rows`; how many.
    pub async fn prune_outbox(&self, bounds: write::OutboxBounds) -> Result<u64, StoreError> {
        let cutoff = time::OffsetDateTime::now_utc()
            - time::Duration::try_from(bounds.max_age).unwrap_or(time::Duration::MAX);
        let cutoff = cutoff
            .format(&time::format_description::well_known::Rfc3339)
            .unwrap_or_default();
        let keep = i64::try_from(bounds.max_rows).unwrap_or(i64::MAX);
        let done = sqlx::query(
            "DELETE FROM outbox WHERE queued_at < ?1 OR seq <= COALESCE(
                 (SELECT seq FROM outbox ORDER BY seq DESC LIMIT 1 OFFSET ?2), 0)",
        )
        .bind(cutoff)
        .bind(keep)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    /// `PRAGMA integrity_check`: `ok` for a sound file.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        let (result,): (String,) = sqlx::query_as("PRAGMA integrity_check")
            .fetch_one(&self.pool)
            .await?;
        Ok(result)
    }

    /// Closes the pool (after the writer has drained).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}
