//! Row decoding and the run-listing query, once for both backends: the stores read the same
//! columns into the same records on SQLite and PostgreSQL, so these are generic over sqlx's
//! `Row` and `Database` (only the SQL dialects differ, and `QueryBuilder` writes each one's
//! placeholders itself).

use sqlx::{ColumnIndex, Database, Decode, Encode, QueryBuilder, Row, Type};

use super::{
    DbResult, ExperimentRecord, MetricRow, RUN_SUMMARY_COLUMNS, RunFilter, RunRecord, decode_error,
    trace_retention,
};

/// Decodes a run row of `RUN_COLUMNS` (or `RUN_SUMMARY_COLUMNS`).
pub(crate) fn run_from_row<R: Row>(row: &R) -> DbResult<RunRecord>
where
    for<'a> &'a str: ColumnIndex<R>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> bool: Decode<'r, R::Database> + Type<R::Database>,
{
    let status: String = row.try_get("status")?;
    let outcome: Option<String> = row.try_get("outcome")?;
    let tags: String = row.try_get("tags_json")?;
    Ok(RunRecord {
        seq: row.try_get("seq")?,
        id: row.try_get("id")?,
        experiment_id: row.try_get("experiment_id")?,
        position: row.try_get("position")?,
        label: row.try_get("label")?,
        name: row.try_get("name")?,
        tags: serde_json::from_str(&tags).unwrap_or_default(),
        controller: row.try_get("controller")?,
        scenario_json: row.try_get("scenario_json")?,
        scenario_hash: row.try_get("scenario_hash")?,
        code_version: row.try_get("code_version")?,
        duration_s: row.try_get("duration_s")?,
        status: status
            .parse()
            .map_err(|_| decode_error("status", &status))?,
        outcome: outcome
            .as_deref()
            .map(str::parse)
            .transpose()
            .map_err(|_| decode_error("outcome", "?"))?,
        outcome_time_s: row.try_get("outcome_time_s")?,
        attempts: row.try_get("attempts")?,
        progress: row.try_get("progress")?,
        error: row.try_get("error")?,
        wall_time_s: row.try_get("wall_time_s")?,
        created_ms: row.try_get("created_ms")?,
        started_ms: row.try_get("started_ms")?,
        finished_ms: row.try_get("finished_ms")?,
        worker: row.try_get("worker")?,
        attempt_workers: Vec::new(),
        trace: trace_retention(row.try_get("keep_trace")?, row.try_get("trace_decimate")?),
    })
}

/// The whole scenario JSON of a run row read with `RUN_SCENARIO_COLUMNS`: `stored` itself, or
/// the run's patch applied to its batch's base.
pub(crate) fn whole_scenario<R: Row>(row: &R, stored: String) -> DbResult<String>
where
    for<'a> &'a str: ColumnIndex<R>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
{
    let patch: Option<String> = row.try_get("scenario_patch_json")?;
    let base: Option<String> = row.try_get("base_scenario_json")?;
    match (patch, base) {
        (Some(patch), Some(base)) => crate::scenario_patch::rebuild(&base, &patch)
            .map_err(|error| decode_error("scenario_patch_json", &error)),
        (Some(_), None) => Err(decode_error(
            "base_scenario_json",
            "missing for a run stored as a patch",
        )),
        (None, _) => Ok(stored),
    }
}

pub(crate) fn experiment_from_row<R: Row>(row: &R) -> DbResult<ExperimentRecord>
where
    for<'a> &'a str: ColumnIndex<R>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
{
    let tags: String = row.try_get("tags_json")?;
    Ok(ExperimentRecord {
        seq: row.try_get("seq")?,
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        tags: serde_json::from_str(&tags).unwrap_or_default(),
        created_ms: row.try_get("created_ms")?,
    })
}

/// A metric row (`units`, `name`, `value`).
pub(crate) fn metric_from_row<R: Row>(row: &R) -> DbResult<MetricRow>
where
    for<'a> &'a str: ColumnIndex<R>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
{
    let units: String = row.try_get("units")?;
    Ok(MetricRow {
        name: row.try_get("name")?,
        paper: units == "paper",
        value: row.try_get("value")?,
    })
}

/// The query of a run listing, after `prefix` (empty, or SQLite's `EXPLAIN QUERY PLAN `): runs
/// matching `filter` below `before_seq`, newest first, `limit` of them.
pub(crate) fn list_runs_query<DB: Database>(
    prefix: &str,
    filter: &RunFilter,
    before_seq: Option<i64>,
    limit: u32,
) -> QueryBuilder<DB>
where
    for<'t> String: Encode<'t, DB> + Type<DB>,
    for<'t> &'static str: Encode<'t, DB> + Type<DB>,
    for<'t> i64: Encode<'t, DB> + Type<DB>,
{
    // A tag filter walks the tag's run_tags entries newest first (its primary key is (tag,
    // run_seq)) and stops at a page: `seq IN (SELECT ...)` would first collect every run with the
    // tag, which for a tag most runs carry is the whole table.
    let (from, seq) = match &filter.tag {
        Some(_) => (
            "run_tags JOIN runs ON runs.seq = run_tags.run_seq",
            "run_tags.run_seq",
        ),
        None => ("runs", "seq"),
    };
    let mut query: QueryBuilder<DB> = QueryBuilder::new(format!(
        "{prefix}SELECT {RUN_SUMMARY_COLUMNS} FROM {from} WHERE 1 = 1"
    ));
    if let Some(tag) = &filter.tag {
        query.push(" AND run_tags.tag = ").push_bind(tag.clone());
    }
    if let Some(status) = filter.status {
        query.push(" AND status = ").push_bind(status.as_str());
    }
    if let Some(key) = &filter.controller_key {
        query.push(" AND controller_key = ").push_bind(key.clone());
    }
    if let Some(experiment) = &filter.experiment_id {
        query
            .push(" AND experiment_id = ")
            .push_bind(experiment.clone());
    }
    if let Some(before) = before_seq {
        query.push(format!(" AND {seq} < ")).push_bind(before);
    }
    query
        .push(format!(" ORDER BY {seq} DESC LIMIT "))
        .push_bind(i64::from(limit));
    query
}
