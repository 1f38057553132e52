//! Drives a scenario through its stages (DESIGN §2.5), samples the probes, and writes the
//! outputs of DESIGN §3.1: `summary.json`, `probes.csv` and `trajectory.mcap` (for now the
//! probe channel only; the MCAP issue adds the rest).
//!
//! Stages, each named in the outputs with its wall time:
//! 1. `settle_1g`: the generated grains fall from their loose lattice at 1 g and settle (dry,
//!    with PFC local damping 0.3, a preparation device) until their mean speed is below the
//!    scenario's threshold or the stage's time limit;
//! 2. `settle_ng`: the same at N g;
//! 3. `place_structure`: each structure is placed on the deposit surface, its base where a
//!    vertical drop first touches a grain ([`placement`]), its weight is ramped in ([`seat`])
//!    and the whole settles again (the world is rebuilt with the clumps: the grains keep
//!    their positions and velocities, the contact history restarts);
//! 4. `seepage`: pore water on: its load on the grains and structures is ramped in with the
//!    local damping still on and the whole settles submerged; then, undamped from
//!    here on, the levels stay at their initial heights for the scenario's seepage time;
//! 5. `rise`: the rising levels go up at their rate (prototype Pa/s at the floor) until
//!    complete failure or every level at its maximum.
//!
//! A frozen bed skips the settling stages; a dry scenario stops after stage 3.
//!
//! Probes are sampled every `probes.interval_s` of prototype time in stages 4 and 5, all in
//! prototype units. The structure's *head* is the upstream level above the ground: the
//! surface grains' tops under the first structure's footprint before it is placed
//! ([`placement`]), `ground_level_m` in `summary.json`.

pub mod checkpoint;
pub mod export;
pub mod fews;
pub mod inspect;
pub mod placement;
pub mod plot;
pub mod recover;
pub mod verify;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::physics::coupling::CoupledWorld;
use crate::physics::world::{SphereSpec, World};
use crate::scenario::Scenario;
use crate::scenario::build;

/// Standard gravity (m/s²).
pub const G: f64 = 9.81;

/// What a progress callback sees.
#[derive(Clone, Debug)]
pub struct Progress<'a> {
    /// Current stage.
    pub stage: &'a str,
    /// Model time (s).
    pub model_time_s: f64,
    /// Upstream level (prototype m above the floor), when there is one.
    pub upstream_level_m: Option<f64>,
    /// Fraction of the rise done (0–1) in the last stage; 0 before.
    pub rise_fraction: f64,
    /// Fraction of the current stage's time limit used (settling stages), else 0.
    pub stage_fraction: f64,
    /// Mean grain speed (model m/s) in the settling stages.
    pub mean_speed_m_s: Option<f64>,
}

/// Steps between two looks at a stop request while settling.
const STOP_CHECK_STEPS: u64 = 500;

/// A request to stop a run early (a dismissed job, a server shutting down), shared with whoever
/// may ask. The run looks at it every fluid step and every few hundred DEM steps; when it sees it
/// the wet stages save `latest.ckpt` (the settling stages keep the last one, saved at a stage end
/// or inside `settle_1g` or `settle_ng` at the checkpoint interval), the trajectory is closed
/// with what it holds, and the run returns [`Stopped`].
///
/// A stop can also ask the run to *abandon* its outputs: it then writes nothing more (no
/// checkpoint, no last chunk, no rename), because another worker may own the job folder by now.
#[derive(Clone, Debug, Default)]
pub struct Stop {
    flag: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    abandon: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl Stop {
    /// A stop that can be requested through `flag`.
    pub fn new(flag: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Self {
        Stop {
            flag: Some(flag),
            abandon: None,
        }
    }

    /// A stop requested through `flag` that abandons the outputs when `abandon` is set too.
    pub fn abandoning(
        flag: std::sync::Arc<std::sync::atomic::AtomicBool>,
        abandon: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ) -> Self {
        Stop {
            flag: Some(flag),
            abandon: Some(abandon),
        }
    }

    /// Whether a stop was requested.
    pub fn requested(&self) -> bool {
        self.flag
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::Relaxed))
    }

    /// Whether the outputs are to be abandoned.
    pub fn abandons(&self) -> bool {
        self.abandon
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::SeqCst))
    }
}

/// The error a run returns when it stopped on request.
#[derive(Debug, thiserror::Error)]
#[error("the run was stopped on request at {model_time_s:.4} s of model time (stage {stage})")]
pub struct Stopped {
    /// The stage it was in.
    pub stage: String,
    /// Model time (s).
    pub model_time_s: f64,
}

/// How a stage ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flow {
    /// It ran to its end.
    Done,
    /// A stop was requested.
    Stopped,
    /// A settling stage stopped at the end of a check for a checkpoint, to go on after it.
    Paused,
}

/// What a live observer sees, as it happens.
#[derive(Clone, Copy, Debug)]
pub enum Live<'a> {
    /// A probe sample.
    Probe(&'a ProbeSample),
    /// An event.
    Event(&'a Event),
    /// A particle frame (at the trajectory's particle interval): per grain x and z
    /// (prototype m), radius (prototype m), speed (model m/s), and whether it is a member of a
    /// structure.
    Particles {
        /// Prototype time (s).
        time_s: f64,
        /// `[x, z, radius, speed]` per sphere.
        points: &'a [[f32; 4]],
        /// Structure membership per sphere.
        structure: &'a [bool],
    },
}

/// A live observer of a run's probes and events (a service's stream). It is called on the
/// simulation thread and must not block.
#[derive(Clone)]
pub struct LiveTap(pub std::sync::Arc<dyn Fn(Live<'_>) + Send + Sync>);

impl std::fmt::Debug for LiveTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LiveTap")
    }
}

/// One probe sample, prototype units.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ProbeSample {
    /// Stage name.
    pub stage: String,
    /// Prototype time since the start of the run (s).
    pub time_s: f64,
    /// Upstream level above the floor (m).
    pub upstream_level_m: f64,
    /// Downstream level above the floor (m).
    pub downstream_level_m: f64,
    /// Upstream level above the ground (m): the head.
    pub head_m: f64,
    /// Upstream minus downstream level (m).
    pub head_difference_m: f64,
    /// Uplift force on the base per metre of levee (kN/m).
    pub uplift_kn_per_m: f64,
    /// Pore pressure at ten points along the base, upstream to downstream (kPa).
    pub uplift_profile_kpa: Vec<f64>,
    /// Porosity of the toe cell.
    pub toe_porosity: f64,
    /// Critical gradient (G_s − 1)(1 − n) at the toe.
    pub critical_gradient_toe: f64,
    /// Upward exit gradient at the toe: the head drop over the top cell height Δz of soil just
    /// downstream of the structure, from Δz below the ground (interpolated between cell
    /// centres) to the ground, where the head is the tailwater level; over Δz.
    pub exit_gradient_toe: f64,
    /// i_c / i (null when the flow at the toe is not upward).
    pub safety_factor: Option<f64>,
    /// Structure settlement (m, down positive) since the submerged equilibrium at the end of
    /// the water's arrival (the seated pose before it).
    pub settlement_m: f64,
    /// Structure horizontal displacement (m, downstream positive).
    pub horizontal_displacement_m: f64,
    /// Structure rotation since the submerged equilibrium (degrees).
    pub tilt_deg: f64,
    /// Upward flow out of the ground downstream of the structure, per metre (m³/s/m).
    pub discharge_m3_s_per_m: f64,
    /// Kinetic energy of the grains (model J).
    pub kinetic_energy_j: f64,
    /// Mean contacts per grain.
    pub coordination: f64,
    /// Grains whose centre lies outside the fluid grid (above its top): they feel buoyancy
    /// under the free water and nothing above it, and count in no cell.
    pub grains_outside_grid: u64,
    /// The highest ground beside the structures (m above the floor): the mean of the highest
    /// grain tops across the width, in the highest strip two mean diameters wide along x.
    pub highest_ground_m: f64,
}

/// An event, with the head when it happened.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Event {
    /// What happened.
    pub kind: String,
    /// Prototype time (s).
    pub time_s: f64,
    /// Head (m) at the time, when there is a structure and water.
    pub head_m: Option<f64>,
}

/// `summary.json` (DESIGN §3.1), prototype units.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// Head at the first significant settlement: the upstream level above the ground
    /// (`ground_level_m`, m).
    pub first_settlement_head_m: Option<f64>,
    /// The upstream level minus the downstream level then (m): the head difference H that the
    /// paper's figures are plotted against.
    pub first_settlement_head_difference_m: Option<f64>,
    /// Head at complete failure: the upstream level above the ground (m).
    pub failure_head_m: Option<f64>,
    /// The upstream minus the downstream level then (m).
    pub failure_head_difference_m: Option<f64>,
    /// Critical gradient at the toe at the start of the rise.
    pub initial_critical_gradient_toe: Option<f64>,
    /// Safety factor at the first significant settlement.
    pub safety_factor_at_first_settlement: Option<f64>,
    /// Smallest safety factor.
    pub min_safety_factor: Option<f64>,
    /// Head at the smallest safety factor: the upstream level above the ground (m).
    pub min_safety_factor_head_m: Option<f64>,
    /// The upstream minus the downstream level then (m).
    pub min_safety_factor_head_difference_m: Option<f64>,
    /// The ground under the first structure's footprint (m above the floor), the reference
    /// of the heads: the surface grains' tops there ([`placement`]).
    pub ground_level_m: Option<f64>,
    /// How each structure was placed and seated.
    pub placement: Vec<placement::PlacementReport>,
    /// How far the structure settled (m, down positive) while the water's load came in, from
    /// its seated pose to the submerged equilibrium; settlements, displacements and tilts of
    /// the probes are measured from that equilibrium.
    pub wetting_settlement_m: Option<f64>,
    /// How far it turned then (degrees).
    pub wetting_tilt_deg: Option<f64>,
    /// Settlement at the end (m).
    pub final_settlement_m: Option<f64>,
    /// Tilt at the end (degrees).
    pub final_tilt_deg: Option<f64>,
    /// Grains.
    pub particles: usize,
    /// DEM steps.
    pub dem_steps: u64,
    /// Fluid steps.
    pub fluid_steps: u64,
    /// DEM step (model s).
    pub dem_dt_s: f64,
    /// Model time simulated (s).
    pub model_time_s: f64,
    /// Wall time (s).
    pub wall_time_s: f64,
    /// Each stage with its wall time (s).
    pub stages: Vec<StageTime>,
    /// The events.
    pub events: Vec<Event>,
    /// The centrifuge factor table (model / prototype).
    pub scaling: BTreeMap<String, f64>,
    /// Hash of the final particle state (for resume and determinism checks).
    pub final_state_hash: String,
    /// Whether every stage ran (false when stopped after a stage).
    pub completed: bool,
    /// Simulation-thread time spent handing output to the writer thread in this invocation
    /// (s): encoding particle frames and poses, queueing messages (probe sampling excluded).
    pub output_s: f64,
    /// Simulation-thread time spent computing the probe samples (s).
    pub sampling_s: f64,
}

/// A stage's wall time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageTime {
    /// Stage name.
    pub stage: String,
    /// Wall time (s).
    pub wall_s: f64,
    /// Model time at its end (s).
    pub model_time_end_s: f64,
}

/// Mean speed of the free grains (m/s).
fn mean_speed(w: &World) -> f64 {
    let ps = &w.particles;
    let mut s = 0.0;
    let mut n = 0usize;
    for k in 0..ps.len() {
        if ps.clump[k] == crate::physics::dem::particles::NO_CLUMP && ps.motion[k].inv_mass > 0.0 {
            let v = ps.motion[k].vel;
            s += (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// Runs a DEM world until settled (mean grain and clump speed below `v`) or until `t_max`
/// (model s) after the stage's start `t0`, checking every `check` model seconds.
/// Reports progress after every check (`stage`, the model time offset of earlier worlds).
/// With `pause` (a checkpoint interval in wall seconds, and the instant of the last
/// checkpoint) it returns [`Flow::Paused`] at the end of the first check after the interval
/// has passed; called again with the same `t0`, it goes on bitwise as if it had not returned
/// (the checks are whole numbers of steps from `t0`).
#[allow(clippy::too_many_arguments)]
fn settle(
    w: &mut World,
    v: f64,
    t0: f64,
    t_max: f64,
    check: f64,
    progress: &mut dyn FnMut(&Progress),
    stage: &str,
    offset: f64,
    stop: &Stop,
    pause: Option<(f64, Instant)>,
) -> Result<Flow> {
    let steps = ((check / w.dt()).ceil() as u64).max(1);
    let t_end = t0 + t_max;
    while w.time() < t_end {
        // in pieces, so that a stop request is seen within a few hundred steps
        let mut left = steps;
        while left > 0 {
            if stop.requested() {
                return Ok(Flow::Stopped);
            }
            let k = left.min(STOP_CHECK_STEPS);
            w.run(k)?;
            left -= k;
        }
        let clump_v = w.clumps.iter().map(|c| c.vel.norm()).fold(0.0, f64::max);
        let speed = mean_speed(w);
        progress(&Progress {
            stage,
            model_time_s: offset + w.time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
            stage_fraction: ((w.time() - t0) / t_max).min(1.0),
            mean_speed_m_s: Some(speed),
        });
        if speed < v && clump_v < v {
            break;
        }
        if let Some((interval, last)) = pause
            && interval > 0.0
            && last.elapsed().as_secs_f64() >= interval
            && w.time() < t_end
        {
            return Ok(Flow::Paused);
        }
    }
    Ok(Flow::Done)
}

/// Steps between updates of the structures' weight while [`seat`] ramps it in.
pub const SEAT_RAMP_STEPS: u64 = 20;

/// Seats the structures of a world just placed on its grains ([`place_structures`]: each
/// touching one grain, none overlapping): their weight ramps from 0 to 1 over `ramp` model
/// seconds (an upward force `−(1 − s) m g` on each, updated every [`SEAT_RAMP_STEPS`]
/// steps), so that they come to bear on the surface as under a crane, with no fall onto it;
/// the grains keep the preparation's local damping. Ends with the full weight on.
pub fn seat(w: &mut World, ramp: f64, stop: &Stop) -> Result<Flow> {
    let g = Vector3::from(w.params().gravity);
    let steps = (ramp / w.dt()).ceil() as u64;
    let mut done = 0;
    while done < steps {
        if stop.requested() {
            return Ok(Flow::Stopped);
        }
        let s = done as f64 / steps as f64;
        for c in w.clumps.iter_mut() {
            c.ext_force = -g * (c.mass * (1.0 - s));
        }
        let k = (steps - done).min(SEAT_RAMP_STEPS);
        w.run(k)?;
        done += k;
    }
    for c in w.clumps.iter_mut() {
        c.ext_force = Vector3::zeros();
    }
    Ok(Flow::Done)
}

/// Checks of the settling speed over which the water's load is ramped in.
const WET_IN_CHECKS: f64 = 5.0;

/// Brings the water into a deposit that settled dry (the paper lets its deposit come to a
/// submerged equilibrium before the flow starts): the fluid's load on the grains and the
/// structures ramps from 0 to 1 over five settling checks, with the settling stages' local
/// damping still on, and the whole settles again until the mean grain speed (and every
/// structure's) is under the threshold, or the stage's time limit.
#[allow(clippy::too_many_arguments)]
fn wet_in(
    cw: &mut CoupledWorld,
    v: f64,
    t_max: f64,
    check: f64,
    progress: &mut dyn FnMut(&Progress),
    stage: &str,
    offset: f64,
    stop: &Stop,
) -> Result<Flow> {
    let ramp = (WET_IN_CHECKS * check).min(0.5 * t_max);
    let t0 = cw.time();
    let steps = ((check / cw.fluid_dt()).ceil() as u64).max(1);
    loop {
        for _ in 0..steps {
            if stop.requested() {
                return Ok(Flow::Stopped);
            }
            cw.set_load_scale((cw.time() - t0) / ramp);
            cw.step()?;
        }
        let t = cw.time() - t0;
        let clump_v = cw
            .dem
            .clumps
            .iter()
            .map(|c| c.vel.norm())
            .fold(0.0, f64::max);
        let speed = mean_speed(&cw.dem);
        progress(&Progress {
            stage,
            model_time_s: offset + cw.time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
            stage_fraction: (t / t_max).min(1.0),
            mean_speed_m_s: Some(speed),
        });
        if (t >= ramp && speed < v && clump_v < v) || t >= t_max {
            return Ok(Flow::Done);
        }
    }
}

/// Rebuilds `w` with its grains where they are now and the scenario's structures placed on
/// the deposit surface ([`placement`]): each base where a vertical drop of the structure
/// first touches a grain. Returns the world and, per structure, how it was placed (prototype
/// units; `base_seated_m` still the placed base). An overlap at placement beyond
/// [`placement::OVERLAP_LIMIT`] of a grain's radius is an error of the set-up.
pub fn place_structures(
    s: &Scenario,
    w: &World,
    specs: &[SphereSpec],
) -> Result<(World, Vec<placement::PlacementReport>)> {
    let ps = &w.particles;
    let grains: Vec<SphereSpec> = specs
        .iter()
        .enumerate()
        .map(|(k, sp)| {
            let id = crate::physics::dem::particles::ParticleId(k as u32);
            let mut g = *sp;
            g.pos = ps.position(id);
            g.vel = ps.velocity(id);
            g.angvel = ps.angular_velocity(id);
            g
        })
        .collect();
    let across = placement::Across {
        width: build::model_box(s)[1],
        periodic: s.spec.domain.periodic_width,
    };
    let to_proto = |z: f64| s.scaling.length_to_prototype(z);
    let mut reports = Vec::new();
    let mut b = build::builder(s, &grains, w.params().gravity[2].abs(), 0.3)?;
    for (i, st) in s.spec.structures.iter().enumerate() {
        let l = |x: f64| s.scaling.length_to_model(x);
        let (x0, x1) = (
            l(st.centre_x_m - 0.5 * st.length_m),
            l(st.centre_x_m + 0.5 * st.length_m),
        );
        let ground = placement::surface(&grains, x0, x1, across).unwrap_or(0.0);
        let at_zero = build::structure_clump(s, i, 0.0);
        let base = placement::contact_shift(&at_zero.spheres, &grains, across)
            .unwrap_or(ground)
            .max(0.0);
        let clump = build::structure_clump(s, i, base);
        let (overlapping, largest) = placement::overlaps(&clump.spheres, &grains, across);
        if largest > placement::OVERLAP_LIMIT {
            anyhow::bail!(
                "structure {i} overlaps {overlapping} grains at placement, the deepest by {:.1} % \
                 of its radius (the limit is {:.0} %): the set-up is inconsistent",
                100.0 * largest,
                100.0 * placement::OVERLAP_LIMIT
            );
        }
        reports.push(placement::PlacementReport {
            ground_level_m: to_proto(ground),
            base_placed_m: to_proto(base),
            base_seated_m: to_proto(base),
            overlapping_grains: overlapping,
            largest_overlap_of_radius: largest,
        });
        b.add_clump(clump);
    }
    Ok((b.build()?, reports))
}

/// The probe writer: CSV rows and MCAP messages as samples come. The MCAP file is written to
/// `trajectory.mcap.partial` and renamed to `trajectory.mcap` when finished, so a finished name
/// always means a finished file.
struct Sinks {
    csv: BufWriter<File>,
    mcap: mcap::Writer<BufWriter<Fenced>>,
    /// Set by [`Sinks::abandon`]: the trajectory file takes no more bytes.
    fence: std::sync::Arc<std::sync::atomic::AtomicBool>,
    channel: u16,
    events: u16,
    log: u16,
    /// foxglove.PointCloud of the grains, foxglove.FrameTransform of the structure and a
    /// foxglove.SceneUpdate with its box (protobuf, the well-known schemas).
    particles: u16,
    pose: u16,
    scene: u16,
    /// foxglove.Grid: a vertical section of the fluid fields.
    grid: u16,
    seq: u32,
    samples: u64,
    dir: std::path::PathBuf,
}

/// A file that refuses every write and seek once its fence is up: an abandoned run drops its
/// trajectory writer (which finishes the file on drop, and whose buffer flushes on drop)
/// without a byte more reaching the disk, and the file handle and buffers are freed.
struct Fenced {
    file: File,
    fence: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Fenced {
    fn check(&self) -> std::io::Result<()> {
        if self.fence.load(std::sync::atomic::Ordering::SeqCst) {
            Err(std::io::Error::other(
                "the run was abandoned: no more output",
            ))
        } else {
            Ok(())
        }
    }
}

impl Write for Fenced {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.check()?;
        self.file.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.check()?;
        self.file.flush()
    }
}

impl std::io::Seek for Fenced {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.check()?;
        self.file.seek(pos)
    }
}

/// Column names of `probes.csv` with their units,
/// followed by `uplift_p0_kpa` … `uplift_p9_kpa`, the base profile upstream to downstream.
pub const CSV_HEADER: &str = "stage,time_s,upstream_level_m,downstream_level_m,head_m,head_difference_m,uplift_kn_per_m,toe_porosity,critical_gradient_toe,exit_gradient_toe,safety_factor,settlement_m,horizontal_displacement_m,tilt_deg,discharge_m3_s_per_m,kinetic_energy_j,coordination,grains_outside_grid,highest_ground_m";

/// Particle positions and radii in a frame are rounded to at most this fraction of the
/// smallest grain's radius (see [`frame_quantum`]).
const PARTICLE_QUANTUM: f64 = 50.0;

/// The step (prototype m) to which a particle frame rounds positions and radii: the largest
/// power of two not above 1/50 of the smallest grain's radius `r_min` (prototype m). A power
/// of two, so that every rounded value has zeros in its low float32 mantissa bits, which the
/// chunk compressor removes: an arbitrary step such as `r_min / 50` itself leaves a rounded
/// value's mantissa full (a multiple of 1.7 mm is not short in binary): el-shamy's frames took
/// 13.2 instead of 11.4 bytes a grain (BENCHMARKS.md). `None` where there is no grain.
pub fn frame_quantum(r_min: f64) -> Option<f64> {
    (r_min.is_finite() && r_min > 0.0).then(|| (r_min / PARTICLE_QUANTUM).log2().floor().exp2())
}

/// zstd level of the trajectory's chunks. Level 19 would shrink the particle frames further
/// (session 4: 13.4 to 11.3 bytes a grain with the old rounding), but the mcap crate's indexed
/// chunk reader (`Summary::stream_chunk`) then returns only part of a chunk's messages, so the
/// default stays.
pub const ZSTD_LEVEL: u32 = 3;

/// Points of the base pressure profile.
pub const PROFILE_POINTS: usize = 10;

/// The probe message schema (JSON Schema), also kept in `api/schemas/probe.schema.json`.
pub const PROBE_SCHEMA: &str = include_str!("../../api/schemas/probe.schema.json");

/// The event message schema.
pub const EVENT_SCHEMA: &str = include_str!("../../api/schemas/event.schema.json");

/// The protobuf timestamp of a prototype time (s).
fn timestamp(t_s: f64) -> foxglove::messages::Timestamp {
    let ns = log_time(t_s);
    foxglove::messages::Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// A `foxglove.PointCloud` (protobuf) in the `world` frame from packed little-endian float32
/// points of x, y, z, radius and speed (20 bytes each): the trajectory's `/particles` message.
pub fn point_cloud(t_s: f64, data: Vec<u8>) -> Result<Vec<u8>> {
    use foxglove::Encode;
    use foxglove::messages::packed_element_field::NumericType;
    use foxglove::messages::{PackedElementField, PointCloud};
    let field = |name: &str, i: u32| PackedElementField {
        name: name.into(),
        offset: 4 * i,
        r#type: NumericType::Float32 as i32,
    };
    let msg = PointCloud {
        timestamp: Some(timestamp(t_s)),
        frame_id: "world".into(),
        pose: None,
        point_stride: 20,
        fields: vec![
            field("x", 0),
            field("y", 1),
            field("z", 2),
            field("radius", 3),
            field("speed", 4),
        ],
        data: data.into(),
    };
    let mut buf = Vec::new();
    msg.encode(&mut buf)?;
    Ok(buf)
}

/// MCAP log time of a prototype time (s): nanoseconds from the Unix epoch, so that a viewer's
/// timeline reads in prototype seconds from 1970-01-01T00:00:00Z.
pub fn log_time(t_s: f64) -> u64 {
    (t_s.max(0.0) * 1e9) as u64
}

impl Sinks {
    fn new(dir: &Path, s: &Scenario, submitted: &[u8], threads: usize) -> Result<Self> {
        let mut csv = BufWriter::new(File::create(dir.join("probes.csv"))?);
        write!(csv, "{CSV_HEADER}")?;
        for k in 0..PROFILE_POINTS {
            write!(csv, ",uplift_p{k}_kpa")?;
        }
        writeln!(csv)?;
        let fence = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let f = BufWriter::new(Fenced {
            file: File::create(dir.join("trajectory.mcap.partial"))?,
            fence: fence.clone(),
        });
        let mut mcap = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            .create(f)?;
        let schema = mcap.add_schema("levee.Probe", "jsonschema", PROBE_SCHEMA.as_bytes())?;
        let channel = mcap.add_channel(schema, "/probes", "json", &BTreeMap::new())?;
        let es = mcap.add_schema("levee.Event", "jsonschema", EVENT_SCHEMA.as_bytes())?;
        let events = mcap.add_channel(es, "/events", "json", &BTreeMap::new())?;
        let log = mcap.add_channel(es, "/log", "json", &BTreeMap::new())?;
        let proto = |mcap: &mut mcap::Writer<_>, schema: Option<foxglove::Schema>, topic: &str| {
            let sc = schema.expect("well-known schemas have one");
            let id = mcap.add_schema(&sc.name, &sc.encoding, &sc.data)?;
            mcap.add_channel(id, topic, "protobuf", &BTreeMap::new())
        };
        use foxglove::Encode;
        let particles = proto(
            &mut mcap,
            foxglove::messages::PointCloud::get_schema(),
            "/particles",
        )?;
        let pose = proto(
            &mut mcap,
            foxglove::messages::FrameTransform::get_schema(),
            "/tf",
        )?;
        let scene = proto(
            &mut mcap,
            foxglove::messages::SceneUpdate::get_schema(),
            "/structure",
        )?;
        let grid = proto(&mut mcap, foxglove::messages::Grid::get_schema(), "/fluid")?;
        // metadata: the scenario as submitted, the scaling table, the build
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        mcap.write_metadata(&mcap::records::Metadata {
            name: "scenario".into(),
            metadata: BTreeMap::from([("json".to_string(), text(submitted))]),
        })?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: "scaling".into(),
            metadata: s
                .scaling
                .table()
                .into_iter()
                .map(|f| {
                    (
                        f.quantity.to_string(),
                        format!("{}", f.model_over_prototype),
                    )
                })
                .chain([("g_level".to_string(), format!("{}", s.scaling.n))])
                .collect(),
        })?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: "build".into(),
            metadata: BTreeMap::from([
                (
                    "levee_version".to_string(),
                    env!("CARGO_PKG_VERSION").to_string(),
                ),
                ("threads".to_string(), threads.to_string()),
                ("seed".to_string(), s.spec.seed.to_string()),
                ("dem_dt_s".to_string(), format!("{}", s.dem_dt_s)),
                (
                    "fluid_dt_s".to_string(),
                    format!("{}", s.dem_dt_s * s.spec.dem.fluid_substeps as f64),
                ),
                (
                    "fluid_substeps".to_string(),
                    s.spec.dem.fluid_substeps.to_string(),
                ),
            ]),
        })?;
        mcap.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: "scenario.json".into(),
            media_type: "application/json".into(),
            data: std::borrow::Cow::Borrowed(submitted),
        })?;
        Ok(Sinks {
            csv,
            mcap,
            fence,
            channel,
            events,
            log,
            particles,
            pose,
            scene,
            grid,
            seq: 0,
            samples: 0,
            dir: dir.to_path_buf(),
        })
    }

    fn write(&mut self, p: &ProbeSample) -> Result<()> {
        self.write_csv(p).with_context(|| self.where_csv())?;
        let t = log_time(p.time_s);
        self.message(self.channel, t, &serde_json::to_vec(p)?)?;
        self.samples += 1;
        if self.samples.is_multiple_of(64) {
            self.flush()?;
        }
        Ok(())
    }

    /// What a failed write of the probe table was doing.
    fn where_csv(&self) -> String {
        format!("writing {}", self.dir.join("probes.csv").display())
    }

    fn write_csv(&mut self, p: &ProbeSample) -> std::io::Result<()> {
        let o = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
        write!(
            self.csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            p.stage,
            p.time_s,
            p.upstream_level_m,
            p.downstream_level_m,
            p.head_m,
            p.head_difference_m,
            p.uplift_kn_per_m,
            p.toe_porosity,
            p.critical_gradient_toe,
            p.exit_gradient_toe,
            o(p.safety_factor),
            p.settlement_m,
            p.horizontal_displacement_m,
            p.tilt_deg,
            p.discharge_m3_s_per_m,
            p.kinetic_energy_j,
            p.coordination,
            p.grains_outside_grid,
            p.highest_ground_m
        )?;
        for k in 0..PROFILE_POINTS {
            match p.uplift_profile_kpa.get(k) {
                Some(v) => write!(self.csv, ",{v}")?,
                None => write!(self.csv, ",")?,
            }
        }
        writeln!(self.csv)
    }

    /// Ends the current chunk and flushes both files (a killed run keeps what came before).
    fn flush(&mut self) -> Result<()> {
        self.mcap.flush().with_context(|| {
            format!(
                "writing {}",
                self.dir.join("trajectory.mcap.partial").display()
            )
        })?;
        self.csv.flush().with_context(|| self.where_csv())?;
        Ok(())
    }

    fn message(&mut self, channel: u16, t: u64, data: &[u8]) -> Result<()> {
        self.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: self.seq,
                log_time: t,
                publish_time: t,
            },
            data,
        )?;
        self.seq += 1;
        Ok(())
    }

    /// A particle frame: one point per grain (x, y, z, radius in prototype m, speed in m/s as
    /// float32), in the `world` frame.
    fn encode_particles(t_s: f64, w: &World, n: f64) -> Result<Vec<u8>> {
        let ps = &w.particles;
        let grain = |k: usize| ps.clump[k] == crate::physics::dem::particles::NO_CLUMP;
        // Positions and radii are rounded to a power of two near 1/50 of the smallest grain's
        // radius, and speeds to 10 mantissa bits (3 significant digits): the dropped bits are
        // noise to a viewer, and zeros compress.
        let r_min = (0..ps.len())
            .filter(|&k| grain(k))
            .map(|k| ps.shape[k].radius * n)
            .fold(f64::INFINITY, f64::min);
        let q = frame_quantum(r_min);
        let round = |x: f64| q.map_or(x, |q| (x / q).round() * q);
        let mut data = Vec::with_capacity(ps.len() * 20);
        for k in (0..ps.len()).filter(|&k| grain(k)) {
            let s = ps.shape[k];
            let v = ps.motion[k].vel;
            let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() as f32;
            for x in [s.pos[0] * n, s.pos[1] * n, s.pos[2] * n, s.radius * n] {
                data.extend_from_slice(&(round(x) as f32).to_le_bytes());
            }
            let speed = f32::from_bits(speed.to_bits() & 0xFFFF_E000);
            data.extend_from_slice(&speed.to_le_bytes());
        }
        point_cloud(t_s, data)
    }

    /// A vertical section (x–z) of the fluid through the middle of the width, as a
    /// foxglove.Grid in the `world` frame: pore pressure (kPa), hydraulic head (m above the
    /// floor), porosity and superficial velocity magnitude (m/s), float32 per cell, prototype
    /// lengths. Cells under the structure hold NaN.
    fn encode_fluid(t_s: f64, cw: &CoupledWorld, n: f64) -> Result<Vec<u8>> {
        use foxglove::Encode;
        use foxglove::messages::packed_element_field::NumericType;
        use foxglove::messages::{
            Grid, PackedElementField, Pose, Quaternion, Vector2, Vector3 as V,
        };
        let f = &cw.fluid;
        let g = *f.grid();
        let rho_g = f.params().density * f.gravity();
        let j = g.dims[1] / 2;
        let u = f.cell_velocity();
        let mut data = Vec::with_capacity(g.dims[0] * g.dims[2] * 16);
        for k in 0..g.dims[2] {
            for i in 0..g.dims[0] {
                let c = g.index([i, j, k]);
                let z = g.centre([i, j, k])[2];
                let vals = if f.active()[c] {
                    let q: f64 = (0..3).map(|a| (u[c][a] * f.porosity[c]).powi(2)).sum();
                    [
                        (f.pressure[c] - rho_g * z) / 1000.0,
                        f.pressure[c] / rho_g * n,
                        f.porosity[c],
                        q.sqrt(),
                    ]
                } else {
                    [f64::NAN; 4]
                };
                for v in vals {
                    data.extend_from_slice(&(v as f32).to_le_bytes());
                }
            }
        }
        let field = |name: &str, i: u32| PackedElementField {
            name: name.into(),
            offset: 4 * i,
            r#type: NumericType::Float32 as i32,
        };
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let msg = Grid {
            timestamp: Some(timestamp(t_s)),
            frame_id: "world".into(),
            // the grid's x–y plane turned onto the world's x–z plane (+90° about x)
            pose: Some(Pose {
                position: Some(V {
                    x: g.lo[0] * n,
                    y: (g.lo[1] + (j as f64 + 0.5) * g.cell[1]) * n,
                    z: g.lo[2] * n,
                }),
                orientation: Some(Quaternion {
                    x: h,
                    y: 0.0,
                    z: 0.0,
                    w: h,
                }),
            }),
            column_count: g.dims[0] as u32,
            cell_size: Some(Vector2 {
                x: g.cell[0] * n,
                y: g.cell[2] * n,
            }),
            row_stride: (g.dims[0] * 16) as u32,
            cell_stride: 16,
            fields: vec![
                field("pore_pressure_kpa", 0),
                field("head_m", 1),
                field("porosity", 2),
                field("velocity_m_s", 3),
            ],
            data: data.into(),
        };
        let mut buf = Vec::new();
        msg.encode(&mut buf)?;
        Ok(buf)
    }

    /// The structure's pose (`world` → `structure`) and, once, its box in its own frame.
    fn encode_structure(
        t_s: f64,
        cw: &CoupledWorld,
        n: f64,
        with_scene: bool,
    ) -> Result<Option<EncodedStructure>> {
        use foxglove::Encode;
        use foxglove::messages::{
            Color, CubePrimitive, FrameTransform, Pose, Quaternion, SceneEntity, SceneUpdate,
            Vector3 as V,
        };
        let Some(c) = cw.dem.clumps.first() else {
            return Ok(None);
        };
        let q = c.orientation.quaternion();
        let tf = FrameTransform {
            timestamp: Some(timestamp(t_s)),
            parent_frame_id: "world".into(),
            child_frame_id: "structure".into(),
            translation: Some(V {
                x: c.pos.x * n,
                y: c.pos.y * n,
                z: c.pos.z * n,
            }),
            rotation: Some(Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            }),
        };
        let mut buf = Vec::new();
        tf.encode(&mut buf)?;
        let mut scene = None;
        if with_scene {
            let b = cw.body_boxes()[0];
            let mid = (b.lo + b.hi) * 0.5 * n;
            let size = (b.hi - b.lo) * n;
            let update = SceneUpdate {
                deletions: vec![],
                entities: vec![SceneEntity {
                    timestamp: Some(timestamp(t_s)),
                    frame_id: "structure".into(),
                    id: "structure".into(),
                    frame_locked: true,
                    cubes: vec![CubePrimitive {
                        pose: Some(Pose {
                            position: Some(V {
                                x: mid.x,
                                y: mid.y,
                                z: mid.z,
                            }),
                            orientation: Some(Quaternion {
                                x: 0.0,
                                y: 0.0,
                                z: 0.0,
                                w: 1.0,
                            }),
                        }),
                        size: Some(V {
                            x: size.x,
                            y: size.y,
                            z: size.z,
                        }),
                        color: Some(Color {
                            r: 0.6,
                            g: 0.6,
                            b: 0.65,
                            a: 0.8,
                        }),
                    }],
                    ..Default::default()
                }],
            };
            let mut sbuf = Vec::new();
            update.encode(&mut sbuf)?;
            scene = Some(sbuf);
        }
        Ok(Some((buf, scene)))
    }

    fn event(&mut self, e: &Event) -> Result<()> {
        self.message(self.events, log_time(e.time_s), &serde_json::to_vec(e)?)
    }

    fn log(&mut self, t_s: f64, text: &str) -> Result<()> {
        let e = Event {
            kind: "log".into(),
            time_s: t_s,
            head_m: None,
        };
        let mut v = serde_json::to_value(&e)?;
        v["message"] = text.into();
        self.message(self.log, log_time(t_s), &serde_json::to_vec(&v)?)
    }

    /// Lets go of the files without writing what is buffered: the probe table's buffer is
    /// dropped, and the trajectory's file is fenced before its writer is dropped (the
    /// writer's attempt to finish the file then fails at its first write).
    fn abandon(self) {
        let Sinks {
            csv, mcap, fence, ..
        } = self;
        drop(csv.into_parts());
        fence.store(true, std::sync::atomic::Ordering::SeqCst);
        drop(mcap);
    }

    fn finish(mut self) -> Result<()> {
        self.csv.flush().with_context(|| self.where_csv())?;
        self.mcap.finish()?;
        drop(self.mcap);
        std::fs::rename(
            self.dir.join("trajectory.mcap.partial"),
            self.dir.join("trajectory.mcap"),
        )?;
        Ok(())
    }
}

/// The particle frames, poses, scene updates and log lines, up to log time `cutoff`, of the
/// trajectory of the run that wrote checkpoint `ck` (in `RUN/checkpoints/`): the newer of
/// `RUN/trajectory.mcap` and the `.partial` one of a run that was killed. Whatever cannot be
/// read is skipped.
fn earlier_frames(ck: &Path, cutoff: u64) -> Vec<(String, u64, Vec<u8>)> {
    let Some(run_dir) = ck.parent().and_then(|p| p.parent()) else {
        return Vec::new();
    };
    // the newer of the finished and the partial file
    let file = ["trajectory.mcap.partial", "trajectory.mcap"]
        .iter()
        .map(|n| run_dir.join(n))
        .filter_map(|p| Some((std::fs::metadata(&p).ok()?.modified().ok()?, p)))
        .max_by_key(|(t, _)| *t)
        .map(|(_, p)| p);
    let Some(bytes) = file.and_then(|f| std::fs::read(f).ok()) else {
        return Vec::new();
    };
    let Ok(stream) =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
    else {
        return Vec::new();
    };
    stream
        .map_while(|m| m.ok())
        .filter(|m| {
            matches!(
                m.channel.topic.as_str(),
                "/particles" | "/tf" | "/structure" | "/log" | "/fluid"
            ) && m.log_time <= cutoff
        })
        .map(|m| (m.channel.topic.clone(), m.log_time, m.data.into_owned()))
        .collect()
}

/// An encoded FrameTransform and, the first time, the SceneUpdate with the box.
type EncodedStructure = (Vec<u8>, Option<Vec<u8>>);

/// What the simulation thread sends to the trajectory writer.
enum Msg {
    Probe(Box<ProbeSample>),
    Event(Event),
    Log(f64, String),
    Particles(u64, Vec<u8>),
    Pose(u64, Vec<u8>),
    Scene(u64, Vec<u8>),
    Fluid(u64, Vec<u8>),
    /// A log line copied from an earlier trajectory.
    LogRaw(u64, Vec<u8>),
    Flush,
    /// Drop everything not yet written and touch the files no more.
    Abandon,
}

/// The simulation thread's side of the outputs: messages go through a bounded channel to a
/// writer thread that owns the files, so a slow disk delays the writer (and, once the channel
/// is full, the simulation), never the file's integrity. `busy` is the simulation thread's time
/// spent on output (sampling aside).
struct SinkHandle {
    tx: Option<std::sync::mpsc::SyncSender<Msg>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
    scene_sent: bool,
    busy: std::time::Duration,
    live: Option<LiveTap>,
}

impl SinkHandle {
    fn new(
        dir: &Path,
        s: &Scenario,
        submitted: &[u8],
        threads: usize,
        live: Option<LiveTap>,
        delay: std::time::Duration,
    ) -> Result<Self> {
        let mut sinks = Sinks::new(dir, s, submitted, threads)?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<Msg>(64);
        let thread = std::thread::Builder::new()
            .name("levee-writer".into())
            .spawn(move || -> Result<()> {
                let mut first_error: Option<anyhow::Error> = None;
                for m in rx {
                    if first_error.is_some() {
                        continue; // keep draining so that the simulation never blocks
                    }
                    if !delay.is_zero() {
                        std::thread::sleep(delay);
                    }
                    let r = match m {
                        Msg::Probe(p) => sinks.write(&p),
                        Msg::Event(e) => sinks.event(&e),
                        Msg::Log(t, text) => sinks.log(t, &text),
                        Msg::Particles(t, d) => sinks.message(sinks.particles, t, &d),
                        Msg::Pose(t, d) => sinks.message(sinks.pose, t, &d),
                        Msg::Scene(t, d) => sinks.message(sinks.scene, t, &d),
                        Msg::LogRaw(t, d) => sinks.message(sinks.log, t, &d),
                        Msg::Fluid(t, d) => sinks.message(sinks.grid, t, &d),
                        Msg::Flush => sinks.flush(),
                        Msg::Abandon => {
                            sinks.abandon();
                            return Ok(());
                        }
                    };
                    if let Err(e) = r {
                        first_error = Some(e);
                    }
                }
                match first_error {
                    Some(e) => Err(e),
                    None => sinks.finish(),
                }
            })?;
        Ok(SinkHandle {
            tx: Some(tx),
            thread: Some(thread),
            scene_sent: false,
            busy: std::time::Duration::ZERO,
            live,
        })
    }

    fn send(&mut self, m: Msg) -> Result<()> {
        let t = Instant::now();
        let r = self
            .tx
            .as_ref()
            .expect("open until finish")
            .send(m)
            .map_err(|_| anyhow::anyhow!("the trajectory writer stopped"));
        self.busy += t.elapsed();
        r
    }

    fn write(&mut self, p: &ProbeSample) -> Result<()> {
        if let Some(l) = &self.live {
            (l.0)(Live::Probe(p));
        }
        self.send(Msg::Probe(Box::new(p.clone())))
    }

    fn event(&mut self, e: &Event) -> Result<()> {
        if let Some(l) = &self.live {
            (l.0)(Live::Event(e));
        }
        self.send(Msg::Event(e.clone()))
    }

    fn log(&mut self, t_s: f64, text: &str) -> Result<()> {
        self.send(Msg::Log(t_s, text.to_string()))
    }

    fn particles(&mut self, t_s: f64, w: &World, n: f64) -> Result<()> {
        let t = Instant::now();
        if let Some(l) = &self.live {
            let ps = &w.particles;
            let points: Vec<[f32; 4]> = (0..ps.len())
                .map(|k| {
                    let (s, v) = (ps.shape[k], ps.motion[k].vel);
                    let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    [
                        (s.pos[0] * n) as f32,
                        (s.pos[2] * n) as f32,
                        (s.radius * n) as f32,
                        speed as f32,
                    ]
                })
                .collect();
            let structure: Vec<bool> = (0..ps.len())
                .map(|k| ps.clump[k] != crate::physics::dem::particles::NO_CLUMP)
                .collect();
            (l.0)(Live::Particles {
                time_s: t_s,
                points: &points,
                structure: &structure,
            });
        }
        let d = Sinks::encode_particles(t_s, w, n)?;
        self.busy += t.elapsed();
        self.send(Msg::Particles(log_time(t_s), d))
    }

    fn structure(&mut self, t_s: f64, cw: &CoupledWorld, n: f64) -> Result<()> {
        let t = Instant::now();
        let enc = Sinks::encode_structure(t_s, cw, n, !self.scene_sent)?;
        self.busy += t.elapsed();
        if let Some((pose, scene)) = enc {
            self.send(Msg::Pose(log_time(t_s), pose))?;
            if let Some(sc) = scene {
                self.scene_sent = true;
                self.send(Msg::Scene(log_time(t_s), sc))?;
            }
        }
        Ok(())
    }

    fn fluid(&mut self, t_s: f64, cw: &CoupledWorld, n: f64) -> Result<()> {
        let t = Instant::now();
        let d = Sinks::encode_fluid(t_s, cw, n)?;
        self.busy += t.elapsed();
        self.send(Msg::Fluid(log_time(t_s), d))
    }

    fn flush(&mut self) -> Result<()> {
        self.send(Msg::Flush)
    }

    /// Makes the writer drop what it holds and stop, without writing (see [`Stop`]).
    fn abandon(mut self) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(Msg::Abandon);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    /// Closes the channel and waits for the writer to finish the files.
    fn finish(mut self) -> Result<()> {
        drop(self.tx.take());
        self.thread
            .take()
            .expect("joined once")
            .join()
            .map_err(|_| anyhow::anyhow!("the trajectory writer panicked"))?
    }
}

/// The model time (s) at which a checkpoint of a run was saved.
pub fn checkpoint_model_time(path: &Path) -> Result<f64> {
    let st: RunState = checkpoint::load(path)?;
    Ok(st.model_time())
}

/// The event of the ground beside the structures first rising within one cell of the fluid
/// grid's top.
pub const GROUND_NEAR_GRID_TOP: &str = "ground_near_grid_top";

/// The stages, in order.
pub const STAGES: [&str; 5] = [
    "settle_1g",
    "settle_ng",
    "place_structure",
    "seepage",
    "rise",
];

/// The world of a run: DEM alone until the water comes in, then coupled.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) enum Phase {
    Dry(Box<World>),
    Wet(Box<CoupledWorld>),
    /// Only while the dry world is being moved into the coupled one.
    Moving,
}

/// Everything a run needs to continue: saved in checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct RunState {
    /// Index into [`STAGES`] of the stage to run next (or in progress).
    stage: usize,
    phase: Phase,
    /// Model time and DEM steps of worlds replaced by a rebuild.
    time_offset: f64,
    steps_offset: u64,
    /// Ground height (model m) and the structure's reference pose: seated, then the submerged
    /// equilibrium once the water's load is in.
    ground: f64,
    pose0: (Vector3<f64>, UnitQuaternion<f64>),
    seepage_end: Option<f64>,
    next_probe: f64,
    /// Model time of the next particle frame.
    next_frame: f64,
    rise_start: Option<f64>,
    first_settlement: bool,
    failed: bool,
    /// The smallest safety factor of the rise, with the head and the head difference then.
    min_fs: Option<(f64, f64, f64)>,
    /// The world time at which the settling stage in progress began, when a checkpoint was
    /// saved inside it (a resume goes on from there).
    settle_from: Option<f64>,
    samples: Vec<ProbeSample>,
    summary: Summary,
    /// Grain specifications (for rebuilding the world with the structure).
    specs: Vec<SphereSpec>,
}

impl RunState {
    /// Model time since the run's start (s): the replaced worlds' and the current one's.
    fn model_time(&self) -> f64 {
        self.time_offset
            + match &self.phase {
                Phase::Dry(w) => w.time(),
                Phase::Wet(c) => c.time(),
                Phase::Moving => 0.0,
            }
    }
}

/// The scenario's DEM step, where it gives one, and its fluid substeps, for a run that starts
/// from a checkpoint made with others (a study of the step from one settled deposit). The
/// automatic step is left as the checkpoint has it: the same grains give the same step, and a
/// resumed run must go on bitwise as it was.
fn apply_steps(st: &mut RunState, s: &Scenario) -> Result<()> {
    let sub = s.spec.dem.fluid_substeps;
    let dt = s.spec.dem.dt_s;
    match &mut st.phase {
        Phase::Dry(w) => {
            if let Some(dt) = dt.filter(|&dt| dt != w.dt()) {
                w.set_dt(dt)?;
            }
        }
        Phase::Wet(c) => {
            let dt = dt.unwrap_or(c.dem.dt());
            if dt != c.dem.dt() || sub != c.substeps() {
                c.set_steps(dt, sub)?;
            }
        }
        Phase::Moving => {}
    }
    if let Some(dt) = dt {
        st.summary.dem_dt_s = dt;
    }
    Ok(())
}

/// How to run.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop after this stage (its checkpoint written), e.g. to reuse a settled deposit.
    pub stop_after: Option<String>,
    /// Start from this checkpoint (of this run, to resume it, or of an earlier run with the
    /// same grains, to start from its saved stage).
    pub from: Option<std::path::PathBuf>,
    /// Wall seconds between checkpoints within a stage (0: at stage ends only).
    pub checkpoint_interval_s: f64,
    /// The scenario document as submitted (kept in the trajectory's metadata); the parsed
    /// document re-serialised when absent.
    pub submitted: Option<Vec<u8>>,
    /// Worker threads (recorded in the metadata).
    pub threads: usize,
    /// A stop request to watch.
    pub stop: Stop,
    /// A live observer of the probes and events.
    pub live: Option<LiveTap>,
    /// A pause of the writer thread before each record: a slow disk, for tests of the
    /// writer's isolation (zero in use).
    pub writer_delay: std::time::Duration,
}

/// Runs the scenario, writing its outputs into `dir` (checkpoints in `dir/checkpoints`:
/// one per finished stage, `<stage>.ckpt`, and `latest.ckpt`); `progress` is called every
/// probe interval and at stage changes.
pub fn run(
    s: &Scenario,
    dir: &Path,
    opts: &RunOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Summary> {
    std::fs::create_dir_all(dir.join("checkpoints"))
        .with_context(|| format!("creating {}", dir.display()))?;
    let wall = Instant::now();
    let sp = &s.spec;
    let n_g = s.scaling.n * G;
    let t_model = |t: f64| s.scaling.time_to_model(t);
    let mut st: RunState = match &opts.from {
        Some(p) => {
            let mut st: RunState = checkpoint::load(p)?;
            let n = build::grains(s).len();
            if st.specs.len() != n {
                anyhow::bail!(
                    "{} holds {} grains, the scenario makes {n}: not a checkpoint of this scenario",
                    p.display(),
                    st.specs.len(),
                );
            }
            apply_steps(&mut st, s).with_context(|| format!("starting from {}", p.display()))?;
            st
        }
        None => {
            let specs = build::grains(s);
            let world = build::builder(s, &specs, G, 0.3)?.build()?;
            RunState {
                stage: 0,
                phase: Phase::Dry(Box::new(world)),
                time_offset: 0.0,
                steps_offset: 0,
                ground: 0.0,
                pose0: (Vector3::zeros(), UnitQuaternion::identity()),
                seepage_end: None,
                next_probe: 0.0,
                next_frame: 0.0,
                rise_start: None,
                first_settlement: false,
                failed: false,
                min_fs: None,
                settle_from: None,
                samples: Vec::new(),
                summary: Summary {
                    scenario: sp.name.clone(),
                    particles: specs.len(),
                    dem_dt_s: s.dem_dt_s,
                    scaling: s
                        .scaling
                        .table()
                        .into_iter()
                        .map(|f| (f.quantity.to_string(), f.model_over_prototype))
                        .collect(),
                    ..Summary::default()
                },
                specs,
            }
        }
    };
    let wall_before = st.summary.wall_time_s;
    let check = t_model(sp.probes.interval_s).max(100.0 * s.dem_dt_s);
    let settle_t = t_model(sp.stages.settle_max_time_s);
    let v_settle = sp.stages.settle_velocity_m_s;
    // On a resume (or a start from another run's saved stage) the earlier particle frames and
    // poses come from that run's trajectory, finished or partial, read before it is replaced.
    let earlier_frames: Vec<(String, u64, Vec<u8>)> = match &opts.from {
        Some(ck) => {
            let cutoff = log_time(st.model_time() * s.scaling.n);
            earlier_frames(ck, cutoff)
        }
        None => Vec::new(),
    };
    let submitted = match &opts.submitted {
        Some(b) => b.clone(),
        None => serde_json::to_vec_pretty(&s.spec)?,
    };
    let mut sinks = SinkHandle::new(
        dir,
        s,
        &submitted,
        opts.threads.max(1),
        opts.live.clone(),
        opts.writer_delay,
    )?;
    // on a resume the files are rewritten from the kept samples and events
    {
        let mut events = st.summary.events.iter().peekable();
        for p in &st.samples {
            while let Some(e) = events.next_if(|e| e.time_s <= p.time_s) {
                sinks.event(e)?;
            }
            sinks.write(p)?;
        }
        for e in events {
            sinks.event(e)?;
        }
        for (topic, t, data) in earlier_frames {
            match topic.as_str() {
                "/particles" => sinks.send(Msg::Particles(t, data))?,
                "/tf" => sinks.send(Msg::Pose(t, data))?,
                "/log" => sinks.send(Msg::LogRaw(t, data))?,
                "/fluid" => sinks.send(Msg::Fluid(t, data))?,
                _ => {
                    sinks.scene_sent = true;
                    sinks.send(Msg::Scene(t, data))?;
                }
            }
        }
    }
    let mut events_written = st.summary.events.len();
    let mut stage_start = Instant::now();
    let mut last_checkpoint = Instant::now();

    while st.stage < STAGES.len() {
        let name = STAGES[st.stage];
        progress(&Progress {
            stage: name,
            model_time_s: st.model_time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
            stage_fraction: 0.0,
            mean_speed_m_s: None,
        });
        let mut flow = Flow::Done;
        match (name, &mut st.phase) {
            ("settle_1g" | "settle_ng", Phase::Dry(w)) => {
                if name == "settle_ng" {
                    w.set_gravity([0.0, 0.0, -n_g]);
                }
                if !sp.soil.frozen {
                    // from the stage's start, or from where a checkpoint inside it was saved
                    let t0 = *st.settle_from.get_or_insert(w.time());
                    loop {
                        let Phase::Dry(w) = &mut st.phase else {
                            unreachable!()
                        };
                        flow = settle(
                            w,
                            v_settle,
                            t0,
                            settle_t,
                            check,
                            progress,
                            name,
                            st.time_offset,
                            &opts.stop,
                            Some((opts.checkpoint_interval_s, last_checkpoint)),
                        )?;
                        if flow != Flow::Paused {
                            break;
                        }
                        if !opts.stop.abandons() {
                            st.summary.wall_time_s = wall_before + wall.elapsed().as_secs_f64();
                            checkpoint::save(&dir.join("checkpoints").join("latest.ckpt"), &st)?;
                        }
                        last_checkpoint = Instant::now();
                    }
                    if flow == Flow::Done {
                        st.settle_from = None;
                    }
                }
            }
            ("place_structure", Phase::Dry(w)) => {
                if !sp.structures.is_empty() {
                    st.time_offset += w.time();
                    st.steps_offset += w.steps();
                    let (mut nw, mut placed) = place_structures(s, w, &st.specs)?;
                    st.ground = s.scaling.length_to_model(placed[0].ground_level_m);
                    let z_placed: Vec<f64> = nw.clumps.iter().map(|c| c.pos[2]).collect();
                    // no checkpoint inside: a resume places the structure again
                    let ramp = (WET_IN_CHECKS * check).min(0.5 * settle_t);
                    if seat(&mut nw, ramp, &opts.stop)? == Flow::Stopped {
                        flow = Flow::Stopped;
                    }
                    let t0 = nw.time();
                    if flow != Flow::Stopped {
                        flow = settle(
                            &mut nw,
                            v_settle,
                            t0,
                            settle_t,
                            check,
                            progress,
                            name,
                            st.time_offset,
                            &opts.stop,
                            None,
                        )?;
                    }
                    if let Some(c) = nw.clumps.first() {
                        st.pose0 = (c.pos, c.orientation);
                    }
                    for ((p, c), z0) in placed.iter_mut().zip(&nw.clumps).zip(z_placed) {
                        p.base_seated_m += s.scaling.length_to_prototype(c.pos[2] - z0);
                    }
                    for (i, p) in placed.iter().enumerate() {
                        sinks.log(
                            (st.time_offset + nw.time()) * s.scaling.n,
                            &format!(
                                "stage place_structure: structure {i}: ground {:.3} m, base \
                                 placed at {:.3} m, seated at {:.3} m; {} grains overlapped it \
                                 at placement (largest {:.2} % of a radius)",
                                p.ground_level_m,
                                p.base_placed_m,
                                p.base_seated_m,
                                p.overlapping_grains,
                                100.0 * p.largest_overlap_of_radius
                            ),
                        )?;
                    }
                    st.summary.ground_level_m = placed.first().map(|p| p.ground_level_m);
                    st.summary.placement = placed;
                    st.phase = Phase::Dry(Box::new(nw));
                }
            }
            ("seepage" | "rise", _) => {
                if let Phase::Dry(_) = &st.phase {
                    let Some(fluid) = build::fluid(s, n_g)? else {
                        // a dry scenario ends here
                        st.stage = STAGES.len();
                        break;
                    };
                    let Phase::Dry(w) = std::mem::replace(&mut st.phase, Phase::Moving) else {
                        unreachable!()
                    };
                    let mut cw = CoupledWorld::new(*w, fluid, sp.dem.fluid_substeps)?;
                    if !sp.soil.frozen
                        && wet_in(
                            &mut cw,
                            v_settle,
                            settle_t,
                            check,
                            progress,
                            name,
                            st.time_offset,
                            &opts.stop,
                        )? == Flow::Stopped
                    {
                        // nothing to save mid-way: a resume starts from the last stage end
                        let t = st.time_offset + cw.time();
                        if opts.stop.abandons() {
                            sinks.abandon();
                        } else {
                            sinks.finish()?;
                        }
                        return Err(Stopped {
                            stage: name.into(),
                            model_time_s: t,
                        }
                        .into());
                    }
                    // settlements are measured from the submerged equilibrium, as the paper's
                    // (its deposit settles submerged before the flow starts): what the water's
                    // arrival moved the structure is reported on its own
                    if let Some(c) = cw.dem.clumps.first() {
                        let n = s.scaling.n;
                        st.summary.wetting_settlement_m = Some((st.pose0.0.z - c.pos.z) * n);
                        st.summary.wetting_tilt_deg =
                            Some((c.orientation * st.pose0.1.inverse()).angle().to_degrees());
                        st.pose0 = (c.pos, c.orientation);
                    }
                    cw.dem.set_local_damping(0.0);
                    cw.set_load_scale(1.0);
                    st.seepage_end = Some(cw.time() + t_model(sp.stages.seepage_time_s));
                    // the first sample after the first fluid step (before it the pressure
                    // field is unset)
                    st.next_probe = cw.time() + 0.5 * cw.fluid_dt();
                    st.next_frame = st.next_probe;
                    st.phase = Phase::Wet(Box::new(cw));
                }
                flow = wet_stage(
                    s,
                    &mut st,
                    name,
                    &mut sinks,
                    progress,
                    opts,
                    dir,
                    &mut last_checkpoint,
                )?;
                if flow == Flow::Stopped && !opts.stop.abandons() {
                    // the wet stages resume exactly from here; a settling stage resumes from its
                    // last checkpoint (a stage end's, or one saved inside settle_1g or
                    // settle_ng)
                    st.summary.wall_time_s = wall_before + wall.elapsed().as_secs_f64();
                    checkpoint::save(&dir.join("checkpoints").join("latest.ckpt"), &st)?;
                }
            }
            (other, _) => anyhow::bail!("stage {other} cannot follow the saved state"),
        }
        if flow == Flow::Stopped {
            let t = st.model_time();
            if opts.stop.abandons() {
                sinks.abandon();
                return Err(Stopped {
                    stage: name.into(),
                    model_time_s: t,
                }
                .into());
            }
            sinks.log(
                t * s.scaling.n,
                &format!("stopped on request in stage {name}"),
            )?;
            sinks.finish()?;
            return Err(Stopped {
                stage: name.into(),
                model_time_s: t,
            }
            .into());
        }
        let t_end = st.model_time();
        st.summary.stages.push(StageTime {
            stage: name.into(),
            wall_s: stage_start.elapsed().as_secs_f64(),
            model_time_end_s: t_end,
        });
        st.summary.events.push(Event {
            kind: format!("stage_end:{name}"),
            time_s: t_end * s.scaling.n,
            head_m: None,
        });
        stage_start = Instant::now();
        // a particle frame at every stage end
        match &st.phase {
            Phase::Dry(w) => sinks.particles(t_end * s.scaling.n, w, s.scaling.n)?,
            Phase::Wet(c) => {
                sinks.particles(t_end * s.scaling.n, &c.dem, s.scaling.n)?;
                sinks.fluid(t_end * s.scaling.n, c, s.scaling.n)?;
            }
            Phase::Moving => {}
        }
        for e in &st.summary.events[events_written..] {
            sinks.event(e)?;
        }
        events_written = st.summary.events.len();
        sinks.log(
            t_end * s.scaling.n,
            &format!(
                "stage {name} ended at {:.3} s prototype after {:.1} s of wall time",
                t_end * s.scaling.n,
                st.summary.stages.last().map_or(0.0, |x| x.wall_s)
            ),
        )?;
        sinks.flush()?;
        st.stage += 1;
        if st.failed {
            st.stage = STAGES.len();
        }
        st.summary.wall_time_s = wall_before + wall.elapsed().as_secs_f64();
        if !opts.stop.abandons() {
            checkpoint::save(&dir.join("checkpoints").join(format!("{name}.ckpt")), &st)?;
            checkpoint::save(&dir.join("checkpoints").join("latest.ckpt"), &st)?;
            last_checkpoint = Instant::now();
        }
        if opts.stop_after.as_deref() == Some(name) {
            break;
        }
    }

    // final figures
    let mut summary = st.summary.clone();
    if let Some((fs, h, dh)) = st.min_fs {
        summary.min_safety_factor = Some(fs);
        summary.min_safety_factor_head_m = Some(h);
        summary.min_safety_factor_head_difference_m = Some(dh);
    }
    if !sp.structures.is_empty()
        && let Some(last) = st.samples.last()
    {
        summary.final_settlement_m = Some(last.settlement_m);
        summary.final_tilt_deg = Some(last.tilt_deg);
    }
    let (steps, time, fluid_steps, hash) = match &st.phase {
        Phase::Dry(w) => (w.steps(), w.time(), 0, w.state_hash()),
        Phase::Wet(c) => (
            c.dem.steps(),
            c.time(),
            c.counters.fluid_steps,
            c.dem.state_hash(),
        ),
        Phase::Moving => unreachable!("the world is moved back at once"),
    };
    summary.dem_steps = st.steps_offset + steps;
    summary.fluid_steps = fluid_steps;
    summary.model_time_s = st.time_offset + time;
    summary.final_state_hash = format!("{hash:016x}");
    summary.completed = st.stage >= STAGES.len();
    summary.wall_time_s = wall_before + wall.elapsed().as_secs_f64();
    for e in &st.summary.events[events_written..] {
        sinks.event(e)?;
    }
    summary.output_s = sinks.busy.as_secs_f64();
    sinks.finish()?;
    let f = File::create(dir.join("summary.json"))?;
    serde_json::to_writer_pretty(f, &summary)?;
    Ok(summary)
}

/// Runs the seepage or rise stage of a wet run until its end or a stop request, saving
/// `latest.ckpt` at the wall-time interval.
#[allow(clippy::too_many_arguments)]
fn wet_stage(
    s: &Scenario,
    st: &mut RunState,
    name: &str,
    sinks: &mut SinkHandle,
    progress: &mut dyn FnMut(&Progress),
    opts: &RunOptions,
    dir: &Path,
    last_checkpoint: &mut Instant,
) -> Result<Flow> {
    let sp = &s.spec;
    let l = |x: f64| s.scaling.length_to_model(x);
    let interval = s.scaling.time_to_model(sp.probes.interval_s);
    let names: Vec<&String> = sp.water_levels.keys().collect();
    let up = names
        .iter()
        .position(|n| n.as_str() == "upstream")
        .or_else(|| sp.water_levels.values().position(|w| w.varies()));
    let down = names.iter().position(|n| n.as_str() == "downstream");
    let rho_g_proto = sp.pore_fluid.density_kg_m3 * G;
    let gs = sp.soil.density_kg_m3 / sp.pore_fluid.density_kg_m3;
    let rise_total: f64 = sp
        .water_levels
        .values()
        .map(|w| w.rise_duration_s(rho_g_proto))
        .fold(0.0, f64::max);
    let seepage_end = st.seepage_end.unwrap_or(0.0);
    loop {
        let Phase::Wet(cw) = &mut st.phase else {
            anyhow::bail!("the {name} stage needs the water");
        };
        let now = cw.time();
        if name == "seepage" && now >= seepage_end {
            st.rise_start = Some(now);
            st.summary.initial_critical_gradient_toe =
                st.samples.last().map(|p| p.critical_gradient_toe);
            return Ok(Flow::Done);
        }
        let t_rise_proto = st.rise_start.map_or(0.0, |t0| (now - t0) * s.scaling.n);
        let mut all_max = true;
        let levels: Vec<f64> = sp
            .water_levels
            .values()
            .map(|w| {
                if w.varies() && name == "rise" {
                    let (h, at_end) = w.level_during_rise(t_rise_proto, rho_g_proto);
                    if !at_end {
                        all_max = false;
                    }
                    h
                } else {
                    w.initial_m
                }
            })
            .collect();
        for (k, h) in levels.iter().enumerate() {
            if k < cw.fluid.levels().len() {
                cw.fluid.set_level(k, l(*h));
            }
        }
        if now >= st.next_probe - 1e-12 {
            st.next_probe += interval;
            let t_sample = Instant::now();
            let p = probe(
                cw,
                s,
                name,
                (now + st.time_offset) * s.scaling.n,
                up.map(|k| levels[k]),
                down.map(|k| levels[k]),
                st.ground,
                st.pose0,
                gs,
            );
            st.summary.sampling_s += t_sample.elapsed().as_secs_f64();
            if name == "rise" {
                if let Some(fs) = p.safety_factor
                    && st.min_fs.is_none_or(|(m, _, _)| fs < m)
                {
                    st.min_fs = Some((fs, p.head_m, p.head_difference_m));
                }
                if !sp.structures.is_empty()
                    && !st.first_settlement
                    && p.settlement_m >= sp.failure.first_settlement_m
                {
                    st.first_settlement = true;
                    st.summary.first_settlement_head_m = Some(p.head_m);
                    st.summary.first_settlement_head_difference_m = Some(p.head_difference_m);
                    st.summary.safety_factor_at_first_settlement = p.safety_factor;
                    st.summary.events.push(Event {
                        kind: "first_settlement".into(),
                        time_s: p.time_s,
                        head_m: Some(p.head_m),
                    });
                }
                if !sp.structures.is_empty()
                    && (p.settlement_m >= sp.failure.failure_settlement_m
                        || p.tilt_deg >= sp.failure.failure_tilt_deg)
                {
                    st.failed = true;
                    st.summary.failure_head_m = Some(p.head_m);
                    st.summary.failure_head_difference_m = Some(p.head_difference_m);
                    st.summary.events.push(Event {
                        kind: "failure".into(),
                        time_s: p.time_s,
                        head_m: Some(p.head_m),
                    });
                }
            }
            // the ground within a cell of the grid's top: grains heaved further leave the
            // grid (and the coupling; see physics::coupling)
            let g = cw.fluid.grid();
            let near_top = (g.hi()[2] - g.cell[2]) * s.scaling.n;
            if p.highest_ground_m > near_top
                && !st
                    .summary
                    .events
                    .iter()
                    .any(|e| e.kind == GROUND_NEAR_GRID_TOP)
            {
                st.summary.events.push(Event {
                    kind: GROUND_NEAR_GRID_TOP.into(),
                    time_s: p.time_s,
                    head_m: (!sp.structures.is_empty()).then_some(p.head_m),
                });
                sinks.log(
                    p.time_s,
                    &format!(
                        "stage {name}: warning: the ground beside the structure stands at \
                         {:.3} m, within a \
                         cell ({:.3} m) of the fluid grid's top at {:.3} m; grains above the \
                         top feel buoyancy only",
                        p.highest_ground_m,
                        g.cell[2] * s.scaling.n,
                        g.hi()[2] * s.scaling.n
                    ),
                )?;
            }
            sinks.write(&p)?;
            sinks.structure(p.time_s, cw, s.scaling.n)?;
            if now >= st.next_frame - 1e-12 {
                st.next_frame += s.scaling.time_to_model(sp.output.particles_interval_s);
                sinks.particles(p.time_s, &cw.dem, s.scaling.n)?;
                sinks.fluid(p.time_s, cw, s.scaling.n)?;
            }
            progress(&Progress {
                stage: name,
                model_time_s: now + st.time_offset,
                upstream_level_m: up.map(|k| levels[k]),
                rise_fraction: if rise_total > 0.0 && name == "rise" {
                    (t_rise_proto / rise_total).min(1.0)
                } else {
                    0.0
                },
                stage_fraction: 0.0,
                mean_speed_m_s: None,
            });
            st.samples.push(p);
            if st.failed || (name == "rise" && all_max) {
                return Ok(Flow::Done);
            }
            if opts.checkpoint_interval_s > 0.0
                && !opts.stop.abandons()
                && last_checkpoint.elapsed().as_secs_f64() >= opts.checkpoint_interval_s
            {
                *last_checkpoint = Instant::now();
                checkpoint::save(&dir.join("checkpoints").join("latest.ckpt"), &*st)?;
            }
        }
        if opts.stop.requested() {
            return Ok(Flow::Stopped);
        }
        let Phase::Wet(cw) = &mut st.phase else {
            unreachable!()
        };
        cw.step()?;
    }
}

/// The upward exit gradient over the top cell height `dz` of soil: the head drop from `dz`
/// below the `ground` to the ground, over `dz`. `heads` are the heads of one column of cells
/// of height `dz` from `z0` up (cell centres at `z0 + (k + ½) dz`), interpolated linearly
/// between centres (and held beyond the first and last); the head at the ground is the
/// `tailwater` level where one stands above it (the free water over the ground is
/// hydrostatic), else interpolated too. All lengths in one unit. The value does not depend on
/// where the ground falls within a cell. (Sessions 1–4 took the toe cell's head minus the next
/// cell up's, over `dz`: a path partly through free water, which read about 0.57 of this in
/// el-shamy's rise up to a head difference of 1.5 m.) NaN for an empty column.
pub fn exit_gradient(heads: &[f64], z0: f64, dz: f64, ground: f64, tailwater: Option<f64>) -> f64 {
    if heads.is_empty() {
        return f64::NAN;
    }
    let at = |z: f64| {
        let top = heads.len() - 1;
        let x = (z - (z0 + 0.5 * dz)) / dz;
        if x <= 0.0 || top == 0 {
            return heads[0];
        }
        if x >= top as f64 {
            return heads[top];
        }
        let k = x.floor() as usize;
        let w = x - k as f64;
        (1.0 - w) * heads[k] + w * heads[k + 1]
    };
    let h_ground = tailwater.unwrap_or_else(|| at(ground));
    (at(ground - dz) - h_ground) / dz
}

/// The columns of cells (x indices, weights summing to one) whose linear interpolation gives
/// the value at `x` in the row of cell `toe`: the two whose centres bracket `x`, or the
/// nearer alone beyond the outermost centres or where the other is inactive.
fn toe_columns(
    g: &crate::physics::fluid::FluidGrid,
    active: &[bool],
    x: f64,
    toe: [usize; 3],
) -> Vec<(usize, f64)> {
    let s = (x - g.lo[0]) / g.cell[0] - 0.5;
    let n = g.dims[0];
    if n == 1 || s <= 0.0 {
        return vec![(0, 1.0)];
    }
    if s >= (n - 1) as f64 {
        return vec![(n - 1, 1.0)];
    }
    let i = s.floor() as usize;
    let w = s - i as f64;
    let on = |i: usize| active[g.index([i, toe[1], toe[2]])];
    match (on(i), on(i + 1)) {
        (true, false) => vec![(i, 1.0)],
        (false, true) => vec![(i + 1, 1.0)],
        _ => vec![(i, 1.0 - w), (i + 1, w)],
    }
}

/// One probe sample (prototype units).
#[allow(clippy::too_many_arguments)]
fn probe(
    cw: &CoupledWorld,
    s: &Scenario,
    stage: &str,
    time_s: f64,
    up: Option<f64>,
    down: Option<f64>,
    ground: f64,
    pose0: (Vector3<f64>, UnitQuaternion<f64>),
    gs: f64,
) -> ProbeSample {
    let n = s.scaling.n;
    let f = &cw.fluid;
    let g = *f.grid();
    let rho = f.params().density;
    let grav = f.gravity();
    let upl = up.unwrap_or(f64::NAN);
    let dnl = down.unwrap_or(f64::NAN);
    let mut p = ProbeSample {
        stage: stage.into(),
        time_s,
        upstream_level_m: upl,
        downstream_level_m: dnl,
        head_m: upl - ground * n,
        head_difference_m: upl - dnl,
        kinetic_energy_j: cw.dem.kinetic_energy(),
        coordination: 2.0 * cw.dem.touching_pairs() as f64 / cw.dem.particles.len().max(1) as f64,
        ..ProbeSample::default()
    };
    let ps = &cw.dem.particles;
    let soil = || {
        (0..ps.len())
            .filter(|&k| ps.clump[k] == crate::physics::dem::particles::NO_CLUMP)
            .map(|k| (ps.shape[k].pos, ps.shape[k].radius))
    };
    p.grains_outside_grid = soil()
        .filter(|&(x, _)| !crate::physics::coupling::inside_grid(&g, x))
        .count() as u64;
    let (count, sum_r) = soil().fold((0usize, 0.0), |(c, s), (_, r)| (c + 1, s + r));
    let bx = build::model_box(s);
    let excluded: Vec<(f64, f64)> = cw
        .dem
        .clumps
        .iter()
        .zip(cw.body_boxes())
        .map(|(c, b)| {
            let xs = (0..8).map(|m| {
                let corner =
                    Vector3::from_fn(|a, _| if m >> a & 1 == 1 { b.hi[a] } else { b.lo[a] });
                c.pos[0] + c.orientation.transform_vector(&corner)[0]
            });
            xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                (lo.min(x), hi.max(x))
            })
        })
        .collect();
    p.highest_ground_m = placement::highest_ground(
        soil(),
        (0.0, bx[0]),
        placement::Across {
            width: bx[1],
            periodic: s.spec.domain.periodic_width,
        },
        if count > 0 {
            4.0 * sum_r / count as f64
        } else {
            0.0
        },
        &excluded,
    )
    .map_or(f64::NAN, |z| z * n);
    let Some(c) = cw.dem.clumps.first() else {
        return p;
    };
    let b = cw.body_boxes()[0];
    // base profile: ten points along the body's lowest face, mid-width
    let down_n = c
        .orientation
        .inverse_transform_vector(&Vector3::new(0.0, 0.0, -1.0));
    let a = (0..3)
        .max_by(|&i, &j| down_n[i].abs().total_cmp(&down_n[j].abs()))
        .unwrap_or(2);
    let along = (0..3)
        .filter(|&i| i != a)
        .max_by(|&i, &j| {
            let wx = c
                .orientation
                .transform_vector(&Vector3::from_fn(|k, _| (k == i) as u8 as f64));
            let wy = c
                .orientation
                .transform_vector(&Vector3::from_fn(|k, _| (k == j) as u8 as f64));
            wx.x.abs().total_cmp(&wy.x.abs())
        })
        .unwrap_or(0);
    let mut profile = Vec::with_capacity(10);
    let mut uplift = 0.0;
    let len_body = b.hi[along] - b.lo[along];
    let mut pts = Vec::new();
    for k in 0..10 {
        let mut lp = (b.lo + b.hi) * 0.5;
        lp[a] = if down_n[a] < 0.0 { b.lo[a] } else { b.hi[a] };
        lp[along] = b.lo[along] + (k as f64 + 0.5) / 10.0 * len_body;
        let wp = c.pos + c.orientation.transform_vector(&lp);
        let nw = Vector3::new(0.0, 0.0, -1.0);
        let pr = cw.face_pressure(wp, nw);
        pts.push(wp.x);
        profile.push(pr / 1000.0);
        uplift += pr * len_body / 10.0;
    }
    // upstream to downstream
    if pts.first() > pts.last() {
        profile.reverse();
    }
    p.uplift_profile_kpa = profile;
    // per metre of levee, prototype: force per unit length scales as 1/N
    p.uplift_kn_per_m = uplift * n / 1000.0;
    // toe: half a cell downstream of the structure, just below the ground, interpolated
    // between the two columns of cells around it (so the probe does not jump from one column
    // to the next as the structure moves)
    let x_down = pts.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 0.5 * len_body / 10.0;
    let toe = g.cell_of([
        x_down + 0.5 * g.cell[0],
        0.5 * g.hi()[1],
        ground - 0.5 * g.cell[2],
    ]);
    let columns = toe_columns(&g, f.active(), x_down + 0.5 * g.cell[0], toe);
    let por: f64 = columns
        .iter()
        .map(|&(i, w)| w * f.porosity[g.index([i, toe[1], toe[2]])])
        .sum();
    p.toe_porosity = por;
    p.critical_gradient_toe = (gs - 1.0) * (1.0 - por);
    let head = |c: usize| f.pressure[c] / (rho * grav);
    let column: Vec<f64> = (0..g.dims[2])
        .map(|k| {
            columns
                .iter()
                .map(|&(i, w)| w * head(g.index([i, toe[1], k])))
                .sum()
        })
        .collect();
    let tailwater = (dnl.is_finite() && dnl / n >= ground).then_some(dnl / n);
    let i_exit = exit_gradient(&column, g.lo[2], g.cell[2], ground, tailwater);
    p.exit_gradient_toe = i_exit;
    p.safety_factor = (i_exit > 0.0).then(|| p.critical_gradient_toe / i_exit);
    // structure motion
    p.settlement_m = (pose0.0.z - c.pos.z) * n;
    p.horizontal_displacement_m = (c.pos.x - pose0.0.x) * n;
    p.tilt_deg = (c.orientation * pose0.1.inverse()).angle().to_degrees();
    // exit flow through the top faces downstream of the structure
    let mut q = 0.0;
    for j in 0..g.dims[1] {
        for i in 0..g.dims[0] {
            let x = g.lo[0] + (i as f64 + 0.5) * g.cell[0];
            if x > x_down {
                let v = f.flux[2][g.face_index(2, [i, j, g.dims[2]])];
                q += v.max(0.0) * g.face_area(2);
            }
        }
    }
    // Q scales as N² (velocity 1, area N²); per metre of the prototype width
    let width_proto = g.hi()[1] * n;
    p.discharge_m3_s_per_m = q * n * n / width_proto;
    p
}
