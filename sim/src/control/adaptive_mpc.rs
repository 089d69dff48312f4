//! Adaptive MPC, Sections 3.3.2-3.3.3 and Figure 4: the MPC of [`crate::control::mpc`] predicting with a
//! model identified on line by prediction-error minimisation ([`crate::control::system_id`]).
//!
//! Every plant step (0.01 s) one record of Z^N (34) is stored: the 8-state, the inertial force
//! actually applied over the step and the constant input 1. Every `identification_period_s` the
//! structured continuous model is fitted to all records since the last payload change, warm-started
//! at the current model; an accepted fit is re-discretised and the MPC's QP data rebuilt before the
//! MPC sample of the same instant. The paper runs identification "in parallel"; here it runs inline
//! at its period (deterministic, and it costs a fraction of a millisecond).
//!
//! The data are cleared at a payload change: at the known event (`known_event`, the paper's runs) or
//! when the RLS detector sees an abrupt change of its coefficients (`rls`, as the paper proposes).
//! A guard rejects fits that are not finite, not stable, reverse an input's direction or predict
//! the batch worse than the current model; the current model stays and the rejection is counted.

use nalgebra::{DVector, Vector4};
use serde::{Deserialize, Serialize};

use crate::control::linear_model::{INPUTS, LinearModel, StateVector};
use crate::control::mpc::{MpcCore, MpcSettings, measured_state, payload_model, steps_per_sample};
use crate::control::system_id::{
    self, ConstantInputEntries, IdentificationData, ParameterCoupling, ParameterStructure,
    PemSettings, RlsChangeDetector, RlsSettings,
};
use crate::control::{
    ControlInput, Controller, ControllerContext, ControllerReport, PayloadChange,
};
use crate::error::{SpecError, check};

/// Settings of the adaptive MPC. Defaults follow the paper's text unless stated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptiveMpcSettings {
    /// The MPC. Its `prediction_model` is the model identification starts from: default `nominal`
    /// (Section 4.2: "these values are used to pre-initialize AMPC"); `identified` means the same.
    pub mpc: MpcSettings,
    /// Time between identifications (s). Default 2.5 (Section 3.3.3); the authors' code used 5.
    /// A whole multiple of the plant step.
    pub identification_period_s: f64,
    /// Fewest records (plant steps) an identification needs. Default 100 (1 s): fewer leave most of
    /// the 33 parameters undetermined.
    pub min_samples: usize,
    /// Identified entries of the lower A and B blocks. Default `full` (16 + 16, Section 3.3.2).
    pub parameter_coupling: ParameterCoupling,
    /// Identified entries of the constant-input column. Default `heave` (the text's single W − B
    /// entry); `all_four` as the authors' code.
    pub constant_input: ConstantInputEntries,
    /// When the data are cleared. Default `known_event` (the paper's runs clear them at t = 35 s).
    pub change_detection: ChangeDetection,
    /// The RLS change detector (used with `change_detection: rls`).
    pub rls: RlsSettings,
    /// The prediction-error fit.
    pub pem: PemSettings,
    /// Which fits are accepted.
    pub guard: IdentificationGuard,
    /// With `control.dofs: all`, identify the roll and pitch rows too. Default false: held at zero
    /// by the MPC itself, φ and θ are barely excited and their torques are the feedback of their
    /// own state, so a fit trades the input gains against the unmodelled couplings (on the Heavy
    /// it finds negative torque gains) and the guard rejects every fit; their rows keep the
    /// hydrostatic model of the bare vehicle (or the payload-switched one).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub identify_roll_pitch: bool,
}

/// When the identification data are cleared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChangeDetection {
    /// At every payload event announced by the simulator.
    KnownEvent,
    /// When the on-line RLS estimator flags an abrupt change of its coefficients (Section 3.3.2).
    Rls,
}

/// Acceptance tests for an identified model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdentificationGuard {
    /// The velocity block's eigenvalues must have real parts below −this (1/s). Default 0: any
    /// strictly stable fit (the vehicle is damped in every DOF).
    pub min_decay_rate_per_s: f64,
    /// Every input must keep accelerating its own DOF forwards (B[4+i, i] > 0). Default true: an MPC
    /// with a reversed input pushes the wrong way.
    pub require_positive_input_gains: bool,
    /// Reject a fit whose criterion (37) on the batch exceeds the current model's. Default true.
    pub reject_worse_fits: bool,
}

impl Default for AdaptiveMpcSettings {
    fn default() -> Self {
        Self {
            mpc: MpcSettings::default(),
            identification_period_s: 2.5,
            min_samples: 100,
            parameter_coupling: ParameterCoupling::Full,
            constant_input: ConstantInputEntries::Heave,
            change_detection: ChangeDetection::KnownEvent,
            rls: RlsSettings::default(),
            pem: PemSettings::default(),
            guard: IdentificationGuard::default(),
            identify_roll_pitch: false,
        }
    }
}

impl Default for IdentificationGuard {
    fn default() -> Self {
        Self {
            min_decay_rate_per_s: 0.0,
            require_positive_input_gains: true,
            reject_worse_fits: true,
        }
    }
}

impl AdaptiveMpcSettings {
    /// As the authors' code: positions-only weights, identification every 5 s, four constant entries.
    pub fn authors() -> Self {
        Self {
            mpc: MpcSettings::authors(),
            identification_period_s: 5.0,
            constant_input: ConstantInputEntries::AllFour,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        self.mpc.check(true).map_err(|e| e.within("mpc"))?;
        check::in_range(
            "identification_period_s",
            self.identification_period_s,
            1e-3,
            3600.0,
        )?;
        if self.min_samples < 2 || self.min_samples > 10_000_000 {
            return Err(SpecError::new("min_samples", "must be 2 to 10000000"));
        }
        self.rls.validate().map_err(|e| e.within("rls"))?;
        self.pem.validate().map_err(|e| e.within("pem"))?;
        check::in_range(
            "guard.min_decay_rate_per_s",
            self.guard.min_decay_rate_per_s,
            0.0,
            1e3,
        )
    }
}

/// Counters of the identification.
#[derive(Debug, Clone, Default)]
struct IdentificationStats {
    attempts: u64,
    accepted: u64,
    rejected: u64,
    skipped: u64,
    seconds_total: f64,
    seconds_max: f64,
    iterations: u64,
    clears: u64,
    rls_alarms: Vec<f64>,
    /// (time, θ) after every accepted fit (and the initial model).
    parameters: Vec<(f64, DVector<f64>)>,
    /// (time, RMS one-step error of the fitted model over the batch).
    fit_rms: Vec<(f64, f64)>,
    rejection_times: Vec<f64>,
}

/// The adaptive MPC of Figure 4.
pub struct AdaptiveMpcController {
    settings: AdaptiveMpcSettings,
    core: MpcCore,
    /// The model a reset returns to: the initial one, or the last payload-switched one.
    restart_model: LinearModel,
    structure: ParameterStructure,
    data: IdentificationData,
    detector: Option<RlsChangeDetector>,
    plant_step: f64,
    period_steps: i64,
    next_identification_step: Option<i64>,
    /// (plant step, state) of the previous major evaluation: the start of the next record.
    previous: Option<(i64, StateVector)>,
    stats: IdentificationStats,
}

impl AdaptiveMpcController {
    pub fn new(
        settings: &AdaptiveMpcSettings,
        context: &ControllerContext,
    ) -> Result<Self, SpecError> {
        settings.validate()?;
        let period_steps = steps_per_sample(settings.identification_period_s, context.plant_step)
            .map_err(|e| SpecError::new("identification_period_s", e.rule))?;
        let initial_model = settings.mpc.initial_model(context.nominal_body);
        let core = MpcCore::new(&settings.mpc, context, initial_model.clone())
            .map_err(|e| e.within("mpc"))?;
        let structure =
            ParameterStructure::new(settings.parameter_coupling, settings.constant_input);
        let detector = (settings.change_detection == ChangeDetection::Rls)
            .then(|| RlsChangeDetector::new(&settings.rls, &initial_model));
        Ok(Self {
            settings: settings.clone(),
            core,
            restart_model: initial_model,
            structure,
            data: IdentificationData::new(context.plant_step),
            detector,
            plant_step: context.plant_step,
            period_steps,
            next_identification_step: None,
            previous: None,
            stats: IdentificationStats::default(),
        })
    }

    /// The continuous model the MPC predicts with now.
    pub fn model(&self) -> &LinearModel {
        &self.core.model
    }

    /// Records since the data were last cleared.
    pub fn data_len(&self) -> usize {
        self.data.len()
    }

    /// One record of Z^N from the previous major evaluation to this one. Normally they are one
    /// plant step apart; if the simulator calls the controller only every n steps (a scenario
    /// `control.period_s`) the records are n steps apart, and the data take that spacing.
    fn record(&mut self, input: &ControlInput, step: i64, state: &StateVector) {
        if let Some((previous_step, previous_state)) = self.previous {
            let gap = step - previous_step;
            if gap >= 1 && self.data.is_empty() {
                self.data.sample_time = gap as f64 * self.plant_step;
            }
            let spacing = (self.data.sample_time / self.plant_step).round() as i64;
            if gap == spacing {
                let force = &input.applied_force_inertial;
                self.data.push(&previous_state, force, state);
                let h = self.data.sample_time;
                let alarm = self
                    .detector
                    .as_mut()
                    .is_some_and(|d| d.push(input.time, &previous_state, force, state, h));
                if alarm {
                    self.stats.rls_alarms.push(input.time);
                    self.clear_data();
                }
            }
        }
        self.previous = Some((step, *state));
    }

    fn clear_data(&mut self) {
        self.data.clear();
        self.stats.clears += 1;
    }

    /// One identification: fit, guard, and on acceptance a new prediction model.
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
        match system_id::fit(&self.data, &current, &self.structure, &self.settings.pem) {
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
                    // (An unchanged criterion means the fit found nothing better: no update, no rejection.)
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

    fn acceptable(&self, fit: &system_id::PemFit) -> bool {
        let guard = &self.settings.guard;
        let model = &fit.model;
        if !model.is_finite() {
            return false;
        }
        if guard.reject_worse_fits && fit.cost > fit.initial_cost {
            return false;
        }
        let abscissa = model.velocity_block_abscissa();
        if abscissa.is_nan() || abscissa >= -guard.min_decay_rate_per_s {
            return false;
        }
        !guard.require_positive_input_gains || (0..INPUTS).all(|i| model.b[(4 + i, i)] > 0.0)
    }
}

impl Controller for AdaptiveMpcController {
    fn evaluate(&mut self, input: &ControlInput, _state: &[f64]) -> Vector4<f64> {
        if input.stage != 0 {
            return self.core.evaluate(input);
        }
        let step = (input.time / self.plant_step).round() as i64;
        let state = measured_state(input);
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
        self.core.evaluate(input)
    }

    /// A full restart (the authors' second run started AMPC afresh): the MPC's discrete state, the
    /// data, the identification clock and the model, back to the initial one (with a
    /// payload-switching model source, to the one of the payload now held).
    fn reset(&mut self) {
        self.core.reset();
        self.data.clear();
        self.previous = None;
        self.next_identification_step = None;
        if self.core.model != self.restart_model {
            let _ = self.core.set_model(self.restart_model.clone());
        }
        if let Some(detector) = &mut self.detector {
            detector.restart(&self.restart_model);
        }
    }

    fn on_payload_change(&mut self, change: &PayloadChange) {
        if let Some(model) = payload_model(&self.settings.mpc.prediction_model, change)
            && self.core.set_model(model.clone()).is_ok()
        {
            self.restart_model = model;
        }
        if self.settings.change_detection == ChangeDetection::KnownEvent {
            self.clear_data();
            // The step into the event ran with the old body: no record straddles it.
            self.previous = None;
        }
    }

    fn report(&self) -> ControllerReport {
        let mut report = ControllerReport::default();
        self.core.report(&mut report);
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
        if self.detector.is_some() {
            m.push(("rls_alarms".into(), s.rls_alarms.len() as f64));
            if let Some(first) = s.rls_alarms.first() {
                m.push(("rls_first_alarm_s".into(), *first));
            }
            report.series.push((
                "rls_alarm".into(),
                s.rls_alarms.iter().map(|t| (*t, 1.0)).collect(),
            ));
        }
        for i in 0..self.structure.len() {
            report.series.push((
                self.structure.name(i),
                s.parameters
                    .iter()
                    .map(|(t, theta)| (*t, theta[i]))
                    .collect(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::mpc::PredictionModel;

    #[test]
    fn the_defaults_are_the_papers_and_valid() {
        let s = AdaptiveMpcSettings::default();
        assert_eq!(s.identification_period_s, 2.5);
        assert_eq!(s.mpc, MpcSettings::default());
        s.validate().unwrap();
        AdaptiveMpcSettings::authors().validate().unwrap();
        let identified = AdaptiveMpcSettings {
            mpc: MpcSettings {
                prediction_model: PredictionModel::Identified,
                ..MpcSettings::default()
            },
            ..AdaptiveMpcSettings::default()
        };
        identified.validate().unwrap();
    }

    #[test]
    fn errors_name_the_field_within_the_settings() {
        let mut s = AdaptiveMpcSettings::default();
        s.mpc.control_horizon = 40;
        assert_eq!(s.validate().unwrap_err().field, "mpc.control_horizon");
        let mut s = AdaptiveMpcSettings::default();
        s.rls.forgetting_factor = 1.5;
        assert_eq!(s.validate().unwrap_err().field, "rls.forgetting_factor");
    }

    #[test]
    fn settings_round_trip_through_json() {
        let s = AdaptiveMpcSettings {
            change_detection: ChangeDetection::Rls,
            ..AdaptiveMpcSettings::authors()
        };
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(
            serde_json::from_str::<AdaptiveMpcSettings>(&json).unwrap(),
            s
        );
        let partial: AdaptiveMpcSettings =
            serde_json::from_str(r#"{"change_detection": "rls"}"#).unwrap();
        assert_eq!(partial.change_detection, ChangeDetection::Rls);
        assert!(serde_json::from_str::<AdaptiveMpcSettings>(r#"{"period": 3}"#).is_err());
    }
}
