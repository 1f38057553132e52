//! The probes (DESIGN §3.2): one [`ProbeSample`] measured from a coupled world, in prototype
//! units: the water loads on the base, the toe's porosity and gradients, the structure's
//! motion, the seepage out of the ground and the grains' state.

use nalgebra::{UnitQuaternion, Vector3};

use super::placement;
use super::probes::{PROFILE_POINTS, ProbeSample};
use super::stage::Stage;
use super::state::Pose;
use crate::physics::coupling::{CoupledWorld, inside_grid};
use crate::physics::dem::particles::NO_CLUMP;
use crate::physics::fluid::FluidGrid;
use crate::scenario::{Scenario, build};

/// where the ground falls within a cell. (The toe cell's head minus the next cell up's, over
/// `dz`, would follow a path partly through free water: it reads about 0.57 of this in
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
fn toe_columns(g: &FluidGrid, active: &[bool], x: f64, toe: [usize; 3]) -> Vec<(usize, f64)> {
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

/// Where and when a probe sample is taken.
pub(crate) struct Sampling<'a> {
    /// The scenario.
    pub s: &'a Scenario,
    /// The stage.
    pub stage: Stage,
    /// Prototype time (s).
    pub time_s: f64,
    /// Upstream and downstream levels (prototype m above the floor), where there are.
    pub up: Option<f64>,
    /// See `up`.
    pub down: Option<f64>,
    /// The ground (model m).
    pub ground: f64,
    /// The structure's reference pose.
    pub pose0: Pose,
    /// The structure's orientation as placed (level, as built).
    pub built: UnitQuaternion<f64>,
}

/// One probe sample (prototype units).
pub(crate) fn probe(cw: &CoupledWorld, at: &Sampling) -> ProbeSample {
    let Sampling {
        s,
        stage,
        time_s,
        up,
        down,
        ground,
        pose0,
        built,
    } = *at;
    let n = s.scaling.n;
    let upl = up.unwrap_or(f64::NAN);
    let dnl = down.unwrap_or(f64::NAN);
    let mut p = ProbeSample {
        upstream_level_m: upl,
        downstream_level_m: dnl,
        head_m: upl - ground * n,
        head_difference_m: upl - dnl,
        kinetic_energy_j: cw.dem.kinetic_energy(),
        coordination: 2.0 * cw.dem.touching_pairs() as f64 / cw.dem.particles.len().max(1) as f64,
        ..ProbeSample::new(stage, time_s)
    };
    grains(&mut p, cw, s);
    let Some(c) = cw.dem.clumps.first() else {
        return p;
    };
    let base = base_profile(cw);
    p.uplift_profile_kpa = base.profile_kpa;
    // per metre of levee, prototype: force per unit length scales as 1/N
    p.uplift_kn_per_m = base.uplift * n / 1000.0;
    // the tailwater's head at the ground, where it stands above it
    let tailwater = (dnl.is_finite() && dnl / n >= ground).then_some(dnl / n);
    toe(
        &mut p,
        cw,
        s.model.specific_gravity,
        base.x_down,
        ground,
        tailwater,
    );
    // structure motion
    p.settlement_m = (pose0.0.z - c.pos.z) * n;
    p.horizontal_displacement_m = (c.pos.x - pose0.0.x) * n;
    p.tilt_deg = (c.orientation * pose0.1.inverse()).angle().to_degrees();
    p.absolute_tilt_deg = (c.orientation * built.inverse()).angle().to_degrees();
    p.discharge_m3_s_per_m = discharge(cw, base.x_down, n);
    p
}

/// The grains' probes: how many lie outside the fluid grid, and the highest ground beside the
/// structures (prototype m).
fn grains(p: &mut ProbeSample, cw: &CoupledWorld, s: &Scenario) {
    let n = s.scaling.n;
    let g = *cw.fluid.grid();
    let ps = &cw.dem.particles;
    let soil = || {
        (0..ps.len())
            .filter(|&k| ps.clump[k] == NO_CLUMP)
            .map(|k| (ps.shape[k].pos, ps.shape[k].radius))
    };
    p.grains_outside_grid = soil().filter(|&(x, _)| !inside_grid(&g, x)).count() as u64;
    let (count, sum_r) = soil().fold((0usize, 0.0), |(c, s), (_, r)| (c + 1, s + r));
    let bx = build::model_box(s);
    // the structures' extents along x, left out of the ground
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
}

/// The water's pressure under the first structure's base.
struct BaseProfile {
    /// At [`PROFILE_POINTS`] points along the base, upstream to downstream (kPa).
    profile_kpa: Vec<f64>,
    /// Its integral over the base's length (model N/m).
    uplift: f64,
    /// Where the toe begins: half a point's spacing downstream of the last point (model m).
    x_down: f64,
}

/// The pore pressure at points along the first structure's lowest face, mid-width (there
/// must be a structure).
fn base_profile(cw: &CoupledWorld) -> BaseProfile {
    let c = &cw.dem.clumps[0];
    let b = cw.body_boxes()[0];
    // the body axis closest to the world's down, and the one closest to x along the base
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
    let mut profile = Vec::with_capacity(PROFILE_POINTS);
    let mut uplift = 0.0;
    let len_body = b.hi[along] - b.lo[along];
    let mut pts = Vec::new();
    for k in 0..PROFILE_POINTS {
        let mut lp = (b.lo + b.hi) * 0.5;
        lp[a] = if down_n[a] < 0.0 { b.lo[a] } else { b.hi[a] };
        lp[along] = b.lo[along] + (k as f64 + 0.5) / PROFILE_POINTS as f64 * len_body;
        let wp = c.pos + c.orientation.transform_vector(&lp);
        let nw = Vector3::new(0.0, 0.0, -1.0);
        let pr = cw.face_pressure(wp, nw);
        pts.push(wp.x);
        profile.push(pr / 1000.0);
        uplift += pr * len_body / PROFILE_POINTS as f64;
    }
    // upstream to downstream
    if pts.first() > pts.last() {
        profile.reverse();
    }
    let x_down = pts.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
        + 0.5 * len_body / PROFILE_POINTS as f64;
    BaseProfile {
        profile_kpa: profile,
        uplift,
        x_down,
    }
}

/// The toe's probes: half a cell downstream of the structure (`x_down`), just below the
/// `ground` (model m), interpolated between the two columns of cells around it (so the probe
/// does not jump from one column to the next as the structure moves): porosity, critical and
/// exit gradients, safety factor. `gs` is the grains' specific gravity, `tailwater` the head
/// at the ground (model m) where the tailwater stands above it.
fn toe(
    p: &mut ProbeSample,
    cw: &CoupledWorld,
    gs: f64,
    x_down: f64,
    ground: f64,
    tailwater: Option<f64>,
) {
    let f = &cw.fluid;
    let g = *f.grid();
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
    let (rho, grav) = (f.params().density, f.gravity());
    let head = |c: usize| f.pressure[c] / (rho * grav);
    let column: Vec<f64> = (0..g.dims[2])
        .map(|k| {
            columns
                .iter()
                .map(|&(i, w)| w * head(g.index([i, toe[1], k])))
                .sum()
        })
        .collect();
    let i_exit = exit_gradient(&column, g.lo[2], g.cell[2], ground, tailwater);
    p.exit_gradient_toe = i_exit;
    p.safety_factor = (i_exit > 0.0).then(|| p.critical_gradient_toe / i_exit);
}

/// The upward flow through the grid's top faces downstream of `x_down` (model m), per metre
/// of the prototype width (m³/s/m).
fn discharge(cw: &CoupledWorld, x_down: f64, n: f64) -> f64 {
    let f = &cw.fluid;
    let g = *f.grid();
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
    q * n * n / width_proto
}
