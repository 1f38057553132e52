//! The pore water: volume-averaged Navier–Stokes on a coarse structured grid (DESIGN §2.3).
//!
//! Unknowns: the superficial (Darcy) velocity `q = n u` on the cell faces of a staggered (MAC)
//! grid and the pressure at the cell centres. The equations are
//!
//! ```text
//! ∂n/∂t + ∇·q = 0
//! ρ [∂q/∂t + ∇·(q q / n)] = −n ∇p + n ρ g − β (q/n − v_s)
//! ```
//!
//! with `β` the drag law's exchange coefficient ([`crate::physics::coupling::drag`]). Gravity
//! points along −z with magnitude `g` (N g in a centrifuge model), and the pressure is kept as
//! the *piezometric* pressure `P = p + ρ g z` (Pa; `P / (ρ g)` is the hydraulic head), so that
//! `−n ∇p + n ρ g = −n ∇P` and a water level `H` above a face is the boundary value `P = ρ g H`.
//!
//! # Time step
//! One step of length `Δt` is a projection in which the drag and the pressure are both implicit:
//!
//! ```text
//! (ρ/Δt + β_f/n_f) q_f^{n+1} = ρ q_f^n/Δt − ρ A_f^n + β_f v_s,f − n_f (∇P^{n+1})_f
//! Σ_faces A_f q_f^{n+1} = −V_c (n_c^{n+1} − n_c^n) / Δt
//! ```
//!
//! Substituting the first into the second gives a symmetric positive definite equation for
//! `P^{n+1}`, solved by IC(0)-preconditioned conjugate gradients ([`solver`]) to a relative
//! residual [`FluidParams::tolerance`]. `β` is evaluated with the previous step's slip speed
//! (one Picard lag). Because the drag is implicit, the step is not bounded by the drag
//! relaxation time `ρ n / β`. The advection term `A` is explicit, first-order upwind; its
//! Courant number is reported ([`StepReport::courant`]; the largest of a run is in its summary,
//! 0.12 for the quick-levee preset), and a step that starts above [`MAX_COURANT`] is refused
//! ([`PhysicsError::FluidCourant`]) before the flow diverges.
//!
//! The `∂n/∂t` term is used as it comes from the particles, without smoothing: the porosity is
//! computed with trilinear (cloud-in-cell) weights, so it changes smoothly as particles cross
//! faces, and the mass balance is then exact to the solver tolerance (tested).
//!
//! # Boundaries and the solid mask
//! Every face of the box is no-flux unless a [`Patch`] gives part of it a water level, where the
//! pressure is hydrostatic above the face: `P = ρ g max(H, z_face)` (a face above the water
//! is at atmospheric pressure). An impervious body (the structure) covers a share of some
//! cells and faces ([`Fluid::set_open`]): each face carries flow through its open share `α`
//! of area only. The shares change continuously as a body moves, so the flow does too; a
//! cell open by less than [`MIN_OPEN`] is inactive and no flow crosses its faces. The water a
//! cell stores changes with the grains in it, [`Fluid::grain_share`] `s`, so the mass
//! balance is `Σ_f α_f A_f q_f = V ∂s/∂t`. The body's own motion pushes no water: it rests
//! on the grains by contact overlaps, whose jitter would otherwise pump water in and out of
//! the cells under it; the water the grains it pushes aside displace is in their share.
//! Without any water-level face the pressure is fixed to zero in the first active cell (a
//! closed box).

pub mod solver;

/// Open share of a cell's volume below which the cell is inactive (taken out of the pressure
/// system): such a sliver carries almost no flow, and keeping it would only worsen the
/// system's conditioning.
pub const MIN_OPEN: f64 = 0.02;

/// Largest face Courant number `|q/n| Δt / h` a step with advection accepts: the explicit
/// first-order upwind term is stable below about one cell per step. The quick-levee preset runs
/// to its end under it (its largest, `summary.json`'s `max_fluid_courant`, is 0.12), to the
/// same final state as without the check; clear water driven between two levels with nothing
/// to resist it passes it and then diverges within a few steps.
pub const MAX_COURANT: f64 = 1.0;

use crate::physics::drag::DragLaw;
use crate::physics::error::PhysicsError;
use crate::physics::math::V3;
pub use solver::{Pcg, SolveReport, StencilMatrix};

/// A structured grid of `dims` cells of size `cell` starting at `lo`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FluidGrid {
    /// Lower corner (m).
    pub lo: V3,
    /// Cells per axis.
    pub dims: [usize; 3],
    /// Cell size per axis (m).
    pub cell: V3,
}

impl FluidGrid {
    /// A grid of `dims` cells over the box `[lo, hi]`.
    pub fn over(lo: V3, hi: V3, dims: [usize; 3]) -> Self {
        FluidGrid {
            lo,
            dims,
            cell: std::array::from_fn(|a| (hi[a] - lo[a]) / dims[a].max(1) as f64),
        }
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Upper corner (m).
    pub fn hi(&self) -> V3 {
        std::array::from_fn(|a| self.lo[a] + self.dims[a] as f64 * self.cell[a])
    }

    /// Linear index of cell `(i, j, k)`: x fastest.
    #[inline]
    pub fn index(&self, c: [usize; 3]) -> usize {
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    /// Cell coordinates of linear index `c`.
    #[inline]
    pub fn coords(&self, c: usize) -> [usize; 3] {
        let i = c % self.dims[0];
        let j = (c / self.dims[0]) % self.dims[1];
        [i, j, c / (self.dims[0] * self.dims[1])]
    }

    /// Centre of a cell (m).
    pub fn centre(&self, c: [usize; 3]) -> V3 {
        std::array::from_fn(|a| self.lo[a] + (c[a] as f64 + 0.5) * self.cell[a])
    }

    /// Cell volume (m³).
    pub fn volume(&self) -> f64 {
        self.cell[0] * self.cell[1] * self.cell[2]
    }

    /// Area of a face normal to axis `a` (m²).
    pub fn face_area(&self, a: usize) -> f64 {
        let (b, c) = others(a);
        self.cell[b] * self.cell[c]
    }

    /// Faces per axis of the faces normal to `a`: `dims` with one more along `a`.
    pub fn face_dims(&self, a: usize) -> [usize; 3] {
        let mut d = self.dims;
        d[a] += 1;
        d
    }

    /// Linear index of the face normal to `a` at `f` (its index along `a` runs to `dims[a]`).
    #[inline]
    pub fn face_index(&self, a: usize, f: [usize; 3]) -> usize {
        let d = self.face_dims(a);
        f[0] + d[0] * (f[1] + d[1] * f[2])
    }

    /// The cell containing `p`, clamped into the grid.
    pub fn cell_of(&self, p: V3) -> [usize; 3] {
        std::array::from_fn(|a| {
            let f = ((p[a] - self.lo[a]) / self.cell[a]).floor();
            (f.max(0.0) as usize).min(self.dims[a] - 1)
        })
    }

    /// The one-axis part of [`FluidGrid::weights`] at `s`, the position along axis `a` in
    /// cells from the first centre: the cells below and above and the weight `t` of the one
    /// above (`1 − t` below); folded onto the end cell beyond the outermost centres.
    pub fn axis_weights(&self, a: usize, s: f64) -> (usize, usize, f64) {
        let n = self.dims[a];
        if n == 1 || s <= 0.0 {
            (0, 0, 0.0)
        } else if s >= (n - 1) as f64 {
            (n - 1, n - 1, 0.0)
        } else {
            let i = s.floor();
            (i as usize, i as usize + 1, s - i)
        }
    }

    /// Trilinear (cloud-in-cell) weights of the cell centres around `p`: up to eight cells and
    /// weights summing to one. Along an axis where `p` lies outside the outermost centres the
    /// weight folds onto the boundary cell, so nothing is lost at the walls.
    pub fn weights(&self, p: V3) -> [(usize, f64); 8] {
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        let mut t = [0.0; 3];
        for a in 0..3 {
            (lo[a], hi[a], t[a]) = self.axis_weights(a, (p[a] - self.lo[a]) / self.cell[a] - 0.5);
        }
        let mut out = [(0usize, 0.0); 8];
        for (m, o) in out.iter_mut().enumerate() {
            let mut c = [0usize; 3];
            let mut w = 1.0;
            for a in 0..3 {
                if m >> a & 1 == 1 {
                    c[a] = hi[a];
                    w *= t[a];
                } else {
                    c[a] = lo[a];
                    w *= 1.0 - t[a];
                }
            }
            *o = (self.index(c), w);
        }
        out
    }
}

/// The other two axes, in cyclic order.
#[inline]
fn others(a: usize) -> (usize, usize) {
    ((a + 1) % 3, (a + 2) % 3)
}

/// One of the six faces of the grid's box.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Face {
    /// x = lo.
    XMin,
    /// x = hi.
    XMax,
    /// y = lo.
    YMin,
    /// y = hi.
    YMax,
    /// z = lo (the bottom).
    ZMin,
    /// z = hi (the top).
    ZMax,
}

impl Face {
    /// Every face.
    pub const ALL: [Face; 6] = [
        Face::XMin,
        Face::XMax,
        Face::YMin,
        Face::YMax,
        Face::ZMin,
        Face::ZMax,
    ];

    /// Normal axis and whether this is the upper side.
    pub fn axis(self) -> (usize, bool) {
        match self {
            Face::XMin => (0, false),
            Face::XMax => (0, true),
            Face::YMin => (1, false),
            Face::YMax => (1, true),
            Face::ZMin => (2, false),
            Face::ZMax => (2, true),
        }
    }
}

/// A part of a box face held at a water level: the face cells whose centres lie within
/// `[lo, hi]` (m, the two in-face coordinates in cyclic order after the normal axis: y, z for
/// an x face, z, x for a y face, x, y for a z face). Later patches override earlier ones.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Patch {
    /// The box face.
    pub face: Face,
    /// Lower bounds of the in-face coordinates (m).
    pub lo: [f64; 2],
    /// Upper bounds (m).
    pub hi: [f64; 2],
    /// Index of the water level (see [`Fluid::set_level`]).
    pub level: usize,
}

impl Patch {
    /// The top face over `x_lo ≤ x ≤ x_hi` (m), across the whole width, at water level
    /// `level` (a reach of a river bank either side of a structure).
    pub fn top_x(x_lo: f64, x_hi: f64, level: usize) -> Self {
        Patch {
            face: Face::ZMax,
            lo: [x_lo, f64::NEG_INFINITY],
            hi: [x_hi, f64::INFINITY],
            level,
        }
    }

    /// The whole of `face` at water level `level`.
    pub fn whole(face: Face, level: usize) -> Self {
        Patch {
            face,
            lo: [f64::NEG_INFINITY; 2],
            hi: [f64::INFINITY; 2],
            level,
        }
    }
}

/// Fluid properties and solver settings.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FluidParams {
    /// Density (kg/m³).
    pub density: f64,
    /// Dynamic viscosity (Pa·s).
    pub viscosity: f64,
    /// Drag law.
    pub drag: DragLaw,
    /// Lower clamp of the porosity (–).
    pub porosity_min: f64,
    /// Relative residual at which the pressure solve stops.
    pub tolerance: f64,
    /// Iteration limit of the pressure solve; reaching it is an error.
    pub max_iterations: u32,
    /// Whether the advection term `∇·(q q / n)` is included.
    pub advection: bool,
}

impl Default for FluidParams {
    /// Water at 20 °C with Ergun drag, porosity clamped to [0.2, 1], solve to 1e-10.
    fn default() -> Self {
        FluidParams {
            density: 1000.0,
            viscosity: 1.0e-3,
            drag: DragLaw::Ergun,
            porosity_min: 0.2,
            tolerance: 1e-10,
            max_iterations: 2000,
            advection: true,
        }
    }
}

/// What one fluid step did.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepReport {
    /// The pressure solve.
    pub solve: SolveReport,
    /// Net volume flow out through the water-level faces (m³/s).
    pub boundary_outflow: f64,
    /// Rate of change of the pore volume of the active cells, `−Σ V ∂s/∂t` (m³/s).
    pub pore_volume_rate: f64,
    /// Largest advective Courant number `|u| Δt / h` over the faces.
    pub courant: f64,
}

/// The fluid state on its grid.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Fluid {
    grid: FluidGrid,
    params: FluidParams,
    gravity: f64,
    patches: Vec<Patch>,
    levels: Vec<f64>,
    /// Water level index of each boundary face element, per box face (`None`: no flux).
    face_level: [Vec<Option<usize>>; 6],
    /// Porosity per cell (–), clamped.
    pub porosity: Vec<f64>,
    /// Mean solid velocity per cell (m/s).
    pub solid_velocity: Vec<V3>,
    /// Mean (Sauter) particle diameter per cell (m); 0 where there is no solid.
    pub diameter: Vec<f64>,
    /// Whether each cell carries flow (false under an impervious body).
    active: Vec<bool>,
    /// Share of each cell's volume outside impervious bodies (0–1).
    open: Vec<f64>,
    /// Share of each cell's volume held by grains, `s` (–): its rate is the storage term.
    /// Without grains (a fluid on its own) it stays 0 and the porosity is set directly.
    pub grain_share: Vec<f64>,
    grain_share_old: Vec<f64>,
    /// Share of each face's area outside impervious bodies, per axis (0 on the faces of an
    /// inactive cell).
    face_open: [Vec<f64>; 3],
    /// Piezometric pressure `p + ρ g z` per cell (Pa).
    pub pressure: Vec<f64>,
    /// Superficial velocity on the faces normal to each axis (m/s).
    pub flux: [Vec<f64>; 3],
    /// Drag exchange coefficient `β / (1 − n)` per cell at the last step (kg/(m³·s)).
    pub beta_per_solid: Vec<f64>,
    matrix: StencilMatrix,
    rhs: Vec<f64>,
    pcg: Pcg,
    /// Face coefficients of the last step: `1 / a_f` and `r_f / a_f`.
    inv_a: [Vec<f64>; 3],
    r_over_a: [Vec<f64>; 3],
    steps: u64,
    iterations: u64,
}

impl Fluid {
    /// A fluid at rest on `grid` under gravity `g` (m/s², along −z), with every cell at
    /// porosity 1 and the given boundary patches (water levels all start at 0: set them with
    /// [`Fluid::set_level`] before the first step).
    pub fn new(
        grid: FluidGrid,
        params: FluidParams,
        gravity: f64,
        patches: Vec<Patch>,
    ) -> Result<Self, PhysicsError> {
        let bad = |m: String| Err(PhysicsError::InvalidParameter(m));
        if grid.dims.contains(&0) {
            return bad(format!(
                "fluid grid dims {:?}: every axis needs a cell",
                grid.dims
            ));
        }
        if grid.cell.iter().any(|&h| !(h.is_finite() && h > 0.0)) {
            return bad(format!(
                "fluid cell size {:?} m must be positive",
                grid.cell
            ));
        }
        if !(params.density > 0.0 && params.density.is_finite()) {
            return bad(format!(
                "fluid density {} kg/m³ must be positive",
                params.density
            ));
        }
        if !(params.viscosity > 0.0 && params.viscosity.is_finite()) {
            return bad(format!(
                "fluid viscosity {} Pa·s must be positive",
                params.viscosity
            ));
        }
        if !(params.porosity_min > 0.0 && params.porosity_min < 1.0) {
            return bad(format!(
                "porosity_min {} must be in (0, 1)",
                params.porosity_min
            ));
        }
        if !(params.tolerance > 0.0 && params.tolerance < 1.0) {
            return bad(format!(
                "solver tolerance {} must be in (0, 1)",
                params.tolerance
            ));
        }
        if !(gravity >= 0.0 && gravity.is_finite()) {
            return bad(format!("gravity {gravity} m/s² must be finite and ≥ 0"));
        }
        let nlevels = patches.iter().map(|p| p.level + 1).max().unwrap_or(0);
        let nc = grid.cells();
        let face_level = std::array::from_fn(|s| {
            let face = Face::ALL[s];
            let (a, _) = face.axis();
            let (b, c) = others(a);
            let mut v = vec![None; grid.dims[b] * grid.dims[c]];
            for jc in 0..grid.dims[c] {
                for jb in 0..grid.dims[b] {
                    let u = grid.lo[b] + (jb as f64 + 0.5) * grid.cell[b];
                    let w = grid.lo[c] + (jc as f64 + 0.5) * grid.cell[c];
                    for p in patches.iter().filter(|p| p.face == face) {
                        if u >= p.lo[0] && u <= p.hi[0] && w >= p.lo[1] && w <= p.hi[1] {
                            v[jb + grid.dims[b] * jc] = Some(p.level);
                        }
                    }
                }
            }
            v
        });
        let nf = |a: usize| {
            let d = grid.face_dims(a);
            d[0] * d[1] * d[2]
        };
        Ok(Fluid {
            grid,
            params,
            gravity,
            patches,
            levels: vec![0.0; nlevels],
            face_level,
            porosity: vec![1.0; nc],
            solid_velocity: vec![[0.0; 3]; nc],
            diameter: vec![0.0; nc],
            active: vec![true; nc],
            open: vec![1.0; nc],
            grain_share: vec![0.0; nc],
            grain_share_old: vec![0.0; nc],
            face_open: std::array::from_fn(|a| vec![1.0; nf(a)]),
            pressure: vec![0.0; nc],
            flux: std::array::from_fn(|a| vec![0.0; nf(a)]),
            beta_per_solid: vec![0.0; nc],
            matrix: StencilMatrix::new(grid.dims),
            rhs: vec![0.0; nc],
            pcg: Pcg::default(),
            inv_a: std::array::from_fn(|a| vec![0.0; nf(a)]),
            r_over_a: std::array::from_fn(|a| vec![0.0; nf(a)]),
            steps: 0,
            iterations: 0,
        })
    }

    /// The grid.
    pub fn grid(&self) -> &FluidGrid {
        &self.grid
    }

    /// The parameters.
    pub fn params(&self) -> &FluidParams {
        &self.params
    }

    /// The boundary patches.
    pub fn patches(&self) -> &[Patch] {
        &self.patches
    }

    /// Gravity magnitude (m/s², along −z).
    pub fn gravity(&self) -> f64 {
        self.gravity
    }

    /// Changes gravity (a centrifuge spinning up).
    pub fn set_gravity(&mut self, g: f64) {
        self.gravity = g;
    }

    /// Water levels (m, z coordinate), by index.
    pub fn levels(&self) -> &[f64] {
        &self.levels
    }

    /// Sets water level `k` (m, z coordinate).
    pub fn set_level(&mut self, k: usize, z: f64) {
        self.levels[k] = z;
    }

    /// Fluid steps taken and pressure-solve iterations summed over them.
    pub fn work(&self) -> (u64, u64) {
        (self.steps, self.iterations)
    }

    /// The pressure system `A P = b` of the last step (for solver comparisons).
    pub fn last_system(&self) -> (&StencilMatrix, &[f64]) {
        (&self.matrix, &self.rhs)
    }

    /// Whether each cell carries flow.
    pub fn active(&self) -> &[bool] {
        &self.active
    }

    /// Sets which cells carry flow, each wholly open or wholly closed; the faces of inactive
    /// cells get zero flux.
    pub fn set_active(&mut self, active: &[bool]) {
        let cells: Vec<f64> = active.iter().map(|&a| a as u8 as f64).collect();
        let faces = std::array::from_fn(|a| vec![1.0; self.flux[a].len()]);
        self.set_open(&cells, &faces);
    }

    /// Sets the open (not body-covered) share of each cell's volume and of each face's area
    /// (each 0–1, faces indexed as [`FluidGrid::face_index`]). A cell open by less than
    /// [`MIN_OPEN`] becomes inactive and its faces are closed.
    ///
    /// # Panics
    /// If a slice's length does not match the grid.
    pub fn set_open(&mut self, cells: &[f64], faces: &[Vec<f64>; 3]) {
        let g = self.grid;
        let nc = g.cells();
        assert_eq!(cells.len(), nc, "one open share per cell");
        self.open.clear();
        self.open.extend(cells.iter().map(|&t| t.clamp(0.0, 1.0)));
        self.active.clear();
        self.active.extend(self.open.iter().map(|&t| t > MIN_OPEN));
        for a in 0..3 {
            assert_eq!(
                faces[a].len(),
                self.flux[a].len(),
                "one open share per face"
            );
            self.face_open[a].clear();
            self.face_open[a].extend(faces[a].iter().map(|&t| t.clamp(0.0, 1.0)));
            let fd = g.face_dims(a);
            for k in 0..fd[2] {
                for j in 0..fd[1] {
                    for i in 0..fd[0] {
                        let f = [i, j, k];
                        let (lo, hi) = face_cells(&g, a, f);
                        let shut = lo.is_some_and(|c| !self.active[g.index(c)])
                            || hi.is_some_and(|c| !self.active[g.index(c)]);
                        if shut {
                            self.face_open[a][g.face_index(a, f)] = 0.0;
                        }
                    }
                }
            }
        }
    }

    /// Open share of each cell's volume (1 away from bodies).
    pub fn open(&self) -> &[f64] {
        &self.open
    }

    /// Open share of the area of each face normal to axis `a`.
    pub fn face_open(&self, a: usize) -> &[f64] {
        &self.face_open[a]
    }

    /// Makes the current porosity and grain share the reference of the next step's storage
    /// (call once the initial state is set, so that the first step sees no spurious change).
    pub fn accept_porosity(&mut self) {
        let nmin = self.params.porosity_min;
        for n in self.porosity.iter_mut() {
            *n = n.clamp(nmin, 1.0);
        }
        self.grain_share_old.clone_from(&self.grain_share);
    }

    /// Piezometric pressure of the water level of a boundary face element at height `z` (Pa).
    fn boundary_pressure(&self, level: usize, z: f64) -> f64 {
        self.params.density * self.gravity * self.levels[level].max(z)
    }

    /// The boundary pressure of the open (water-level) box face normal to `a` on the `up`per or
    /// lower side of cell `c`.
    fn dirichlet(&self, a: usize, up: bool, c: [usize; 3]) -> f64 {
        let lv = self.level_at(a, up, c).expect("an open boundary face");
        self.boundary_pressure(lv, face_z(&self.grid, c, a, up))
    }

    /// Water level index of the boundary face normal to `a` at the `up`per or lower end,
    /// through cell `c`.
    fn level_at(&self, a: usize, up: bool, c: [usize; 3]) -> Option<usize> {
        let (b, d) = others(a);
        self.face_level[2 * a + up as usize][c[b] + self.grid.dims[b] * c[d]]
    }

    /// The pressure gradient at each cell centre (Pa/m): the mean of the gradients on its two
    /// faces along each axis, a closed face (no flux, wholly covered by a body, or next to an
    /// inactive cell) counting as zero gradient, a water-level face using its boundary value
    /// half a cell away.
    pub fn pressure_gradient(&self) -> Vec<V3> {
        let g = &self.grid;
        let mut out = vec![[0.0; 3]; g.cells()];
        for (cl, o) in out.iter_mut().enumerate() {
            if !self.active[cl] {
                continue;
            }
            let c = g.coords(cl);
            for a in 0..3 {
                let h = g.cell[a];
                let mut sum = 0.0;
                for up in [false, true] {
                    let mut f = c;
                    f[a] += up as usize;
                    if self.face_open[a][g.face_index(a, f)] == 0.0 {
                        continue;
                    }
                    let grad = match neighbour(g, c, a, up) {
                        Some(n) => (self.pressure[g.index(n)] - self.pressure[cl]) / h,
                        None => match self.level_at(a, up, c) {
                            Some(_) => (self.dirichlet(a, up, c) - self.pressure[cl]) / (0.5 * h),
                            None => 0.0,
                        },
                    };
                    // gradient along +a: the upper face's difference is (P_up − P_c), the
                    // lower face's (P_c − P_low)
                    sum += if up { grad } else { -grad };
                }
                o[a] = 0.5 * sum;
            }
        }
        out
    }

    /// Interstitial fluid velocity at each cell centre (m/s): the mean superficial velocity of
    /// its two faces per axis over the porosity.
    pub fn cell_velocity(&self) -> Vec<V3> {
        let g = &self.grid;
        (0..g.cells())
            .map(|cl| {
                let c = g.coords(cl);
                std::array::from_fn(|a| {
                    let mut f = c;
                    let lo = self.flux[a][g.face_index(a, f)];
                    f[a] += 1;
                    let hi = self.flux[a][g.face_index(a, f)];
                    0.5 * (lo + hi) / self.porosity[cl]
                })
            })
            .collect()
    }

    /// Drag per unit volume of mixture at each cell centre, `f = β (u − v_s)` (N/m³).
    pub fn cell_drag(&self) -> Vec<V3> {
        let u = self.cell_velocity();
        (0..self.grid.cells())
            .map(|c| {
                let phi = 1.0 - self.porosity[c];
                let b = self.beta_per_solid[c] * phi;
                std::array::from_fn(|a| b * (u[c][a] - self.solid_velocity[c][a]))
            })
            .collect()
    }

    /// Advances the fluid by `dt` with the porosity, solid velocity and diameter fields as set
    /// by the coupling.
    pub fn step(&mut self, dt: f64) -> Result<StepReport, PhysicsError> {
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(PhysicsError::InvalidParameter(format!(
                "fluid step {dt} s must be positive"
            )));
        }
        let g = self.grid;
        let nc = g.cells();
        let rho = self.params.density;
        let mu = self.params.viscosity;
        let law = self.params.drag;
        let nmin = self.params.porosity_min;
        for n in self.porosity.iter_mut() {
            *n = n.clamp(nmin, 1.0);
        }

        // Cell slip speed (lagged) and drag coefficient.
        let u = self.cell_velocity();
        for c in 0..nc {
            let s = self.solid_velocity[c];
            let ur =
                ((u[c][0] - s[0]).powi(2) + (u[c][1] - s[1]).powi(2) + (u[c][2] - s[2]).powi(2))
                    .sqrt();
            self.beta_per_solid[c] =
                law.beta_per_solid(self.porosity[c], self.diameter[c], ur, rho, mu);
        }
        let adv = if self.params.advection {
            Some(self.advection())
        } else {
            None
        };

        // Face coefficients: q_f = r_f/a_f − (n_f/a_f) ∂P/∂x_a.
        let mut courant = 0.0f64;
        let mut worst = (0usize, [0usize; 3], 0.0f64);
        for a in 0..3 {
            let fd = g.face_dims(a);
            for k in 0..fd[2] {
                for j in 0..fd[1] {
                    for i in 0..fd[0] {
                        let f = [i, j, k];
                        let fl = g.face_index(a, f);
                        let (lo, hi) = face_cells(&g, a, f);
                        let open = self.face_open[a][fl] > 0.0;
                        let boundary_level = match (lo, hi) {
                            (None, Some(c)) => self.level_at(a, false, c),
                            (Some(c), None) => self.level_at(a, true, c),
                            _ => None,
                        };
                        let interior = lo.is_some() && hi.is_some();
                        if !open || !(interior || boundary_level.is_some()) {
                            self.inv_a[a][fl] = 0.0;
                            self.r_over_a[a][fl] = 0.0;
                            self.flux[a][fl] = 0.0;
                            continue;
                        }
                        // porosity, solid velocity, drag at the face: means of the adjacent
                        // cells, the solid ones weighted by solid fraction
                        let (cells, count) = match (lo, hi) {
                            (Some(l), Some(u)) => ([g.index(l), g.index(u)], 2),
                            (Some(c), None) | (None, Some(c)) => ([g.index(c), 0], 1),
                            (None, None) => unreachable!("a face has a cell on one side"),
                        };
                        let cells = &cells[..count];
                        let nf =
                            cells.iter().map(|&c| self.porosity[c]).sum::<f64>() / count as f64;
                        let (mut ws, mut vs, mut bs) = (0.0, 0.0, 0.0);
                        for &c in cells {
                            let phi = 1.0 - self.porosity[c];
                            ws += phi;
                            vs += phi * self.solid_velocity[c][a];
                            bs += phi * self.beta_per_solid[c];
                        }
                        let (vs, beta) = if ws > 0.0 {
                            // β_f = φ_f · (β/φ)_f with the solid-weighted β/φ
                            (vs / ws, (1.0 - nf) * bs / ws)
                        } else {
                            (0.0, 0.0)
                        };
                        let q = self.flux[a][fl];
                        let aa = rho / dt + beta / nf;
                        let adv_f = adv.as_ref().map_or(0.0, |v| v[a][fl]);
                        let r = rho * q / dt - rho * adv_f + beta * vs;
                        self.inv_a[a][fl] = nf / aa;
                        self.r_over_a[a][fl] = r / aa;
                        let c = (q / nf).abs() * dt / g.cell[a];
                        if c > courant || c.is_nan() {
                            courant = c;
                            worst = (a, f, (q / nf).abs());
                        }
                    }
                }
            }
        }
        if adv.is_some() && (courant > MAX_COURANT || courant.is_nan()) {
            let (a, f, speed) = worst;
            let at: [f64; 3] = std::array::from_fn(|b| {
                let shift = if b == a { 0.0 } else { 0.5 };
                g.lo[b] + (f[b] as f64 + shift) * g.cell[b]
            });
            return Err(PhysicsError::FluidCourant {
                courant,
                limit: MAX_COURANT,
                axis: ['x', 'y', 'z'][a],
                x: at[0],
                y: at[1],
                z: at[2],
                speed,
                dt,
            });
        }

        // Assemble: Σ_f α_f A_f K_f (P_c − P_nb) = V Δs/Δt − Σ_out α_f A_f r_f/a_f +
        // Dirichlet terms.
        let vol = g.volume();
        let mut any_dirichlet = false;
        let mut pore_rate = 0.0;
        for c in 0..nc {
            self.matrix.diag[c] = 0.0;
            for a in 0..3 {
                self.matrix.low[a][c] = 0.0;
            }
            let rate = -vol * (self.grain_share[c] - self.grain_share_old[c]) / dt;
            self.rhs[c] = -rate;
            if self.active[c] {
                pore_rate += rate;
            }
        }
        for a in 0..3 {
            let h = g.cell[a];
            let fd = g.face_dims(a);
            for k in 0..fd[2] {
                for j in 0..fd[1] {
                    for i in 0..fd[0] {
                        let f = [i, j, k];
                        let fl = g.face_index(a, f);
                        let ia = self.inv_a[a][fl];
                        if ia == 0.0 {
                            continue;
                        }
                        let ra = self.r_over_a[a][fl];
                        let area = g.face_area(a) * self.face_open[a][fl];
                        match face_cells(&g, a, f) {
                            (Some(lo), Some(hi)) => {
                                let (l, u) = (g.index(lo), g.index(hi));
                                let kf = area * ia / h;
                                self.matrix.diag[l] += kf;
                                self.matrix.diag[u] += kf;
                                self.matrix.low[a][u] = -kf;
                                // flux r/a leaves l, enters u
                                self.rhs[l] -= area * ra;
                                self.rhs[u] += area * ra;
                            }
                            (None, Some(c)) => {
                                let pb = self.dirichlet(a, false, c);
                                let cl = g.index(c);
                                let kf = area * ia / (0.5 * h);
                                self.matrix.diag[cl] += kf;
                                self.rhs[cl] += kf * pb + area * ra;
                                any_dirichlet = true;
                            }
                            (Some(c), None) => {
                                let pb = self.dirichlet(a, true, c);
                                let cl = g.index(c);
                                let kf = area * ia / (0.5 * h);
                                self.matrix.diag[cl] += kf;
                                self.rhs[cl] += kf * pb - area * ra;
                                any_dirichlet = true;
                            }
                            (None, None) => unreachable!("a face has a cell on one side"),
                        }
                    }
                }
            }
        }
        // Inactive cells: identity rows (their pressure is not used). Without a water level,
        // fix the first active cell's pressure to zero.
        let pin = if any_dirichlet {
            None
        } else {
            self.active.iter().position(|&x| x)
        };
        for c in 0..nc {
            if !self.active[c] || Some(c) == pin || self.matrix.diag[c] == 0.0 {
                self.matrix.diag[c] = 1.0;
                self.rhs[c] = 0.0;
                self.pressure[c] = 0.0;
                let cc = g.coords(c);
                for a in 0..3 {
                    self.matrix.low[a][c] = 0.0;
                    let mut up = cc;
                    up[a] += 1;
                    if up[a] < g.dims[a] {
                        self.matrix.low[a][g.index(up)] = 0.0;
                    }
                }
            }
        }
        let solve = self.pcg.solve(
            &self.matrix,
            &self.rhs,
            &mut self.pressure,
            self.params.tolerance,
            self.params.max_iterations,
        );
        self.steps += 1;
        self.iterations += solve.iterations as u64;
        if !solve.converged {
            return Err(PhysicsError::InvalidParameter(format!(
                "pressure solve did not reach the relative residual {:.1e} in {} iterations \
                 (reached {:.2e}): the fluid step or the grid is unsuitable",
                self.params.tolerance, solve.iterations, solve.relative_residual
            )));
        }

        // Face fluxes from the new pressure (superficial velocity through the open share).
        let mut outflow = 0.0;
        for a in 0..3 {
            let h = g.cell[a];
            let fd = g.face_dims(a);
            for k in 0..fd[2] {
                for j in 0..fd[1] {
                    for i in 0..fd[0] {
                        let f = [i, j, k];
                        let fl = g.face_index(a, f);
                        let ia = self.inv_a[a][fl];
                        if ia == 0.0 {
                            self.flux[a][fl] = 0.0;
                            continue;
                        }
                        let ra = self.r_over_a[a][fl];
                        let area = g.face_area(a) * self.face_open[a][fl];
                        let q = match face_cells(&g, a, f) {
                            (Some(lo), Some(hi)) => {
                                ra - ia * (self.pressure[g.index(hi)] - self.pressure[g.index(lo)])
                                    / h
                            }
                            (None, Some(c)) => {
                                let pb = self.dirichlet(a, false, c);
                                let q = ra - ia * (self.pressure[g.index(c)] - pb) / (0.5 * h);
                                outflow -= area * q;
                                q
                            }
                            (Some(c), None) => {
                                let pb = self.dirichlet(a, true, c);
                                let q = ra - ia * (pb - self.pressure[g.index(c)]) / (0.5 * h);
                                outflow += area * q;
                                q
                            }
                            (None, None) => unreachable!(),
                        };
                        self.flux[a][fl] = q;
                    }
                }
            }
        }
        self.grain_share_old.clone_from(&self.grain_share);
        Ok(StepReport {
            solve,
            boundary_outflow: outflow,
            pore_volume_rate: pore_rate,
            courant,
        })
    }

    /// The explicit advection term `∇·(q q / n)` of the momentum of each face's normal
    /// component (first-order upwind), zero on boundary faces and next to inactive cells.
    fn advection(&self) -> [Vec<f64>; 3] {
        let g = &self.grid;
        let mut out: [Vec<f64>; 3] = std::array::from_fn(|a| vec![0.0; self.flux[a].len()]);
        let q = &self.flux;
        let fidx = |a: usize, f: [usize; 3]| g.face_index(a, f);
        for a in 0..3 {
            let fd = g.face_dims(a);
            for k in 0..fd[2] {
                for j in 0..fd[1] {
                    for i in 0..fd[0] {
                        let f = [i, j, k];
                        let (Some(lo), Some(hi)) = face_cells(g, a, f) else {
                            continue;
                        };
                        let (cl, cu) = (g.index(lo), g.index(hi));
                        if !self.active[cl] || !self.active[cu] {
                            continue;
                        }
                        let qf = q[a][fidx(a, f)];
                        let mut div = 0.0;
                        // along a: fluxes at the two cell centres
                        let centre_flux = |c: [usize; 3], cell: usize| {
                            let mut f0 = c;
                            let q0 = q[a][fidx(a, f0)];
                            f0[a] += 1;
                            let q1 = q[a][fidx(a, f0)];
                            let u = 0.5 * (q0 + q1) / self.porosity[cell];
                            u * if u > 0.0 { q0 } else { q1 }
                        };
                        div += (centre_flux(hi, cu) - centre_flux(lo, cl)) / g.cell[a];
                        // across the other axes: fluxes at the edges of the face's control volume
                        for b in [others(a).0, others(a).1] {
                            let mut edge = [0.0; 2];
                            for (e, up) in [false, true].into_iter().enumerate() {
                                // the b-faces of the two cells on this side
                                let mut fl = lo;
                                let mut fu = hi;
                                if up {
                                    fl[b] += 1;
                                    fu[b] += 1;
                                }
                                let vb = 0.5 * (q[b][fidx(b, fl)] + q[b][fidx(b, fu)])
                                    / (0.5 * (self.porosity[cl] + self.porosity[cu]));
                                // the neighbouring a-face across the edge
                                let other = if up {
                                    (f[b] + 1 < g.dims[b]).then(|| {
                                        let mut o = f;
                                        o[b] += 1;
                                        o
                                    })
                                } else {
                                    (f[b] > 0).then(|| {
                                        let mut o = f;
                                        o[b] -= 1;
                                        o
                                    })
                                };
                                let qo = other.map_or(qf, |o| q[a][fidx(a, o)]);
                                let (upstream, downstream) = if up { (qf, qo) } else { (qo, qf) };
                                edge[e] = vb * if vb > 0.0 { upstream } else { downstream };
                            }
                            div += (edge[1] - edge[0]) / g.cell[b];
                        }
                        out[a][fidx(a, f)] = div;
                    }
                }
            }
        }
        out
    }
}

/// The cells on the lower and upper side of the face normal to `a` at `f`.
#[inline]
fn face_cells(g: &FluidGrid, a: usize, f: [usize; 3]) -> (Option<[usize; 3]>, Option<[usize; 3]>) {
    let lo = (f[a] > 0).then(|| {
        let mut c = f;
        c[a] -= 1;
        c
    });
    let hi = (f[a] < g.dims[a]).then_some(f);
    (lo, hi)
}

/// The neighbour of cell `c` along `a`, above or below.
#[inline]
fn neighbour(g: &FluidGrid, c: [usize; 3], a: usize, up: bool) -> Option<[usize; 3]> {
    let mut n = c;
    if up {
        n[a] += 1;
        (n[a] < g.dims[a]).then_some(n)
    } else {
        (c[a] > 0).then(|| {
            n[a] -= 1;
            n
        })
    }
}

/// Height of the centre of cell `c`'s face normal to `a` on the upper or lower side (m).
#[inline]
fn face_z(g: &FluidGrid, c: [usize; 3], a: usize, up: bool) -> f64 {
    let z = g.centre(c)[2];
    if a == 2 {
        z + if up { 0.5 } else { -0.5 } * g.cell[2]
    } else {
        z
    }
}
