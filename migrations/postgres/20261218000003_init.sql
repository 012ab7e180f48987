-- svdeblur service schema on PostgreSQL: the same tables and columns as the SQLite schema after
-- its migrations (see migrations/sqlite/), in one step. Times the API shows are RFC 3339 UTC text
-- with milliseconds, written by the database (so every node writes the same clock); a running
-- job's lease is `heartbeat_at`, the database's own time, compared with the lease at claim time.

CREATE TABLE tokens (
    hash TEXT PRIMARY KEY,              -- SHA-256 of the bearer token, hex
    station TEXT NOT NULL,
    created_at TEXT NOT NULL
);
CREATE INDEX tokens_station ON tokens (station);

CREATE TABLE blobs (
    sha256 TEXT PRIMARY KEY,
    size BIGINT NOT NULL,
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
    width BIGINT NOT NULL,
    height BIGINT NOT NULL,
    samples BIGINT NOT NULL,
    meta TEXT NOT NULL,                 -- exposure window and free-form tags, JSON
    created_at TEXT NOT NULL,
    channels BIGINT NOT NULL DEFAULT 1  -- colour channels of the image (1 gray, 3 RGB)
);
CREATE INDEX captures_station ON captures (station);

CREATE TABLE idempotency (
    station TEXT NOT NULL,
    scope TEXT NOT NULL,                -- which endpoint the key was used on
    key TEXT NOT NULL,
    fingerprint TEXT NOT NULL,          -- hash of the request the key was first used with
    status BIGINT NOT NULL,
    location TEXT NOT NULL,
    body TEXT NOT NULL,
    created_at TEXT NOT NULL,
    target TEXT,                        -- id of the capture, calibration or job it created
    PRIMARY KEY (station, scope, key)
);
CREATE INDEX idempotency_target ON idempotency (target);
CREATE INDEX idempotency_created ON idempotency (created_at);

CREATE TABLE jobs (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,  -- FIFO order within a priority
    id TEXT NOT NULL UNIQUE,
    station TEXT NOT NULL,
    process TEXT NOT NULL,
    inputs TEXT NOT NULL,               -- validated inputs, JSON
    capture_id TEXT REFERENCES captures (id) ON DELETE SET NULL,  -- NULL: the capture was deleted
    priority BIGINT NOT NULL DEFAULT 0,
    status TEXT NOT NULL CHECK (status IN ('accepted', 'running', 'successful', 'failed', 'dismissed')),
    progress DOUBLE PRECISION NOT NULL DEFAULT 0,
    stage TEXT,
    message TEXT,
    attempts BIGINT NOT NULL DEFAULT 0,
    worker TEXT,
    heartbeat_at TIMESTAMPTZ,           -- the worker's last report, database time
    provenance TEXT,                    -- JSON, set on success
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    updated_at TEXT NOT NULL,
    subscriber TEXT                     -- OGC callback URIs, JSON
);
CREATE INDEX jobs_queue ON jobs (status, priority DESC, seq);
CREATE INDEX jobs_station ON jobs (station, seq);
CREATE INDEX jobs_capture ON jobs (capture_id);

CREATE TABLE job_results (
    job_id TEXT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL REFERENCES blobs (sha256),
    media_type TEXT NOT NULL,
    size BIGINT NOT NULL,
    PRIMARY KEY (job_id, name)
);
CREATE INDEX job_results_sha ON job_results (sha256);

CREATE TABLE health (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    checked_at TEXT NOT NULL
);
