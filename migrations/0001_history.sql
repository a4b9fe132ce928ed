-- The service's history (docs/service.md "Persistence"): trenches → cuts → passes with their
-- metrics, the 100 Hz samples of each pass, events, the audit log and access tokens.
-- Times are RFC 3339 UTC text; lengths in metres, angles in radians, as in the API.

CREATE TABLE trenches (
    id                 INTEGER PRIMARY KEY,
    status             TEXT    NOT NULL CHECK (status IN ('running', 'completed', 'stopped', 'aborted')),
    controller         TEXT    NOT NULL,
    length_m           REAL    NOT NULL,
    tram_m             REAL    NOT NULL,
    rms_target_m       REAL    NOT NULL,
    max_passes_per_cut INTEGER NOT NULL,
    cuts_planned       INTEGER NOT NULL,
    started_at         TEXT    NOT NULL,
    finished_at        TEXT,
    abort_reason       TEXT    CHECK (abort_reason IN ('estop', 'fault', 'operator', 'shutdown', 'restart'))
);

CREATE TABLE cuts (
    id              INTEGER PRIMARY KEY,
    trench_id       INTEGER REFERENCES trenches (id),
    idx             INTEGER NOT NULL,
    controller      TEXT    NOT NULL,
    rms_target_m    REAL    NOT NULL,
    max_passes      INTEGER NOT NULL,
    status          TEXT    NOT NULL CHECK (status IN ('running', 'reached_target', 'pass_limit', 'stopped', 'aborted')),
    final_dxy_rms_m REAL,
    started_at      TEXT    NOT NULL,
    finished_at     TEXT,
    abort_reason    TEXT    CHECK (abort_reason IN ('estop', 'fault', 'operator', 'shutdown', 'restart'))
);
CREATE INDEX cuts_by_trench ON cuts (trench_id, idx);

CREATE TABLE passes (
    id                INTEGER PRIMARY KEY,
    cut_id            INTEGER REFERENCES cuts (id),
    trench_id         INTEGER REFERENCES trenches (id),
    idx               INTEGER NOT NULL,
    controller        TEXT    NOT NULL,
    ilc_reset         INTEGER NOT NULL,
    outcome           TEXT    CHECK (outcome IN ('completed', 'aborted')),
    abort_reason      TEXT    CHECK (abort_reason IN ('estop', 'fault', 'operator', 'shutdown', 'restart')),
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
CREATE INDEX passes_by_cut ON passes (cut_id, idx);

-- One row per pass: the samples as little-endian f32 columns, named in `columns`.
CREATE TABLE pass_samples (
    pass_id  INTEGER PRIMARY KEY REFERENCES passes (id),
    period_s REAL    NOT NULL,
    columns  TEXT    NOT NULL,
    rows     INTEGER NOT NULL,
    data     BLOB    NOT NULL
);

CREATE TABLE events (
    id        INTEGER PRIMARY KEY,
    at        TEXT    NOT NULL,
    kind      TEXT    NOT NULL,
    message   TEXT    NOT NULL,
    details   TEXT    NOT NULL DEFAULT '{}',
    trench_id INTEGER,
    cut_id    INTEGER,
    pass_id   INTEGER
);
CREATE INDEX events_by_kind ON events (kind, id);
CREATE INDEX events_by_trench ON events (trench_id);

CREATE TABLE audit (
    id         INTEGER PRIMARY KEY,
    at         TEXT    NOT NULL,
    token_id   INTEGER,
    token_name TEXT,
    role       TEXT,
    peer       TEXT,
    method     TEXT    NOT NULL,
    route      TEXT    NOT NULL,
    status     INTEGER NOT NULL,
    message    TEXT
);

CREATE TABLE tokens (
    id         INTEGER PRIMARY KEY,
    name       TEXT    NOT NULL,
    role       TEXT    NOT NULL CHECK (role IN ('viewer', 'operator', 'manager')),
    hash       TEXT    NOT NULL UNIQUE,
    created_at TEXT    NOT NULL,
    revoked_at TEXT
);
