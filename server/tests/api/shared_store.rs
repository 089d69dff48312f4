//! The queue's guarantees when several nodes share one store: many claimers at once never take a
//! run twice, reapers running at once return each expired lease once, and (PostgreSQL) nodes
//! starting at once migrate the database once. Run on the backend of `ROVLAB_TEST_DATABASE`.

use std::collections::HashSet;
use std::time::Duration;

use rovlab_server::queue;
use rovlab_server::store::{RunStatus, Store};

use crate::durability::{finished, new_run};
use crate::helpers::{test_database, test_postgres};

/// Opens `nodes` stores on one database, as that many processes would.
async fn nodes(dir: &std::path::Path, nodes: usize) -> Vec<Store> {
    let database = test_database(dir, "shared.db").await;
    let first = Store::open(&database, 2).await.unwrap();
    let mut stores = vec![first];
    for _ in 1..nodes {
        stores.push(Store::open(&database, 2).await.unwrap());
    }
    stores
}

#[tokio::test]
async fn eight_claimers_on_four_nodes_take_every_run_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let stores = nodes(dir.path(), 4).await;
    let runs: Vec<_> = (0..60).map(|i| new_run(&format!("run_{i:02}"))).collect();
    stores[0].insert_runs(None, &runs, 1000).await.unwrap();
    let mut claimers = tokio::task::JoinSet::new();
    for claimer in 0..8 {
        let store = stores[claimer % stores.len()].clone();
        claimers.spawn(async move {
            let mut mine = Vec::new();
            while let Some(claim) = queue::claim(&store, Duration::from_secs(30)).await.unwrap() {
                assert!(queue::finish(&store, &claim, &finished()).await.unwrap());
                mine.push(claim.run_id);
            }
            mine
        });
    }
    let mut claimed = Vec::new();
    while let Some(mine) = claimers.join_next().await {
        claimed.extend(mine.unwrap());
    }
    let distinct: HashSet<_> = claimed.iter().collect();
    assert_eq!(claimed.len(), 60, "every run claimed once: {claimed:?}");
    assert_eq!(distinct.len(), 60);
    for run in &runs {
        let stored = stores[1].get_run(&run.id).await.unwrap().unwrap();
        assert_eq!(stored.status, RunStatus::Done);
        assert_eq!(stored.attempts, 1);
        assert_eq!(stores[2].metrics(&run.id).await.unwrap().len(), 1);
    }
    for store in &stores {
        store.close().await;
    }
}

#[tokio::test]
async fn reapers_on_three_nodes_at_once_return_each_expired_lease_once() {
    let dir = tempfile::tempdir().unwrap();
    let stores = nodes(dir.path(), 3).await;
    let runs: Vec<_> = (0..20)
        .map(|i| new_run(&format!("lapsed_{i:02}")))
        .collect();
    stores[0].insert_runs(None, &runs, 1000).await.unwrap();
    let lease = Duration::from_millis(30);
    while queue::claim(&stores[0], lease).await.unwrap().is_some() {}
    tokio::time::sleep(Duration::from_millis(60)).await;
    let reapers: Vec<_> = stores
        .iter()
        .map(|store| {
            let store = store.clone();
            tokio::spawn(async move { queue::reap_expired(&store, 3).await.unwrap() })
        })
        .collect();
    let mut requeued = Vec::new();
    for reaper in reapers {
        let reaped = reaper.await.unwrap();
        assert!(reaped.failed.is_empty() && reaped.cancelled.is_empty());
        requeued.extend(reaped.requeued);
    }
    requeued.sort();
    let expected: Vec<String> = runs.iter().map(|run| run.id.clone()).collect();
    assert_eq!(
        requeued, expected,
        "each lapsed run returned by exactly one reaper"
    );
    assert_eq!(queue::depth(&stores[2]).await.unwrap(), 20);
    for store in &stores {
        store.close().await;
    }
}

#[tokio::test]
async fn nodes_starting_at_once_migrate_a_new_database_once() {
    let Some(_) = test_postgres() else {
        eprintln!("SKIPPED on SQLite: concurrent migration is PostgreSQL's advisory lock");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let database = test_database(dir.path(), "fresh.db").await;
    let opening: Vec<_> = (0..4)
        .map(|_| {
            let database = database.clone();
            tokio::spawn(async move { Store::open(&database, 1).await })
        })
        .collect();
    let mut stores = Vec::new();
    for open in opening {
        stores.push(open.await.unwrap().expect("every node starts"));
    }
    let url = database.to_string_lossy().into_owned();
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
        .fetch_one(&pool)
        .await
        .unwrap();
    let files = std::fs::read_dir(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../migrations/postgres"
    ))
    .unwrap()
    .count() as i64;
    assert_eq!(applied, files, "each migration applied once");
    pool.close().await;
    for store in &stores {
        store.close().await;
    }
}
