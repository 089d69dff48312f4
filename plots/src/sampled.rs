//! Figures of Monte Carlo experiments: per controller the median trajectory with its p5–p95
//! band (Figures 6 and 7 over samples), a distribution (box) per metric, and the trade-off of
//! tracking error against actuator effort, one point per sample.
//!
//! Percentiles are type 7 (linear between order statistics, numpy's default), as in the tables.

use plotters::coord::combinators::IntoLogRange;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::{FigureOptions, PlotError, palette};

const FONT: &str = "sans-serif";
const PANEL_HEIGHT_PX: u32 = 240;
const HEADER_PX: u32 = 56;

fn drawing_error(error: impl std::fmt::Display) -> PlotError {
    PlotError::Drawing(error.to_string())
}

/// Type-7 percentile of ascending `sorted` at `p` in [0, 1]; NaN when empty.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    let Some(last) = sorted.len().checked_sub(1) else {
        return f64::NAN;
    };
    let h = last as f64 * p.clamp(0.0, 1.0);
    let below = h.floor() as usize;
    let above = (below + 1).min(last);
    sorted[below] + (h - below as f64) * (sorted[above] - sorted[below])
}

/// p5, p50 and p95 across samples at every row, over the rows all samples have.
pub fn bands(samples: &[&[f64]]) -> [Vec<f64>; 3] {
    let rows = samples.iter().map(|s| s.len()).min().unwrap_or(0);
    let mut out = [
        Vec::with_capacity(rows),
        Vec::with_capacity(rows),
        Vec::with_capacity(rows),
    ];
    let mut column = Vec::with_capacity(samples.len());
    for row in 0..rows {
        column.clear();
        column.extend(samples.iter().map(|s| s[row]).filter(|v| v.is_finite()));
        column.sort_by(f64::total_cmp);
        for (slot, p) in out.iter_mut().zip([0.05, 0.5, 0.95]) {
            slot.push(percentile(&column, p));
        }
    }
    out
}

/// One controller's band in one panel: p5, median and p95 at each time.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub label: String,
    pub time_s: Vec<f64>,
    pub p5: Vec<f64>,
    pub p50: Vec<f64>,
    pub p95: Vec<f64>,
    /// Samples the band is computed over.
    pub samples: usize,
}

/// One panel of a band figure: its y-axis name and a band per controller.
#[derive(Debug, Clone, PartialEq)]
pub struct BandPanel {
    pub name: String,
    pub bands: Vec<Band>,
}

/// The values of one metric, per controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Distribution {
    pub label: String,
    pub values: Vec<f64>,
}

/// One point per sample of one controller: (x, y).
#[derive(Debug, Clone, PartialEq)]
pub struct Scatter {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

fn colours_of<'a>(labels: impl Iterator<Item = &'a str>) -> Vec<(String, RGBColor)> {
    let labels: Vec<&str> = labels.collect();
    palette::assign(&labels)
        .into_iter()
        .map(|style| (style.label, style.colour))
        .collect()
}

fn colour(colours: &[(String, RGBColor)], label: &str) -> RGBColor {
    colours
        .iter()
        .find(|(known, _)| known == label)
        .map_or(palette::REFERENCE, |(_, c)| *c)
}

fn finite_extent(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (low, high) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
    if !low.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((high - low) * 0.05).max(1e-9 * (1.0 + low.abs()));
    (low - pad, high + pad)
}

/// Title and a legend line naming each controller in its colour.
fn header(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    title: &str,
    colours: &[(String, RGBColor)],
    note: &str,
) -> Result<(), PlotError> {
    let (width, _) = area.dim_in_pixel();
    let centred = TextStyle::from((FONT, 18).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
    area.draw(&Text::new(
        title.to_owned(),
        (width as i32 / 2, 14),
        centred,
    ))
    .map_err(drawing_error)?;
    let mut x = 16;
    for (label, colour) in colours {
        area.draw(&Rectangle::new(
            [(x, 32), (x + 20, 44)],
            colour.mix(0.6).filled(),
        ))
        .map_err(drawing_error)?;
        let style = TextStyle::from((FONT, 14).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        area.draw(&Text::new(label.clone(), (x + 26, 38), style))
            .map_err(drawing_error)?;
        x += 40 + (label.chars().count() as i32 * 8);
    }
    if !note.is_empty() {
        let style = TextStyle::from((FONT, 12).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        area.draw(&Text::new(note.to_owned(), (x + 10, 38), style))
            .map_err(drawing_error)?;
    }
    Ok(())
}

/// Per panel and controller the p5–p95 band (shaded) and the median (line), over time.
pub fn render_bands(
    title: &str,
    panels: &[BandPanel],
    options: &FigureOptions,
) -> Result<String, PlotError> {
    options.validate()?;
    if panels.iter().all(|p| p.bands.is_empty()) {
        return Err(PlotError::NoRuns);
    }
    let colours = colours_of(
        panels
            .iter()
            .flat_map(|p| p.bands.iter().map(|b| b.label.as_str())),
    );
    let samples = panels
        .iter()
        .flat_map(|p| p.bands.iter().map(|b| b.samples))
        .min()
        .unwrap_or(0);
    let columns = if panels.len() > 1 { 2 } else { 1 };
    let rows = panels.len().div_ceil(columns) as u32;
    let (width, height) = (options.width_px, HEADER_PX + rows * PANEL_HEIGHT_PX);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing_error)?;
        let (top, body) = root.split_vertically(HEADER_PX);
        let note = format!("median, p5–p95 band over ≥ {samples} samples");
        header(&top, title, &colours, &note)?;
        let areas = body.split_evenly((rows as usize, columns));
        for (area, panel) in areas.iter().zip(panels) {
            let bands = &panel.bands;
            let time = finite_extent(bands.iter().flat_map(|b| b.time_s.iter().copied()));
            let y = finite_extent(
                bands
                    .iter()
                    .flat_map(|b| b.p5.iter().chain(&b.p95).copied()),
            );
            let mut chart = ChartBuilder::on(area)
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(60)
                .build_cartesian_2d(time.0..time.1, y.0..y.1)
                .map_err(drawing_error)?;
            chart
                .configure_mesh()
                .x_desc("t (s)")
                .y_desc(panel.name.as_str())
                .label_style((FONT, 12))
                .draw()
                .map_err(drawing_error)?;
            for band in bands {
                let c = colour(&colours, &band.label);
                let outline: Vec<(f64, f64)> = band
                    .time_s
                    .iter()
                    .zip(&band.p95)
                    .map(|(t, v)| (*t, *v))
                    .chain(
                        band.time_s
                            .iter()
                            .zip(&band.p5)
                            .rev()
                            .map(|(t, v)| (*t, *v)),
                    )
                    .filter(|(_, v)| v.is_finite())
                    .collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(outline, c.mix(0.2).filled())))
                    .map_err(drawing_error)?;
                chart
                    .draw_series(LineSeries::new(
                        band.time_s
                            .iter()
                            .zip(&band.p50)
                            .map(|(t, v)| (*t, *v))
                            .filter(|(_, v)| v.is_finite()),
                        c.stroke_width(2),
                    ))
                    .map_err(drawing_error)?;
            }
        }
        root.present().map_err(drawing_error)?;
    }
    Ok(svg)
}

/// A box per controller: p25–p75 box, median line, p5–p95 whiskers and every sample as a dot.
pub fn render_distribution(
    title: &str,
    y_label: &str,
    distributions: &[Distribution],
    options: &FigureOptions,
) -> Result<String, PlotError> {
    options.validate()?;
    if distributions.iter().all(|d| d.values.is_empty()) {
        return Err(PlotError::NoRuns);
    }
    let colours = colours_of(distributions.iter().map(|d| d.label.as_str()));
    let y = finite_extent(distributions.iter().flat_map(|d| d.values.iter().copied()));
    let n = distributions.len() as f64;
    let height = HEADER_PX + 2 * PANEL_HEIGHT_PX;
    let mut svg = String::new();
    {
        let root =
            SVGBackend::with_string(&mut svg, (options.width_px, height)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing_error)?;
        let (top, body) = root.split_vertically(HEADER_PX);
        header(
            &top,
            title,
            &colours,
            "box p25–p75, whiskers p5–p95, one dot per sample",
        )?;
        let mut chart = ChartBuilder::on(&body)
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(70)
            .build_cartesian_2d(-0.5..n - 0.5, y.0..y.1)
            .map_err(drawing_error)?;
        let labels: Vec<String> = distributions.iter().map(|d| d.label.clone()).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(distributions.len())
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    labels.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_label)
            .label_style((FONT, 12))
            .draw()
            .map_err(drawing_error)?;
        for (i, distribution) in distributions.iter().enumerate() {
            let mut sorted: Vec<f64> = distribution
                .values
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .collect();
            if sorted.is_empty() {
                continue;
            }
            sorted.sort_by(f64::total_cmp);
            let q = |p| percentile(&sorted, p);
            let x = i as f64;
            let c = colour(&colours, &distribution.label);
            let stroke = c.stroke_width(2);
            chart
                .draw_series([
                    PathElement::new([(x, q(0.05)), (x, q(0.25))], stroke),
                    PathElement::new([(x, q(0.75)), (x, q(0.95))], stroke),
                    PathElement::new([(x - 0.12, q(0.05)), (x + 0.12, q(0.05))], stroke),
                    PathElement::new([(x - 0.12, q(0.95)), (x + 0.12, q(0.95))], stroke),
                    PathElement::new(
                        [(x - 0.25, q(0.5)), (x + 0.25, q(0.5))],
                        BLACK.stroke_width(2),
                    ),
                ])
                .map_err(drawing_error)?;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x - 0.25, q(0.25)), (x + 0.25, q(0.75))],
                    c.mix(0.35).filled(),
                )))
                .map_err(drawing_error)?;
            let count = sorted.len().max(1) as f64;
            chart
                .draw_series(sorted.iter().enumerate().map(|(k, v)| {
                    // Spread the dots sideways (deterministically) so that equal values show.
                    let dx = ((k as f64 / count) - 0.5) * 0.3;
                    Circle::new((x + 0.38 + dx * 0.3, *v), 2, c.mix(0.7).filled())
                }))
                .map_err(drawing_error)?;
        }
        root.present().map_err(drawing_error)?;
    }
    Ok(svg)
}

/// One dot per sample, a colour per controller, x on a log axis.
pub fn render_tradeoff(
    title: &str,
    x_label: &str,
    y_label: &str,
    scatters: &[Scatter],
    options: &FigureOptions,
) -> Result<String, PlotError> {
    options.validate()?;
    let positive = |(x, y): &(f64, f64)| x.is_finite() && *x > 0.0 && y.is_finite();
    if scatters.iter().all(|s| !s.points.iter().any(positive)) {
        return Err(PlotError::NoRuns);
    }
    let colours = colours_of(scatters.iter().map(|s| s.label.as_str()));
    let xs = scatters
        .iter()
        .flat_map(|s| s.points.iter().filter(|p| positive(p)).map(|p| p.0));
    let (x_low, x_high) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let (x_low, x_high) = (x_low / 1.3, x_high * 1.3);
    let y = finite_extent(
        scatters
            .iter()
            .flat_map(|s| s.points.iter().filter(|p| positive(p)).map(|p| p.1)),
    );
    let height = HEADER_PX + 2 * PANEL_HEIGHT_PX;
    let mut svg = String::new();
    {
        let root =
            SVGBackend::with_string(&mut svg, (options.width_px, height)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing_error)?;
        let (top, body) = root.split_vertically(HEADER_PX);
        header(&top, title, &colours, "one dot per sample")?;
        let mut chart = ChartBuilder::on(&body)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d((x_low..x_high).log_scale(), y.0..y.1)
            .map_err(drawing_error)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style((FONT, 12))
            .draw()
            .map_err(drawing_error)?;
        for scatter in scatters {
            let c = colour(&colours, &scatter.label);
            chart
                .draw_series(
                    scatter
                        .points
                        .iter()
                        .filter(|p| positive(p))
                        .map(|p| Circle::new(*p, 3, c.mix(0.75).filled())),
                )
                .map_err(drawing_error)?;
        }
        root.present().map_err(drawing_error)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_are_percentiles_across_samples_at_each_row() {
        let samples: Vec<Vec<f64>> = (0..=100)
            .map(|k| vec![k as f64, -(k as f64), 1.0])
            .collect();
        let refs: Vec<&[f64]> = samples.iter().map(Vec::as_slice).collect();
        let [p5, p50, p95] = bands(&refs);
        assert_eq!(p5, [5.0, -95.0, 1.0]);
        assert_eq!(p50, [50.0, -50.0, 1.0]);
        assert_eq!(p95, [95.0, -5.0, 1.0]);
    }

    fn texts(svg: &str) -> Vec<String> {
        let doc = roxmltree::Document::parse(svg).unwrap();
        doc.descendants()
            .filter(|n| n.has_tag_name("text"))
            .map(|n| n.text().unwrap_or_default().trim().to_string())
            .collect()
    }

    #[test]
    fn each_figure_names_its_controllers_and_draws_their_data() {
        let options = FigureOptions::default();
        let band = Band {
            label: "PID".into(),
            time_s: vec![0.0, 1.0, 2.0],
            p5: vec![-1.0, -1.0, -1.0],
            p50: vec![0.0, 0.5, 0.0],
            p95: vec![1.0, 1.0, 1.0],
            samples: 10,
        };
        let svg = render_bands(
            "Figure 6",
            &[BandPanel {
                name: "z (m)".into(),
                bands: vec![band],
            }],
            &options,
        )
        .unwrap();
        assert!(texts(&svg).iter().any(|t| t == "PID"));
        assert!(
            svg.contains("<polygon") || svg.contains("<path"),
            "a band is drawn"
        );

        let distributions = [
            Distribution {
                label: "PID".into(),
                values: vec![1.0, 2.0, 3.0],
            },
            Distribution {
                label: "MPC".into(),
                values: vec![0.5, 0.6],
            },
        ];
        let svg = render_distribution("RMSE z", "RMSE z (m)", &distributions, &options).unwrap();
        let labels = texts(&svg);
        assert!(labels.iter().any(|t| t == "MPC"), "{labels:?}");
        assert_eq!(svg.matches("<circle").count(), 5, "a dot per sample");

        let scatter = [Scatter {
            label: "PID".into(),
            points: vec![(10.0, 0.1), (1000.0, 0.2), (-1.0, 0.3)],
        }];
        let svg = render_tradeoff("trade-off", "rate", "error", &scatter, &options).unwrap();
        assert_eq!(
            svg.matches("<circle").count(),
            2,
            "non-positive x left off the log axis"
        );
        assert!(render_tradeoff("t", "x", "y", &[], &options).is_err());
    }
}
