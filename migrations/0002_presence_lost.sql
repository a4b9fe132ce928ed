-- no-transaction
-- A pass may end aborted for want of an operator (`presence_lost`, supervised autonomy).
-- SQLite cannot change a CHECK constraint in place, so `passes` is rebuilt the way the
-- SQLite documentation prescribes (ALTER TABLE, "other kinds of table schema changes"):
-- foreign keys off for this connection, a new table, the rows copied, the old one
-- dropped, the new one renamed, the references checked, all in one transaction. Run
-- again after a crash before sqlx recorded it, it does the same to the same effect.
PRAGMA foreign_keys = OFF;
BEGIN IMMEDIATE;
CREATE TABLE passes_new (
    id                INTEGER PRIMARY KEY,
    cut_id            INTEGER REFERENCES cuts (id),
    trench_id         INTEGER REFERENCES trenches (id),
    idx               INTEGER NOT NULL,
    controller        TEXT    NOT NULL,
    ilc_reset         INTEGER NOT NULL,
    outcome           TEXT    CHECK (outcome IN ('completed', 'aborted')),
    abort_reason      TEXT    CHECK (abort_reason IN ('estop', 'fault', 'operator', 'shutdown', 'restart', 'presence_lost')),
    dxy_rms_m         REAL,
    theta_rms_rad     REAL,
    overshoot_m       REAL,
    saturation_boom   REAL,
    saturation_stick  REAL,
    saturation_bucket REAL,
    duration_s        REAL,
    soil_removed_m3   REAL,
    started_at        TEXT    NOT NULL,
    finished_at       TEXT
);
INSERT INTO passes_new SELECT * FROM passes;
DROP TABLE passes;
ALTER TABLE passes_new RENAME TO passes;
CREATE INDEX passes_by_cut ON passes (cut_id, idx);
COMMIT;
PRAGMA foreign_keys = ON;
