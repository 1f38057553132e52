//! `levee verify`: the verification cases of DESIGN §5 run here and compared with their
//! references, printed as a table (case, reference, expected, measured, error, tolerance,
//! pass). `--quick` runs small versions (seconds); the full versions use bigger scenes and
//! longer times. Each reference is a closed form written out here, independently of the engine.

use serde::Serialize;

use crate::constants::STANDARD_GRAVITY as G;

use crate::physics::PhysicsError;
use crate::physics::clump::MemberSphere;
use crate::physics::coupling::CoupledWorld;
use crate::physics::coupling::drag::DragLaw;
use crate::physics::dem::contact::{ContactProps, Damping};
use crate::physics::dem::particles::ParticleId;
use crate::physics::fluid::{Face, Fluid, FluidGrid, FluidParams, Patch};
use crate::physics::params::{ContactTable, DemParams, Domain};
use crate::physics::world::{ClumpSpec, SphereSpec, World, WorldBuilder};

/// One verification result.
#[derive(Clone, Debug, Serialize)]
pub struct Case {
    /// Case name.
    pub case: String,
    /// The reference it is checked against.
    pub reference: String,
    /// Expected value.
    pub expected: f64,
    /// Measured value.
    pub measured: f64,
    /// |measured − expected| / |expected|.
    pub error: f64,
    /// Largest accepted error.
    pub tolerance: f64,
    /// Whether the error is within the tolerance.
    pub pass: bool,
    /// Unit of expected and measured.
    pub unit: String,
}

fn case(name: &str, reference: &str, expected: f64, measured: f64, tol: f64, unit: &str) -> Case {
    // a measurement that did not happen (NaN) fails
    let error = (measured - expected).abs() / expected.abs();
    let error = if error.is_nan() { f64::INFINITY } else { error };
    Case {
        case: name.into(),
        reference: reference.into(),
        expected,
        measured,
        error,
        tolerance: tol,
        pass: error <= tol,
        unit: unit.into(),
    }
}

fn open_box(l: f64, g: f64) -> DemParams {
    DemParams {
        dt: None,
        gravity: [0.0, 0.0, -g],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [-l; 3],
            hi: [l; 3],
            periodic: [false; 3],
        },
    }
}

/// Restitution of a head-on collision of two 5 mm spheres with damping set for e = 0.5, at a
/// step of 2e-7 s (the contact resolved by about 600 steps). At the automatic step (0.15 of the
/// stability limit, about 30 steps per contact) the same collision rebounds at 0.486: the
/// discrete damped oscillator loses 2.7 % more; that is the integrator, not the law.
fn restitution() -> Result<Case, PhysicsError> {
    let r = 2.5e-3;
    let c = ContactProps::linear(1e5, 1e5, 0.0, Damping::Restitution(0.5));
    let mut p = open_box(0.05, 0.0);
    p.dt = Some(2e-7);
    let mut b = WorldBuilder::new(p, ContactTable::single(c));
    let mut s0 = SphereSpec::new([-r - 1e-5, 0.0, 0.0], r, 2650.0);
    s0.vel = [0.1, 0.0, 0.0];
    let mut s1 = SphereSpec::new([r + 1e-5, 0.0, 0.0], r, 2650.0);
    s1.vel = [-0.1, 0.0, 0.0];
    b.add_sphere(s0);
    b.add_sphere(s1);
    let mut w = b.build()?;
    while w.time() < 1e-3 {
        w.step()?;
    }
    let e = (w.particles.velocity(ParticleId(1))[0] - w.particles.velocity(ParticleId(0))[0]) / 0.2;
    Ok(case(
        "binary collision restitution",
        "coefficient set in the contact law (dt 2e-7 s)",
        0.5,
        e,
        0.01,
        "–",
    ))
}

/// A torque-free asymmetric clump: relative change of its angular momentum.
fn clump_momentum(steps: u64) -> Result<Case, PhysicsError> {
    let spheres = vec![
        MemberSphere {
            pos: nalgebra::Vector3::new(0.0, 0.0, 0.0),
            radius: 3e-3,
        },
        MemberSphere {
            pos: nalgebra::Vector3::new(6e-3, 1e-3, 0.0),
            radius: 2e-3,
        },
        MemberSphere {
            pos: nalgebra::Vector3::new(1e-3, 5e-3, 2e-3),
            radius: 2.5e-3,
        },
    ];
    let mut p = open_box(0.5, 0.0);
    p.dt = Some(1e-5);
    let mut b = WorldBuilder::new(
        p,
        ContactTable::single(ContactProps::linear(
            1e5,
            1e5,
            0.5,
            Damping::Restitution(0.5),
        )),
    );
    b.add_clump(ClumpSpec {
        spheres,
        density: 2650.0,
        material: Default::default(),
        vel: [0.0; 3],
        angvel: [20.0, 7.0, -13.0],
        planar: None,
    });
    let mut w = b.build()?;
    let l = |w: &World| {
        let c = &w.clumps[0];
        (c.orientation * c.ang_mom_body).norm()
    };
    let l0 = l(&w);
    w.run(steps)?;
    let l1 = l(&w);
    Ok(Case {
        case: "torque-free clump angular momentum".into(),
        reference: "conservation (Euler's equations, no torque)".into(),
        expected: l0,
        measured: l1,
        error: (l1 - l0).abs() / l0,
        tolerance: 1e-9,
        pass: (l1 - l0).abs() / l0 <= 1e-9,
        unit: "kg·m²/s".into(),
    })
}

fn lattice(d: f64, s: f64, m: [usize; 3]) -> Vec<SphereSpec> {
    let mut out = Vec::new();
    for k in 0..m[2] {
        for j in 0..m[1] {
            for i in 0..m[0] {
                let mut sp = SphereSpec::new(
                    [
                        (i as f64 + 0.5) * s,
                        (j as f64 + 0.5) * s,
                        (k as f64 + 0.5) * s,
                    ],
                    0.5 * d,
                    2650.0,
                );
                sp.frozen = true;
                out.push(sp);
            }
        }
    }
    out
}

fn coupled(
    spheres: &[SphereSpec],
    hi: [f64; 3],
    dims: [usize; 3],
    fluid: FluidParams,
    patches: Vec<Patch>,
) -> Result<CoupledWorld, PhysicsError> {
    let params = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -G],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi,
            periodic: [false; 3],
        },
    };
    let mut b = WorldBuilder::new(
        params,
        ContactTable::single(ContactProps::linear(
            1e5,
            1e5,
            0.5,
            Damping::Restitution(0.5),
        )),
    );
    for s in spheres {
        b.add_sphere(*s);
    }
    let dem = b.build()?;
    let f = Fluid::new(FluidGrid::over([0.0; 3], hi, dims), fluid, G, patches)?;
    CoupledWorld::new(dem, f, 5)
}

/// Upward flow through a frozen simple-cubic bed of 2 mm spheres: superficial velocity against
/// the Ergun equation at the measured porosity.
fn ergun(layers: usize, mu: f64, head: f64) -> Result<Case, PhysicsError> {
    let d = 2e-3;
    let hi = [4.0 * d, 4.0 * d, layers as f64 * d];
    let fluid = FluidParams {
        viscosity: mu,
        tolerance: 1e-12,
        ..FluidParams::default()
    };
    let mut w = coupled(
        &lattice(d, d, [4, 4, layers]),
        hi,
        [2, 2, layers / 2],
        fluid,
        vec![Patch::whole(Face::ZMin, 0), Patch::whole(Face::ZMax, 1)],
    )?;
    w.fluid.set_level(0, hi[2] + 0.1 + head);
    w.fluid.set_level(1, hi[2] + 0.1);
    for _ in 0..100 {
        w.step()?;
    }
    let g = *w.fluid.grid();
    let q: f64 = (0..g.dims[0] * g.dims[1])
        .map(|c| w.fluid.flux[2][g.face_index(2, [c % g.dims[0], c / g.dims[0], g.dims[2]])])
        .sum::<f64>()
        / (g.dims[0] * g.dims[1]) as f64;
    let n = w.fluid.porosity.iter().sum::<f64>() / w.fluid.porosity.len() as f64;
    // Ergun: ΔP/L = 150 μ U (1−n)²/(n³ d²) + 1.75 ρ U² (1−n)/(n³ d), solved for U
    let grad = 1000.0 * G * head / hi[2];
    let (a, b) = (
        1.75 * 1000.0 * (1.0 - n) / (n.powi(3) * d),
        150.0 * mu * (1.0 - n).powi(2) / (n.powi(3) * d * d),
    );
    let u = (-b + (b * b + 4.0 * a * grad).sqrt()) / (2.0 * a);
    Ok(case(
        "Ergun fixed bed",
        "Ergun (1952) at the measured porosity",
        u,
        q,
        0.02,
        "m/s",
    ))
}

/// A frozen bed under equal water levels: total fluid force on the grains against their
/// buoyancy.
fn hydrostatic() -> Result<Case, PhysicsError> {
    let d = 2e-3;
    let hi = [6.0 * d, 4.0 * d, 12.0 * d];
    let mut w = coupled(
        &lattice(d, d, [6, 4, 6]),
        hi,
        [3, 2, 6],
        FluidParams {
            viscosity: 0.1,
            ..FluidParams::default()
        },
        vec![Patch::whole(Face::ZMax, 0)],
    )?;
    w.fluid.set_level(0, 0.05);
    for _ in 0..20 {
        w.step()?;
    }
    let fz: f64 = w.particle_fluid_forces().iter().map(|f| f[2]).sum();
    let vol = w.dem.particles.len() as f64 * std::f64::consts::PI / 6.0 * d.powi(3);
    Ok(case(
        "hydrostatic null test",
        "Archimedes: ρ g ΣV_p",
        1000.0 * G * vol,
        fz,
        1e-3,
        "N",
    ))
}

/// One 4 mm sphere settling in a closed box (Di Felice drag): slip velocity against the
/// terminal velocity of the law.
fn settling(t_end: f64) -> Result<Case, PhysicsError> {
    let d = 4e-3;
    let h = 0.04;
    let hi = [3.0 * h, 3.0 * h, 6.0 * h];
    let mut sp = SphereSpec::new([1.5 * h, 1.5 * h, 5.5 * h], 0.5 * d, 2650.0);
    sp.rotation_locked = true;
    let fluid = FluidParams {
        viscosity: 0.1,
        drag: DragLaw::DiFelice,
        ..FluidParams::default()
    };
    let mut w = coupled(&[sp], hi, [3, 3, 6], fluid, vec![])?;
    while w.time() < t_end {
        w.step()?;
    }
    let g = *w.fluid.grid();
    let x = w.dem.particles.position(ParticleId(0));
    let v = w.dem.particles.velocity(ParticleId(0))[2];
    let u = w.fluid.cell_velocity();
    let wts = g.weights(x);
    let uf: f64 = wts.iter().map(|&(c, wt)| wt * u[c][2]).sum();
    let n: f64 = wts.iter().map(|&(c, wt)| wt * w.fluid.porosity[c]).sum();
    // Di Felice (1994): ⅛ C_d ρ π d² n^(2−χ) u² = (ρ_s − ρ) g π d³/6, solved by bisection
    let (rho, mu) = (1000.0, 0.1);
    let weight = 1650.0 * G * std::f64::consts::PI / 6.0 * d.powi(3);
    let drag = |u: f64| {
        let re = rho * n * d * u / mu;
        let cd = (0.63 + 4.8 / re.sqrt()).powi(2);
        let chi = 3.7 - 0.65 * (-(1.5 - re.log10()).powi(2) / 2.0).exp();
        0.125 * cd * rho * std::f64::consts::PI * d * d * n.powf(2.0 - chi) * u * u
    };
    let (mut lo, mut hi_u) = (1e-9, 10.0);
    for _ in 0..200 {
        let m = 0.5 * (lo + hi_u);
        if drag(m) > weight {
            hi_u = m;
        } else {
            lo = m;
        }
    }
    Ok(case(
        "terminal settling velocity (Di Felice)",
        "Di Felice (1994) force balance at the cells' porosity",
        0.5 * (lo + hi_u),
        uf - v,
        0.02,
        "m/s",
    ))
}

/// Head on a 2-D grid of square cells by SOR of the 5-point Laplacian, the top face at
/// `top(i)` where given and no flux elsewhere: the independent reference of the seepage case.
fn laplace_2d(nx: usize, nz: usize, top: impl Fn(usize) -> Option<f64>) -> Vec<f64> {
    let mut h = vec![0.0; nx * nz];
    for _ in 0..200_000 {
        let mut change = 0.0f64;
        for k in 0..nz {
            for i in 0..nx {
                let (mut sum, mut diag) = (0.0, 0.0);
                let mut add = |v: f64, w: f64| {
                    sum += w * v;
                    diag += w;
                };
                if i > 0 {
                    add(h[i - 1 + nx * k], 1.0);
                }
                if i + 1 < nx {
                    add(h[i + 1 + nx * k], 1.0);
                }
                if k > 0 {
                    add(h[i + nx * (k - 1)], 1.0);
                }
                if k + 1 < nz {
                    add(h[i + nx * (k + 1)], 1.0);
                } else if let Some(t) = top(i) {
                    add(t, 2.0);
                }
                let c = i + nx * k;
                let new = h[c] + 1.9 * (sum / diag - h[c]);
                change = change.max((new - h[c]).abs());
                h[c] = new;
            }
        }
        if change < 1e-13 {
            break;
        }
    }
    h
}

/// Seepage under an impervious base (cells 5..15 of 24) on a frozen layer 8 cells deep: the
/// seepage uplift (base integral of the head above the tailwater) against a 3× finer
/// finite-difference Laplace solve.
fn seepage_uplift() -> Result<Case, PhysicsError> {
    let d = 2e-3;
    let h = 2.0 * d;
    let (nx, nz, b0, b1) = (24usize, 8usize, 5usize, 15usize);
    let hi = [nx as f64 * h, h, nz as f64 * h];
    let (x1, x2) = (b0 as f64 * h, b1 as f64 * h);
    let patches = vec![
        Patch::top_x(f64::NEG_INFINITY, x1, 0),
        Patch::top_x(x2, f64::INFINITY, 1),
    ];
    let fluid = FluidParams {
        viscosity: 0.1,
        tolerance: 1e-12,
        ..FluidParams::default()
    };
    let mut w = coupled(
        &lattice(d, d, [2 * nx, 2, 2 * nz]),
        hi,
        [nx, 1, nz],
        fluid,
        patches,
    )?;
    let (hu, hd) = (hi[2] + 0.02, hi[2] + 0.01);
    w.fluid.set_level(0, hu);
    w.fluid.set_level(1, hd);
    for _ in 0..30 {
        w.step()?;
    }
    let r = 3usize;
    let fine = laplace_2d(r * nx, r * nz, |i| {
        let x = (i as f64 + 0.5) * h / r as f64;
        if x < x1 {
            Some(hu)
        } else if x > x2 {
            Some(hd)
        } else {
            None
        }
    });
    let g = *w.fluid.grid();
    let (mut up, mut up_ref) = (0.0, 0.0);
    for i in b0..b1 {
        up += (w.fluid.pressure[g.index([i, 0, nz - 1])] / (1000.0 * G) - hd) * h;
        up_ref += (fine[(r * i + 1) + r * nx * (r * nz - 2)] - hd) * h;
    }
    Ok(case(
        "seepage uplift under an impervious base",
        "finite-difference Laplace solve, 3x finer grid",
        up_ref,
        up,
        0.02,
        "m² of head",
    ))
}

/// Heave of a settled periodic column of 144 grains under a slowly rising upward head: the
/// gradient at which its contacts open against Terzaghi's i_c = (G_s − 1)(1 − n).
fn heave() -> Result<Case, PhysicsError> {
    use crate::physics::dem::particles::MaterialId;
    use crate::physics::dem::walls::Wall;
    let d = 4e-3;
    let (per, sp) = (3usize, 1.25 * d);
    let side = per as f64 * sp;
    let height = 0.08;
    let params = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -G],
        skin: None,
        local_damping: 0.3,
        domain: Domain {
            lo: [0.0; 3],
            hi: [side, side, height],
            periodic: [true, true, false],
        },
    };
    let c = ContactProps::linear(5e3, 5e3, 0.5, Damping::Restitution(0.3));
    let mut b = WorldBuilder::new(params, ContactTable::single(c));
    b.add_wall(Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0)));
    let mut solid = 0.0;
    let mut k_rng = 99u64;
    for k in 0..16 {
        let shift = if k % 2 == 1 { 0.5 } else { 0.0 };
        for j in 0..per {
            for i in 0..per {
                k_rng ^= k_rng << 13;
                k_rng ^= k_rng >> 7;
                k_rng ^= k_rng << 17;
                let di = d * (0.85 + 0.3 * (k_rng % 10_000) as f64 / 10_000.0);
                b.add_sphere(SphereSpec::new(
                    [
                        (i as f64 + 0.5 + shift) * sp,
                        (j as f64 + 0.5 + shift) * sp,
                        (k as f64 + 0.6) * sp,
                    ],
                    0.5 * di,
                    2650.0,
                ));
                solid += std::f64::consts::PI / 6.0 * di.powi(3);
            }
        }
    }
    let dem = b.build()?;
    let f = Fluid::new(
        FluidGrid::over([0.0; 3], [side, side, height], [1, 1, 8]),
        FluidParams {
            viscosity: 0.02,
            ..FluidParams::default()
        },
        G,
        vec![Patch::whole(Face::ZMin, 0), Patch::whole(Face::ZMax, 1)],
    )?;
    let mut w = CoupledWorld::new(dem, f, 10)?;
    let top_level = height + 0.05;
    w.fluid.set_level(0, top_level);
    w.fluid.set_level(1, top_level);
    while w.time() < 0.8 {
        w.step()?;
    }
    let top = |w: &CoupledWorld| {
        let ps = &w.dem.particles;
        let mut z: Vec<f64> = (0..ps.len()).map(|k| ps.shape[k].pos[2]).collect();
        z.sort_by(f64::total_cmp);
        z[z.len() - per * per..].iter().sum::<f64>() / (per * per) as f64
    };
    let settled_top = top(&w);
    let contacts = w.dem.touching_pairs();
    w.dem.set_local_damping(0.1);
    let dh_c = 1.65 * solid / (side * side);
    let t0 = w.time();
    let mut open = None;
    while w.time() < t0 + 2.0 && open.is_none() {
        let dh = 0.85 * dh_c + 0.15 * dh_c * (w.time() - t0);
        w.fluid.set_level(0, top_level + dh);
        w.step()?;
        if w.dem.touching_pairs() < contacts / 2 {
            open = Some(dh);
        }
    }
    let length = settled_top + 0.5 * d;
    let n = 1.0 - solid / (side * side * length);
    Ok(case(
        "heave of a column",
        "Terzaghi: i_c = (G_s - 1)(1 - n)",
        1.65 * (1.0 - n),
        open.unwrap_or(f64::NAN) / length,
        0.10,
        "–",
    ))
}

/// Every case; `quick` uses the small versions.
pub fn run_all(quick: bool) -> Result<Vec<Case>, PhysicsError> {
    Ok(vec![
        restitution()?,
        clump_momentum(if quick { 20_000 } else { 200_000 })?,
        ergun(if quick { 16 } else { 48 }, 0.1, 0.02)?,
        ergun(if quick { 16 } else { 48 }, 1e-3, 0.5).map(|mut c| {
            c.case = "Ergun fixed bed, inertial".into();
            c.tolerance = 0.03;
            c.pass = c.error <= c.tolerance;
            c
        })?,
        hydrostatic()?,
        settling(if quick { 0.12 } else { 0.5 })?,
        seepage_uplift()?,
        heave()?,
    ])
}

/// The table as text.
pub fn table(cases: &[Case]) -> String {
    let mut o = format!(
        "{:<40} {:<48} {:>13} {:>13} {:>10} {:>10}  pass\n",
        "case", "reference", "expected", "measured", "error", "tolerance"
    );
    for c in cases {
        o += &format!(
            "{:<40} {:<48} {:>13.6e} {:>13.6e} {:>10.2e} {:>10.1e}  {}\n",
            c.case,
            c.reference,
            c.expected,
            c.measured,
            c.error,
            c.tolerance,
            if c.pass { "yes" } else { "NO" }
        );
    }
    o
}
