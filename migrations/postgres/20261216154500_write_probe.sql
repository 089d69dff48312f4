-- The row `/readyz` rewrites to learn whether the database still takes writes.
CREATE TABLE write_probe (
    id    BIGINT PRIMARY KEY CHECK (id = 1),
    at_ms BIGINT NOT NULL
);
