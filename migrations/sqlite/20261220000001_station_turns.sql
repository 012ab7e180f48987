-- Fair shares between stations: each station's most recent job claim, as a turn number that
-- grows with every claim. The claim serves first the station with the fewest running jobs,
-- then the one whose turn is lowest (a station with no row has never been served).
CREATE TABLE station_turns (
    station TEXT PRIMARY KEY,
    turn INTEGER NOT NULL
);
-- Counting a station's running and unfinished jobs.
CREATE INDEX jobs_station_status ON jobs (station, status);
