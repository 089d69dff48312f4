//! How a batch stores its runs' scenarios: one base scenario, and per run the replacements that
//! turn the base into that run's scenario, as a JSON list of `[JSON pointer, value]` pairs.
//!
//! A sweep over a 20 000-sample reference then stores the reference once and a handful of bytes
//! per run, not N copies of it. The replacements are computed from the two canonical scenarios
//! (not taken from the request), so applying them to the base and serialising gives back the
//! run's canonical JSON byte for byte; [`patch_for`] checks that before anything is stored.

use serde_json::Value;

/// One replacement: the value at a JSON pointer (RFC 6901) of the base.
pub type Replacement = (String, Value);

/// The replacements that turn `base` into `target`: where both are objects with the same keys or
/// arrays of the same length, per member; anywhere else, the whole value.
pub fn diff(base: &Value, target: &Value) -> Vec<Replacement> {
    let mut out = Vec::new();
    diff_into(base, target, &mut String::new(), &mut out);
    out
}

fn diff_into(base: &Value, target: &Value, pointer: &mut String, out: &mut Vec<Replacement>) {
    match (base, target) {
        (Value::Object(a), Value::Object(b))
            if a.len() == b.len() && a.keys().all(|key| b.contains_key(key)) =>
        {
            for (key, value) in b {
                let length = pointer.len();
                pointer.push('/');
                pointer.push_str(&key.replace('~', "~0").replace('/', "~1"));
                diff_into(&a[key], value, pointer, out);
                pointer.truncate(length);
            }
        }
        (Value::Array(a), Value::Array(b)) if a.len() == b.len() => {
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                let length = pointer.len();
                pointer.push('/');
                pointer.push_str(&i.to_string());
                diff_into(x, y, pointer, out);
                pointer.truncate(length);
            }
        }
        _ if base == target => {}
        _ => out.push((pointer.clone(), target.clone())),
    }
}

/// `base` with the replacements applied; `None` if a pointer is not in the base.
pub fn apply(mut base: Value, replacements: &[Replacement]) -> Option<Value> {
    for (pointer, value) in replacements {
        if pointer.is_empty() {
            base = value.clone();
        } else {
            *base.pointer_mut(pointer)? = value.clone();
        }
    }
    Some(base)
}

/// The stored form of a run's scenario given the batch's base: the replacements as JSON, or `None`
/// when applying them would not reproduce `scenario_json` exactly (the run then stores it whole).
pub fn patch_for(base: &Value, scenario_json: &str) -> Option<String> {
    let target: Value = serde_json::from_str(scenario_json).ok()?;
    let replacements = diff(base, &target);
    let rebuilt = serde_json::to_string(&apply(base.clone(), &replacements)?).ok()?;
    (rebuilt == scenario_json).then(|| serde_json::to_string(&replacements).ok())?
}

/// A run's scenario JSON from its batch's base and its stored replacements.
pub fn rebuild(base_json: &str, patch_json: &str) -> Result<String, String> {
    let base: Value = serde_json::from_str(base_json).map_err(|e| format!("base scenario: {e}"))?;
    let replacements: Vec<Replacement> =
        serde_json::from_str(patch_json).map_err(|e| format!("scenario patch: {e}"))?;
    let value = apply(base, &replacements)
        .ok_or_else(|| "scenario patch: a pointer is not in the base".to_string())?;
    serde_json::to_string(&value).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_changed_leaf_is_one_replacement_and_rebuilds_the_target() {
        let base =
            json!({"controller": {"kp": [1.0, 2.0]}, "name/x": "a", "r": [0.0, 0.0, 0.0, 0.0]});
        let target =
            json!({"controller": {"kp": [3.0, 2.0]}, "name/x": "b", "r": [0.0, 0.0, 0.0, 0.0]});
        let replacements = diff(&base, &target);
        assert_eq!(
            replacements,
            vec![
                ("/controller/kp/0".to_string(), json!(3.0)),
                ("/name~1x".to_string(), json!("b")),
            ]
        );
        assert_eq!(apply(base, &replacements), Some(target));
    }

    #[test]
    fn a_changed_shape_replaces_the_whole_member() {
        let base = json!({"a": [1, 2], "b": {"kind": "pid", "kp": 1}});
        let target = json!({"a": [1, 2, 3], "b": {"kind": "mpc", "horizon": 5}});
        let replacements = diff(&base, &target);
        assert_eq!(replacements.len(), 2);
        assert_eq!(apply(base, &replacements), Some(target));
    }

    #[test]
    fn the_stored_patch_rebuilds_the_scenario_json_byte_for_byte() {
        let base = json!({"x": 0.1, "y": [1.5, -2.25e-7], "z": null});
        let target =
            serde_json::to_string(&json!({"x": 0.30000000000000004, "y": [1.5, 7.0], "z": null}))
                .unwrap();
        let patch = patch_for(&base, &target).expect("reproducible");
        assert_eq!(
            rebuild(&serde_json::to_string(&base).unwrap(), &patch).unwrap(),
            target
        );
    }
}
