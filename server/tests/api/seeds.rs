//! The `runs.seed` column (issue 14): a u64 seed reads back with every digit through the metric
//! columns (JSON and CSV), a run without one has none, and a database from before the column
//! gets its runs' seeds backfilled by the migration (both backends).

use std::path::Path;
use std::sync::Arc;

use serde_json::{Value, json};

use crate::helpers::{TestApp, paper_pid_scenario, spawn_app, spawn_app_in, test_database};

/// The last migration before `runs.seed`: a database at it holds no seeds.
const BEFORE_SEED: i64 = 20261217000100;

/// The `seed` cells of the metric columns as JSON values and as CSV cells, in the runs' order.
async fn seeds(app: &TestApp, experiment: &str) -> (Vec<Value>, Vec<String>) {
    let path = format!("/v1/experiments/{experiment}/metrics?names=rmse_z");
    let json = app.get_json(&path).await;
    let from_json = json["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|row| row["seed"].clone())
        .collect();
    let response = app.get(&format!("{path}&format=csv")).await;
    assert_eq!(response.status(), 200);
    let csv = response.text().await.unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = header
        .iter()
        .position(|h| *h == "seed")
        .expect("a seed column");
    let from_csv = lines
        .map(|line| line.split(',').nth(column).unwrap().to_string())
        .collect();
    (from_json, from_csv)
}

#[tokio::test]
async fn a_u64_max_seed_and_no_seed_read_back_exactly_as_json_and_csv() {
    let app = spawn_app().await;
    let mut base = paper_pid_scenario();
    base["simulation"]["duration_s"] = json!(40.0);
    assert!(base.get("seed").is_none(), "the paper scenario has no seed");
    // The first run is the batch's base; the others are stored as replacements of it.
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({
                "base": base,
                "runs": [
                    {"label": "max", "overrides": {"seed": u64::MAX}},
                    {"label": "none", "overrides": {}},
                    {"label": "five", "overrides": {"seed": 5}},
                    {"label": "max-again", "overrides": {"seed": u64::MAX}}
                ]
            }),
        )
        .await;
    let status = response.status();
    let body: Value = response.json().await.unwrap();
    assert_eq!(status, 202, "{body}");
    let experiment = body["id"].as_str().unwrap();
    for id in body["run_ids"].as_array().unwrap() {
        app.wait_until_ended(id.as_str().unwrap()).await;
    }
    let (from_json, from_csv) = seeds(&app, experiment).await;
    assert_eq!(
        from_json,
        [json!(u64::MAX), Value::Null, json!(5), json!(u64::MAX)]
    );
    assert_eq!(
        from_csv,
        ["18446744073709551615", "", "5", "18446744073709551615"]
    );
    app.stop().await;
}

/// Applies the migrations before `runs.seed` to the test's database and stores, as a server of
/// that version would, an experiment whose runs hold their seeds in every stored form.
async fn old_store_with_runs(database: &Path) {
    let backend = if database.to_string_lossy().starts_with("postgres") {
        "postgres"
    } else {
        "sqlite"
    };
    let directory = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../migrations")
        .join(backend);
    let mut migrator = sqlx::migrate::Migrator::new(directory).await.unwrap();
    let before: Vec<_> = migrator
        .migrations
        .iter()
        .filter(|m| m.version < BEFORE_SEED)
        .cloned()
        .collect();
    assert!(
        before.len() < migrator.migrations.len(),
        "the seed migration exists"
    );
    migrator.migrations = before.into();
    let max = u64::MAX;
    let mut statements = vec![
        "INSERT INTO experiments (id, name, request_json, base_scenario_json, created_ms) \
         VALUES ('exp-old', 'old', '{}', '{\"a\":1,\"seed\":77}', 0)"
            .to_string(),
    ];
    // (id, whole scenario or '', patch or NULL): the seed each should get is in `expected`.
    let runs = [
        (
            "whole-max",
            format!("'{{\"a\":1,\"seed\":{max}}}'"),
            "NULL".to_string(),
        ),
        ("whole-none", "'{\"a\":1}'".into(), "NULL".into()),
        (
            "patch-seed",
            "''".into(),
            format!("'[[\"/a\",2],[\"/seed\",{max}]]'"),
        ),
        ("patch-base", "''".into(), "'[[\"/a\",2]]'".into()),
        (
            "patch-root",
            "''".into(),
            "'[[\"\",{\"a\":1,\"seed\":5}]]'".into(),
        ),
        (
            "patch-root-none",
            "''".into(),
            "'[[\"\",{\"a\":1}]]'".into(),
        ),
    ];
    for (position, (id, whole, patch)) in runs.iter().enumerate() {
        statements.push(format!(
            "INSERT INTO runs (id, experiment_id, position, label, name, controller, controller_key, \
             scenario_json, scenario_patch_json, scenario_hash, code_version, duration_s, status, \
             created_ms, finished_ms) \
             VALUES ('{id}', 'exp-old', {position}, '{id}', '', 'PID', 'pid', {whole}, {patch}, '0', \
             'old', 1.0, 'cancelled', 0, 0)"
        ));
    }
    if backend == "postgres" {
        let pool = sqlx::PgPool::connect(&database.to_string_lossy())
            .await
            .unwrap();
        migrator.run(&pool).await.unwrap();
        for statement in statements {
            sqlx::query(sqlx::AssertSqlSafe(statement))
                .execute(&pool)
                .await
                .unwrap();
        }
        pool.close().await;
    } else {
        let options = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(database)
            .create_if_missing(true);
        let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
        migrator.run(&pool).await.unwrap();
        for statement in statements {
            sqlx::query(sqlx::AssertSqlSafe(statement))
                .execute(&pool)
                .await
                .unwrap();
        }
        pool.close().await;
    }
}

#[tokio::test]
async fn runs_stored_before_the_seed_column_get_their_seeds_backfilled() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let database = test_database(dir.path(), "rovlab.db").await;
    old_store_with_runs(&database).await;
    // The server migrates the old store when it opens it.
    let app = spawn_app_in(dir, |_| {}).await;
    let (from_json, from_csv) = seeds(&app, "exp-old").await;
    assert_eq!(
        from_json,
        [
            json!(u64::MAX),
            Value::Null,
            json!(u64::MAX),
            json!(77),
            json!(5),
            Value::Null
        ]
    );
    assert_eq!(
        from_csv,
        [
            "18446744073709551615",
            "",
            "18446744073709551615",
            "77",
            "5",
            ""
        ]
    );
    app.stop().await;
}
