//! The channels of a trace in one table: name, unit, and how each is produced.
//!
//! Recording (the simulation's row), derivation (the channels a store may leave out and rebuild),
//! the CSV header and the figures' units all read [`CHANNEL_TABLE`]. A new channel is one entry
//! there. A group present only in some runs (an estimator's columns) is an entry with its own
//! [`Presence`]; a group with one member per thruster is [`Members::PerThruster`]; [`ChannelSet`]
//! expands the table for one run's [`RunShape`].

use nalgebra::Vector4;

use crate::control::external::ActionKind;
use crate::control::schedule::ScheduledSignal;
use crate::control::{ForceTransform, body_force_4dof};
use crate::experiment::scenario::{AllocationSpec, ControllerSpec, Scenario};
use crate::math::wrap_angle;
use crate::plant::dynamics::Attitude;
use crate::plant::thrusters::{MAX_THRUSTERS, THRUSTERS, ThrustCommand, ThrustVector, Thrusters};
use crate::reference::ReferenceSample;

/// What the loop writes into a channel at a logged sample: one component of one of its signals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// Simulated time (s).
    Time,
    /// The plant state [η ν], eq. (1): pose then body velocity.
    State,
    /// The reference η_t over {x, y, z, ψ}.
    ReferencePosition,
    /// Its derivative η̇_t.
    ReferenceVelocity,
    /// The tracking error η̃ over {x, y, z, ψ}, eq. (20a).
    TrackingError,
    /// The controller's inertial force τ_η,d over {X, Y, Z, N}.
    ForceInertial,
    /// Desired thrust per thruster f_t,d, eq. (22).
    DesiredThrust,
    /// Thrust the plant receives, eq. (19).
    Thrust,
    /// Thruster voltage after the inverse fit and saturation.
    Voltage,
    /// How many payloads the vehicle holds.
    PayloadsHeld,
    /// The estimator's state estimate x̂ = [η̂ ν̂].
    Estimate,
    /// Roll and pitch errors 0 − φ, 0 − θ when all six DOFs are controlled.
    RollPitchError,
    /// The roll/pitch hold's [K_η, M_η].
    RollPitchForce,
}

/// How a channel is rebuilt from the other channels of its row (and the scenario), bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Derivation {
    /// `error_d` = `d_ref` − `d` (the yaw error wrapped), eq. (20a).
    TrackingError,
    /// `thrust_i` = f(`voltage_i`), eq. (19) with the dead-band.
    Thrust,
    /// `desired_thrust_i` = T₄⁻¹·τ_d(`phi`, `theta`, `psi`, `tau_*`), eqs. (21)-(22); for open loop,
    /// where there is no τ, the applied thrust f(`voltage_i`).
    DesiredThrust,
}

/// How a channel comes to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Production {
    /// Recorded from the loop, and only so.
    Recorded,
    /// Recorded from the loop, and a function of other channels: a store may leave it out and
    /// rebuild it with [`Derivation`].
    Derived(Derivation),
}

/// The column names of a table entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Members {
    /// These names, reading components `first`, `first + 1`, ...
    Named(&'static [&'static str]),
    /// `{prefix}_1` … `{prefix}_n`, one per thruster of the run.
    PerThruster(&'static str),
}

/// When an entry's channels are in a run's trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Presence {
    /// In every trace.
    Always,
    /// When an estimator runs.
    WithEstimator,
    /// When the thrust channels are functions of the voltages (instant thrusters, no thrust schedule).
    ThrustFromVoltage,
    /// Otherwise: the applied thrust is a plant state or a schedule, recorded as is.
    ThrustRecorded,
    /// Desired thrust is T₄⁻¹·τ_d of the logged τ (the paper's direct allocation, instant thrusters).
    DesiredFromForce,
    /// Otherwise (a pseudo-inverse or QP allocation, thruster dynamics): recorded as is.
    DesiredRecorded,
    /// The thrusters take a voltage (the Kaxan's fits): `voltage_k`.
    VoltageInput,
    /// The thrusters take a normalised input (a force curve): `input_k`.
    NormalisedInput,
    /// All six DOFs are controlled: roll and pitch errors and forces.
    AllDofs,
}

/// What a run's trace holds besides the fixed channels: the size of its channel groups.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunShape {
    pub thrusters: usize,
    /// An estimator runs: the `<state>_est` channels are present.
    pub estimator: bool,
    /// `thrust_*` and `desired_thrust_*` are functions of the voltages (derivable).
    pub thrust_from_voltage: bool,
    /// The allocation is the paper's T₄⁻¹ (so `desired_thrust_*` derives from `tau_*`).
    pub direct_allocation: bool,
    /// The thrusters' input is a normalised command (`input_k`), not a voltage.
    pub normalised_input: bool,
    /// Roll and pitch are controlled: `error_phi`, `error_theta`, `tau_k`, `tau_m`.
    pub all_dofs: bool,
}

impl Default for RunShape {
    /// The Kaxan of the paper.
    fn default() -> Self {
        Self {
            thrusters: THRUSTERS,
            estimator: false,
            thrust_from_voltage: true,
            direct_allocation: true,
            normalised_input: false,
            all_dofs: false,
        }
    }
}

impl RunShape {
    pub fn of(scenario: &Scenario) -> Self {
        let thrust_schedule = matches!(&scenario.controller, ControllerSpec::OpenLoop(s)
            if s.schedule.as_ref().is_some_and(|s| s.signal == ScheduledSignal::Thrust))
            || matches!(&scenario.controller, ControllerSpec::External(s) if s.action == ActionKind::Thrust);
        let thrusters = &scenario.vehicle.thrusters;
        let control = &scenario.control;
        let square = thrusters.count() == THRUSTERS && control.dofs.is_paper();
        Self {
            thrusters: thrusters.count(),
            estimator: !scenario.estimator.is_none(),
            thrust_from_voltage: thrusters.dynamics.is_none() && !thrust_schedule,
            direct_allocation: square
                && matches!(
                    control.allocation,
                    AllocationSpec::Auto | AllocationSpec::Direct
                ),
            normalised_input: thrusters.normalised_input(),
            all_dofs: !control.dofs.is_paper(),
        }
    }
}

impl Presence {
    fn holds(self, shape: &RunShape) -> bool {
        match self {
            Presence::Always => true,
            Presence::WithEstimator => shape.estimator,
            Presence::ThrustFromVoltage => shape.thrust_from_voltage,
            Presence::ThrustRecorded => !shape.thrust_from_voltage,
            Presence::DesiredFromForce => shape.thrust_from_voltage && shape.direct_allocation,
            Presence::DesiredRecorded => !(shape.thrust_from_voltage && shape.direct_allocation),
            Presence::VoltageInput => !shape.normalised_input,
            Presence::NormalisedInput => shape.normalised_input,
            Presence::AllDofs => shape.all_dofs,
        }
    }
}

/// One entry of the channel table: a channel or a family of them of one unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelGroup {
    pub members: Members,
    pub unit: &'static str,
    pub signal: Signal,
    /// The component of `signal` the first member reads; the next members read the next ones.
    pub first: usize,
    pub production: Production,
    pub presence: Presence,
}

const fn group(
    members: Members,
    unit: &'static str,
    signal: Signal,
    first: usize,
    production: Production,
) -> ChannelGroup {
    ChannelGroup {
        members,
        unit,
        signal,
        first,
        production,
        presence: Presence::Always,
    }
}

const fn present(group: ChannelGroup, presence: Presence) -> ChannelGroup {
    ChannelGroup { presence, ..group }
}

use Members::{Named, PerThruster};
use Production::{Derived, Recorded};

/// Every channel a trace may hold, in column order.
pub const CHANNEL_TABLE: &[ChannelGroup] = &[
    group(Named(&["t"]), "s", Signal::Time, 0, Recorded),
    group(Named(&["x", "y", "z"]), "m", Signal::State, 0, Recorded),
    group(
        Named(&["phi", "theta", "psi"]),
        "rad",
        Signal::State,
        3,
        Recorded,
    ),
    group(Named(&["u", "v", "w"]), "m/s", Signal::State, 6, Recorded),
    group(Named(&["p", "q", "r"]), "rad/s", Signal::State, 9, Recorded),
    group(
        Named(&["x_ref", "y_ref", "z_ref"]),
        "m",
        Signal::ReferencePosition,
        0,
        Recorded,
    ),
    group(
        Named(&["psi_ref"]),
        "rad",
        Signal::ReferencePosition,
        3,
        Recorded,
    ),
    group(
        Named(&["x_ref_dot", "y_ref_dot", "z_ref_dot"]),
        "m/s",
        Signal::ReferenceVelocity,
        0,
        Recorded,
    ),
    group(
        Named(&["psi_ref_dot"]),
        "rad/s",
        Signal::ReferenceVelocity,
        3,
        Recorded,
    ),
    group(
        Named(&["error_x", "error_y", "error_z"]),
        "m",
        Signal::TrackingError,
        0,
        Derived(Derivation::TrackingError),
    ),
    group(
        Named(&["error_psi"]),
        "rad",
        Signal::TrackingError,
        3,
        Derived(Derivation::TrackingError),
    ),
    group(
        Named(&["tau_x", "tau_y", "tau_z"]),
        "N",
        Signal::ForceInertial,
        0,
        Recorded,
    ),
    group(Named(&["tau_n"]), "N·m", Signal::ForceInertial, 3, Recorded),
    present(
        group(
            PerThruster("desired_thrust"),
            "N",
            Signal::DesiredThrust,
            0,
            Derived(Derivation::DesiredThrust),
        ),
        Presence::DesiredFromForce,
    ),
    present(
        group(
            PerThruster("desired_thrust"),
            "N",
            Signal::DesiredThrust,
            0,
            Recorded,
        ),
        Presence::DesiredRecorded,
    ),
    present(
        group(
            PerThruster("thrust"),
            "N",
            Signal::Thrust,
            0,
            Derived(Derivation::Thrust),
        ),
        Presence::ThrustFromVoltage,
    ),
    present(
        group(PerThruster("thrust"), "N", Signal::Thrust, 0, Recorded),
        Presence::ThrustRecorded,
    ),
    present(
        group(PerThruster("voltage"), "V", Signal::Voltage, 0, Recorded),
        Presence::VoltageInput,
    ),
    present(
        group(PerThruster("input"), "1", Signal::Voltage, 0, Recorded),
        Presence::NormalisedInput,
    ),
    group(
        Named(&["payload_attached"]),
        "count",
        Signal::PayloadsHeld,
        0,
        Recorded,
    ),
    present(
        group(
            Named(&["x_est", "y_est", "z_est"]),
            "m",
            Signal::Estimate,
            0,
            Recorded,
        ),
        Presence::WithEstimator,
    ),
    present(
        group(
            Named(&["phi_est", "theta_est", "psi_est"]),
            "rad",
            Signal::Estimate,
            3,
            Recorded,
        ),
        Presence::WithEstimator,
    ),
    present(
        group(
            Named(&["u_est", "v_est", "w_est"]),
            "m/s",
            Signal::Estimate,
            6,
            Recorded,
        ),
        Presence::WithEstimator,
    ),
    present(
        group(
            Named(&["p_est", "q_est", "r_est"]),
            "rad/s",
            Signal::Estimate,
            9,
            Recorded,
        ),
        Presence::WithEstimator,
    ),
    present(
        group(
            Named(&["error_phi", "error_theta"]),
            "rad",
            Signal::RollPitchError,
            0,
            Recorded,
        ),
        Presence::AllDofs,
    ),
    present(
        group(
            Named(&["tau_k", "tau_m"]),
            "N·m",
            Signal::RollPitchForce,
            0,
            Recorded,
        ),
        Presence::AllDofs,
    ),
];

/// One column of a run's trace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    pub name: String,
    pub unit: &'static str,
    pub signal: Signal,
    /// Which component of `signal` it reads.
    pub component: usize,
    pub production: Production,
}

impl Channel {
    pub fn derivation(&self) -> Option<Derivation> {
        match self.production {
            Production::Recorded => None,
            Production::Derived(derivation) => Some(derivation),
        }
    }
}

/// The pose component η_i of each controlled DOF {x, y, z, ψ}.
const POSE_OF_DOF: [usize; 4] = [0, 1, 2, 5];

/// The values of the loop at one logged sample, which the channels read.
pub struct Sample<'a> {
    pub time: f64,
    /// Plant state [η ν].
    pub state: &'a [f64],
    pub reference: &'a ReferenceSample,
    pub error: &'a Vector4<f64>,
    pub force_inertial: &'a Vector4<f64>,
    /// The roll/pitch hold's [K_η, M_η].
    pub roll_pitch_force: &'a [f64; 2],
    /// Desired thrust and input of the command (its `thrust` is not read: see `thrust`).
    pub command: &'a ThrustCommand,
    /// What the motors gave: the command's thrust, or the thrust state under thruster dynamics.
    pub thrust: &'a ThrustVector,
    pub payloads_held: usize,
    /// The estimator's x̂, when one runs.
    pub estimate: Option<&'a [f64]>,
}

impl Signal {
    /// Where the signal's component 0 sits in a [`Frame`].
    const fn frame_offset(self) -> usize {
        match self {
            Signal::Time => 0,
            Signal::State => 1,
            Signal::ReferencePosition => 13,
            Signal::ReferenceVelocity => 17,
            Signal::TrackingError => 21,
            Signal::ForceInertial => 25,
            Signal::DesiredThrust => 29,
            Signal::Thrust => 29 + MAX_THRUSTERS,
            Signal::Voltage => 29 + 2 * MAX_THRUSTERS,
            Signal::PayloadsHeld => 29 + 3 * MAX_THRUSTERS,
            Signal::Estimate => 30 + 3 * MAX_THRUSTERS,
            Signal::RollPitchError => 42 + 3 * MAX_THRUSTERS,
            Signal::RollPitchForce => 44 + 3 * MAX_THRUSTERS,
        }
    }
}

/// Every signal of one logged sample laid out flat (see [`Signal::frame_offset`]), so a channel is
/// one index into it rather than a lookup per value.
const FRAME_LEN: usize = 46 + 3 * MAX_THRUSTERS;
type Frame = [f64; FRAME_LEN];

impl Sample<'_> {
    /// The sample's signals, flat, written over `frame` (every entry): what each channel's offset
    /// reads.
    fn write_frame(&self, frame: &mut Frame) {
        let mut put = |signal: Signal, values: &[f64]| {
            let at = signal.frame_offset();
            frame[at..at + values.len()].copy_from_slice(values);
        };
        put(Signal::Time, &[self.time]);
        put(Signal::State, &self.state[..12]);
        put(
            Signal::ReferencePosition,
            self.reference.position.as_slice(),
        );
        put(
            Signal::ReferenceVelocity,
            self.reference.velocity.as_slice(),
        );
        put(Signal::TrackingError, self.error.as_slice());
        put(Signal::ForceInertial, self.force_inertial.as_slice());
        put(
            Signal::DesiredThrust,
            self.command.desired_thrust.as_slice(),
        );
        put(Signal::Thrust, self.thrust.as_slice());
        put(Signal::Voltage, self.command.voltage.as_slice());
        put(Signal::PayloadsHeld, &[self.payloads_held as f64]);
        match self.estimate {
            Some(estimate) => put(Signal::Estimate, &estimate[..12]),
            None => put(Signal::Estimate, &[f64::NAN; 12]),
        }
        put(Signal::RollPitchError, &[-self.state[3], -self.state[4]]);
        put(Signal::RollPitchForce, self.roll_pitch_force);
    }
}

/// Rows a [`RowBlock`] gathers before they go to the trace's columns: few enough that their frames
/// stay in the L1 cache, and each column then grows by a run of values at a time (one push per value
/// into every column per sample cost twice as much).
pub const TRACE_BLOCK_ROWS: usize = 32;

/// Logged rows not yet in the trace's columns: each row's whole [`Frame`] as the loop wrote it (one
/// contiguous write per sample), picked apart into the channels' columns when the block is flushed.
#[derive(Debug, Clone)]
pub struct RowBlock {
    frames: Vec<Frame>,
    rows: usize,
    /// Per channel, where its value sits in a frame.
    frame_offsets: Vec<usize>,
}

impl RowBlock {
    /// The rows held, appended to `columns` (one per channel); the block is empty after.
    pub fn flush(&mut self, columns: &mut [Vec<f64>]) {
        debug_assert_eq!(columns.len(), self.frame_offsets.len());
        let frames = &self.frames[..self.rows];
        for (column, &at) in columns.iter_mut().zip(&self.frame_offsets) {
            column.extend(frames.iter().map(|frame| frame[at]));
        }
        self.rows = 0;
    }
}

/// The channels of one run's trace, in column order: [`CHANNEL_TABLE`] expanded for a [`RunShape`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelSet {
    channels: Vec<Channel>,
    /// Per channel, where its value sits in a [`Frame`].
    frame_offsets: Vec<usize>,
}

impl ChannelSet {
    pub fn new(shape: &RunShape) -> Self {
        let mut channels = Vec::new();
        for group in CHANNEL_TABLE.iter().filter(|g| g.presence.holds(shape)) {
            let names: Vec<String> = match group.members {
                Members::Named(names) => names.iter().map(|n| n.to_string()).collect(),
                Members::PerThruster(prefix) => (1..=shape.thrusters)
                    .map(|i| format!("{prefix}_{i}"))
                    .collect(),
            };
            channels.extend(names.into_iter().enumerate().map(|(k, name)| Channel {
                name,
                unit: group.unit,
                signal: group.signal,
                component: group.first + k,
                production: group.production,
            }));
        }
        let frame_offsets = channels
            .iter()
            .map(|c| c.signal.frame_offset() + c.component)
            .collect();
        Self {
            channels,
            frame_offsets,
        }
    }

    /// The channels of the paper's vehicle (four thrusters), the shape of every run today.
    pub fn standard() -> Self {
        Self::new(&RunShape::default())
    }

    pub fn for_scenario(scenario: &Scenario) -> Self {
        Self::new(&RunShape::of(scenario))
    }

    pub fn iter(&self) -> impl Iterator<Item = &Channel> {
        self.channels.iter()
    }

    pub fn len(&self) -> usize {
        self.channels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.channels.is_empty()
    }

    /// Column names, in order (the CSV header).
    pub fn names(&self) -> Vec<String> {
        self.channels.iter().map(|c| c.name.clone()).collect()
    }

    pub fn get(&self, name: &str) -> Option<&Channel> {
        self.channels.iter().find(|c| c.name == name)
    }

    pub fn position(&self, name: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.name == name)
    }

    /// The channels a store may leave out and rebuild.
    pub fn derived(&self) -> impl Iterator<Item = &Channel> {
        self.channels.iter().filter(|c| c.derivation().is_some())
    }

    /// The set without its derived channels: the ones a store keeps.
    pub fn without_derived(&self) -> Self {
        let (channels, frame_offsets) = self
            .channels
            .iter()
            .zip(&self.frame_offsets)
            .filter(|(channel, _)| channel.derivation().is_none())
            .map(|(channel, offset)| (channel.clone(), *offset))
            .unzip();
        Self {
            channels,
            frame_offsets,
        }
    }

    pub fn derived_names(&self) -> Vec<String> {
        self.derived().map(|c| c.name.clone()).collect()
    }

    fn name_of(&self, signal: Signal, component: usize) -> &str {
        self.channels
            .iter()
            .find(|c| c.signal == signal && c.component == component)
            .map(|c| c.name.as_str())
            .expect("the table records every signal a derivation reads")
    }

    /// The channels `channel` is derived from, in the order they are read (empty for a recorded or
    /// unknown one). For `desired_thrust_*` both the closed-loop and the open-loop sources.
    pub fn sources(&self, channel: &str) -> Vec<String> {
        let Some(channel) = self.get(channel) else {
            return Vec::new();
        };
        let names: Vec<&str> = match channel.derivation() {
            None => Vec::new(),
            Some(Derivation::TrackingError) => vec![
                self.name_of(Signal::ReferencePosition, channel.component),
                self.name_of(Signal::State, POSE_OF_DOF[channel.component]),
            ],
            Some(Derivation::Thrust) => vec![self.name_of(Signal::Voltage, channel.component)],
            Some(Derivation::DesiredThrust) => {
                let mut names = self.closed_loop_thrust_sources();
                names.extend(
                    self.channels
                        .iter()
                        .filter(|c| c.signal == Signal::Voltage)
                        .map(|c| c.name.as_str()),
                );
                names
            }
        };
        names.into_iter().map(str::to_string).collect()
    }

    /// φ, θ, ψ and τ_η,d: what T₄⁻¹·τ_d of eqs. (21)-(22) reads.
    fn closed_loop_thrust_sources(&self) -> Vec<&str> {
        let mut names: Vec<&str> = (3..6).map(|i| self.name_of(Signal::State, i)).collect();
        names.extend((0..4).map(|i| self.name_of(Signal::ForceInertial, i)));
        names
    }

    /// A block of [`TRACE_BLOCK_ROWS`] rows for [`Self::record`].
    pub fn row_block(&self) -> RowBlock {
        RowBlock {
            frames: vec![[0.0; FRAME_LEN]; TRACE_BLOCK_ROWS],
            rows: 0,
            frame_offsets: self.frame_offsets.clone(),
        }
    }

    /// Append one row (one value per channel, in order) from the loop's values to `block`, and the
    /// block to `columns` (one per channel) once it is full.
    pub fn record(&self, sample: &Sample, block: &mut RowBlock, columns: &mut [Vec<f64>]) {
        debug_assert_eq!(self.frame_offsets, block.frame_offsets);
        sample.write_frame(&mut block.frames[block.rows]);
        block.rows += 1;
        if block.rows == TRACE_BLOCK_ROWS {
            block.flush(columns);
        }
    }

    /// The values of a derived `channel` over a trace's rows, from its sources: the same
    /// operations as the loop, so the same bits. `column(name)` reads a source.
    pub fn derive<'t, E>(
        &self,
        channel: &Channel,
        scenario: &Scenario,
        rows: usize,
        column: &mut dyn FnMut(&str) -> Result<&'t [f64], E>,
    ) -> Result<Option<Vec<f64>>, E> {
        let i = channel.component;
        let thrusters = || Thrusters::new(&scenario.vehicle.thrusters);
        let values = match channel.derivation() {
            None => return Ok(None),
            Some(Derivation::TrackingError) => {
                let reference = column(self.name_of(Signal::ReferencePosition, i))?;
                let actual = column(self.name_of(Signal::State, POSE_OF_DOF[i]))?;
                let wrap = i == 3;
                (0..rows)
                    .map(|r| {
                        let e = reference[r] - actual[r];
                        if wrap { wrap_angle(e) } else { e }
                    })
                    .collect()
            }
            Some(Derivation::Thrust) => {
                let thrusters = thrusters();
                let voltage = column(self.name_of(Signal::Voltage, i))?;
                voltage.iter().map(|v| thrusters.thrust_at(i, *v)).collect()
            }
            Some(Derivation::DesiredThrust)
                if matches!(scenario.controller, ControllerSpec::OpenLoop(_))
                    || matches!(&scenario.controller, ControllerSpec::External(s) if s.action == ActionKind::Voltage) =>
            {
                let thrusters = thrusters();
                let voltage = column(self.name_of(Signal::Voltage, i))?;
                voltage.iter().map(|v| thrusters.thrust_at(i, *v)).collect()
            }
            Some(Derivation::DesiredThrust) => {
                let thrusters = thrusters();
                let sources: Vec<&[f64]> = self
                    .closed_loop_thrust_sources()
                    .into_iter()
                    .map(&mut *column)
                    .collect::<Result<_, _>>()?;
                let transform = scenario.control.force_transform;
                (0..rows)
                    .map(|r| {
                        let at = |k: usize| sources[k][r];
                        let force = Vector4::new(at(3), at(4), at(5), at(6));
                        desired_thrust(&thrusters, transform, [at(0), at(1), at(2)], &force)[i]
                    })
                    .collect()
            }
        };
        Ok(Some(values))
    }
}

/// T₄⁻¹·τ_d at attitude (φ, θ, ψ), eqs. (21)-(22).
fn desired_thrust(
    thrusters: &Thrusters,
    transform: ForceTransform,
    [roll, pitch, yaw]: [f64; 3],
    force_inertial: &Vector4<f64>,
) -> Vector4<f64> {
    let pose = nalgebra::Vector6::new(0.0, 0.0, 0.0, roll, pitch, yaw);
    let body = body_force_4dof(transform, &Attitude::new(&pose), force_inertial);
    thrusters.allocate(&body)
}

/// The unit of a channel of the standard set, e.g. `"m"` for `x`; `None` for an unknown name.
pub fn unit_of(name: &str) -> Option<&'static str> {
    ChannelSet::standard().get(name).map(|c| c.unit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_time_comes_first() {
        let set = ChannelSet::standard();
        let names = set.names();
        assert_eq!(names[0], "t");
        for (k, name) in names.iter().enumerate() {
            assert!(!names[..k].contains(name), "{name} twice");
        }
        assert_eq!(set.len(), 42);
    }

    #[test]
    fn the_frame_lays_every_signal_out_once_without_overlap() {
        let widths = [
            (Signal::Time, 1),
            (Signal::State, 12),
            (Signal::ReferencePosition, 4),
            (Signal::ReferenceVelocity, 4),
            (Signal::TrackingError, 4),
            (Signal::ForceInertial, 4),
            (Signal::DesiredThrust, MAX_THRUSTERS),
            (Signal::Thrust, MAX_THRUSTERS),
            (Signal::Voltage, MAX_THRUSTERS),
            (Signal::PayloadsHeld, 1),
            (Signal::Estimate, 12),
            (Signal::RollPitchError, 2),
            (Signal::RollPitchForce, 2),
        ];
        let mut next = 0;
        for (signal, width) in widths {
            assert_eq!(signal.frame_offset(), next, "{signal:?}");
            next += width;
        }
        assert_eq!(next, FRAME_LEN);
    }

    #[test]
    fn groups_per_thruster_follow_the_run_shape() {
        let six = ChannelSet::new(&RunShape {
            thrusters: 6,
            ..RunShape::default()
        });
        assert!(six.get("voltage_6").is_some());
        assert!(ChannelSet::standard().get("voltage_5").is_none());
        assert_eq!(six.len(), ChannelSet::standard().len() + 3 * 2);
        assert_eq!(six.get("thrust_6").unwrap().component, 5);
    }

    #[test]
    fn derived_channels_name_their_sources() {
        let set = ChannelSet::standard();
        assert_eq!(set.sources("error_psi"), ["psi_ref", "psi"]);
        assert_eq!(set.sources("error_y"), ["y_ref", "y"]);
        assert_eq!(set.sources("thrust_3"), ["voltage_3"]);
        assert_eq!(set.sources("desired_thrust_2").len(), 3 + 4 + 4);
        assert!(set.sources("x").is_empty());
        assert!(set.sources("nope").is_empty());
        for channel in set.derived() {
            for source in set.sources(&channel.name) {
                let source = set.get(&source).expect("a source is a channel");
                assert_eq!(
                    source.derivation(),
                    None,
                    "{} from a derived one",
                    channel.name
                );
            }
        }
    }

    #[test]
    fn units_follow_the_quantity() {
        assert_eq!(unit_of("x"), Some("m"));
        assert_eq!(unit_of("psi_ref_dot"), Some("rad/s"));
        assert_eq!(unit_of("tau_n"), Some("N·m"));
        assert_eq!(unit_of("voltage_2"), Some("V"));
        assert_eq!(unit_of("error_psi"), Some("rad"));
        assert_eq!(unit_of("nope"), None);
    }
}
