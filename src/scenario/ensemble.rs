//! Ensemble documents: a scenario with an `ensemble` member beside its fields
//! (`api/schemas/ensemble.schema.json`), parsed into its members, each a validated
//! [`Scenario`] with its own seed and its own draw of the perturbed fields.
//!
//! A granular bed under a structure is chaotic, so one run is one sample; an ensemble is the
//! unit a fragility curve is made of. Validation reports every problem at once, as for a
//! scenario: the scenario's own (pointers at the document's root), the `ensemble` member's
//! (pointers under `/ensemble`), and every member that its draws make invalid (pointed at the
//! perturbation, with the member, its seed and the value it drew).
//!
//! Draws: member `k`'s value of perturbation `j` comes from a generator seeded with
//! `sampling_seed`, `k` and `j` alone, so adding members or perturbations leaves the earlier
//! members' draws as they were. A bounded normal or log-normal is sampled by its inverse
//! distribution function between the bounds' probabilities (a truncated distribution, no
//! rejection loop).

use rand_core::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, Normal};

use super::{Invalid, Limits, MAX_PROBLEMS, Problem, Scenario};

/// The ensemble schema (draft 2020-12), as served under `api/schemas`.
pub const SCHEMA: &str = include_str!("../../api/schemas/ensemble.schema.json");

/// The `ensemble` member of a document.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleSpec {
    /// How many members.
    pub members: usize,
    /// The members' seeds; the scenario's seed plus 0, 1, 2, … when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seeds: Option<Vec<u64>>,
    /// Seed of the draws.
    #[serde(default)]
    pub sampling_seed: u64,
    /// The perturbed fields.
    #[serde(default)]
    pub perturb: Vec<Perturbation>,
}

/// One scenario field drawn per member.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Perturbation {
    /// JSON pointer of the field.
    pub field: String,
    /// `normal`, `lognormal` or `uniform`.
    pub distribution: String,
    /// Normal: mean.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<f64>,
    /// Normal: standard deviation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sd: Option<f64>,
    /// Log-normal: median.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub median: Option<f64>,
    /// Log-normal: standard deviation of the logarithm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    /// Uniform: lower end; otherwise a lower bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<f64>,
    /// Uniform: upper end; otherwise an upper bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
}

/// The smallest probability the bounds of a truncated distribution may hold.
const MIN_BOUNDED_PROBABILITY: f64 = 1e-6;

impl Perturbation {
    /// The value for a uniform number `u` in [0, 1): the inverse distribution function at
    /// `u`, between the bounds' probabilities for a bounded normal or log-normal.
    pub fn quantile(&self, u: f64) -> f64 {
        match self.normal() {
            None => {
                let (a, b) = (self.min.unwrap_or(0.0), self.max.unwrap_or(1.0));
                a + u * (b - a)
            }
            Some((mu, sigma, lo, hi)) => {
                let (fa, fb) = bound_probabilities(mu, sigma, lo, hi);
                let p = (fa + u * (fb - fa)).clamp(1e-300, 1.0 - 1e-16);
                // the quantile's last bits may step past a bound
                let x = (mu + sigma * std_normal().inverse_cdf(p))
                    .clamp(lo.unwrap_or(f64::NEG_INFINITY), hi.unwrap_or(f64::INFINITY));
                if self.distribution == "lognormal" {
                    x.exp()
                } else {
                    x
                }
            }
        }
    }

    /// The normal behind a normal or log-normal draw (of the value, or of its logarithm):
    /// mean, standard deviation and the bounds on the same scale; none for a uniform draw.
    fn normal(&self) -> Option<(f64, f64, Option<f64>, Option<f64>)> {
        match self.distribution.as_str() {
            "uniform" => None,
            "lognormal" => {
                let ln = |m: f64| if m > 0.0 { m.ln() } else { f64::NEG_INFINITY };
                Some((
                    self.median.unwrap_or(1.0).ln(),
                    self.beta.unwrap_or(1.0),
                    self.min.filter(|m| *m > 0.0).map(f64::ln),
                    self.max.map(ln),
                ))
            }
            _ => Some((
                self.mean.unwrap_or(0.0),
                self.sd.unwrap_or(1.0),
                self.min,
                self.max,
            )),
        }
    }

    /// The probability the bounds hold (1 without bounds).
    fn bounded_probability(&self) -> f64 {
        self.normal().map_or(1.0, |(mu, sigma, lo, hi)| {
            let (fa, fb) = bound_probabilities(mu, sigma, lo, hi);
            fb - fa
        })
    }
}

/// The normal (`mu`, `sigma`) distribution function at the bounds `lo` and `hi` (0 and 1
/// where there is none).
fn bound_probabilities(mu: f64, sigma: f64, lo: Option<f64>, hi: Option<f64>) -> (f64, f64) {
    let n = std_normal();
    (
        lo.map_or(0.0, |a| n.cdf((a - mu) / sigma)),
        hi.map_or(1.0, |b| n.cdf((b - mu) / sigma)),
    )
}

fn std_normal() -> Normal {
    Normal::new(0.0, 1.0).expect("the standard normal exists")
}

/// A uniform number in [0, 1) for member `k`'s draw of perturbation `j`.
pub fn uniform_draw(sampling_seed: u64, k: usize, j: usize) -> f64 {
    let mut key = Vec::with_capacity(24);
    key.extend_from_slice(&sampling_seed.to_le_bytes());
    key.extend_from_slice(&(k as u64).to_le_bytes());
    key.extend_from_slice(&(j as u64).to_le_bytes());
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(xxhash_rust::xxh3::xxh3_64(&key));
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

/// A value a member drew.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Drawn {
    /// The field's JSON pointer.
    pub field: String,
    /// The value.
    pub value: f64,
}

/// One member: its place, seed, draws, document and validated scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct Member {
    /// Its index (0-based).
    pub index: usize,
    /// Its seed.
    pub seed: u64,
    /// What it drew, in the order of `perturb`.
    pub drawn: Vec<Drawn>,
    /// Its scenario document (the ensemble's scenario with its seed and draws).
    pub document: serde_json::Value,
    /// The validated scenario.
    pub scenario: Scenario,
}

impl Member {
    /// The folder name of the member's run within an ensemble's folder: `m0007-s8`.
    pub fn folder(&self) -> String {
        format!("m{:04}-s{}", self.index, self.seed)
    }
}

/// A validated ensemble.
#[derive(Clone, Debug, PartialEq)]
pub struct Ensemble {
    /// The scenario's name.
    pub name: String,
    /// The `ensemble` member.
    pub spec: EnsembleSpec,
    /// The members, in index order.
    pub members: Vec<Member>,
}

/// Limits of an ensemble (a shared server's; a local run may raise them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnsembleLimits {
    /// Most members in one ensemble.
    pub max_members: usize,
}

impl Default for EnsembleLimits {
    /// 1,000 members.
    fn default() -> Self {
        EnsembleLimits { max_members: 1000 }
    }
}

/// Whether a document is an ensemble document (an object with an `ensemble` member).
pub fn is_ensemble(bytes: &[u8]) -> bool {
    serde_json::from_slice::<serde_json::Value>(bytes)
        .ok()
        .is_some_and(|v| v.get("ensemble").is_some())
}

impl Ensemble {
    /// Parses and validates an ensemble document: every problem of the scenario, of the
    /// `ensemble` member and of the members' scenarios at once.
    pub fn parse(
        bytes: &[u8],
        limits: &Limits,
        ens_limits: &EnsembleLimits,
    ) -> Result<Ensemble, Invalid> {
        let mut value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| {
            Invalid(vec![Problem {
                pointer: String::new(),
                reason: format!("not valid JSON: {e}"),
            }])
        })?;
        let Some(ens_value) = value.as_object_mut().and_then(|o| o.remove("ensemble")) else {
            return Err(Invalid(vec![Problem {
                pointer: "/ensemble".into(),
                reason: "an ensemble document is a scenario with an `ensemble` object beside \
                         its fields; there is none"
                    .into(),
            }]));
        };
        let mut problems = schema_problems(&ens_value);
        let base_bytes = serde_json::to_vec(&value).expect("a JSON value serialises");
        let base = match Scenario::parse(&base_bytes, limits) {
            Ok(s) => Some(s),
            Err(Invalid(p)) => {
                problems.extend(p);
                None
            }
        };
        if !problems.is_empty() {
            return Err(Invalid(problems));
        }
        let spec: EnsembleSpec = serde_json::from_value(ens_value).map_err(|e| {
            Invalid(vec![Problem {
                pointer: "/ensemble".into(),
                reason: format!("does not match the ensemble types: {e}"),
            }])
        })?;
        let base = base.expect("no problems: the scenario is valid");
        rules(&spec, &base, ens_limits, &mut problems);
        if !problems.is_empty() {
            return Err(Invalid(problems));
        }
        let members = members(&spec, &value, &base, limits)?;
        Ok(Ensemble {
            name: base.spec.name.clone(),
            spec,
            members,
        })
    }
}

/// The `ensemble` member's problems with its schema, pointers under `/ensemble`.
fn schema_problems(v: &serde_json::Value) -> Vec<Problem> {
    let schema: serde_json::Value =
        serde_json::from_str(SCHEMA).expect("the bundled ensemble schema is JSON");
    let validator =
        jsonschema::validator_for(&schema).expect("the bundled ensemble schema compiles");
    let mut out: Vec<Problem> = validator
        .iter_errors(v)
        .take(MAX_PROBLEMS)
        .map(|e| Problem {
            pointer: format!("/ensemble{}", e.instance_path()),
            reason: super::shorten(e.to_string()),
        })
        .collect();
    out.sort_by(|a, b| a.pointer.cmp(&b.pointer));
    out
}

/// The rules beyond the schema: the members' count and seeds, and each perturbation's field
/// (a real-valued field of the scenario, named once) and parameters.
fn rules(spec: &EnsembleSpec, base: &Scenario, lim: &EnsembleLimits, out: &mut Vec<Problem>) {
    let mut bad = |pointer: String, reason: String| out.push(Problem { pointer, reason });
    if spec.members > lim.max_members {
        bad(
            "/ensemble/members".into(),
            format!(
                "{} members; at most {} an ensemble here",
                spec.members, lim.max_members
            ),
        );
    }
    if let Some(seeds) = &spec.seeds {
        if seeds.len() != spec.members {
            bad(
                "/ensemble/seeds".into(),
                format!(
                    "{} seeds for {} members: give one a member, or none",
                    seeds.len(),
                    spec.members
                ),
            );
        }
        let mut sorted = seeds.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1])
            && spec.perturb.is_empty()
        {
            bad(
                "/ensemble/seeds".into(),
                format!(
                    "seed {} is given twice with nothing perturbed: the members would be the \
                     same run",
                    w[0]
                ),
            );
        }
    } else if base.spec.seed.checked_add(spec.members as u64).is_none() {
        bad(
            "/seed".into(),
            "the scenario's seed plus the member count passes 2^64 - 1: give /ensemble/seeds"
                .into(),
        );
    }
    let full = serde_json::to_value(&base.spec).expect("a scenario serialises");
    for (j, p) in spec.perturb.iter().enumerate() {
        let at = |f: &str| format!("/ensemble/perturb/{j}/{f}");
        if p.field == "/seed" {
            bad(
                at("field"),
                "the seed is set by /ensemble/seeds, not drawn".into(),
            );
        } else {
            match full.pointer(&p.field) {
                Some(serde_json::Value::Number(n)) if n.is_f64() => {}
                Some(serde_json::Value::Number(_)) => bad(
                    at("field"),
                    format!(
                        "{} is a whole number: only real-valued fields are drawn",
                        p.field
                    ),
                ),
                Some(_) => bad(
                    at("field"),
                    format!("{} is not a number of the scenario", p.field),
                ),
                None => bad(
                    at("field"),
                    format!(
                        "the scenario has no field {} (a pointer such as /soil/contact/friction)",
                        p.field
                    ),
                ),
            }
        }
        if let Some(k) = spec.perturb[..j].iter().position(|q| q.field == p.field) {
            bad(
                at("field"),
                format!("{} is drawn by /ensemble/perturb/{k} already", p.field),
            );
        }
        if let (Some(a), Some(b)) = (p.min, p.max)
            && a >= b
        {
            bad(at("max"), format!("max {b} is not above min {a}"));
        }
        if p.distribution == "lognormal" && p.max.is_some_and(|m| m <= 0.0) {
            bad(
                at("max"),
                "a log-normal value is positive: max must be above 0".into(),
            );
        }
        if p.min.zip(p.max).is_none_or(|(a, b)| a < b) && p.distribution != "uniform" {
            let held = p.bounded_probability();
            if held < MIN_BOUNDED_PROBABILITY {
                bad(
                    at("min"),
                    format!(
                        "the bounds hold {held:.1e} of the distribution (at least \
                         {MIN_BOUNDED_PROBABILITY:.0e}): widen them or move the centre"
                    ),
                );
            }
        }
    }
}

/// Sets the value at `pointer` in `doc`, creating the objects on the way that the document
/// leaves out (the scenario's defaults fill their other fields); an array element must exist.
fn set_pointer(doc: &mut serde_json::Value, pointer: &str, value: f64) -> Result<(), String> {
    let tokens: Vec<String> = pointer
        .split('/')
        .skip(1)
        .map(|t| t.replace("~1", "/").replace("~0", "~"))
        .collect();
    let mut at = doc;
    for (i, t) in tokens.iter().enumerate() {
        let last = i + 1 == tokens.len();
        at = match at {
            serde_json::Value::Object(o) => {
                if last {
                    o.insert(t.clone(), value.into());
                    return Ok(());
                }
                o.entry(t.clone())
                    .or_insert_with(|| serde_json::Value::Object(Default::default()))
            }
            serde_json::Value::Array(a) => {
                let k: usize = t
                    .parse()
                    .map_err(|_| format!("{t:?} is not an index of an array"))?;
                let len = a.len();
                let slot = a
                    .get_mut(k)
                    .ok_or_else(|| format!("index {k} is past the array's {len} elements"))?;
                if last {
                    *slot = value.into();
                    return Ok(());
                }
                slot
            }
            _ => return Err(format!("{t:?} is inside a value that is not an object")),
        };
    }
    Err("the pointer names the document itself".into())
}

/// The members: each the scenario with its seed and draws, validated; every member that its
/// draws make invalid is a problem at the perturbation (or at the seeds).
fn members(
    spec: &EnsembleSpec,
    base_doc: &serde_json::Value,
    base: &Scenario,
    limits: &Limits,
) -> Result<Vec<Member>, Invalid> {
    let mut out = Vec::with_capacity(spec.members);
    let mut problems = Vec::new();
    let mut more = 0usize;
    for k in 0..spec.members {
        let seed = match &spec.seeds {
            Some(s) => s[k],
            None => base.spec.seed + k as u64,
        };
        let mut doc = base_doc.clone();
        doc["seed"] = seed.into();
        let mut drawn = Vec::with_capacity(spec.perturb.len());
        for (j, p) in spec.perturb.iter().enumerate() {
            let value = p.quantile(uniform_draw(spec.sampling_seed, k, j));
            if let Err(why) = set_pointer(&mut doc, &p.field, value) {
                problems.push(Problem {
                    pointer: format!("/ensemble/perturb/{j}/field"),
                    reason: format!("{}: {why}", p.field),
                });
            }
            drawn.push(Drawn {
                field: p.field.clone(),
                value,
            });
        }
        let bytes = serde_json::to_vec(&doc).expect("a JSON value serialises");
        match Scenario::parse(&bytes, limits) {
            Ok(scenario) => out.push(Member {
                index: k,
                seed,
                drawn,
                document: doc,
                scenario,
            }),
            Err(Invalid(ps)) => {
                let what = drawn
                    .iter()
                    .map(|d| format!("{} = {}", d.field, d.value))
                    .collect::<Vec<_>>()
                    .join(", ");
                for p in ps {
                    // the problem's field, when drawn, points at its perturbation
                    let pointer = spec
                        .perturb
                        .iter()
                        .position(|q| p.pointer.starts_with(&q.field))
                        .map_or_else(
                            || {
                                if p.pointer.is_empty() {
                                    "/ensemble".to_string()
                                } else {
                                    p.pointer.clone()
                                }
                            },
                            |j| format!("/ensemble/perturb/{j}"),
                        );
                    if problems.len() < MAX_PROBLEMS {
                        problems.push(Problem {
                            pointer,
                            reason: format!(
                                "member {k} (seed {seed}{}{what}): {}: {}",
                                if what.is_empty() { "" } else { ", " },
                                if p.pointer.is_empty() {
                                    "(document)"
                                } else {
                                    &p.pointer
                                },
                                p.reason
                            ),
                        });
                    } else {
                        more += 1;
                    }
                }
            }
        }
    }
    if problems.is_empty() {
        Ok(out)
    } else {
        Err(Invalid::capped(problems, more))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pointer_is_set_through_objects_the_document_leaves_out() {
        let mut v = serde_json::json!({"a": {"b": 1.0}, "s": [{"x": 1.0}]});
        set_pointer(&mut v, "/a/c/d", 2.5).unwrap();
        set_pointer(&mut v, "/s/0/x", 3.0).unwrap();
        assert_eq!(v["a"]["c"]["d"], 2.5);
        assert_eq!(v["s"][0]["x"], 3.0);
        assert!(set_pointer(&mut v, "/s/1/x", 3.0).is_err());
    }

    #[test]
    fn quantiles_of_the_distributions() {
        let normal = Perturbation {
            field: "/x".into(),
            distribution: "normal".into(),
            mean: Some(10.0),
            sd: Some(2.0),
            median: None,
            beta: None,
            min: None,
            max: None,
        };
        // the normal's 0.975 quantile is the mean plus 1.959964 sd
        assert!((normal.quantile(0.975) - (10.0 + 2.0 * 1.959_964)).abs() < 1e-5);
        assert!((normal.quantile(0.5) - 10.0).abs() < 1e-12);
        // truncated to [10, ∞): u = 0.5 is the median of the upper half, the 0.75 quantile
        let upper = Perturbation {
            min: Some(10.0),
            ..normal.clone()
        };
        assert!((upper.quantile(0.5) - (10.0 + 2.0 * 0.674_490)).abs() < 1e-5);
        assert!((upper.quantile(0.0) - 10.0).abs() < 1e-12);
        let lognormal = Perturbation {
            distribution: "lognormal".into(),
            mean: None,
            sd: None,
            median: Some(2000.0),
            beta: Some(0.1),
            ..normal.clone()
        };
        assert!((lognormal.quantile(0.5) - 2000.0).abs() < 1e-9);
        assert!(
            (lognormal.quantile(0.841_344_746) - 2000.0 * 0.1f64.exp()).abs() < 1e-4,
            "the 0.8413 quantile is one beta above the median"
        );
        let uniform = Perturbation {
            distribution: "uniform".into(),
            mean: None,
            sd: None,
            min: Some(1.0),
            max: Some(3.0),
            ..normal
        };
        assert_eq!(uniform.quantile(0.25), 1.5);
    }

    #[test]
    fn draws_depend_on_the_seed_member_and_perturbation_only() {
        let a = uniform_draw(7, 3, 1);
        assert_eq!(a, uniform_draw(7, 3, 1));
        assert_ne!(a, uniform_draw(7, 3, 0));
        assert_ne!(a, uniform_draw(7, 2, 1));
        assert_ne!(a, uniform_draw(8, 3, 1));
        let mean = (0..4000).map(|k| uniform_draw(1, k, 0)).sum::<f64>() / 4000.0;
        assert!((mean - 0.5).abs() < 0.015, "mean of 4000 draws {mean}");
    }
}
