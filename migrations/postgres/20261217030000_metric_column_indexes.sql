-- As in migrations/sqlite/ (see there why): the runs of an experiment in position order with
-- their ids, so the metrics query of an experiment's metric columns is an index-only scan of its
-- runs (SQLite's index also carries label, controller, status, tags and seed; here only the id:
-- a B-tree entry must stay under ~2.7 kB, which 32 tags and a long label could pass). It
-- replaces runs_by_experiment (experiment_id, position).
DROP INDEX runs_by_experiment;
CREATE INDEX runs_by_experiment_columns ON runs (experiment_id, position, seq) INCLUDE (id);

-- One metric of many runs by name, then run (an experiment's runs side by side), with its value:
-- it replaces metrics_by_name (name, units, value), which no query read.
DROP INDEX metrics_by_name;
CREATE INDEX metrics_by_name_run ON metrics (name, units, run_id) INCLUDE (value);
