-- A job put back in the queue to wait (its outputs did not fit on a full disk) is not claimed
-- before this time (milliseconds since the epoch, as heartbeat_ms); NULL: at once.
ALTER TABLE jobs ADD COLUMN not_before_ms INTEGER;
