//! The figures as SVG documents: structure, legend, markers, downsampling and size.

use rovlab_plots::{
    Figure, FigureOptions, NamedSeries, PlotError, RunSeries, SeriesKind, ThrustLimits,
    downsample_min_max, pickup_time_s, render,
};

const DOFS: [&str; 6] = ["x", "y", "z", "phi", "theta", "psi"];
const PID_STROKE: &str = "#1F77B4";
const MPC_STROKE: &str = "#D62728";
const LIMIT_STROKE: &str = "#6E6E6E";
const PICKUP_STROKE: &str = "#A0A0A0";
const REFERENCE_STROKE: &str = "#000000";

/// A trace shaped like the core's: `samples` steps of 0.01 s, the payload attached at 35 s.
fn paper_like_run(label: &str, samples: usize) -> RunSeries {
    let time: Vec<f64> = (0..samples).map(|step| step as f64 * 0.01).collect();
    let wave = |scale: f64, phase: f64| -> Vec<f64> {
        time.iter()
            .map(|t| scale * (0.3 * t + phase).sin())
            .collect()
    };
    let mut run = RunSeries::new(label).with_column("t", time.clone());
    for (index, dof) in DOFS.into_iter().enumerate() {
        run = run.with_column(dof, wave(1.0 + index as f64, index as f64));
    }
    for (index, dof) in ["x", "y", "z", "psi"].into_iter().enumerate() {
        run = run.with_column(format!("{dof}_ref"), wave(1.0, index as f64 + 0.2));
    }
    for thruster in 1..=4 {
        run = run.with_column(format!("thrust_{thruster}"), wave(30.0, thruster as f64));
    }
    let attached = time.iter().map(|&t| f64::from(t >= 35.0)).collect();
    run.with_column("payload_attached", attached)
}

fn solve_times(label: &str) -> RunSeries {
    let steps: Vec<f64> = (0..700).map(|step| step as f64 * 0.1).collect();
    paper_like_run(label, 7000).with_series(NamedSeries {
        kind: SeriesKind::SolveTime,
        name: "solve time".into(),
        unit: "ms".into(),
        values: steps.iter().map(|t| 0.4 + 0.01 * t).collect(),
        time_s: steps,
    })
}

/// Parses the document as XML and returns its `<polyline>` strokes, in order.
fn polyline_strokes(svg: &str) -> Vec<String> {
    let document = roxmltree::Document::parse(svg).expect("the SVG is well-formed XML");
    assert_eq!(document.root_element().tag_name().name(), "svg");
    document
        .descendants()
        .filter(|node| node.has_tag_name("polyline"))
        .map(|node| node.attribute("stroke").unwrap_or_default().to_owned())
        .collect()
}

/// Solid run lines are the polylines of more than two points (dashes and legend samples have two).
fn run_line_count(svg: &str, stroke: &str) -> usize {
    let document = roxmltree::Document::parse(svg).unwrap();
    document
        .descendants()
        .filter(|node| node.has_tag_name("polyline") && node.attribute("stroke") == Some(stroke))
        .filter(|node| node.attribute("points").unwrap().split_whitespace().count() > 2)
        .count()
}

fn texts(svg: &str) -> Vec<String> {
    let document = roxmltree::Document::parse(svg).unwrap();
    document
        .descendants()
        .filter(|node| node.has_tag_name("text"))
        .map(|node| node.text().unwrap_or_default().trim().to_owned())
        .collect()
}

#[test]
fn a_single_run_displacement_figure_has_six_panels_with_one_line_each_and_the_reference() {
    let svg = render(
        Figure::Displacement,
        &[paper_like_run("PID", 7000)],
        &FigureOptions::default(),
    )
    .unwrap();
    assert!(svg.starts_with("<svg"));
    assert_eq!(run_line_count(&svg, PID_STROKE), 6);
    let labels = texts(&svg);
    for title in ["(a) x", "(b) y", "(c) z", "(d) φ", "(e) θ", "(f) ψ"] {
        assert!(
            labels.iter().any(|text| text == title),
            "panel {title} missing"
        );
    }
    for axis in ["x (m)", "z (m)", "φ (rad)", "ψ (rad)", "t (s)"] {
        assert!(
            labels.iter().any(|text| text == axis),
            "axis label {axis} missing"
        );
    }
    assert!(labels.iter().any(|text| text == "PID"));
    assert!(labels.iter().any(|text| text == "reference"));
    assert!(
        polyline_strokes(&svg)
            .iter()
            .any(|stroke| stroke == REFERENCE_STROKE)
    );
}

#[test]
fn overlaid_runs_get_one_colour_per_controller_and_a_legend_entry_each() {
    let runs = [
        paper_like_run("PID", 3000),
        paper_like_run("MPC", 3000),
        paper_like_run("MPC", 3000),
    ];
    let svg = render(Figure::Error, &runs, &FigureOptions::default()).unwrap();
    assert_eq!(run_line_count(&svg, PID_STROKE), 6);
    assert_eq!(run_line_count(&svg, MPC_STROKE), 12);
    let labels = texts(&svg);
    assert_eq!(labels.iter().filter(|text| *text == "PID").count(), 1);
    assert_eq!(labels.iter().filter(|text| *text == "MPC").count(), 1);
}

#[test]
fn the_thrust_figure_draws_the_saturation_limits_dashed_in_every_panel() {
    let options = FigureOptions {
        thrust_limits: vec![ThrustLimits {
            min_newtons: -25.0,
            max_newtons: 25.0,
        }],
        ..FigureOptions::default()
    };
    let svg = render(Figure::Thrust, &[paper_like_run("PID", 7000)], &options).unwrap();
    assert_eq!(run_line_count(&svg, PID_STROKE), 4);
    let dashes = polyline_strokes(&svg)
        .into_iter()
        .filter(|stroke| stroke == LIMIT_STROKE)
        .count();
    // Two limits in each of four panels, each drawn as many dashes.
    assert!(dashes > 8 * 10, "only {dashes} limit dashes");
    let labels = texts(&svg);
    assert!(labels.iter().any(|text| text == "saturation limit"));
    assert!(labels.iter().any(|text| text == "f_t,4 (N)"));
}

#[test]
fn the_pickup_time_is_read_from_the_trace_marked_and_named_in_the_legend() {
    let run = paper_like_run("PID", 7000);
    let pickup = pickup_time_s(&run).unwrap();
    assert!((pickup - 35.0).abs() < 1e-9);
    let options = FigureOptions {
        pickup_time_s: Some(pickup),
        ..FigureOptions::default()
    };
    let svg = render(Figure::Displacement, &[run], &options).unwrap();
    assert!(
        polyline_strokes(&svg)
            .iter()
            .any(|stroke| stroke == PICKUP_STROKE)
    );
    assert!(texts(&svg).iter().any(|text| text == "pickup (t = 35 s)"));
}

#[test]
fn the_solver_figure_overlays_the_solve_time_of_each_run() {
    let svg = render(
        Figure::Solver,
        &[solve_times("MPC"), solve_times("AMPC")],
        &FigureOptions::default(),
    )
    .unwrap();
    assert_eq!(run_line_count(&svg, MPC_STROKE), 1);
    assert!(texts(&svg).iter().any(|text| text == "solve time (ms)"));
    assert!(texts(&svg).iter().any(|text| text == "AMPC"));
}

#[test]
fn the_identification_figure_has_one_panel_per_parameter() {
    let times: Vec<f64> = (0..28).map(|step| step as f64 * 2.5).collect();
    let parameter = |name: &str, value: f64| NamedSeries {
        kind: SeriesKind::IdentifiedParameter,
        name: name.into(),
        unit: "kg".into(),
        time_s: times.clone(),
        values: times.iter().map(|t| value + 0.1 * t).collect(),
    };
    let run = paper_like_run("AMPC", 7000)
        .with_series(parameter("m_x", 127.5))
        .with_series(parameter("m_z", 188.5))
        .with_series(parameter("m_psi", 5.6));
    let svg = render(Figure::Identification, &[run], &FigureOptions::default()).unwrap();
    let labels = texts(&svg);
    for title in ["(a) m_x", "(b) m_z", "(c) m_psi"] {
        assert!(labels.iter().any(|text| text == title), "{title} missing");
    }
    assert!(labels.iter().any(|text| text == "m_z (kg)"));
}

#[test]
fn a_run_without_solver_series_has_no_solver_figure() {
    let error = render(
        Figure::Solver,
        &[paper_like_run("PID", 100)],
        &FigureOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(
        error,
        PlotError::NoData {
            figure: Figure::Solver,
            ..
        }
    ));
}

#[test]
fn missing_columns_and_columns_of_different_lengths_are_rejected_by_name() {
    let run = RunSeries::new("PID")
        .with_column("t", vec![0.0, 0.1])
        .with_column("x", vec![0.0, 0.1]);
    let error = render(Figure::Displacement, &[run], &FigureOptions::default()).unwrap_err();
    assert_eq!(
        error,
        PlotError::MissingColumn {
            run: "PID".into(),
            column: "y".into(),
            figure: Figure::Displacement
        }
    );

    let run = paper_like_run("PID", 10).with_column("extra", vec![1.0]);
    let error = render(Figure::Thrust, &[run], &FigureOptions::default()).unwrap_err();
    assert!(
        matches!(error, PlotError::LengthMismatch { name, expected: 10, found: 1, .. } if name == "extra")
    );

    assert_eq!(
        render(Figure::Thrust, &[], &FigureOptions::default()).unwrap_err(),
        PlotError::NoRuns
    );
}

#[test]
fn invalid_options_name_the_field() {
    let options = FigureOptions {
        width_px: 10,
        ..FigureOptions::default()
    };
    let error = render(Figure::Thrust, &[paper_like_run("PID", 10)], &options).unwrap_err();
    assert!(matches!(
        error,
        PlotError::InvalidOption {
            field: "width_px",
            ..
        }
    ));
}

#[test]
fn the_error_figure_is_desired_minus_actual_without_error_columns() {
    // x = 1 and x_ref = 3 everywhere: the x error panel's y axis must span 2.
    let samples = 50;
    let constant = |value: f64| vec![value; samples];
    let mut run =
        RunSeries::new("PID").with_column("t", (0..samples).map(|step| step as f64).collect());
    for dof in DOFS {
        run = run.with_column(dof, constant(1.0));
    }
    for dof in ["y", "z", "psi"] {
        run = run.with_column(format!("{dof}_ref"), constant(1.0));
    }
    run = run.with_column("x_ref", constant(3.0));
    let svg = render(Figure::Error, &[run], &FigureOptions::default()).unwrap();
    let labels = texts(&svg);
    assert!(
        labels.iter().any(|text| text == "2.00" || text == "2.0"),
        "{labels:?}"
    );
}

#[test]
fn downsampling_keeps_the_minimum_and_maximum_of_every_bucket_exactly() {
    let samples = 100_003;
    let buckets = 317;
    let time: Vec<f64> = (0..samples).map(|step| step as f64 * 0.001).collect();
    // Deterministic noise on a slow wave, with one spike.
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let values: Vec<f64> = time
        .iter()
        .enumerate()
        .map(|(index, t)| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let noise = (state % 10_000) as f64 / 10_000.0 - 0.5;
            let spike = if index == 54_321 { 1e3 } else { 0.0 };
            t.sin() + noise + spike
        })
        .collect();
    let range = (time[0], time[samples - 1]);
    let reduced = downsample_min_max(&time, &values, range, buckets);
    assert!(reduced.len() <= 4 * buckets);

    let bucket_of = |t: f64| {
        (((t - range.0) / (range.1 - range.0) * buckets as f64).floor() as usize).min(buckets - 1)
    };
    for bucket in 0..buckets {
        let members = || {
            time.iter()
                .zip(&values)
                .filter(|(t, _)| bucket_of(**t) == bucket)
                .map(|(_, v)| *v)
        };
        let expected_min = members().fold(f64::INFINITY, f64::min);
        let expected_max = members().fold(f64::NEG_INFINITY, f64::max);
        let kept: Vec<f64> = reduced
            .iter()
            .filter(|(t, _)| bucket_of(*t) == bucket)
            .map(|(_, v)| *v)
            .collect();
        assert!(
            kept.contains(&expected_min),
            "bucket {bucket} lost its minimum"
        );
        assert!(
            kept.contains(&expected_max),
            "bucket {bucket} lost its maximum"
        );
    }
    assert!(
        reduced.iter().any(|(_, v)| *v > 999.0),
        "the spike was dropped"
    );
    assert!(
        reduced.windows(2).all(|pair| pair[0].0 <= pair[1].0),
        "order changed"
    );
}

#[test]
fn a_million_point_series_renders_with_bounded_output_size() {
    let small = render(
        Figure::Thrust,
        &[paper_like_run("PID", 10_000)],
        &FigureOptions::default(),
    )
    .unwrap();
    let large = render(
        Figure::Thrust,
        &[paper_like_run("PID", 1_000_000)],
        &FigureOptions::default(),
    )
    .unwrap();
    assert_eq!(run_line_count(&large, PID_STROKE), 4);
    assert!(large.len() < 400_000, "{} bytes", large.len());
    assert!(
        large.len() < small.len() * 2,
        "{} vs {} bytes",
        large.len(),
        small.len()
    );
}

#[test]
fn figure_names_round_trip_and_unknown_names_are_rejected() {
    for figure in Figure::ALL {
        assert_eq!(figure.name().parse::<Figure>().unwrap(), figure);
    }
    assert_eq!("thrust.svg".parse::<Figure>().unwrap(), Figure::Thrust);
    assert!("phase".parse::<Figure>().is_err());
}

#[test]
fn runs_without_data_for_the_figure_are_left_out_of_the_legend() {
    let times: Vec<f64> = (0..28).map(|step| step as f64 * 2.5).collect();
    let ampc = paper_like_run("AMPC", 700).with_series(NamedSeries {
        kind: SeriesKind::IdentifiedParameter,
        name: "m_z".into(),
        unit: "kg".into(),
        values: times.iter().map(|t| 188.5 + t).collect(),
        time_s: times,
    });
    let svg = render(
        Figure::Identification,
        &[paper_like_run("PID", 700), ampc],
        &FigureOptions::default(),
    )
    .unwrap();
    let labels = texts(&svg);
    assert!(labels.iter().any(|text| text == "AMPC"));
    assert!(!labels.iter().any(|text| text == "PID"), "{labels:?}");
}

/// The numbers of the y axes' tick labels of the document (right-aligned, left of the axis).
fn numeric_texts(svg: &str) -> Vec<f64> {
    let document = roxmltree::Document::parse(svg).unwrap();
    document
        .descendants()
        .filter(|node| node.has_tag_name("text") && node.attribute("text-anchor") == Some("end"))
        .filter_map(|node| node.text()?.trim().replace('−', "-").parse::<f64>().ok())
        .collect()
}

#[test]
fn the_thrust_rate_figure_has_a_panel_per_thruster_in_newtons_per_second() {
    let svg = render(
        Figure::ThrustRate,
        &[paper_like_run("PID", 3000), paper_like_run("MPC", 3000)],
        &FigureOptions::default(),
    )
    .unwrap();
    let labels = texts(&svg);
    for number in 1..=4 {
        let axis = format!("df_t,{number}/dt (N/s)");
        assert!(labels.contains(&axis), "{axis} missing");
    }
    assert_eq!(run_line_count(&svg, PID_STROKE), 4);
    assert_eq!(run_line_count(&svg, MPC_STROKE), 4);
    assert!(
        labels
            .iter()
            .any(|text| text.contains("Rate of change of thrust"))
    );
    assert_eq!("thrust-rate".parse::<Figure>().unwrap(), Figure::ThrustRate);
}

#[test]
fn the_thrust_rate_of_a_ramp_is_its_slope() {
    // f = 30·sin(0.3 t + k): the rate is 9·cos(0.3 t + k), never above 9 N/s in size.
    let run = paper_like_run("PID", 3000);
    let time = run.column("t").unwrap();
    let rate = rovlab_plots::thrust_rate(time, run.column("thrust_1").unwrap());
    assert_eq!(rate.len(), time.len() - 1);
    for (k, value) in rate.iter().enumerate() {
        let middle = 0.5 * (time[k] + time[k + 1]);
        let exact = 9.0 * (0.3 * middle + 1.0).cos();
        assert!(
            (value - exact).abs() < 1e-3,
            "at {middle}: {value} vs {exact}"
        );
    }
    let svg = render(Figure::ThrustRate, &[run], &FigureOptions::default()).unwrap();
    let ticks = numeric_texts(&svg);
    assert!(ticks.iter().all(|tick| tick.abs() <= 70.0), "{ticks:?}");
}

#[test]
fn a_thrust_figure_per_run_gives_each_run_its_own_row_and_scale() {
    let mut chattering = paper_like_run("MF-HOSMC", 3000);
    for (name, values) in &mut chattering.columns {
        if name.starts_with("thrust_") {
            for (k, value) in values.iter_mut().enumerate() {
                *value = if k % 2 == 0 { 900.0 } else { -900.0 };
            }
        }
    }
    let runs = [paper_like_run("PID", 3000), chattering];
    let overlaid = render(Figure::Thrust, &runs, &FigureOptions::default()).unwrap();
    let options = FigureOptions {
        per_run: true,
        ..FigureOptions::default()
    };
    let split = render(Figure::Thrust, &runs, &options).unwrap();
    let labels = texts(&split);
    for title in [
        "(a) thruster 1, PID",
        "(d) thruster 4, PID",
        "(e) thruster 1, MF-HOSMC",
        "(h) thruster 4, MF-HOSMC",
    ] {
        assert!(
            labels.iter().any(|text| text == title),
            "{title} missing: {labels:?}"
        );
    }
    assert_eq!(run_line_count(&split, PID_STROKE), 4);
    // PID's ±30 N is on its own scale: its panels have ticks of tens of newtons, which the
    // overlaid figure (scaled to MF-HOSMC's ±900 N) has not.
    let small = |svg: &str| {
        numeric_texts(svg)
            .iter()
            .filter(|tick| tick.abs() > 0.0 && tick.abs() <= 40.0)
            .count()
    };
    assert!(small(&split) >= 4 * 2, "{:?}", numeric_texts(&split));
    assert_eq!(small(&overlaid), 0, "{:?}", numeric_texts(&overlaid));
    // Per run is an option of the thrust figures only.
    let displacement = render(Figure::Displacement, &runs, &options).unwrap();
    assert!(texts(&displacement).iter().any(|text| text == "(f) ψ"));
}

#[test]
fn the_solver_figure_has_a_log_axis_for_solve_times_over_decades() {
    let steps: Vec<f64> = (0..700).map(|step| step as f64 * 0.1).collect();
    let run = paper_like_run("MPC", 7000).with_series(NamedSeries {
        kind: SeriesKind::SolveTime,
        name: "solve time".into(),
        unit: "ms".into(),
        // 0.1 ms to 100 ms: three decades.
        values: steps.iter().map(|t| 0.1 * 1000f64.powf(t / 69.9)).collect(),
        time_s: steps,
    });
    let svg = render(Figure::Solver, &[run], &FigureOptions::default()).unwrap();
    let ticks = numeric_texts(&svg);
    // Decades as ticks: a linear axis over 0..100 has no tick at 0.1 or 1.
    for decade in [0.1, 1.0, 10.0, 100.0] {
        assert!(
            ticks.iter().any(|tick| (tick - decade).abs() < 1e-9),
            "no tick at {decade}: {ticks:?}"
        );
    }
}

#[test]
fn identified_parameters_have_readable_names_and_units() {
    let times: Vec<f64> = (0..28).map(|step| step as f64 * 2.5).collect();
    let mut run = paper_like_run("AMPC", 7000);
    for name in ["ident_a_zdot_zdot", "ident_b_zdot_Z", "ident_e_zdot"] {
        let (label, unit) = rovlab_plots::identified_parameter_label(name).unwrap();
        run = run.with_series(NamedSeries {
            kind: SeriesKind::IdentifiedParameter,
            name: label,
            unit,
            time_s: times.clone(),
            values: times.iter().map(|t| -0.5 + 0.01 * t).collect(),
        });
    }
    let svg = render(Figure::Identification, &[run], &FigureOptions::default()).unwrap();
    let labels = texts(&svg);
    for text in [
        "(a) A[ż, ż]",
        "A[ż, ż] (1/s)",
        "(b) B[ż, Z]",
        "B[ż, Z] (1/kg)",
        "E[ż] (m/s²)",
    ] {
        assert!(
            labels.iter().any(|label| label == text),
            "{text} missing: {labels:?}"
        );
    }
    assert!(!labels.iter().any(|label| label.contains("ident_")));
}

#[test]
fn twenty_runs_get_twenty_colours_and_the_next_repeats_one_dashed() {
    let runs: Vec<RunSeries> = (0..21)
        .map(|k| paper_like_run(&format!("kp={k}"), 500))
        .collect();
    let svg = render(Figure::Thrust, &runs[..20], &FigureOptions::default()).unwrap();
    let document = roxmltree::Document::parse(&svg).unwrap();
    let mut solid: Vec<&str> = document
        .descendants()
        .filter(|node| node.has_tag_name("polyline"))
        .filter(|node| node.attribute("points").unwrap().split_whitespace().count() > 2)
        .filter_map(|node| node.attribute("stroke"))
        .collect();
    solid.sort();
    solid.dedup();
    assert_eq!(solid.len(), 20, "{solid:?}");

    let first = document
        .descendants()
        .find(|node| {
            node.has_tag_name("polyline")
                && node.attribute("points").unwrap().split_whitespace().count() > 2
        })
        .and_then(|node| node.attribute("stroke"))
        .unwrap()
        .to_owned();
    let strokes_of = |svg: &str| {
        polyline_strokes(svg)
            .iter()
            .filter(|stroke| **stroke == first)
            .count()
    };
    // Alone in its colour: four lines and the legend's sample.
    assert_eq!(strokes_of(&svg), 5);
    // The 21st run has the first's colour, drawn dashed: many short dashes of it besides.
    let svg = render(Figure::Thrust, &runs, &FigureOptions::default()).unwrap();
    assert!(strokes_of(&svg) > 50, "{} polylines", strokes_of(&svg));
}
