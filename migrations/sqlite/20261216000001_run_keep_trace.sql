-- Whether a run's trace is stored when it ends (metrics always are). Monte Carlo experiments keep
-- the traces of their first `keep_traces` samples per column only; every earlier run kept its trace.
ALTER TABLE runs ADD COLUMN keep_trace INTEGER NOT NULL DEFAULT 1;
