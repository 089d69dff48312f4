//! Traces: a stored trace or a window of it (derived channels rebuilt, optionally downsampled),
//! and the controller series a run reported.

use super::views::{SeriesData, SeriesView, TraceData};
use super::{Service, ServiceError};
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
#[cfg(test)]
pub fn time_window(t: &[f64], from_s: Option<f64>, to_s: Option<f64>) -> (usize, usize) {
    time_window_within(t, from_s, to_s, 0.0)
}

/// `time_window` with a tolerance: a sample counts as inside when it is within `tolerance_s`
/// of the window. Stored times are k·step in floating point (3505 × 0.01 is 35.050000000000004),
/// so with half a step as the tolerance `to = 35.05` includes that sample, as documented.
pub fn time_window_within(
    t: &[f64],
    from_s: Option<f64>,
    to_s: Option<f64>,
    tolerance_s: f64,
) -> (usize, usize) {
    let start = from_s.map_or(0, |from| {
        t.partition_point(|&time| time < from - tolerance_s)
    });
    let end = to_s.map_or(t.len(), |to| {
        t.partition_point(|&time| time <= to + tolerance_s)
    });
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
    /// The stored trace, or part of it, decoded on blocking threads while holding one of the
    /// trace-read permits.
    pub async fn trace(&self, id: &str, request: TraceRequest) -> Result<TraceData, ServiceError> {
        let _permit = self.trace_read_permit()?;
        let plan = self.trace_plan(id, &request).await?;
        let (start, end) = (plan.start, plan.end);
        let run = plan.run.clone();
        let info = plan.info.clone();
        let selected = plan.selected.clone();
        let all: Vec<usize> = (0..selected.len()).collect();
        let mut channels = self.plan_rows(&plan, &all, start, end).await?;
        let max_points = request.max_points as usize;
        let downsampled = max_points >= 2 && end - start > max_points;
        if downsampled {
            channels =
                super::limits::blocking(move || Ok(downsample(&channels, max_points))).await?;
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
        super::limits::blocking(move || {
            let mut series = Vec::with_capacity(rows.len());
            for row in rows {
                series.push(DecodedSeries {
                    time_s: decode_chunk(&row.time, row.points)?,
                    values: decode_chunk(&row.value, row.points)?,
                    name: row.name,
                });
            }
            Ok(series)
        })
        .await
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
