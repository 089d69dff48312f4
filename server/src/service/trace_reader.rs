//! Reading a stored trace in blocks of rows, so a response can be produced a block at a time
//! with bounded memory: a [`TracePlan`] (the request checked against the stored trace: channels
//! and rows), and the rows of a block decoded on a blocking thread, derived channels rebuilt.
//!
//! Full-resolution reads go out as [`TraceBlocks`], which the APIs turn into a streamed body
//! (REST JSON or CSV) or a stream of messages (gRPC): at any time one block of one request is
//! decoded, and the permit of `--max-concurrent-trace-reads` is held until the last block is sent.

use std::sync::Arc;

use rovlab_sim::Scenario;
use rovlab_sim::experiment::channels::ChannelSet;
use rovlab_sim::experiment::trace::{Trace, derivation_sources, derive_channels};
use rovlab_sim::parse_scenario;
use tokio::sync::OwnedSemaphorePermit;

use super::limits::blocking;
use super::{Service, ServiceError, TraceRequest, traces::time_window_within};
use crate::store::{ChunkRow, RunRecord, TraceInfo};
use crate::trace_codec::decode_chunk;

/// Values decoded per block of a streamed trace (over its channels): about 0.5 MB of samples
/// (a block is at least one stored chunk, 8192 rows).
const BLOCK_VALUES: usize = 1 << 16;

/// A trace request checked against the stored trace.
#[derive(Clone)]
pub struct TracePlan {
    pub run: RunRecord,
    pub info: TraceInfo,
    /// Indices into `info.columns`, in the order asked for.
    pub selected: Vec<usize>,
    /// Rows `[start, end)`.
    pub start: usize,
    pub end: usize,
    /// The run's scenario, parsed when a selected channel is derived from others.
    scenario: Option<Arc<Scenario>>,
}

impl TracePlan {
    pub fn names(&self) -> Vec<String> {
        self.selected
            .iter()
            .map(|&i| self.info.columns[i].clone())
            .collect()
    }

    fn is_derived(&self, index: usize) -> bool {
        self.info.derived.contains(&self.info.columns[index])
    }

    /// Rows per block when `channels` channels are read together, a whole number of chunks.
    pub fn block_rows(&self, channels: usize) -> usize {
        let chunk = self.info.chunk_rows.max(1);
        let rows = (BLOCK_VALUES / channels.max(1)).max(1);
        (rows / chunk).max(1) * chunk
    }
}

/// A full-resolution trace to send a block at a time.
pub struct TraceBlocks {
    pub plan: TracePlan,
    service: Service,
    _permit: OwnedSemaphorePermit,
}

impl TraceBlocks {
    /// Rows `[start, end)` of the selected channels `channels` (indices into `plan.selected`).
    pub async fn rows(
        &self,
        channels: &[usize],
        start: usize,
        end: usize,
    ) -> Result<Vec<Vec<f64>>, ServiceError> {
        self.service
            .plan_rows(&self.plan, channels, start, end)
            .await
    }
}

fn check_request(request: &TraceRequest) -> Result<(), ServiceError> {
    for (field, value) in [("from", request.from_s), ("to", request.to_s)] {
        if value.is_some_and(|v| !v.is_finite()) {
            return Err(ServiceError::invalid(
                field,
                "must be a finite number of seconds",
            ));
        }
    }
    if let (Some(from), Some(to)) = (request.from_s, request.to_s)
        && from > to
    {
        return Err(ServiceError::invalid("from", "must not be after to"));
    }
    if request.max_points == 1 {
        return Err(ServiceError::invalid(
            "max_points",
            "must be 0 (full resolution) or at least 2",
        ));
    }
    Ok(())
}

fn select_channels(info: &TraceInfo, names: &[String]) -> Result<Vec<usize>, ServiceError> {
    if names.is_empty() {
        return Ok((0..info.columns.len()).collect());
    }
    names
        .iter()
        .enumerate()
        .map(|(i, name)| {
            info.columns.iter().position(|c| c == name).ok_or_else(|| {
                ServiceError::invalid(
                    if names.len() == 1 {
                        "channels".to_string()
                    } else {
                        format!("channels[{i}]")
                    },
                    format!(
                        "unknown channel {name:?}; known: {}",
                        info.columns.join(", ")
                    ),
                )
            })
        })
        .collect()
}

impl Service {
    /// The trace of a full-resolution request as blocks, or `None` when the request asks for
    /// downsampling that applies (then [`Service::trace`] answers it, its output being small).
    pub async fn trace_blocks(
        &self,
        id: &str,
        request: &TraceRequest,
    ) -> Result<Option<TraceBlocks>, ServiceError> {
        let permit = self.trace_read_permit()?;
        let plan = self.trace_plan(id, request).await?;
        let max_points = request.max_points as usize;
        if max_points >= 2 && plan.end - plan.start > max_points {
            return Ok(None);
        }
        Ok(Some(TraceBlocks {
            plan,
            service: self.clone(),
            _permit: permit,
        }))
    }

    /// Checks a trace request against the run's stored trace and finds its rows: times are
    /// compared with a tolerance of half the simulation step.
    pub(super) async fn trace_plan(
        &self,
        id: &str,
        request: &TraceRequest,
    ) -> Result<TracePlan, ServiceError> {
        let run = self.record(id).await?;
        let Some(info) = self.inner.store.trace_info(id).await? else {
            let rule = if run.trace == crate::domain::TraceRetention::None {
                "the run was submitted with \"trace\": \"none\": it stores metrics only, no trace"
                    .to_string()
            } else {
                format!("the run is {} and has no trace", run.status.as_str())
            };
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule,
            });
        };
        check_request(request)?;
        let selected = select_channels(&info, &request.channels)?;
        let windowed = request.from_s.is_some() || request.to_s.is_some();
        let needs_scenario = windowed
            || selected
                .iter()
                .any(|&i| info.derived.contains(&info.columns[i]));
        let scenario = if needs_scenario {
            let json = run.scenario_json.clone();
            let id = id.to_string();
            Some(Arc::new(
                blocking(move || {
                    parse_scenario(&json).map_err(|error| {
                        ServiceError::Internal(format!(
                            "the stored scenario of {id} is invalid: {error}"
                        ))
                    })
                })
                .await?,
            ))
        } else {
            None
        };
        let mut plan = TracePlan {
            run,
            start: 0,
            end: info.row_count,
            info,
            selected,
            scenario,
        };
        if windowed {
            let t = self
                .plan_rows_of(&plan, &[0], 0, plan.info.row_count)
                .await?;
            let tolerance = plan
                .scenario
                .as_ref()
                .map_or(0.0, |scenario| scenario.simulation.step_s / 2.0);
            let (from, to) = (request.from_s, request.to_s);
            let t = t.into_iter().next().unwrap_or_default();
            (plan.start, plan.end) =
                blocking(move || Ok(time_window_within(&t, from, to, tolerance))).await?;
        }
        Ok(plan)
    }

    /// Rows `[start, end)` of the plan's selected channels `channels` (indices into
    /// `plan.selected`).
    pub(super) async fn plan_rows(
        &self,
        plan: &TracePlan,
        channels: &[usize],
        start: usize,
        end: usize,
    ) -> Result<Vec<Vec<f64>>, ServiceError> {
        let columns: Vec<usize> = channels.iter().map(|&i| plan.selected[i]).collect();
        self.plan_rows_of(plan, &columns, start, end).await
    }

    /// Rows `[start, end)` of the trace's channels `columns` (indices into `info.columns`): the
    /// chunks holding them are read, then decoded on a blocking thread, where a derived channel
    /// is rebuilt from its sources over those rows with the run's scenario, exactly as the
    /// simulation computed it.
    async fn plan_rows_of(
        &self,
        plan: &TracePlan,
        columns: &[usize],
        start: usize,
        end: usize,
    ) -> Result<Vec<Vec<f64>>, ServiceError> {
        let id = plan.run.id.clone();
        let stored = stored_sources(plan, columns)?;
        let mut chunks = Vec::with_capacity(stored.len());
        if start < end {
            for &index in &stored {
                chunks.push(
                    self.inner
                        .store
                        .trace_chunks(&id, index, start, end)
                        .await?,
                );
            }
        } else {
            chunks.resize(stored.len(), Vec::new());
        }
        let names: Vec<String> = plan.info.columns.clone();
        let derived = columns.iter().any(|&index| plan.is_derived(index));
        let not_asked: Vec<String> = plan
            .info
            .derived
            .iter()
            .filter(|name| {
                !columns
                    .iter()
                    .any(|&index| plan.info.columns[index] == **name)
            })
            .cloned()
            .collect();
        let scenario = plan.scenario.clone();
        let columns = columns.to_vec();
        blocking(move || {
            let decoded: Vec<Vec<f64>> = chunks
                .iter()
                .map(|chunks| decode_rows(chunks, start, end))
                .collect::<Result<_, _>>()?;
            if !derived {
                return Ok(decoded);
            }
            let mut trace = Trace::default();
            for (&index, values) in stored.iter().zip(decoded) {
                trace.columns.push(names[index].clone());
                trace.data.push(values);
            }
            // `derive_channels` rebuilds the derived channels missing from the trace: the ones
            // not asked for are marked present (empty), so only those asked for are computed.
            for name in &not_asked {
                trace.columns.push(name.clone());
                trace.data.push(Vec::new());
            }
            let scenario = scenario.ok_or_else(|| {
                ServiceError::Internal(format!("trace of {id}: no scenario to derive with"))
            })?;
            derive_channels(&scenario, &mut trace)
                .map_err(|error| ServiceError::Internal(format!("trace of {id}: {error}")))?;
            columns
                .iter()
                .map(|&index| {
                    let name = &names[index];
                    trace
                        .column(name)
                        .map(<[f64]>::to_vec)
                        .ok_or_else(|| ServiceError::Internal(format!("trace of {id}: no {name}")))
                })
                .collect()
        })
        .await
    }
}

/// The stored channels to read for `columns`: those asked for when none is derived (in order);
/// otherwise the stored ones asked for and the sources of the derived ones asked for.
fn stored_sources(plan: &TracePlan, columns: &[usize]) -> Result<Vec<usize>, ServiceError> {
    if !columns.iter().any(|&index| plan.is_derived(index)) {
        return Ok(columns.to_vec());
    }
    let info = &plan.info;
    let mut stored: Vec<usize> = columns
        .iter()
        .copied()
        .filter(|&index| !plan.is_derived(index))
        .collect();
    let asked_derived = columns
        .iter()
        .filter(|&&index| plan.is_derived(index))
        .map(|&index| &info.columns[index]);
    // The run's own channel set: a vehicle's thrust is derived from its `input_k` (the Heavy) or
    // `voltage_k` (the Kaxan), which the standard set alone cannot tell.
    let set = plan.scenario.as_deref().map(ChannelSet::for_scenario);
    for name in asked_derived {
        let sources = set
            .as_ref()
            .map_or_else(|| derivation_sources(name), |set| set.sources(name));
        for source in sources {
            let index = info
                .columns
                .iter()
                .position(|c| *c == source)
                .filter(|&index| !plan.is_derived(index))
                .ok_or_else(|| {
                    ServiceError::Internal(format!(
                        "trace of {}: {name} is derived from {source}, which is not stored",
                        plan.run.id
                    ))
                })?;
            if !stored.contains(&index) {
                stored.push(index);
            }
        }
    }
    Ok(stored)
}

/// Rows `[start, end)` of one channel from the chunks that hold them.
fn decode_rows(chunks: &[ChunkRow], start: usize, end: usize) -> Result<Vec<f64>, ServiceError> {
    let mut values = Vec::with_capacity(end.saturating_sub(start));
    for chunk in chunks {
        let decoded = decode_chunk(&chunk.data, chunk.rows)?;
        let from = start.saturating_sub(chunk.first_row);
        let to = (end - chunk.first_row).min(chunk.rows);
        values.extend_from_slice(&decoded[from..to]);
    }
    Ok(values)
}
