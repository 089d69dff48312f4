//! How to draw a figure.

use crate::PlotError;

/// Saturation limits of one thruster, in newtons (the thrust at the minimum and maximum voltage).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustLimits {
    pub min_newtons: f64,
    pub max_newtons: f64,
}

/// Options of [`crate::render`]. Every field has a default (see [`FigureOptions::default`]) and is
/// checked by [`FigureOptions::validate`].
#[derive(Debug, Clone, PartialEq)]
pub struct FigureOptions {
    /// Width of the whole figure in pixels. Default 1200; 300 to 8000.
    pub width_px: u32,
    /// Height of the whole figure in pixels; `None` (the default) gives every row of panels
    /// 260 pixels. 200 to 8000.
    pub height_px: Option<u32>,
    /// Title above the legend; `None` (the default) uses [`crate::Figure::title`].
    pub title: Option<String>,
    /// Time at which the payload is picked up, in seconds, marked in every panel by a dashed
    /// vertical line. Default `None` (not marked).
    pub pickup_time_s: Option<f64>,
    /// Saturation limits drawn in the thrust figure, one entry per thruster starting with
    /// thruster 1; a single entry applies to every thruster. Default empty (none drawn).
    pub thrust_limits: Vec<ThrustLimits>,
    /// The thrust and thrust-rate figures: a row of panels per run (one per thruster), each on
    /// its own scale, instead of every run overlaid in one panel per thruster (where a
    /// chattering MF-HOSMC hides the others). Default `false`.
    pub per_run: bool,
}

impl Default for FigureOptions {
    fn default() -> Self {
        FigureOptions {
            width_px: 1200,
            height_px: None,
            title: None,
            pickup_time_s: None,
            thrust_limits: Vec::new(),
            per_run: false,
        }
    }
}

impl FigureOptions {
    pub const MIN_SIZE_PX: u32 = 200;
    pub const MAX_SIZE_PX: u32 = 8000;

    /// Checks every field against the range in its doc line.
    pub fn validate(&self) -> Result<(), PlotError> {
        if !(300..=Self::MAX_SIZE_PX).contains(&self.width_px) {
            return Err(PlotError::InvalidOption {
                field: "width_px",
                rule: format!("must be 300 to {}", Self::MAX_SIZE_PX),
            });
        }
        if let Some(height) = self.height_px
            && !(Self::MIN_SIZE_PX..=Self::MAX_SIZE_PX).contains(&height)
        {
            return Err(PlotError::InvalidOption {
                field: "height_px",
                rule: format!("must be {} to {}", Self::MIN_SIZE_PX, Self::MAX_SIZE_PX),
            });
        }
        if let Some(time) = self.pickup_time_s
            && !time.is_finite()
        {
            return Err(PlotError::InvalidOption {
                field: "pickup_time_s",
                rule: "must be finite".into(),
            });
        }
        for limits in &self.thrust_limits {
            if !(limits.min_newtons.is_finite()
                && limits.max_newtons.is_finite()
                && limits.min_newtons < limits.max_newtons)
            {
                return Err(PlotError::InvalidOption {
                    field: "thrust_limits",
                    rule: "each must be finite with min_newtons < max_newtons".into(),
                });
            }
        }
        Ok(())
    }

    /// The limits of thruster `index` (0-based), if any were given.
    pub(crate) fn thrust_limits_of(&self, index: usize) -> Option<ThrustLimits> {
        match self.thrust_limits.as_slice() {
            [] => None,
            [all] => Some(*all),
            each => each.get(index).copied(),
        }
    }
}
