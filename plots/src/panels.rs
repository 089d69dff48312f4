//! What each figure shows: its panels and their lines, before any drawing.

use std::borrow::Cow;
use std::f64::consts::PI;

use crate::series::{RunSeries, SeriesKind};
use crate::{Figure, FigureOptions, PlotError};

/// One set of axes of a figure.
pub(crate) struct Panel<'a> {
    pub title: String,
    pub y_label: String,
    pub lines: Vec<Line<'a>>,
    /// Horizontal dashed lines across the panel (saturation limits), in the y unit.
    pub levels: Vec<f64>,
}

/// One curve of a panel.
pub(crate) struct Line<'a> {
    pub time: &'a [f64],
    pub values: Cow<'a, [f64]>,
    pub kind: LineKind,
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum LineKind {
    /// A run, drawn in the colour of legend entry `colour`.
    Run { colour: usize },
    /// The reference trajectory, dashed black.
    Reference,
}

/// A degree of freedom of η, with the letters of the paper.
struct Dof {
    column: &'static str,
    symbol: &'static str,
    unit: &'static str,
    /// The paper controls 4 DOF; roll and pitch have no reference column and a desired value of 0.
    has_reference: bool,
    is_angle: bool,
}

const DOFS: [Dof; 6] = [
    Dof {
        column: "x",
        symbol: "x",
        unit: "m",
        has_reference: true,
        is_angle: false,
    },
    Dof {
        column: "y",
        symbol: "y",
        unit: "m",
        has_reference: true,
        is_angle: false,
    },
    Dof {
        column: "z",
        symbol: "z",
        unit: "m",
        has_reference: true,
        is_angle: false,
    },
    Dof {
        column: "phi",
        symbol: "φ",
        unit: "rad",
        has_reference: false,
        is_angle: true,
    },
    Dof {
        column: "theta",
        symbol: "θ",
        unit: "rad",
        has_reference: false,
        is_angle: true,
    },
    Dof {
        column: "psi",
        symbol: "ψ",
        unit: "rad",
        has_reference: true,
        is_angle: true,
    },
];

/// `(a) title`, ..., `(z) title`, then `(aa) title`, `(ab) title`, ...
fn lettered(index: usize, title: &str) -> String {
    let letter = |index: usize| char::from(b'a' + (index % 26) as u8);
    let letters = if index < 26 {
        letter(index).to_string()
    } else {
        format!("{}{}", letter(index / 26 - 1), letter(index))
    };
    format!("({letters}) {title}")
}

/// The panels of `figure`. `colour_of(run)` is the legend entry of each run.
pub(crate) fn build<'a>(
    figure: Figure,
    runs: &'a [RunSeries],
    options: &FigureOptions,
    colour_of: &[usize],
) -> Result<Vec<Panel<'a>>, PlotError> {
    match figure {
        Figure::Displacement => displacement(runs, colour_of),
        Figure::Error => error(runs, colour_of),
        Figure::Thrust => thrust(runs, options, colour_of),
        Figure::Solver => named(figure, SeriesKind::SolveTime, runs, colour_of),
        Figure::Identification => named(figure, SeriesKind::IdentifiedParameter, runs, colour_of),
    }
}

fn required<'a>(run: &'a RunSeries, column: &str, figure: Figure) -> Result<&'a [f64], PlotError> {
    run.column(column).ok_or_else(|| PlotError::MissingColumn {
        run: run.label.clone(),
        column: column.to_owned(),
        figure,
    })
}

/// Figure 6: η against the reference of the first run that has one.
fn displacement<'a>(
    runs: &'a [RunSeries],
    colour_of: &[usize],
) -> Result<Vec<Panel<'a>>, PlotError> {
    let figure = Figure::Displacement;
    let mut panels = Vec::with_capacity(DOFS.len());
    for (index, dof) in DOFS.iter().enumerate() {
        let mut lines = Vec::with_capacity(runs.len() + 1);
        for (run, &colour) in runs.iter().zip(colour_of) {
            lines.push(Line {
                time: run.time(figure)?,
                values: Cow::Borrowed(required(run, dof.column, figure)?),
                kind: LineKind::Run { colour },
            });
        }
        let reference_column = format!("{}_ref", dof.column);
        if let Some((run, reference)) = runs
            .iter()
            .find_map(|run| run.column(&reference_column).map(|values| (run, values)))
        {
            lines.push(Line {
                time: run.time(figure)?,
                values: Cow::Borrowed(reference),
                kind: LineKind::Reference,
            });
        }
        panels.push(Panel {
            title: lettered(index, dof.symbol),
            y_label: format!("{} ({})", dof.symbol, dof.unit),
            lines,
            levels: Vec::new(),
        });
    }
    Ok(panels)
}

/// Wraps an angle difference into (-π, π].
fn wrap_angle(angle: f64) -> f64 {
    let wrapped = angle.rem_euclid(2.0 * PI);
    if wrapped > PI {
        wrapped - 2.0 * PI
    } else {
        wrapped
    }
}

/// Figure 7: the error column of the trace (`e_x`, `error_x` or `x_error`) or, without one,
/// desired minus actual, with angle differences wrapped into (-π, π].
fn error<'a>(runs: &'a [RunSeries], colour_of: &[usize]) -> Result<Vec<Panel<'a>>, PlotError> {
    let figure = Figure::Error;
    let mut panels = Vec::with_capacity(DOFS.len());
    for (index, dof) in DOFS.iter().enumerate() {
        let mut lines = Vec::with_capacity(runs.len());
        for (run, &colour) in runs.iter().zip(colour_of) {
            let stored = [
                format!("e_{}", dof.column),
                format!("error_{}", dof.column),
                format!("{}_error", dof.column),
            ]
            .iter()
            .find_map(|name| run.column(name));
            let values = match stored {
                Some(values) => Cow::Borrowed(values),
                None => {
                    let actual = required(run, dof.column, figure)?;
                    let reference_column = format!("{}_ref", dof.column);
                    let reference = match run.column(&reference_column) {
                        Some(reference) => Some(reference),
                        None if !dof.has_reference => None,
                        None => {
                            return Err(PlotError::MissingColumn {
                                run: run.label.clone(),
                                column: reference_column,
                                figure,
                            });
                        }
                    };
                    Cow::Owned(
                        actual
                            .iter()
                            .enumerate()
                            .map(|(sample, &actual)| {
                                let desired = reference.map_or(0.0, |reference| reference[sample]);
                                let difference = desired - actual;
                                if dof.is_angle {
                                    wrap_angle(difference)
                                } else {
                                    difference
                                }
                            })
                            .collect(),
                    )
                }
            };
            lines.push(Line {
                time: run.time(figure)?,
                values,
                kind: LineKind::Run { colour },
            });
        }
        panels.push(Panel {
            title: lettered(index, dof.symbol),
            y_label: format!("{}_d - {} ({})", dof.symbol, dof.symbol, dof.unit),
            lines,
            levels: Vec::new(),
        });
    }
    Ok(panels)
}

/// Figure 8: `thrust_1`, `thrust_2`, ... for as many thrusters as any run has.
fn thrust<'a>(
    runs: &'a [RunSeries],
    options: &FigureOptions,
    colour_of: &[usize],
) -> Result<Vec<Panel<'a>>, PlotError> {
    let figure = Figure::Thrust;
    let thrusters = runs
        .iter()
        .map(|run| {
            (1..)
                .take_while(|number| run.column(&format!("thrust_{number}")).is_some())
                .count()
        })
        .max()
        .unwrap_or(0);
    if thrusters == 0 {
        return Err(PlotError::MissingColumn {
            run: runs[0].label.clone(),
            column: "thrust_1".into(),
            figure,
        });
    }
    let mut panels = Vec::with_capacity(thrusters);
    for index in 0..thrusters {
        let number = index + 1;
        let column = format!("thrust_{number}");
        let mut lines = Vec::with_capacity(runs.len());
        for (run, &colour) in runs.iter().zip(colour_of) {
            if let Some(values) = run.column(&column) {
                lines.push(Line {
                    time: run.time(figure)?,
                    values: Cow::Borrowed(values),
                    kind: LineKind::Run { colour },
                });
            }
        }
        let levels = options
            .thrust_limits_of(index)
            .map(|limits| vec![limits.min_newtons, limits.max_newtons])
            .unwrap_or_default();
        panels.push(Panel {
            title: lettered(index, &format!("thruster {number}")),
            y_label: format!("f_t,{number} (N)"),
            lines,
            levels,
        });
    }
    Ok(panels)
}

/// The solver and identification figures: one panel per series name, in order of first
/// appearance, with a line for every run that has it.
fn named<'a>(
    figure: Figure,
    kind: SeriesKind,
    runs: &'a [RunSeries],
    colour_of: &[usize],
) -> Result<Vec<Panel<'a>>, PlotError> {
    let mut panels: Vec<(String, Panel<'a>)> = Vec::new();
    for (run, &colour) in runs.iter().zip(colour_of) {
        for series in run.series.iter().filter(|series| series.kind == kind) {
            let position = match panels.iter().position(|(name, _)| *name == series.name) {
                Some(position) => position,
                None => {
                    let y_label = if series.unit.is_empty() {
                        series.name.clone()
                    } else {
                        format!("{} ({})", series.name, series.unit)
                    };
                    let title = lettered(panels.len(), &series.name);
                    panels.push((
                        series.name.clone(),
                        Panel {
                            title,
                            y_label,
                            lines: Vec::new(),
                            levels: Vec::new(),
                        },
                    ));
                    panels.len() - 1
                }
            };
            panels[position].1.lines.push(Line {
                time: &series.time_s,
                values: Cow::Borrowed(&series.values),
                kind: LineKind::Run { colour },
            });
        }
    }
    if panels.is_empty() {
        return Err(PlotError::NoData {
            figure,
            needed: match kind {
                SeriesKind::SolveTime => "a solve-time series, from an MPC or AMPC run",
                SeriesKind::IdentifiedParameter => {
                    "an identified-parameter series, from an AMPC run"
                }
            },
        });
    }
    if panels.len() == 1 {
        // A single panel needs no letter.
        panels[0].1.title = panels[0].0.clone();
    }
    Ok(panels.into_iter().map(|(_, panel)| panel).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panels_past_z_get_double_letters() {
        assert_eq!(lettered(0, "x"), "(a) x");
        assert_eq!(lettered(25, "x"), "(z) x");
        assert_eq!(lettered(26, "x"), "(aa) x");
        assert_eq!(lettered(53, "x"), "(bb) x");
    }

    /// The columns and units the figures read are those of the simulation's channel table.
    #[test]
    fn figures_read_the_channels_of_the_trace_table_in_their_units() {
        use rovlab_sim::experiment::channels::{ChannelSet, unit_of};
        for dof in &DOFS {
            assert_eq!(unit_of(dof.column), Some(dof.unit), "{}", dof.column);
            let error = format!("error_{}", dof.column);
            let reference = format!("{}_ref", dof.column);
            assert_eq!(
                unit_of(&reference).is_some(),
                dof.has_reference,
                "{reference}"
            );
            if dof.has_reference {
                assert_eq!(unit_of(&error), Some(dof.unit), "{error}");
            }
        }
        let set = ChannelSet::standard();
        let thrusters = (1..)
            .take_while(|number| set.get(&format!("thrust_{number}")).is_some())
            .count();
        assert_eq!(thrusters, 4);
        assert_eq!(
            unit_of("thrust_1"),
            Some("N"),
            "the thrust figure's f_t (N)"
        );
        assert!(unit_of("payload_attached").is_some());
    }

    #[test]
    fn angle_differences_wrap_into_minus_pi_to_pi() {
        assert!((wrap_angle(2.0 * PI - 0.1) + 0.1).abs() < 1e-12);
        assert!((wrap_angle(-2.0 * PI + 0.1) - 0.1).abs() < 1e-12);
        assert_eq!(wrap_angle(0.5), 0.5);
    }
}
