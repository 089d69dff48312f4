-- The metric columns of an experiment (issue 14) read two indexes and no table row, ~500 pages
-- for 10 000 runs and two metrics, which stay in a reader's 16 MiB page cache (before: ~20 000
-- pages, a run row and a metric leaf page per run, read again through pread on every request).
--
-- The runs of an experiment in position order with what its metric columns show: a run row holds
-- its scenario (~3 kB when stored whole), so 10 000 of them (~40 MB) did not fit the cache. This
-- is runs_by_experiment (experiment_id, position) extended, so it replaces it (one index to keep
-- up on insert as before; a status change now updates it too).
DROP INDEX runs_by_experiment;
CREATE INDEX runs_by_experiment_columns
    ON runs (experiment_id, position, seq, id, label, controller, status, tags_json, seed);

-- One metric of many runs: by name, then run, so an experiment's runs (ids made together, UUIDv7
-- in time order) have theirs side by side, a few pages per metric, instead of one primary-key
-- leaf page per run (a run's ~60 metric rows fill most of a page). It replaces metrics_by_name
-- (name, units, value), which no query read; the metric rows' primary key (run_id, units, name)
-- still serves a run's own metrics and the comparison tables.
DROP INDEX metrics_by_name;
CREATE INDEX metrics_by_name_run ON metrics (name, units, run_id, value);
