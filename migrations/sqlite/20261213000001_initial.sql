-- rovlab experiment service: runs, experiments, metrics and traces.
-- Timestamps are integer Unix milliseconds (UTC); the API renders them as RFC 3339.

CREATE TABLE experiments (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT    NOT NULL UNIQUE,
    name        TEXT    NOT NULL,
    tags_json   TEXT    NOT NULL DEFAULT '[]',
    -- The submitted request, as received (for the record; runs carry their resolved scenarios).
    request_json TEXT   NOT NULL,
    created_ms  INTEGER NOT NULL
);

CREATE TABLE runs (
    -- Insertion order: the keyset of pagination ("newest first" is seq descending).
    seq             INTEGER PRIMARY KEY AUTOINCREMENT,
    id              TEXT    NOT NULL UNIQUE,
    experiment_id   TEXT    REFERENCES experiments (id),
    -- Position and column label within the experiment.
    position        INTEGER,
    label           TEXT    NOT NULL,
    name            TEXT    NOT NULL,
    tags_json       TEXT    NOT NULL DEFAULT '[]',
    -- Table 1's controller label: PID, MF-HOSMC, MF-HOSMC-AW, MPC, AMPC, open loop.
    controller      TEXT    NOT NULL,
    -- The label lower-cased without separators ("mfhosmcaw"), so filters accept mf_hosmc_aw too.
    controller_key  TEXT    NOT NULL,
    -- The fully resolved scenario, its SHA-256 and the code that will run it.
    scenario_json   TEXT    NOT NULL,
    scenario_hash   TEXT    NOT NULL,
    code_version    TEXT    NOT NULL,
    duration_s      REAL    NOT NULL,
    idempotency_key TEXT    UNIQUE,
    request_hash    TEXT,
    status          TEXT    NOT NULL DEFAULT 'queued'
                    CHECK (status IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    outcome         TEXT    CHECK (outcome IN ('completed', 'unstable')),
    -- Unstable onset, or where a cancelled run stopped (simulated seconds).
    outcome_time_s  REAL,
    -- Number of claims by a worker (a run handed back at shutdown does not count).
    attempts        INTEGER NOT NULL DEFAULT 0,
    -- The current claim: a worker holds the run while now < lease_expires_ms.
    claim_token     TEXT,
    lease_expires_ms INTEGER,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    progress        REAL    NOT NULL DEFAULT 0,
    error           TEXT,
    wall_time_s     REAL,
    created_ms      INTEGER NOT NULL,
    started_ms      INTEGER,
    finished_ms     INTEGER,
    CHECK ((status = 'running') = (claim_token IS NOT NULL)),
    CHECK (outcome IS NULL OR status = 'done')
);

CREATE INDEX runs_by_status ON runs (status, seq);
CREATE INDEX runs_by_controller ON runs (controller_key, seq);
CREATE INDEX runs_by_experiment ON runs (experiment_id, position);
CREATE INDEX runs_by_lease ON runs (lease_expires_ms) WHERE status = 'running';

CREATE TABLE run_tags (
    run_seq INTEGER NOT NULL REFERENCES runs (seq) ON DELETE CASCADE,
    tag     TEXT    NOT NULL,
    PRIMARY KEY (tag, run_seq)
) WITHOUT ROWID;

-- One queryable row per metric and unit system ("si", or "paper" for Table 1's own units).
-- A NULL value is a NaN (SQLite stores NaN as NULL).
CREATE TABLE metrics (
    run_id TEXT NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    units  TEXT NOT NULL CHECK (units IN ('si', 'paper')),
    name   TEXT NOT NULL,
    value  REAL,
    PRIMARY KEY (run_id, units, name)
) WITHOUT ROWID;

CREATE INDEX metrics_by_name ON metrics (name, units, value);

-- The trace of a run: one row per run ...
CREATE TABLE traces (
    run_id       TEXT    NOT NULL PRIMARY KEY REFERENCES runs (id) ON DELETE CASCADE,
    columns_json TEXT    NOT NULL,
    row_count    INTEGER NOT NULL,
    chunk_rows   INTEGER NOT NULL,
    encoding     TEXT    NOT NULL,
    raw_bytes    INTEGER NOT NULL,
    stored_bytes INTEGER NOT NULL
);

-- ... and its samples, per channel and per chunk of rows (see `trace_codec`).
CREATE TABLE trace_chunks (
    run_id    TEXT    NOT NULL REFERENCES traces (run_id) ON DELETE CASCADE,
    channel   INTEGER NOT NULL,
    chunk     INTEGER NOT NULL,
    first_row INTEGER NOT NULL,
    row_count INTEGER NOT NULL,
    data      BLOB    NOT NULL,
    PRIMARY KEY (run_id, channel, chunk)
) WITHOUT ROWID;

-- Extra time series a run reports (identified parameters and the like), encoded like a trace chunk.
CREATE TABLE run_series (
    run_id TEXT    NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    name   TEXT    NOT NULL,
    points INTEGER NOT NULL,
    time   BLOB    NOT NULL,
    value  BLOB    NOT NULL,
    PRIMARY KEY (run_id, name)
) WITHOUT ROWID;
