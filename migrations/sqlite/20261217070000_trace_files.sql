-- Trace chunk data in files of their own (issue 14, throughput with full traces): a stored trace's
-- chunks are written once, as one file under the trace directory (`<database>.traces/` by
-- default), and fsynced before the row of its run commits; the rows stay the index. `traces.file`
-- names the file (relative to the trace directory); a chunk row holds where its bytes lie in it
-- (`data_offset`, `data_length`) and no `data`. Traces stored before this keep their bytes in
-- `data` (and `file` NULL); both forms are read.
ALTER TABLE traces ADD COLUMN file TEXT;

-- SQLite cannot drop a NOT NULL constraint in place: the chunk table is rebuilt, every existing
-- chunk copied as it is.
CREATE TABLE trace_chunks_in_files (
    run_id      TEXT    NOT NULL REFERENCES traces (run_id) ON DELETE CASCADE,
    channel     INTEGER NOT NULL,
    chunk       INTEGER NOT NULL,
    first_row   INTEGER NOT NULL,
    row_count   INTEGER NOT NULL,
    data        BLOB,
    data_offset INTEGER,
    data_length INTEGER,
    CHECK ((data IS NULL) = (data_offset IS NOT NULL AND data_length IS NOT NULL)),
    PRIMARY KEY (run_id, channel, chunk)
) WITHOUT ROWID;
INSERT INTO trace_chunks_in_files (run_id, channel, chunk, first_row, row_count, data)
    SELECT run_id, channel, chunk, first_row, row_count, data FROM trace_chunks;
DROP TABLE trace_chunks;
ALTER TABLE trace_chunks_in_files RENAME TO trace_chunks;
