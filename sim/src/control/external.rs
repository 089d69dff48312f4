//! An external controller (issue 17): the control law lives in a client (Python, MATLAB, C++),
//! which is sent an observation at every control step and answers with an action; the plant,
//! payload events, sensors, estimator and metrics stay here. See
//! [`crate::experiment::simulation::ExternalRun`] for the stepping loop that asks for actions.
//!
//! The action is, as the client declares when it connects, the desired generalised force
//! τ_η,d = [X Y Z N] in the inertial frame (the output of every controller of Figure 3, turned
//! into thrust by eq. (21) and the vehicle's allocation), the thrust per thruster f_t,d (N, before
//! saturation), or the thruster voltages (V, before saturation and dead-band): one per thruster of
//! the vehicle.

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::control::open_loop::{thrust_command, voltage_command};
use crate::control::{ControlInput, Controller};
use crate::error::SpecError;
use crate::plant::thrusters::{ThrustCommand, ThrustVector, Thrusters};

/// Longest external controller name and version (characters).
pub const MAX_NAME_CHARS: usize = 64;
/// Values in a force action (τ_η,d over {x, y, z, ψ}); a thrust or voltage action has one per
/// thruster.
pub const FORCE_LEN: usize = 4;

/// `{"type": "external", "name": ..., "version": ..., "action": ...}` of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalSettings {
    /// The controller's name: its column label in tables and figures.
    pub name: String,
    /// The version the client declared (free text, stored with the run).
    #[serde(default)]
    pub version: String,
    /// What an action holds: `force` (τ_η,d, eq. (21)), `thrust` or `voltage`.
    #[serde(default)]
    pub action: ActionKind,
}

/// What the client's action is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    /// τ_η,d = [X Y Z N] (N, N·m), inertial frame: through the force transform (21) and the
    /// allocation (22), like every built-in controller.
    #[default]
    Force,
    /// Thrust per thruster (N): clipped to what the voltage limit gives, as an open-loop schedule.
    Thrust,
    /// Voltage per thruster (V): saturated, then the forward fit with its dead-band (19).
    Voltage,
}

impl ActionKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            ActionKind::Force => "force",
            ActionKind::Thrust => "thrust",
            ActionKind::Voltage => "voltage",
        }
    }

    /// Values in one action on a vehicle of `thrusters` thrusters.
    pub fn value_count(&self, thrusters: usize) -> usize {
        match self {
            ActionKind::Force => FORCE_LEN,
            ActionKind::Thrust | ActionKind::Voltage => thrusters,
        }
    }

    /// Names of the action's values, in order, on a vehicle of `thrusters` thrusters.
    pub fn value_names(&self, thrusters: usize) -> Vec<String> {
        match self {
            ActionKind::Force => ["force_x", "force_y", "force_z", "torque_psi"]
                .map(String::from)
                .to_vec(),
            ActionKind::Thrust => (1..=thrusters).map(|i| format!("thrust_{i}")).collect(),
            ActionKind::Voltage => (1..=thrusters).map(|i| format!("voltage_{i}")).collect(),
        }
    }
}

impl ExternalSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        for (field, text, min) in [("name", &self.name, 1), ("version", &self.version, 0)] {
            let chars = text.chars().count();
            if chars < min || chars > MAX_NAME_CHARS {
                return Err(SpecError::new(
                    field,
                    format!("must be {min} to {MAX_NAME_CHARS} characters"),
                ));
            }
            if text.chars().any(char::is_control) {
                return Err(SpecError::new(field, "must not contain control characters"));
            }
        }
        if self.name.trim().is_empty() {
            return Err(SpecError::new("name", "must not be blank"));
        }
        Ok(())
    }
}

/// Why an action was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ActionError {
    #[error("an action must have {expected} values ({kind}: {names}), got {got}")]
    WrongLength {
        expected: usize,
        got: usize,
        kind: &'static str,
        names: String,
    },
    #[error("action value {index} ({name}) must be a finite number")]
    NotFinite { index: usize, name: String },
    #[error("the run is not waiting for an action")]
    NotAwaiting,
}

/// Checks an action against the declared kind on a vehicle of `thrusters` thrusters; the values,
/// zero-padded.
pub fn check_action(
    kind: ActionKind,
    action: &[f64],
    thrusters: usize,
) -> Result<ThrustVector, ActionError> {
    let mut names = kind.value_names(thrusters);
    let expected = kind.value_count(thrusters);
    if action.len() != expected {
        return Err(ActionError::WrongLength {
            expected,
            got: action.len(),
            kind: kind.as_str(),
            names: names.join(", "),
        });
    }
    if let Some(index) = action.iter().position(|v| !v.is_finite()) {
        return Err(ActionError::NotFinite {
            index,
            name: names.swap_remove(index),
        });
    }
    Ok(ThrustVector::from_fn(|i, _| {
        action.get(i).copied().unwrap_or(0.0)
    }))
}

/// The simulator's side of an external controller: the action last received (held until the
/// next one, so between controller periods too) and the error integral it offers the client.
#[derive(Debug, Clone)]
pub struct External {
    pub kind: ActionKind,
    /// The values, zero-padded to the longest thrust vector.
    pub action: ThrustVector,
    pub integral: ErrorIntegral,
}

impl External {
    pub fn new(settings: &ExternalSettings) -> Self {
        Self {
            kind: settings.action,
            action: ThrustVector::zeros(),
            integral: ErrorIntegral,
        }
    }

    /// τ_η,d of this step (zero unless the action is a force).
    pub fn force_inertial(&self) -> Vector4<f64> {
        match self.kind {
            ActionKind::Force => self.action.fixed_rows::<FORCE_LEN>(0).into_owned(),
            ActionKind::Thrust | ActionKind::Voltage => Vector4::zeros(),
        }
    }

    /// The thrusters' command of a thrust or voltage action, straight to the thrusters like an
    /// open-loop schedule's; `None` for a force, which the run allocates like any controller's
    /// (eq. (21) and the vehicle's allocation).
    pub fn direct_command(&self, thrusters: &Thrusters) -> Option<ThrustCommand> {
        match self.kind {
            ActionKind::Force => None,
            ActionKind::Thrust => Some(thrust_command(thrusters, &self.action)),
            ActionKind::Voltage => Some(voltage_command(thrusters, &self.action)),
        }
    }
}

/// ∫η̃ dt over {x, y, z, ψ}, integrated with the plant by the same RK4 step (a controller in a
/// client sees the plant only once per control step, so it could not integrate the error at the
/// intermediate RK4 stages itself). It is an observation, not a control law: its states are the
/// PID's integral states of eq. (23), zeroed when the scenario resets controllers at an event.
#[derive(Debug, Clone, Copy)]
pub struct ErrorIntegral;

impl Controller for ErrorIntegral {
    fn continuous_state_len(&self) -> usize {
        FORCE_LEN
    }

    fn state_derivative(&self, input: &ControlInput, _state: &[f64], derivative: &mut [f64]) {
        for i in 0..FORCE_LEN {
            derivative[i] = input.error[i];
        }
    }

    fn evaluate(&mut self, _input: &ControlInput, _state: &[f64]) -> Vector4<f64> {
        Vector4::zeros()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_action_must_have_four_finite_values() {
        let kind = ActionKind::Thrust;
        assert_eq!(
            check_action(kind, &[1.0, 2.0, 3.0, 4.0], 4)
                .unwrap()
                .fixed_rows::<4>(0),
            Vector4::new(1.0, 2.0, 3.0, 4.0)
        );
        let short = check_action(kind, &[1.0, 2.0], 4).unwrap_err();
        assert!(short.to_string().contains("4 values"), "{short}");
        assert!(short.to_string().contains("thrust_1"), "{short}");
        let nan = check_action(kind, &[1.0, f64::NAN, 3.0, 4.0], 4).unwrap_err();
        assert_eq!(
            nan,
            ActionError::NotFinite {
                index: 1,
                name: "thrust_2".into()
            }
        );
        assert!(check_action(kind, &[1.0, 2.0, 3.0, f64::INFINITY], 4).is_err());
    }

    #[test]
    fn thrust_and_voltage_actions_have_one_value_per_thruster_and_a_force_four() {
        let eight = [0.5; 8];
        for kind in [ActionKind::Thrust, ActionKind::Voltage] {
            let action = check_action(kind, &eight, 8).unwrap();
            assert_eq!(action.rows(0, 8).sum(), 4.0);
            let four = check_action(kind, &eight[..4], 8).unwrap_err();
            assert!(four.to_string().contains("8 values"), "{four}");
            assert_eq!(kind.value_names(8).len(), 8);
        }
        let force = ActionKind::Force;
        assert!(check_action(force, &eight[..4], 8).is_ok());
        assert!(check_action(force, &eight, 8).is_err());
        assert_eq!(force.value_names(8)[3], "torque_psi");
    }

    #[test]
    fn names_are_checked() {
        let ok = ExternalSettings {
            name: "PID (Python)".into(),
            version: "1.0".into(),
            action: ActionKind::Force,
        };
        assert!(ok.validate().is_ok());
        for (name, version, field) in [
            ("", "", "name"),
            ("  ", "", "name"),
            ("a\nb", "", "name"),
            ("x", &"v".repeat(65)[..], "version"),
        ] {
            let settings = ExternalSettings {
                name: name.into(),
                version: version.into(),
                ..ok.clone()
            };
            assert_eq!(settings.validate().unwrap_err().field, field, "{name:?}");
        }
    }
}
