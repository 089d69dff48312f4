//! The health of the storage under the database: which database errors are storage faults (a
//! full disk, I/O errors, a file that cannot be opened, a busy or locked database), the last
//! fault seen, whether the database file is still the one opened, the free space beside it, and
//! a rate limit for the log lines of a fault that repeats.
//!
//! A full disk must not lose acknowledged runs: submissions are refused (503 + Retry-After)
//! while fewer than [`DISK_RESERVE_BYTES`] are free, `/readyz` reports the cause, and a worker
//! that cannot store a result keeps it and retries (see `worker`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Submissions are refused and the server is not ready while fewer bytes than this are free on
/// the database's filesystem: room kept for the results of runs already accepted (a paper-sized
/// run stores about 0.3 MB; a 20 000-row trace a few MB).
pub const DISK_RESERVE_BYTES: u64 = 8 << 20;
/// A storage fault keeps the server not ready for this long after it was last seen.
pub const FAULT_MEMORY: Duration = Duration::from_secs(5);
/// What 503 answers caused by storage ask clients to wait (s).
pub const STORAGE_RETRY_AFTER_S: u64 = 5;
/// A repeating fault is logged at most once per this interval (with the count suppressed).
pub const FAULT_LOG_INTERVAL: Duration = Duration::from_secs(30);

/// SQLite's primary result codes that mean the storage, not the request, is at fault.
const SQLITE_BUSY: i64 = 5;
const SQLITE_LOCKED: i64 = 6;
const SQLITE_READONLY: i64 = 8;
const SQLITE_IOERR: i64 = 10;
const SQLITE_FULL: i64 = 13;
const SQLITE_CANTOPEN: i64 = 14;

/// PostgreSQL's SQLSTATE classes and codes that mean the server or its storage, not the request,
/// is at fault: a lost connection (08), no resources (53: disk full, out of memory, too many
/// connections), an operator or crash shutdown (57P01-57P03), a serialisation failure or
/// deadlock (40001, 40P01), a read-only standby (25006), a system or I/O error (58).
fn postgres_fault(code: &str) -> bool {
    ["08", "53", "58"]
        .iter()
        .any(|class| code.starts_with(class))
        || ["57P01", "57P02", "57P03", "40001", "40P01", "25006"].contains(&code)
}

/// The cause, when `error` is a storage fault (worth retrying later) rather than a bug.
pub fn fault_cause(error: &sqlx::Error) -> Option<String> {
    match error {
        sqlx::Error::Database(database)
            if database
                .try_downcast_ref::<sqlx::postgres::PgDatabaseError>()
                .is_some() =>
        {
            postgres_fault(&database.code()?).then(|| database.message().to_string())
        }
        sqlx::Error::Database(database) => {
            let code = database.code()?.parse::<i64>().ok()? & 0xff;
            [
                SQLITE_BUSY,
                SQLITE_LOCKED,
                SQLITE_READONLY,
                SQLITE_IOERR,
                SQLITE_FULL,
                SQLITE_CANTOPEN,
            ]
            .contains(&code)
            .then(|| database.message().to_string())
        }
        // A trace file (SQLite's trace directory) that could not be written for want of space.
        sqlx::Error::Io(io) if io.kind() == std::io::ErrorKind::StorageFull => {
            Some(format!("the disk is full: {io}"))
        }
        sqlx::Error::Io(io) => Some(format!("I/O error: {io}")),
        sqlx::Error::PoolTimedOut => Some("the database did not answer in time".into()),
        sqlx::Error::PoolClosed => Some("the database is closed".into()),
        _ => None,
    }
}

/// The device and inode of a file: a file deleted or replaced under the server has other ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileIdentity {
    device: u64,
    inode: u64,
}

fn identity(path: &Path) -> Option<FileIdentity> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(path).ok().map(|metadata| FileIdentity {
            device: metadata.dev(),
            inode: metadata.ino(),
        })
    }
    #[cfg(not(unix))]
    {
        std::fs::metadata(path).ok().map(|_| FileIdentity {
            device: 0,
            inode: 0,
        })
    }
}

/// Bytes free for unprivileged writers on the filesystem holding `path`.
fn free_bytes(path: &Path) -> Option<u64> {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let c_path = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
        let mut stats: libc::statvfs = unsafe { std::mem::zeroed() };
        // SAFETY: `c_path` is a valid C string and `stats` a writable statvfs.
        let result = unsafe { libc::statvfs(c_path.as_ptr(), &mut stats) };
        (result == 0).then(|| stats.f_bavail as u64 * stats.f_frsize as u64)
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        None
    }
}

/// An error naming `what` when fewer than [`DISK_RESERVE_BYTES`] are free at `directory`.
fn check_free(directory: &Path, what: &str) -> Result<(), String> {
    match free_bytes(directory) {
        Some(free) if free < DISK_RESERVE_BYTES => Err(format!(
            "database or disk is full: {free} bytes free on {what}, \
             {DISK_RESERVE_BYTES} kept for the results of accepted runs"
        )),
        _ => Ok(()),
    }
}

/// `path` or its nearest ancestor that exists.
fn existing_ancestor(path: &Path) -> Option<&Path> {
    path.ancestors()
        .find(|dir| !dir.as_os_str().is_empty() && dir.exists())
}

/// What the server knows of its storage; one per store, shared by every part that writes.
#[derive(Debug)]
pub struct StorageHealth {
    database: PathBuf,
    /// A SQLite store's trace directory, when it may be on another filesystem than the database.
    trace_dir: Option<PathBuf>,
    opened: Option<FileIdentity>,
    last_fault: Mutex<Option<(Instant, String)>>,
    /// Claim tokens whose writes the storage refused (a renewal, or the result until the lease
    /// ended): if the claim lapses, the reaper returns its run without counting the attempt.
    lost: Mutex<HashSet<String>>,
}

impl StorageHealth {
    /// The health of a database on a server (PostgreSQL): no local file to watch, no local disk
    /// to measure (the server reports its own faults through errors).
    pub fn remote() -> Self {
        StorageHealth {
            database: PathBuf::new(),
            trace_dir: None,
            opened: None,
            last_fault: Mutex::new(None),
            lost: Mutex::new(HashSet::new()),
        }
    }

    /// Notes the identity of the database file as opened.
    pub fn new(database: &Path) -> Self {
        StorageHealth {
            database: database.to_path_buf(),
            trace_dir: None,
            opened: identity(database),
            last_fault: Mutex::new(None),
            lost: Mutex::new(HashSet::new()),
        }
    }

    /// [`Self::new`], the free space also checked where the trace files go (the nearest
    /// existing directory of `trace_dir`: it is created with the first trace).
    pub fn with_trace_dir(database: &Path, trace_dir: &Path) -> Self {
        StorageHealth {
            trace_dir: Some(trace_dir.to_path_buf()),
            ..Self::new(database)
        }
    }

    /// The database file this health is about.
    pub fn database(&self) -> &Path {
        &self.database
    }

    pub fn record_fault(&self, cause: &str) {
        *self.last_fault.lock().expect("health lock") = Some((Instant::now(), cause.to_string()));
    }

    /// The cause of the last fault, if it was seen within `window`.
    pub fn fault_within(&self, window: Duration) -> Option<String> {
        self.last_fault
            .lock()
            .expect("health lock")
            .as_ref()
            .filter(|(at, _)| at.elapsed() <= window)
            .map(|(_, cause)| cause.clone())
    }

    /// Whether the database file is still the one opened (not deleted, not replaced).
    pub fn check_file(&self) -> Result<(), String> {
        match (self.opened, identity(&self.database)) {
            (Some(opened), Some(now)) if opened == now => Ok(()),
            (None, _) => Ok(()),
            _ => Err(format!(
                "the database file {} was deleted or replaced since the server opened it; \
                 writes go nowhere durable: restart the server",
                self.database.display()
            )),
        }
    }

    /// Whether the reserve is free beside the database.
    pub fn check_space(&self) -> Result<(), String> {
        if self.database.as_os_str().is_empty() {
            return Ok(());
        }
        let directory = self
            .database
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        check_free(directory, "the database's filesystem")?;
        match self.trace_dir.as_deref().and_then(existing_ancestor) {
            Some(traces) => check_free(traces, "the trace files' filesystem"),
            None => Ok(()),
        }
    }

    pub fn note_lost(&self, claim_token: &str) {
        self.lost
            .lock()
            .expect("health lock")
            .insert(claim_token.to_string());
    }

    /// The runs noted by [`Self::note_lost`] since the last call.
    pub fn take_lost(&self) -> Vec<String> {
        self.lost.lock().expect("health lock").drain().collect()
    }
}

/// A rate limit for one kind of log line: the first one passes, then one per interval.
#[derive(Debug)]
pub struct Throttle {
    every: Duration,
    state: Mutex<(Option<Instant>, u64)>,
}

impl Throttle {
    pub const fn new(every: Duration) -> Self {
        Throttle {
            every,
            state: Mutex::new((None, 0)),
        }
    }

    /// `Some(lines suppressed since the last one)` when a line may be written now.
    pub fn allow(&self) -> Option<u64> {
        let mut state = self.state.lock().expect("throttle lock");
        let (last, suppressed) = &mut *state;
        if last.is_some_and(|at| at.elapsed() < self.every) {
            *suppressed += 1;
            return None;
        }
        *last = Some(Instant::now());
        Some(std::mem::take(suppressed))
    }
}

/// Logs a warning about `what` failing with `error` through `throttle`, and records a storage
/// fault in `health`.
pub fn warn_fault(throttle: &Throttle, health: &StorageHealth, what: &str, error: &sqlx::Error) {
    if let Some(cause) = fault_cause(error) {
        health.record_fault(&cause);
    }
    if let Some(suppressed) = throttle.allow() {
        tracing::warn!(%error, suppressed, "{what} failed");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_repeating_line_passes_once_per_interval_and_counts_the_rest() {
        let throttle = Throttle::new(Duration::from_millis(200));
        assert_eq!(throttle.allow(), Some(0));
        for _ in 0..40 {
            assert_eq!(throttle.allow(), None);
        }
        std::thread::sleep(Duration::from_millis(220));
        assert_eq!(throttle.allow(), Some(40));
    }

    #[test]
    fn a_file_replaced_at_the_same_path_is_noticed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db");
        std::fs::write(&path, b"one").unwrap();
        // Held open, as the server holds its database: the inode cannot be reused.
        let _open = std::fs::File::open(&path).unwrap();
        let health = StorageHealth::new(&path);
        assert!(health.check_file().is_ok());
        std::fs::remove_file(&path).unwrap();
        assert!(health.check_file().is_err());
        std::fs::write(&path, b"two").unwrap();
        assert!(health.check_file().is_err());
    }

    #[test]
    fn the_free_space_of_a_trace_directory_not_made_yet_is_its_parent_s() {
        let dir = tempfile::tempdir().unwrap();
        let traces = dir.path().join("db.traces");
        assert_eq!(existing_ancestor(&traces.join("ab")), Some(dir.path()));
        let health = StorageHealth::with_trace_dir(&dir.path().join("db"), &traces);
        assert!(health.check_space().is_ok());
        assert_eq!(health.trace_dir.as_deref(), Some(traces.as_path()));
    }

    #[test]
    fn faults_are_remembered_for_a_window() {
        let health = StorageHealth::new(Path::new("/nonexistent/db"));
        assert_eq!(health.fault_within(FAULT_MEMORY), None);
        health.record_fault("database or disk is full");
        assert_eq!(
            health.fault_within(FAULT_MEMORY).as_deref(),
            Some("database or disk is full")
        );
        assert_eq!(health.fault_within(Duration::ZERO), None);
    }

    #[test]
    fn postgres_connection_and_resource_errors_are_faults_and_constraint_errors_are_not() {
        assert!(postgres_fault("08006"));
        assert!(postgres_fault("53100"));
        assert!(postgres_fault("57P01"));
        assert!(!postgres_fault("23505"));
        assert!(!postgres_fault("42P01"));
    }

    #[test]
    fn lost_runs_are_handed_over_once() {
        let health = StorageHealth::new(Path::new("db"));
        health.note_lost("run_a");
        assert_eq!(health.take_lost(), ["run_a"]);
        assert!(health.take_lost().is_empty());
    }
}
