//! The adaptive MPC (Sections 3.3.2-3.3.3, Figure 4) over all six DOFs (`control.dofs: all`): the
//! 6-DOF MPC of [`crate::control::mpc_6dof`] predicting with a 12-state model identified on line
//! by [`crate::control::system_id_6dof`], on the schedule and with the guard of the 4-DOF adaptive
//! MPC ([`crate::control::adaptive_mpc`], whose settings it takes).
//!
//! Each plant step stores one record: the 12-state and τ_η = [X Y Z K M N] actually applied over
//! the step (the applied body force mapped back through eq. (21) at the current attitude). The data
//! are cleared at the known payload events; the RLS change detector is the 4-DOF model's and is
//! refused here.

use nalgebra::{DVector, Vector4};

use crate::control::adaptive_mpc::{AdaptiveMpcSettings, ChangeDetection};
use crate::control::linear_model_6dof::{FullModel, INPUTS, StateVector};
use crate::control::mpc::steps_per_sample;
use crate::control::mpc_6dof::{FullMpcCore, full_payload_model, measured_full_state};
use crate::control::system_id_6dof::{self, FullFit, FullIdentificationData, FullStructure};
use crate::control::{
    ControlInput, Controller, ControllerContext, ControllerReport, ForceTransform, PayloadChange,
    inertial_force_6dof,
};
use crate::error::SpecError;
use crate::plant::dynamics::Attitude;

/// What the 6-DOF adaptive MPC does not have, named within the adaptive settings.
pub fn validate_for_all_dofs(settings: &AdaptiveMpcSettings) -> Result<(), SpecError> {
    crate::control::mpc_6dof::validate_for_all_dofs(&settings.mpc).map_err(|e| e.within("mpc"))?;
    if settings.change_detection == ChangeDetection::Rls {
        return Err(SpecError::new(
            "change_detection",
            "must be known_event with control.dofs all (the RLS detector is the 4-DOF model's)",
        ));
    }
    Ok(())
}

#[derive(Debug, Clone, Default)]
struct Stats {
    attempts: u64,
    accepted: u64,
    rejected: u64,
    skipped: u64,
    seconds_total: f64,
    seconds_max: f64,
    iterations: u64,
    clears: u64,
    parameters: Vec<(f64, DVector<f64>)>,
    fit_rms: Vec<(f64, f64)>,
    rejection_times: Vec<f64>,
}

/// The 6-DOF adaptive MPC.
pub struct FullAdaptiveMpc {
    settings: AdaptiveMpcSettings,
    core: FullMpcCore,
    restart_model: FullModel,
    structure: FullStructure,
    data: FullIdentificationData,
    force_transform: ForceTransform,
    plant_step: f64,
    period_steps: i64,
    next_identification_step: Option<i64>,
    previous: Option<(i64, StateVector)>,
    stats: Stats,
}

impl FullAdaptiveMpc {
    pub fn new(
        settings: &AdaptiveMpcSettings,
        context: &ControllerContext,
    ) -> Result<Self, SpecError> {
        settings.validate()?;
        validate_for_all_dofs(settings)?;
        let period_steps = steps_per_sample(settings.identification_period_s, context.plant_step)
            .map_err(|e| SpecError::new("identification_period_s", e.rule))?;
        let initial_model = FullModel::from_body(context.nominal_body);
        let core = FullMpcCore::new(&settings.mpc, context, initial_model.clone())
            .map_err(|e| e.within("mpc"))?;
        Ok(Self {
            settings: settings.clone(),
            core,
            restart_model: initial_model,
            structure: FullStructure::new(
                settings.parameter_coupling,
                settings.constant_input,
                settings.identify_roll_pitch,
            ),
            data: FullIdentificationData::new(context.plant_step),
            force_transform: context.force_transform,
            plant_step: context.plant_step,
            period_steps,
            next_identification_step: None,
            previous: None,
            stats: Stats::default(),
        })
    }

    /// The continuous model the MPC predicts with now.
    pub fn model(&self) -> &FullModel {
        &self.core.model
    }

    /// One record from the previous major evaluation to this one (spaced as the 4-DOF AMPC's).
    fn record(&mut self, input: &ControlInput, step: i64, state: &StateVector) {
        if let Some((previous_step, previous_state)) = self.previous {
            let gap = step - previous_step;
            if gap >= 1 && self.data.is_empty() {
                self.data.sample_time = gap as f64 * self.plant_step;
            }
            let spacing = (self.data.sample_time / self.plant_step).round() as i64;
            if gap == spacing {
                let force = inertial_force_6dof(
                    self.force_transform,
                    &Attitude::new(input.pose),
                    &input.applied_body_force,
                );
                self.data.push(&previous_state, &force, state);
            }
        }
        self.previous = Some((step, *state));
    }

    fn identify(&mut self, time: f64) {
        if self.data.len() < self.settings.min_samples {
            self.stats.skipped += 1;
            return;
        }
        let started = self
            .settings
            .mpc
            .record_timing
            .then(|| self.core.stopwatch.seconds());
        self.stats.attempts += 1;
        let current = self.core.model.clone();
        match system_id_6dof::fit(&self.data, &current, &self.structure, &self.settings.pem) {
            None => self.stats.skipped += 1,
            Some(fit) => {
                self.stats.iterations += fit.iterations as u64;
                self.stats
                    .fit_rms
                    .push((time, (fit.cost / self.data.len() as f64).sqrt()));
                if self.acceptable(&fit)
                    && fit.cost < fit.initial_cost
                    && self.core.set_model(fit.model).is_ok()
                {
                    self.stats.accepted += 1;
                    self.stats
                        .parameters
                        .push((time, self.structure.parameters(&self.core.model)));
                } else if fit.cost != fit.initial_cost {
                    self.stats.rejected += 1;
                    self.stats.rejection_times.push(time);
                }
            }
        }
        if let Some(started) = started {
            let seconds = self.core.stopwatch.seconds_since(started);
            self.stats.seconds_total += seconds;
            self.stats.seconds_max = self.stats.seconds_max.max(seconds);
        }
    }

    /// The 4-DOF guard over six DOFs: finite, not worse, damped, every input forwards.
    fn acceptable(&self, fit: &FullFit) -> bool {
        let guard = &self.settings.guard;
        let model = &fit.model;
        if !model.is_finite() || (guard.reject_worse_fits && fit.cost > fit.initial_cost) {
            return false;
        }
        let abscissa = model.damped_abscissa();
        if abscissa.is_nan() || abscissa >= -guard.min_decay_rate_per_s {
            return false;
        }
        !guard.require_positive_input_gains || (0..INPUTS).all(|i| model.b[(6 + i, i)] > 0.0)
    }
}

impl Controller for FullAdaptiveMpc {
    fn evaluate(&mut self, input: &ControlInput, _state: &[f64]) -> Vector4<f64> {
        if input.stage == 0 {
            let step = (input.time / self.plant_step).round() as i64;
            let state = measured_full_state(input);
            if self.stats.parameters.is_empty() {
                self.stats
                    .parameters
                    .push((input.time, self.structure.parameters(&self.core.model)));
            }
            self.record(input, step, &state);
            let period = self.period_steps;
            let next = *self
                .next_identification_step
                .get_or_insert((step.div_euclid(period) + 1) * period);
            if step >= next {
                self.identify(input.time);
                self.next_identification_step = Some((step.div_euclid(period) + 1) * period);
            }
        }
        let force = self.core.evaluate(input);
        Vector4::new(force[0], force[1], force[2], force[5])
    }

    fn roll_pitch_force(&self) -> Option<[f64; 2]> {
        let held = self.core.held();
        Some([held[3], held[4]])
    }

    fn reset(&mut self) {
        self.core.reset();
        self.data.clear();
        self.previous = None;
        self.next_identification_step = None;
        if self.core.model != self.restart_model {
            let _ = self.core.set_model(self.restart_model.clone());
        }
    }

    fn on_payload_change(&mut self, change: &PayloadChange) {
        if let Some(model) = full_payload_model(&self.settings.mpc.prediction_model, change)
            && self.core.set_model(model.clone()).is_ok()
        {
            self.restart_model = model;
        }
        self.data.clear();
        self.stats.clears += 1;
        self.previous = None;
    }

    fn report(&self) -> ControllerReport {
        let mut report = ControllerReport::default();
        self.core.stats.report(&mut report);
        let s = &self.stats;
        let m = &mut report.metrics;
        m.push(("identification_count".into(), s.accepted as f64));
        m.push(("identification_attempts".into(), s.attempts as f64));
        m.push(("identification_rejections".into(), s.rejected as f64));
        m.push(("identification_skipped".into(), s.skipped as f64));
        m.push(("identification_data_clears".into(), s.clears as f64));
        let iterations = if s.attempts > 0 {
            s.iterations as f64 / s.attempts as f64
        } else {
            0.0
        };
        m.push(("identification_iterations_mean".into(), iterations));
        if self.settings.mpc.record_timing {
            m.push(("identification_seconds_total".into(), s.seconds_total));
            m.push(("identification_seconds_max".into(), s.seconds_max));
        }
        for i in 0..self.structure.len() {
            report.series.push((
                self.structure.name(i),
                s.parameters.iter().map(|(t, th)| (*t, th[i])).collect(),
            ));
        }
        report
            .series
            .push(("ident_fit_rms".into(), s.fit_rms.clone()));
        report.series.push((
            "ident_rejected".into(),
            s.rejection_times.iter().map(|t| (*t, 1.0)).collect(),
        ));
        report
    }
}
