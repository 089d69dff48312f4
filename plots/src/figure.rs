//! Which figure to draw.

use std::fmt;
use std::str::FromStr;

/// A figure of the paper (or one of rovlab's own), by the name used in the REST routes
/// `GET /v1/runs/{id}/figures/{name}.svg`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Figure {
    /// Figure 6: the displacement η = (x, y, z, φ, θ, ψ) in the inertial (NED) frame against the
    /// reference, one panel per degree of freedom.
    Displacement,
    /// Figure 7: the tracking error, desired minus actual displacement, one panel per degree of
    /// freedom.
    Error,
    /// Figure 8: the thrust of each thruster, with the saturation limits dashed.
    Thrust,
    /// The rate of change of each thruster's thrust between trace samples (N/s), whose RMS
    /// Table 1 reports.
    ThrustRate,
    /// The wall-clock solve time of the MPC/AMPC quadratic programme at every control step, on
    /// a logarithmic axis.
    Solver,
    /// The AMPC's identified model parameters over time, one panel per parameter.
    Identification,
}

impl Figure {
    /// Every figure, in the order of the paper.
    pub const ALL: [Figure; 6] = [
        Figure::Displacement,
        Figure::Error,
        Figure::Thrust,
        Figure::ThrustRate,
        Figure::Solver,
        Figure::Identification,
    ];

    /// The route name: `displacement`, `error`, `thrust`, `thrust-rate`, `solver` or
    /// `identification`.
    pub fn name(self) -> &'static str {
        match self {
            Figure::Displacement => "displacement",
            Figure::Error => "error",
            Figure::Thrust => "thrust",
            Figure::ThrustRate => "thrust-rate",
            Figure::Solver => "solver",
            Figure::Identification => "identification",
        }
    }

    /// The default title, after the paper's captions.
    pub fn title(self) -> &'static str {
        match self {
            Figure::Displacement => "Displacement of the ROV in 6 DOF (Figure 6)",
            Figure::Error => "Desired minus actual displacement in 6 DOF (Figure 7)",
            Figure::Thrust => "Thrust in each propulsor (Figure 8)",
            Figure::ThrustRate => {
                "Rate of change of thrust in each propulsor (df_t/dt, as in Table 1)"
            }
            Figure::Solver => "QP solve time per control step",
            Figure::Identification => "Identified model parameters",
        }
    }
}

impl fmt::Display for Figure {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        formatter.write_str(self.name())
    }
}

/// The name is not one of [`Figure::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown figure {0:?}: expected displacement, error, thrust, thrust-rate, solver or identification"
)]
pub struct UnknownFigure(pub String);

impl FromStr for Figure {
    type Err = UnknownFigure;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        let name = name.strip_suffix(".svg").unwrap_or(name);
        Figure::ALL
            .into_iter()
            .find(|figure| figure.name().eq_ignore_ascii_case(name))
            .ok_or_else(|| UnknownFigure(name.to_owned()))
    }
}
