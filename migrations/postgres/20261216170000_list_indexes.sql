-- As in migrations/sqlite/:
-- Listing runs of one experiment newest first (`GET /v1/runs?experiment_id=`) walks this index
-- in order instead of sorting the experiment's runs (runs_by_experiment is in position order,
-- for tables). Checked by the query-plan test (tests/api/queries.rs).
CREATE INDEX runs_by_experiment_seq ON runs (experiment_id, seq);
