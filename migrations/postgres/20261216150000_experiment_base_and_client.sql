-- A batch's base scenario and its runs' patches; experiment idempotency keys; the submitting
-- client (see migrations/sqlite/).
ALTER TABLE experiments ADD COLUMN base_scenario_json TEXT;
ALTER TABLE runs ADD COLUMN scenario_patch_json TEXT;

ALTER TABLE experiments ADD COLUMN idempotency_key TEXT;
ALTER TABLE experiments ADD COLUMN request_hash TEXT;
CREATE UNIQUE INDEX experiments_by_idempotency_key ON experiments (idempotency_key)
    WHERE idempotency_key IS NOT NULL;

ALTER TABLE runs ADD COLUMN client TEXT;
CREATE INDEX runs_queued_by_client ON runs (client) WHERE status = 'queued';
