//! Storage faults under a running server (issue 10, items 9 and 10): a full disk, and the
//! database file deleted. The full-disk test mounts a small tmpfs, so it needs root (CI runs as
//! root); elsewhere it says why it skipped.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::helpers::{paper_pid, spawn_app_in, spawn_app_with};

/// A tmpfs of `size` mounted on a temporary directory, unmounted when dropped.
struct Tmpfs {
    dir: Arc<tempfile::TempDir>,
}

impl Tmpfs {
    /// `None` (with the reason on stderr) when this process may not mount.
    fn mount(size: &str) -> Option<Tmpfs> {
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("SKIPPED: the full-disk test mounts a tmpfs and needs root");
            return None;
        }
        let dir = Arc::new(tempfile::tempdir().expect("a temporary directory"));
        let mounted = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .status();
        match mounted {
            Ok(status) if status.success() => Some(Tmpfs { dir }),
            other => {
                eprintln!("SKIPPED: mounting a tmpfs failed ({other:?})");
                None
            }
        }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let unmounted = Command::new("umount").arg(self.dir.path()).status();
        if !unmounted.is_ok_and(|status| status.success()) {
            let _ = Command::new("umount")
                .arg("-l")
                .arg(self.dir.path())
                .status();
        }
    }
}

/// Fills the filesystem of `dir` to the last byte; returns the filler's path and size.
fn fill(dir: &Path) -> (PathBuf, u64) {
    let path = dir.join("filler");
    let mut file = std::fs::File::create(&path).expect("the filler file");
    let mut written = 0u64;
    for size in [1 << 20, 4096, 1] {
        let block = vec![0xA5u8; size];
        while file.write_all(&block).is_ok() {
            written += size as u64;
        }
    }
    let _ = file.sync_all();
    (path, written)
}

/// A short simulation (30 000 steps) with a trace of 30 001 rows: a result of a few MB to store.
fn heavy_run(i: usize) -> Value {
    json!({
        "preset": "paper", "controller": "pid", "name": format!("full-disk-{i}"),
        "overrides": {"simulation": {"duration_s": 300.0}}
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_delays_acknowledged_runs_and_refuses_new_ones_with_503() {
    if crate::helpers::sqlite_only("a_full_disk_delays_acknowledged_runs") {
        return;
    }
    let Some(tmpfs) = Tmpfs::mount("64m") else {
        return;
    };
    let app = spawn_app_in(tmpfs.dir.clone(), |config| {
        config.workers = 2;
        config.lease_seconds = 4.0;
        config.reap_interval_seconds = 0.5;
    })
    .await;
    let mut ids = Vec::new();
    for i in 0..6 {
        ids.push(app.submit(&heavy_run(i)).await);
    }
    let (filler, filled) = fill(tmpfs.path());

    // Full for two leases: results cannot be stored (workers hold them and retry until their
    // leases end, then the runs go back to the queue), submissions are refused.
    // ... and until some run has finished simulating and holds its result (at most a minute).
    let filled_at = Instant::now();
    let full_until = filled_at + Duration::from_secs(8);
    let mut retrying = std::collections::BTreeSet::new();
    let mut refused = 0;
    let mut not_ready = 0;
    while Instant::now() < full_until
        || (retrying.is_empty() && filled_at.elapsed() < Duration::from_secs(60))
    {
        let response = app.post_json("/v1/runs", &paper_pid()).await;
        let status = response.status().as_u16();
        let retry_after = response.headers().get("retry-after").cloned();
        let body: Value = response.json().await.unwrap_or(Value::Null);
        assert_eq!(status, 503, "a submission on a full disk: {body}");
        assert!(retry_after.is_some(), "503 with Retry-After: {body}");
        assert!(
            body["detail"].as_str().unwrap_or_default().contains("full"),
            "the cause is named: {body}"
        );
        refused += 1;
        let ready = app.get("/readyz").await;
        assert_eq!(ready.status(), 503, "/readyz on a full disk");
        not_ready += 1;
        for id in &ids {
            let run = app.run(id).await;
            assert_ne!(run["status"], "failed", "no acknowledged run fails: {run}");
            let error = run["error"].as_str().unwrap_or_default();
            if error.contains("not stored yet") && error.contains("full") {
                retrying.insert(id.clone());
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }

    assert!(
        !retrying.is_empty(),
        "some run finished on the full disk and showed why its result waits"
    );
    let full_for = filled_at.elapsed();
    std::fs::remove_file(&filler).expect("space returns");
    let freed = Instant::now();
    let mut ended = Vec::new();
    for id in &ids {
        ended.push(app.wait_until_ended(id).await);
    }
    let drained = freed.elapsed();
    for run in &ended {
        assert_eq!(
            run["status"], "done",
            "every acknowledged run completes: {run}"
        );
        let trace = app
            .get(&format!(
                "/v1/runs/{}/trace?channels=t&max_points=10",
                run["id"].as_str().unwrap()
            ))
            .await;
        assert_eq!(trace.status(), 200, "with its trace");
    }
    let wall: Vec<f64> = ended
        .iter()
        .map(|run| run["wall_time_s"].as_f64().unwrap_or(0.0))
        .collect();
    eprintln!("simulation wall times (s): {wall:.1?}");
    let attempts: Vec<i64> = ended
        .iter()
        .map(|run| run["attempts"].as_i64().unwrap())
        .collect();
    assert!(
        attempts.iter().all(|a| *a == 1),
        "no attempt spent on the full disk: {attempts:?}"
    );
    let ready_again = {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if app.get("/readyz").await.status() == 200 {
                break true;
            }
            if Instant::now() > deadline {
                break false;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    };
    assert!(ready_again, "ready again once writes succeed");
    assert_eq!(app.post_json("/v1/runs", &paper_pid()).await.status(), 202);
    eprintln!(
        "full disk ({filled} filler bytes) for {:.1} s: {refused} submissions refused with 503, \
         /readyz 503 {not_ready} times, {} runs held their results and retried, 6 acknowledged runs done {:.1} s after space returned, \
         attempts {attempts:?}",
        full_for.as_secs_f64(),
        retrying.len(),
        drained.as_secs_f64()
    );
    app.stop().await;
    drop(tmpfs);
}

#[tokio::test]
async fn a_database_deleted_under_the_server_makes_it_not_ready() {
    if crate::helpers::sqlite_only("a_database_deleted_under_the_server_makes_it_not_ready") {
        return;
    }
    let app = spawn_app_with(|_| {}).await;
    assert_eq!(app.get("/readyz").await.status(), 200);
    std::fs::remove_file(&app.database).expect("the database is deleted");
    let response = app.get("/readyz").await;
    assert_eq!(response.status(), 503);
    let body: Value = response.json().await.unwrap();
    assert!(
        body["detail"]
            .as_str()
            .unwrap_or_default()
            .contains("deleted or replaced"),
        "{body}"
    );
    let submitted = app.post_json("/v1/runs", &paper_pid()).await;
    assert_eq!(
        submitted.status(),
        503,
        "nothing is accepted into a deleted file"
    );
    assert!(submitted.headers().contains_key("retry-after"));
    // A new file at the same path is not the database the server opened either.
    std::fs::write(&app.database, b"").unwrap();
    assert_eq!(app.get("/readyz").await.status(), 503);
    app.crash().await;
}
