-- A job put back in the queue to wait (its outputs did not fit on a full disk) is not claimed
-- before this time, the database's clock as for the lease; NULL: at once.
ALTER TABLE jobs ADD COLUMN not_before TIMESTAMPTZ;
