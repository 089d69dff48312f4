//! The plant (Figure 3's "ROV" block): the vehicle's parameters, the rigid body it forms with a
//! carried object, its 6-DOF dynamics and its thrusters.

pub mod bluerov2;
pub mod body;
pub mod current;
pub mod dynamics;
pub mod payload;
pub mod thruster_dynamics;
pub mod thrusters;
pub mod vehicle;
