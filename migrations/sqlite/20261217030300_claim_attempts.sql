-- A claim (`queue::claim_beyond_as`: queued → running) records its attempt here, so the claim is
-- one statement, one trip to the writer connection's thread.
CREATE TRIGGER run_attempts_on_claim AFTER UPDATE OF status ON runs
WHEN OLD.status = 'queued' AND NEW.status = 'running' BEGIN
    INSERT INTO run_attempts (run_id, attempt, worker, claimed_ms)
        VALUES (NEW.id, NEW.attempts, COALESCE(NEW.worker, ''), NEW.started_ms);
END;
