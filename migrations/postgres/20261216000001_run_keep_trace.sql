-- Whether a run's trace is stored when it ends (see migrations/sqlite/).
ALTER TABLE runs ADD COLUMN keep_trace BOOLEAN NOT NULL DEFAULT TRUE;
