-- The id of the resource an idempotency record created (capture, calibration or job), so the
-- record goes when that resource is deleted, dismissed or purged: a retry must not replay a
-- response for something that is gone. Older records take it from their location's last segment.
ALTER TABLE idempotency ADD COLUMN target TEXT;
UPDATE idempotency SET target = substr(location, length(rtrim(location, replace(location, '/', ''))) + 1);
CREATE INDEX idempotency_target ON idempotency (target);
-- Expiry compares created_at with the configured lifetime.
CREATE INDEX idempotency_created ON idempotency (created_at);
