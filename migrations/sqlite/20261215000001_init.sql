-- svdeblur service schema: stations and their tokens, content-addressed blobs, calibrations,
-- captures, idempotency records, jobs and their results. Times are RFC 3339 UTC text;
-- heartbeat_ms is Unix milliseconds (compared against the lease at claim time).

CREATE TABLE tokens (
    hash TEXT PRIMARY KEY,              -- SHA-256 of the bearer token, hex
    station TEXT NOT NULL,
    created_at TEXT NOT NULL
);

CREATE TABLE blobs (
    sha256 TEXT PRIMARY KEY,
    size INTEGER NOT NULL,
    created_at TEXT NOT NULL
);

CREATE TABLE calibrations (
    id TEXT PRIMARY KEY,
    station TEXT NOT NULL,
    sha256 TEXT NOT NULL,               -- of the canonical document below
    document TEXT NOT NULL,             -- validated calibration with derived scale/theta/centre
    created_at TEXT NOT NULL
);
CREATE INDEX calibrations_station ON calibrations (station);

CREATE TABLE captures (
    id TEXT PRIMARY KEY,
    station TEXT NOT NULL,
    calibration_id TEXT NOT NULL REFERENCES calibrations (id),
    image_sha256 TEXT NOT NULL REFERENCES blobs (sha256),
    image_name TEXT NOT NULL,
    psd_sha256 TEXT NOT NULL REFERENCES blobs (sha256),
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    samples INTEGER NOT NULL,
    meta TEXT NOT NULL,                 -- exposure window and free-form tags, JSON
    created_at TEXT NOT NULL
);
CREATE INDEX captures_station ON captures (station);

CREATE TABLE idempotency (
    station TEXT NOT NULL,
    scope TEXT NOT NULL,                -- which endpoint the key was used on
    key TEXT NOT NULL,
    fingerprint TEXT NOT NULL,          -- hash of the request the key was first used with
    status INTEGER NOT NULL,
    location TEXT NOT NULL,
    body TEXT NOT NULL,
    created_at TEXT NOT NULL,
    PRIMARY KEY (station, scope, key)
);

CREATE TABLE jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,  -- FIFO order within a priority
    id TEXT NOT NULL UNIQUE,
    station TEXT NOT NULL,
    process TEXT NOT NULL,
    inputs TEXT NOT NULL,               -- validated inputs, JSON
    capture_id TEXT NOT NULL REFERENCES captures (id),
    priority INTEGER NOT NULL DEFAULT 0,
    status TEXT NOT NULL CHECK (status IN ('accepted', 'running', 'successful', 'failed', 'dismissed')),
    progress REAL NOT NULL DEFAULT 0,
    stage TEXT,
    message TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    worker TEXT,
    heartbeat_ms INTEGER,
    provenance TEXT,                    -- JSON, set on success
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    updated_at TEXT NOT NULL
);
CREATE INDEX jobs_queue ON jobs (status, priority DESC, seq);
CREATE INDEX jobs_station ON jobs (station, seq);
CREATE INDEX jobs_capture ON jobs (capture_id);

CREATE TABLE job_results (
    job_id TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL REFERENCES blobs (sha256),
    media_type TEXT NOT NULL,
    size INTEGER NOT NULL,
    PRIMARY KEY (job_id, name)
);
CREATE INDEX job_results_sha ON job_results (sha256);

CREATE TABLE health (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    checked_at TEXT NOT NULL
);
