//! The experiment layer: a scenario as data, its presets, the closed-loop simulation, the trace it
//! records (its channels in one table, [`channels`]), and the metrics and tables of Table 1.

pub mod channels;
pub mod initial_state;
pub mod metrics;
pub mod monte_carlo;
pub mod presets;
pub mod sample_table;
pub mod scenario;
pub mod simulation;
pub mod statistics;
pub mod table;
pub mod trace;
