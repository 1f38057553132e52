-- One row per claim of a job (DESIGN §3.5): who ran it, from when to when, how it ended, and
-- the model time of the checkpoint it resumed from. Times are milliseconds since the Unix epoch.
CREATE TABLE attempts (
    job_id          TEXT NOT NULL,
    attempt         BIGINT NOT NULL,
    worker          TEXT NOT NULL,
    started_ms      BIGINT NOT NULL,
    ended_ms        BIGINT,
    outcome         TEXT,
    resumed_from_s  DOUBLE PRECISION,
    PRIMARY KEY (job_id, attempt)
);
