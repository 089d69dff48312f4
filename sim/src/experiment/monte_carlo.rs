//! Monte Carlo experiments: N samples of a scenario, each with its own seed and drawn parameters.
//!
//! Sample `i`'s randomness depends on the spec's `seed` S and on `i` only: a ChaCha8 generator
//! keyed by `ChaCha8Rng::seed_from_u64(S)` and set to stream `i`. Word 0 of that stream gives the
//! sample's scenario seed; the `vary` entry with path P draws from word position
//! (1 + h(P) mod 2³⁵)·2³² of it, h the 64-bit FNV-1a hash of P's bytes. So every controller and
//! every grid point of an experiment sees the same N samples (common random numbers), and adding,
//! removing or reordering an entry of `vary` changes no other entry's draw. (Two paths whose
//! blocks coincide would draw the same numbers; validation refuses that case.)

use rand::distr::{Distribution as _, Uniform};
use rand::{Rng as _, RngExt as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;
use rand_distr::{LogNormal, Normal};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::SpecError;

/// Words of a sample's stream reserved for each `vary` entry: far more than any draw consumes.
const WORDS_PER_ENTRY: u128 = 1 << 32;
/// Blocks of [`WORDS_PER_ENTRY`] words a path may hash to: (2³⁵ + 1)·2³² words fit in the 2⁶⁸
/// words of a ChaCha stream.
const ENTRY_BLOCKS: u64 = 1 << 35;

/// Where in a sample's stream the entry with `path` starts: a function of the path only.
fn word_position(path: &str) -> u128 {
    let hash = path.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, byte| {
        (h ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    (1 + u128::from(hash % ENTRY_BLOCKS)) * WORDS_PER_ENTRY
}

/// `"monte_carlo": {"runs": N, "seed": S, "vary": [...]}` of an experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonteCarloSpec {
    /// Samples per controller (and per grid point).
    pub runs: usize,
    /// Seed of every draw; the same seed gives the same samples.
    pub seed: u64,
    /// Parameters drawn per sample; may be empty (then samples differ only in their seed).
    #[serde(default)]
    pub vary: Vec<Variation>,
    /// For the service: store the traces of the first K samples of each column only (metrics
    /// are kept for all); `None` keeps every trace.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_traces: Option<usize>,
}

/// One drawn parameter: a JSON pointer into the scenario and its distribution. Only the fields
/// of the named distribution may be given.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variation {
    /// JSON pointer (RFC 6901) to a number of the scenario, e.g. `/payloads/0/shape/density_kg_m3`.
    pub path: String,
    /// `normal` (mean, std), `uniform` (low, high: [low, high)), `log_normal` (mu, sigma: of ln x),
    /// or `choice` (values: one of them, equally likely).
    pub distribution: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub low: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub high: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mu: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub values: Option<Vec<f64>>,
}

/// A validated distribution.
#[derive(Debug, Clone, PartialEq)]
pub enum Distribution {
    Normal {
        mean: f64,
        std: f64,
    },
    /// Uniform on [low, high).
    Uniform {
        low: f64,
        high: f64,
    },
    /// exp(N(mu, sigma²)).
    LogNormal {
        mu: f64,
        sigma: f64,
    },
    /// One of `values`, each with probability 1/len.
    Choice(Vec<f64>),
}

/// The distribution names `distribution` accepts.
pub const DISTRIBUTIONS: [&str; 4] = ["normal", "uniform", "log_normal", "choice"];

/// The fields each distribution takes, beside `path` and `distribution`.
fn parameters_of(distribution: &str) -> &'static [&'static str] {
    match distribution {
        "normal" => &["mean", "std"],
        "uniform" => &["low", "high"],
        "log_normal" => &["mu", "sigma"],
        _ => &["values"],
    }
}

/// One Monte Carlo sample: its index, scenario seed and the value drawn for each `vary` entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub index: usize,
    pub seed: u64,
    /// `(path, value)` in the order of `vary`.
    pub values: Vec<(String, f64)>,
}

impl Variation {
    fn given(&self) -> [(&'static str, bool); 7] {
        [
            ("mean", self.mean.is_some()),
            ("std", self.std.is_some()),
            ("low", self.low.is_some()),
            ("high", self.high.is_some()),
            ("mu", self.mu.is_some()),
            ("sigma", self.sigma.is_some()),
            ("values", self.values.is_some()),
        ]
    }

    /// The distribution, or an error naming the field (relative to this entry).
    pub fn distribution(&self) -> Result<Distribution, SpecError> {
        let name = self.distribution.as_str();
        if !DISTRIBUTIONS.contains(&name) {
            return Err(SpecError::new(
                "distribution",
                format!("must be one of {}", DISTRIBUTIONS.join(", ")),
            ));
        }
        let wanted = parameters_of(name);
        if let Some((field, _)) = self
            .given()
            .into_iter()
            .find(|(field, given)| *given && !wanted.contains(field))
        {
            return Err(SpecError::new(
                field,
                format!(
                    "is not a parameter of {name} (it takes {})",
                    wanted.join(", ")
                ),
            ));
        }
        let required = |field: &str, value: Option<f64>| {
            let value = value.ok_or_else(|| SpecError::new(field, format!("{name} needs it")))?;
            crate::error::check::finite(field, value)?;
            Ok::<f64, SpecError>(value)
        };
        match name {
            "normal" => {
                let (mean, std) = (required("mean", self.mean)?, required("std", self.std)?);
                crate::error::check::non_negative("std", std)?;
                Ok(Distribution::Normal { mean, std })
            }
            "uniform" => {
                let (low, high) = (required("low", self.low)?, required("high", self.high)?);
                if low >= high {
                    return Err(SpecError::new("high", "must be greater than low"));
                }
                Ok(Distribution::Uniform { low, high })
            }
            "log_normal" => {
                let (mu, sigma) = (required("mu", self.mu)?, required("sigma", self.sigma)?);
                crate::error::check::non_negative("sigma", sigma)?;
                Ok(Distribution::LogNormal { mu, sigma })
            }
            _ => {
                let values = self
                    .values
                    .as_ref()
                    .ok_or_else(|| SpecError::new("values", "choice needs it"))?;
                if values.is_empty() {
                    return Err(SpecError::new("values", "must hold at least one value"));
                }
                for (j, value) in values.iter().enumerate() {
                    crate::error::check::finite(&format!("values[{j}]"), *value)?;
                }
                Ok(Distribution::Choice(values.clone()))
            }
        }
    }
}

impl Distribution {
    /// One draw. Every distribution here is portable: the same generator state gives the same
    /// value on every platform.
    pub fn draw(&self, rng: &mut ChaCha8Rng) -> f64 {
        match self {
            Distribution::Normal { mean, std } => Normal::new(*mean, *std)
                .expect("validated: finite mean, std >= 0")
                .sample(rng),
            Distribution::Uniform { low, high } => Uniform::new(*low, *high)
                .expect("validated: low < high, both finite")
                .sample(rng),
            Distribution::LogNormal { mu, sigma } => LogNormal::new(*mu, *sigma)
                .expect("validated: finite mu, sigma >= 0")
                .sample(rng),
            Distribution::Choice(values) => values[rng.random_range(0..values.len())],
        }
    }
}

/// A spec checked against the scenario it varies: ready to draw samples.
#[derive(Debug, Clone, PartialEq)]
pub struct MonteCarlo {
    pub runs: usize,
    pub seed: u64,
    /// `(path, distribution)` per `vary` entry.
    pub vary: Vec<(String, Distribution)>,
}

impl MonteCarloSpec {
    /// Checks the spec against `scenario` (the JSON of the scenario it varies): `runs` in
    /// 1..=`max_runs`, each path a JSON pointer to a number of the scenario, named once, and each
    /// distribution valid. Errors name the field relative to the spec (`vary[0].std`).
    pub fn validate(&self, scenario: &Value, max_runs: usize) -> Result<MonteCarlo, SpecError> {
        if self.runs == 0 || self.runs > max_runs {
            return Err(SpecError::new(
                "runs",
                format!("must be 1 to {max_runs} samples"),
            ));
        }
        let mut vary = Vec::with_capacity(self.vary.len());
        for (k, variation) in self.vary.iter().enumerate() {
            let within = |e: SpecError| e.within(&format!("vary[{k}]"));
            check_path(scenario, &variation.path).map_err(within)?;
            if let Some(first) = self.vary[..k].iter().position(|v| v.path == variation.path) {
                return Err(within(SpecError::new(
                    "path",
                    format!("repeats vary[{first}].path; each parameter may be drawn once"),
                )));
            }
            let position = word_position(&variation.path);
            if let Some(first) = self.vary[..k]
                .iter()
                .position(|v| word_position(&v.path) == position)
            {
                return Err(within(SpecError::new(
                    "path",
                    format!(
                        "shares its random stream with vary[{first}].path (a hash collision); vary another pointer spelling"
                    ),
                )));
            }
            let distribution = variation.distribution().map_err(within)?;
            vary.push((variation.path.clone(), distribution));
        }
        Ok(MonteCarlo {
            runs: self.runs,
            seed: self.seed,
            vary,
        })
    }
}

/// A path must be a JSON pointer to a number of the scenario; the scenario seed is not drawn.
fn check_path(scenario: &Value, path: &str) -> Result<(), SpecError> {
    if !path.starts_with('/') {
        return Err(SpecError::new(
            "path",
            "must be a JSON pointer such as /payloads/0/shape/density_kg_m3",
        ));
    }
    if path == "/seed" {
        return Err(SpecError::new(
            "path",
            "the scenario seed of each sample is derived from monte_carlo.seed",
        ));
    }
    if !scenario.pointer(path).is_some_and(Value::is_number) {
        return Err(SpecError::new(
            "path",
            format!("{path} must point to a number of the scenario"),
        ));
    }
    Ok(())
}

impl MonteCarlo {
    /// The generator of sample `index`, at the start of its stream.
    fn stream(&self, index: usize) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(index as u64);
        rng
    }

    /// Sample `index` (0-based): a function of the spec's seed and `index` only.
    pub fn sample(&self, index: usize) -> Sample {
        let mut rng = self.stream(index);
        let seed = rng.next_u64();
        let values = self
            .vary
            .iter()
            .map(|(path, distribution)| {
                rng.set_word_pos(word_position(path));
                (path.clone(), distribution.draw(&mut rng))
            })
            .collect();
        Sample {
            index,
            seed,
            values,
        }
    }

    /// Every sample, in index order.
    pub fn samples(&self) -> Vec<Sample> {
        (0..self.runs).map(|index| self.sample(index)).collect()
    }
}

impl Sample {
    /// Writes the drawn values into `scenario` (JSON) and, where the scenario has a top-level
    /// `seed`, the sample's seed. An integral draw into an integer field stays an integer.
    pub fn apply(&self, scenario: &mut Value) {
        for (path, value) in &self.values {
            if let Some(slot) = scenario.pointer_mut(path) {
                *slot = number_like(slot, *value);
            }
        }
        if let Some(seed) = scenario.get_mut("seed") {
            *seed = Value::from(self.seed);
        }
    }

    /// `#i`: the run's label within its controller's (or grid point's) column.
    pub fn label(&self) -> String {
        format!("#{}", self.index)
    }
}

/// `value` as JSON of the same kind as `slot`: an integer where `slot` is one and `value` is
/// integral, a float otherwise.
fn number_like(slot: &Value, value: f64) -> Value {
    let integral = value.fract() == 0.0 && value.abs() < 2f64.powi(53);
    if integral && slot.is_u64() && value >= 0.0 {
        Value::from(value as u64)
    } else if integral && slot.is_i64() {
        Value::from(value as i64)
    } else {
        serde_json::json!(value)
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;
    use statrs::distribution::{ChiSquared, ContinuousCDF, LogNormal, Normal};

    use super::*;

    fn scenario() -> Value {
        json!({"payloads": [{"mass_kg": 2.0, "count": 3}], "controller": {"kp": [1.0, 2.0]}})
    }

    fn spec(vary: Vec<Variation>) -> MonteCarloSpec {
        MonteCarloSpec {
            runs: 10_000,
            seed: 7,
            vary,
            keep_traces: None,
        }
    }

    fn normal(path: &str, mean: f64, std: f64) -> Variation {
        Variation {
            path: path.into(),
            distribution: "normal".into(),
            mean: Some(mean),
            std: Some(std),
            ..Default::default()
        }
    }

    fn draws(variation: Variation) -> Vec<f64> {
        let mc = spec(vec![variation]).validate(&scenario(), 10_000).unwrap();
        mc.samples().iter().map(|s| s.values[0].1).collect()
    }

    /// Kolmogorov–Smirnov statistic of `values` against `cdf`.
    fn ks_statistic(mut values: Vec<f64>, cdf: impl Fn(f64) -> f64) -> f64 {
        values.sort_by(f64::total_cmp);
        let n = values.len() as f64;
        values
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let f = cdf(x);
                (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
            })
            .fold(0.0, f64::max)
    }

    /// The KS critical value at α = 0.001 (asymptotic: √(−ln(α/2)/2)/√n).
    fn ks_critical(n: usize) -> f64 {
        (-(0.001f64 / 2.0).ln() / 2.0).sqrt() / (n as f64).sqrt()
    }

    #[test]
    fn normal_draws_pass_a_ks_test() {
        let values = draws(normal("/payloads/0/mass_kg", 2.0, 0.3));
        let reference = Normal::new(2.0, 0.3).unwrap();
        let d = ks_statistic(values, |x| reference.cdf(x));
        assert!(d < ks_critical(10_000), "D = {d}");
    }

    #[test]
    fn uniform_draws_pass_a_ks_test() {
        let values = draws(Variation {
            path: "/controller/kp/1".into(),
            distribution: "uniform".into(),
            low: Some(-1.0),
            high: Some(3.0),
            ..Default::default()
        });
        assert!(values.iter().all(|v| (-1.0..3.0).contains(v)));
        let d = ks_statistic(values, |x| ((x + 1.0) / 4.0).clamp(0.0, 1.0));
        assert!(d < ks_critical(10_000), "D = {d}");
    }

    #[test]
    fn log_normal_draws_pass_a_ks_test() {
        let values = draws(Variation {
            path: "/payloads/0/mass_kg".into(),
            distribution: "log_normal".into(),
            mu: Some(0.5),
            sigma: Some(0.25),
            ..Default::default()
        });
        let reference = LogNormal::new(0.5, 0.25).unwrap();
        let d = ks_statistic(values, |x| reference.cdf(x));
        assert!(d < ks_critical(10_000), "D = {d}");
    }

    /// A choice is discrete, so it is checked with Pearson's χ² test (α = 0.001) instead of KS.
    #[test]
    fn choice_draws_are_equally_likely() {
        let options = [1.0, 2.0, 5.0, 7.0];
        let values = draws(Variation {
            path: "/payloads/0/count".into(),
            distribution: "choice".into(),
            values: Some(options.to_vec()),
            ..Default::default()
        });
        let expected = values.len() as f64 / options.len() as f64;
        let chi2: f64 = options
            .iter()
            .map(|o| {
                let count = values.iter().filter(|v| *v == o).count() as f64;
                (count - expected).powi(2) / expected
            })
            .sum();
        let critical = ChiSquared::new(3.0).unwrap().inverse_cdf(0.999);
        assert!(chi2 < critical, "χ² = {chi2} ≥ {critical}");
        assert_eq!(values.iter().filter(|v| !options.contains(v)).count(), 0);
    }

    #[test]
    fn samples_are_a_function_of_the_seed_and_index_only() {
        let mass = normal("/payloads/0/mass_kg", 2.0, 0.3);
        let gain = normal("/controller/kp/0", 1.0, 0.1);
        let a = spec(vec![mass.clone(), gain.clone()])
            .validate(&scenario(), 10_000)
            .unwrap();
        // Another scenario (another controller) with the same spec: the same samples.
        let other = json!({"payloads": [{"mass_kg": 9.0}], "controller": {"kp": [5.0], "x": 1}});
        let b = spec(vec![mass.clone(), gain.clone()])
            .validate(&other, 10_000)
            .unwrap();
        assert_eq!(a.sample(42), b.sample(42));
        assert_eq!(a.sample(42), a.sample(42));
        // Reordering or dropping an entry leaves the other entry's draw and the seed alone.
        let reordered = spec(vec![gain.clone(), mass.clone()])
            .validate(&scenario(), 10_000)
            .unwrap();
        let alone = spec(vec![mass]).validate(&scenario(), 10_000).unwrap();
        assert_eq!(reordered.sample(3).values[1], a.sample(3).values[0]);
        assert_eq!(alone.sample(3).values[0], a.sample(3).values[0]);
        assert_eq!(alone.sample(3).seed, a.sample(3).seed);
        // Samples differ from each other, and another seed changes them.
        assert_ne!(a.sample(0).values, a.sample(1).values);
        assert_ne!(a.sample(0).seed, a.sample(1).seed);
        let mut reseeded = a.clone();
        reseeded.seed = 8;
        assert_ne!(reseeded.sample(0).values, a.sample(0).values);
        assert_ne!(reseeded.sample(0).seed, a.sample(0).seed);
    }

    #[test]
    fn a_sample_writes_its_values_and_its_seed_into_the_scenario() {
        let mc = spec(vec![
            normal("/payloads/0/mass_kg", 2.0, 0.3),
            Variation {
                path: "/payloads/0/count".into(),
                distribution: "choice".into(),
                values: Some(vec![4.0]),
                ..Default::default()
            },
        ])
        .validate(&scenario(), 10_000)
        .unwrap();
        let sample = mc.sample(5);
        let mut with_seed = scenario();
        with_seed["seed"] = json!(0);
        sample.apply(&mut with_seed);
        assert_eq!(
            with_seed["payloads"][0]["mass_kg"],
            json!(sample.values[0].1)
        );
        assert_eq!(
            with_seed["payloads"][0]["count"],
            json!(4),
            "stays an integer"
        );
        assert_eq!(with_seed["seed"], json!(sample.seed));
        let mut without_seed = scenario();
        sample.apply(&mut without_seed);
        assert!(
            without_seed.get("seed").is_none(),
            "no seed field is invented"
        );
    }

    fn field_of(spec: &MonteCarloSpec) -> String {
        spec.validate(&scenario(), 100).unwrap_err().field
    }

    #[test]
    fn every_rule_names_its_field() {
        let mut too_many = spec(vec![]);
        too_many.runs = 101;
        assert_eq!(field_of(&too_many), "runs");
        too_many.runs = 0;
        assert_eq!(field_of(&too_many), "runs");
        let one = |variation: Variation| {
            let mut s = spec(vec![variation]);
            s.runs = 10;
            field_of(&s)
        };
        let mut unknown = normal("/payloads/0/mass_kg", 1.0, 1.0);
        unknown.distribution = "gamma".into();
        assert_eq!(one(unknown), "vary[0].distribution");
        assert_eq!(one(normal("/payloads/0/mass_kg", 1.0, -0.1)), "vary[0].std");
        assert_eq!(
            one(normal("/payloads/0/mass_kg", f64::NAN, 1.0)),
            "vary[0].mean"
        );
        assert_eq!(one(normal("payloads/0/mass_kg", 1.0, 1.0)), "vary[0].path");
        assert_eq!(one(normal("/payloads/0/name", 1.0, 1.0)), "vary[0].path");
        assert_eq!(one(normal("/controller/kp", 1.0, 1.0)), "vary[0].path");
        assert_eq!(one(normal("/payloads/3/mass_kg", 1.0, 1.0)), "vary[0].path");
        let mut extra = normal("/payloads/0/mass_kg", 1.0, 1.0);
        extra.low = Some(0.0);
        assert_eq!(one(extra), "vary[0].low");
        let uniform = |low, high| Variation {
            path: "/payloads/0/mass_kg".into(),
            distribution: "uniform".into(),
            low: Some(low),
            high: Some(high),
            ..Default::default()
        };
        assert_eq!(one(uniform(1.0, 1.0)), "vary[0].high");
        let missing = Variation {
            path: "/payloads/0/mass_kg".into(),
            distribution: "log_normal".into(),
            mu: Some(0.0),
            ..Default::default()
        };
        assert_eq!(one(missing), "vary[0].sigma");
        let empty = Variation {
            path: "/payloads/0/mass_kg".into(),
            distribution: "choice".into(),
            values: Some(vec![]),
            ..Default::default()
        };
        assert_eq!(one(empty), "vary[0].values");
        let mut repeated = spec(vec![
            normal("/payloads/0/mass_kg", 1.0, 1.0),
            uniform(0.0, 1.0),
        ]);
        repeated.runs = 10;
        assert_eq!(field_of(&repeated), "vary[1].path");
        let mut seed = json!({"seed": 1});
        seed["x"] = json!(1.0);
        let drawn_seed = MonteCarloSpec {
            runs: 1,
            seed: 1,
            vary: vec![normal("/seed", 1.0, 1.0)],
            keep_traces: None,
        };
        assert_eq!(
            drawn_seed.validate(&seed, 10).unwrap_err().field,
            "vary[0].path"
        );
    }
}
