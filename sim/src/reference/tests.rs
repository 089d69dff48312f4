//! Tests of the references: minimum snap, sampled references and their piecewise polynomials.

use nalgebra::Vector4;

use super::minimum_snap::minimum_snap_from_states;
use super::*;

const PAPER_TARGET: [f64; 4] = [2.0, 2.0, 2.0, 1.0];

fn waypoint(time_s: f64, position: [f64; 4], stop: bool) -> Waypoint {
    Waypoint {
        time_s,
        position,
        stop,
    }
}

/// Uneven times, a rest in the middle and pass-through waypoints on both sides of it.
fn mixed_waypoints() -> MinimumSnapSpec {
    MinimumSnapSpec {
        waypoints: vec![
            waypoint(0.5, [0.0, 0.0, 0.0, 0.0], true),
            waypoint(1.8, [1.0, -0.5, 0.3, 0.4], false),
            waypoint(2.5, [1.5, 0.5, 0.6, -0.2], false),
            waypoint(5.0, [3.0, 1.0, 0.2, 0.8], true),
            waypoint(5.4, [3.1, 1.2, 0.1, 1.0], false),
            waypoint(8.0, [2.0, 2.0, -1.0, 1.5], false),
            waypoint(9.0, [2.0, 2.5, -1.0, 1.2], false),
            waypoint(11.0, [0.0, 3.0, 0.0, 0.0], true),
        ],
    }
}

fn all_stops(spec: &MinimumSnapSpec) -> MinimumSnapSpec {
    MinimumSnapSpec {
        waypoints: spec
            .waypoints
            .iter()
            .map(|w| Waypoint {
                stop: true,
                ..w.clone()
            })
            .collect(),
    }
}

fn paper_trajectory() -> MinimumSnapTrajectory {
    let TrajectorySpec::MinimumSnap(spec) = TrajectorySpec::paper() else {
        unreachable!()
    };
    spec.build().unwrap()
}

/// s(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷ and its first two derivatives, written out by hand.
fn rest_to_rest(tau: f64) -> (f64, f64, f64) {
    let s = 35.0 * tau.powi(4) - 84.0 * tau.powi(5) + 70.0 * tau.powi(6) - 20.0 * tau.powi(7);
    let ds = 140.0 * tau.powi(3) * (1.0 - tau).powi(3);
    let dds = 420.0 * tau.powi(2) * (1.0 - tau).powi(2) * (1.0 - 2.0 * tau);
    (s, ds, dds)
}

fn close(a: &Vector4<f64>, b: &Vector4<f64>, tolerance: f64) -> bool {
    (a - b).abs().max() <= tolerance
}

/// Σ_segments ∫ (d⁴p/dt⁴)² dt per axis by 4-point Gauss–Legendre quadrature of the sampled
/// snap (exact for the degree-6 integrand), independent of the Gram matrix used by `build`.
fn snap_integral(trajectory: &MinimumSnapTrajectory) -> Vector4<f64> {
    let nodes = [
        -0.861_136_311_594_052_6,
        -0.339_981_043_584_856_3,
        0.339_981_043_584_856_3,
        0.861_136_311_594_052_6,
    ];
    let weights = [
        0.347_854_845_137_453_8,
        0.652_145_154_862_546_1,
        0.652_145_154_862_546_1,
        0.347_854_845_137_453_8,
    ];
    let mut total = Vector4::zeros();
    for pair in trajectory.knot_times().windows(2) {
        let (start, duration) = (pair[0], pair[1] - pair[0]);
        for (node, weight) in nodes.iter().zip(weights) {
            let snap = trajectory.derivative(start + duration * (node + 1.0) / 2.0, 4);
            total += snap.component_mul(&snap) * (weight * duration / 2.0);
        }
    }
    total
}

/// Derivatives 0..=3 at each knot, read back from the trajectory.
fn knot_states(trajectory: &MinimumSnapTrajectory) -> Vec<[Vector4<f64>; 4]> {
    let segments = trajectory.segments.len();
    (0..=segments)
        .map(|knot| {
            let (segment, tau) = if knot < segments {
                (knot, 0.0)
            } else {
                (segments - 1, 1.0)
            };
            std::array::from_fn(|order| trajectory.segment_derivative(segment, tau, order))
        })
        .collect()
}

#[test]
fn the_paper_trajectory_is_halfway_at_ten_seconds() {
    let sample = paper_trajectory().sample(10.0);
    assert!(
        close(&sample.position, &Vector4::new(1.0, 1.0, 1.0, 0.5), 1e-12),
        "{sample:?}"
    );
    assert!(sample.acceleration.abs().max() < 1e-12);
}

#[test]
fn the_paper_trajectory_holds_between_its_moves() {
    let trajectory = paper_trajectory();
    let target = Vector4::from(PAPER_TARGET);
    let holds = [
        (-3.0, 5.0, Vector4::zeros()),
        (15.0, 20.0, target),
        (30.0, 40.0, Vector4::zeros()),
        (50.0, 55.0, target),
        (65.0, 80.0, Vector4::zeros()),
    ];
    for (start, end, position) in holds {
        for step in 0..=100 {
            let time = start + (end - start) * step as f64 / 100.0;
            let sample = trajectory.sample(time);
            assert_eq!(sample.position, position, "t = {time}");
            assert_eq!(sample.velocity, Vector4::zeros(), "t = {time}");
            assert_eq!(sample.acceleration, Vector4::zeros(), "t = {time}");
        }
    }
}

#[test]
fn each_paper_move_is_the_rest_to_rest_septic() {
    let trajectory = paper_trajectory();
    let target = Vector4::from(PAPER_TARGET);
    for (start, from, to) in [
        (5.0, 0.0, 1.0),
        (20.0, 1.0, 0.0),
        (40.0, 0.0, 1.0),
        (55.0, 1.0, 0.0),
    ] {
        for step in 0..=50 {
            let tau = step as f64 / 50.0;
            let (s, ds, dds) = rest_to_rest(tau);
            let sample = trajectory.sample(start + 10.0 * tau);
            let expected = target * (from + (to - from) * s);
            assert!(
                close(&sample.position, &expected, 1e-12),
                "t = {}",
                start + 10.0 * tau
            );
            assert!(close(
                &sample.velocity,
                &(target * ((to - from) * ds / 10.0)),
                1e-12
            ));
            assert!(close(
                &sample.acceleration,
                &(target * ((to - from) * dds / 100.0)),
                1e-12
            ));
        }
    }
}

#[test]
fn the_paper_peak_speed_is_the_analytic_maximum_at_mid_move() {
    // max s′(τ) = 140τ³(1 − τ)³ at τ = ½ is 140/64; over 2 m (1 rad) in 10 s.
    let peak = 140.0 / 64.0 / 10.0;
    let expected = Vector4::from(PAPER_TARGET) * peak;
    let trajectory = paper_trajectory();
    assert!(close(&trajectory.sample(10.0).velocity, &expected, 1e-12));
    let fastest = (0..=70_000)
        .map(|step| trajectory.sample(step as f64 * 1e-3).velocity.abs())
        .fold(Vector4::zeros(), |a: Vector4<f64>, b| a.sup(&b));
    assert!(close(&fastest, &expected, 1e-12), "{fastest:?}");
    assert!((fastest.x - 0.4375).abs() < 1e-12);
}

#[test]
fn rests_and_ends_have_zero_velocity_acceleration_and_jerk() {
    let trajectory = mixed_waypoints().build().unwrap();
    let segments = trajectory.segments.len();
    for (knot, w) in mixed_waypoints().waypoints.iter().enumerate() {
        if !w.stop {
            continue;
        }
        for order in 1..=3 {
            if knot > 0 {
                assert!(
                    trajectory
                        .segment_derivative(knot - 1, 1.0, order)
                        .abs()
                        .max()
                        < 1e-9
                );
            }
            if knot < segments {
                assert!(trajectory.segment_derivative(knot, 0.0, order).abs().max() < 1e-12);
            }
        }
    }
    for time in [0.0, 0.5, 11.0, 12.0] {
        let sample = trajectory.sample(time);
        assert!(sample.velocity.abs().max() < 1e-12 && sample.acceleration.abs().max() < 1e-12);
    }
}

#[test]
fn a_first_or_last_waypoint_marked_pass_through_is_still_a_rest() {
    let mut spec = mixed_waypoints();
    spec.waypoints[0].stop = false;
    spec.waypoints[7].stop = false;
    assert_eq!(spec.build().unwrap(), mixed_waypoints().build().unwrap());
}

#[test]
fn every_waypoint_is_hit_exactly() {
    let spec = mixed_waypoints();
    let trajectory = spec.build().unwrap();
    for (knot, w) in spec.waypoints.iter().enumerate() {
        let position = Vector4::from(w.position);
        assert_eq!(
            trajectory.sample(w.time_s).position,
            position,
            "waypoint {knot}"
        );
        if knot > 0 {
            let left = trajectory.segment_derivative(knot - 1, 1.0, 0);
            assert!(
                close(&left, &position, 1e-12),
                "waypoint {knot} from the left"
            );
        }
    }
}

#[test]
fn derivatives_up_to_the_sixth_are_continuous_through_pass_through_waypoints() {
    let spec = mixed_waypoints();
    let trajectory = spec.build().unwrap();
    let mut seventh_jumps = 0;
    for (knot, w) in spec
        .waypoints
        .iter()
        .enumerate()
        .skip(1)
        .take(spec.waypoints.len() - 2)
    {
        if w.stop {
            continue;
        }
        for order in 0..=7 {
            let left = trajectory.segment_derivative(knot - 1, 1.0, order);
            let right = trajectory.segment_derivative(knot, 0.0, order);
            let scale = 1.0 + left.abs().max().max(right.abs().max());
            if order <= 6 {
                assert!(
                    close(&left, &right, 1e-9 * scale),
                    "waypoint {knot}, order {order}: {left:?} vs {right:?}"
                );
            } else if !close(&left, &right, 1e-6 * scale) {
                seventh_jumps += 1;
            }
        }
    }
    // The position constraints act through the 7th derivative: a single polynomial it is not.
    assert!(seventh_jumps > 0);
}

#[test]
fn passing_through_costs_less_snap_than_stopping_at_every_waypoint() {
    let spec = mixed_waypoints();
    let passing = snap_integral(&spec.build().unwrap());
    let stopping = snap_integral(&all_stops(&spec).build().unwrap());
    for axis in 0..4 {
        assert!(
            passing[axis] < stopping[axis],
            "axis {axis}: {passing:?} vs {stopping:?}"
        );
    }
}

#[test]
fn perturbing_any_free_derivative_increases_the_snap_cost() {
    let spec = mixed_waypoints();
    let optimum = spec.build().unwrap();
    let optimal_cost = snap_integral(&optimum);
    let states = knot_states(&optimum);
    for (knot, w) in spec
        .waypoints
        .iter()
        .enumerate()
        .skip(1)
        .take(spec.waypoints.len() - 2)
    {
        if w.stop {
            continue;
        }
        for order in 1..=3 {
            let step = 1e-3 * (1.0 + states[knot][order].abs().max());
            let mut costs = [Vector4::zeros(); 2];
            for (cost, sign) in costs.iter_mut().zip([1.0, -1.0]) {
                let mut perturbed = states.clone();
                perturbed[knot][order] += Vector4::repeat(sign * step);
                *cost = snap_integral(
                    &minimum_snap_from_states(optimum.knots.clone(), &perturbed).unwrap(),
                );
            }
            for axis in 0..4 {
                let (up, down, best) = (costs[0][axis], costs[1][axis], optimal_cost[axis]);
                assert!(
                    up > best && down > best,
                    "waypoint {knot}, order {order}, axis {axis}"
                );
                // Stationary: the first-order change is negligible next to the second-order.
                assert!(
                    (up - down).abs() < 1e-4 * (up + down - 2.0 * best),
                    "waypoint {knot}, order {order}, axis {axis}"
                );
            }
        }
    }
}

#[test]
fn a_segment_between_equal_rests_is_a_constant_hold() {
    let spec = MinimumSnapSpec {
        waypoints: vec![
            waypoint(0.0, [0.0; 4], true),
            waypoint(1.0, [1.0, 2.0, 3.0, 0.5], false),
            waypoint(2.0, [0.3, -1.2, 0.7, 0.1], true),
            waypoint(4.0, [0.3, -1.2, 0.7, 0.1], true),
            waypoint(6.0, [2.0, 0.0, 1.0, 0.0], false),
            waypoint(7.0, [0.0; 4], true),
        ],
    };
    let trajectory = spec.build().unwrap();
    for step in 0..=200 {
        let sample = trajectory.sample(2.0 + 2.0 * step as f64 / 200.0);
        assert_eq!(sample.position, Vector4::new(0.3, -1.2, 0.7, 0.1));
        assert_eq!(sample.velocity, Vector4::zeros());
        assert_eq!(sample.acceleration, Vector4::zeros());
    }
}

#[test]
fn sample_agrees_with_the_derivatives() {
    let trajectory = mixed_waypoints().build().unwrap();
    for step in 0..=1200 {
        let time = step as f64 * 0.01;
        let sample = trajectory.sample(time);
        let scale = 1.0 + sample.acceleration.abs().max();
        assert!(close(
            &sample.position,
            &trajectory.derivative(time, 0),
            1e-12 * scale
        ));
        assert!(close(
            &sample.velocity,
            &trajectory.derivative(time, 1),
            1e-12 * scale
        ));
        assert!(close(
            &sample.acceleration,
            &trajectory.derivative(time, 2),
            1e-12 * scale
        ));
        // And the velocity is the derivative of the position (central difference).
        let h = 1e-6;
        let difference =
            (trajectory.derivative(time + h, 0) - trajectory.derivative(time - h, 0)) / (2.0 * h);
        assert!(
            close(&sample.velocity, &difference, 1e-6 * scale),
            "t = {time}"
        );
    }
}

#[test]
fn a_sample_near_any_hint_is_the_searched_sample_bit_for_bit() {
    let trajectory = mixed_waypoints().build().unwrap();
    let knots = trajectory.knot_times().to_vec();
    let mut times: Vec<f64> = (0..=1300).map(|step| step as f64 * 0.01 - 0.5).collect();
    // Exactly on every knot, just either side of it, and the times outside the knots.
    for &knot in &knots {
        times.extend([knot, knot.next_down(), knot.next_up()]);
    }
    times.extend([f64::NAN, f64::INFINITY, f64::NEG_INFINITY]);
    let same = |a: &ReferenceSample, b: &ReferenceSample| {
        let bits = |s: &ReferenceSample| {
            [s.position, s.velocity, s.acceleration].map(|v| v.map(f64::to_bits))
        };
        bits(a) == bits(b)
    };
    // In order (as a run samples), and from every hint, including ones past the last segment.
    let mut running = 0;
    for &time in &times {
        let expected = trajectory.sample(time);
        assert!(
            same(&trajectory.sample_near(time, &mut running), &expected),
            "t = {time}"
        );
        for start in 0..knots.len() + 2 {
            let mut hint = start;
            let near = trajectory.sample_near(time, &mut hint);
            assert!(same(&near, &expected), "t = {time}, hint {start}");
        }
    }
}

/// The AVX copy of the Horner sums is the baseline's bit for bit (the run takes it where the CPU
/// has AVX; the baseline build is what other machines run).
#[cfg(target_arch = "x86_64")]
#[test]
fn the_avx_horner_sums_are_the_baseline_ones_bit_for_bit() {
    use super::piecewise::{horner, horner_avx};
    if !std::arch::is_x86_feature_detected!("avx") {
        return;
    }
    let trajectory = mixed_waypoints().build().unwrap();
    let bits =
        |s: &ReferenceSample| [s.position, s.velocity, s.acceleration].map(|v| v.map(f64::to_bits));
    for (segment, coefficients) in trajectory.segments.iter().enumerate() {
        let inverse = trajectory.inverse_durations[segment];
        for step in 0..=1000 {
            let tau = step as f64 / 1000.0 + 1e-4 * segment as f64;
            // SAFETY: the CPU has AVX, checked above.
            let avx = unsafe { horner_avx(coefficients, tau, inverse) };
            assert_eq!(
                bits(&avx),
                bits(&horner(coefficients, tau, inverse)),
                "segment {segment}, τ {tau}"
            );
        }
    }
}

#[test]
fn waypoints_too_close_together_are_rejected_not_turned_into_nan() {
    let pair_apart = |gap: f64| MinimumSnapSpec {
        waypoints: vec![
            waypoint(0.0, [0.0; 4], true),
            waypoint(2.0, [1.0; 4], false),
            waypoint(2.0 + gap, [1.5; 4], false),
            waypoint(4.0, [0.0; 4], false),
            waypoint(6.0, [0.0; 4], true),
        ],
    };
    for gap in [
        1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-7, 1e-9, 1e-12, 1e-15, 1e-300,
    ] {
        match pair_apart(gap).build() {
            Ok(trajectory) => {
                for step in 0..=600 {
                    let sample = trajectory.sample(step as f64 * 0.01);
                    let values = [sample.position, sample.velocity, sample.acceleration];
                    assert!(
                        values.iter().all(|v| v.iter().all(|x| x.is_finite())),
                        "gap {gap}"
                    );
                }
            }
            Err(error) => assert_eq!(error.field, "waypoints[2].time_s", "gap {gap}: {error}"),
        }
    }
    // A millisecond apart still solves (κ ≈ 3e11); a tenth of that does not.
    assert!(pair_apart(1e-3).build().is_ok());
    assert!(
        pair_apart(1e-4)
            .build()
            .unwrap_err()
            .rule
            .contains("ill-conditioned")
    );
    assert!(
        pair_apart(1e-9)
            .build()
            .unwrap_err()
            .rule
            .contains("singular")
    );
}

#[test]
fn a_thousand_pass_through_waypoints_build_and_stay_finite() {
    let waypoints = (0..MAX_WAYPOINTS)
        .map(|i| {
            let t = i as f64;
            waypoint(
                t * 0.5,
                [t.sin(), (0.3 * t).cos(), 0.01 * t, 0.2 * t],
                false,
            )
        })
        .collect();
    let spec = MinimumSnapSpec { waypoints };
    let trajectory = spec.build().unwrap();
    for step in 0..5000 {
        let sample = trajectory.sample(step as f64 * 0.1);
        assert!(
            sample
                .position
                .iter()
                .chain(&sample.acceleration)
                .all(|x| x.is_finite())
        );
    }
    assert_eq!(
        trajectory.sample(1.5).position,
        Vector4::from(spec.waypoints[3].position)
    );
}

fn sampled(interpolation: Interpolation, points: &[(f64, [f64; 4])]) -> SampledSpec {
    SampledSpec {
        interpolation,
        samples: points
            .iter()
            .map(|&(time_s, position)| SamplePoint {
                time_s,
                position,
                velocity: None,
            })
            .collect(),
    }
}

#[test]
fn linear_interpolation_is_exact_between_samples() {
    let spec = sampled(
        Interpolation::Linear,
        &[
            (1.0, [0.0, 1.0, 2.0, 3.0]),
            (3.0, [2.0, 1.0, 0.0, -1.0]),
            (3.5, [2.5, 1.0, 0.5, 0.0]),
        ],
    );
    let reference = spec.build().unwrap();
    let at = |t: f64| reference.sample(t);
    assert_eq!(at(1.0).position, Vector4::new(0.0, 1.0, 2.0, 3.0));
    assert_eq!(at(3.0).position, Vector4::new(2.0, 1.0, 0.0, -1.0));
    assert!(close(
        &at(2.0).position,
        &Vector4::new(1.0, 1.0, 1.0, 1.0),
        1e-15
    ));
    assert!(close(
        &at(1.5).position,
        &Vector4::new(0.5, 1.0, 1.5, 2.0),
        1e-15
    ));
    assert!(close(
        &at(3.25).position,
        &Vector4::new(2.25, 1.0, 0.25, -0.5),
        1e-15
    ));
    assert!(close(
        &at(1.7).velocity,
        &Vector4::new(1.0, 0.0, -1.0, -2.0),
        1e-15
    ));
    assert!(close(
        &at(3.0).velocity,
        &Vector4::new(1.0, 0.0, 1.0, 2.0),
        1e-15
    ));
    assert_eq!(at(2.2).acceleration, Vector4::zeros());
    // Held at both ends.
    assert_eq!(
        at(0.0),
        ReferenceSample {
            position: Vector4::new(0.0, 1.0, 2.0, 3.0),
            ..Default::default()
        }
    );
    assert_eq!(
        at(9.0),
        ReferenceSample {
            position: Vector4::new(2.5, 1.0, 0.5, 0.0),
            ..Default::default()
        }
    );
    assert_eq!(at(f64::NAN).position, Vector4::new(0.0, 1.0, 2.0, 3.0));
}

#[test]
fn a_natural_spline_through_collinear_samples_is_the_line() {
    let line = |t: f64| [2.0 * t - 1.0, -0.5 * t, 3.0, 0.1 * t];
    let times = [0.0, 0.3, 1.0, 1.1, 2.5, 4.0];
    let points: Vec<_> = times.iter().map(|&t| (t, line(t))).collect();
    let reference = sampled(Interpolation::Cubic, &points).build().unwrap();
    for step in 0..400 {
        let t = step as f64 * 0.01;
        let sample = reference.sample(t);
        assert!(
            close(&sample.position, &Vector4::from(line(t)), 1e-12),
            "t = {t}"
        );
        assert!(
            close(&sample.velocity, &Vector4::new(2.0, -0.5, 0.0, 0.1), 1e-11),
            "t = {t}"
        );
        assert!(sample.acceleration.abs().max() < 1e-10, "t = {t}");
    }
}

#[test]
fn a_natural_spline_is_twice_continuous_with_zero_end_curvature() {
    let times = [0.0, 0.5, 1.7, 2.0, 3.2, 4.0];
    let points: Vec<_> = times
        .iter()
        .map(|&t: &f64| (t, [t.sin(), t * t, (2.0 * t).cos(), t.exp()]))
        .collect();
    let spec = sampled(Interpolation::Cubic, &points);
    let reference = spec.build().unwrap();
    for &(t, position) in &points {
        assert_eq!(reference.sample(t).position, Vector4::from(position));
    }
    let h = 1e-9;
    for &t in &times[1..times.len() - 1] {
        let (left, right) = (reference.sample(t - h), reference.sample(t));
        assert!(close(&left.velocity, &right.velocity, 1e-6), "t = {t}");
        assert!(
            close(&left.acceleration, &right.acceleration, 1e-6),
            "t = {t}"
        );
    }
    assert!(reference.sample(0.0).acceleration.abs().max() < 1e-12);
    assert!(reference.sample(4.0 - 1e-12).acceleration.abs().max() < 1e-9);
}

#[test]
fn cubic_hermite_reproduces_a_cubic_from_its_velocities() {
    let cubic = |t: f64| Vector4::new(t * t * t - t, 2.0 * t * t, 1.0 - t, 0.5 * t * t * t);
    let slope = |t: f64| Vector4::new(3.0 * t * t - 1.0, 4.0 * t, -1.0, 1.5 * t * t);
    let curvature = |t: f64| Vector4::new(6.0 * t, 4.0, 0.0, 3.0 * t);
    let spec = SampledSpec {
        interpolation: Interpolation::Cubic,
        samples: [0.0, 0.7, 1.0, 2.4]
            .iter()
            .map(|&t| SamplePoint {
                time_s: t,
                position: cubic(t).into(),
                velocity: Some(slope(t).into()),
            })
            .collect(),
    };
    let reference = spec.build().unwrap();
    for step in 0..240 {
        let t = step as f64 * 0.01;
        let sample = reference.sample(t);
        assert!(close(&sample.position, &cubic(t), 1e-12), "t = {t}");
        assert!(close(&sample.velocity, &slope(t), 1e-11), "t = {t}");
        assert!(close(&sample.acceleration, &curvature(t), 1e-10), "t = {t}");
    }
}

#[test]
fn invalid_specs_are_rejected_with_the_offending_field() {
    let good = mixed_waypoints();
    let with = |change: &dyn Fn(&mut MinimumSnapSpec)| {
        let mut spec = good.clone();
        change(&mut spec);
        TrajectorySpec::MinimumSnap(spec)
    };
    let sampled_with = |change: &dyn Fn(&mut SampledSpec)| {
        let mut spec = sampled(
            Interpolation::Cubic,
            &[(0.0, [0.0; 4]), (1.0, [1.0; 4]), (2.0, [0.0; 4])],
        );
        change(&mut spec);
        TrajectorySpec::Sampled(spec)
    };
    let cases = [
        (with(&|s| s.waypoints.truncate(1)), "waypoints"),
        (with(&|s| s.waypoints.clear()), "waypoints"),
        (
            with(&|s| {
                s.waypoints = (0..=MAX_WAYPOINTS)
                    .map(|i| waypoint(i as f64, [0.0; 4], true))
                    .collect()
            }),
            "waypoints",
        ),
        (
            with(&|s| s.waypoints[0].time_s = -0.1),
            "waypoints[0].time_s",
        ),
        (
            with(&|s| s.waypoints[0].time_s = f64::NAN),
            "waypoints[0].time_s",
        ),
        (
            with(&|s| s.waypoints[3].time_s = f64::INFINITY),
            "waypoints[3].time_s",
        ),
        (
            with(&|s| s.waypoints[3].time_s = s.waypoints[2].time_s),
            "waypoints[3].time_s",
        ),
        (
            with(&|s| s.waypoints[4].time_s = 1.0),
            "waypoints[4].time_s",
        ),
        (
            with(&|s| s.waypoints[2].position[1] = f64::NAN),
            "waypoints[2].position[1]",
        ),
        (
            with(&|s| s.waypoints[5].position[3] = -10_000.5),
            "waypoints[5].position[3]",
        ),
        (sampled_with(&|s| s.samples.truncate(1)), "samples"),
        (
            sampled_with(&|s| {
                s.samples = (0..=MAX_SAMPLES)
                    .map(|i| SamplePoint {
                        time_s: i as f64,
                        position: [0.0; 4],
                        velocity: None,
                    })
                    .collect()
            }),
            "samples",
        ),
        (
            sampled_with(&|s| s.samples[1].time_s = 0.0),
            "samples[1].time_s",
        ),
        (
            sampled_with(&|s| s.samples[2].position[0] = f64::INFINITY),
            "samples[2].position[0]",
        ),
        (
            sampled_with(&|s| s.samples[1].velocity = Some([0.0; 4])),
            "samples[1].velocity",
        ),
        (
            sampled_with(&|s| {
                s.samples
                    .iter_mut()
                    .for_each(|p| p.velocity = Some([0.0; 4]));
                s.samples[2].velocity = Some([0.0, f64::NAN, 0.0, 0.0]);
            }),
            "samples[2].velocity[1]",
        ),
        (
            sampled_with(&|s| {
                s.interpolation = Interpolation::Linear;
                s.samples[0].velocity = Some([0.0; 4]);
            }),
            "samples[0].velocity",
        ),
    ];
    for (spec, field) in cases {
        let error = spec.validate().unwrap_err();
        assert_eq!(error.field, field, "{error}");
        assert_eq!(spec.build().err(), Some(error));
    }
    assert_eq!(TrajectorySpec::paper().validate(), Ok(()));
}

#[test]
fn json_specs_parse_and_unknown_fields_are_rejected() {
    let minimum_snap = r#"{"type": "minimum_snap", "waypoints": [
        {"time_s": 0, "position": [0, 0, 0, 0], "stop": true},
        {"time_s": 4, "position": [1, 2, -1, 0.5], "stop": false},
        {"time_s": 9, "position": [0, 0, 0, 0], "stop": true}]}"#;
    let sampled_json = r#"{"type": "sampled", "interpolation": "cubic", "samples": [
        {"time_s": 0, "position": [0, 0, 0, 0], "velocity": [0, 0, 0, 0]},
        {"time_s": 2, "position": [1, 0, 0, 0], "velocity": [0.5, 0, 0, 0]}]}"#;
    for json in [minimum_snap, sampled_json] {
        let spec: TrajectorySpec = serde_json::from_str(json).unwrap();
        spec.build().unwrap();
        let again: TrajectorySpec =
            serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
        assert_eq!(again, spec);
    }
    let paper = TrajectorySpec::paper();
    assert_eq!(
        serde_json::from_value::<TrajectorySpec>(serde_json::to_value(&paper).unwrap()).unwrap(),
        paper
    );
    for bad in [
        minimum_snap.replace("\"stop\": false", "\"stop\": false, \"speed\": 1"),
        minimum_snap.replace("\"waypoints\"", "\"extra\": 1, \"waypoints\""),
        sampled_json.replace("cubic", "quintic"),
        sampled_json.replace("sampled", "spline"),
    ] {
        assert!(
            serde_json::from_str::<TrajectorySpec>(&bad).is_err(),
            "{bad}"
        );
    }
}

#[test]
fn arbitrary_specs_never_panic_and_built_references_are_finite() {
    let mut seed = 1_u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let specials = [
        0.0,
        -0.0,
        1e-300,
        5e-324,
        1e-12,
        1e12,
        1e300,
        f64::NAN,
        f64::INFINITY,
        -1.0,
        1e4,
    ];
    let mut built = 0;
    for trial in 0..3000 {
        let count = 2 + (next() * 7.0) as usize;
        let mut time = 0.0;
        let pick = |scale: f64, next: &mut dyn FnMut() -> f64| {
            if next() < 0.1 {
                specials[(next() * specials.len() as f64) as usize % specials.len()]
            } else {
                scale * next()
            }
        };
        let mut waypoints = Vec::new();
        for _ in 0..count {
            time += pick(2.0, &mut next) * if next() < 0.2 { 1e-9 } else { 1.0 };
            let position = [
                pick(5.0, &mut next),
                pick(5.0, &mut next),
                pick(5.0, &mut next),
                pick(5.0, &mut next),
            ];
            waypoints.push(waypoint(time, position, next() < 0.3));
        }
        let spec = if trial % 2 == 0 {
            TrajectorySpec::MinimumSnap(MinimumSnapSpec { waypoints })
        } else {
            let cubic = next() < 0.7;
            let velocities = cubic && next() < 0.5;
            TrajectorySpec::Sampled(SampledSpec {
                interpolation: if cubic {
                    Interpolation::Cubic
                } else {
                    Interpolation::Linear
                },
                samples: waypoints
                    .iter()
                    .map(|w| SamplePoint {
                        time_s: w.time_s,
                        position: w.position,
                        velocity: velocities.then_some([next(), 0.0, -next(), 1.0]),
                    })
                    .collect(),
            })
        };
        if let Ok(reference) = spec.build() {
            built += 1;
            let end = time.min(1e6);
            for step in 0..=50 {
                let sample = reference.sample(end * step as f64 / 50.0 - 0.1);
                let values = [sample.position, sample.velocity, sample.acceleration];
                assert!(
                    values.iter().all(|v| v.iter().all(|x| x.is_finite())),
                    "{spec:?}"
                );
            }
        }
    }
    // Not vacuous: many of them were valid.
    assert!(built > 300, "only {built} of 3000 built");
}
