//! Queries at scale: the synthetic fixture lists as its spec says, and every list filter's query
//! plan (each filter alone and in combinations) searches an index in page order (no full scan of
//! `runs`, no sort of its matches).

use rovlab_server::fixtures::{FixtureSpec, insert_fixture};
use rovlab_server::store::{RunFilter, RunStatus, Store};

fn filters(experiment: &str, tag: &str) -> Vec<(&'static str, RunFilter)> {
    vec![
        (
            "status",
            RunFilter {
                status: Some(RunStatus::Failed),
                ..Default::default()
            },
        ),
        (
            "controller",
            RunFilter {
                controller_key: Some("mpc".into()),
                ..Default::default()
            },
        ),
        (
            "tag",
            RunFilter {
                tag: Some(tag.into()),
                ..Default::default()
            },
        ),
        (
            "experiment",
            RunFilter {
                experiment_id: Some(experiment.into()),
                ..Default::default()
            },
        ),
        (
            "status and controller",
            RunFilter {
                status: Some(RunStatus::Done),
                controller_key: Some("pid".into()),
                ..Default::default()
            },
        ),
        (
            "tag and status",
            RunFilter {
                status: Some(RunStatus::Done),
                tag: Some(tag.into()),
                ..Default::default()
            },
        ),
        (
            "experiment and controller",
            RunFilter {
                experiment_id: Some(experiment.into()),
                controller_key: Some("mpc".into()),
                ..Default::default()
            },
        ),
        (
            "experiment, status and tag",
            RunFilter {
                experiment_id: Some(experiment.into()),
                status: Some(RunStatus::Failed),
                tag: Some(tag.into()),
                ..Default::default()
            },
        ),
    ]
}

#[tokio::test]
async fn every_list_filter_searches_an_index() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("plans.db"), 2).await.unwrap();
    let fixture = insert_fixture(
        &store,
        &FixtureSpec {
            runs: 3_000,
            large_experiment_runs: 1_000,
            small_experiment_runs: 5,
        },
    )
    .await
    .unwrap();
    for (name, filter) in filters(&fixture.large_experiment_id, &fixture.rare_tag) {
        let plan = store.list_runs_plan(&filter).await.unwrap();
        let text = plan.join("; ");
        assert!(
            !plan.iter().any(|step| step.starts_with("SCAN runs")),
            "{name}: a full scan of runs: {text}"
        );
        // A page is read in index order and stops at its size: sorting would read every match.
        assert!(
            !plan.iter().any(|step| step.contains("TEMP B-TREE")),
            "{name}: sorts its matches: {text}"
        );
        assert!(
            plan.iter().any(|step| step.contains("USING INDEX")
                || step.contains("USING COVERING INDEX")
                || step.contains("USING PRIMARY KEY")),
            "{name}: no index: {text}"
        );
    }

    // A comparison table's metrics: the experiment's runs from the experiment index, then each
    // run's metrics as one range of the primary key (not every run's metric of that name, looked
    // up by run; not a seek per units and name).
    let plan = store
        .experiment_metrics_plan(
            &fixture.large_experiment_id,
            &["rmse_z", "rms_thrust_rate_4"],
        )
        .await
        .unwrap();
    let text = plan.join("; ");
    assert!(
        plan.first().is_some_and(
            |step| step.starts_with("SEARCH r USING COVERING INDEX runs_by_experiment_columns")
        ),
        "table metrics: runs of the experiment first, from the index alone: {text}"
    );
    assert!(
        plan.iter()
            .any(|step| step == "SEARCH m USING PRIMARY KEY (run_id=?)"),
        "table metrics: each run's metrics as one range of the key: {text}"
    );
    assert_eq!(plan.len(), 2, "table metrics: no other step: {text}");
    // Metric columns: one query, a row per run. The runs' own columns come from the index alone
    // (no run row with its scenario is read), in position order without a sort, and each named
    // metric is a lookup of the primary key; with the scenarios (drawn parameters) the run rows
    // are read.
    let names = ["rmse_z".to_string(), "rms_thrust_rate_4".to_string()];
    let metric_lookup = "SEARCH m USING PRIMARY KEY (run_id=? AND units=? AND name=?)";
    for (with_whole, runs) in [
        (
            false,
            "SEARCH r USING COVERING INDEX runs_by_experiment_columns (experiment_id=?)",
        ),
        (
            true,
            "SEARCH r USING INDEX runs_by_experiment_columns (experiment_id=?)",
        ),
    ] {
        let plan = store
            .metric_column_runs_plan(&fixture.large_experiment_id, with_whole, &names)
            .await
            .unwrap();
        let text = plan.join("; ");
        assert_eq!(
            plan.first().map(String::as_str),
            Some(runs),
            "metric columns: {text}"
        );
        let lookups = plan
            .iter()
            .filter(|step| step.starts_with(metric_lookup))
            .count();
        assert_eq!(
            lookups,
            names.len(),
            "metric columns: a lookup per name: {text}"
        );
        assert!(
            plan.iter().all(|step| step == runs
                || step.starts_with(metric_lookup)
                || step.starts_with("CORRELATED SCALAR SUBQUERY")),
            "metric columns: no scan, sort or other step: {text}"
        );
    }

    // The fixture is what its spec says.
    let count = |filter: RunFilter| {
        let store = store.clone();
        async move { store.list_runs(&filter, None, 500).await.unwrap().len() }
    };
    let large = count(RunFilter {
        experiment_id: Some(fixture.large_experiment_id.clone()),
        ..Default::default()
    })
    .await;
    assert_eq!(large, 500, "a full page of the large experiment");
    let rare = count(RunFilter {
        tag: Some(fixture.rare_tag.clone()),
        ..Default::default()
    })
    .await;
    assert_eq!(rare, 3, "one run in 1000 is tagged rare");
    let failed = store
        .list_runs(
            &RunFilter {
                status: Some(RunStatus::Failed),
                ..Default::default()
            },
            None,
            500,
        )
        .await
        .unwrap();
    assert!(!failed.is_empty() && failed.iter().all(|run| run.status == RunStatus::Failed));
    assert!(
        failed.windows(2).all(|w| w[0].seq > w[1].seq),
        "newest first"
    );
    store.close().await;
}
