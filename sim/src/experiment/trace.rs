//! The time series of a run, column by column.

use std::fmt::Write as _;

/// Columns of equal length; `t` first. Column-major so a store can compress each channel alone.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trace {
    pub columns: Vec<String>,
    pub data: Vec<Vec<f64>>,
}

/// A named time series reported by a controller (e.g. an identified parameter).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    pub name: String,
    pub time: Vec<f64>,
    pub values: Vec<f64>,
}

/// Column names of every trace, in order.
pub fn trace_columns() -> Vec<String> {
    let mut c: Vec<String> = [
        "t", "x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    const DOF: [&str; 4] = ["x", "y", "z", "psi"];
    c.extend(DOF.iter().map(|d| format!("{d}_ref")));
    c.extend(DOF.iter().map(|d| format!("{d}_ref_dot")));
    c.extend(DOF.iter().map(|d| format!("error_{d}")));
    c.extend(
        ["tau_x", "tau_y", "tau_z", "tau_n"]
            .iter()
            .map(|s| s.to_string()),
    );
    for name in ["desired_thrust", "thrust", "voltage"] {
        c.extend((1..=4).map(|i| format!("{name}_{i}")));
    }
    c.push("payload_attached".into());
    c
}

impl Trace {
    pub fn new(columns: Vec<String>, capacity: usize) -> Self {
        let data = columns
            .iter()
            .map(|_| Vec::with_capacity(capacity))
            .collect();
        Self { columns, data }
    }

    /// Append one row; `row` has one value per column.
    pub fn push(&mut self, row: &[f64]) {
        debug_assert_eq!(row.len(), self.data.len());
        for (column, value) in self.data.iter_mut().zip(row) {
            column.push(*value);
        }
    }

    pub fn len(&self) -> usize {
        self.data.first().map_or(0, Vec::len)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn column(&self, name: &str) -> Option<&[f64]> {
        self.columns
            .iter()
            .position(|c| c == name)
            .map(|i| self.data[i].as_slice())
    }

    /// CSV with a header row; full f64 precision (shortest round-trip form).
    pub fn to_csv(&self) -> String {
        let mut out = String::with_capacity(self.len() * self.columns.len() * 12);
        out.push_str(&self.columns.join(","));
        out.push('\n');
        for row in 0..self.len() {
            for (i, column) in self.data.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                let _ = write!(out, "{}", column[row]);
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trace_has_the_required_columns() {
        let c = trace_columns();
        for name in [
            "t",
            "x",
            "psi",
            "r",
            "x_ref",
            "psi_ref_dot",
            "thrust_1",
            "thrust_4",
            "voltage_4",
            "payload_attached",
        ] {
            assert!(c.iter().any(|n| n == name), "{name}");
        }
        assert_eq!(c[0], "t");
    }

    #[test]
    fn csv_round_trips_numbers_exactly() {
        let mut t = Trace::new(vec!["t".into(), "x".into()], 2);
        t.push(&[0.1, 1.0 / 3.0]);
        let csv = t.to_csv();
        let value: f64 = csv
            .lines()
            .nth(1)
            .unwrap()
            .split(',')
            .nth(1)
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(value, 1.0 / 3.0);
    }
}

/// Channels that are functions of other channels of the same row (and of the scenario): a store
/// may leave them out and rebuild them bit for bit with [`derive_channels`]. They are the costly
/// ones to compress for chattering controllers (sliding mode changes them every sample).
///
/// - `error_{x,y,z}` = `{x,y,z}_ref` − `{x,y,z}`, `error_psi` = wrap(`psi_ref` − `psi`), eq. (20a);
/// - `thrust_i` = f(`voltage_i`), eq. (19) with the dead-band;
/// - `desired_thrust_i` = T₄⁻¹·τ_d(`phi`, `theta`, `psi`, `tau_*`), eqs. (21)-(22); for open loop,
///   where there is no τ, the applied thrust.
pub const DERIVED_CHANNELS: [&str; 12] = [
    "error_x",
    "error_y",
    "error_z",
    "error_psi",
    "thrust_1",
    "thrust_2",
    "thrust_3",
    "thrust_4",
    "desired_thrust_1",
    "desired_thrust_2",
    "desired_thrust_3",
    "desired_thrust_4",
];

/// A channel [`derive_channels`] cannot rebuild: one of its sources is missing.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot derive {channel}: the trace has no {source_channel}")]
pub struct MissingChannel {
    pub channel: String,
    pub source_channel: String,
}

/// The channels a derived channel is computed from (empty for a stored one).
pub fn derivation_sources(channel: &str) -> Vec<String> {
    let dof = |d: &str| vec![format!("{d}_ref"), d.to_string()];
    match channel {
        "error_x" => dof("x"),
        "error_y" => dof("y"),
        "error_z" => dof("z"),
        "error_psi" => dof("psi"),
        c if c.starts_with("thrust_") => vec![c.replacen("thrust", "voltage", 1)],
        c if c.starts_with("desired_thrust_") => [
            "phi",
            "theta",
            "psi",
            "tau_x",
            "tau_y",
            "tau_z",
            "tau_n",
            "voltage_1",
            "voltage_2",
            "voltage_3",
            "voltage_4",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        _ => Vec::new(),
    }
}

/// Add to `trace` every channel of [`DERIVED_CHANNELS`] it lacks, computed from its other channels
/// exactly as the simulation computed them (same operations, so the same bits), and put the
/// columns back in the order of [`trace_columns`].
pub fn derive_channels(
    scenario: &crate::Scenario,
    trace: &mut Trace,
) -> Result<(), MissingChannel> {
    use crate::experiment::scenario::ControllerSpec;
    use crate::experiment::simulation::body_force_4dof;
    use crate::plant::dynamics::Attitude;
    use crate::plant::thrusters::Thrusters;
    use nalgebra::{Vector4, Vector6};

    let missing: Vec<&str> = DERIVED_CHANNELS
        .iter()
        .copied()
        .filter(|c| trace.column(c).is_none())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let source = |trace: &Trace, channel: &str, name: &str| -> Result<Vec<f64>, MissingChannel> {
        trace
            .column(name)
            .map(<[f64]>::to_vec)
            .ok_or_else(|| MissingChannel {
                channel: channel.to_string(),
                source_channel: name.to_string(),
            })
    };
    let thrusters = Thrusters::new(&scenario.vehicle.thrusters);
    let open_loop = matches!(scenario.controller, ControllerSpec::OpenLoop(_));
    let rows = trace.len();
    for channel in missing {
        let values: Vec<f64> = if let Some(dof) = channel.strip_prefix("error_") {
            let (reference, actual) = (
                source(trace, channel, &format!("{dof}_ref"))?,
                source(trace, channel, dof)?,
            );
            let wrap = dof == "psi";
            (0..rows)
                .map(|r| {
                    let e = reference[r] - actual[r];
                    if wrap { crate::math::wrap_angle(e) } else { e }
                })
                .collect()
        } else if let Some(i) = channel.strip_prefix("desired_thrust_") {
            let i: usize = i.parse::<usize>().expect("listed channel") - 1;
            if open_loop {
                let v = source(trace, channel, &format!("voltage_{}", i + 1))?;
                v.iter().map(|v| thrusters.thrust_at(i, *v)).collect()
            } else {
                let names = ["phi", "theta", "psi", "tau_x", "tau_y", "tau_z", "tau_n"];
                let cols: Vec<Vec<f64>> = names
                    .iter()
                    .map(|n| source(trace, channel, n))
                    .collect::<Result<_, _>>()?;
                (0..rows)
                    .map(|r| {
                        let pose = Vector6::new(0.0, 0.0, 0.0, cols[0][r], cols[1][r], cols[2][r]);
                        let force = Vector4::new(cols[3][r], cols[4][r], cols[5][r], cols[6][r]);
                        let body = body_force_4dof(
                            scenario.control.force_transform,
                            &Attitude::new(&pose),
                            &force,
                        );
                        thrusters.allocate(&body)[i]
                    })
                    .collect()
            }
        } else {
            let i: usize = channel
                .strip_prefix("thrust_")
                .and_then(|i| i.parse().ok())
                .expect("listed channel");
            let v = source(trace, channel, &format!("voltage_{i}"))?;
            v.iter().map(|v| thrusters.thrust_at(i - 1, *v)).collect()
        };
        trace.columns.push(channel.to_string());
        trace.data.push(values);
    }
    let order = trace_columns();
    let mut pairs: Vec<(String, Vec<f64>)> = std::mem::take(&mut trace.columns)
        .into_iter()
        .zip(std::mem::take(&mut trace.data))
        .collect();
    pairs.sort_by_key(|(name, _)| order.iter().position(|o| o == name).unwrap_or(usize::MAX));
    (trace.columns, trace.data) = pairs.into_iter().unzip();
    Ok(())
}
