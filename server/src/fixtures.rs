//! Synthetic stored runs for query benchmarks and query-plan tests: runs inserted straight into
//! the database (no simulation), ended, with metrics, tags and experiments, spread the way a
//! busy server's would be.

use sqlx::{QueryBuilder, Sqlite};

use rovlab_sim::experiment::metrics::MetricsAccumulator;
use rovlab_sim::experiment::presets::suite;

use crate::store::{SqliteStore, Store, controller_key, seed_text};

/// What to generate.
#[derive(Debug, Clone)]
pub struct FixtureSpec {
    pub runs: usize,
    /// Runs of one large experiment (a sweep over `payload.mass_kg`), among `runs`.
    pub large_experiment_runs: usize,
    /// Runs per small experiment (the rest of the runs are in those, or lone).
    pub small_experiment_runs: usize,
}

impl Default for FixtureSpec {
    fn default() -> Self {
        FixtureSpec {
            runs: 100_000,
            large_experiment_runs: 10_000,
            small_experiment_runs: 5,
        }
    }
}

/// Ids of what was generated.
#[derive(Debug, Clone)]
pub struct Fixture {
    pub large_experiment_id: String,
    /// A small experiment's id.
    pub small_experiment_id: String,
    /// Tags carried by about one run in `tag_period`.
    pub rare_tag: String,
    pub common_tag: String,
}

impl Fixture {
    /// The ids of every fixture (its spec changes only how many runs there are).
    pub fn ids() -> Fixture {
        Fixture {
            large_experiment_id: "exp-fixture-large".into(),
            small_experiment_id: "exp-fixture-small-0".into(),
            rare_tag: "rare".into(),
            common_tag: "fixture".into(),
        }
    }
}

const RUNS_PER_TRANSACTION: usize = 2_000;
const ROWS_PER_INSERT: usize = 400;

/// Deterministic pseudo-random numbers (splitmix64), so fixtures are the same every time.
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

fn unit(seed: u64) -> f64 {
    (mix(seed) >> 11) as f64 / (1u64 << 53) as f64
}

struct SyntheticRun {
    id: String,
    experiment_id: Option<String>,
    position: Option<i64>,
    label: String,
    controller: String,
    status: &'static str,
    tags: Vec<String>,
    scenario: usize,
}

/// Inserts `spec.runs` ended runs with metrics into `store`. Run `i` of the large experiment
/// gets label `payload.mass_kg=<m>`; 90 % of runs are done (with the full metric set, SI and
/// paper), 5 % failed, 5 % cancelled; every run has the tag `fixture`, one in 1000 `rare`.
pub async fn insert_fixture(store: &Store, spec: &FixtureSpec) -> anyhow::Result<Fixture> {
    // (label, JSON, seed column) of each suite scenario.
    let scenarios: Vec<(String, String, Option<String>)> = suite("paper", None)?
        .into_iter()
        .map(|(label, scenario)| {
            let json = serde_json::to_string(&scenario).unwrap_or_default();
            let seed = seed_text((scenario.seed != 0).then_some(scenario.seed));
            (label, json, seed)
        })
        .collect();
    let metrics = MetricsAccumulator::new(0.01).finish(None, 0.0);
    let metric_names: Vec<(&'static str, String)> = metrics
        .values
        .keys()
        .map(|name| ("si", name.clone()))
        .chain(
            metrics
                .paper_units
                .keys()
                .map(|name| ("paper", name.clone())),
        )
        .collect();
    let fixture = Fixture::ids();
    // Bulk rows through SQLite's writer: the query benchmark and plan test are about SQLite.
    let Store::Sqlite(store) = store else {
        anyhow::bail!("query fixtures are written to a SQLite store");
    };
    let writer = store.writer();
    let mut experiments = vec![(
        fixture.large_experiment_id.clone(),
        "large sweep".to_string(),
    )];
    let small_count = (spec.runs - spec.large_experiment_runs.min(spec.runs))
        / 2
        / spec.small_experiment_runs.max(1);
    experiments
        .extend((0..small_count).map(|i| (format!("exp-fixture-small-{i}"), format!("suite {i}"))));
    let mut tx = writer.begin_with("BEGIN IMMEDIATE").await?;
    for batch in experiments.chunks(ROWS_PER_INSERT) {
        let mut insert = QueryBuilder::<Sqlite>::new(
            "INSERT INTO experiments (id, name, tags_json, request_json, created_ms) ",
        );
        insert.push_values(batch, |mut row, (id, name)| {
            row.push_bind(id.clone())
                .push_bind(name.clone())
                .push_bind("[\"fixture\"]")
                .push_bind("{}")
                .push_bind(0_i64);
        });
        insert.build().execute(&mut *tx).await?;
    }
    tx.commit().await?;

    let mut runs = Vec::with_capacity(RUNS_PER_TRANSACTION);
    for i in 0..spec.runs {
        let scenario = i % scenarios.len();
        let (experiment_id, position, label) = if i < spec.large_experiment_runs {
            let mass = 5.0 + (unit(i as u64) * 200.0).round() / 10.0;
            (
                Some(fixture.large_experiment_id.clone()),
                Some(i as i64),
                format!("payload.mass_kg={mass}"),
            )
        } else {
            let k = (i - spec.large_experiment_runs) / spec.small_experiment_runs.max(1);
            if k < small_count {
                let position = (i - spec.large_experiment_runs) % spec.small_experiment_runs.max(1);
                (
                    Some(format!("exp-fixture-small-{k}")),
                    Some(position as i64),
                    scenarios[scenario].0.clone(),
                )
            } else {
                (None, None, scenarios[scenario].0.clone())
            }
        };
        let roll = mix(i as u64 ^ 0xABCD) % 100;
        let status = match roll {
            0..=89 => "done",
            90..=94 => "failed",
            _ => "cancelled",
        };
        let mut tags = vec![fixture.common_tag.clone()];
        if i % 1000 == 7 {
            tags.push(fixture.rare_tag.clone());
        }
        runs.push(SyntheticRun {
            id: format!("run-fixture-{i:06}"),
            experiment_id,
            position,
            label,
            controller: scenarios[scenario].0.clone(),
            status,
            tags,
            scenario,
        });
        if runs.len() == RUNS_PER_TRANSACTION || i + 1 == spec.runs {
            insert_batch(store, &runs, &scenarios, &metric_names, i as u64).await?;
            runs.clear();
        }
    }
    Ok(fixture)
}

async fn insert_batch(
    store: &SqliteStore,
    runs: &[SyntheticRun],
    scenarios: &[(String, String, Option<String>)],
    metric_names: &[(&'static str, String)],
    salt: u64,
) -> anyhow::Result<()> {
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    for batch in runs.chunks(ROWS_PER_INSERT / 4) {
        let mut insert = QueryBuilder::<Sqlite>::new(
            "INSERT INTO runs (id, experiment_id, position, label, name, tags_json, controller, controller_key, \
             scenario_json, scenario_hash, code_version, duration_s, status, outcome, attempts, progress, \
             wall_time_s, created_ms, started_ms, finished_ms, seed) ",
        );
        insert.push_values(batch, |mut row, run| {
            let done = run.status == "done";
            row.push_bind(run.id.clone())
                .push_bind(run.experiment_id.clone())
                .push_bind(run.position)
                .push_bind(run.label.clone())
                .push_bind(run.label.clone())
                .push_bind(serde_json::to_string(&run.tags).unwrap_or_default())
                .push_bind(run.controller.clone())
                .push_bind(controller_key(&run.controller))
                .push_bind(scenarios[run.scenario].1.clone())
                .push_bind(format!("{:064x}", run.scenario))
                .push_bind("fixture")
                .push_bind(70.0)
                .push_bind(run.status)
                .push_bind(done.then_some("completed"))
                .push_bind(1_i64)
                .push_bind(if done { 1.0 } else { 0.5 })
                .push_bind(done.then_some(0.006))
                .push_bind(0_i64)
                .push_bind(Some(0_i64))
                .push_bind(Some(1_i64))
                .push_bind(scenarios[run.scenario].2.clone());
        });
        insert.build().execute(&mut *tx).await?;
    }
    let tags: Vec<(&str, &str)> = runs
        .iter()
        .flat_map(|run| {
            run.tags
                .iter()
                .map(move |tag| (run.id.as_str(), tag.as_str()))
        })
        .collect();
    for batch in tags.chunks(ROWS_PER_INSERT) {
        let mut insert =
            QueryBuilder::<Sqlite>::new("INSERT INTO run_tags (run_seq, tag) SELECT seq, t FROM (");
        let mut first = true;
        for (id, tag) in batch {
            if !first {
                insert.push(" UNION ALL ");
            }
            first = false;
            insert
                .push("SELECT ")
                .push_bind(id.to_string())
                .push(" AS id, ")
                .push_bind(tag.to_string())
                .push(" AS t");
        }
        insert.push(") JOIN runs USING (id)");
        insert.build().execute(&mut *tx).await?;
    }
    let metrics: Vec<(&str, &str, &str, f64)> = runs
        .iter()
        .enumerate()
        .filter(|(_, run)| run.status == "done")
        .flat_map(|(r, run)| {
            metric_names
                .iter()
                .enumerate()
                .map(move |(m, (units, name))| {
                    let value = unit(salt.wrapping_mul(1_000_003) ^ ((r as u64) << 8) ^ m as u64);
                    (run.id.as_str(), *units, name.as_str(), value)
                })
        })
        .collect();
    for batch in metrics.chunks(ROWS_PER_INSERT) {
        let mut insert =
            QueryBuilder::<Sqlite>::new("INSERT INTO metrics (run_id, units, name, value) ");
        insert.push_values(batch, |mut row, (id, units, name, value)| {
            row.push_bind(id.to_string())
                .push_bind(*units)
                .push_bind(name.to_string())
                .push_bind(*value);
        });
        insert.build().execute(&mut *tx).await?;
    }
    tx.commit().await?;
    Ok(())
}
