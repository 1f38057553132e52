//! The DEM settle benchmark of DESIGN §4, shared by `levee bench dem` and the tests.
//!
//! 22,303 spheres with diameters uniform in [4, 6] mm, density 2650 kg/m³, in a box
//! 0.53 × 0.05 × 0.30 m, periodic in y, with walls at both x ends and the floor; linear
//! spring-dashpot with `kn = kt = 1e5 N/m`, constant normal damping 1.2689553 N·s/m, no
//! tangential damping, friction 0.5, `dt = 2e-5 s`, skin 1 mm; released at rest from a loose
//! jittered lattice. The same work as `tests/bench/liggghts/in.settle`.
//!
//! The initial state is either read from the CSV that `tests/bench/gen_settle_init.py`
//! writes (`id,x,y,z,d`, SI units), so that every program starts from the same bits, or
//! generated here with the same lattice for any particle count (the box grows in x, so every
//! slab of the box holds the same number of particles and the per-particle work stays the same).

use std::fmt;

use rand_core::{Rng, SeedableRng};

use crate::physics::PhysicsError;
use crate::physics::coupling::CoupledWorld;
use crate::physics::dem::contact::{ContactProps, Damping};
use crate::physics::dem::particles::MaterialId;
use crate::physics::dem::walls::Wall;
use crate::physics::fluid::{Fluid, FluidGrid, FluidParams, Patch};
use crate::physics::params::{ContactTable, DemParams, Domain};
use crate::physics::world::{SphereSpec, World, WorldBuilder};

/// Particles in the reference benchmark.
pub const SETTLE_PARTICLES: usize = 22_303;
/// Box height (m): the LIGGGHTS domain's, above the lattice top.
pub const SETTLE_HEIGHT: f64 = 0.30;
/// Box depth (m), periodic.
pub const SETTLE_DEPTH: f64 = 0.05;
/// Box length of the reference lattice (m).
pub const SETTLE_LENGTH: f64 = 0.53;
const LATTICE_NX: usize = 84;
const LATTICE_NY: usize = 7;
const LAYERS: usize = 38;
const DZ: f64 = 0.0064;
const Z0: f64 = 0.0035;
const JITTER: f64 = 0.000_15;
/// Normal dashpot of the benchmark (N·s/m): restitution 0.5 for a pair of 5 mm spheres.
pub const SETTLE_DAMPING: f64 = 1.268_955_3;

/// One sphere of an initial state (SI units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitSphere {
    /// Centre (m).
    pub pos: [f64; 3],
    /// Diameter (m).
    pub diameter: f64,
}

/// An initial state and the box length it needs.
#[derive(Clone, Debug)]
pub struct SettleInit {
    /// Spheres in id order.
    pub spheres: Vec<InitSphere>,
    /// Box length in x (m).
    pub length: f64,
}

/// A malformed initial-state file.
#[derive(Debug, Clone, PartialEq)]
pub struct InitError {
    /// 1-based line number.
    pub line: usize,
    /// What is wrong.
    pub reason: String,
}

impl fmt::Display for InitError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: {}", self.line, self.reason)
    }
}

impl std::error::Error for InitError {}

/// Parses `id,x,y,z,d` CSV text (one header line). The box length is the reference 0.53 m or,
/// if a sphere lies beyond it, the lattice length that holds it.
pub fn parse_init_csv(text: &str) -> Result<SettleInit, InitError> {
    let mut spheres = Vec::new();
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim().replace(' ', "") == "id,x,y,z,d" => {}
        Some((_, h)) => {
            return Err(InitError {
                line: 1,
                reason: format!("expected the header `id,x,y,z,d`, found `{h}`"),
            });
        }
        None => {
            return Err(InitError {
                line: 1,
                reason: "empty file".into(),
            });
        }
    }
    for (k, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 5 {
            return Err(InitError {
                line: k + 1,
                reason: format!("expected 5 fields, found {}", f.len()),
            });
        }
        let mut v = [0.0f64; 4];
        for (slot, (s, name)) in v.iter_mut().zip(f[1..].iter().zip(["x", "y", "z", "d"])) {
            *slot = s.parse().map_err(|_| InitError {
                line: k + 1,
                reason: format!("field {name} is not a number: `{s}`"),
            })?;
            if !slot.is_finite() {
                return Err(InitError {
                    line: k + 1,
                    reason: format!("field {name} is not finite"),
                });
            }
        }
        if v[3] <= 0.0 {
            return Err(InitError {
                line: k + 1,
                reason: format!("diameter must be positive, got {}", v[3]),
            });
        }
        spheres.push(InitSphere {
            pos: [v[0], v[1], v[2]],
            diameter: v[3],
        });
    }
    if spheres.is_empty() {
        return Err(InitError {
            line: 2,
            reason: "no spheres".into(),
        });
    }
    let dx = SETTLE_LENGTH / LATTICE_NX as f64;
    let xmax = spheres
        .iter()
        .map(|s| s.pos[0] + 0.5 * s.diameter)
        .fold(0.0, f64::max);
    let length = if xmax <= SETTLE_LENGTH {
        SETTLE_LENGTH
    } else {
        (xmax / dx).ceil() * dx
    };
    Ok(SettleInit { spheres, length })
}

/// The benchmark lattice for `n` particles, generated here (seeded PCG, so deterministic): the
/// reference lattice's spacing, jitter and layer count, with as many x columns as `n` needs.
pub fn generate_init(n: usize, seed: u64) -> SettleInit {
    let dx = SETTLE_LENGTH / LATTICE_NX as f64;
    let dy = SETTLE_DEPTH / LATTICE_NY as f64;
    let nx = n.div_ceil(LATTICE_NY * LAYERS).max(1);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let mut uniform =
        |a: f64, b: f64| a + (b - a) * ((rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64);
    let mut spheres = Vec::with_capacity(n);
    'fill: for k in 0.. {
        let z = Z0 + k as f64 * DZ;
        for j in 0..LATTICE_NY {
            for i in 0..nx {
                if spheres.len() >= n {
                    break 'fill;
                }
                let x = (i as f64 + 0.5) * dx + uniform(-JITTER, JITTER);
                let y = (j as f64 + 0.5) * dy + uniform(-JITTER, JITTER);
                let d = uniform(0.004, 0.006);
                spheres.push(InitSphere {
                    pos: [x, y, z],
                    diameter: d,
                });
            }
        }
    }
    SettleInit {
        spheres,
        length: nx as f64 * dx,
    }
}

/// The contact of the benchmark (LIGGGHTS `hooke/stiffness`, absolute damping, no tangential
/// damping, `limitForce on`).
pub fn settle_contact() -> ContactProps {
    ContactProps::linear(
        1e5,
        1e5,
        0.5,
        Damping::Absolute {
            normal: SETTLE_DAMPING,
            tangential: 0.0,
        },
    )
}

/// Builds the benchmark world from an initial state, at gravity `g` (m/s², pointing down) with
/// time step `dt` (s) and skin (m).
pub fn settle_world(init: &SettleInit, g: f64, dt: f64, skin: f64) -> Result<World, PhysicsError> {
    let params = DemParams {
        dt: Some(dt),
        gravity: [0.0, 0.0, -g],
        skin: Some(skin),
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi: [init.length, SETTLE_DEPTH, SETTLE_HEIGHT],
            periodic: [false, true, false],
        },
    };
    let mut b = WorldBuilder::new(params, ContactTable::single(settle_contact()));
    for s in &init.spheres {
        b.add_sphere(SphereSpec::new(s.pos, 0.5 * s.diameter, 2650.0));
    }
    let m = MaterialId(0);
    b.add_wall(Wall::new([0.0; 3], [1.0, 0.0, 0.0], m));
    b.add_wall(Wall::new([init.length, 0.0, 0.0], [-1.0, 0.0, 0.0], m));
    b.add_wall(Wall::new([0.0; 3], [0.0, 0.0, 1.0], m));
    b.build()
}

/// The top face held at level 0 left of `x` and at level 1 right of it.
fn two_levels(x: f64) -> Vec<Patch> {
    vec![
        Patch::top_x(f64::NEG_INFINITY, x, 0),
        Patch::top_x(x, f64::INFINITY, 1),
    ]
}

/// The coupled benchmark: the settle scene in pore water (viscosity `mu`, Pa·s) on a fluid grid
/// of `dims` cells over the whole box (the reference paper's grid is 44 × 3 × 8), one fluid
/// step every `substeps` DEM steps. The top face is held at two water levels 10 mm apart (the
/// left half above the right), so that water seeps through the bed as it settles.
pub fn coupled_world(
    init: &SettleInit,
    g: f64,
    dt: f64,
    skin: f64,
    dims: [usize; 3],
    substeps: u32,
    mu: f64,
) -> Result<CoupledWorld, PhysicsError> {
    let dem = settle_world(init, g, dt, skin)?;
    let hi = [init.length, SETTLE_DEPTH, SETTLE_HEIGHT];
    let grid = FluidGrid::over([0.0; 3], hi, dims);
    let patches = two_levels(0.5 * init.length);
    let params = FluidParams {
        viscosity: mu,
        ..FluidParams::default()
    };
    let mut fluid = Fluid::new(grid, params, g, patches)?;
    fluid.set_level(0, SETTLE_HEIGHT + 0.02);
    fluid.set_level(1, SETTLE_HEIGHT + 0.01);
    CoupledWorld::new(dem, fluid, substeps)
}

/// A fluid-only scene for timing the pressure solve on a grid of `dims` cells over the
/// benchmark box: a bed of 5 mm grains at porosity 0.4 in the lower 60 % of the cells, an
/// impervious block (a structure's footprint) in the middle of the bed's top, and two water
/// levels on the top face either side of it.
pub fn fluid_scene(dims: [usize; 3], g: f64, mu: f64) -> Result<Fluid, PhysicsError> {
    let hi = [SETTLE_LENGTH, SETTLE_DEPTH, SETTLE_HEIGHT];
    let grid = FluidGrid::over([0.0; 3], hi, dims);
    let patches = two_levels(0.5 * SETTLE_LENGTH);
    let params = FluidParams {
        viscosity: mu,
        ..FluidParams::default()
    };
    let mut fluid = Fluid::new(grid, params, g, patches)?;
    let bed = (0.6 * dims[2] as f64).round() as usize;
    let mut active = vec![true; grid.cells()];
    for c in 0..grid.cells() {
        let [i, _, k] = grid.coords(c);
        if k < bed {
            fluid.porosity[c] = 0.4;
            fluid.diameter[c] = 0.005;
        }
        // the block: the middle tenth in x, the top fifth of the bed
        let x = (i as f64 + 0.5) / dims[0] as f64;
        if k < bed && 5 * k >= 4 * bed && (0.45..0.55).contains(&x) {
            active[c] = false;
        }
    }
    fluid.set_active(&active);
    fluid.accept_porosity();
    fluid.set_level(0, SETTLE_HEIGHT + 0.02);
    fluid.set_level(1, SETTLE_HEIGHT + 0.01);
    Ok(fluid)
}
