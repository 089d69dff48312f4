//! The storage's health as the store sees it: the shared [`StorageHealth`] and a probe write.

use std::sync::Arc;
use std::time::Duration;

use super::{DbResult, SqliteStore};
use crate::clock::now_ms;
use crate::storage::StorageHealth;

/// A probe write that takes longer than this counts as failed (the writer is stuck or starved).
const PROBE_TIMEOUT: Duration = Duration::from_secs(2);

impl SqliteStore {
    /// What is known of the storage under this database (shared by every clone).
    pub fn health(&self) -> &Arc<StorageHealth> {
        &self.health
    }

    /// Rewrites the one row of `write_probe` through the writer connection.
    pub async fn probe_write(&self) -> DbResult<()> {
        let write = async {
            let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
            sqlx::query(
                "INSERT INTO write_probe (id, at_ms) VALUES (1, ?) \
                 ON CONFLICT (id) DO UPDATE SET at_ms = excluded.at_ms",
            )
            .bind(now_ms())
            .execute(&mut *tx)
            .await?;
            tx.commit().await
        };
        match tokio::time::timeout(PROBE_TIMEOUT, write).await {
            Ok(result) => result,
            Err(_) => Err(sqlx::Error::PoolTimedOut),
        }
    }
}
