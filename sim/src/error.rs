//! Errors for bad input. How a run ended is never an error: see [`crate::experiment::simulation::Outcome`].

use std::fmt;

/// A scenario (or part of one) broke a rule. `field` is the JSON path of the offending value
/// (e.g. `controller.prediction_horizon`), `rule` says what it must satisfy.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct SpecError {
    pub field: String,
    pub rule: String,
}

impl SpecError {
    pub fn new(field: impl Into<String>, rule: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            rule: rule.into(),
        }
    }

    /// The same error seen from one level up: `inner.field` becomes `prefix.inner.field`.
    pub fn within(self, prefix: &str) -> Self {
        let field = if self.field.is_empty() {
            prefix.to_string()
        } else if self.field.starts_with('[') {
            format!("{prefix}{}", self.field)
        } else {
            format!("{prefix}.{}", self.field)
        };
        Self {
            field,
            rule: self.rule,
        }
    }
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}", self.rule)
        } else {
            write!(f, "{}: {}", self.field, self.rule)
        }
    }
}

/// Checks shared by every `validate()`.
pub mod check {
    use super::SpecError;

    pub fn finite(field: &str, value: f64) -> Result<(), SpecError> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(SpecError::new(field, "must be a finite number"))
        }
    }

    pub fn positive(field: &str, value: f64) -> Result<(), SpecError> {
        finite(field, value)?;
        if value > 0.0 {
            Ok(())
        } else {
            Err(SpecError::new(field, "must be greater than zero"))
        }
    }

    pub fn non_negative(field: &str, value: f64) -> Result<(), SpecError> {
        finite(field, value)?;
        if value >= 0.0 {
            Ok(())
        } else {
            Err(SpecError::new(field, "must be zero or greater"))
        }
    }

    pub fn in_range(field: &str, value: f64, min: f64, max: f64) -> Result<(), SpecError> {
        finite(field, value)?;
        if (min..=max).contains(&value) {
            Ok(())
        } else {
            Err(SpecError::new(
                field,
                format!("must be between {min} and {max}"),
            ))
        }
    }

    pub fn all_finite(field: &str, values: &[f64]) -> Result<(), SpecError> {
        for (i, v) in values.iter().enumerate() {
            finite(&format!("{field}[{i}]"), *v)?;
        }
        Ok(())
    }

    pub fn all_non_negative(field: &str, values: &[f64]) -> Result<(), SpecError> {
        for (i, v) in values.iter().enumerate() {
            non_negative(&format!("{field}[{i}]"), *v)?;
        }
        Ok(())
    }
}
