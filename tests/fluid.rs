//! Pore fluid and coupling verification (DESIGN §5, issue 3). Each test names its reference and
//! asserts numbers with a stated tolerance.

use levee::physics::coupling::CoupledWorld;
use levee::physics::coupling::drag::DragLaw;
use levee::physics::dem::contact::{ContactProps, Damping};
use levee::physics::dem::particles::ParticleId;
use levee::physics::fluid::{Face, Fluid, FluidGrid, FluidParams, Patch};
use levee::physics::params::{ContactTable, DemParams, Domain};
use levee::physics::world::{SphereSpec, WorldBuilder};

use crate::common::rel;

const RHO_S: f64 = 2650.0;
const G: f64 = 9.81;

fn contact() -> ContactProps {
    ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.5))
}

/// A frozen simple-cubic lattice of spheres of diameter `d` at spacing `s` filling
/// `[0, m s]` per axis (`m` spheres per axis), for a fixed bed.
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
                    RHO_S,
                );
                sp.frozen = true;
                out.push(sp);
            }
        }
    }
    out
}

/// A coupled world of the given spheres in the box `[0, hi]`, gravity `g` along −z, with a
/// fluid grid of `dims` cells over the same box.
fn coupled(
    spheres: &[SphereSpec],
    hi: [f64; 3],
    dims: [usize; 3],
    fluid: FluidParams,
    patches: Vec<Patch>,
    substeps: u32,
) -> CoupledWorld {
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
    let mut b = WorldBuilder::new(params, ContactTable::single(contact()));
    for s in spheres {
        b.add_sphere(*s);
    }
    let dem = b.build().expect("valid world");
    let grid = FluidGrid::over([0.0; 3], hi, dims);
    let fluid = Fluid::new(grid, fluid, G, patches).expect("valid fluid");
    CoupledWorld::new(dem, fluid, substeps).expect("valid coupling")
}

/// Mean superficial velocity through the top face (m/s).
fn mean_top_flux(w: &CoupledWorld) -> f64 {
    let g = *w.fluid.grid();
    let mut s = 0.0;
    for j in 0..g.dims[1] {
        for i in 0..g.dims[0] {
            s += w.fluid.flux[2][g.face_index(2, [i, j, g.dims[2]])];
        }
    }
    s / (g.dims[0] * g.dims[1]) as f64
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Bisection for the root of an increasing function on `[0, hi]`.
fn solve_increasing(f: impl Fn(f64) -> f64, hi: f64) -> f64 {
    let (mut a, mut b) = (0.0, hi);
    for _ in 0..200 {
        let m = 0.5 * (a + b);
        if f(m) > 0.0 {
            b = m;
        } else {
            a = m;
        }
    }
    0.5 * (a + b)
}

/// The drag on one particle by each law's published form (the formulas of
/// `shared/reference/physics-notes.md`, written out here independently of the library), for
/// interstitial slip `ur` (N).
fn published_particle_drag(law: DragLaw, n: f64, d: f64, ur: f64, rho: f64, mu: f64) -> f64 {
    let phi = 1.0 - n;
    let vp = std::f64::consts::PI / 6.0 * d.powi(3);
    let re = rho * n * d * ur / mu;
    // per unit volume f = β u_r, per particle F = f V_p / φ
    let from_beta = |beta: f64| beta * ur * vp / phi;
    let ergun = || from_beta(150.0 * mu * phi * phi / (n * d * d) + 1.75 * rho * phi * ur / d);
    match law {
        DragLaw::Ergun => ergun(),
        DragLaw::Gidaspow => {
            if n <= 0.8 {
                ergun()
            } else {
                let cd = if re > 1000.0 {
                    0.44
                } else {
                    24.0 / re * (1.0 + 0.15 * re.powf(0.687))
                };
                from_beta(0.75 * cd * rho * n * phi * ur / d * n.powf(-2.65))
            }
        }
        DragLaw::DiFelice => {
            let cd = (0.63 + 4.8 / re.sqrt()).powi(2);
            let chi = 3.7 - 0.65 * (-(1.5 - re.log10()).powi(2) / 2.0).exp();
            0.125 * cd * rho * std::f64::consts::PI * d * d * n.powf(2.0 - chi) * ur * ur
        }
        DragLaw::KochHill => {
            let f0 = if phi < 0.4 {
                (1.0 + 3.0 * (phi / 2.0).sqrt() + 135.0 / 64.0 * phi * phi.ln() + 16.14 * phi)
                    / (1.0 + 0.681 * phi - 8.48 * phi * phi + 8.16 * phi.powi(3))
            } else {
                10.0 * phi / n.powi(3)
            };
            let f3 = 0.0673 + 0.212 * phi + 0.0232 / n.powi(5);
            let f = n * (f0 + 0.5 * f3 * re);
            from_beta(18.0 * mu * n * phi * f / (d * d))
        }
        DragLaw::Beetstra => {
            let f = 10.0 * phi / (n * n)
                + n * n * (1.0 + 1.5 * phi.sqrt())
                + 0.413 * re / (24.0 * n * n) * (1.0 / n + 3.0 * n * phi + 8.4 * re.powf(-0.343))
                    / (1.0 + 10f64.powf(3.0 * phi) * re.powf(-(1.0 + 4.0 * phi) / 2.0));
            3.0 * std::f64::consts::PI * mu * n * d * f * ur
        }
    }
}

/// A fixed bed under an imposed head difference, upward flow: returns (measured superficial
/// velocity, the law's closed-form velocity at the measured porosity, the porosity, Re_p).
fn fixed_bed(law: DragLaw, spacing: f64, mu: f64, head: f64) -> (f64, f64, f64, f64) {
    let d = 2e-3;
    let s = spacing * d;
    let m = [4, 4, 16];
    let hi = [4.0 * s, 4.0 * s, 16.0 * s];
    let fluid = FluidParams {
        viscosity: mu,
        drag: law,
        tolerance: 1e-12,
        ..FluidParams::default()
    };
    let patches = vec![Patch::whole(Face::ZMin, 0), Patch::whole(Face::ZMax, 1)];
    let mut w = coupled(&lattice(d, s, m), hi, [2, 2, 8], fluid, patches, 5);
    let top = hi[2];
    w.fluid.set_level(0, top + 0.1 + head);
    w.fluid.set_level(1, top + 0.1);
    let mut last = 0.0;
    for _ in 0..400 {
        w.step().unwrap();
        let q = mean_top_flux(&w);
        if (q - last).abs() <= 1e-9 * q.abs() {
            break;
        }
        last = q;
    }
    let q = mean_top_flux(&w);
    let n = mean(&w.fluid.porosity);
    let spread = w
        .fluid
        .porosity
        .iter()
        .map(|x| (x - n).abs())
        .fold(0.0, f64::max);
    assert!(
        spread < 1e-9,
        "the lattice bed's porosity is uniform (spread {spread:.1e})"
    );
    // Steady 1-D balance: −dP/dz = (1 − n) F_p(U/n) / (n V_p), P = ρ g × head over the height.
    let rho = 1000.0;
    let grad = rho * G * head / hi[2];
    let vp = std::f64::consts::PI / 6.0 * d.powi(3);
    let u = solve_increasing(
        |u| (1.0 - n) * published_particle_drag(law, n, d, u / n, rho, mu) / (n * vp) - grad,
        10.0,
    );
    (q, u, n, rho * u * d / mu)
}

/// Ergun (1952) through a frozen packing: the superficial velocity under an imposed drop
/// matches the Ergun equation at the measured porosity within 2 % in the viscous regime.
#[test]
fn ergun_fixed_bed_viscous() {
    let (q, u, n, re) = fixed_bed(DragLaw::Ergun, 1.0, 0.1, 0.02);
    assert!(re < 1.0, "viscous regime: Re_p = {re:.3}");
    assert!(
        (n - (1.0 - std::f64::consts::PI / 6.0)).abs() < 1e-9,
        "n = {n}"
    );
    assert!(
        rel(q, u) < 0.02,
        "q = {q:.6e}, Ergun U = {u:.6e} m/s (Re_p {re:.3})"
    );
}

/// Ergun in the inertial regime: the 1.75 term is at least a third of the drop; within 3 %.
#[test]
fn ergun_fixed_bed_inertial() {
    let (q, u, n, re) = fixed_bed(DragLaw::Ergun, 1.0, 1e-3, 0.5);
    let phi = 1.0 - n;
    let d = 2e-3;
    let visc = 150.0 * 1e-3 * u * phi * phi / (n.powi(3) * d * d);
    let inert = 1.75 * 1000.0 * u * u * phi / (n.powi(3) * d);
    assert!(
        inert >= (visc + inert) / 3.0,
        "inertial share {:.2}",
        inert / (visc + inert)
    );
    assert!(
        rel(q, u) < 0.03,
        "q = {q:.6e}, Ergun U = {u:.6e} m/s (Re_p {re:.1})"
    );
}

/// Every drag law against its own closed form (viscous-to-moderate Re), in a dense bed
/// (n = 0.476) and, for the laws meant for suspensions, a sparse one (n = 0.935, Wen–Yu's branch
/// of Gidaspow): within 2 %.
#[test]
fn each_drag_law_fixed_bed() {
    for law in DragLaw::ALL {
        for spacing in [1.0, 2.0] {
            if spacing == 2.0 && matches!(law, DragLaw::Ergun | DragLaw::KochHill) {
                continue;
            }
            let head = if spacing == 1.0 { 0.05 } else { 0.002 };
            let (q, u, n, re) = fixed_bed(law, spacing, 0.01, head);
            assert!(
                rel(q, u) < 0.02,
                "{}: n = {n:.3}, q = {q:.6e}, closed form {u:.6e} m/s (Re_p {re:.2})",
                law.name()
            );
        }
    }
}

/// Hydrostatic null test: a bed under equal water levels on both of its open faces has no
/// flow (|q| < 1e-9 m/s), no drag, and the fluid's total force on the grains is their buoyancy
/// ρ g ΣV_p within 0.1 %.
#[test]
fn hydrostatic_null() {
    let d = 2e-3;
    let m = [6, 4, 6];
    let hi = [6.0 * d, 4.0 * d, 12.0 * d];
    // bed in the lower half, free water above; levels on the top and on the left side's top half
    let patches = vec![
        Patch::whole(Face::ZMax, 0),
        Patch {
            face: Face::XMin,
            lo: [f64::NEG_INFINITY, 6.0 * d],
            hi: [f64::INFINITY, f64::INFINITY],
            level: 1,
        },
    ];
    let fluid = FluidParams {
        viscosity: 0.1,
        ..FluidParams::default()
    };
    let mut w = coupled(&lattice(d, d, m), hi, [3, 2, 6], fluid, patches, 10);
    w.fluid.set_level(0, 0.05);
    w.fluid.set_level(1, 0.05);
    for _ in 0..20 {
        w.step().unwrap();
    }
    let qmax = w
        .fluid
        .flux
        .iter()
        .flatten()
        .map(|q| q.abs())
        .fold(0.0, f64::max);
    assert!(qmax < 1e-9, "max |q| = {qmax:.3e} m/s");
    let drag = w
        .fluid
        .cell_drag()
        .iter()
        .flatten()
        .map(|f| f.abs())
        .fold(0.0, f64::max);
    // "no drag": below 1e-9 of the bed's buoyant weight per unit volume
    assert!(drag < 1e-9 * 1000.0 * G, "max drag = {drag:.3e} N/m³");
    let vol: f64 = (0..w.dem.particles.len())
        .map(|_| std::f64::consts::PI / 6.0 * d.powi(3))
        .sum();
    let f = w.particle_fluid_forces();
    let fz: f64 = f.iter().map(|v| v[2]).sum();
    let fxy: f64 = f.iter().map(|v| v[0].abs() + v[1].abs()).sum();
    let buoyancy = 1000.0 * G * vol;
    assert!(
        rel(fz, buoyancy) < 1e-3,
        "Σ F_z = {fz:.6e} N, buoyancy {buoyancy:.6e} N"
    );
    assert!(fxy < 1e-9 * buoyancy, "horizontal force {fxy:.3e} N");
}

/// One sphere settling in a closed box of still fluid reaches the terminal slip velocity of
/// the drag law, (ρ_s − ρ) g V_p = F_p(u_t) at the cells' porosity, within 2 %. Ergun is left
/// out: it has no Stokes limit as n → 1 (see its documentation).
#[test]
fn terminal_settling_velocity() {
    for law in [
        DragLaw::Gidaspow,
        DragLaw::DiFelice,
        DragLaw::KochHill,
        DragLaw::Beetstra,
    ] {
        let d = 4e-3;
        let h = 0.04;
        let hi = [3.0 * h, 3.0 * h, 6.0 * h];
        let mut sp = SphereSpec::new([1.5 * h, 1.5 * h, 5.5 * h], 0.5 * d, RHO_S);
        sp.rotation_locked = true;
        let fluid = FluidParams {
            viscosity: 0.1,
            drag: law,
            ..FluidParams::default()
        };
        let mut w = coupled(&[sp], hi, [3, 3, 6], fluid, vec![], 10);
        let (rho, mu) = (1000.0, 0.1);
        while w.time() < 0.12 {
            w.step().unwrap();
        }
        let g = *w.fluid.grid();
        let x = w.dem.particles.position(ParticleId(0));
        let v = w.dem.particles.velocity(ParticleId(0))[2];
        let u = w.fluid.cell_velocity();
        let wts = g.weights(x);
        let uf: f64 = wts.iter().map(|&(c, wt)| wt * u[c][2]).sum();
        let n: f64 = wts.iter().map(|&(c, wt)| wt * w.fluid.porosity[c]).sum();
        let slip = uf - v;
        let vp = std::f64::consts::PI / 6.0 * d.powi(3);
        let weight = (RHO_S - rho) * G * vp;
        let ut = solve_increasing(
            |u| published_particle_drag(law, n, d, u, rho, mu) - weight,
            10.0,
        );
        assert!(
            x[2] > 0.5 * h,
            "{}: still falling freely at z = {:.3}",
            law.name(),
            x[2]
        );
        assert!(
            rel(slip, ut) < 0.02,
            "{}: slip {slip:.5} m/s, terminal {ut:.5} m/s (n {n:.5}, Re {:.2})",
            law.name(),
            rho * n * d * ut / mu
        );
    }
}

/// Mass balance of the pore fluid: while a loose column of grains settles in a box open at the
/// top, in every cell and every fluid step the net outflow through the cell's faces equals the
/// rate at which its pore volume shrinks, Σ A q = −V ∂n/∂t, to 1e-6 of the largest cell rate;
/// and the net outflow through the boundary equals the total rate (zero here: every grain
/// stays in the box) to the same tolerance.
#[test]
fn mass_balance_every_step() {
    let d = 3e-3;
    let mut spheres = Vec::new();
    let mut rng = 12345u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % 1000) as f64 / 1000.0
    };
    for k in 0..8 {
        for j in 0..4 {
            for i in 0..4 {
                let p = [
                    (i as f64 + 0.5) * 1.5 * d + 0.2 * d * next(),
                    (j as f64 + 0.5) * 1.5 * d + 0.2 * d * next(),
                    (k as f64 + 0.5) * 1.5 * d + 0.2 * d,
                ];
                spheres.push(SphereSpec::new(p, 0.5 * d, RHO_S));
            }
        }
    }
    let hi = [6.0 * d, 6.0 * d, 16.0 * d];
    let fluid = FluidParams {
        viscosity: 0.01,
        tolerance: 1e-13,
        ..FluidParams::default()
    };
    let mut w = coupled(
        &spheres,
        hi,
        [2, 2, 6],
        fluid,
        vec![Patch::whole(Face::ZMax, 0)],
        20,
    );
    w.fluid.set_level(0, 0.1);
    let g = *w.fluid.grid();
    let dt = w.fluid_dt();
    let mut prev = w.fluid.porosity.clone();
    let mut largest = 0.0f64;
    let mut checked = 0;
    for _ in 0..80 {
        let r = w.step().unwrap();
        let n = &w.fluid.porosity;
        let rate: Vec<f64> = (0..g.cells())
            .map(|c| g.volume() * (n[c] - prev[c]) / dt)
            .collect();
        let scale = rate.iter().map(|x| x.abs()).fold(0.0, f64::max);
        largest = largest.max(scale);
        prev.clone_from(n);
        if scale < 1e-15 {
            // nothing moved across a cell centre this step (the first one)
            continue;
        }
        checked += 1;
        for (c, rc) in rate.iter().enumerate() {
            let cc = g.coords(c);
            let mut out = 0.0;
            for a in 0..3 {
                let mut f = cc;
                let lo = w.fluid.flux[a][g.face_index(a, f)];
                f[a] += 1;
                let hi = w.fluid.flux[a][g.face_index(a, f)];
                out += g.face_area(a) * (hi - lo);
            }
            assert!(
                (out + rc).abs() <= 1e-6 * scale,
                "cell {cc:?}: outflow {out:.6e} m³/s, pore volume rate {rc:.6e} m³/s"
            );
        }
        assert!(
            (r.boundary_outflow + r.pore_volume_rate).abs() <= 1e-6 * scale,
            "boundary outflow {:.6e} m³/s vs pore volume rate {:.6e} m³/s",
            r.boundary_outflow,
            r.pore_volume_rate
        );
    }
    // the check has teeth: the porosity field did change, in nearly every step
    assert!(largest > 1e-9, "largest cell rate {largest:.3e} m³/s");
    assert!(checked >= 75, "checked {checked} of 80 steps");
}
