-- Metric rows are read by their primary key (run_id, units, name) only (issue 14, throughput).
--
-- metrics_by_name_run (name, units, run_id, value), added by 20261217030000 for an experiment's
-- metric columns, put each of a run's ~40 metric rows in a leaf page of its own (one per name and
-- units, where the run's id sorts last): every stored result rewrote some 42 index leaf pages, four
-- or five of them per metric row against the primary key's one or two, in the WAL and again at the
-- checkpoint. Without it the SQLite threads' CPU per metrics-only run fell 1.25-1.33 → 0.80-0.84 ms
-- in the throughput bench. The metric columns look each run's metrics up by primary key instead.
DROP INDEX metrics_by_name_run;
