//! The words of the domain that every layer shares: where a run is in its life and how it ended.
//! The store persists them as text; the APIs show them by the same names.

use std::str::FromStr;

/// Where a run is in its life.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
}

impl RunStatus {
    pub const ALL: [RunStatus; 5] = [
        RunStatus::Queued,
        RunStatus::Running,
        RunStatus::Done,
        RunStatus::Failed,
        RunStatus::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Queued => "queued",
            RunStatus::Running => "running",
            RunStatus::Done => "done",
            RunStatus::Failed => "failed",
            RunStatus::Cancelled => "cancelled",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            RunStatus::Done | RunStatus::Failed | RunStatus::Cancelled
        )
    }
}

impl FromStr for RunStatus {
    type Err = ();
    fn from_str(text: &str) -> Result<Self, ()> {
        RunStatus::ALL
            .into_iter()
            .find(|status| status.as_str() == text)
            .ok_or(())
    }
}

/// How a done run ended.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum RunOutcome {
    Completed,
    Unstable,
}

impl RunOutcome {
    pub fn as_str(self) -> &'static str {
        match self {
            RunOutcome::Completed => "completed",
            RunOutcome::Unstable => "unstable",
        }
    }
}

impl FromStr for RunOutcome {
    type Err = ();
    fn from_str(text: &str) -> Result<Self, ()> {
        match text {
            "completed" => Ok(RunOutcome::Completed),
            "unstable" => Ok(RunOutcome::Unstable),
            _ => Err(()),
        }
    }
}

/// Most rows a decimated trace may skip between two stored samples.
pub const MAX_TRACE_DECIMATION: u32 = 10_000;

/// How much of a run's trace is stored when it ends (its metrics and series always are). In JSON:
/// `"full"` (the default), `{"decimate": k}` or `"none"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TraceRetention {
    /// Every sample, losslessly.
    #[default]
    Full,
    /// Every k-th row (rows 0, k, 2k, ...), each stored losslessly; k ≥ 2.
    Decimate(u32),
    /// No trace: metrics only.
    None,
}

impl TraceRetention {
    /// Every how many rows one is stored; `None` for no trace.
    pub fn stride(self) -> Option<u32> {
        match self {
            TraceRetention::Full => Some(1),
            TraceRetention::Decimate(k) => Some(k),
            TraceRetention::None => None,
        }
    }

    /// The retention storing every `stride`-th row (1: full), or none.
    pub fn from_stride(stride: Option<u32>) -> Self {
        match stride {
            None => TraceRetention::None,
            Some(0 | 1) => TraceRetention::Full,
            Some(k) => TraceRetention::Decimate(k),
        }
    }

    pub fn to_json(self) -> serde_json::Value {
        match self {
            TraceRetention::Full => "full".into(),
            TraceRetention::None => "none".into(),
            TraceRetention::Decimate(k) => serde_json::json!({ "decimate": k }),
        }
    }

    /// Reads `"full"`, `"none"` or `{"decimate": k}` with 1 ≤ k ≤ [`MAX_TRACE_DECIMATION`]
    /// (`{"decimate": 1}` is `"full"`); the error says what is accepted.
    pub fn from_json(value: &serde_json::Value) -> Result<Self, String> {
        const EXPECTED: &str = "must be \"full\", \"none\" or {\"decimate\": k}";
        match value {
            serde_json::Value::String(s) if s == "full" => Ok(TraceRetention::Full),
            serde_json::Value::String(s) if s == "none" => Ok(TraceRetention::None),
            serde_json::Value::Object(map) => {
                let Some(k) = map.get("decimate").filter(|_| map.len() == 1) else {
                    return Err(format!(
                        "{EXPECTED}; got an object without exactly the key \"decimate\""
                    ));
                };
                match k.as_u64() {
                    Some(k) if (1..=u64::from(MAX_TRACE_DECIMATION)).contains(&k) => {
                        Ok(TraceRetention::from_stride(Some(k as u32)))
                    }
                    _ => Err(format!(
                        "{EXPECTED}: decimate must be an integer from 1 to {MAX_TRACE_DECIMATION}, got {k}"
                    )),
                }
            }
            other => Err(format!("{EXPECTED}, got {other}")),
        }
    }
}

impl serde::Serialize for TraceRetention {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.to_json().serialize(serializer)
    }
}

impl<'de> serde::Deserialize<'de> for TraceRetention {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let value = serde_json::Value::deserialize(deserializer)?;
        TraceRetention::from_json(&value).map_err(serde::de::Error::custom)
    }
}

/// The OpenAPI form of [`TraceRetention`].
impl utoipa::PartialSchema for TraceRetention {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Type};
        OneOfBuilder::new()
            .item(
                ObjectBuilder::new()
                    .schema_type(Type::String)
                    .enum_values(Some(["full", "none"])),
            )
            .item(
                ObjectBuilder::new()
                    .schema_type(Type::Object)
                    .property(
                        "decimate",
                        ObjectBuilder::new()
                            .schema_type(Type::Integer)
                            .minimum(Some(1))
                            .maximum(Some(MAX_TRACE_DECIMATION)),
                    )
                    .required("decimate")
                    .additional_properties(Some(
                        utoipa::openapi::schema::AdditionalProperties::FreeForm(false),
                    )),
            )
            .description(Some(
                "Trace retention: \"full\" (default), \"none\" (metrics only) or {\"decimate\": k} (every k-th row, lossless).",
            ))
            .into()
    }
}

impl utoipa::ToSchema for TraceRetention {}

#[cfg(test)]
mod retention_tests {
    use super::TraceRetention;
    use serde_json::json;

    #[test]
    fn the_three_forms_round_trip_and_bad_ones_say_what_is_accepted() {
        for (value, retention) in [
            (json!("full"), TraceRetention::Full),
            (json!("none"), TraceRetention::None),
            (json!({"decimate": 10}), TraceRetention::Decimate(10)),
        ] {
            assert_eq!(TraceRetention::from_json(&value), Ok(retention));
            assert_eq!(retention.to_json(), value);
        }
        assert_eq!(
            TraceRetention::from_json(&json!({"decimate": 1})),
            Ok(TraceRetention::Full)
        );
        for bad in [
            json!("some"),
            json!({"decimate": 0}),
            json!({"decimate": 2.5}),
            json!({"decimate": 20000}),
            json!({"decimate": 2, "x": 1}),
            json!(3),
        ] {
            let error = TraceRetention::from_json(&bad).unwrap_err();
            assert!(
                error.contains("\"full\", \"none\" or {\"decimate\": k}"),
                "{error}"
            );
        }
    }
}
