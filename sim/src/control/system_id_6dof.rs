//! The batch identification of Section 3.3.2 ([`crate::control::system_id`]) over all six DOFs:
//! prediction-error minimisation (37) of the one-step predictor of the 12-state model
//! ([`crate::control::linear_model_6dof`]), from the moments of the data Z^N (34).
//!
//! The structure generalises the 4-DOF one: the identified entries are the lower (acceleration)
//! rows of the velocity block of A, of B, and of the constant-input column E, either their
//! diagonals (`diagonal`: one decoupled second-order model per DOF, 6 + 6 parameters) or the full
//! 6×6 blocks (`full`, 36 + 36), with E's heave entry alone (`heave`) or all six acceleration rows
//! (`all_four`, the authors' choice, here over six rows). Everything else (the kinematic rows, the
//! hydrostatic stiffness of φ and θ) stays as in the model the fit starts from. Levenberg-Marquardt
//! on the square-root form of the criterion as in the 4-DOF fit, with the Jacobian by central
//! differences of the exponential (the 4-DOF fit's analytic Fréchet derivatives are written for its
//! 8×13 generator), and the same equation-error starting point.

use nalgebra::{DMatrix, DVector, SMatrix, SVector};

use crate::control::linear_model_6dof::{
    AUGMENTED, FullModel, INPUT_NAMES, INPUTS, InputVector, STATE_NAMES, STATES, StateVector,
};
use crate::control::system_id::{ConstantInputEntries, Moments, ParameterCoupling, PemSettings};

/// Regressor z = [x; u; 1] (19).
pub const REGRESSORS: usize = AUGMENTED;
type Regressor = SVector<f64, REGRESSORS>;
/// Φ = [A_d − I, B_d, E_d] (12×19).
pub type IncrementMap = SMatrix<f64, STATES, REGRESSORS>;

/// The identified entries of the 12×19 [A B E].
#[derive(Debug, Clone, PartialEq)]
pub struct FullStructure {
    positions: Vec<(usize, usize)>,
}

impl FullStructure {
    /// `roll_pitch`: identify the φ̇ and θ̇ rows too (else they keep the start model's).
    pub fn new(
        coupling: ParameterCoupling,
        constant: ConstantInputEntries,
        roll_pitch: bool,
    ) -> Self {
        let full = coupling == ParameterCoupling::Full;
        let rows: Vec<usize> = (6..STATES)
            .filter(|&r| roll_pitch || !matches!(r, 9 | 10))
            .collect();
        let mut positions: Vec<(usize, usize)> = Vec::new();
        for &row in &rows {
            positions.extend((6..STATES).filter(|&c| full || c == row).map(|c| (row, c)));
        }
        for &row in &rows {
            positions.extend(
                (0..INPUTS)
                    .filter(|&i| full || i + 6 == row)
                    .map(|i| (row, STATES + i)),
            );
        }
        match constant {
            ConstantInputEntries::Heave => positions.push((8, STATES + INPUTS)),
            ConstantInputEntries::AllFour => {
                positions.extend(rows.iter().map(|&r| (r, STATES + INPUTS)))
            }
        }
        Self { positions }
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// θ of a model.
    pub fn parameters(&self, model: &FullModel) -> DVector<f64> {
        let g = model.augmented();
        DVector::from_iterator(self.len(), self.positions.iter().map(|&(r, c)| g[(r, c)]))
    }

    /// The model with θ in place, other entries from `base`.
    pub fn with_parameters(&self, base: &FullModel, theta: &DVector<f64>) -> FullModel {
        let mut g = base.augmented();
        for (&(r, c), v) in self.positions.iter().zip(theta.iter()) {
            g[(r, c)] = *v;
        }
        FullModel::from_augmented(&g)
    }

    /// A series name for parameter i, as the 4-DOF ones: `ident_a_phidot_phidot`, `ident_b_zdot_Z`.
    pub fn name(&self, i: usize) -> String {
        let (r, c) = self.positions[i];
        let row = STATE_NAMES[r];
        if c < STATES {
            format!("ident_a_{row}_{}", STATE_NAMES[c])
        } else if c < STATES + INPUTS {
            format!("ident_b_{row}_{}", INPUT_NAMES[c - STATES])
        } else {
            format!("ident_e_{row}")
        }
    }
}

/// The data Z^N over the 12-state model: the 4-DOF fit's sufficient statistics at these sizes.
pub type FullIdentificationData = Moments<STATES, REGRESSORS>;

impl FullIdentificationData {
    /// One record: state, input τ_η held over the step, next state.
    pub fn push(&mut self, state: &StateVector, input: &InputVector, next: &StateVector) {
        let mut z = Regressor::zeros();
        z.fixed_rows_mut::<STATES>(0).copy_from(state);
        z.fixed_rows_mut::<INPUTS>(STATES).copy_from(input);
        z[REGRESSORS - 1] = 1.0;
        self.push_increment(&z, &(next - state));
    }
}

/// Φ = [A_d − I, B_d, E_d] of a model at step h.
pub fn increment_map(model: &FullModel, h: f64) -> IncrementMap {
    let phi = crate::linalg::expm(&(model.augmented() * h));
    let mut map: IncrementMap = phi.fixed_view::<STATES, REGRESSORS>(0, 0).into_owned();
    for i in 0..STATES {
        map[(i, i)] -= 1.0;
    }
    map
}

/// A finished fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FullFit {
    pub model: FullModel,
    /// Criterion (37) of the model the fit started from.
    pub initial_cost: f64,
    /// Criterion of the fitted model.
    pub cost: f64,
    /// Accepted Levenberg-Marquardt steps.
    pub iterations: usize,
}

/// Minimise (37) over the structured parameters from `initial`. `None` without data.
pub fn fit(
    data: &FullIdentificationData,
    initial: &FullModel,
    structure: &FullStructure,
    settings: &PemSettings,
) -> Option<FullFit> {
    if data.is_empty() || structure.is_empty() {
        return None;
    }
    let (l, c, floor) = data.square_root();
    if l.ncols() == 0 {
        return None;
    }
    let problem = Problem {
        h: data.sample_time,
        l,
        c,
        initial,
        structure,
    };
    let initial_theta = structure.parameters(initial);
    let initial_cost = problem.cost(&initial_theta);
    let (mut theta, mut cost) = (initial_theta, initial_cost);
    if settings.finite_difference_start
        && let Some(candidate) = equation_error_estimate(data, initial, structure)
    {
        let candidate_cost = problem.cost(&candidate);
        if candidate_cost < cost {
            (theta, cost) = (candidate, candidate_cost);
        }
    }
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for _ in 0..settings.max_iterations {
        let (jacobian, r) = problem.linearise(&theta);
        let Some((candidate, candidate_cost)) =
            problem.damped_step(&jacobian, &r, &theta, cost, &mut lambda)
        else {
            break;
        };
        let decrease = cost - candidate_cost;
        (theta, cost) = (candidate, candidate_cost);
        iterations += 1;
        if decrease <= settings.tolerance * (cost + floor.max(0.0)) {
            break;
        }
    }
    Some(FullFit {
        model: structure.with_parameters(initial, &theta),
        initial_cost: initial_cost + floor.max(0.0),
        cost: cost + floor.max(0.0),
        iterations,
    })
}

/// The criterion in square-root form: the residual of a model is Φ·L − C.
struct Problem<'a> {
    h: f64,
    l: DMatrix<f64>,
    c: DMatrix<f64>,
    initial: &'a FullModel,
    structure: &'a FullStructure,
}

impl Problem<'_> {
    fn residual(&self, theta: &DVector<f64>) -> Option<DMatrix<f64>> {
        let model = self.structure.with_parameters(self.initial, theta);
        if !model.is_finite() {
            return None;
        }
        let map = increment_map(&model, self.h);
        let m = DMatrix::from_column_slice(STATES, REGRESSORS, map.as_slice());
        Some(&m * &self.l - &self.c)
    }

    fn cost(&self, theta: &DVector<f64>) -> f64 {
        self.residual(theta)
            .map_or(f64::INFINITY, |r| r.norm_squared())
    }

    /// The residual at θ and its Jacobian by central differences.
    fn linearise(&self, theta: &DVector<f64>) -> (DMatrix<f64>, DVector<f64>) {
        let r = self
            .residual(theta)
            .unwrap_or_else(|| DMatrix::from_element(self.c.nrows(), self.c.ncols(), f64::NAN));
        let mut jacobian = DMatrix::zeros(r.len(), theta.len());
        for i in 0..theta.len() {
            let step = 1e-6 * theta[i].abs().max(1e-2);
            let (mut plus, mut minus) = (theta.clone(), theta.clone());
            plus[i] += step;
            minus[i] -= step;
            if let (Some(rp), Some(rm)) = (self.residual(&plus), self.residual(&minus)) {
                let column = (rp - rm) / (2.0 * step);
                jacobian.column_mut(i).copy_from_slice(column.as_slice());
            }
        }
        (jacobian, DVector::from_column_slice(r.as_slice()))
    }

    /// One Levenberg-Marquardt step, as the 4-DOF fit's.
    fn damped_step(
        &self,
        jacobian: &DMatrix<f64>,
        r: &DVector<f64>,
        theta: &DVector<f64>,
        cost: f64,
        lambda: &mut f64,
    ) -> Option<(DVector<f64>, f64)> {
        let normal = jacobian.transpose() * jacobian;
        let gradient = jacobian.transpose() * r;
        let diagonal_max = normal.diagonal().max().max(f64::MIN_POSITIVE);
        while *lambda < 1e12 {
            let mut damped = normal.clone();
            for i in 0..theta.len() {
                damped[(i, i)] += *lambda * (normal[(i, i)] + 1e-12 * diagonal_max);
            }
            let Some(cholesky) = damped.cholesky() else {
                *lambda *= 4.0;
                continue;
            };
            let candidate = theta - cholesky.solve(&gradient);
            let candidate_cost = self.cost(&candidate);
            if candidate_cost < cost {
                *lambda = (*lambda / 3.0).max(1e-12);
                return Some((candidate, candidate_cost));
            }
            *lambda *= 4.0;
        }
        None
    }
}

/// Equation-error fit of the accelerations (each row Δv/h ≈ [A B E]_row·z over its identified
/// entries, the others fixed, a tiny ridge towards `initial`), as the 4-DOF fit's starting point.
pub fn equation_error_estimate(
    data: &FullIdentificationData,
    initial: &FullModel,
    structure: &FullStructure,
) -> Option<DVector<f64>> {
    let h = data.sample_time;
    let zz = data.zz.symmetric_part();
    let generator = initial.augmented();
    let mut theta = structure.parameters(initial);
    for row in 6..STATES {
        let indices: Vec<usize> = (0..structure.len())
            .filter(|&i| structure.positions[i].0 == row)
            .collect();
        if indices.is_empty() {
            continue;
        }
        let columns: Vec<usize> = indices.iter().map(|&i| structure.positions[i].1).collect();
        let fixed: Vec<usize> = (0..REGRESSORS).filter(|c| !columns.contains(c)).collect();
        let k = columns.len();
        let mut normal = DMatrix::from_fn(k, k, |a, b| zz[(columns[a], columns[b])]);
        let mut rhs = DVector::from_fn(k, |a, _| {
            let known: f64 = fixed
                .iter()
                .map(|&f| zz[(columns[a], f)] * generator[(row, f)])
                .sum();
            data.dz[(row, columns[a])] / h - known
        });
        let ridge = 1e-9 * (normal.trace() / k as f64).max(f64::MIN_POSITIVE);
        for a in 0..k {
            let mu = 1e-9 * normal[(a, a)] + ridge;
            normal[(a, a)] += mu;
            rhs[a] += mu * generator[(row, columns[a])];
        }
        let solution = normal.cholesky()?.solve(&rhs);
        for (a, &i) in indices.iter().enumerate() {
            theta[i] = solution[a];
        }
    }
    theta.iter().all(|v| v.is_finite()).then_some(theta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::presets;
    use crate::plant::body::RigidBody;

    fn heavy(with_sphere: bool) -> FullModel {
        let (vehicle, environment) = presets::vehicle("bluerov2_heavy").unwrap();
        let mut body = RigidBody::vehicle(&vehicle, &environment);
        if with_sphere {
            let sphere = presets::heavy_sphere(&environment);
            body = body.with_payload(&sphere.contribution(&environment), &environment);
        }
        FullModel::from_body(&body)
    }

    /// Exciting inputs on every DOF (sums of incommensurate sines), data from the exact ZOH.
    fn simulate(truth: &FullModel, seconds: f64, h: f64) -> FullIdentificationData {
        let discrete = truth.discretise(h);
        let mut data = FullIdentificationData::new(h);
        let mut x = StateVector::zeros();
        for k in 0..(seconds / h) as usize {
            let t = k as f64 * h;
            let u = InputVector::from_fn(|i, _| {
                let f = 0.3 + 0.17 * i as f64;
                [10.0, 10.0, 10.0, 0.5, 0.5, 1.0][i]
                    * ((f * t).sin() + 0.5 * (2.3 * f * t + i as f64).sin())
            });
            let next = discrete.step(&x, &u);
            data.push(&x, &u, &next);
            x = next;
        }
        data
    }

    #[test]
    fn the_moment_form_equals_the_sum_of_squared_prediction_errors() {
        let truth = heavy(true);
        let h = 0.01;
        let discrete = truth.discretise(h);
        let model = heavy(false);
        let map = increment_map(&model, h);
        let mut data = FullIdentificationData::new(h);
        let mut direct = 0.0;
        let mut x = StateVector::from_element(0.1);
        for k in 0..500 {
            let u = InputVector::from_fn(|i, _| ((k + 7 * i) as f64 * 0.05).sin() * 5.0);
            let next = discrete.step(&x, &u);
            data.push(&x, &u, &next);
            let mut z = Regressor::zeros();
            z.fixed_rows_mut::<STATES>(0).copy_from(&x);
            z.fixed_rows_mut::<INPUTS>(STATES).copy_from(&u);
            z[REGRESSORS - 1] = 1.0;
            direct += (next - x - map * z).norm_squared();
            x = next;
        }
        let moments = data.sum_of_squares(&map);
        assert!(
            (moments - direct).abs() < 1e-9 * direct.max(1e-12),
            "{moments} vs {direct}"
        );
    }

    /// From the bare vehicle's model, the fit recovers the diagonal entries of the loaded one.
    #[test]
    fn pem_recovers_the_decoupled_12_state_model_from_simulated_data() {
        let start = heavy(false);
        let structure = FullStructure::new(
            ParameterCoupling::Diagonal,
            ConstantInputEntries::Heave,
            true,
        );
        // The truth: the loaded vehicle's diagonal entries on the bare one's other entries.
        let truth = structure.with_parameters(&start, &structure.parameters(&heavy(true)));
        let data = simulate(&truth, 60.0, 0.01);
        let fit = fit(&data, &start, &structure, &PemSettings::default()).unwrap();
        assert!(
            fit.cost < 1e-6 * fit.initial_cost,
            "{} from {}",
            fit.cost,
            fit.initial_cost
        );
        let (found, expected) = (
            structure.parameters(&fit.model),
            structure.parameters(&truth),
        );
        for i in 0..structure.len() {
            assert!(
                (found[i] - expected[i]).abs() < 1e-3 * expected[i].abs().max(1e-2),
                "{}: {} vs {}",
                structure.name(i),
                found[i],
                expected[i]
            );
        }
    }

    #[test]
    fn the_structures_have_the_generalised_sizes_and_names() {
        let diagonal = FullStructure::new(
            ParameterCoupling::Diagonal,
            ConstantInputEntries::Heave,
            true,
        );
        assert_eq!(diagonal.len(), 6 + 6 + 1);
        let full = FullStructure::new(ParameterCoupling::Full, ConstantInputEntries::AllFour, true);
        assert_eq!(full.len(), 36 + 36 + 6);
        assert_eq!(diagonal.name(3), "ident_a_phidot_phidot");
        assert_eq!(diagonal.name(8), "ident_b_zdot_Z");
        assert_eq!(diagonal.name(12), "ident_e_zdot");
        let paper_dofs = FullStructure::new(
            ParameterCoupling::Diagonal,
            ConstantInputEntries::Heave,
            false,
        );
        assert_eq!(paper_dofs.len(), 4 + 4 + 1);
        assert!(
            (0..paper_dofs.len()).all(|i| !paper_dofs.name(i).contains("phidot")
                && !paper_dofs.name(i).contains("thetadot"))
        );
    }
}
