-- OGC API - Processes callbacks: the execute request's `subscriber` (successUri, inProgressUri,
-- failedUri), JSON, kept with the job so a job re-queued after a restart still notifies.
ALTER TABLE jobs ADD COLUMN subscriber TEXT;
