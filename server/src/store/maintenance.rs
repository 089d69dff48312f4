//! Keeping the database its size: WAL checkpoints that complete under load, and the return of
//! the pages that deleted runs freed.
//!
//! The writer never checkpoints on commit (`wal_autocheckpoint = 0`: a checkpoint after a commit
//! would stall every submission queued behind it). Instead [`Store::maintain`], called every few
//! hundred milliseconds, first copies the WAL into the database from a connection of its own
//! (`PASSIVE`: it never blocks the writer), and once the WAL holds more than
//! [`WAL_RESTART_BYTES`] asks the writer for a `RESTART` checkpoint: it waits (at most
//! [`RESTART_WAIT`]) for readers on older snapshots to finish, copies what the passive pass could
//! not, and makes the next commit write the WAL from its start again, so the file stops growing.
//! A passive checkpoint alone can be starved for ever by overlapping readers (a 2.59 GB WAL after
//! 3000 runs read back while they were written).
//!
//! The file is then reused from its start, not cut back: `journal_size_limit` is
//! [`JOURNAL_SIZE_LIMIT_BYTES`], the bound the load test holds it to. SQLite cuts the file back
//! inside the commit that follows a restart, on the writer's thread, and on a filesystem mounted
//! with `discard` (this machine's ext4) freeing its blocks waits for the device: with a 16 MB
//! limit each cut held the writer, and every submission behind it, for 25-40 ms (`perf`:
//! `walLimitSize` → `ftruncate` → `blkdev_issue_discard`).
//!
//! The database is in `auto_vacuum = INCREMENTAL` mode: pages freed by deletions go to a free
//! list that [`Store::maintain`] hands back to the filesystem [`VACUUM_PAGES_PER_PASS`] at a
//! time (a bounded write on the writer), so repeated submit/delete cycles do not grow the file.

use std::path::{Path, PathBuf};
use std::time::Duration;

use sqlx::Row;

use super::{DbResult, SqliteStore};

/// A WAL holding more than this gets a `RESTART` checkpoint from the writer.
pub const WAL_RESTART_BYTES: u64 = 16 << 20;
/// What the WAL file is cut back to after a restart when it is larger (`PRAGMA
/// journal_size_limit`); a smaller file is reused as it is (see the module docs).
pub const JOURNAL_SIZE_LIMIT_BYTES: u64 = 64 << 20;
/// Bytes of one WAL frame: a 4 KiB page (the store's page size) and its 24-byte header.
const WAL_FRAME_BYTES: u64 = 4096 + 24;
/// Longest time a `RESTART` checkpoint waits for readers on older snapshots; the writer is
/// held meanwhile, so it is short, and a busy checkpoint is simply tried again next pass.
pub const RESTART_WAIT: Duration = Duration::from_millis(50);
/// Free pages returned to the filesystem per pass (4 MB of 4 KiB pages).
pub const VACUUM_PAGES_PER_PASS: i64 = 1024;
/// Fewer free pages than this are left for SQLite to reuse.
const VACUUM_MIN_FREE_PAGES: i64 = 256;
/// The writer's busy timeout outside a restart (as set when the store opens).
const WRITER_BUSY_TIMEOUT: Duration = Duration::from_secs(5);

/// What one [`Store::maintain`] pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Maintenance {
    /// The WAL file's size after the pass.
    pub wal_bytes: u64,
    /// A `RESTART` checkpoint completed (the next commit writes the WAL from its start).
    pub restarted: bool,
    /// Free pages returned to the filesystem.
    pub vacuumed_pages: i64,
}

/// The `-wal` file beside `database`.
pub fn wal_path(database: &Path) -> PathBuf {
    let mut wal = database.as_os_str().to_owned();
    wal.push("-wal");
    PathBuf::from(wal)
}

impl SqliteStore {
    /// Checkpoints the WAL and returns freed pages; see the module docs.
    pub async fn maintain(&self) -> DbResult<Maintenance> {
        let frames = self.checkpoint_frames().await?;
        let mut done = Maintenance {
            wal_bytes: self.wal_bytes(),
            ..Default::default()
        };
        // What the WAL holds, not the file's size: the file keeps its size after a restart.
        if frames * WAL_FRAME_BYTES > WAL_RESTART_BYTES {
            done.restarted = self.restart_wal().await?;
            done.wal_bytes = self.wal_bytes();
        }
        done.vacuumed_pages = self.vacuum_some().await?;
        Ok(done)
    }

    /// Copies committed pages from the WAL into the database without blocking the writer
    /// (`PASSIVE`, on a connection of its own).
    pub async fn checkpoint(&self) -> DbResult<()> {
        self.checkpoint_frames().await.map(drop)
    }

    /// [`Self::checkpoint`], returning the frames the WAL held as the pass began.
    async fn checkpoint_frames(&self) -> DbResult<u64> {
        let row = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
            .fetch_one(&self.checkpointer)
            .await?;
        // (busy, frames in the WAL, frames copied into the database); -1 outside WAL mode.
        Ok(u64::try_from(row.try_get::<i64, _>(1)?).unwrap_or(0))
    }

    /// A `RESTART` checkpoint on the writer connection, waiting at most [`RESTART_WAIT`] for
    /// readers; false when they were still busy.
    async fn restart_wal(&self) -> DbResult<bool> {
        let mut writer = self.writer.acquire().await?;
        set_busy_timeout(&mut writer, RESTART_WAIT).await?;
        let result = sqlx::query("PRAGMA wal_checkpoint(RESTART)")
            .fetch_one(&mut *writer)
            .await;
        set_busy_timeout(&mut writer, WRITER_BUSY_TIMEOUT).await?;
        // The first column is 1 when the checkpoint could not complete (readers or a checkpointer).
        Ok(result?.try_get::<i64, _>(0)? == 0)
    }

    /// Returns up to [`VACUUM_PAGES_PER_PASS`] free pages to the filesystem when enough are free.
    async fn vacuum_some(&self) -> DbResult<i64> {
        let free: i64 = sqlx::query_scalar("PRAGMA freelist_count")
            .fetch_one(&self.reader)
            .await?;
        if free < VACUUM_MIN_FREE_PAGES {
            return Ok(0);
        }
        let pages = free.min(VACUUM_PAGES_PER_PASS);
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "PRAGMA incremental_vacuum({pages})"
        )))
        .execute(&self.writer)
        .await?;
        Ok(pages)
    }

    /// Bytes of the WAL file now (0 when there is none).
    pub fn wal_bytes(&self) -> u64 {
        std::fs::metadata(wal_path(self.health.database())).map_or(0, |m| m.len())
    }

    /// Bytes of the database file now, without its WAL.
    pub fn database_bytes(&self) -> u64 {
        std::fs::metadata(self.health.database()).map_or(0, |m| m.len())
    }

    /// Makes an older database incremental-vacuum capable: `auto_vacuum` takes effect on an
    /// existing file only through a `VACUUM` (once; a new database gets it before its first table).
    pub(super) async fn enable_incremental_vacuum(&self) -> DbResult<()> {
        let mode: i64 = sqlx::query_scalar("PRAGMA auto_vacuum")
            .fetch_one(&self.writer)
            .await?;
        const INCREMENTAL: i64 = 2;
        if mode != INCREMENTAL {
            sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
                .execute(&self.writer)
                .await?;
            sqlx::query("VACUUM").execute(&self.writer).await?;
        }
        Ok(())
    }
}

async fn set_busy_timeout(
    connection: &mut sqlx::SqliteConnection,
    timeout: Duration,
) -> DbResult<()> {
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "PRAGMA busy_timeout = {}",
        timeout.as_millis()
    )))
    .execute(connection)
    .await
    .map(|_| ())
}
