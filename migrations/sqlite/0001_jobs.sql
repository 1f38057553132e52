-- Jobs of the OGC API - Processes interface and their leases (DESIGN §3.5).
-- Times are milliseconds since the Unix epoch.
CREATE TABLE jobs (
    id                TEXT PRIMARY KEY NOT NULL,
    process_id        TEXT NOT NULL,
    status            TEXT NOT NULL CHECK (status IN ('accepted', 'running', 'successful', 'failed', 'dismissed')),
    progress          INTEGER NOT NULL DEFAULT 0,
    message           TEXT NOT NULL DEFAULT '',
    inputs            TEXT NOT NULL,
    api_key_id        TEXT,
    created_ms        INTEGER NOT NULL,
    started_ms        INTEGER,
    finished_ms       INTEGER,
    updated_ms        INTEGER NOT NULL,
    attempt           INTEGER NOT NULL DEFAULT 0,
    max_attempts      INTEGER NOT NULL DEFAULT 3,
    worker            TEXT,
    lease_until_ms    INTEGER,
    dismiss_requested INTEGER NOT NULL DEFAULT 0,
    results           TEXT,
    error             TEXT
);
CREATE INDEX jobs_queue ON jobs (status, created_ms);
CREATE INDEX jobs_created ON jobs (created_ms);

CREATE TABLE api_keys (
    id                   TEXT PRIMARY KEY NOT NULL,
    name                 TEXT NOT NULL,
    hash                 TEXT NOT NULL UNIQUE,
    max_concurrent_jobs  INTEGER NOT NULL DEFAULT 4,
    created_ms           INTEGER NOT NULL
);
