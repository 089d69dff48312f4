//! The time series of a run, column by column.

use std::fmt::Write as _;

use crate::experiment::channels::{Channel, ChannelSet};
use crate::experiment::scenario::Scenario;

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

/// Column names of every trace of the standard channel set, in order
/// ([`ChannelSet::standard`]; a run's own set is [`ChannelSet::for_scenario`]).
pub fn trace_columns() -> Vec<String> {
    ChannelSet::standard().names()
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
    fn the_constant_list_of_derived_channels_is_the_tables() {
        assert_eq!(ChannelSet::standard().derived_names(), DERIVED_CHANNELS);
    }

    /// What the worker once checked on every run before storing a trace without its derived
    /// channels: every controller, both variants, both force transforms, across the pickup.
    #[test]
    fn derived_channels_rebuild_every_preset_bit_for_bit() {
        use crate::experiment::presets::{PAPER_CONTROLLERS, PICKUP_TIME_S, VARIANTS, preset};
        use crate::experiment::scenario::ForceTransform;
        let controllers = PAPER_CONTROLLERS.iter().chain(&["open_loop"]);
        for (controller, variant) in controllers.flat_map(|c| VARIANTS.iter().map(move |v| (c, v)))
        {
            for transform in [ForceTransform::Transpose, ForceTransform::Inverse] {
                let mut scenario = preset("paper", Some(controller), Some(variant)).unwrap();
                scenario.simulation.duration_s = PICKUP_TIME_S + 3.0;
                scenario.control.force_transform = transform;
                let full = crate::run(&scenario).unwrap().trace;
                let set = ChannelSet::for_scenario(&scenario);
                let mut stripped = full.clone();
                for name in set.derived_names() {
                    let i = stripped.columns.iter().position(|c| *c == name).unwrap();
                    stripped.columns.remove(i);
                    stripped.data.remove(i);
                }
                derive_channels(&scenario, &mut stripped).unwrap();
                assert_eq!(stripped.columns, full.columns);
                for (name, (a, b)) in full
                    .columns
                    .iter()
                    .zip(full.data.iter().zip(&stripped.data))
                {
                    let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "{controller}/{variant}/{transform:?}: {name} differs");
                }
            }
        }
    }

    #[test]
    fn a_missing_source_is_named() {
        let scenario = crate::experiment::presets::preset("paper", None, None).unwrap();
        let mut trace = Trace::new(vec!["t".into(), "x".into()], 1);
        trace.push(&[0.0, 1.0]);
        let error = derive_channels(&scenario, &mut trace).unwrap_err();
        assert_eq!(error.channel, "error_x");
        assert_eq!(error.source_channel, "x_ref");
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

/// The derived channels of the standard set ([`ChannelSet::derived_names`]), as a constant for
/// callers that list them; `the_constant_list_of_derived_channels_is_the_tables` keeps it equal
/// to the table. They are the costly ones to compress for chattering controllers (sliding mode
/// changes them every sample); see [`Derivation`] for how each is rebuilt.
///
/// [`Derivation`]: crate::experiment::channels::Derivation
pub const DERIVED_CHANNELS: [&str; 12] = [
    "error_x",
    "error_y",
    "error_z",
    "error_psi",
    "desired_thrust_1",
    "desired_thrust_2",
    "desired_thrust_3",
    "desired_thrust_4",
    "thrust_1",
    "thrust_2",
    "thrust_3",
    "thrust_4",
];

/// A channel [`derive_channels`] cannot rebuild: one of its sources is missing.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot derive {channel}: the trace has no {source_channel}")]
pub struct MissingChannel {
    pub channel: String,
    pub source_channel: String,
}

/// The channels a derived channel of the standard set is computed from (empty for a recorded one).
pub fn derivation_sources(channel: &str) -> Vec<String> {
    ChannelSet::standard().sources(channel)
}

/// Add to `trace` every derived channel of the scenario's [`ChannelSet`] it lacks, computed from
/// its other channels exactly as the simulation computed them (same operations, so the same bits),
/// and put the columns back in the order of the set.
pub fn derive_channels(scenario: &Scenario, trace: &mut Trace) -> Result<(), MissingChannel> {
    let set = ChannelSet::for_scenario(scenario);
    let missing: Vec<&Channel> = set
        .derived()
        .filter(|c| trace.column(&c.name).is_none())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let rows = trace.len();
    let mut derived = Vec::with_capacity(missing.len());
    for channel in missing {
        let mut column = |name: &str| {
            trace.column(name).ok_or_else(|| MissingChannel {
                channel: channel.name.clone(),
                source_channel: name.to_string(),
            })
        };
        let values = set
            .derive(channel, scenario, rows, &mut column)?
            .expect("a derived channel");
        derived.push((channel.name.clone(), values));
    }
    for (name, values) in derived {
        trace.columns.push(name);
        trace.data.push(values);
    }
    let mut pairs: Vec<(String, Vec<f64>)> = std::mem::take(&mut trace.columns)
        .into_iter()
        .zip(std::mem::take(&mut trace.data))
        .collect();
    pairs.sort_by_key(|(name, _)| set.position(name).unwrap_or(usize::MAX));
    (trace.columns, trace.data) = pairs.into_iter().unzip();
    Ok(())
}
