-- A deleted capture's finished jobs keep their results and provenance: `jobs.capture_id` becomes
-- nullable and is cleared (ON DELETE SET NULL) when the capture goes. SQLite cannot change a
-- column's constraints in place, so `jobs` is rebuilt, and `job_results` with it (its foreign
-- key must name the new table). The order matters with foreign keys on (this runs in one
-- transaction): copy both, drop the old child, then the old parent (nothing refers to it any
-- more, so no cascade deletes a result), then rename; renaming rewrites the foreign keys.

CREATE TABLE jobs_new (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,  -- FIFO order within a priority
    id TEXT NOT NULL UNIQUE,
    station TEXT NOT NULL,
    process TEXT NOT NULL,
    inputs TEXT NOT NULL,               -- validated inputs, JSON
    capture_id TEXT REFERENCES captures (id) ON DELETE SET NULL,  -- NULL: the capture was deleted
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
    updated_at TEXT NOT NULL,
    subscriber TEXT                     -- OGC callback URIs, JSON
);
INSERT INTO jobs_new (seq, id, station, process, inputs, capture_id, priority, status, progress,
    stage, message, attempts, worker, heartbeat_ms, provenance, created_at, started_at,
    finished_at, updated_at, subscriber)
SELECT seq, id, station, process, inputs, capture_id, priority, status, progress, stage, message,
    attempts, worker, heartbeat_ms, provenance, created_at, started_at, finished_at, updated_at,
    subscriber
FROM jobs;

CREATE TABLE job_results_new (
    job_id TEXT NOT NULL REFERENCES jobs_new (id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL REFERENCES blobs (sha256),
    media_type TEXT NOT NULL,
    size INTEGER NOT NULL,
    PRIMARY KEY (job_id, name)
);
INSERT INTO job_results_new (job_id, name, sha256, media_type, size)
SELECT job_id, name, sha256, media_type, size FROM job_results;

DROP TABLE job_results;
DROP TABLE jobs;
ALTER TABLE jobs_new RENAME TO jobs;
ALTER TABLE job_results_new RENAME TO job_results;

CREATE INDEX jobs_queue ON jobs (status, priority DESC, seq);
CREATE INDEX jobs_station ON jobs (station, seq);
CREATE INDEX jobs_capture ON jobs (capture_id);
CREATE INDEX job_results_sha ON job_results (sha256);
