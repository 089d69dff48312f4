//! Open loop: thruster voltages given, no feedback (physics checks, identification experiments).
//!
//! The command bypasses the controller and the force transform of Figure 3: the voltages go
//! straight to the saturation and the thrusters' forward fit, eq. (19). Schedules of voltage or
//! thrust over time belong here too.

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::control::schedule::{Schedule, ScheduledSignal};
use crate::error::{SpecError, check};
use crate::plant::thrusters::{ThrustCommand, Thrusters};

/// Constant voltages, the scenario's `{"type": "open_loop", "voltages": [...]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenLoopSettings {
    /// Voltage of each thruster (V), before saturation and dead-band.
    pub voltages: [f64; 4],
    /// A time profile replacing the constant voltages; `null`: the constant `voltages`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schedule: Option<Schedule>,
}

impl OpenLoopSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        check::all_finite("voltages", &self.voltages)?;
        match &self.schedule {
            Some(schedule) => schedule.validate().map_err(|e| e.within("schedule")),
            None => Ok(()),
        }
    }
}

/// The open-loop actuation of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenLoop {
    voltages: Vector4<f64>,
    schedule: Option<Schedule>,
}

impl OpenLoop {
    pub fn new(settings: &OpenLoopSettings) -> Self {
        Self {
            voltages: Vector4::from(settings.voltages),
            schedule: settings.schedule.clone(),
        }
    }

    /// The thrusters' command at `time`: the constant voltages, or the schedule's voltages or
    /// thrusts.
    pub fn command_at(&self, thrusters: &Thrusters, time: f64) -> ThrustCommand {
        match &self.schedule {
            None => self.command(thrusters),
            Some(s) => match s.signal {
                ScheduledSignal::Voltage => voltage_command(thrusters, &s.at(time)),
                ScheduledSignal::Thrust => thrust_command(thrusters, &s.at(time)),
            },
        }
    }

    /// The thrusters' command: the voltages saturated at the limit, and the thrust f(V) of
    /// eq. (19) with its dead-band, which is also the "desired" thrust (there is no τ to allocate).
    pub fn command(&self, thrusters: &Thrusters) -> ThrustCommand {
        voltage_command(thrusters, &self.voltages)
    }
}

pub(crate) fn voltage_command(thrusters: &Thrusters, voltages: &Vector4<f64>) -> ThrustCommand {
    {
        let limit = thrusters.params.voltage_limit_v;
        let voltage = voltages.map(|v| v.clamp(-limit, limit));
        let thrust = Vector4::from_fn(|i, _| thrusters.thrust_at(i, voltage[i]));
        ThrustCommand {
            desired_thrust: thrust,
            voltage,
            thrust,
            saturated: std::array::from_fn(|i| voltage[i].abs() >= limit),
        }
    }
}

/// Scheduled thrusts clipped to what ±voltage_limit_v gives; the voltage logged is the inverse fit's.
pub(crate) fn thrust_command(thrusters: &Thrusters, values: &Vector4<f64>) -> ThrustCommand {
    let limit = thrusters.params.voltage_limit_v;
    let thrust = Vector4::from_fn(|i, _| {
        let (lo, hi) = (
            thrusters.thrust_at(i, -limit),
            thrusters.thrust_at(i, limit),
        );
        values[i].clamp(lo, hi)
    });
    ThrustCommand {
        desired_thrust: *values,
        voltage: Vector4::from_fn(|i, _| thrusters.voltage_for(i, thrust[i]).clamp(-limit, limit)),
        thrust,
        saturated: std::array::from_fn(|i| thrust[i] != values[i]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::thrusters::ThrusterParams;

    #[test]
    fn voltages_saturate_at_the_limit_and_map_through_the_forward_fit() {
        let thrusters = Thrusters::new(&ThrusterParams::kaxan());
        let limit = thrusters.params.voltage_limit_v;
        let open_loop = OpenLoop::new(&OpenLoopSettings {
            voltages: [2.0 * limit, -2.0 * limit, 0.5 * limit, 0.0],
            schedule: None,
        });
        let command = open_loop.command(&thrusters);
        assert_eq!(command.voltage[0], limit);
        assert_eq!(command.voltage[1], -limit);
        assert_eq!(command.voltage[2], 0.5 * limit);
        assert_eq!(command.saturated, [true, true, false, false]);
        for i in 0..4 {
            assert_eq!(
                command.thrust[i],
                thrusters.thrust_at(i, command.voltage[i])
            );
        }
        assert_eq!(command.desired_thrust, command.thrust);
    }

    #[test]
    fn a_non_finite_voltage_is_rejected_by_name() {
        let settings = OpenLoopSettings {
            voltages: [0.0, f64::NAN, 0.0, 0.0],
            schedule: None,
        };
        assert!(
            settings
                .validate()
                .unwrap_err()
                .field
                .starts_with("voltages")
        );
    }
}
