//! Hostile input at the service's edge: thousands of generated specs posted to `POST /v1/runs`
//! and gRPC `SubmitRun` are each accepted or rejected with a 4xx / INVALID_ARGUMENT naming the
//! field, never a 5xx or a hang; numerically extreme but valid specs end as a result; the step
//! limit is enforced at submission and the wall-time limit during the run.
//!
//! `ROVLAB_HOSTILE_CASES` sets the number of REST cases (default 3000; gRPC gets a third).

use std::time::Duration;

use futures::StreamExt;
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{Config as ProptestConfig, RngAlgorithm, TestRng, TestRunner};
use rovlab_server::pb;
use serde_json::{Value, json};

use crate::helpers::{assert_problem, spawn_app_with};

/// Every JSON pointer to a leaf or container of `value`.
fn pointers(value: &Value, prefix: String, out: &mut Vec<String>) {
    out.push(prefix.clone());
    match value {
        Value::Object(map) => {
            for (key, item) in map {
                pointers(item, format!("{prefix}/{key}"), out);
            }
        }
        Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                pointers(item, format!("{prefix}/{i}"), out);
            }
        }
        _ => {}
    }
}

fn hostile_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(0)),
        Just(json!(-1)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(5e-324)),
        Just(json!(u64::MAX)),
        Just(json!("NaN")),
        Just(json!("Infinity")),
        any::<f64>().prop_map(|f| if f.is_finite() { json!(f) } else { Value::Null }),
        any::<i64>().prop_map(|i| json!(i)),
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        "[a-z_]{0,12}".prop_map(Value::String),
        "\\PC{0,40}".prop_map(Value::String),
        Just(json!([])),
        Just(json!({})),
        Just(json!([1.0, 2.0, 3.0])),
        Just(json!({"type": "pid"})),
        Just(json!(vec![0.5; 400])),
    ]
}

#[derive(Debug, Clone)]
enum Mutation {
    Replace(usize, Value),
    Remove(usize),
    AddKey(usize, String, Value),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        6 => (any::<usize>(), hostile_value()).prop_map(|(i, v)| Mutation::Replace(i, v)),
        2 => any::<usize>().prop_map(Mutation::Remove),
        1 => (any::<usize>(), "[a-z_]{1,10}", hostile_value())
            .prop_map(|(i, k, v)| Mutation::AddKey(i, k, v)),
    ]
}

fn apply(value: &mut Value, pointers: &[String], mutation: &Mutation) {
    match mutation {
        Mutation::Replace(i, new) => {
            if let Some(slot) = value.pointer_mut(&pointers[i % pointers.len()]) {
                *slot = new.clone();
            }
        }
        Mutation::Remove(i) => {
            if let Some((parent, key)) = pointers[i % pointers.len()].rsplit_once('/') {
                match value.pointer_mut(parent) {
                    Some(Value::Object(map)) => {
                        map.remove(key);
                    }
                    Some(Value::Array(items)) => {
                        if let Ok(i) = key.parse::<usize>()
                            && i < items.len()
                        {
                            items.remove(i);
                        }
                    }
                    _ => {}
                }
            }
        }
        Mutation::AddKey(i, key, new) => {
            if let Some(Value::Object(map)) = value.pointer_mut(&pointers[i % pointers.len()]) {
                map.insert(key.clone(), new.clone());
            }
        }
    }
}

/// A generated submission: a mutated whole scenario, or an envelope with mutated fields.
fn submission(bases: Vec<Value>) -> impl Strategy<Value = Value> {
    let count = bases.len();
    let whole =
        (0..count, prop::collection::vec(mutation(), 1..4)).prop_map(move |(base, mutations)| {
            let mut value = bases[base].clone();
            let mut paths = Vec::new();
            pointers(&value, String::new(), &mut paths);
            for mutation in &mutations {
                apply(&mut value, &paths, mutation);
            }
            value
        });
    let envelope = (
        prop_oneof![Just(json!("paper")), hostile_value()],
        prop_oneof![
            Just(json!("pid")),
            Just(json!("mpc")),
            Just(json!("ampc")),
            hostile_value()
        ],
        prop_oneof![Just(Value::Null), Just(json!("authors")), hostile_value()],
        prop_oneof![
            Just(json!({"simulation": {"duration_s": 40.0}})),
            hostile_value(),
            ("[a-z_]{1,10}", hostile_value()).prop_map(|(k, v)| json!({ k: v })),
            hostile_value().prop_map(|v| json!({"simulation": {"step_s": v}})),
            hostile_value().prop_map(|v| json!({"controller": {"kp": v}})),
        ],
        prop_oneof![Just(Value::Null), hostile_value()],
        prop_oneof![Just(json!(["a"])), hostile_value()],
    )
        .prop_map(|(preset, controller, variant, overrides, name, tags)| {
            let mut body = json!({"preset": preset, "controller": controller, "overrides": overrides, "tags": tags});
            if !variant.is_null() {
                body["variant"] = variant;
            }
            if !name.is_null() {
                body["name"] = name;
            }
            body
        });
    prop_oneof![3 => whole, 1 => envelope]
}

fn generated(count: usize) -> Vec<Value> {
    let bases: Vec<Value> = ["pid", "mf_hosmc_aw", "mpc", "ampc", "open_loop"]
        .iter()
        .map(|controller| {
            let mut scenario =
                rovlab_sim::experiment::presets::preset("paper", Some(controller), None)
                    .unwrap()
                    .to_value();
            // Valid mutants stay short to run.
            scenario["simulation"]["duration_s"] = json!(40.0);
            scenario
        })
        .collect();
    let mut runner = TestRunner::new_with_rng(
        ProptestConfig::default(),
        TestRng::from_seed(RngAlgorithm::ChaCha, &[6; 32]),
    );
    let strategy = submission(bases);
    (0..count)
        .map(|_| strategy.new_tree(&mut runner).expect("a case").current())
        .collect()
}

fn cases() -> usize {
    std::env::var("ROVLAB_HOSTILE_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3000)
}

#[tokio::test]
async fn thousands_of_generated_specs_are_accepted_or_rejected_by_field_never_a_5xx() {
    let app = spawn_app_with(|config| {
        config.workers = 1;
        config.run_timeout_seconds = 5.0;
        config.shutdown_grace_seconds = 0.0;
        config.max_queue = 1_000_000;
    })
    .await;
    let specs = generated(cases());
    let (mut accepted, mut rejected) = (0, 0);
    let answers = futures::stream::iter(specs.iter().enumerate())
        .map(|(i, spec)| {
            let request = app.http.post(app.url("/v1/runs")).json(spec).send();
            async move {
                let response = tokio::time::timeout(Duration::from_secs(20), request)
                    .await
                    .unwrap_or_else(|_| panic!("case {i} hung: {spec}"))
                    .expect("a response");
                let status = response.status().as_u16();
                let content_type = response
                    .headers()
                    .get("content-type")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or_default()
                    .to_string();
                let body: Value = response.json().await.unwrap_or(Value::Null);
                (i, status, content_type, body)
            }
        })
        .buffer_unordered(8)
        .collect::<Vec<_>>()
        .await;
    for (i, status, content_type, body) in answers {
        let spec = &specs[i];
        match status {
            202 => {
                assert!(body["id"].is_string(), "case {i}: {body}");
                accepted += 1;
            }
            400 | 413 | 422 => {
                assert_eq!(content_type, "application/problem+json", "case {i}");
                assert!(
                    body["field"].as_str().is_some_and(|f| !f.is_empty())
                        && body["rule"].as_str().is_some_and(|r| !r.is_empty()),
                    "case {i}: a rejection names the field and rule: {body}\nspec {spec}"
                );
                rejected += 1;
            }
            _ => panic!("case {i}: status {status} {body}\nspec {spec}"),
        }
    }
    eprintln!("REST: {accepted} accepted, {rejected} rejected by field");
    assert!(
        accepted > 0 && rejected > accepted / 10,
        "the cases cover both"
    );

    let mut grpc = app.grpc().await;
    let (mut accepted, mut rejected) = (0, 0);
    for (i, spec) in specs.iter().take(specs.len() / 3).enumerate() {
        let request = pb::SubmitRunRequest {
            scenario_json: spec.to_string(),
            ..Default::default()
        };
        let answer = tokio::time::timeout(Duration::from_secs(20), grpc.submit_run(request))
            .await
            .unwrap_or_else(|_| panic!("gRPC case {i} hung: {spec}"));
        match answer {
            Ok(_) => accepted += 1,
            Err(status) => {
                assert_eq!(
                    status.code(),
                    tonic::Code::InvalidArgument,
                    "gRPC case {i}: {status:?}\nspec {spec}"
                );
                let field = status
                    .metadata()
                    .get("rovlab-field")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or_default()
                    .to_string();
                assert!(
                    !field.is_empty() && status.message().starts_with(&format!("{field}:")),
                    "gRPC case {i} names its field: {status:?}"
                );
                rejected += 1;
            }
        }
    }
    eprintln!("gRPC: {accepted} accepted, {rejected} rejected by field");
    app.stop().await;
}

/// Valid scenarios at the edges of physics: each run ends done (completed or unstable), or is
/// stopped by the wall-time limit; none fails otherwise, crashes the server or hangs.
#[tokio::test]
async fn numerically_extreme_valid_specs_end_as_completed_or_unstable() {
    let app = spawn_app_with(|config| config.run_timeout_seconds = 20.0).await;
    let patches = [
        json!({"vehicle": {"mass_kg": 1e-3}}),
        json!({"vehicle": {"mass_kg": 1e6, "displaced_volume_m3": 1e3}}),
        json!({"vehicle": {"linear_damping": vec![0.0; 6], "quadratic_damping": vec![0.0; 6]}}),
        json!({"vehicle": {"quadratic_damping": vec![1e9; 6]}}),
        json!({"environment": {"current_m_s": [50.0, -50.0, 10.0]}}),
        json!({"controller": {"kp": [1e12, 1e12, 1e12, 1e12]}}),
        json!({"controller": {"kd": [1e-12, 0.0, 0.0, 0.0]}}),
    ];
    let mut ids = Vec::new();
    for patch in &patches {
        let mut overrides = patch.clone();
        overrides["simulation"] = json!({"duration_s": 40.0});
        let response = app
            .post_json(
                "/v1/runs",
                &json!({"preset": "paper", "controller": "pid", "overrides": overrides}),
            )
            .await;
        let status = response.status().as_u16();
        let body: Value = response.json().await.unwrap();
        match status {
            202 => ids.push((patch.clone(), body["id"].as_str().unwrap().to_string())),
            422 => assert!(body["field"].is_string(), "{patch}: {body}"),
            _ => panic!("{patch}: {status} {body}"),
        }
    }
    assert!(ids.len() >= 5, "most extremes are valid: {}", ids.len());
    for (patch, id) in ids {
        let run = app.wait_until_ended(&id).await;
        let ended_as_result = run["status"] == "done"
            && matches!(run["outcome"].as_str(), Some("completed" | "unstable"));
        let timed_out = run["status"] == "failed"
            && run["error"]
                .as_str()
                .is_some_and(|e| e.contains("wall-time limit"));
        assert!(ended_as_result || timed_out, "{patch}: {run}");
    }
    app.stop().await;
}

#[tokio::test]
async fn a_run_over_the_step_limit_is_refused_at_submission() {
    let app = spawn_app_with(|_| {}).await;
    let response = app
        .post_json(
            "/v1/runs",
            &json!({"preset": "paper", "overrides": {"simulation": {"duration_s": 3000.0, "step_s": 1e-4}}}),
        )
        .await;
    let body = assert_problem(response, 422, "scenario.simulation.step_s").await;
    assert!(body["rule"].as_str().unwrap().contains("steps"), "{body}");
    app.stop().await;
}
