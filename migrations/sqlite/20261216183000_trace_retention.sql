-- Trace retention (issue 14): a run keeps its whole trace, every k-th row of it, or none.
-- `keep_trace` = 0 is "none"; otherwise `trace_decimate` = k (1 is the whole trace). A stored
-- trace records the stride its rows were taken at (`decimation`; its `t` channel holds their times).
ALTER TABLE runs ADD COLUMN trace_decimate INTEGER NOT NULL DEFAULT 1 CHECK (trace_decimate >= 1);
ALTER TABLE traces ADD COLUMN decimation INTEGER NOT NULL DEFAULT 1;
