-- A batch stores its base scenario once and each run the replacements that turn it into the run's
-- scenario (`scenario_patch_json`, a JSON list of [JSON pointer, value]; see `scenario_patch`), so
-- a sweep over a large scenario does not store N copies of it. Such a run's `scenario_json` is
-- empty; runs stored before this, and lone runs, keep their whole scenario there.
ALTER TABLE experiments ADD COLUMN base_scenario_json TEXT;
ALTER TABLE runs ADD COLUMN scenario_patch_json TEXT;

-- `Idempotency-Key` on experiments, as on runs: the same key and request return the same batch.
ALTER TABLE experiments ADD COLUMN idempotency_key TEXT;
ALTER TABLE experiments ADD COLUMN request_hash TEXT;
CREATE UNIQUE INDEX experiments_by_idempotency_key ON experiments (idempotency_key)
    WHERE idempotency_key IS NOT NULL;

-- Who submitted a run (its token's digest, or its address), for the per-client quota of queued runs.
ALTER TABLE runs ADD COLUMN client TEXT;
CREATE INDEX runs_queued_by_client ON runs (client) WHERE status = 'queued';
