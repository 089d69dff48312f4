-- Trace retention (see migrations/sqlite/): `keep_trace` false is "none"; otherwise
-- `trace_decimate` = k keeps every k-th row (1 is the whole trace); a stored trace records its
-- stride (`decimation`).
ALTER TABLE runs ADD COLUMN trace_decimate BIGINT NOT NULL DEFAULT 1 CHECK (trace_decimate >= 1);
ALTER TABLE traces ADD COLUMN decimation BIGINT NOT NULL DEFAULT 1;
