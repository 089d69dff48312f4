-- One row that `/readyz` rewrites to learn whether the database still takes writes (a full disk
-- or a read-only filesystem makes it fail). It holds nothing else.
CREATE TABLE write_probe (
    id    INTEGER PRIMARY KEY CHECK (id = 1),
    at_ms INTEGER NOT NULL
);
