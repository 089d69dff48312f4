//! An external controller (issue 17): the control law lives in a client (Python, MATLAB, C++),
//! which is sent an observation at every control step and answers with an action; the plant,
//! payload events, sensors, estimator and metrics stay here. See
//! [`crate::experiment::simulation::ExternalRun`] for the stepping loop that asks for actions.
//!
//! The action is, as the client declares when it connects, the desired generalised force
//! τ_η,d = [X Y Z N] in the inertial frame (the output of every controller of Figure 3, turned
//! into thrust by eqs. (21)-(22)), the thrust per thruster f_t,d (N, before saturation), or the
//! thruster voltages (V, before saturation and dead-band).

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::control::open_loop::{thrust_command, voltage_command};
use crate::control::{ControlInput, Controller, ForceTransform, body_force_4dof};
use crate::error::SpecError;
use crate::plant::dynamics::Attitude;
use crate::plant::thrusters::{ThrustCommand, Thrusters};

/// Longest external controller name and version (characters).
pub const MAX_NAME_CHARS: usize = 64;
/// Values in one action (one per controlled DOF or per thruster).
pub const ACTION_LEN: usize = 4;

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

    /// Names of the action's values, in order.
    pub fn value_names(&self) -> [&'static str; ACTION_LEN] {
        match self {
            ActionKind::Force => ["force_x", "force_y", "force_z", "torque_psi"],
            ActionKind::Thrust => ["thrust_1", "thrust_2", "thrust_3", "thrust_4"],
            ActionKind::Voltage => ["voltage_1", "voltage_2", "voltage_3", "voltage_4"],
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
    #[error("an action must have {ACTION_LEN} values ({kind}: {names}), got {got}")]
    WrongLength {
        got: usize,
        kind: &'static str,
        names: String,
    },
    #[error("action value {index} ({name}) must be a finite number")]
    NotFinite { index: usize, name: &'static str },
    #[error("the run is not waiting for an action")]
    NotAwaiting,
}

/// Checks an action against the declared kind.
pub fn check_action(kind: ActionKind, action: &[f64]) -> Result<Vector4<f64>, ActionError> {
    let names = kind.value_names();
    if action.len() != ACTION_LEN {
        return Err(ActionError::WrongLength {
            got: action.len(),
            kind: kind.as_str(),
            names: names.join(", "),
        });
    }
    if let Some(index) = action.iter().position(|v| !v.is_finite()) {
        return Err(ActionError::NotFinite {
            index,
            name: names[index],
        });
    }
    Ok(Vector4::from_column_slice(action))
}

/// The simulator's side of an external controller: the action last received (held until the
/// next one, so between controller periods too) and the error integral it offers the client.
#[derive(Debug, Clone)]
pub struct External {
    pub kind: ActionKind,
    pub action: Vector4<f64>,
    pub integral: ErrorIntegral,
}

impl External {
    pub fn new(settings: &ExternalSettings) -> Self {
        Self {
            kind: settings.action,
            action: Vector4::zeros(),
            integral: ErrorIntegral,
        }
    }

    /// τ_η,d of this step (zero unless the action is a force).
    pub fn force_inertial(&self) -> Vector4<f64> {
        match self.kind {
            ActionKind::Force => self.action,
            ActionKind::Thrust | ActionKind::Voltage => Vector4::zeros(),
        }
    }

    /// The thrusters' command: a force goes through (21)-(22) like any controller's, thrusts and
    /// voltages straight to the thrusters like an open-loop schedule's.
    pub fn command(
        &self,
        thrusters: &Thrusters,
        transform: ForceTransform,
        attitude: &Attitude,
    ) -> ThrustCommand {
        match self.kind {
            ActionKind::Force => {
                thrusters.command(&body_force_4dof(transform, attitude, &self.action))
            }
            ActionKind::Thrust => thrust_command(thrusters, &self.action),
            ActionKind::Voltage => voltage_command(thrusters, &self.action),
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
        ACTION_LEN
    }

    fn state_derivative(&self, input: &ControlInput, _state: &[f64], derivative: &mut [f64]) {
        for i in 0..ACTION_LEN {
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
            check_action(kind, &[1.0, 2.0, 3.0, 4.0]).unwrap(),
            Vector4::new(1.0, 2.0, 3.0, 4.0)
        );
        let short = check_action(kind, &[1.0, 2.0]).unwrap_err();
        assert!(short.to_string().contains("4 values"), "{short}");
        assert!(short.to_string().contains("thrust_1"), "{short}");
        let nan = check_action(kind, &[1.0, f64::NAN, 3.0, 4.0]).unwrap_err();
        assert_eq!(
            nan,
            ActionError::NotFinite {
                index: 1,
                name: "thrust_2"
            }
        );
        assert!(check_action(kind, &[1.0, 2.0, 3.0, f64::INFINITY]).is_err());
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
