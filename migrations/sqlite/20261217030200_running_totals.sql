-- Running totals for `/metrics`, kept by triggers in the transactions that change them, so a
-- scrape reads a few rows instead of counting every run (`GROUP BY status`) and summing every
-- trace: those scans grow with the database (at 100 000 runs, tens of milliseconds of reader time
-- per scrape), and a client polling `/metrics` often paid them each time. Foreign-key cascades
-- (deleting a run deletes its trace) fire the triggers too.
CREATE TABLE run_status_counts (
    status TEXT    NOT NULL PRIMARY KEY,
    runs   INTEGER NOT NULL
) WITHOUT ROWID;
INSERT INTO run_status_counts (status, runs) SELECT status, COUNT(*) FROM runs GROUP BY status;

CREATE TRIGGER run_status_counts_insert AFTER INSERT ON runs BEGIN
    INSERT INTO run_status_counts (status, runs) VALUES (NEW.status, 1)
        ON CONFLICT (status) DO UPDATE SET runs = runs + 1;
END;
CREATE TRIGGER run_status_counts_update AFTER UPDATE OF status ON runs
WHEN OLD.status IS NOT NEW.status BEGIN
    UPDATE run_status_counts SET runs = runs - 1 WHERE status = OLD.status;
    INSERT INTO run_status_counts (status, runs) VALUES (NEW.status, 1)
        ON CONFLICT (status) DO UPDATE SET runs = runs + 1;
END;
CREATE TRIGGER run_status_counts_delete AFTER DELETE ON runs BEGIN
    UPDATE run_status_counts SET runs = runs - 1 WHERE status = OLD.status;
END;

CREATE TABLE trace_totals (
    id           INTEGER PRIMARY KEY CHECK (id = 1),
    raw_bytes    INTEGER NOT NULL,
    stored_bytes INTEGER NOT NULL
);
INSERT INTO trace_totals (id, raw_bytes, stored_bytes)
    SELECT 1, COALESCE(SUM(raw_bytes), 0), COALESCE(SUM(stored_bytes), 0) FROM traces;

CREATE TRIGGER trace_totals_insert AFTER INSERT ON traces BEGIN
    UPDATE trace_totals SET raw_bytes = raw_bytes + NEW.raw_bytes,
        stored_bytes = stored_bytes + NEW.stored_bytes WHERE id = 1;
END;
CREATE TRIGGER trace_totals_update AFTER UPDATE OF raw_bytes, stored_bytes ON traces BEGIN
    UPDATE trace_totals SET raw_bytes = raw_bytes - OLD.raw_bytes + NEW.raw_bytes,
        stored_bytes = stored_bytes - OLD.stored_bytes + NEW.stored_bytes WHERE id = 1;
END;
CREATE TRIGGER trace_totals_delete AFTER DELETE ON traces BEGIN
    UPDATE trace_totals SET raw_bytes = raw_bytes - OLD.raw_bytes,
        stored_bytes = stored_bytes - OLD.stored_bytes WHERE id = 1;
END;
