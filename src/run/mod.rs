//! Drives a scenario through its stages (DESIGN §2.5), samples the probes, and writes the
//! outputs of DESIGN §3.1: `summary.json`, `probes.csv` and `trajectory.mcap` (for now the
//! probe channel only; the MCAP issue adds the rest).
//!
//! Stages, each named in the outputs with its wall time:
//! 1. `settle_1g`: the generated grains fall from their loose lattice at 1 g and settle (dry,
//!    with PFC local damping 0.3, a preparation device) until their mean speed is below the
//!    scenario's threshold or the stage's time limit;
//! 2. `settle_ng`: the same at N g;
//! 3. `place_structure`: the structures are placed on the deposit surface and the whole
//!    settles again (the world is rebuilt with the clumps: the grains keep their positions and
//!    velocities, the contact history restarts);
//! 4. `seepage`: pore water on (undamped from here on), the levels at their initial heights,
//!    for the scenario's seepage time;
//! 5. `rise`: the rising levels go up at their rate (prototype Pa/s at the floor) until
//!    complete failure or every level at its maximum.
//!
//! A frozen bed skips the settling stages; a dry scenario stops after stage 3.
//!
//! Probes are sampled every `probes.interval_s` of prototype time in stages 4 and 5, all in
//! prototype units. The structure's *head* is the upstream level above the ground (the base of
//! the first structure as placed).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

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
}

/// One probe sample, prototype units.
#[derive(Clone, Debug, Default, Serialize)]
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
    /// Upward exit gradient at the toe.
    pub exit_gradient_toe: f64,
    /// i_c / i (null when the flow at the toe is not upward).
    pub safety_factor: Option<f64>,
    /// Structure settlement (m, down positive).
    pub settlement_m: f64,
    /// Structure horizontal displacement (m, downstream positive).
    pub horizontal_displacement_m: f64,
    /// Structure rotation since placement (degrees).
    pub tilt_deg: f64,
    /// Upward flow out of the ground downstream of the structure, per metre (m³/s/m).
    pub discharge_m3_s_per_m: f64,
    /// Kinetic energy of the grains (model J).
    pub kinetic_energy_j: f64,
    /// Mean contacts per grain.
    pub coordination: f64,
}

/// An event, with the head when it happened.
#[derive(Clone, Debug, Serialize)]
pub struct Event {
    /// What happened.
    pub kind: String,
    /// Prototype time (s).
    pub time_s: f64,
    /// Head (m) at the time, when there is a structure and water.
    pub head_m: Option<f64>,
}

/// `summary.json` (DESIGN §3.1), prototype units.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// Head at the first significant settlement (m).
    pub first_settlement_head_m: Option<f64>,
    /// Head at complete failure (m).
    pub failure_head_m: Option<f64>,
    /// Critical gradient at the toe at the start of the rise.
    pub initial_critical_gradient_toe: Option<f64>,
    /// Safety factor at the first significant settlement.
    pub safety_factor_at_first_settlement: Option<f64>,
    /// Smallest safety factor.
    pub min_safety_factor: Option<f64>,
    /// Head at the smallest safety factor (m).
    pub min_safety_factor_head_m: Option<f64>,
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
}

/// A stage's wall time.
#[derive(Clone, Debug, Serialize)]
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

/// Runs a DEM world until settled (mean grain and clump speed below `v`) or `t_max` (model s)
/// more time, checking every `check` model seconds.
fn settle(w: &mut World, v: f64, t_max: f64, check: f64) -> Result<()> {
    let steps = ((check / w.dt()).ceil() as u64).max(1);
    let t_end = w.time() + t_max;
    while w.time() < t_end {
        w.run(steps)?;
        let clump_v = w.clumps.iter().map(|c| c.vel.norm()).fold(0.0, f64::max);
        if mean_speed(w) < v && clump_v < v {
            break;
        }
    }
    Ok(())
}

/// Rebuilds `w` with its grains where they are now and the scenario's structures placed on
/// the deposit surface; returns the world and the ground height (model m).
fn place_structures(s: &Scenario, w: &World, specs: &[SphereSpec]) -> Result<(World, f64)> {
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
    let mut ground = 0.0f64;
    let mut b = build::builder(s, &grains, w.params().gravity[2].abs(), 0.3)?;
    for (i, st) in s.spec.structures.iter().enumerate() {
        let l = |x: f64| s.scaling.length_to_model(x);
        let (x0, x1) = (
            l(st.centre_x_m - 0.5 * st.length_m),
            l(st.centre_x_m + 0.5 * st.length_m),
        );
        // the surface under the footprint: the 90th percentile of the grains' tops there
        let mut tops: Vec<f64> = grains
            .iter()
            .filter(|g| g.pos[0] >= x0 && g.pos[0] <= x1)
            .map(|g| g.pos[2] + g.radius)
            .collect();
        tops.sort_by(f64::total_cmp);
        let surface = if tops.is_empty() {
            0.0
        } else {
            tops[(0.9 * (tops.len() - 1) as f64) as usize]
        };
        if i == 0 {
            ground = surface;
        }
        b.add_clump(build::structure_clump(s, i, surface));
    }
    Ok((b.build()?, ground))
}

/// The probe writer: CSV rows and MCAP messages as samples come.
struct Sinks {
    csv: BufWriter<File>,
    mcap: mcap::Writer<BufWriter<File>>,
    channel: u16,
    seq: u32,
}

/// Column names of `probes.csv` with their units.
const CSV_HEADER: &str = "stage,time_s,upstream_level_m,downstream_level_m,head_m,head_difference_m,uplift_kn_per_m,toe_porosity,critical_gradient_toe,exit_gradient_toe,safety_factor,settlement_m,horizontal_displacement_m,tilt_deg,discharge_m3_s_per_m,kinetic_energy_j,coordination";

/// The probe message schema (JSON Schema), also kept in `api/schemas/probe.schema.json`.
pub const PROBE_SCHEMA: &str = include_str!("../../api/schemas/probe.schema.json");

impl Sinks {
    fn new(dir: &Path) -> Result<Self> {
        let mut csv = BufWriter::new(File::create(dir.join("probes.csv"))?);
        writeln!(csv, "{CSV_HEADER}")?;
        let f = BufWriter::new(File::create(dir.join("trajectory.mcap"))?);
        let mut mcap = mcap::Writer::new(f)?;
        let schema = mcap.add_schema("levee.Probe", "jsonschema", PROBE_SCHEMA.as_bytes())?;
        let channel = mcap.add_channel(schema, "/probes", "json", &BTreeMap::new())?;
        Ok(Sinks {
            csv,
            mcap,
            channel,
            seq: 0,
        })
    }

    fn write(&mut self, p: &ProbeSample) -> Result<()> {
        let o = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
        writeln!(
            self.csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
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
            p.coordination
        )?;
        let t = (p.time_s * 1e9) as u64;
        self.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: self.channel,
                sequence: self.seq,
                log_time: t,
                publish_time: t,
            },
            &serde_json::to_vec(p)?,
        )?;
        self.seq += 1;
        Ok(())
    }

    fn finish(mut self) -> Result<()> {
        self.csv.flush()?;
        self.mcap.finish()?;
        Ok(())
    }
}

/// Runs the scenario, writing its outputs into `dir`; `progress` is called every probe
/// interval and at stage changes.
pub fn run(s: &Scenario, dir: &Path, progress: &mut dyn FnMut(&Progress)) -> Result<Summary> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let wall = Instant::now();
    let sp = &s.spec;
    let n_g = s.scaling.n * G;
    let l = |x: f64| s.scaling.length_to_model(x);
    let t_model = |t: f64| s.scaling.time_to_model(t);
    let mut summary = Summary {
        scenario: sp.name.clone(),
        dem_dt_s: s.dem_dt_s,
        scaling: s
            .scaling
            .table()
            .into_iter()
            .map(|f| (f.quantity.to_string(), f.model_over_prototype))
            .collect(),
        ..Summary::default()
    };
    let mut stage_start = Instant::now();
    let end_stage = |summary: &mut Summary, name: &str, model_t: f64, start: &mut Instant| {
        summary.stages.push(StageTime {
            stage: name.into(),
            wall_s: start.elapsed().as_secs_f64(),
            model_time_end_s: model_t,
        });
        summary.events.push(Event {
            kind: format!("stage_end:{name}"),
            time_s: model_t * s.scaling.n,
            head_m: None,
        });
        *start = Instant::now();
    };

    let specs = build::grains(s);
    summary.particles = specs.len();
    let check = t_model(sp.probes.interval_s).max(100.0 * s.dem_dt_s);
    let settle_t = t_model(sp.stages.settle_max_time_s);
    let v_settle = sp.stages.settle_velocity_m_s;

    // 1-2: settle at 1 g, then at N g
    let mut world = build::builder(s, &specs, G, 0.3)?.build()?;
    if !sp.soil.frozen {
        progress(&Progress {
            stage: "settle_1g",
            model_time_s: world.time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
        });
        settle(&mut world, v_settle, settle_t, check)?;
        end_stage(&mut summary, "settle_1g", world.time(), &mut stage_start);
        world.set_gravity([0.0, 0.0, -n_g]);
        progress(&Progress {
            stage: "settle_ng",
            model_time_s: world.time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
        });
        settle(&mut world, v_settle, settle_t, check)?;
        end_stage(&mut summary, "settle_ng", world.time(), &mut stage_start);
    } else {
        world.set_gravity([0.0, 0.0, -n_g]);
    }

    // 3: structures (a rebuilt world: its clock restarts, so earlier time and steps are kept
    // in `time_offset` and `steps_offset`)
    let mut ground = 0.0;
    let mut time_offset = 0.0;
    let mut steps_offset = 0;
    if !sp.structures.is_empty() {
        time_offset = world.time();
        steps_offset = world.steps();
        let (w, gr) = place_structures(s, &world, &specs)?;
        world = w;
        ground = gr;
        progress(&Progress {
            stage: "place_structure",
            model_time_s: time_offset,
            upstream_level_m: None,
            rise_fraction: 0.0,
        });
        settle(&mut world, v_settle, settle_t, check)?;
        end_stage(
            &mut summary,
            "place_structure",
            time_offset + world.time(),
            &mut stage_start,
        );
    }
    let pose0 = world
        .clumps
        .first()
        .map(|c| (c.pos, c.orientation))
        .unwrap_or((Vector3::zeros(), UnitQuaternion::identity()));

    // 4-5: water
    let Some(fluid) = build::fluid(s, n_g)? else {
        summary.dem_steps = steps_offset + world.steps();
        summary.model_time_s = world.time() + time_offset;
        summary.wall_time_s = wall.elapsed().as_secs_f64();
        finish_outputs(dir, &summary, None)?;
        return Ok(summary);
    };
    world.set_local_damping(0.0);
    let mut cw = CoupledWorld::new(world, fluid, sp.dem.fluid_substeps)?;
    let mut sinks = Sinks::new(dir)?;
    let names: Vec<&String> = sp.water_levels.keys().collect();
    let up = names
        .iter()
        .position(|n| n.as_str() == "upstream")
        .or_else(|| {
            sp.water_levels
                .values()
                .position(|w| w.rise_rate_pa_s > 0.0)
        });
    let down = names.iter().position(|n| n.as_str() == "downstream");
    let rho_g_proto = sp.pore_fluid.density_kg_m3 * G;
    let seepage_end = cw.time() + t_model(sp.stages.seepage_time_s);
    // the first sample after the first fluid step (before it the pressure field is unset)
    let mut next_probe = cw.time() + 0.5 * cw.fluid_dt();
    let interval = t_model(sp.probes.interval_s);
    let mut rise_start: Option<f64> = None;
    let mut first_settlement = false;
    let mut failed = false;
    let mut min_fs: Option<(f64, f64)> = None;
    let mut last = ProbeSample::default();
    let gs = sp.soil.density_kg_m3 / sp.pore_fluid.density_kg_m3;
    let rise_total: f64 = sp
        .water_levels
        .values()
        .filter(|w| w.rise_rate_pa_s > 0.0)
        .map(|w| (w.max_m.unwrap_or(w.initial_m) - w.initial_m) * rho_g_proto / w.rise_rate_pa_s)
        .fold(0.0, f64::max);
    loop {
        let now = cw.time();
        let stage = if now < seepage_end { "seepage" } else { "rise" };
        if stage == "rise" && rise_start.is_none() {
            rise_start = Some(now);
            end_stage(&mut summary, "seepage", now + time_offset, &mut stage_start);
            summary.initial_critical_gradient_toe = Some(last.critical_gradient_toe);
        }
        // levels (prototype m) at this time
        let t_rise_proto = rise_start.map_or(0.0, |t0| (now - t0) * s.scaling.n);
        let mut all_max = true;
        let levels: Vec<f64> = sp
            .water_levels
            .values()
            .map(|w| {
                if w.rise_rate_pa_s > 0.0 {
                    let mx = w.max_m.unwrap_or(w.initial_m);
                    let h = w.initial_m + w.rise_rate_pa_s * t_rise_proto / rho_g_proto;
                    if h < mx {
                        all_max = false;
                    }
                    h.min(mx)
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
        if now >= next_probe - 1e-12 {
            next_probe += interval;
            let p = probe(
                &cw,
                s,
                stage,
                (now + time_offset) * s.scaling.n,
                up.map(|k| levels[k]),
                down.map(|k| levels[k]),
                ground,
                pose0,
                gs,
            );
            if stage == "rise" {
                if let Some(fs) = p.safety_factor
                    && min_fs.is_none_or(|(m, _)| fs < m)
                {
                    min_fs = Some((fs, p.head_m));
                }
                if !first_settlement && p.settlement_m >= sp.failure.first_settlement_m {
                    first_settlement = true;
                    summary.first_settlement_head_m = Some(p.head_m);
                    summary.safety_factor_at_first_settlement = p.safety_factor;
                    summary.events.push(Event {
                        kind: "first_settlement".into(),
                        time_s: p.time_s,
                        head_m: Some(p.head_m),
                    });
                }
                if p.settlement_m >= sp.failure.failure_settlement_m
                    || p.tilt_deg >= sp.failure.failure_tilt_deg
                {
                    failed = true;
                    summary.failure_head_m = Some(p.head_m);
                    summary.events.push(Event {
                        kind: "failure".into(),
                        time_s: p.time_s,
                        head_m: Some(p.head_m),
                    });
                }
            }
            sinks.write(&p)?;
            progress(&Progress {
                stage,
                model_time_s: now + time_offset,
                upstream_level_m: up.map(|k| levels[k]),
                rise_fraction: if rise_total > 0.0 {
                    (t_rise_proto / rise_total).min(1.0)
                } else {
                    1.0
                },
            });
            last = p;
            if failed || (stage == "rise" && all_max) {
                break;
            }
        }
        cw.step()?;
    }
    end_stage(
        &mut summary,
        "rise",
        cw.time() + time_offset,
        &mut stage_start,
    );
    if let Some((fs, h)) = min_fs {
        summary.min_safety_factor = Some(fs);
        summary.min_safety_factor_head_m = Some(h);
    }
    if !sp.structures.is_empty() {
        summary.final_settlement_m = Some(last.settlement_m);
        summary.final_tilt_deg = Some(last.tilt_deg);
    }
    summary.dem_steps = steps_offset + cw.dem.steps();
    summary.fluid_steps = cw.counters.fluid_steps;
    summary.model_time_s = cw.time() + time_offset;
    summary.wall_time_s = wall.elapsed().as_secs_f64();
    sinks.finish()?;
    finish_outputs(dir, &summary, Some(()))?;
    Ok(summary)
}

fn finish_outputs(dir: &Path, summary: &Summary, had_probes: Option<()>) -> Result<()> {
    if had_probes.is_none() {
        // a dry run: header-only probes and a probe channel without messages
        let mut csv = File::create(dir.join("probes.csv"))?;
        writeln!(csv, "{CSV_HEADER}")?;
        Sinks::new(dir)?.finish()?;
    }
    let f = File::create(dir.join("summary.json"))?;
    serde_json::to_writer_pretty(f, summary)?;
    Ok(())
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
    // toe: the cell just downstream of the structure, just below the ground
    let x_down = pts.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 0.5 * len_body / 10.0;
    let toe = g.cell_of([
        x_down + 0.5 * g.cell[0],
        0.5 * g.hi()[1],
        ground - 0.5 * g.cell[2],
    ]);
    let tc = g.index(toe);
    let por = f.porosity[tc];
    p.toe_porosity = por;
    p.critical_gradient_toe = (gs - 1.0) * (1.0 - por);
    let head = |c: usize| f.pressure[c] / (rho * grav);
    // the head above the toe cell: the next cell up, or the downstream level (model m) at
    // the top face half a cell above
    let (h_above, dz) = if toe[2] + 1 < g.dims[2] {
        let mut ab = toe;
        ab[2] += 1;
        (head(g.index(ab)), g.cell[2])
    } else {
        (dnl / n, 0.5 * g.cell[2])
    };
    let i_exit = (head(tc) - h_above) / dz;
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
