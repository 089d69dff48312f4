//! Open-loop time profiles: piecewise-constant or piecewise-linear voltage or thrust schedules per
//! thruster, for identification and step-response studies (the paper's open loop only holds
//! constant voltages).

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};

/// Most breakpoints in one schedule.
pub const MAX_SCHEDULE_POINTS: usize = 10_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScheduledSignal {
    /// Thruster voltages (V), saturated and dead-banded as any command.
    Voltage,
    /// Thruster thrusts (N), clipped to what ±voltage_limit_v gives.
    Thrust,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Each point's values hold until the next point.
    PiecewiseConstant,
    /// Values interpolate linearly between points.
    PiecewiseLinear,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulePoint {
    pub time_s: f64,
    pub values: [f64; 4],
}

/// `controller.schedule` of an open-loop controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    pub signal: ScheduledSignal,
    pub interpolation: Interpolation,
    /// Breakpoints in increasing time; before the first the first's values apply, after the last
    /// the last's.
    pub points: Vec<SchedulePoint>,
}

impl Schedule {
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.points.is_empty() || self.points.len() > MAX_SCHEDULE_POINTS {
            return Err(SpecError::new(
                "points",
                format!("must have 1 to {MAX_SCHEDULE_POINTS} points"),
            ));
        }
        let mut last = f64::NEG_INFINITY;
        for (i, p) in self.points.iter().enumerate() {
            check::finite(&format!("points[{i}].time_s"), p.time_s)?;
            check::all_finite(&format!("points[{i}].values"), &p.values)?;
            if !(p.time_s > last) {
                return Err(SpecError::new(
                    format!("points[{i}].time_s"),
                    "times must increase strictly",
                ));
            }
            last = p.time_s;
        }
        Ok(())
    }

    /// The scheduled values at `time`.
    pub fn at(&self, time: f64) -> Vector4<f64> {
        let p = &self.points;
        let after = p.partition_point(|q| q.time_s <= time);
        if after == 0 {
            return Vector4::from(p[0].values);
        }
        let before = &p[after - 1];
        match (self.interpolation, p.get(after)) {
            (Interpolation::PiecewiseLinear, Some(next)) => {
                let s = (time - before.time_s) / (next.time_s - before.time_s);
                Vector4::from_fn(|i, _| before.values[i] + s * (next.values[i] - before.values[i]))
            }
            _ => Vector4::from(before.values),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(interpolation: Interpolation) -> Schedule {
        Schedule {
            signal: ScheduledSignal::Voltage,
            interpolation,
            points: vec![
                SchedulePoint {
                    time_s: 1.0,
                    values: [1.0, 0.0, 0.0, 0.0],
                },
                SchedulePoint {
                    time_s: 3.0,
                    values: [3.0, 0.0, 0.0, -2.0],
                },
            ],
        }
    }

    #[test]
    fn constant_holds_and_linear_interpolates() {
        let c = schedule(Interpolation::PiecewiseConstant);
        assert_eq!(c.at(0.0)[0], 1.0);
        assert_eq!(c.at(2.9)[0], 1.0);
        assert_eq!(c.at(3.0)[3], -2.0);
        let l = schedule(Interpolation::PiecewiseLinear);
        assert_eq!(l.at(2.0)[0], 2.0);
        assert_eq!(l.at(2.5)[3], -1.5);
        assert_eq!(l.at(9.0)[0], 3.0);
    }

    #[test]
    fn unordered_times_are_named() {
        let mut s = schedule(Interpolation::PiecewiseLinear);
        s.points[1].time_s = 1.0;
        assert_eq!(s.validate().unwrap_err().field, "points[1].time_s");
        s.points.clear();
        assert_eq!(s.validate().unwrap_err().field, "points");
    }
}
