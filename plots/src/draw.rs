//! Drawing panels into one SVG document with plotters.
//!
//! Text is written as SVG `<text>` elements; plotters' built-in size estimate lays it out, so no
//! system font is read.

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::downsample::downsample_min_max;
use crate::palette;
use crate::panels::{LineKind, Panel};
use crate::{FigureOptions, PlotError};

const FONT: &str = "sans-serif";
const ROW_HEIGHT_PX: u32 = 260;
const TITLE_HEIGHT_PX: u32 = 30;
const LEGEND_ROW_HEIGHT_PX: u32 = 22;
const RUN_STROKE_PX: u32 = 2;

/// A legend entry: a sample of the line and its label.
struct LegendEntry {
    label: String,
    colour: RGBColor,
    dashed: bool,
}

fn drawing_error(error: impl std::fmt::Display) -> PlotError {
    PlotError::Drawing(error.to_string())
}

/// Draws `panels` in a grid under a title and a legend of `colours` (one entry per run label).
pub(crate) fn draw(
    title: &str,
    panels: &[Panel<'_>],
    colours: &[(String, RGBColor)],
    options: &FigureOptions,
) -> Result<String, PlotError> {
    let columns = match panels.len() {
        0 | 1 => 1,
        2..=6 => 2,
        _ => 3,
    };
    let rows = panels.len().div_ceil(columns).max(1);
    let legend = legend_entries(panels, colours, options);
    let width = options.width_px;
    let legend_layout = layout_legend(&legend, width);
    let legend_rows = legend_layout.last().map_or(1, |(_, row, _)| row + 1);
    let header = TITLE_HEIGHT_PX + legend_rows as u32 * LEGEND_ROW_HEIGHT_PX + 6;
    let height = options
        .height_px
        .unwrap_or(header + rows as u32 * ROW_HEIGHT_PX);
    let time_range = shared_time_range(panels);

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing_error)?;
        let (top, body) = root.split_vertically(header.min(height / 2));
        draw_header(&top, title, &legend, &legend_layout)?;
        let areas = body.split_evenly((rows, columns));
        for (area, panel) in areas.iter().zip(panels) {
            draw_panel(area, panel, time_range, colours, options)?;
        }
        root.present().map_err(drawing_error)?;
    }
    Ok(svg)
}

/// The runs drawn in some panel (an experiment's PID run has no identified parameters), then the
/// reference, the saturation limits and the pickup when the figure shows them.
fn legend_entries(
    panels: &[Panel<'_>],
    colours: &[(String, RGBColor)],
    options: &FigureOptions,
) -> Vec<LegendEntry> {
    let drawn = |index: usize| {
        panels.iter().any(|panel| {
            panel
                .lines
                .iter()
                .any(|line| line.kind == LineKind::Run { colour: index })
        })
    };
    let mut legend: Vec<LegendEntry> = colours
        .iter()
        .enumerate()
        .filter(|(index, _)| drawn(*index))
        .map(|(_, (label, colour))| LegendEntry {
            label: label.clone(),
            colour: *colour,
            dashed: false,
        })
        .collect();
    let has_reference = panels.iter().any(|panel| {
        panel
            .lines
            .iter()
            .any(|line| line.kind == LineKind::Reference)
    });
    if has_reference {
        legend.push(LegendEntry {
            label: "reference".into(),
            colour: palette::REFERENCE,
            dashed: true,
        });
    }
    if panels.iter().any(|panel| !panel.levels.is_empty()) {
        legend.push(LegendEntry {
            label: "saturation limit".into(),
            colour: palette::LIMIT,
            dashed: true,
        });
    }
    if let Some(pickup) = options.pickup_time_s {
        legend.push(LegendEntry {
            label: format!("pickup (t = {pickup} s)"),
            colour: palette::PICKUP,
            dashed: true,
        });
    }
    legend
}

/// One time axis for every panel, so that the panels line up.
fn shared_time_range(panels: &[Panel<'_>]) -> (f64, f64) {
    let time_range = extent(panels.iter().flat_map(|panel| {
        panel
            .lines
            .iter()
            .flat_map(|line| line.time.iter().copied())
    }))
    .unwrap_or((0.0, 1.0));
    if time_range.1 > time_range.0 {
        time_range
    } else {
        padded(time_range)
    }
}

/// Where each legend entry goes: (x offset, row, text width), wrapping at the figure's width.
fn layout_legend(legend: &[LegendEntry], width: u32) -> Vec<(i32, usize, i32)> {
    let mut layout = Vec::with_capacity(legend.len());
    let (mut x, mut row) = (16, 0);
    for entry in legend {
        let text_width = (entry.label.chars().count() as f64 * 7.5).ceil() as i32;
        let entry_width = 30 + text_width + 24;
        if x + entry_width > width as i32 && x > 16 {
            x = 16;
            row += 1;
        }
        layout.push((x, row, text_width));
        x += entry_width;
    }
    layout
}

fn draw_header(
    area: &DrawingArea<SVGBackend<'_>, Shift>,
    title: &str,
    legend: &[LegendEntry],
    layout: &[(i32, usize, i32)],
) -> Result<(), PlotError> {
    let (width, _) = area.dim_in_pixel();
    let title_style = TextStyle::from((FONT, 18).into_font())
        .pos(Pos::new(HPos::Center, VPos::Center))
        .color(&BLACK);
    area.draw(&Text::new(
        title.to_owned(),
        (width as i32 / 2, TITLE_HEIGHT_PX as i32 / 2),
        title_style,
    ))
    .map_err(drawing_error)?;

    let label_style = TextStyle::from((FONT, 14).into_font())
        .pos(Pos::new(HPos::Left, VPos::Center))
        .color(&BLACK);
    for (entry, &(x, row, _)) in legend.iter().zip(layout) {
        let y =
            (TITLE_HEIGHT_PX + row as u32 * LEGEND_ROW_HEIGHT_PX + LEGEND_ROW_HEIGHT_PX / 2) as i32;
        let sample = [(x, y), (x + 24, y)];
        if entry.dashed {
            area.draw(&DashedPathElement::new(
                sample,
                5,
                3,
                entry.colour.stroke_width(1),
            ))
        } else {
            area.draw(&PathElement::new(
                sample,
                entry.colour.stroke_width(RUN_STROKE_PX),
            ))
        }
        .map_err(drawing_error)?;
        area.draw(&Text::new(
            entry.label.clone(),
            (x + 30, y),
            label_style.clone(),
        ))
        .map_err(drawing_error)?;
    }
    Ok(())
}

/// The finite extent of `values`, or `None` if there is no finite value.
fn extent(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .into_iter()
        .filter(|value| value.is_finite())
        .fold(None, |range, value| match range {
            None => Some((value, value)),
            Some((low, high)) => Some((low.min(value), high.max(value))),
        })
}

/// Widens a range by 5 % on each side, and a single value to a visible range.
fn padded((low, high): (f64, f64)) -> (f64, f64) {
    let span = high - low;
    if span > 0.0 && span.is_finite() {
        (low - 0.05 * span, high + 0.05 * span)
    } else {
        let half = if low == 0.0 { 1.0 } else { 0.1 * low.abs() };
        (low - half, high + half)
    }
}

fn draw_panel(
    area: &DrawingArea<SVGBackend<'_>, Shift>,
    panel: &Panel<'_>,
    time_range: (f64, f64),
    colours: &[(String, RGBColor)],
    options: &FigureOptions,
) -> Result<(), PlotError> {
    let value_range = padded(
        extent(
            panel
                .lines
                .iter()
                .flat_map(|line| line.values.iter().copied())
                .chain(panel.levels.iter().copied()),
        )
        .unwrap_or((0.0, 0.0)),
    );

    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FONT, 15))
        .margin(8)
        .margin_right(24)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(time_range.0..time_range.1, value_range.0..value_range.1)
        .map_err(drawing_error)?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc(panel.y_label.as_str())
        .x_labels(8)
        .y_labels(6)
        .light_line_style(TRANSPARENT)
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 13))
        .draw()
        .map_err(drawing_error)?;

    let pixel_columns = chart.plotting_area().dim_in_pixel().0.max(1) as usize;
    // Runs first, then the reference on top of them.
    let mut ordered: Vec<_> = panel.lines.iter().collect();
    ordered.sort_by_key(|line| line.kind == LineKind::Reference);
    for line in ordered {
        let points = downsample_min_max(line.time, &line.values, time_range, pixel_columns);
        match line.kind {
            LineKind::Run { colour } => chart
                .draw_series(LineSeries::new(
                    points,
                    colours[colour].1.stroke_width(RUN_STROKE_PX),
                ))
                .map(|_| ()),
            LineKind::Reference => chart
                .draw_series(DashedLineSeries::new(
                    points,
                    6,
                    4,
                    palette::REFERENCE.stroke_width(1),
                ))
                .map(|_| ()),
        }
        .map_err(drawing_error)?;
    }
    for &level in &panel.levels {
        chart
            .draw_series(DashedLineSeries::new(
                [(time_range.0, level), (time_range.1, level)],
                8,
                5,
                palette::LIMIT.stroke_width(1),
            ))
            .map_err(drawing_error)?;
    }
    if let Some(pickup) = options.pickup_time_s
        && (time_range.0..=time_range.1).contains(&pickup)
    {
        chart
            .draw_series(DashedLineSeries::new(
                [(pickup, value_range.0), (pickup, value_range.1)],
                4,
                4,
                palette::PICKUP.stroke_width(1),
            ))
            .map_err(drawing_error)?;
    }
    Ok(())
}
