//! Numerical linear algebra the core writes itself, each where nalgebra cannot serve (each
//! module says why): band systems with a condition estimate, and stack-allocated dense kernels.

pub mod banded;
pub mod dense;

pub use dense::{expm, one_norm, solve_square};
