//! The scenario document (DESIGN §1 `scenario`): JSON bytes in, a validated
//! [`Scenario`] out, or every problem at once, each with the JSON pointer of the field it is
//! about.
//!
//! Validation runs in three passes, all of which report every problem they find:
//! 1. JSON syntax (the pointer is the document root, the message gives line and column);
//! 2. the JSON Schema `api/schemas/scenario.schema.json` (types, ranges, required and unknown
//!    fields), checked with the `jsonschema` crate;
//! 3. the rules a schema cannot express ([`Scenario::check`]): consistent gradings, geometry
//!    that fits the box, levels that exist, a DEM step under the stability limit, and the
//!    limits that protect a shared server ([`Limits`]).
//!
//! Units: geometry, water levels, rates and times are prototype values; grains, contacts and
//! the pore fluid are the model's (grains are not scaled, DESIGN §2.4). [`scaling`] converts,
//! and a checked scenario's [`Scenario::model`] holds the runner's times, levels and gravity
//! in model units ([`schedule`]).
//!
//! The scenario layer owns the document and the building of worlds from it ([`build`]); it
//! uses the physics and must never import the runner, the tools or the service.

pub mod budget;
pub mod build;
pub mod ensemble;
pub mod presets;
pub mod scaling;
pub mod schedule;
pub mod screening;
pub mod spec;

use std::fmt;

use crate::physics::coupling::drag::DragLaw;
pub use budget::MemoryEstimate;
use scaling::Scaling;
pub use schedule::{LevelSchedule, ModelSchedule};
use spec::{Grading, Source, Spec};

/// The scenario schema (draft 2020-12), as served under `api/schemas`.
pub const SCHEMA: &str = include_str!("../../api/schemas/scenario.schema.json");

/// One problem with a document: where (a JSON pointer, RFC 6901; empty for the root) and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Problem {
    /// JSON pointer of the offending field.
    pub pointer: String,
    /// What is wrong, with the accepted range or values.
    pub reason: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let p = if self.pointer.is_empty() {
            "(document)"
        } else {
            &self.pointer
        };
        write!(f, "{p}: {}", self.reason)
    }
}

/// Every problem found in a document.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Invalid(pub Vec<Problem>);

impl fmt::Display for Invalid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} problem(s) in the scenario:", self.0.len())?;
        for p in &self.0 {
            writeln!(f, "  {p}")?;
        }
        Ok(())
    }
}

impl std::error::Error for Invalid {}

impl Invalid {
    /// The problems listed and, when `more` were left out, a last entry that counts them.
    fn capped(mut problems: Vec<Problem>, more: usize) -> Invalid {
        if more > 0 {
            problems.push(Problem {
                pointer: String::new(),
                reason: format!(
                    "and {more} more problem(s) not listed (the first {MAX_PROBLEMS} are)"
                ),
            });
        }
        Invalid(problems)
    }
}

/// Limits that protect a shared server; a local run may raise them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Most grains (generated or listed).
    pub max_particles: u64,
    /// Most simulated model time of the loading stages (s).
    pub max_model_time_s: f64,
    /// Largest estimated trajectory file (bytes).
    pub max_output_bytes: f64,
    /// Most fluid cells.
    pub max_fluid_cells: u64,
    /// Most particle-steps (grains × DEM steps, estimated from the stages' longest times).
    pub max_particle_steps: f64,
    /// Largest estimated peak memory of a run (bytes; [`MemoryEstimate`]).
    pub max_memory_bytes: f64,
}

impl Default for Limits {
    /// 2 million grains, 600 s of model time, 20 GB of trajectory, 200,000 fluid cells,
    /// 10¹² particle-steps (about a day on two cores at 1.2 × 10⁷ particle-steps/s) and 4 GiB
    /// of memory.
    fn default() -> Self {
        Limits {
            max_particles: 2_000_000,
            max_model_time_s: 600.0,
            max_output_bytes: 20e9,
            max_fluid_cells: 200_000,
            max_particle_steps: 1e12,
            max_memory_bytes: 4.0 * 1024.0 * 1024.0 * 1024.0,
        }
    }
}

impl Limits {
    /// These limits with no memory limit (for reading a stored scenario, whose admission was
    /// judged when it was submitted).
    pub fn without_memory(self) -> Limits {
        Limits {
            max_memory_bytes: f64::INFINITY,
            ..self
        }
    }
}

/// A validated scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// The document.
    pub spec: Spec,
    /// Its centrifuge scaling.
    pub scaling: Scaling,
    /// Grains the run will hold (estimated for a generated deposit).
    pub particles: u64,
    /// The DEM step's stability limit for the smallest grain (model s).
    pub dem_dt_limit_s: f64,
    /// The DEM step the run will use (model s).
    pub dem_dt_s: f64,
    /// Its times, loads and levels in model units.
    pub model: ModelSchedule,
    /// What `dem.inertia_scaling` does to the grains, when the scenario asks for it.
    pub inertia: Option<InertiaReport>,
}

/// What `dem.inertia_scaling` does to the grains the run will hold (drawn as the build draws
/// them, from the same seed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InertiaReport {
    /// Grains that integrate with a scaled mass.
    pub scaled: usize,
    /// Grains drawn.
    pub grains: usize,
    /// Mass the scaling adds, as a share of the grains' own.
    pub added_share: f64,
    /// The stability limit the step would have without it (model s).
    pub unscaled_limit_s: f64,
}

/// The most mass `dem.inertia_scaling` may add, as a share of the grains' own: 5 %.
///
/// The scaling leaves every force as it is and slows every acceleration of a scaled grain.
/// A quasi-static state (a settled deposit, a structure resting on it) does not depend on the
/// inertia at all; what does is the time scale of the deposit's dynamic response (a slide, a
/// grain ejected from the exit), which grows as the square root of the inertia: 5 % more mass
/// lengthens it by at most 2.5 %, less than the seed-to-seed spread of the failure head of the
/// presets (REPRODUCTION.md) and within the spread of the grains' densities in a real soil.
pub const MAX_ADDED_INERTIA: f64 = 0.05;

/// The largest `dem.step_fraction` without a warning: the default, the only one an ensemble
/// supports (at 0.3 the quick-levee ensemble's deposits never came to rest;
/// `tests/bench/step_ensemble.py`, BENCHMARKS.md).
pub const STEP_FRACTION_TRIED: f64 = AUTO_DT_SAFETY;

/// Safety factor of the automatic DEM step on the stability limit (as the physics layer).
pub const AUTO_DT_SAFETY: f64 = crate::physics::params::AUTO_DT_SAFETY;

/// Fewest median grain diameters along a fluid cell's edge that a scenario may have: below it
/// a cell is smaller than its grains (refused).
pub const MIN_CELL_D50: f64 = 1.0;

/// Fewest median grain diameters along a fluid cell's edge for which the unresolved
/// (volume-averaged) coupling is valid: the cells must hold several grains (CFDEM and most
/// CFD–DEM codes recommend at least 3–5 diameters). Below it `levee validate` and `levee run`
/// warn: with no viscous stress in the fluid, the drag on a grain then depends on the cell size
/// (a settling sphere ran 6 % fast at cells of 4 d after ten relaxation times and ever faster
/// later, and twice as fast at 2 d).
pub const RECOMMENDED_CELL_D50: f64 = 3.0;

/// The shortest edge of a fluid cell (model m) along an axis the flow resolves (x and z, and y
/// when the grid has more than one cell across), with the axis's name.
fn cell_edge(spec: &Spec, g: &spec::FluidGridSpec) -> (f64, &'static str) {
    let scaling = Scaling::new(spec.centrifuge.g_level);
    let d = &spec.domain;
    let top = g.height_m.unwrap_or(d.height_m);
    let edges = [
        (d.length_m / g.cells[0].max(1) as f64, "x", true),
        (d.width_m / g.cells[1].max(1) as f64, "y", g.cells[1] > 1),
        (top / g.cells[2].max(1) as f64, "z", true),
    ];
    edges
        .iter()
        .filter(|e| e.2)
        .map(|e| (scaling.length_to_model(e.0), e.1))
        .fold((f64::INFINITY, "x"), |a, b| if b.0 < a.0 { b } else { a })
}

/// Smallest grain diameter a scenario may have (model m): 10 µm, fine silt. Finer grains are
/// held together by surface forces the contact laws do not model, and their stability limit
/// needs steps no run could take.
pub const MIN_DIAMETER_M: f64 = 1e-5;

/// Fewest layers of the largest grains a deposit may be deep: a thinner layer is not a soil
/// with a porosity or a gradient to speak of.
pub const MIN_DEPOSIT_LAYERS: f64 = 3.0;

/// Most problems a report lists; the rest are counted in a last entry, so that a large bad
/// document gets a small answer.
pub const MAX_PROBLEMS: usize = 100;

/// Porosity assumed to estimate a generated deposit's grain count.
pub const DEPOSIT_POROSITY: f64 = 0.4;

impl Scenario {
    /// What is valid but outside the range in which the model is meant to work, each with its
    /// field and the reason: a step fraction of the run or of its preparation above the
    /// default, an inertia scaling that scales any grain, fluid cells under
    /// [`RECOMMENDED_CELL_D50`] median diameters, a deposit whose nominal top lies within one
    /// cell of the fluid grid's top (grains heaved above the grid leave the coupling), and
    /// clear water along the grid's top joining two levels.
    pub fn warnings(&self) -> Vec<Problem> {
        let mut out = Vec::new();
        if let Some(f) = self.spec.dem.step_fraction
            && f > STEP_FRACTION_TRIED
        {
            out.push(Problem {
                pointer: "/dem/step_fraction".into(),
                reason: format!(
                    "{f} of the stability limit is above the default {STEP_FRACTION_TRIED}, \
                     and the results move with it: at 0.3, twelve seeds of quick-levee never \
                     came to rest in the settling stages and no structure settled \
                     (BENCHMARKS.md)"
                ),
            });
        }
        if let Some(f) = self.spec.stages.settle_step_fraction
            && f > STEP_FRACTION_TRIED
        {
            out.push(Problem {
                pointer: "/stages/settle_step_fraction".into(),
                reason: format!(
                    "{f} of the stability limit is above {STEP_FRACTION_TRIED}, and the deposit \
                     it leaves is another: at 0.3, quick-levee's deposits never came to rest and \
                     packed denser (porosity 0.39 against 0.44, BENCHMARKS.md)"
                ),
            });
        }
        if let Some(r) = &self.inertia
            && r.scaled > 0
        {
            out.push(Problem {
                pointer: "/dem/inertia_scaling".into(),
                reason: format!(
                    "{} of {} grains integrate with a larger mass (+{:.2} % of the grains'), \
                     and the results are not shown to stay put: on 36 seeds of quick-levee a \
                     scaling adding 2.9 % failed 28 members against 21 (Gehan p = 0.08) and \
                     one adding 0.5 % brought the first settlement later (p = 0.03, \
                     BENCHMARKS.md); compare with an unscaled ensemble before relying on it",
                    r.scaled,
                    r.grains,
                    100.0 * r.added_share
                ),
            });
        }
        let Some(g) = &self.spec.fluid_grid else {
            return out;
        };
        let (edge, axis) = cell_edge(&self.spec, g);
        let d50 = build::median_diameter(&self.spec.soil.grading);
        if edge < RECOMMENDED_CELL_D50 * d50 {
            out.push(Problem {
                pointer: "/fluid_grid/cells".into(),
                reason: format!(
                    "the cells are {:.2} median grain diameters along {axis}, under the \
                     {RECOMMENDED_CELL_D50} d50 for which the volume-averaged coupling is valid: \
                     the drag on a grain depends on the cell size there (a settling sphere runs \
                     fast, twice as fast at 2 d)",
                    edge / d50
                ),
            });
        }
        if let Source::Deposit { depth_m, .. } = self.spec.soil.source {
            let top = g.height_m.unwrap_or(self.spec.domain.height_m);
            let dz = top / g.cells[2].max(1) as f64;
            if depth_m > top - dz {
                out.push(Problem {
                    pointer: "/fluid_grid/height_m".into(),
                    reason: format!(
                        "the deposit's nominal top ({depth_m} m) lies within one cell ({dz:.3} m) \
                         of the grid's top ({top} m): grains heaved above the top leave the \
                         coupling (buoyancy under the free water only, no drag)"
                    ),
                });
            }
        }
        out.extend(self.clear_water_path(g));
        out
    }

    /// A path of clear water along the grid's top between two top-face boundaries of
    /// different levels: over a structure whose top stands under the grid's top, or, with no
    /// structure between them, over a deposit whose top lies more than a cell under it.
    /// Nothing resists the flow there (no grains, no viscous stress, no free surface), so
    /// such a flow is outside the model: it can accelerate until the fluid's Courant limit
    /// ([`crate::physics::fluid::MAX_COURANT`]) stops the run, and its loads on a structure
    /// are not an overtopping flow's.
    fn clear_water_path(&self, g: &spec::FluidGridSpec) -> Option<Problem> {
        const OUTSIDE: &str = "nothing resists that flow (no grains, no viscous stress, no free \
             surface): overtopping is outside the model, the flow can accelerate until the \
             fluid's Courant limit stops the run, and its loads on a structure are not an \
             overtopping flow's";
        let spec = &self.spec;
        let top = g.height_m.unwrap_or(spec.domain.height_m);
        let dz = top / g.cells[2].max(1) as f64;
        // the tops are known before the run for a generated deposit only
        let Source::Deposit { depth_m: d, .. } = spec.soil.source else {
            return None;
        };
        let patches: Vec<(usize, f64, f64, &str)> = spec
            .boundaries
            .iter()
            .enumerate()
            .filter(|(_, b)| b.face == "z_max")
            .map(|(i, b)| {
                let x0 = b.from_m.map_or(f64::NEG_INFINITY, |f| f[0]);
                let x1 = b.to_m.map_or(f64::INFINITY, |t| t[0]);
                (i, x0, x1, b.level.as_str())
            })
            .collect();
        for (k, a) in patches.iter().enumerate() {
            for b in &patches[k + 1..] {
                if a.3 == b.3 {
                    continue;
                }
                // the stretch of the top between the two patches (empty where they overlap)
                let (lo, hi) = if a.2 <= b.1 { (a.2, b.1) } else { (b.2, a.1) };
                if lo > hi {
                    continue;
                }
                let between: Vec<(usize, &spec::Structure)> = spec
                    .structures
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| {
                        s.centre_x_m - 0.5 * s.length_m <= hi
                            && s.centre_x_m + 0.5 * s.length_m >= lo
                    })
                    .collect();
                let levels = || {
                    format!(
                        "the levels {:?} and {:?} (boundaries {} and {})",
                        a.3, b.3, a.0, b.0
                    )
                };
                if between.is_empty() {
                    if d < top - dz {
                        return Some(Problem {
                            pointer: "/fluid_grid/height_m".into(),
                            reason: format!(
                                "the deposit's nominal top ({d} m) lies more than a cell \
                                 ({dz:.3} m) under the grid's top ({top} m), and no structure \
                                 stands between {}: a layer of clear water joins them, and \
                                 {OUTSIDE}; lower the grid's top into the deposit's top cell",
                                levels()
                            ),
                        });
                    }
                } else if let Some((i, s)) =
                    between.iter().find(|(_, s)| d + s.height_m < top).copied()
                {
                    return Some(Problem {
                        pointer: "/fluid_grid/height_m".into(),
                        reason: format!(
                            "structure {i}'s top (about {:.2} m on the deposit) stands under the \
                             grid's top ({top} m) between {}: clear water over it joins \
                             them, and {OUTSIDE}; lower the grid's top under the structure's",
                            d + s.height_m,
                            levels()
                        ),
                    });
                }
            }
        }
        None
    }

    /// Parses and validates a document.
    pub fn parse(bytes: &[u8], limits: &Limits) -> Result<Scenario, Invalid> {
        let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| {
            Invalid(vec![Problem {
                pointer: String::new(),
                reason: format!("not valid JSON: {e}"),
            }])
        })?;
        let schema: serde_json::Value =
            serde_json::from_str(SCHEMA).expect("the bundled schema is JSON");
        let validator = jsonschema::validator_for(&schema).expect("the bundled schema compiles");
        let mut errors = validator.iter_errors(&value);
        let mut problems: Vec<Problem> = errors
            .by_ref()
            .take(MAX_PROBLEMS)
            .map(|e| Problem {
                pointer: e.instance_path().to_string(),
                reason: shorten(e.to_string()),
            })
            .collect();
        let more = errors.count();
        if !problems.is_empty() {
            problems.sort_by(|a, b| a.pointer.cmp(&b.pointer));
            return Err(Invalid::capped(problems, more));
        }
        let spec: Spec = serde_json::from_value(value).map_err(|e| {
            Invalid(vec![Problem {
                pointer: String::new(),
                reason: format!("does not match the scenario types: {e}"),
            }])
        })?;
        Scenario::check(spec, limits)
    }

    /// The rules beyond the schema, all reported together.
    pub fn check(mut spec: Spec, limits: &Limits) -> Result<Scenario, Invalid> {
        resolve_median(&mut spec);
        let mut p = Problems::default();
        let scaling = Scaling::new(spec.centrifuge.g_level);
        let (d_min, d_max) = rules::grading(&spec, &mut p);
        rules::periodic_width(&spec, scaling, d_max, &mut p);
        let (particles, deposit_top) = rules::particles(&spec, scaling, limits, &mut p);
        rules::structures(&spec, deposit_top, &mut p);
        rules::water_levels(&spec, &mut p);
        rules::fluid_grid(&spec, deposit_top, limits, &mut p);
        rules::bed_and_boundaries(&spec, &mut p);
        let (dt, limit, inertia) =
            rules::dem_step(&spec, limits, particles, (d_min, d_max), &mut p);
        rules::server_limits(&spec, scaling, limits, particles, &mut p);
        rules::work_and_memory(&spec, limits, particles, dt, &mut p);
        if p.0.is_empty() {
            Ok(Scenario {
                model: ModelSchedule::new(&spec, dt),
                spec,
                scaling,
                particles,
                dem_dt_limit_s: limit,
                dem_dt_s: dt,
                inertia,
            })
        } else {
            let more = p.1;
            Err(Invalid::capped(p.0, more))
        }
    }

    /// The scenario's identity: a hash (XXH3-64) of its checked document, which a run writes
    /// into its checkpoints' headers so that a resume of another scenario is refused.
    pub fn identity(&self) -> u64 {
        let bytes = serde_json::to_vec(&self.spec).expect("a scenario serialises");
        xxhash_rust::xxh3::xxh3_64(&bytes)
    }

    /// The drag law named by the document.
    pub fn drag(&self) -> DragLaw {
        DragLaw::ALL
            .into_iter()
            .find(|l| l.name() == self.spec.pore_fluid.drag)
            .unwrap_or_default()
    }
}

/// The problems found so far (the first [`MAX_PROBLEMS`]) and a count of the rest.
#[derive(Default)]
struct Problems(Vec<Problem>, usize);

impl Problems {
    fn bad(&mut self, pointer: &str, reason: String) {
        if self.0.len() < MAX_PROBLEMS {
            self.0.push(Problem {
                pointer: pointer.into(),
                reason,
            });
        } else {
            self.1 += 1;
        }
    }
}

/// The rules a schema cannot state, in the order [`Scenario::check`] applies them; each adds
/// its problems.
mod rules {
    use super::*;

    /// The grading's consistency; the smallest and largest diameters (model m).
    pub(super) fn grading(spec: &Spec, p: &mut Problems) -> (f64, f64) {
        let (lo, hi) = grading_range(spec, p);
        let listed = match &spec.soil.source {
            Source::List { spheres } => spheres
                .iter()
                .enumerate()
                .find(|(_, q)| q.diameter_m.is_nan() || q.diameter_m < MIN_DIAMETER_M)
                .map(|(k, q)| (k, q.diameter_m)),
            _ => None,
        };
        if lo.is_nan() || lo < MIN_DIAMETER_M {
            let ptr = match &spec.soil.grading {
                Grading::Uniformity { .. } => "/soil/grading/d_min_m",
                Grading::Curve { .. } => "/soil/grading/points/0/diameter_m",
                Grading::Single { .. } => "/soil/grading/diameter_m",
            };
            p.bad(
                ptr,
                format!(
                    "{lo:e} m is finer than the finest grains a scenario may have \
                     ({MIN_DIAMETER_M:e} m, fine silt): finer grains are bound by surface \
                     forces the contact laws do not model, and their time step is too short \
                     to run"
                ),
            );
        }
        if let Some((k, d)) = listed {
            p.bad(
                &format!("/soil/source/spheres/{k}/diameter_m"),
                format!(
                    "{d:e} m is finer than the finest grains a scenario may have \
                     ({MIN_DIAMETER_M:e} m)"
                ),
            );
        }
        (lo, hi)
    }

    fn grading_range(spec: &Spec, p: &mut Problems) -> (f64, f64) {
        match &spec.soil.grading {
            Grading::Uniformity {
                d_min_m,
                d_max_m,
                uniformity_coefficient,
                ..
            } => {
                if d_min_m >= d_max_m {
                    p.bad(
                        "/soil/grading/d_max_m",
                        format!("d_max_m {d_max_m} must exceed d_min_m {d_min_m}"),
                    );
                } else if *uniformity_coefficient > d_max_m / d_min_m {
                    p.bad(
                        "/soil/grading/uniformity_coefficient",
                        format!(
                            "a uniformity coefficient of {uniformity_coefficient} needs d60/d10 \
                         above the whole size range d_max/d_min = {:.3}",
                            d_max_m / d_min_m
                        ),
                    );
                }
                (*d_min_m, *d_max_m)
            }
            Grading::Curve { points } => {
                for k in 1..points.len() {
                    if points[k].diameter_m <= points[k - 1].diameter_m {
                        p.bad(
                            &format!("/soil/grading/points/{k}/diameter_m"),
                            "diameters must increase along the curve".into(),
                        );
                    }
                    if points[k].percent_finer < points[k - 1].percent_finer {
                        p.bad(
                            &format!("/soil/grading/points/{k}/percent_finer"),
                            "percent finer must not decrease along the curve".into(),
                        );
                    }
                }
                let last = points.len() - 1;
                if points[last].percent_finer != 100.0 {
                    p.bad(
                        &format!("/soil/grading/points/{last}/percent_finer"),
                        "the curve must end at 100 % finer".into(),
                    );
                }
                let lo = points
                    .iter()
                    .map(|q| q.diameter_m)
                    .fold(f64::INFINITY, f64::min);
                let hi = points.iter().map(|q| q.diameter_m).fold(0.0, f64::max);
                (lo, hi)
            }
            Grading::Single { diameter_m } => (*diameter_m, *diameter_m),
        }
    }

    /// A periodic width must hold more than two neighbour cut-offs (largest diameter plus the
    /// skin, which is at most 10 % of the largest diameter).
    pub(super) fn periodic_width(spec: &Spec, scaling: Scaling, d_max: f64, p: &mut Problems) {
        let d = &spec.domain;
        if d.periodic_width && scaling.length_to_model(d.width_m) <= 2.2 * d_max {
            p.bad(
                "/domain/width_m",
                format!(
                    "a periodic width of {} m ({:.4e} m in the model) must exceed 2.2 largest \
                 diameters ({:.4e} m); widen the strip or set periodic_width to false",
                    d.width_m,
                    scaling.length_to_model(d.width_m),
                    2.2 * d_max
                ),
            );
        }
    }

    /// The grains the run will hold (estimated for a generated deposit) against the server's
    /// limit, and the deposit's top (prototype m; 0 for a lattice or a list).
    pub(super) fn particles(
        spec: &Spec,
        scaling: Scaling,
        limits: &Limits,
        p: &mut Problems,
    ) -> (u64, f64) {
        let d = &spec.domain;
        let model = |x: f64| scaling.length_to_model(x);
        let box_volume = model(d.length_m) * model(d.width_m) * model(d.height_m);
        let mean_volume = build::mean_grain_volume(&spec.soil.grading);
        let mut deposit_top = 0.0;
        let particles: u64 = match &spec.soil.source {
            Source::Deposit {
                depth_m,
                particle_count,
            } => {
                deposit_top = *depth_m;
                if *depth_m > d.height_m {
                    p.bad(
                        "/soil/source/depth_m",
                        format!(
                            "the deposit ({depth_m} m) is deeper than the domain ({} m)",
                            d.height_m
                        ),
                    );
                }
                let d_max = build::max_diameter(&spec.soil.grading);
                if model(*depth_m) < MIN_DEPOSIT_LAYERS * d_max {
                    p.bad(
                        "/soil/source/depth_m",
                        format!(
                            "a deposit {depth_m} m deep ({:.3e} m in the model) is less than \
                             {MIN_DEPOSIT_LAYERS} of its largest grains ({d_max:.3e} m): too \
                             thin to be a soil layer",
                            model(*depth_m)
                        ),
                    );
                }
                let fill =
                    (1.0 - DEPOSIT_POROSITY) * box_volume * (depth_m / d.height_m) / mean_volume;
                if let Some(n) = particle_count {
                    // the depth the given grains fill at the assumed porosity
                    let filled = *n as f64 / fill * depth_m;
                    if filled < 0.1 * depth_m {
                        p.bad(
                            "/soil/source/particle_count",
                            format!(
                                "{n} grains of this grading fill about {filled:.3e} m of the \
                                 {depth_m} m asked (porosity {DEPOSIT_POROSITY}), less than a \
                                 tenth: give about {:.0} grains or leave particle_count out",
                                fill.round()
                            ),
                        );
                    }
                }
                particle_count.unwrap_or(fill.round().max(1.0) as u64)
            }
            Source::Lattice { counts } => counts.iter().product(),
            Source::List { spheres } => spheres.len() as u64,
        };
        if particles > limits.max_particles {
            let ptr = match &spec.soil.source {
                Source::Deposit {
                    particle_count: Some(_),
                    ..
                } => "/soil/source/particle_count",
                Source::Deposit { .. } => "/soil/source/depth_m",
                Source::Lattice { .. } => "/soil/source/counts",
                Source::List { .. } => "/soil/source/spheres",
            };
            p.bad(
                ptr,
                format!(
                    "{particles} grains exceed this server's limit of {}",
                    limits.max_particles
                ),
            );
        }

        (particles, deposit_top)
    }

    /// Each structure inside the domain, on the deposit, apart from the others (a structure
    /// spans the domain's width, so two overlap where their lengths do).
    pub(super) fn structures(spec: &Spec, deposit_top: f64, p: &mut Problems) {
        let d = &spec.domain;
        let span = |s: &spec::Structure| {
            (
                s.centre_x_m - 0.5 * s.length_m,
                s.centre_x_m + 0.5 * s.length_m,
            )
        };
        for (j, b) in spec.structures.iter().enumerate() {
            let (b0, b1) = span(b);
            if let Some(i) = spec.structures[..j].iter().position(|a| {
                let (a0, a1) = span(a);
                a0 < b1 && b0 < a1
            }) {
                let (a0, a1) = span(&spec.structures[i]);
                p.bad(
                    &format!("/structures/{j}/centre_x_m"),
                    format!(
                        "structure {j} (x = {b0} to {b1} m) overlaps structure {i} (x = {a0} \
                         to {a1} m): structures span the domain's width and must stand apart"
                    ),
                );
            }
        }
        for (i, s) in spec.structures.iter().enumerate() {
            if s.interface.is_some() && s.representation == spec::Representation::SphereClump {
                p.bad(
                    &format!("/structures/{i}/interface"),
                    "an interface is the contact of a box: a sphere clump touches the soil \
                     with the soil's contact (set representation to \"box\", or leave the \
                     interface out)"
                        .into(),
                );
            }
            let (a, b) = (
                s.centre_x_m - 0.5 * s.length_m,
                s.centre_x_m + 0.5 * s.length_m,
            );
            if a < 0.0 || b > d.length_m {
                p.bad(
                    &format!("/structures/{i}/centre_x_m"),
                    format!(
                        "the structure spans x = {a} to {b} m, outside the domain (0 to {} m)",
                        d.length_m
                    ),
                );
            }
            if deposit_top + s.height_m > d.height_m {
                p.bad(
                    &format!("/structures/{i}/height_m"),
                    format!(
                        "on the deposit ({deposit_top} m) the structure's top ({} m) is above \
                     the domain ({} m)",
                        deposit_top + s.height_m,
                        d.height_m
                    ),
                );
            }
        }
    }

    /// Each water level's rise: a hydrograph or a rate with a maximum.
    pub(super) fn water_levels(spec: &Spec, p: &mut Problems) {
        for (name, w) in &spec.water_levels {
            let ptr = format!("/water_levels/{}", pointer_escape(name));
            if let Some(h) = &w.hydrograph {
                if w.rise_rate_pa_s != 0.0 || w.max_m.is_some() {
                    p.bad(
                        &format!("{ptr}/hydrograph"),
                        "a hydrograph sets the level over time: leave out rise_rate_pa_s and max_m"
                            .into(),
                    );
                }
                if h.len() < 2 {
                    p.bad(
                        &format!("{ptr}/hydrograph"),
                        format!("a hydrograph needs at least two points, not {}", h.len()),
                    );
                }
                for (k, pt) in h.iter().enumerate() {
                    if !pt.time_s.is_finite() || pt.time_s < 0.0 {
                        p.bad(
                            &format!("{ptr}/hydrograph/{k}/time_s"),
                            format!(
                                "{} s: times count from the start of the rise, at 0 or later",
                                pt.time_s
                            ),
                        );
                    }
                    if k > 0 && pt.time_s <= h[k - 1].time_s {
                        p.bad(
                            &format!("{ptr}/hydrograph/{k}/time_s"),
                            format!(
                                "{} s does not follow {} s: times must increase",
                                pt.time_s,
                                h[k - 1].time_s
                            ),
                        );
                    }
                    if !pt.level_m.is_finite() || pt.level_m < 0.0 {
                        p.bad(
                            &format!("{ptr}/hydrograph/{k}/level_m"),
                            format!("{} m: a level is a height above the floor", pt.level_m),
                        );
                    }
                }
            }
            if w.rise_rate_pa_s != 0.0 && w.max_m.is_none() {
                p.bad(
                    &format!("{ptr}/max_m"),
                    "a rising level needs a maximum".into(),
                );
            }
            let rho_g = spec.pore_fluid.density_kg_m3 * crate::constants::STANDARD_GRAVITY;
            let rise = w.rise_duration_s(rho_g);
            if w.hydrograph.is_none()
                && w.rise_rate_pa_s > 0.0
                && w.max_m.is_some_and(|m| m > w.initial_m)
                && (rise.is_nan() || rise < spec.probes.interval_s)
            {
                p.bad(
                    &format!("{ptr}/rise_rate_pa_s"),
                    format!(
                        "at {:e} Pa/s the level reaches its maximum in {rise:.3e} s, within one \
                         probe interval ({} s): the rise would be a jump no probe sees; use a \
                         rate of at most {:.4e} Pa/s or a shorter probe interval",
                        w.rise_rate_pa_s,
                        spec.probes.interval_s,
                        w.rise_rate_pa_s * rise / spec.probes.interval_s
                    ),
                );
            }
            if let Some(m) = w.max_m
                && w.rise_rate_pa_s > 0.0
                && m < w.initial_m
            {
                p.bad(
                    &format!("{ptr}/max_m"),
                    format!("max_m {m} is below initial_m {}", w.initial_m),
                );
            }
        }
    }

    /// The fluid grid's top between the deposit and the domain's top, and its cells against
    /// the grains.
    pub(super) fn fluid_grid(spec: &Spec, deposit_top: f64, limits: &Limits, p: &mut Problems) {
        let d = &spec.domain;
        if let Some(g) = &spec.fluid_grid
            && let Some(h) = g.height_m
        {
            if h > d.height_m {
                p.bad(
                    "/fluid_grid/height_m",
                    format!(
                        "the grid's top ({h} m) is above the domain ({} m)",
                        d.height_m
                    ),
                );
            } else if h <= deposit_top {
                p.bad(
                    "/fluid_grid/height_m",
                    format!(
                        "the grid must reach above the deposit ({deposit_top} m) by at least \
                     one layer of free water"
                    ),
                );
            }
        }
        if let Some(g) = &spec.fluid_grid {
            let cells: u64 = g.cells.iter().map(|&c| c as u64).product();
            if cells > limits.max_fluid_cells {
                p.bad(
                    "/fluid_grid/cells",
                    format!(
                        "{} × {} × {} = {cells} fluid cells exceed this server's limit of {}",
                        g.cells[0], g.cells[1], g.cells[2], limits.max_fluid_cells
                    ),
                );
            }
            let (edge, axis) = cell_edge(spec, g);
            let d50 = build::median_diameter(&spec.soil.grading);
            if edge < MIN_CELL_D50 * d50 {
                p.bad(
                    "/fluid_grid/cells",
                    format!(
                        "the cells are {:.2} median grain diameters along {axis} ({:.4e} m \
                     against d50 {d50:.4e} m, model): a cell smaller than a grain has no \
                     porosity to speak of; use fewer cells (the coupling is meant for \
                     cells of at least {RECOMMENDED_CELL_D50} d50)",
                        edge / d50,
                        edge,
                    ),
                );
            }
        }
    }

    /// A fixed bed must be settled before it is frozen; boundaries name existing levels, lie
    /// under the water and span a positive area; the drag law exists.
    pub(super) fn bed_and_boundaries(spec: &Spec, p: &mut Problems) {
        let d = &spec.domain;
        if spec.soil.frozen && matches!(spec.soil.source, Source::Deposit { .. }) {
            p.bad(
                "/soil/frozen",
                "a deposit is generated as a loose lattice and settles in the settle_1g and \
             settle_ng stages, which a frozen bed skips: frozen, it would stay where it was \
             generated (porosity about 0.7). For a fixed bed list the settled grains \
             (source kind list, model coordinates: a settled run's grains) or use a \
             lattice; or leave frozen false"
                    .into(),
            );
        }
        if !spec.boundaries.is_empty() && spec.fluid_grid.is_none() {
            p.bad(
                "/boundaries",
                "water-level boundaries need a fluid_grid".into(),
            );
        }
        for (i, b) in spec.boundaries.iter().enumerate() {
            if !spec.water_levels.contains_key(&b.level) {
                let names: Vec<&str> = spec.water_levels.keys().map(|s| s.as_str()).collect();
                p.bad(
                    &format!("/boundaries/{i}/level"),
                    format!("no water level named {:?} (defined: {names:?})", b.level),
                );
            }
            // A top-face level below the grid's top would be a seepage face at the top (the
            // fluid clamps the boundary's water level to the face): the water would stand at
            // the grid's top, higher than the scenario says.
            if let (Some(g), Some(w)) = (&spec.fluid_grid, spec.water_levels.get(&b.level))
                && b.face == "z_max"
            {
                let top = g.height_m.unwrap_or(d.height_m);
                let lowest = w.hydrograph.as_ref().map_or(w.initial_m, |h| {
                    h.iter().map(|p| p.level_m).fold(f64::INFINITY, f64::min)
                });
                if lowest < top {
                    p.bad(
                        &format!("/boundaries/{i}/level"),
                        format!(
                            "water level {:?} goes down to {lowest} m, below the top of the fluid \
                         grid ({top} m) that this boundary holds at it: the grid must lie \
                         under the water (a top face above its level acts as a seepage face \
                         at the grid's top); lower /fluid_grid/height_m to at most {lowest} m",
                            b.level
                        ),
                    );
                }
            }
            if let (Some(f), Some(t)) = (b.from_m, b.to_m) {
                for k in 0..2 {
                    if f[k] >= t[k] {
                        p.bad(
                            &format!("/boundaries/{i}/to_m/{k}"),
                            format!("to_m[{k}] = {} must exceed from_m[{k}] = {}", t[k], f[k]),
                        );
                    }
                }
            }
        }
        if DragLaw::ALL
            .iter()
            .all(|l| l.name() != spec.pore_fluid.drag)
        {
            p.bad("/pore_fluid/drag", "unknown drag law".into());
        }
    }

    /// The DEM step against the stability limit; the step and the limit (model s), and what
    /// the inertia scaling does.
    pub(super) fn dem_step(
        spec: &Spec,
        limits: &Limits,
        particles: u64,
        (d_min, d_max): (f64, f64),
        p: &mut Problems,
    ) -> (f64, f64, Option<InertiaReport>) {
        // the DEM step: the damped single-contact limit of two of the smallest grains that
        // the scenario makes (a deposit's are drawn as the build draws them, from the same
        // seed), 2/ω₀ (√(1 + ζ²) − ζ) with ω₀ = √(k/m*) and ζ the damping ratio of the
        // restitution
        let drawn = match &spec.soil.source {
            Source::Deposit { .. } if particles <= limits.max_particles => Some(
                build::sample_diameters(&spec.soil.grading, particles as usize, spec.seed),
            ),
            Source::List { spheres } => Some(spheres.iter().map(|q| q.diameter_m).collect()),
            _ => None,
        };
        let smallest = match (&drawn, &spec.soil.source) {
            (Some(d), Source::Deposit { .. }) => d.iter().copied().fold(d_max, f64::min),
            (Some(d), _) => d.iter().copied().fold(f64::INFINITY, f64::min).min(d_max),
            (None, _) => d_min,
        };
        let limit_at = |d: f64| {
            let m = spec.soil.density_kg_m3 * std::f64::consts::PI / 6.0 * d.powi(3);
            stability_limit_of(spec, m, d)
        };
        let unscaled = limit_at(smallest);
        let (limit, inertia) = match &spec.dem.inertia_scaling {
            None => (unscaled, None),
            Some(sc) => {
                let d0 = sc.min_diameter_m;
                let ds = drawn.unwrap_or_else(|| vec![smallest]);
                let own: f64 = ds.iter().map(|d| d.powi(3)).sum();
                let added: f64 = ds.iter().map(|d| (d0.powi(3) - d.powi(3)).max(0.0)).sum();
                let report = InertiaReport {
                    scaled: ds.iter().filter(|&&d| d < d0).count(),
                    grains: ds.len(),
                    added_share: added / own,
                    unscaled_limit_s: unscaled,
                };
                if report.added_share.is_nan() || report.added_share > MAX_ADDED_INERTIA {
                    p.bad(
                        "/dem/inertia_scaling/min_diameter_m",
                        format!(
                            "grains finer than {d0} m are {:.1} % of the {} drawn and scaling \
                             them adds {:.2} % to the grains' mass, above the limit of {:.0} % \
                             (the time scale of the deposit's dynamic response grows as the \
                             square root of its inertia); choose a smaller diameter",
                            100.0 * report.scaled as f64 / report.grains.max(1) as f64,
                            report.grains,
                            100.0 * report.added_share,
                            100.0 * MAX_ADDED_INERTIA
                        ),
                    );
                }
                (limit_at(smallest.max(d0)), Some(report))
            }
        };
        (spec_step(spec, limit, smallest, d_min, p), limit, inertia)
    }

    /// The damped single-contact limit of two grains of mass `m` (kg) and diameter `d` (m).
    fn stability_limit_of(spec: &Spec, m: f64, d: f64) -> f64 {
        // the physics layer's own limit (its damping for the restitution, its pair masses),
        // so that a step accepted here is one the run accepts
        let k = spec.soil.contact.normal_stiffness_n_m;
        let contact = crate::physics::dem::contact::ContactProps::linear(
            k,
            spec.soil.contact.shear_stiffness_n_m,
            spec.soil.contact.friction,
            crate::physics::dem::contact::Damping::Restitution(spec.soil.contact.restitution),
        );
        let pair = crate::physics::params::ContactTable::single(contact).compile();
        let grains = crate::physics::world::stability_limit(&pair, false, m, 0.5 * d, true).0;
        // a grain on a box structure: the box is the partner of infinite mass and radius
        let boxes: Vec<_> = (0..spec.structures.len())
            .filter(|&i| spec.structures[i].representation == spec::Representation::Box)
            .map(|i| {
                crate::physics::dem::contact::PairParams::from_props(&build::interface_of(spec, i))
            })
            .collect();
        let on_box = crate::physics::world::stability_limit(&boxes, false, m, 0.5 * d, false).0;
        grains.min(on_box)
    }

    /// The step of `spec` against the stability `limit` of its smallest grain (m).
    fn spec_step(spec: &Spec, limit: f64, smallest: f64, d_min: f64, p: &mut Problems) -> f64 {
        let k = spec.soil.contact.normal_stiffness_n_m;
        let fraction = spec.dem.step_fraction.unwrap_or(AUTO_DT_SAFETY);
        if spec.dem.dt_s.is_some() && spec.dem.step_fraction.is_some() {
            p.bad(
                "/dem/step_fraction",
                "give dt_s (a step) or step_fraction (the automatic step's share of the \
                 stability limit), not both"
                    .into(),
            );
        }
        let dt = spec.dem.dt_s.unwrap_or(fraction * limit);
        if !(limit.is_finite() && limit > 0.0) {
            p.bad(
                "/soil/contact/normal_stiffness_n_m",
                format!(
                    "the stability limit of the smallest grain ({smallest:.3e} m, k_n {k} N/m) is \
                     {limit:e} s: no step can integrate these contacts"
                ),
            );
        } else if dt > limit {
            p.bad(
                "/dem/dt_s",
                format!(
                    "{dt:.3e} s is above the stability limit {limit:.3e} s of the smallest grain \
                 ({d_min} m, k_n {k} N/m{}); use at most {limit:.3e} s or leave it automatic",
                    match &spec.dem.inertia_scaling {
                        Some(sc) => format!(
                            ", integrated with the mass of a {} m grain",
                            sc.min_diameter_m
                        ),
                        None => String::new(),
                    }
                ),
            );
        }
        dt
    }

    /// The server's limits on the work (particle-steps) and on the estimated peak memory.
    pub(super) fn work_and_memory(
        spec: &Spec,
        limits: &Limits,
        particles: u64,
        dt: f64,
        p: &mut Problems,
    ) {
        let members = budget::structure_members(spec);
        if particles as f64 + members > limits.max_particles as f64 && members > 0.0 {
            p.bad(
                "/structures",
                format!(
                    "the structures' clumps would have {members:.0} member spheres (a structure \
                     spans the domain's width with members a tenth of its smaller side): with \
                     the {particles} grains that exceeds this server's limit of {} spheres; \
                     narrow the domain",
                    limits.max_particles
                ),
            );
        }
        let steps = budget::model_time_s(spec) / dt;
        let work = steps * (particles as f64 + members);
        if dt > 0.0 && (work.is_nan() || work > limits.max_particle_steps) {
            p.bad(
                "/dem/dt_s",
                format!(
                    "about {steps:.3e} DEM steps of {dt:.3e} s for the stages' longest model \
                     time, {work:.3e} particle-steps with {particles} grains: above this \
                     server's limit of {:.1e} (coarser grains, fewer grains or shorter stages)",
                    limits.max_particle_steps
                ),
            );
        }
        let m = budget::memory(spec, particles);
        if m.total().is_nan() || m.total() > limits.max_memory_bytes {
            let parts = [
                (m.grains + m.frames, "/soil/source"),
                (m.fluid, "/fluid_grid/cells"),
                (m.history, "/probes/interval_s"),
            ];
            let ptr = parts
                .iter()
                .fold((f64::NEG_INFINITY, "/soil/source"), |a, b| {
                    if b.0 > a.0 { *b } else { a }
                })
                .1;
            p.bad(
                ptr,
                format!(
                    "the run would need about {}, above this server's limit of {:.0} MB per job",
                    m.describe(),
                    limits.max_memory_bytes / (1024.0 * 1024.0)
                ),
            );
        }
    }

    /// The server's limits: loading time and output size.
    pub(super) fn server_limits(
        spec: &Spec,
        scaling: Scaling,
        limits: &Limits,
        particles: u64,
        p: &mut Problems,
    ) {
        let mut rise_time: f64 = 0.0;
        let rho_g = spec.pore_fluid.density_kg_m3 * crate::constants::STANDARD_GRAVITY;
        for w in spec.water_levels.values() {
            rise_time = rise_time.max(w.rise_duration_s(rho_g));
        }
        let model_time = scaling.time_to_model(
            rise_time + spec.stages.seepage_time_s + 3.0 * spec.stages.settle_max_time_s,
        );
        if model_time > limits.max_model_time_s {
            p.bad(
                "/stages/settle_max_time_s",
                format!(
                    "the stages and the rise add up to {model_time:.1} s of model time, above \
                 this server's limit of {} s",
                    limits.max_model_time_s
                ),
            );
        }
        let frames = (rise_time + spec.stages.seepage_time_s) / spec.output.particles_interval_s;
        let bytes = frames * particles as f64 * 20.0;
        if bytes > limits.max_output_bytes {
            p.bad(
                "/output/particles_interval_s",
                format!(
                    "about {:.1} GB of particle frames (above the limit of {:.1} GB): use a \
                 longer interval",
                    bytes / 1e9,
                    limits.max_output_bytes / 1e9
                ),
            );
        }
    }
}

/// Fills in the default median of a `uniformity` grading (see [`Grading::Uniformity`]): for
/// a deposit with a depth and a particle count, the median with which that many grains fill
/// that depth of the box at [`DEPOSIT_POROSITY`].
fn resolve_median(spec: &mut Spec) {
    let scaling = Scaling::new(spec.centrifuge.g_level);
    let d = &spec.domain;
    let area = scaling.length_to_model(d.length_m) * scaling.length_to_model(d.width_m);
    let Source::Deposit {
        depth_m,
        particle_count: Some(n),
    } = spec.soil.source
    else {
        return;
    };
    if let Grading::Uniformity {
        d_min_m,
        d_max_m,
        uniformity_coefficient,
        d50_m: d50_m @ None,
    } = &mut spec.soil.grading
        && n > 0
        && *d_min_m > 0.0
        && d_max_m > d_min_m
        && *uniformity_coefficient >= 1.0
        && area > 0.0
    {
        let v = (1.0 - DEPOSIT_POROSITY) * area * scaling.length_to_model(depth_m) / n as f64;
        *d50_m = Some(build::d50_for_mean_volume(
            *d_min_m,
            *d_max_m,
            *uniformity_coefficient,
            v,
        ));
    }
}

/// Most characters of one problem's reason (a schema error quotes the value it is about, which
/// may be the whole document).
const MAX_REASON_CHARS: usize = 400;

fn shorten(mut reason: String) -> String {
    if let Some((cut, _)) = reason.char_indices().nth(MAX_REASON_CHARS) {
        reason.truncate(cut);
        reason.push_str(" … (shortened)");
    }
    reason
}

/// Escapes a JSON pointer token (RFC 6901).
pub fn pointer_escape(s: &str) -> String {
    s.replace('~', "~0").replace('/', "~1")
}
