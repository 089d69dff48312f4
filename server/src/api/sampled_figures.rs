//! Figures of Monte Carlo experiments as SVG, drawn by `rovlab_plots::sampled`:
//!
//! - `GET /v1/experiments/{id}/figures/displacement.svg` and `error.svg` (Figures 6 and 7) of a
//!   Monte Carlo experiment: per column the median trajectory and its p5–p95 band, over the
//!   samples whose trace was kept (at most [`MAX_BAND_SAMPLES`] per column), each trace taken at
//!   every k-th row so that a band has at most [`BAND_POINTS`] points;
//! - `GET /v1/experiments/{id}/figures/distribution/{metric}.svg`: a box per column of a
//!   Table-1 metric over its stable samples (SI units);
//! - `GET /v1/experiments/{id}/figures/tradeoff.svg`: tracking error against actuator effort, one
//!   dot per stable sample: RMS position error √(rmse_x² + rmse_y² + rmse_z²) (m) against the
//!   RMS thrust rate over the four thrusters √(Σ rms_thrust_rate_k²/4) (N/s, log axis).

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;

use rovlab_plots::sampled::{
    Band, BandPanel, Distribution, Scatter, bands, render_bands, render_distribution,
    render_tradeoff,
};
use rovlab_plots::{Figure, FigureOptions, PlotError};
use rovlab_sim::experiment::metrics::Metrics;
use rovlab_sim::experiment::sample_table::sampled_metrics;

use super::error::ApiError;
use super::rest::Params;
use crate::service::{SampleColumns, Service, ServiceError, TraceRequest};

/// Most samples per column a band is computed over.
pub const MAX_BAND_SAMPLES: usize = 200;
/// Most points of a band along time.
pub const BAND_POINTS: usize = 1000;

pub fn router(service: Service) -> Router {
    Router::new()
        .route("/v1/experiments/{id}/figures/tradeoff.svg", get(tradeoff))
        .route(
            "/v1/experiments/{id}/figures/distribution/{file}",
            get(distribution),
        )
        .with_state(service)
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct WidthQuery {
    /// Width of the figure in pixels, 300 to 8000 (default 1200).
    width: Option<String>,
}

fn options(query: &WidthQuery) -> Result<FigureOptions, ServiceError> {
    let mut options = FigureOptions::default();
    if let Some(width) = query.width.as_deref().filter(|w| !w.is_empty()) {
        options.width_px = width
            .parse()
            .map_err(|_| ServiceError::invalid("width", "must be a whole number of pixels"))?;
    }
    Ok(options)
}

fn plot_error(error: PlotError) -> ServiceError {
    match error {
        PlotError::InvalidOption { field, rule } => {
            ServiceError::invalid(if field == "width_px" { "width" } else { field }, rule)
        }
        PlotError::NoRuns => ServiceError::Conflict {
            field: "id".into(),
            rule: "no sample of the experiment has what the figure needs yet".into(),
        },
        other => ServiceError::Internal(format!("drawing a figure: {other}")),
    }
}

/// Draws on a blocking thread and answers with the SVG.
async fn svg(
    draw: impl FnOnce() -> Result<String, PlotError> + Send + 'static,
) -> Result<Response, ApiError> {
    let svg = tokio::task::spawn_blocking(draw)
        .await
        .map_err(|error| ServiceError::Internal(format!("drawing task: {error}")))?
        .map_err(plot_error)?;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("image/svg+xml"),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        svg,
    )
        .into_response())
}

async fn monte_carlo(
    service: &Service,
    id: &str,
) -> Result<(SampleColumns, std::collections::HashMap<String, Metrics>), ServiceError> {
    service.samples(id).await?.ok_or_else(|| {
        ServiceError::invalid(
            "id",
            "is not a Monte Carlo experiment (it has no monte_carlo)",
        )
    })
}

/// The values of `metric` (SI) of each column's stable samples.
fn stable_values(
    columns: &SampleColumns,
    metrics: &std::collections::HashMap<String, Metrics>,
    column: usize,
    value: impl Fn(&Metrics) -> Option<f64>,
) -> Vec<f64> {
    columns
        .column(column)
        .iter()
        .filter_map(|id| metrics.get(id))
        .filter(|m| !m.unstable())
        .filter_map(value)
        .filter(|v| v.is_finite())
        .collect()
}

async fn distribution(
    State(service): State<Service>,
    Path((id, file)): Path<(String, String)>,
    Params(query): Params<WidthQuery>,
) -> Result<Response, ApiError> {
    let options = options(&query)?;
    let metric = file.strip_suffix(".svg").unwrap_or(&file).to_string();
    let known = sampled_metrics();
    if metric == "unstable" || !known.contains(&metric) {
        return Err(ServiceError::invalid(
            "metric",
            format!(
                "must be a Table-1 metric: {}",
                known
                    .iter()
                    .filter(|m| *m != "unstable")
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )
        .into());
    }
    let (columns, metrics) = monte_carlo(&service, &id).await?;
    let distributions: Vec<Distribution> = (0..columns.labels.len())
        .map(|c| Distribution {
            label: columns.labels[c].clone(),
            values: stable_values(&columns, &metrics, c, |m| m.get(&metric)),
        })
        .collect();
    let title = format!("{metric} over the stable samples");
    svg(move || render_distribution(&title, &format!("{metric} (SI)"), &distributions, &options))
        .await
}

/// √(Σ of `names`² / divisor) of a run, when it has all of them.
fn root_sum_squares(m: &Metrics, names: &[&str], divisor: f64) -> Option<f64> {
    let mut sum = 0.0;
    for name in names {
        sum += m.get(name)?.powi(2);
    }
    Some((sum / divisor).sqrt())
}

async fn tradeoff(
    State(service): State<Service>,
    Path(id): Path<String>,
    Params(query): Params<WidthQuery>,
) -> Result<Response, ApiError> {
    let options = options(&query)?;
    let (columns, metrics) = monte_carlo(&service, &id).await?;
    let rates = [
        "rms_thrust_rate_1",
        "rms_thrust_rate_2",
        "rms_thrust_rate_3",
        "rms_thrust_rate_4",
    ];
    let scatters: Vec<Scatter> = (0..columns.labels.len())
        .map(|c| Scatter {
            label: columns.labels[c].clone(),
            points: columns
                .column(c)
                .iter()
                .filter_map(|id| metrics.get(id))
                .filter(|m| !m.unstable())
                .filter_map(|m| {
                    Some((
                        root_sum_squares(m, &rates, 4.0)?,
                        root_sum_squares(m, &["rmse_x", "rmse_y", "rmse_z"], 1.0)?,
                    ))
                })
                .collect(),
        })
        .collect();
    svg(move || {
        render_tradeoff(
            "Tracking error against actuator effort",
            "RMS thrust rate over the thrusters (N/s, log)",
            "RMS position error (m)",
            &scatters,
            &options,
        )
    })
    .await
}

/// Figures 6 and 7 of a Monte Carlo experiment as bands, or `None` for another experiment or
/// figure (the overlay of runs then applies).
pub(crate) async fn band_figure(
    service: &Service,
    id: &str,
    figure: Figure,
    options: &FigureOptions,
) -> Result<Option<Response>, ServiceError> {
    let channels: &[(&str, &str)] = match figure {
        Figure::Displacement => &[
            ("x", "x (m)"),
            ("y", "y (m)"),
            ("z", "z (m)"),
            ("phi", "φ (rad)"),
            ("theta", "θ (rad)"),
            ("psi", "ψ (rad)"),
        ],
        Figure::Error => &[
            ("error_x", "e_x (m)"),
            ("error_y", "e_y (m)"),
            ("error_z", "e_z (m)"),
            ("error_psi", "e_ψ (rad)"),
        ],
        _ => return Ok(None),
    };
    let Some((columns, _)) = service.samples(id).await? else {
        return Ok(None);
    };
    let mut panels: Vec<BandPanel> = channels
        .iter()
        .map(|(_, name)| BandPanel {
            name: name.to_string(),
            bands: Vec::new(),
        })
        .collect();
    for (c, label) in columns.labels.iter().enumerate() {
        let mut traces = Vec::new();
        for run_id in columns.column(c) {
            if traces.len() == MAX_BAND_SAMPLES {
                break;
            }
            if service.trace_shape(run_id).await?.is_none() {
                continue;
            }
            let mut wanted = vec!["t".to_string()];
            wanted.extend(channels.iter().map(|(channel, _)| channel.to_string()));
            let data = service
                .trace(
                    run_id,
                    TraceRequest {
                        channels: wanted,
                        ..Default::default()
                    },
                )
                .await?;
            traces.push(data.channels);
        }
        let Some(first) = traces.first() else {
            continue;
        };
        let rows = traces.iter().map(|t| t[0].1.len()).min().unwrap_or(0);
        let stride = rows.div_ceil(BAND_POINTS).max(1);
        let strided = |values: &[f64]| values[..rows].iter().step_by(stride).copied().collect();
        let time: Vec<f64> = strided(&first[0].1);
        for (k, panel) in panels.iter_mut().enumerate() {
            let samples: Vec<Vec<f64>> = traces.iter().map(|t| strided(&t[k + 1].1)).collect();
            let refs: Vec<&[f64]> = samples.iter().map(Vec::as_slice).collect();
            let [p5, p50, p95] = bands(&refs);
            panel.bands.push(Band {
                label: label.clone(),
                time_s: time.clone(),
                p5,
                p50,
                p95,
                samples: traces.len(),
            });
        }
    }
    let title = format!("{} (Monte Carlo)", figure.title());
    let options = options.clone();
    let response = svg(move || render_bands(&title, &panels, &options))
        .await
        .map_err(|ApiError(error)| error)?;
    Ok(Some(response))
}
