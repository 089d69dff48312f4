//! Deleting runs and experiments, and renaming and retagging them.
//!
//! A run's metrics, trace (with its chunks), series and tags go with it through the schema's
//! `ON DELETE CASCADE`; an experiment's runs are deleted with it, in the same transaction. A run
//! deleted while a worker holds it cannot come back: the worker's next renewal or its attempt to
//! store the result names the run's claim token, matches no row, and the result is discarded.
//! The files of deleted traces (`trace_files`) are unlinked once the deletion has committed.

use sqlx::Row;

use super::{DbResult, RunStatus, SqliteStore, decode_error};

/// A rename or retag; `None` leaves the field as it is. `tags` replaces the whole set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Patch {
    pub name: Option<String>,
    pub tags: Option<Vec<String>>,
}

/// A deleted run: its id and the status it had.
#[derive(Debug, Clone, PartialEq)]
pub struct DeletedRun {
    pub id: String,
    pub status: RunStatus,
}

fn deleted_run(row: &sqlx::sqlite::SqliteRow) -> DbResult<DeletedRun> {
    let status: String = row.try_get("status")?;
    Ok(DeletedRun {
        id: row.try_get("id")?,
        status: status
            .parse()
            .map_err(|_| decode_error("status", &status))?,
    })
}

fn tags_json(tags: &[String]) -> String {
    serde_json::to_string(tags).unwrap_or_else(|_| "[]".into())
}

impl SqliteStore {
    /// Deletes a run and everything stored about it; `None` when there is no such run.
    pub async fn delete_run(&self, id: &str) -> DbResult<Option<DeletedRun>> {
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        let files: Vec<String> =
            sqlx::query_scalar("SELECT file FROM traces WHERE run_id = ? AND file IS NOT NULL")
                .bind(id)
                .fetch_all(&mut *tx)
                .await?;
        let row = sqlx::query("DELETE FROM runs WHERE id = ? RETURNING id, status")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        tx.commit().await?;
        self.remove_trace_files(files).await;
        row.as_ref().map(deleted_run).transpose()
    }

    /// Deletes an experiment and its runs; `None` when there is no such experiment.
    pub async fn delete_experiment(&self, id: &str) -> DbResult<Option<Vec<DeletedRun>>> {
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        let files: Vec<String> = sqlx::query_scalar(
            "SELECT t.file FROM runs r JOIN traces t ON t.run_id = r.id \
             WHERE r.experiment_id = ? AND t.file IS NOT NULL",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        let rows = sqlx::query(
            "DELETE FROM runs WHERE experiment_id = ? RETURNING id, status, position, seq",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        let deleted = sqlx::query("DELETE FROM experiments WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if deleted == 0 {
            tx.rollback().await?;
            return Ok(None);
        }
        tx.commit().await?;
        self.remove_trace_files(files).await;
        let mut runs: Vec<(i64, i64, DeletedRun)> = rows
            .iter()
            .map(|row| {
                Ok((
                    row.try_get::<Option<i64>, _>("position")?.unwrap_or(0),
                    row.try_get("seq")?,
                    deleted_run(row)?,
                ))
            })
            .collect::<DbResult<_>>()?;
        runs.sort_by_key(|(position, seq, _)| (*position, *seq));
        Ok(Some(runs.into_iter().map(|(_, _, run)| run).collect()))
    }

    /// Renames or retags a run; false when there is no such run.
    pub async fn update_run(&self, id: &str, patch: &Patch) -> DbResult<bool> {
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        let seq: Option<i64> = sqlx::query_scalar(
            "UPDATE runs SET name = COALESCE(?, name), tags_json = COALESCE(?, tags_json) \
             WHERE id = ? RETURNING seq",
        )
        .bind(&patch.name)
        .bind(patch.tags.as_deref().map(tags_json))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(seq) = seq else {
            tx.rollback().await?;
            return Ok(false);
        };
        if let Some(tags) = &patch.tags {
            sqlx::query("DELETE FROM run_tags WHERE run_seq = ?")
                .bind(seq)
                .execute(&mut *tx)
                .await?;
            for tag in tags {
                sqlx::query("INSERT OR IGNORE INTO run_tags (run_seq, tag) VALUES (?, ?)")
                    .bind(seq)
                    .bind(tag)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Renames or retags an experiment (not its runs); false when there is no such experiment.
    pub async fn update_experiment(&self, id: &str, patch: &Patch) -> DbResult<bool> {
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        let updated = sqlx::query(
            "UPDATE experiments SET name = COALESCE(?, name), tags_json = COALESCE(?, tags_json) \
             WHERE id = ?",
        )
        .bind(&patch.name)
        .bind(patch.tags.as_deref().map(tags_json))
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(updated == 1)
    }
}
