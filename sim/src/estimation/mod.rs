//! State estimation: the Kalman filter the MPC uses on its linear model.

pub mod kalman;
