//! Deleting, renaming and retagging on PostgreSQL (see `edits.rs` for what they mean).

use sqlx::Row;

use super::postgres::{PgStore, insert_tags};
use super::{DbResult, DeletedRun, Patch, decode_error};

fn deleted_run(row: &sqlx::postgres::PgRow) -> DbResult<DeletedRun> {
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

impl PgStore {
    pub async fn delete_run(&self, id: &str) -> DbResult<Option<DeletedRun>> {
        let row = sqlx::query("DELETE FROM runs WHERE id = $1 RETURNING id, status")
            .bind(id)
            .fetch_optional(self.pool())
            .await?;
        row.as_ref().map(deleted_run).transpose()
    }

    pub async fn delete_experiment(&self, id: &str) -> DbResult<Option<Vec<DeletedRun>>> {
        let mut tx = self.pool().begin().await?;
        let rows = sqlx::query(
            "DELETE FROM runs WHERE experiment_id = $1 RETURNING id, status, position, seq",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        let deleted = sqlx::query("DELETE FROM experiments WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if deleted == 0 {
            tx.rollback().await?;
            return Ok(None);
        }
        tx.commit().await?;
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

    pub async fn update_run(&self, id: &str, patch: &Patch) -> DbResult<bool> {
        let mut tx = self.pool().begin().await?;
        let seq: Option<i64> = sqlx::query_scalar(
            "UPDATE runs SET name = COALESCE($1, name), tags_json = COALESCE($2, tags_json) \
             WHERE id = $3 RETURNING seq",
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
            sqlx::query("DELETE FROM run_tags WHERE run_seq = $1")
                .bind(seq)
                .execute(&mut *tx)
                .await?;
            insert_tags(&mut tx, seq, tags).await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    pub async fn update_experiment(&self, id: &str, patch: &Patch) -> DbResult<bool> {
        let updated = sqlx::query(
            "UPDATE experiments SET name = COALESCE($1, name), tags_json = COALESCE($2, tags_json) \
             WHERE id = $3",
        )
        .bind(&patch.name)
        .bind(patch.tags.as_deref().map(tags_json))
        .bind(id)
        .execute(self.pool())
        .await?
        .rows_affected();
        Ok(updated == 1)
    }
}
