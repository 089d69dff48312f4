//! Open loop: thruster voltages given, no feedback (physics checks, identification experiments).
//!
//! The command bypasses the controller and the force transform of Figure 3: the voltages go
//! straight to the saturation and the thrusters' forward fit, eq. (19). Schedules of voltage or
//! thrust over time belong here too.

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::control::schedule::{Schedule, ScheduledSignal};
use crate::error::{SpecError, check};
use crate::plant::thrusters::{MAX_THRUSTERS, ThrustCommand, ThrustVector, Thrusters};

/// Constant voltages, the scenario's `{"type": "open_loop", "voltages": [...]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenLoopSettings {
    /// Input of each thruster (V, or a force curve's normalised input), before saturation and
    /// dead-band; one per thruster.
    pub voltages: Vec<f64>,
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
    voltages: ThrustVector,
    schedule: Option<Schedule>,
}

impl OpenLoop {
    pub fn new(settings: &OpenLoopSettings) -> Self {
        Self {
            voltages: ThrustVector::from_fn(|i, _| {
                settings.voltages.get(i).copied().unwrap_or(0.0)
            }),
            schedule: settings.schedule.clone(),
        }
    }

    /// The thrusters' command at `time`: the constant voltages, or the schedule's voltages or
    /// thrusts.
    pub fn command_at(&self, thrusters: &Thrusters, time: f64) -> ThrustCommand {
        match &self.schedule {
            None => self.command(thrusters),
            Some(s) => match s.signal {
                ScheduledSignal::Voltage => voltage_command(thrusters, &pad(&s.at(time))),
                ScheduledSignal::Thrust => thrust_command(thrusters, &pad(&s.at(time))),
            },
        }
    }

    /// The thrusters' command: the voltages saturated at the limit, and the thrust f(V) of
    /// eq. (19) with its dead-band, which is also the "desired" thrust (there is no τ to allocate).
    pub fn command(&self, thrusters: &Thrusters) -> ThrustCommand {
        voltage_command(thrusters, &self.voltages)
    }
}

/// A schedule's four values (the Kaxan's thrusters), the others 0.
fn pad(values: &Vector4<f64>) -> ThrustVector {
    ThrustVector::from_fn(|i, _| if i < 4 { values[i] } else { 0.0 })
}

pub(crate) fn voltage_command(thrusters: &Thrusters, voltages: &ThrustVector) -> ThrustCommand {
    let n = thrusters.count();
    let limit = thrusters.params.voltage_limit_v;
    let voltage = ThrustVector::from_fn(|i, _| {
        if i < n {
            voltages[i].clamp(-limit, limit)
        } else {
            0.0
        }
    });
    let thrust = ThrustVector::from_fn(|i, _| {
        if i < n {
            thrusters.thrust_at(i, voltage[i])
        } else {
            0.0
        }
    });
    let saturated: [bool; MAX_THRUSTERS] = std::array::from_fn(|i| voltage[i].abs() >= limit);
    ThrustCommand {
        desired_thrust: thrust,
        voltage,
        thrust,
        saturated,
    }
}

/// Scheduled thrusts clipped to what ±voltage_limit_v gives; the voltage logged is the inverse fit's.
pub(crate) fn thrust_command(thrusters: &Thrusters, values: &ThrustVector) -> ThrustCommand {
    let n = thrusters.count();
    let limit = thrusters.params.voltage_limit_v;
    let thrust = ThrustVector::from_fn(|i, _| {
        if i >= n {
            return 0.0;
        }
        let (lo, hi) = (
            thrusters.thrust_at(i, -limit),
            thrusters.thrust_at(i, limit),
        );
        values[i].clamp(lo, hi)
    });
    ThrustCommand {
        desired_thrust: *values,
        voltage: ThrustVector::from_fn(|i, _| {
            if i < n {
                thrusters.voltage_for(i, thrust[i]).clamp(-limit, limit)
            } else {
                0.0
            }
        }),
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
            voltages: vec![2.0 * limit, -2.0 * limit, 0.5 * limit, 0.0],
            schedule: None,
        });
        let command = open_loop.command(&thrusters);
        assert_eq!(command.voltage[0], limit);
        assert_eq!(command.voltage[1], -limit);
        assert_eq!(command.voltage[2], 0.5 * limit);
        assert_eq!(command.saturated[..4], [true, true, false, false]);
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
            voltages: vec![0.0, f64::NAN, 0.0, 0.0],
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
