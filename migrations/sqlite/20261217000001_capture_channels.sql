-- Colour channels of a capture's image (1 gray, 3 RGB), found when the upload is checked, so
-- the expected time of a quality preset needs no second read of the image. Captures stored
-- before this migration count as gray (their preset estimate is then the gray one).
ALTER TABLE captures ADD COLUMN channels INTEGER NOT NULL DEFAULT 1;
