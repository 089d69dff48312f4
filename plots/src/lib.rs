//! Figures of rovlab runs as SVG: Figures 6-8 of the paper (displacement, tracking error and
//! thrust per thruster), the rate of change of thrust (Table 1's df_t/dt), and for MPC/AMPC runs
//! the solve time per step (on a log axis) and the identified parameters, for one run or overlaid for several (one colour per controller, with a legend).
//! For Monte Carlo experiments, [`sampled`] draws median-and-band trajectories, distributions
//! per metric and the error-against-effort trade-off.
//!
//! Pure: no I/O, no clock. The input is trace columns by name ([`RunSeries`]); the output is an
//! SVG document as a `String`. Long traces are reduced for drawing by min/max per pixel column
//! ([`downsample_min_max`]), so every peak stays visible and the output size is bounded by the
//! figure's width, not the trace's length.
//!
//! ```
//! use rovlab_plots::{render, Figure, FigureOptions, RunSeries};
//!
//! let time: Vec<f64> = (0..100).map(|step| step as f64 * 0.1).collect();
//! let mut run = RunSeries::new("PID").with_column("t", time.clone());
//! for dof in ["x", "y", "z", "phi", "theta", "psi"] {
//!     run = run.with_column(dof, time.iter().map(|t| t.sin()).collect());
//! }
//! let options = FigureOptions { pickup_time_s: Some(5.0), ..FigureOptions::default() };
//! let svg = render(Figure::Displacement, &[run], &options)?;
//! assert!(svg.starts_with("<svg"));
//! # Ok::<(), rovlab_plots::PlotError>(())
//! ```

mod downsample;
mod draw;
mod error;
mod figure;
mod marks;
mod names;
mod options;
mod palette;
mod panels;
pub mod sampled;
mod series;
mod thrust_panels;

pub use downsample::{downsample_min_max, downsample_rows};
pub use error::PlotError;
pub use figure::{Figure, UnknownFigure};
pub use marks::{ScenarioMarks, cubic_extremes, scenario_marks};
pub use names::identified_parameter_label;
pub use options::{FigureOptions, ThrustLimits};
pub use series::{NamedSeries, RunSeries, SeriesKind, TIME_COLUMN};
pub use thrust_panels::thrust_rate;

/// Draws `figure` for `runs`, overlaid, as an SVG document.
///
/// Runs with the same label share a colour and a legend entry; the Table-1 controller labels
/// always get the same colour. Errors are for bad input only: no runs, a missing column, columns
/// of different lengths, invalid options, or no data at all for the solver and identification
/// figures.
pub fn render(
    figure: Figure,
    runs: &[RunSeries],
    options: &FigureOptions,
) -> Result<String, PlotError> {
    options.validate()?;
    if runs.is_empty() {
        return Err(PlotError::NoRuns);
    }
    for run in runs {
        run.check_lengths()?;
    }
    let labels: Vec<&str> = runs.iter().map(|run| run.label.as_str()).collect();
    let colours = palette::assign(&labels);
    let colour_of: Vec<usize> = labels
        .iter()
        .map(|label| {
            colours
                .iter()
                .position(|style| style.label == *label)
                .expect("every label has a colour")
        })
        .collect();
    let (panels, columns) = panels::build(figure, runs, options, &colour_of)?;
    let title = options.title.as_deref().unwrap_or(figure.title());
    draw::draw(title, &panels, columns, &colours, options)
}

/// The time the payload was picked up: the first sample at which the trace's `payload_attached`
/// column turns from 0 to 1, in seconds. `None` without that column or without a pickup.
pub fn pickup_time_s(run: &RunSeries) -> Option<f64> {
    let time = run.column(TIME_COLUMN)?;
    let attached = run.column("payload_attached")?;
    attached
        .windows(2)
        .position(|pair| pair[0] < 0.5 && pair[1] >= 0.5)
        .and_then(|index| time.get(index + 1).copied())
}
