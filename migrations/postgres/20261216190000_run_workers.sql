-- Which worker ran a run: `worker` names the one that claimed it last (`--name`, by default
-- hostname:pid), and `run_attempts` every attempt's, in order (a run handed back at shutdown keeps
-- its row: that worker did start it).
ALTER TABLE runs ADD COLUMN worker TEXT;
CREATE TABLE run_attempts (
    run_id     TEXT   NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    attempt    BIGINT NOT NULL,
    worker     TEXT   NOT NULL,
    claimed_ms BIGINT NOT NULL,
    PRIMARY KEY (run_id, attempt, claimed_ms)
);
