//! Equations of motion of the 6-DOF vehicle, eqs. (1)-(11).
//!
//! State `[η; ν]`: pose η = [x y z φ θ ψ] in the inertial NED frame (1a) and body velocity
//! ν = [u v w p q r] (1b).

use nalgebra::{Matrix3, Matrix6, SVector, Vector3, Vector6};

use crate::math::skew;
use crate::plant::body::RigidBody;

/// `[η; ν]`, 12 entries.
pub type State = SVector<f64, 12>;

/// Pose η of a state.
pub fn pose(state: &State) -> Vector6<f64> {
    state.fixed_rows::<6>(0).into_owned()
}

/// Body velocity ν of a state.
pub fn velocity(state: &State) -> Vector6<f64> {
    state.fixed_rows::<6>(6).into_owned()
}

/// Linear velocity transformation R(η), eq. (3b): body → inertial.
pub fn rotation(eta: &Vector6<f64>) -> Matrix3<f64> {
    let (sf, cf) = eta[3].sin_cos();
    let (st, ct) = eta[4].sin_cos();
    let (sp, cp) = eta[5].sin_cos();
    Matrix3::new(
        cp * ct,
        cp * sf * st - cf * sp,
        sf * sp + cf * cp * st,
        ct * sp,
        cf * cp + sf * sp * st,
        cf * sp * st - cp * sf,
        -st,
        ct * sf,
        ct * cf,
    )
}

/// Angular velocity transformation T(η), eq. (3c). Singular at θ = ±90° (footnote 1).
pub fn angular_transform(eta: &Vector6<f64>) -> Matrix3<f64> {
    let (sf, cf) = eta[3].sin_cos();
    let (st, ct) = eta[4].sin_cos();
    let tt = st / ct;
    Matrix3::new(1.0, sf * tt, cf * tt, 0.0, cf, -sf, 0.0, sf / ct, cf / ct)
}

/// J(η), eq. (3a).
pub fn jacobian(eta: &Vector6<f64>) -> Matrix6<f64> {
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation(eta));
    j.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&angular_transform(eta));
    j
}

/// Hydrostatic restoring force f_h(η), eq. (9).
pub fn hydrostatic_force(body: &RigidBody, eta: &Vector6<f64>) -> Vector6<f64> {
    let (sf, cf) = eta[3].sin_cos();
    let (st, ct) = eta[4].sin_cos();
    hydrostatic_force_trig(body, [sf, cf, st, ct])
}

/// Eq. (9) from (sin φ, cos φ, sin θ, cos θ).
pub(crate) fn hydrostatic_force_trig(body: &RigidBody, [sf, cf, st, ct]: [f64; 4]) -> Vector6<f64> {
    let (w, b) = (body.weight, body.buoyancy);
    let (xg, yg, zg) = (
        body.center_of_gravity[0],
        body.center_of_gravity[1],
        body.center_of_gravity[2],
    );
    let (xb, yb, zb) = (
        body.center_of_buoyancy[0],
        body.center_of_buoyancy[1],
        body.center_of_buoyancy[2],
    );
    Vector6::new(
        (w - b) * st,
        (b - w) * ct * sf,
        (b - w) * ct * cf,
        (yb * b - yg * w) * ct * cf + (zg * w - zb * b) * ct * sf,
        (zg * w - zb * b) * st + (xg * w - xb * b) * ct * cf,
        (xb * b - xg * w) * ct * sf + (yb * b - yg * w) * st,
    )
}

/// Linear plus quadratic damping f_d(ν_r) = D_l·ν_r + D_q·ν_r⊙|ν_r|, eq. (10).
// Inlined into the equations of motion: a call returning a Vector6 through memory costs more than
// a tenth of its arithmetic at every RK4 stage.
#[inline(always)]
pub fn damping_force(body: &RigidBody, nu_r: &Vector6<f64>) -> Vector6<f64> {
    let linear = body.linear_damping * nu_r;
    // The Kaxan has no quadratic damping (38g): skip the term rather than add zeros.
    if body.quadratic_damping == Vector6::zeros() {
        return linear;
    }
    linear
        + body
            .quadratic_damping
            .component_mul(&nu_r.component_mul(&nu_r.abs()))
}

/// Rigid-body Coriolis-centripetal matrix C_B(ν), eq. (11b), with S(v) of the linear velocity.
pub fn coriolis_rigid_body(body: &RigidBody, nu: &Vector6<f64>) -> Matrix6<f64> {
    let v = nu.fixed_rows::<3>(0).into_owned();
    let w = nu.fixed_rows::<3>(3).into_owned();
    let m = body.mass;
    let (sv, sw, sr) = (skew(&v), skew(&w), skew(&body.center_of_gravity));
    let mut c = Matrix6::zeros();
    c.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-m * sv - m * sw * sr));
    c.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(-m * sv + m * sr * sw));
    c.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(-skew(&(body.inertia_origin * w))));
    c
}

/// Added-mass Coriolis-centripetal matrix C_A(ν_r), eq. (11c).
pub fn coriolis_added_mass(body: &RigidBody, nu_r: &Vector6<f64>) -> Matrix6<f64> {
    let a = &body.added_mass;
    let v = nu_r.fixed_rows::<3>(0);
    let w = nu_r.fixed_rows::<3>(3);
    let linear: Vector3<f64> = a.fixed_view::<3, 3>(0, 0) * v + a.fixed_view::<3, 3>(0, 3) * w;
    let angular: Vector3<f64> = a.fixed_view::<3, 3>(3, 0) * v + a.fixed_view::<3, 3>(3, 3) * w;
    let (sl, sa) = (skew(&linear), skew(&angular));
    let mut c = Matrix6::zeros();
    c.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-sl));
    c.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-sl));
    c.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-sa));
    c
}

/// R(η) and T(η) of one pose, computed once and shared by everything evaluated at that pose.
#[derive(Debug, Clone, Copy)]
pub struct Attitude {
    pub rotation: Matrix3<f64>,
    pub angular: Matrix3<f64>,
    /// (sin φ, cos φ, sin θ, cos θ), reused by the hydrostatics.
    pub roll_pitch_trig: [f64; 4],
}

impl Attitude {
    pub fn new(eta: &Vector6<f64>) -> Self {
        let (sf, cf) = eta[3].sin_cos();
        let (st, ct) = eta[4].sin_cos();
        let (sp, cp) = eta[5].sin_cos();
        let rotation = Matrix3::new(
            cp * ct,
            cp * sf * st - cf * sp,
            sf * sp + cf * cp * st,
            ct * sp,
            cf * cp + sf * sp * st,
            cf * sp * st - cp * sf,
            -st,
            ct * sf,
            ct * cf,
        );
        let tt = st / ct;
        let angular = Matrix3::new(1.0, sf * tt, cf * tt, 0.0, cf, -sf, 0.0, sf / ct, cf / ct);
        Self {
            rotation,
            angular,
            roll_pitch_trig: [sf, cf, st, ct],
        }
    }

    /// η̇ = J(η)ν, eq. (2).
    pub fn pose_rate(&self, nu: &Vector6<f64>) -> Vector6<f64> {
        let linear = self.rotation * nu.fixed_rows::<3>(0);
        let angular = self.angular * nu.fixed_rows::<3>(3);
        Vector6::new(
            linear[0], linear[1], linear[2], angular[0], angular[1], angular[2],
        )
    }

    /// J(η), eq. (3a).
    pub fn jacobian(&self) -> Matrix6<f64> {
        let mut j = Matrix6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        j.fixed_view_mut::<3, 3>(3, 3).copy_from(&self.angular);
        j
    }
}

/// Body velocity relative to a steady irrotational current η̇_c = [v_c; 0], eq. (4).
pub fn relative_velocity(
    attitude: &Attitude,
    nu: &Vector6<f64>,
    current_inertial: &Vector3<f64>,
) -> Vector6<f64> {
    let mut nu_r = *nu;
    if current_inertial.iter().any(|&c| c != 0.0) {
        let v_c_body = attitude.rotation.transpose() * current_inertial;
        for i in 0..3 {
            nu_r[i] -= v_c_body[i];
        }
    }
    nu_r
}

/// C_B(ν)ν + C_A(ν_r)ν_r of eq. (11a), from cross products rather than the matrices of
/// (11b)-(11c) (the same force, a fraction of the arithmetic; a test checks they agree).
#[inline(always)]
pub fn coriolis_force(body: &RigidBody, nu: &Vector6<f64>, nu_r: &Vector6<f64>) -> Vector6<f64> {
    let v = nu.fixed_rows::<3>(0).into_owned();
    let w = nu.fixed_rows::<3>(3).into_owned();
    let m = body.mass;
    let r_g = &body.center_of_gravity;
    // (11b): [−m S(v) ω − m S(ω) S(r_g) ω ; −m S(v) v + m S(r_g) S(ω) v − S(I ω) ω]. S(v) v = v × v
    // is exactly zero for a finite v, and −m·(+0) = −0 added to anything leaves it as it is, so the
    // term is left out: the same bits (a non-finite v ends the run either way).
    let rigid_linear = -m * v.cross(&w) - m * w.cross(&r_g.cross(&w));
    let rigid_angular = m * r_g.cross(&w.cross(&v)) - (body.inertia_origin * w).cross(&w);
    // (11c) with a = M_A,11 v_r + M_A,12 ω_r and b = M_A,21 v_r + M_A,22 ω_r, both at once from the
    // 6×3 column blocks of M_A: the same products summed in the same order as the four 3×3 blocks.
    let a_m = &body.added_mass;
    let v_r = nu_r.fixed_rows::<3>(0).into_owned();
    let w_r = nu_r.fixed_rows::<3>(3).into_owned();
    let ab: Vector6<f64> = a_m.fixed_columns::<3>(0) * v_r + a_m.fixed_columns::<3>(3) * w_r;
    let a = ab.fixed_rows::<3>(0).into_owned();
    let b = ab.fixed_rows::<3>(3).into_owned();
    let added_linear = -a.cross(&w_r);
    let added_angular = -a.cross(&v_r) - b.cross(&w_r);
    let linear = rigid_linear + added_linear;
    let angular = rigid_angular + added_angular;
    Vector6::new(
        linear[0], linear[1], linear[2], angular[0], angular[1], angular[2],
    )
}

/// The vehicle's equations of motion, eq. (5): d/dt [η; ν] for the body force τ.
pub fn state_derivative(
    body: &RigidBody,
    current_inertial: &Vector3<f64>,
    state: &State,
    tau: &Vector6<f64>,
) -> State {
    let attitude = Attitude::new(&pose(state));
    state_derivative_at(body, current_inertial, state, tau, &attitude)
}

/// [`state_derivative`] with the state's attitude already computed.
pub fn state_derivative_at(
    body: &RigidBody,
    current_inertial: &Vector3<f64>,
    state: &State,
    tau: &Vector6<f64>,
    attitude: &Attitude,
) -> State {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, checked just above.
        return unsafe { state_derivative_avx(body, current_inertial, state, tau, attitude) };
    }
    equations_of_motion(body, current_inertial, state, tau, attitude)
}

/// [`equations_of_motion`] compiled for AVX: the same operations in the same order on 4-wide
/// registers (no fused multiply-add, which would round differently), so the same bits in three
/// quarters of the instructions of the baseline x86-64 (SSE2) build.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
pub(crate) fn state_derivative_avx(
    body: &RigidBody,
    current_inertial: &Vector3<f64>,
    state: &State,
    tau: &Vector6<f64>,
    attitude: &Attitude,
) -> State {
    equations_of_motion(body, current_inertial, state, tau, attitude)
}

/// Eq. (5) at a state whose attitude is given ([`state_derivative_at`] without the choice of
/// instruction set: inlined into its caller's).
#[inline(always)]
pub(crate) fn equations_of_motion(
    body: &RigidBody,
    current_inertial: &Vector3<f64>,
    state: &State,
    tau: &Vector6<f64>,
    attitude: &Attitude,
) -> State {
    let nu = velocity(state);
    let nu_r = relative_velocity(attitude, &nu, current_inertial);
    let restoring = hydrostatic_force_trig(body, attitude.roll_pitch_trig);
    let force = tau - restoring - damping_force(body, &nu_r) - coriolis_force(body, &nu, &nu_r);
    let eta_dot = attitude.pose_rate(&nu);
    let nu_dot = body.mass_matrix_inverse * force;
    let mut d = State::zeros();
    d.fixed_rows_mut::<6>(0).copy_from(&eta_dot);
    d.fixed_rows_mut::<6>(6).copy_from(&nu_dot);
    d
}

/// Kinetic energy ½νᵀMν (J), for invariant checks.
pub fn kinetic_energy(body: &RigidBody, nu: &Vector6<f64>) -> f64 {
    0.5 * (nu.transpose() * body.mass_matrix() * nu)[(0, 0)]
}

/// One classical fourth-order Runge-Kutta step of `f` over `dt`.
pub fn rk4_step<const N: usize>(
    state: &SVector<f64, N>,
    dt: f64,
    mut f: impl FnMut(usize, f64, &SVector<f64, N>) -> SVector<f64, N>,
) -> SVector<f64, N> {
    let k1 = f(0, 0.0, state);
    let k2 = f(1, 0.5 * dt, &(state + k1 * (0.5 * dt)));
    let k3 = f(2, 0.5 * dt, &(state + k2 * (0.5 * dt)));
    let k4 = f(3, dt, &(state + k3 * dt));
    state + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::payload::PayloadParams;
    use crate::plant::vehicle::{Environment, VehicleParams};

    fn kaxan() -> RigidBody {
        let env = Environment::default();
        RigidBody::vehicle(&VehicleParams::kaxan(&env), &env)
    }

    fn with_sphere() -> RigidBody {
        let env = Environment::default();
        kaxan().with_payload(&PayloadParams::paper_sphere().contribution(&env), &env)
    }

    fn simulate(body: &RigidBody, state: State, tau: Vector6<f64>, dt: f64, steps: usize) -> State {
        let current = Vector3::zeros();
        (0..steps).fold(state, |s, _| {
            rk4_step(&s, dt, |_, _, x| state_derivative(body, &current, x, &tau))
        })
    }

    #[test]
    fn the_shared_attitude_equals_the_printed_matrices() {
        let eta = Vector6::new(0.0, 0.0, 0.0, 0.3, -0.2, 1.1);
        let a = Attitude::new(&eta);
        assert!((a.rotation - rotation(&eta)).norm() < 1e-15);
        assert!((a.angular - angular_transform(&eta)).norm() < 1e-15);
    }

    #[test]
    fn the_rotation_is_orthonormal_and_j_maps_yaw_rate() {
        let eta = Vector6::new(0.0, 0.0, 0.0, 0.3, -0.2, 1.1);
        let r = rotation(&eta);
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let level = Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.7);
        let eta_dot = jacobian(&level) * Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.5);
        assert!(
            (eta_dot[0] - 0.7f64.cos()).abs() < 1e-12 && (eta_dot[1] - 0.7f64.sin()).abs() < 1e-12
        );
        assert!((eta_dot[5] - 0.5).abs() < 1e-12);
    }

    /// The AVX copy of eq. (5) is the baseline's bit for bit (the run takes it where the CPU has
    /// AVX; the baseline build is what other machines run), over random states, forces, currents
    /// and both bodies of the paper run.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx_equations_of_motion_are_the_baseline_ones_bit_for_bit() {
        use rand::{RngExt as _, SeedableRng as _};
        if !std::arch::is_x86_feature_detected!("avx") {
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for body in [kaxan(), with_sphere()] {
            for _ in 0..2000 {
                let state = State::from_fn(|_, _| rng.random_range(-2.0..2.0));
                let tau = Vector6::from_fn(|_, _| rng.random_range(-200.0..200.0));
                let current = Vector3::from_fn(|_, _| rng.random_range(-0.5..0.5));
                let attitude = Attitude::new(&pose(&state));
                let baseline = equations_of_motion(&body, &current, &state, &tau, &attitude);
                // SAFETY: the CPU has AVX, checked above.
                let avx = unsafe { state_derivative_avx(&body, &current, &state, &tau, &attitude) };
                assert_eq!(avx.map(f64::to_bits), baseline.map(f64::to_bits), "{state}");
            }
        }
    }

    #[test]
    fn the_bare_rov_at_rest_stays_at_rest() {
        let end = simulate(&kaxan(), State::zeros(), Vector6::zeros(), 0.01, 1000);
        assert!(end.norm() < 1e-12, "{end}");
    }

    #[test]
    fn the_coriolis_matrices_are_skew_symmetric() {
        let body = with_sphere();
        let nu = Vector6::new(0.4, -0.3, 0.2, 0.1, -0.05, 0.3);
        let cb = coriolis_rigid_body(&body, &nu);
        let ca = coriolis_added_mass(&body, &nu);
        assert!((cb + cb.transpose()).norm() < 1e-12);
        assert!((ca + ca.transpose()).norm() < 1e-12);
    }

    #[test]
    fn the_cross_product_coriolis_force_equals_the_matrices_of_11b_and_11c() {
        let env = Environment::default();
        let mut payload = PayloadParams::paper_sphere();
        payload.position_m = [0.1, -0.05, 0.3];
        let body = kaxan().with_payload(&payload.contribution(&env), &env);
        let nu = Vector6::new(0.4, -0.3, 0.2, 0.1, -0.05, 0.3);
        let nu_r = Vector6::new(0.35, -0.25, 0.2, 0.1, -0.05, 0.3);
        let matrices =
            coriolis_rigid_body(&body, &nu) * nu + coriolis_added_mass(&body, &nu_r) * nu_r;
        assert!((coriolis_force(&body, &nu, &nu_r) - matrices).norm() < 1e-12);
    }

    #[test]
    fn without_damping_and_restoring_forces_kinetic_energy_is_conserved() {
        let env = Environment::default();
        let mut params = VehicleParams::kaxan(&env);
        params.linear_damping = [0.0; 6];
        params.center_of_buoyancy_m = [0.0; 3];
        // An off-centre, neutrally buoyant object exercises the coupled terms of (11b)-(11c).
        let mut payload = PayloadParams::paper_sphere();
        payload.position_m = [0.1, -0.05, 0.3];
        let mut body =
            RigidBody::vehicle(&params, &env).with_payload(&payload.contribution(&env), &env);
        body.linear_damping = Matrix6::zeros();
        body.buoyancy = body.weight;
        body.center_of_buoyancy = body.center_of_gravity;
        let mut state = State::zeros();
        state
            .fixed_rows_mut::<6>(6)
            .copy_from(&Vector6::new(0.5, -0.2, 0.1, 0.3, -0.4, 0.6));
        let e0 = kinetic_energy(&body, &velocity(&state));
        let end = simulate(&body, state, Vector6::zeros(), 0.001, 5000);
        let e1 = kinetic_energy(&body, &velocity(&end));
        assert!(((e1 - e0) / e0).abs() < 1e-6, "energy {e0} -> {e1}");
        assert!(
            (velocity(&end) - velocity(&state)).norm() > 1e-2,
            "the motion is not trivial"
        );
    }

    #[test]
    fn with_the_sphere_and_no_thrust_the_heave_speed_tends_to_the_terminal_velocity() {
        let body = with_sphere();
        let terminal = body.net_weight() / body.linear_damping[(2, 2)];
        let end = simulate(&body, State::zeros(), Vector6::zeros(), 0.01, 6000);
        assert!(
            (end[8] - terminal).abs() < 1e-4 * terminal,
            "w = {} vs {}",
            end[8],
            terminal
        );
        assert!(
            end[3].abs() < 1e-9 && end[4].abs() < 1e-9,
            "roll and pitch stay level"
        );
        assert!((terminal - 54.23 / (95.0 + 18.096)).abs() < 1e-3);
    }

    #[test]
    fn rk4_error_falls_sixteen_fold_when_the_step_halves() {
        let body = with_sphere();
        let tau = Vector6::new(30.0, -20.0, 10.0, 0.0, 0.0, 5.0);
        let mut start = State::zeros();
        start
            .fixed_rows_mut::<6>(6)
            .copy_from(&Vector6::new(0.3, 0.1, 0.0, 0.2, -0.1, 0.4));
        let reference = simulate(&body, start, tau, 0.0005, 4000);
        let coarse = (simulate(&body, start, tau, 0.1, 20) - reference).norm();
        let fine = (simulate(&body, start, tau, 0.05, 40) - reference).norm();
        let ratio = coarse / fine;
        assert!(
            (12.0..20.0).contains(&ratio),
            "ratio {ratio} ({coarse} / {fine})"
        );
    }

    #[test]
    fn a_steady_current_drifts_the_free_vehicle_to_the_current_speed() {
        let body = kaxan();
        let current = Vector3::new(0.3, -0.2, 0.0);
        let tau = Vector6::zeros();
        let end = (0..6000).fold(State::zeros(), |s, _| {
            rk4_step(&s, 0.01, |_, _, x| {
                state_derivative(&body, &current, x, &tau)
            })
        });
        let v_inertial = rotation(&pose(&end)) * velocity(&end).fixed_rows::<3>(0);
        assert!((v_inertial - current).norm() < 1e-3, "{v_inertial}");
    }
}
