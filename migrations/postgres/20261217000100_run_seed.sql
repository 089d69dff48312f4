-- The scenario's seed in a column of its own (issue 14), so the metric columns of an experiment
-- never read its runs' scenario text. A u64 seed may exceed BIGINT: it is stored as its decimal
-- digits (TEXT; `store::seed_text`), NULL when the scenario has none (seed 0, which the canonical
-- JSON leaves out). jsonb keeps a number's every digit (numeric).
ALTER TABLE runs ADD COLUMN seed TEXT;

-- Runs stored before: a run stored whole has its seed at `seed`; a batch run stored as
-- replacements of its experiment's base takes the last replacement of `/seed` or of the whole
-- scenario (pointer ''), else the base's seed.
UPDATE runs SET seed = s.seed
  FROM (
    SELECT r.id,
           CASE
               WHEN r.scenario_patch_json IS NULL THEN r.scenario_json::jsonb ->> 'seed'
               WHEN last.pointer IS NOT NULL THEN
                   CASE WHEN last.pointer = '/seed' THEN last.value #>> '{}'
                        ELSE last.value ->> 'seed' END
               ELSE e.base_scenario_json::jsonb ->> 'seed'
           END AS seed
      FROM runs AS r
      LEFT JOIN experiments AS e ON e.id = r.experiment_id
      LEFT JOIN LATERAL (
          SELECT p.item ->> 0 AS pointer, p.item -> 1 AS value
            FROM jsonb_array_elements(r.scenario_patch_json::jsonb) WITH ORDINALITY AS p (item, n)
           WHERE p.item ->> 0 IN ('', '/seed')
           ORDER BY p.n DESC LIMIT 1
      ) AS last ON r.scenario_patch_json IS NOT NULL
  ) AS s
 WHERE runs.id = s.id AND s.seed ~ '^[0-9]+$';
