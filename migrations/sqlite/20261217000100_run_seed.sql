-- The scenario's seed in a column of its own (issue 14), so the metric columns of an experiment
-- never read its runs' scenario text. A u64 seed may exceed an SQL integer (i64): it is stored as
-- its decimal digits (TEXT; `store::seed_text`), NULL when the scenario has none (seed 0, which
-- the canonical JSON leaves out). `->` gives a number's JSON text, every digit kept.
ALTER TABLE runs ADD COLUMN seed TEXT;

-- Runs stored before: a run stored whole has its seed at `$.seed`; a batch run stored as
-- replacements of its experiment's base takes the last replacement of `/seed` or of the whole
-- scenario (pointer ''), else the base's seed.
UPDATE runs SET seed = CASE
    WHEN scenario_patch_json IS NULL THEN
        CASE WHEN json_type(scenario_json, '$.seed') = 'integer' THEN scenario_json -> '$.seed' END
    WHEN EXISTS (SELECT 1 FROM json_each(runs.scenario_patch_json) AS p
                  WHERE p.value ->> '$[0]' IN ('', '/seed')) THEN
        (SELECT CASE
                    WHEN p.value ->> '$[0]' = '/seed' THEN
                        CASE WHEN json_type(p.value, '$[1]') = 'integer' THEN p.value -> '$[1]' END
                    WHEN json_type(p.value, '$[1].seed') = 'integer' THEN p.value -> '$[1].seed'
                END
           FROM json_each(runs.scenario_patch_json) AS p
          WHERE p.value ->> '$[0]' IN ('', '/seed')
          ORDER BY p.key DESC LIMIT 1)
    ELSE
        (SELECT CASE WHEN json_type(e.base_scenario_json, '$.seed') = 'integer'
                     THEN e.base_scenario_json -> '$.seed' END
           FROM experiments AS e WHERE e.id = runs.experiment_id)
END;
