//! State estimation: the Kalman filter the MPC uses on its linear model.

pub mod ekf;
pub mod kalman;
pub mod sensors;
