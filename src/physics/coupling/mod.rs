//! Two-way coupling of the DEM particles and the pore fluid (DESIGN §2.3).
//!
//! A [`CoupledWorld`] holds a DEM [`World`] and a [`Fluid`] and advances them together: one
//! fluid step of `K Δt_DEM` every `K` DEM steps (the paper uses K = 20), with the fluid's forces
//! held constant over the substeps. Each coupled step:
//!
//! 1. **Averaging** from the particles at the current time: per cell the solid volume (hence
//!    the porosity `n`), the mean solid velocity and the Sauter mean diameter `Σd³/Σd²`, each
//!    particle spread over the eight nearest cell centres with trilinear (cloud-in-cell)
//!    weights, so a particle crossing a face changes the fields continuously. Clump members are
//!    not soil: a clump's box is impervious, and covers a share of the cells and faces it cuts
//!    ([`Fluid::set_open`]; the shares sampled on [`COVER_SAMPLES`]³ points per cell with an
//!    edge ramp one sample wide, exact for a box aligned with the grid and continuous in the
//!    box's pose, so the flow does not jump as the structure moves). A cell's porosity is its
//!    solid over the open volume its weights reach (`∫ w_c` outside the bodies), so the soil
//!    beside a body reads the porosity it has, and no share is moved from one cell to another
//!    (moving the shares of covered cells into the cells below would leave them with the
//!    porosity of a much denser bed).
//! 2. **Fluid step** ([`Fluid::step`]) with the storage `∂s/∂t` from the change of each
//!    cell's grain share `s` (solid over cell volume) since the last step.
//! 3. **Forces** on each particle, with the same weights renormalised over the active cells (a
//!    grain next to or inside an inactive cell feels the flow of the active cells around it): its
//!    volume share of the cells' drag,
//!    `f V_p / (1 − n) = V_p β/(1 − n) (u − v_s)`, plus the pressure-gradient force `−V_p ∇p`
//!    (with `∇p = ∇P − ρ g`, it includes the buoyancy `ρ g V_p`). Their sum over the particles
//!    equals the drag the fluid feels (the reaction is in the fluid's implicit drag term).
//!    The clumps get the pressure integrated over their box faces: the fluid's pressure where
//!    the face is inside the grid (uplift on the base, lateral pressure on the sides, the free
//!    water's hydrostatic thrust where the grid holds free water) and the hydrostatic pressure
//!    of the water level above it where the face rises above the grid; the force and moment
//!    act at the centre of mass.
//! 4. **K DEM steps** ([`World::run`]).
//!
//! **Grains outside the grid** (a centre above its top: a grain thrown up by a heave, or a
//! deposit higher than the grid) belong to no cell. They add
//! nothing to any cell's porosity, solid velocity or diameter, and feel no drag. The water
//! outside the grid is the still free water under the top face's levels: a grain whose
//! centre is under the level of the top-face patch above it gets its buoyancy `ρ g V_p`
//! alone, and one above that level (or where no level covers it) is dry and gets nothing.
//! Folding such grains into the top cells, as clamped weights would, puts solid into cells it
//! is not in (a heaved mound metres above the grid lowers the top cells' porosity and
//! head). [`inside_grid`] is the test; the run's probes count the grains outside.
//!
//! Everything here runs in a fixed order (particles in storage order, cells in index order),
//! so a coupled run is bitwise the same for any thread count, like the DEM engine.

/// The drag laws (kept in [`crate::physics::drag`], which the fluid uses too).
pub use crate::physics::drag;

/// Sample points per cell edge for the share of a cell (and face) a body covers.
pub const COVER_SAMPLES: usize = 8;

use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::physics::counters::lap;
use crate::physics::dem::neighbor_grid::chunk_rows;
use crate::physics::dem::particles::NO_CLUMP;
use crate::physics::error::PhysicsError;
use crate::physics::fluid::{Face, Fluid, StepReport};
use crate::physics::math::{V3, ZERO};
use crate::physics::world::World;

/// The shares of the fluid grid that the clumps' boxes leave open, each 0–1.
#[derive(Clone, Debug, PartialEq)]
pub struct Cover {
    /// Open share of each cell's volume.
    pub cells: Vec<f64>,
    /// Open share of each cell's weight support: `∫ w_c dV` outside the bodies over the cell
    /// volume, with `w_c` the trilinear weight of the cell's centre
    /// ([`crate::physics::fluid::FluidGrid::weights`]).
    pub kernel: Vec<f64>,
    /// Open share of each face's control volume (centre to centre), per axis, indexed as
    /// [`crate::physics::fluid::FluidGrid::face_index`].
    pub faces: [Vec<f64>; 3],
}

/// The particles' sums per fluid cell that the averaging reads ([`CoupledWorld::cell_sums`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CellSums {
    /// Solid volume (m³).
    pub solid: Vec<f64>,
    /// Solid volume times velocity (m⁴/s).
    pub momentum: Vec<V3>,
    /// Σ w d³ (m³).
    pub d3: Vec<f64>,
    /// Σ w d² (m²).
    pub d2: Vec<f64>,
}

impl CellSums {
    /// Zero sums over `cells` cells.
    pub fn zeros(cells: usize) -> CellSums {
        CellSums {
            solid: vec![0.0; cells],
            momentum: vec![ZERO; cells],
            d3: vec![0.0; cells],
            d2: vec![0.0; cells],
        }
    }
}

/// A cell's fields that the fluid's force on a particle reads.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellField {
    /// Drag coefficient per unit solid volume, β/(1 − n) (kg/(m³·s)).
    pub beta: f64,
    /// Fluid velocity (m/s).
    pub velocity: V3,
    /// The fluid's pressure gradient at the cell centre
    /// ([`crate::physics::fluid::Fluid::pressure_gradient`], Pa/m).
    pub gradient: V3,
    /// Whether the cell carries flow.
    pub active: bool,
}

/// What the fluid's force on the particles reads ([`CoupledWorld::force_fields`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ForceFields {
    /// Water density (kg/m³).
    pub density: f64,
    /// Gravity's magnitude (m/s²).
    pub gravity: f64,
    /// Share of the force applied ([`CoupledWorld::set_load_scale`]).
    pub load_scale: f64,
    /// The top face's patches, in the fluid's order: the free water over the grid.
    pub patches: Vec<crate::physics::fluid::Patch>,
    /// Per cell.
    pub cells: Vec<CellField>,
}

/// A clump's box in its body frame (from its members' extent).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BodyBox {
    /// Lower corner in the body frame (m).
    pub lo: Vector3<f64>,
    /// Upper corner in the body frame (m).
    pub hi: Vector3<f64>,
}

/// Timers of the coupled step.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct CouplingCounters {
    /// Fluid steps taken.
    pub fluid_steps: u64,
    /// Pressure-solve iterations, summed.
    pub solver_iterations: u64,
    /// Largest pressure-solve iteration count of one step.
    pub max_solver_iterations: u32,
    /// Largest face Courant number of one step ([`StepReport::courant`]; the fluid refuses a
    /// step above [`crate::physics::fluid::MAX_COURANT`]).
    pub max_courant: f64,
    /// Wall time of averaging, masks and forces.
    pub coupling_time: Duration,
    /// Wall time of the fluid steps.
    pub fluid_time: Duration,
    /// Wall time of the DEM substeps.
    pub dem_time: Duration,
}

/// A DEM world coupled with a pore fluid.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct CoupledWorld {
    /// The particles, walls and clumps.
    pub dem: World,
    /// The pore water.
    pub fluid: Fluid,
    substeps: u32,
    boxes: Vec<BodyBox>,
    /// Fluid force on each particle by persistent id (N), as applied over the current substeps.
    forces: Vec<V3>,
    /// Per-stage times.
    pub counters: CouplingCounters,
    last: StepReport,
    /// Sample points per box-face edge for the clump pressure integral.
    samples: usize,
    /// Share (0–1) of the fluid's force applied to the particles and clumps: 1 in a
    /// simulation; ramped from 0 while the water comes into a deposit that settled dry, so
    /// that buoyancy does not arrive as a shock (see [`CoupledWorld::set_load_scale`]).
    load_scale: f64,
}

impl CoupledWorld {
    /// Couples `dem` and `fluid`, one fluid step every `substeps` DEM steps. The DEM gravity must
    /// point along −z; the fluid takes its magnitude.
    pub fn new(dem: World, fluid: Fluid, substeps: u32) -> Result<Self, PhysicsError> {
        check_substeps(substeps)?;
        let g = dem.params().gravity;
        if g[0] != 0.0 || g[1] != 0.0 || g[2] > 0.0 {
            return Err(PhysicsError::InvalidParameter(format!(
                "a coupled world needs gravity along −z (water levels are heights), got {g:?} m/s²"
            )));
        }
        let boxes = (0..dem.clumps.len())
            .map(|k| {
                let (lo, hi) = dem.body_extent(crate::physics::clump::ClumpId(k as u32));
                BodyBox { lo, hi }
            })
            .collect();
        let n = dem.particles.len();
        let mut w = CoupledWorld {
            dem,
            fluid,
            substeps,
            boxes,
            forces: vec![ZERO; n],
            counters: CouplingCounters::default(),
            last: StepReport::default(),
            samples: 12,
            load_scale: 1.0,
        };
        w.fluid.set_gravity(-g[2]);
        w.average();
        w.fluid.accept_porosity();
        Ok(w)
    }

    /// DEM substeps per fluid step.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// The fluid step (s).
    pub fn fluid_dt(&self) -> f64 {
        self.substeps as f64 * self.dem.dt()
    }

    /// Changes the DEM step (s) and the DEM steps per fluid step from the next fluid step on
    /// (see [`World::set_dt`]).
    pub fn set_steps(&mut self, dem_dt: f64, substeps: u32) -> Result<(), PhysicsError> {
        check_substeps(substeps)?;
        self.dem.set_dt(dem_dt)?;
        self.substeps = substeps;
        Ok(())
    }

    /// Simulated time (s).
    pub fn time(&self) -> f64 {
        self.dem.time()
    }

    /// The last fluid step's report.
    pub fn last_report(&self) -> &StepReport {
        &self.last
    }

    /// Each clump's box in its body frame.
    pub fn body_boxes(&self) -> &[BodyBox] {
        &self.boxes
    }

    /// Fluid force on each particle by persistent id (N), as applied over the current substeps.
    pub fn particle_fluid_forces(&self) -> &[V3] {
        &self.forces
    }

    /// Gravity magnitude along −z for both phases (m/s²).
    pub fn set_gravity(&mut self, g: f64) {
        self.dem.set_gravity([0.0, 0.0, -g]);
        self.fluid.set_gravity(g);
    }

    /// One fluid step followed by its DEM substeps.
    pub fn step(&mut self) -> Result<StepReport, PhysicsError> {
        let report = self.step_fluid()?;
        let t = Instant::now();
        self.dem.run(self.substeps as u64)?;
        lap(&mut self.counters.dem_time, t);
        Ok(report)
    }

    /// The fluid's half of [`CoupledWorld::step`]: the averages from the particles as they
    /// are, one fluid step, and the fluid's forces on the particles and clumps set for the
    /// substeps to come (their DEM is left to the caller: a device that steps the grains).
    pub fn step_fluid(&mut self) -> Result<StepReport, PhysicsError> {
        let t = Instant::now();
        self.average();
        let t = lap(&mut self.counters.coupling_time, t);
        let report = self.fluid.step(self.fluid_dt())?;
        let t = lap(&mut self.counters.fluid_time, t);
        self.apply_forces()?;
        lap(&mut self.counters.coupling_time, t);
        self.count_step(report);
        Ok(report)
    }

    fn count_step(&mut self, report: StepReport) {
        self.counters.fluid_steps += 1;
        self.counters.solver_iterations += report.solve.iterations as u64;
        self.counters.max_solver_iterations = self
            .counters
            .max_solver_iterations
            .max(report.solve.iterations);
        self.counters.max_courant = self.counters.max_courant.max(report.courant);
        self.last = report;
    }

    /// Sets the share of the fluid's force on the particles and clumps (clamped to 0–1); the
    /// fluid itself always feels the full drag. A preparation device: a deposit settled dry
    /// is brought under water by ramping it from 0 to 1 (a step from dry to wet releases the
    /// contacts' stored weight at once and can throw a light structure off its footing).
    pub fn set_load_scale(&mut self, s: f64) {
        self.load_scale = s.clamp(0.0, 1.0);
    }

    /// The share of the fluid's force applied.
    pub fn load_scale(&self) -> f64 {
        self.load_scale
    }

    /// The share of each cell, of each cell's weight support and of each face that the
    /// clumps' boxes leave open ([`Cover`]).
    pub fn cover(&self) -> Cover {
        let bodies: Vec<_> = self
            .dem
            .clumps
            .iter()
            .zip(&self.boxes)
            .map(|(c, b)| (c.pos, c.orientation, *b))
            .collect();
        body_cover(self.fluid.grid(), &bodies)
    }

    /// The particles' sums per cell that the averaging reads (step 1): each free particle
    /// inside the grid spread over the cells with trilinear weights, in storage order.
    pub fn cell_sums(&self) -> CellSums {
        let g = *self.fluid.grid();
        let mut sums = CellSums::zeros(g.cells());
        let ps = &self.dem.particles;
        for k in 0..ps.len() {
            if ps.clump[k] != NO_CLUMP {
                continue;
            }
            let s = ps.shape[k];
            if !inside_grid(&g, s.pos) {
                // outside the grid a grain is in no cell: it takes no share of any
                continue;
            }
            let v = ps.motion[k].vel;
            let vp = 4.0 / 3.0 * std::f64::consts::PI * s.radius.powi(3);
            let d = 2.0 * s.radius;
            // plain trilinear shares, in every cell: moving the shares of covered cells into
            // their neighbours would pack the soil under a structure's footprint into the
            // cells below it (a porosity near the floor value, a bed that hardly lets water
            // through under the base)
            let w = g.weights(s.pos);
            for &(c, wt) in &w {
                if wt == 0.0 {
                    continue;
                }
                sums.solid[c] += wt * vp;
                for a in 0..3 {
                    sums.momentum[c][a] += wt * vp * v[a];
                }
                sums.d3[c] += wt * d * d * d;
                sums.d2[c] += wt * d * d;
            }
        }
        sums
    }

    /// Step 1: open shares, porosity, solid velocity and diameter per cell from the particles.
    fn average(&mut self) {
        let sums = self.cell_sums();
        self.finish_average(&sums);
    }

    /// Step 1 from the particles' sums: the clumps' cover, and per cell the porosity over the
    /// open volume the weights reach, the mean solid velocity and the Sauter diameter.
    fn finish_average(&mut self, sums: &CellSums) {
        let g = *self.fluid.grid();
        let nc = g.cells();
        let cover = self.cover();
        self.fluid.set_open(&cover.cells, &cover.faces);
        let (solid, mom) = (&sums.solid, &sums.momentum);
        let vol = g.volume();
        for c in 0..nc {
            self.fluid.grain_share[c] = solid[c] / vol;
            let reach = cover.kernel[c] * vol;
            self.fluid.porosity[c] = if reach > 0.0 {
                1.0 - solid[c] / reach
            } else {
                1.0
            };
            if solid[c] > 0.0 {
                self.fluid.solid_velocity[c] = std::array::from_fn(|a| mom[c][a] / solid[c]);
                self.fluid.diameter[c] = sums.d3[c] / sums.d2[c];
            } else {
                self.fluid.solid_velocity[c] = ZERO;
                self.fluid.diameter[c] = 0.0;
            }
        }
    }

    /// The fluid's half of a coupled step from particle sums made elsewhere (a device that
    /// holds the grains, [`crate::gpu::GpuWorld::coupled_step_cells`]): the averaging
    /// finished from `sums` (as [`CoupledWorld::cell_sums`] gives them), one fluid step and
    /// the clumps' loads set; the particles' forces are left to the caller, who computes them
    /// from [`CoupledWorld::force_fields`]. The clumps' poses must be current.
    pub fn step_fluid_from(&mut self, sums: &CellSums) -> Result<StepReport, PhysicsError> {
        let nc = self.fluid.grid().cells();
        if sums.solid.len() != nc {
            return Err(PhysicsError::InvalidParameter(format!(
                "sums of {} cells for a grid of {nc}",
                sums.solid.len()
            )));
        }
        let t = Instant::now();
        self.finish_average(sums);
        let t = lap(&mut self.counters.coupling_time, t);
        let report = self.fluid.step(self.fluid_dt())?;
        let t = lap(&mut self.counters.fluid_time, t);
        self.apply_body_loads();
        lap(&mut self.counters.coupling_time, t);
        self.count_step(report);
        Ok(report)
    }

    /// What the fluid's force on a particle reads (step 3), per cell and for the free water
    /// over the grid.
    pub fn force_fields(&self) -> ForceFields {
        let grad = self.fluid.pressure_gradient();
        let u = self.fluid.cell_velocity();
        let active = self.fluid.active();
        let cells = (0..self.fluid.grid().cells())
            .map(|c| CellField {
                beta: self.fluid.beta_per_solid[c],
                velocity: u[c],
                gradient: grad[c],
                active: active[c],
            })
            .collect();
        let patches = self
            .fluid
            .patches()
            .iter()
            .filter(|q| q.face == Face::ZMax)
            .cloned()
            .collect();
        ForceFields {
            density: self.fluid.params().density,
            gravity: self.fluid.gravity(),
            load_scale: self.load_scale,
            patches,
            cells,
        }
    }

    /// Step 3: the fluid's force on every particle and on every clump.
    fn apply_forces(&mut self) -> Result<(), PhysicsError> {
        let g = *self.fluid.grid();
        let rho = self.fluid.params().density;
        let grav = self.fluid.gravity();
        let grad = self.fluid.pressure_gradient();
        let u = self.fluid.cell_velocity();
        let active = self.fluid.active();
        let beta = &self.fluid.beta_per_solid;
        let scale = self.load_scale;
        let patches = self.fluid.patches();
        let levels = self.fluid.levels();
        let ps = &self.dem.particles;
        // Each particle's force on its own (by persistent id, in parallel): the same
        // arithmetic whatever the split.
        let chunk = chunk_rows(self.forces.len());
        self.forces
            .par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(c, out)| {
                for (o, force) in out.iter_mut().enumerate() {
                    let k = ps.index_of[c * chunk + o] as usize;
                    if ps.clump[k] != NO_CLUMP {
                        *force = ZERO;
                        continue;
                    }
                    let s = ps.shape[k];
                    let vp = 4.0 / 3.0 * std::f64::consts::PI * s.radius.powi(3);
                    if !inside_grid(&g, s.pos) {
                        // the free water over the grid is still: under its level buoyancy
                        // alone, above it nothing
                        let wet = free_level(patches, levels, s.pos).is_some_and(|h| s.pos[2] < h);
                        *force = if wet {
                            [0.0, 0.0, scale * vp * rho * grav]
                        } else {
                            ZERO
                        };
                        continue;
                    }
                    let v = ps.motion[k].vel;
                    let mut f = ZERO;
                    for &(c, wt) in &active_weights(&g, active, s.pos) {
                        if wt == 0.0 {
                            continue;
                        }
                        let b = beta[c];
                        for a in 0..3 {
                            f[a] += wt * (b * (u[c][a] - v[a]) - grad[c][a]);
                        }
                    }
                    // −V_p ∇p with ∇p = ∇P − ρ g (g along −z): the buoyancy is +ρ g V_p in z
                    f[2] += rho * grav;
                    *force = std::array::from_fn(|a| scale * vp * f[a]);
                }
            });
        self.dem.set_particle_forces(self.forces.clone())?;
        self.apply_body_loads();
        Ok(())
    }

    /// The clumps' loads: the pressure over the faces of their boxes.
    fn apply_body_loads(&mut self) {
        let loads: Vec<(Vector3<f64>, Vector3<f64>)> = (0..self.dem.clumps.len())
            .map(|i| self.body_pressure_load(i))
            .collect();
        for (c, (f, t)) in self.dem.clumps.iter_mut().zip(loads) {
            c.ext_force = f * self.load_scale;
            c.ext_torque = t * self.load_scale;
        }
    }

    /// Pore pressure (not piezometric) at a point on a body's face with outward normal `n`: the
    /// fluid's, interpolated over the active cells around the first point outward of the face
    /// that has any (half a cell out, then a cell, …); above the grid, the
    /// hydrostatic pressure of the water level of the top-face patch over the point just
    /// outside the face (zero where no level covers it, or above the water).
    pub fn face_pressure(&self, x: Vector3<f64>, n: Vector3<f64>) -> f64 {
        let g = self.fluid.grid();
        let rho = self.fluid.params().density;
        let grav = self.fluid.gravity();
        let hmin = g.cell.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = g.hi();
        for k in 1..=4 {
            let q = x + n * (0.5 * k as f64 * hmin);
            let inside = (0..3).all(|a| q[a] >= g.lo[a] && q[a] <= hi[a]);
            if !inside {
                break;
            }
            // interpolated over the active cells around the point, so that the load changes
            // continuously as the body moves over the cells
            let w = active_weights(g, self.fluid.active(), [q[0], q[1], q[2]]);
            if w.iter().any(|&(_, x)| x > 0.0) {
                let p: f64 = w.iter().map(|&(c, x)| x * self.fluid.pressure[c]).sum();
                return p - rho * grav * x[2];
            }
        }
        // above (or beside) the grid: the water level over the point just outside the face
        // (a side face at a patch's edge sees the water on its own side)
        let q = x + n * (0.5 * hmin);
        let level = free_level(
            self.fluid.patches(),
            self.fluid.levels(),
            [q[0], q[1], q[2]],
        );
        match level {
            Some(h) => rho * grav * (h - x[2]).max(0.0),
            None => 0.0,
        }
    }

    /// Force and moment about the centre of mass of the water pressure on clump `i`'s box
    /// (midpoint rule on a square grid of sample points per face).
    pub fn body_pressure_load(&self, i: usize) -> (Vector3<f64>, Vector3<f64>) {
        let c = &self.dem.clumps[i];
        let b = &self.boxes[i];
        let m = self.samples;
        let mut force = Vector3::zeros();
        let mut torque = Vector3::zeros();
        for a in 0..3 {
            let (u, w) = ((a + 1) % 3, (a + 2) % 3);
            let area = (b.hi[u] - b.lo[u]) * (b.hi[w] - b.lo[w]) / (m * m) as f64;
            for up in [false, true] {
                let mut nb = Vector3::zeros();
                nb[a] = if up { 1.0 } else { -1.0 };
                let nw = c.orientation.transform_vector(&nb);
                for iu in 0..m {
                    for iw in 0..m {
                        let mut l = Vector3::zeros();
                        l[a] = if up { b.hi[a] } else { b.lo[a] };
                        l[u] = b.lo[u] + (iu as f64 + 0.5) / m as f64 * (b.hi[u] - b.lo[u]);
                        l[w] = b.lo[w] + (iw as f64 + 0.5) / m as f64 * (b.hi[w] - b.lo[w]);
                        let r = c.orientation.transform_vector(&l);
                        let p = self.face_pressure(c.pos + r, nw);
                        let f = -nw * (p * area);
                        force += f;
                        torque += r.cross(&f);
                    }
                }
            }
        }
        (force, torque)
    }
}

/// The trilinear weights of a sample along one axis: two cells (as offsets 0–2 from the cell
/// before the sample's) and their weights.
type AxisWeights = [(usize, f64); 2];

/// The share of each cell, of each cell's weight support and of each face of grid `g` that
/// the boxes (each a centre, an orientation and a box in the body frame) leave open: each point
/// of [`COVER_SAMPLES`]³ per cell counts as covered by the product over the box's axes of a
/// ramp from 0 half a sample outside the face to 1 half a sample inside. A face's share is
/// that of its control volume (from the centre of the cell on one side to that of the cell on
/// the other; the inner half on the grid's walls). For a box aligned with the grid the cell
/// and face shares are exact wherever its faces lie; for any box they change continuously with
/// its pose.
pub fn body_cover(
    g: &crate::physics::fluid::FluidGrid,
    bodies: &[(Vector3<f64>, UnitQuaternion<f64>, BodyBox)],
) -> Cover {
    let g = *g;
    let s = COVER_SAMPLES;
    let nc = g.cells();
    let mut cells = vec![1.0; nc];
    let mut kernel = vec![1.0; nc];
    // covered share of the lower and upper half of each cell along each axis
    let mut halves = vec![[[0.0f64; 2]; 3]; nc];
    let step: [f64; 3] = std::array::from_fn(|a| g.cell[a] / s as f64);
    let per_cell = 1.0 / (s * s * s) as f64;
    // the trilinear weights ([`FluidGrid::axis_weights`]) of each sample position along each
    // axis: two cells, as offsets 0–2 from the cell before the sample's, and their weights
    let sample_weights: [Vec<Vec<AxisWeights>>; 3] = std::array::from_fn(|a| {
        (0..g.dims[a])
            .map(|i| {
                (0..s)
                    .map(|m| {
                        let x = (i as f64 + (m as f64 + 0.5) / s as f64) - 0.5;
                        let (lo, hi, t) = g.axis_weights(a, x);
                        [(1 + lo - i, 1.0 - t), (1 + hi - i, t)]
                    })
                    .collect()
            })
            .collect()
    });
    // 1-D shares of a whole cell's samples in the weights of the cells before, at and after
    // it, per axis and cell: a wholly covered cell takes their products from the supports
    let table: [Vec<[f64; 3]>; 3] = std::array::from_fn(|a| {
        sample_weights[a]
            .iter()
            .map(|subs| {
                let mut t = [0.0; 3];
                for pair in subs {
                    for &(o, w) in pair {
                        t[o] += w / s as f64;
                    }
                }
                t
            })
            .collect()
    });
    for &(pos, orientation, ref b) in bodies {
        let rot = orientation.to_rotation_matrix();
        // the ramp of each body axis is one sample wide along the world axis nearest it
        let ramp: [f64; 3] = std::array::from_fn(|a| {
            let d = rot.matrix().column(a);
            let w = (0..3).max_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs()));
            step[w.unwrap_or(a)]
        });
        let local = |p: [f64; 3]| orientation.inverse_transform_vector(&(Vector3::from(p) - pos));
        // the covered share of a point: 1 inside, 0 outside, linear across one sample
        // width at each face (a product over the axes, so that a tensor grid of samples
        // integrates an aligned box exactly)
        let inside = |p: [f64; 3]| {
            let l = local(p);
            let mut f = 1.0;
            for a in 0..3 {
                let d = (l[a] - b.lo[a]).min(b.hi[a] - l[a]);
                f *= (d / ramp[a] + 0.5).clamp(0.0, 1.0);
                if f == 0.0 {
                    break;
                }
            }
            f
        };
        // the cells the box (grown by a ramp) can reach
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for m in 0..8 {
            let corner = Vector3::from_fn(|a, _| if m >> a & 1 == 1 { b.hi[a] } else { b.lo[a] });
            let w = pos + orientation.transform_vector(&corner);
            for a in 0..3 {
                lo[a] = lo[a].min(w[a]);
                hi[a] = hi[a].max(w[a]);
            }
        }
        let pad = ramp.iter().cloned().fold(0.0, f64::max);
        let range: [Option<(usize, usize)>; 3] = std::array::from_fn(|a| {
            let i0 = ((lo[a] - pad - g.lo[a]) / g.cell[a]).floor();
            let i1 = ((hi[a] + pad - g.lo[a]) / g.cell[a]).floor();
            let n = g.dims[a] as f64;
            (i1 >= 0.0 && i0 < n).then(|| (i0.max(0.0) as usize, i1.min(n - 1.0) as usize))
        });
        let [Some(rx), Some(ry), Some(rz)] = range else {
            continue;
        };
        for k in rz.0..=rz.1 {
            for j in ry.0..=ry.1 {
                for i in rx.0..=rx.1 {
                    let base = [i, j, k];
                    let cell = g.index(base);
                    // the cell's extent along each body axis, from its corners
                    let mut span = [[f64::INFINITY, f64::NEG_INFINITY]; 3];
                    for m in 0..8 {
                        let corner: [f64; 3] = std::array::from_fn(|a| {
                            g.lo[a] + (base[a] + (m >> a & 1)) as f64 * g.cell[a]
                        });
                        let l = local(corner);
                        for a in 0..3 {
                            span[a][0] = span[a][0].min(l[a]);
                            span[a][1] = span[a][1].max(l[a]);
                        }
                    }
                    let outside = (0..3).any(|a| {
                        span[a][1] <= b.lo[a] - 0.5 * ramp[a]
                            || span[a][0] >= b.hi[a] + 0.5 * ramp[a]
                    });
                    if outside {
                        continue;
                    }
                    let within = (0..3).all(|a| {
                        span[a][0] >= b.lo[a] + 0.5 * ramp[a]
                            && span[a][1] <= b.hi[a] - 0.5 * ramp[a]
                    });
                    if within {
                        cells[cell] -= 1.0;
                        halves[cell] = [[1.0; 2]; 3];
                        for d in 0..27 {
                            let off = [d % 3, (d / 3) % 3, d / 9];
                            let mut w = 1.0;
                            let mut to = [0usize; 3];
                            for a in 0..3 {
                                w *= table[a][base[a]][off[a]];
                                if w == 0.0 {
                                    break;
                                }
                                to[a] = base[a] + off[a] - 1;
                            }
                            if w != 0.0 {
                                kernel[g.index(to)] -= w;
                            }
                        }
                        continue;
                    }
                    let mut covered = 0.0;
                    let mut half = [[0.0; 2]; 3];
                    // the samples' weights in the 3 × 3 × 3 cells around this one
                    let mut reach = [0.0; 27];
                    for m in 0..s * s * s {
                        let sub = [m % s, (m / s) % s, m / (s * s)];
                        let p: [f64; 3] = std::array::from_fn(|a| {
                            g.lo[a]
                                + (base[a] as f64 + (sub[a] as f64 + 0.5) / s as f64) * g.cell[a]
                        });
                        let f = inside(p);
                        if f == 0.0 {
                            continue;
                        }
                        covered += f;
                        for a in 0..3 {
                            half[a][(2 * sub[a] >= s) as usize] += f;
                        }
                        let [wx, wy, wz] =
                            std::array::from_fn(|a| sample_weights[a][base[a]][sub[a]]);
                        for (oz, vz) in wz {
                            for (oy, vy) in wy {
                                let fyz = f * vz * vy;
                                for (ox, vx) in wx {
                                    reach[ox + 3 * oy + 9 * oz] += fyz * vx;
                                }
                            }
                        }
                    }
                    for (d, &r) in reach.iter().enumerate() {
                        if r != 0.0 {
                            let to = [
                                base[0] + d % 3 - 1,
                                base[1] + (d / 3) % 3 - 1,
                                base[2] + d / 9 - 1,
                            ];
                            kernel[g.index(to)] -= r * per_cell;
                        }
                    }
                    cells[cell] -= covered * per_cell;
                    for a in 0..3 {
                        for h in 0..2 {
                            halves[cell][a][h] =
                                (halves[cell][a][h] + 2.0 * half[a][h] * per_cell).min(1.0);
                        }
                    }
                }
            }
        }
    }
    // a face's share is that of its control volume, from the centre of the cell on one side
    // to the centre of the cell on the other (the inner half on the grid's walls): the upper
    // half of the one and the lower half of the other, so it changes as smoothly as the cells'
    // shares while a body's face passes the face's plane
    let faces: [Vec<f64>; 3] = std::array::from_fn(|a| {
        let fd = g.face_dims(a);
        let mut v = vec![1.0; fd[0] * fd[1] * fd[2]];
        for k in 0..fd[2] {
            for j in 0..fd[1] {
                for i in 0..fd[0] {
                    let f = [i, j, k];
                    let mut sum = 0.0;
                    let mut parts = 0.0;
                    if f[a] > 0 {
                        let mut c = f;
                        c[a] -= 1;
                        sum += halves[g.index(c)][a][1];
                        parts += 1.0;
                    }
                    if f[a] < g.dims[a] {
                        sum += halves[g.index(f)][a][0];
                        parts += 1.0;
                    }
                    v[g.face_index(a, f)] = (1.0 - sum / parts).clamp(0.0, 1.0);
                }
            }
        }
        v
    });
    for x in cells.iter_mut().chain(kernel.iter_mut()) {
        *x = x.clamp(0.0, 1.0);
    }
    Cover {
        cells,
        kernel,
        faces,
    }
}

/// Whether a grain's centre lies in the fluid grid's height (a centre on its top or bottom
/// counts as inside). The grid spans the box across (x and y, periodic or walled: a periodic
/// axis may hold centres a little past the box until they are wrapped), so only z is checked.
pub fn inside_grid(g: &crate::physics::fluid::FluidGrid, p: V3) -> bool {
    p[2] >= g.lo[2] && p[2] <= g.hi()[2]
}

/// The level (model m above the floor) of the top-face patch over point `p`, the last one
/// listed where patches overlap (as for the pressure on a body's faces); `None` where no
/// level covers it.
fn free_level(patches: &[crate::physics::fluid::Patch], levels: &[f64], p: V3) -> Option<f64> {
    patches
        .iter()
        .rev()
        .find(|q| {
            q.face == Face::ZMax
                && p[0] >= q.lo[0]
                && p[0] <= q.hi[0]
                && p[1] >= q.lo[1]
                && p[1] <= q.hi[1]
        })
        .map(|q| levels[q.level])
}

fn check_substeps(substeps: u32) -> Result<(), PhysicsError> {
    if substeps == 0 {
        return Err(PhysicsError::InvalidParameter(
            "fluid substeps must be at least 1".into(),
        ));
    }
    Ok(())
}

/// Trilinear weights of `p`, renormalised over the active cells (a particle next to an
/// impervious body puts its whole volume into the cells that carry flow).
fn active_weights(
    g: &crate::physics::fluid::FluidGrid,
    active: &[bool],
    p: V3,
) -> [(usize, f64); 8] {
    let mut w = g.weights(p);
    let sum: f64 = w.iter().filter(|(c, _)| active[*c]).map(|(_, x)| x).sum();
    for (c, x) in w.iter_mut() {
        *x = if active[*c] && sum > 0.0 {
            *x / sum
        } else {
            0.0
        };
    }
    w
}
