//! # rovlab-sim
//!
//! The pure core of rovlab: the 6-DOF model of the Kaxan ROV carrying an object, its thrusters,
//! reference trajectories, controllers (PID, MF-HOSMC, MPC, adaptive MPC), on-line identification
//! and the metrics of Table 1 of "Control of a ROV Carrying an Object". No I/O, no async: every
//! result is a function of its inputs (the one clock, [`stopwatch`], measures compute time, which
//! is reported, never fed back), so the service (and anyone else) can embed it.
//!
//! Equation numbers in doc comments refer to that paper; `docs/MODEL.md` lists every equation,
//! where it is implemented, and every deviation from the printed text.

// Matrix code reads best with the indices of its equations; NaN-safe checks are written `!(x <= limit)`
// on purpose, so that a NaN fails them.
#![allow(
    clippy::needless_range_loop,
    clippy::neg_cmp_op_on_partial_ord,
    reason = "indexed loops mirror the equations; negated comparisons reject NaN"
)]

pub mod control;
pub mod error;
pub mod estimation;
pub mod experiment;
pub mod linalg;
pub mod math;
pub mod plant;
pub mod random;
pub mod reference;
pub mod stopwatch;

pub use error::SpecError;

pub use experiment::scenario::{Scenario, parse_scenario};
pub use experiment::simulation::{Outcome, Recording, RunResult, run, run_recording, run_with};
