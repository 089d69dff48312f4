//! Figure 8 (thrust) and the thrust-rate figure: a panel per thruster with every run overlaid,
//! or (with [`FigureOptions::per_run`]) a row of panels per run, each on its own scale.

use std::borrow::Cow;

use crate::panels::{Line, LineKind, Panel, lettered, required};
use crate::series::RunSeries;
use crate::{Figure, FigureOptions, PlotError};

/// The panels and, per run, as many panel columns as thrusters.
pub(crate) fn build<'a>(
    figure: Figure,
    runs: &'a [RunSeries],
    options: &FigureOptions,
    colour_of: &[usize],
) -> Result<(Vec<Panel<'a>>, Option<usize>), PlotError> {
    let thrusters = thruster_count(runs);
    if thrusters == 0 {
        return Err(PlotError::MissingColumn {
            run: runs[0].label.clone(),
            column: "thrust_1".into(),
            figure,
        });
    }
    if !options.per_run {
        let mut panels = Vec::with_capacity(thrusters);
        for index in 0..thrusters {
            let mut lines = Vec::with_capacity(runs.len());
            for (run, &colour) in runs.iter().zip(colour_of) {
                lines.extend(line(figure, run, index, colour)?);
            }
            panels.push(panel(
                figure,
                options,
                index,
                lettered(index, &name(index)),
                lines,
            ));
        }
        return Ok((panels, None));
    }
    let mut panels = Vec::with_capacity(thrusters * runs.len());
    for (run, &colour) in runs.iter().zip(colour_of) {
        for index in 0..thrusters {
            let lines = line(figure, run, index, colour)?.into_iter().collect();
            let title = lettered(panels.len(), &format!("{}, {}", name(index), run.label));
            panels.push(panel(figure, options, index, title, lines));
        }
    }
    Ok((panels, Some(thrusters)))
}

/// As many thrusters as any run has `thrust_1`, `thrust_2`, ... columns.
fn thruster_count(runs: &[RunSeries]) -> usize {
    runs.iter()
        .map(|run| {
            (1..)
                .take_while(|number| run.column(&format!("thrust_{number}")).is_some())
                .count()
        })
        .max()
        .unwrap_or(0)
}

fn name(index: usize) -> String {
    format!("thruster {}", index + 1)
}

fn panel<'a>(
    figure: Figure,
    options: &FigureOptions,
    index: usize,
    title: String,
    lines: Vec<Line<'a>>,
) -> Panel<'a> {
    let number = index + 1;
    let (y_label, levels) = if figure == Figure::ThrustRate {
        (format!("df_t,{number}/dt (N/s)"), Vec::new())
    } else {
        let levels = options
            .thrust_limits_of(index)
            .map(|limits| vec![limits.min_newtons, limits.max_newtons])
            .unwrap_or_default();
        (format!("f_t,{number} (N)"), levels)
    };
    Panel {
        title,
        y_label,
        lines,
        levels,
        log_y: false,
    }
}

/// The line of thruster `index` of `run` (none if the run lacks that thruster): the thrust, or
/// its rate of change.
fn line<'a>(
    figure: Figure,
    run: &'a RunSeries,
    index: usize,
    colour: usize,
) -> Result<Option<Line<'a>>, PlotError> {
    let Some(thrust) = run.column(&format!("thrust_{}", index + 1)) else {
        return Ok(None);
    };
    let time = required(run, crate::TIME_COLUMN, figure)?;
    let kind = LineKind::Run { colour };
    if figure == Figure::Thrust {
        return Ok(Some(Line {
            time,
            values: Cow::Borrowed(thrust),
            kind,
        }));
    }
    let rate = thrust_rate(time, thrust);
    Ok(Some(Line {
        time: time.get(1..).unwrap_or_default(),
        values: Cow::Owned(rate),
        kind,
    }))
}

/// The rate of change of thrust between consecutive samples, (f_k − f_{k−1}) / (t_k − t_{k−1})
/// at t_k, as Table 1's RMS df_t/dt takes it; NaN where the time does not advance.
pub fn thrust_rate(time: &[f64], thrust: &[f64]) -> Vec<f64> {
    time.windows(2)
        .zip(thrust.windows(2))
        .map(|(t, f)| {
            let step = t[1] - t[0];
            if step > 0.0 {
                (f[1] - f[0]) / step
            } else {
                f64::NAN
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_is_the_difference_quotient_at_the_later_sample() {
        let rate = thrust_rate(&[0.0, 0.1, 0.3, 0.3], &[1.0, 2.0, 1.0, 5.0]);
        assert_eq!(rate.len(), 3);
        assert!((rate[0] - 10.0).abs() < 1e-12);
        assert!((rate[1] + 5.0).abs() < 1e-12);
        assert!(rate[2].is_nan(), "no time step, no rate");
    }
}
