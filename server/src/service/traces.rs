//! Traces: a stored trace or a window of it (derived channels rebuilt, optionally downsampled),
//! and the controller series a run reported.

use rovlab_sim::experiment::trace::{Trace, derivation_sources, derive_channels};
use rovlab_sim::parse_scenario;

use super::views::{SeriesData, SeriesView, TraceData};
use super::{Service, ServiceError};
use crate::store::TraceInfo;
use crate::trace_codec::decode_chunk;

#[derive(Debug, Clone, Default)]
pub struct TraceRequest {
    /// Channel names; empty means all.
    pub channels: Vec<String>,
    pub from_s: Option<f64>,
    pub to_s: Option<f64>,
    /// 0 means full resolution.
    pub max_points: u32,
}

/// Rows `[start, end)` of a trace whose time `t` lies in `[from_s, to_s]` (`t` is ascending).
pub fn time_window(t: &[f64], from_s: Option<f64>, to_s: Option<f64>) -> (usize, usize) {
    let start = from_s.map_or(0, |from| t.partition_point(|&time| time < from));
    let end = to_s.map_or(t.len(), |to| t.partition_point(|&time| time <= to));
    (start, end.max(start))
}

/// The channels cut to at most `max_points` of their rows, each kept row whole (a stored sample
/// of every channel): per bucket, the rows of each channel's minimum and maximum, plus its first
/// and last ([`rovlab_plots::downsample_rows`], the rule the figures draw with too).
fn downsample(channels: &[Vec<f64>], max_points: usize) -> Vec<Vec<f64>> {
    let columns: Vec<&[f64]> = channels.iter().map(Vec::as_slice).collect();
    let rows = rovlab_plots::downsample_rows(&columns, max_points);
    channels
        .iter()
        .map(|values| rows.iter().map(|&row| values[row]).collect())
        .collect()
}

/// The channels of a stored trace and its number of rows.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceShape {
    pub columns: Vec<String>,
    pub rows: usize,
}

/// One controller series as stored: sample times and values.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedSeries {
    pub name: String,
    pub time_s: Vec<f64>,
    pub values: Vec<f64>,
}

impl Service {
    /// The stored trace, or part of it.
    pub async fn trace(&self, id: &str, request: TraceRequest) -> Result<TraceData, ServiceError> {
        let run = self.record(id).await?;
        let Some(info) = self.inner.store.trace_info(id).await? else {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no trace", run.status.as_str()),
            });
        };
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
        let mut selected = Vec::new();
        if request.channels.is_empty() {
            selected.extend(0..info.columns.len());
        } else {
            for (i, name) in request.channels.iter().enumerate() {
                let index = info.columns.iter().position(|c| c == name).ok_or_else(|| {
                    ServiceError::invalid(
                        if request.channels.len() == 1 {
                            "channels".to_string()
                        } else {
                            format!("channels[{i}]")
                        },
                        format!(
                            "unknown channel {name:?}; known: {}",
                            info.columns.join(", ")
                        ),
                    )
                })?;
                selected.push(index);
            }
        }
        let (start, end) = if request.from_s.is_some() || request.to_s.is_some() {
            let t = self.channel_rows(id, 0, 0, info.row_count).await?;
            time_window(&t, request.from_s, request.to_s)
        } else {
            (0, info.row_count)
        };
        let mut channels = self
            .selected_rows(id, &run.scenario_json, &info, &selected, start, end)
            .await?;
        let max_points = request.max_points as usize;
        let downsampled = max_points >= 2 && end - start > max_points;
        if downsampled {
            channels = downsample(&channels, max_points);
        }
        Ok(TraceData {
            run_id: run.id,
            total_rows: info.row_count,
            first_row: start,
            selected_rows: end - start,
            downsampled,
            channels: selected
                .iter()
                .map(|&i| info.columns[i].clone())
                .zip(channels)
                .collect(),
        })
    }

    /// The controller series a run reported (MPC solve times, identified parameters), decoded.
    /// A run that has not ended is a conflict; an ended run without series has none.
    pub async fn series(&self, id: &str) -> Result<SeriesView, ServiceError> {
        let run = self.record(id).await?;
        if !run.status.is_terminal() {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no series yet", run.status.as_str()),
            });
        }
        let finite = |values: Vec<f64>| {
            values
                .into_iter()
                .map(|v| v.is_finite().then_some(v))
                .collect()
        };
        let series = self
            .decoded_series(id)
            .await?
            .into_iter()
            .map(|series| SeriesData {
                points: series.time_s.len(),
                time_s: finite(series.time_s),
                values: finite(series.values),
                name: series.name,
            })
            .collect();
        Ok(SeriesView {
            run_id: run.id,
            series,
        })
    }

    /// The controller series a run reported, by name, decoded as stored (NaN kept).
    pub async fn decoded_series(&self, id: &str) -> Result<Vec<DecodedSeries>, ServiceError> {
        let rows = self.inner.store.series(id).await?;
        let mut series = Vec::with_capacity(rows.len());
        for row in rows {
            series.push(DecodedSeries {
                time_s: decode_chunk(&row.time, row.points)?,
                values: decode_chunk(&row.value, row.points)?,
                name: row.name,
            });
        }
        Ok(series)
    }

    /// The channels and length of a run's stored trace; `None` while it has none.
    pub async fn trace_shape(&self, id: &str) -> Result<Option<TraceShape>, ServiceError> {
        Ok(self
            .inner
            .store
            .trace_info(id)
            .await?
            .map(|info| TraceShape {
                columns: info.columns,
                rows: info.row_count,
            }))
    }

    /// Rows `[start, end)` of the channels `selected` (indices into `info.columns`). A derived
    /// channel (one without chunks) is rebuilt from its sources over those rows, with the run's
    /// scenario, exactly as the simulation computed it.
    async fn selected_rows(
        &self,
        id: &str,
        scenario_json: &str,
        info: &TraceInfo,
        selected: &[usize],
        start: usize,
        end: usize,
    ) -> Result<Vec<Vec<f64>>, ServiceError> {
        let is_derived = |index: usize| info.derived.contains(&info.columns[index]);
        if !selected.iter().any(|&index| is_derived(index)) {
            let mut channels = Vec::with_capacity(selected.len());
            for &index in selected {
                channels.push(self.channel_rows(id, index, start, end).await?);
            }
            return Ok(channels);
        }
        // `derive_channels` rebuilds every channel missing from the trace it is given, so it is
        // given the sources of all of them along with the stored channels asked for.
        let mut stored: Vec<usize> = selected
            .iter()
            .copied()
            .filter(|&index| !is_derived(index))
            .collect();
        for name in &info.derived {
            for source in derivation_sources(name) {
                let index = info
                    .columns
                    .iter()
                    .position(|c| *c == source)
                    .filter(|&index| !is_derived(index))
                    .ok_or_else(|| {
                        ServiceError::Internal(format!(
                            "trace of {id}: {name} is derived from {source}, which is not stored"
                        ))
                    })?;
                if !stored.contains(&index) {
                    stored.push(index);
                }
            }
        }
        let mut trace = Trace::default();
        for index in stored {
            trace.columns.push(info.columns[index].clone());
            trace
                .data
                .push(self.channel_rows(id, index, start, end).await?);
        }
        let scenario = parse_scenario(scenario_json).map_err(|error| {
            ServiceError::Internal(format!("the stored scenario of {id} is invalid: {error}"))
        })?;
        derive_channels(&scenario, &mut trace)
            .map_err(|error| ServiceError::Internal(format!("trace of {id}: {error}")))?;
        selected
            .iter()
            .map(|&index| {
                let name = &info.columns[index];
                trace
                    .column(name)
                    .map(<[f64]>::to_vec)
                    .ok_or_else(|| ServiceError::Internal(format!("trace of {id}: no {name}")))
            })
            .collect()
    }

    /// Rows `[start, end)` of one channel, decoded from the chunks that hold them.
    async fn channel_rows(
        &self,
        id: &str,
        channel: usize,
        start: usize,
        end: usize,
    ) -> Result<Vec<f64>, ServiceError> {
        let mut values = Vec::with_capacity(end - start);
        if start >= end {
            return Ok(values);
        }
        for chunk in self
            .inner
            .store
            .trace_chunks(id, channel, start, end)
            .await?
        {
            let decoded = decode_chunk(&chunk.data, chunk.rows)?;
            let from = start.saturating_sub(chunk.first_row);
            let to = (end - chunk.first_row).min(chunk.rows);
            values.extend_from_slice(&decoded[from..to]);
        }
        Ok(values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_is_inclusive_of_both_ends() {
        let t: Vec<f64> = (0..=10).map(f64::from).collect();
        assert_eq!(time_window(&t, Some(2.0), Some(4.0)), (2, 5));
        assert_eq!(time_window(&t, None, None), (0, 11));
        assert_eq!(time_window(&t, Some(2.5), Some(2.6)), (3, 3));
        assert_eq!(time_window(&t, Some(8.0), Some(1.0)), (8, 8));
    }

    #[test]
    fn downsampling_keeps_every_peak_and_the_point_budget() {
        let t: Vec<f64> = (0..7001).map(|i| i as f64 * 0.01).collect();
        let mut x: Vec<f64> = t.iter().map(|t| t.sin()).collect();
        x[1234] = 50.0;
        x[4321] = -50.0;
        let out = downsample(&[t.clone(), x.clone()], 500);
        assert!(out[0].len() <= 500 && out[0].len() == out[1].len());
        assert!(out[1].contains(&50.0) && out[1].contains(&-50.0));
        assert_eq!(out[0][0], 0.0);
        assert_eq!(*out[0].last().unwrap(), 70.0);
        assert!(
            out[0].windows(2).all(|w| w[0] <= w[1]),
            "time stays ascending"
        );
        for (time, value) in out[0].iter().zip(&out[1]) {
            let row = (time / 0.01).round() as usize;
            assert_eq!(
                x[row].to_bits(),
                value.to_bits(),
                "a stored row at t = {time}"
            );
        }
    }

    #[test]
    fn a_short_trace_is_served_whole() {
        let channels = vec![vec![1.0, 2.0, 3.0]];
        assert_eq!(downsample(&channels, 10), channels);
    }
}
