//! Pore fluid and coupling verification (DESIGN §5). Each test names its reference and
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
pub(crate) fn coupled(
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

/// The drag on one particle by each law's published form (the formulas of the
/// references each law names, written out here independently of the library), for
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
/// rate at which its pore volume shrinks, Σ A q = V ∂s/∂t with s = 1 − n its grains' share of
/// volume, to 1e-6 of the largest cell rate;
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
    let mut prev = w.fluid.grain_share.clone();
    let mut largest = 0.0f64;
    let mut checked = 0;
    for _ in 0..80 {
        let r = w.step().unwrap();
        let n = &w.fluid.grain_share;
        // the pore volume's rate: −V Δs/Δt
        let rate: Vec<f64> = (0..g.cells())
            .map(|c| -g.volume() * (n[c] - prev[c]) / dt)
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

/// Head on a 2-D grid of `nx × nz` square cells (the top row at k = nz − 1) by successive
/// over-relaxation of the 5-point Laplacian, with the head fixed on the top face where
/// `top(i)` gives a level and no flux elsewhere: the independent reference for the seepage
/// test.
fn laplace_2d(nx: usize, nz: usize, top: impl Fn(usize) -> Option<f64>) -> Vec<f64> {
    let mut h = vec![0.0; nx * nz];
    let idx = |i: usize, k: usize| i + nx * k;
    let omega = 1.9;
    for _ in 0..100_000 {
        let mut change = 0.0f64;
        for k in 0..nz {
            for i in 0..nx {
                let mut sum = 0.0;
                let mut diag = 0.0;
                if i > 0 {
                    sum += h[idx(i - 1, k)];
                    diag += 1.0;
                }
                if i + 1 < nx {
                    sum += h[idx(i + 1, k)];
                    diag += 1.0;
                }
                if k > 0 {
                    sum += h[idx(i, k - 1)];
                    diag += 1.0;
                }
                if k + 1 < nz {
                    sum += h[idx(i, k + 1)];
                    diag += 1.0;
                } else if let Some(t) = top(i) {
                    // boundary value half a cell above the centre: weight 2
                    sum += 2.0 * t;
                    diag += 2.0;
                }
                let new = h[idx(i, k)] + omega * (sum / diag - h[idx(i, k)]);
                change = change.max((new - h[idx(i, k)]).abs());
                h[idx(i, k)] = new;
            }
        }
        if change < 1e-13 {
            break;
        }
    }
    h
}

/// Seepage under a flat impervious base on a frozen permeable layer (Harr's flow-net set-up,
/// finite depth): the head under the base against an independent finite-difference Laplace
/// solve on a 3× finer grid, within 3 % of the head difference at every cell under the base,
/// and the seepage uplift (the base integral of the head above the tailwater) within 2 %.
#[test]
fn seepage_under_impervious_base() {
    let d = 2e-3;
    let h = 2.0 * d; // two lattice spacings per cell
    let (nx, nz) = (24usize, 8usize);
    // base over cells 5..15: off centre, so that the uplift is not fixed by symmetry
    let (b0, b1) = (5usize, 15usize);
    let hi = [nx as f64 * h, h, nz as f64 * h];
    let x1 = b0 as f64 * h;
    let x2 = b1 as f64 * h;
    let patches = vec![
        Patch {
            face: Face::ZMax,
            lo: [f64::NEG_INFINITY, f64::NEG_INFINITY],
            hi: [x1, f64::INFINITY],
            level: 0,
        },
        Patch {
            face: Face::ZMax,
            lo: [x2, f64::NEG_INFINITY],
            hi: [f64::INFINITY, f64::INFINITY],
            level: 1,
        },
    ];
    let fluid = FluidParams {
        viscosity: 0.1,
        tolerance: 1e-12,
        ..FluidParams::default()
    };
    let spheres = lattice(d, d, [2 * nx, 2, 2 * nz]);
    let mut w = coupled(&spheres, hi, [nx, 1, nz], fluid, patches, 5);
    let (hu, hd) = (hi[2] + 0.02, hi[2] + 0.01);
    w.fluid.set_level(0, hu);
    w.fluid.set_level(1, hd);
    for _ in 0..30 {
        w.step().unwrap();
    }
    // Darcy regime: the inertial Ergun term is negligible
    let g = *w.fluid.grid();
    let qmax = w.fluid.flux[2].iter().map(|q| q.abs()).fold(0.0, f64::max);
    assert!(
        1000.0 * qmax * d / 0.1 < 0.05,
        "Re_p = {:.3}",
        1000.0 * qmax * d / 0.1
    );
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
    let dh = hu - hd;
    let head = |i: usize| w.fluid.pressure[g.index([i, 0, nz - 1])] / (1000.0 * G);
    // the coarse cell centre half a cell below the top is the centre of fine cell (r i + 1,
    // r nz − 2) for r = 3
    let reference = |i: usize| fine[(r * i + 1) + r * nx * (r * nz - 2)];
    let mut uplift = 0.0;
    let mut uplift_ref = 0.0;
    for i in b0..b1 {
        let err = (head(i) - reference(i)).abs() / dh;
        assert!(
            err < 0.03,
            "cell {i}: h/H {:.4} vs reference {:.4}",
            (head(i) - hd) / dh,
            (reference(i) - hd) / dh
        );
        uplift += (head(i) - hd) * h;
        uplift_ref += (reference(i) - hd) * h;
    }
    // the profile falls from upstream to downstream, as a flow net must
    assert!(head(b0) > head(b1 - 1) + 0.3 * dh);
    assert!(
        rel(uplift, uplift_ref) < 0.02,
        "uplift {uplift:.6e} vs reference {uplift_ref:.6e} (m² of head)"
    );
}

/// Heave (Terzaghi): a settled column under a slowly rising upward head difference heaves
/// (its contacts open, then its top rises by more than one grain diameter) when the seepage
/// force reaches its buoyant weight, Δh_c = (G_s − 1) V_s / A, i.e. at the gradient
/// i_c = (G_s − 1)(1 − n) over its height with its porosity n. The gradient at which the
/// contacts open (fewer than half of the settled ones) is asserted within 10 % of i_c.
#[test]
fn heave_at_critical_gradient() {
    use levee::physics::dem::particles::MaterialId;
    use levee::physics::dem::walls::Wall;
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
    let mut rng = 99u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % 10_000) as f64 / 10_000.0
    };
    let mut solid = 0.0;
    let layers = 16;
    // a loose lattice, 3 × 3 per layer, 1.25 d apart, odd layers shifted by half a spacing
    // (so that they nest), periodic across; diameters uniform in [0.85, 1.15] d
    for k in 0..layers {
        let shift = if k % 2 == 1 { 0.5 } else { 0.0 };
        for j in 0..per {
            for i in 0..per {
                let di = d * (0.85 + 0.3 * next());
                let p = [
                    (i as f64 + 0.5 + shift) * sp,
                    (j as f64 + 0.5 + shift) * sp,
                    (k as f64 + 0.6) * sp,
                ];
                b.add_sphere(SphereSpec::new(p, 0.5 * di, RHO_S));
                solid += std::f64::consts::PI / 6.0 * di.powi(3);
            }
        }
    }
    let count = layers * per * per;
    let dem = b.build().unwrap();
    let grid = FluidGrid::over([0.0; 3], [side, side, height], [1, 1, 8]);
    let fluid = FluidParams {
        viscosity: 0.02,
        ..FluidParams::default()
    };
    let patches = vec![Patch::whole(Face::ZMin, 0), Patch::whole(Face::ZMax, 1)];
    let fl = Fluid::new(grid, fluid, G, patches).unwrap();
    let mut w = CoupledWorld::new(dem, fl, 10).unwrap();
    let top_level = height + 0.05;
    w.fluid.set_level(0, top_level);
    w.fluid.set_level(1, top_level);
    // settle under equal levels
    while w.time() < 0.8 {
        w.step().unwrap();
    }
    let ke = w.dem.kinetic_energy();
    let top = |w: &CoupledWorld| {
        let ps = &w.dem.particles;
        let mut z: Vec<f64> = (0..ps.len()).map(|k| ps.shape[k].pos[2]).collect();
        z.sort_by(f64::total_cmp);
        // mean of the highest centres: one layer
        z[z.len() - per * per..].iter().sum::<f64>() / (per * per) as f64
    };
    let settled_top = top(&w);
    let settled_contacts = w.dem.touching_pairs();
    assert!(ke < 1e-7, "settled: kinetic energy {ke:.3e} J");
    assert!(settled_contacts > 2 * count, "contacts {settled_contacts}");
    w.dem.set_local_damping(0.1);
    // Critical head difference: seepage force ρ g Δh A equals the buoyant weight.
    let dh_c = (RHO_S / 1000.0 - 1.0) * solid / (side * side);
    // from 85 % of it, reaching it after 1 s (slowly: at twice this rate the contacts open
    // about 8 % late, the lag of a column that must accelerate to part)
    let rate = 0.15 * dh_c;
    let t0 = w.time();
    let mut open_dh = None;
    let mut heaved = false;
    while w.time() < t0 + 2.0 {
        let dh = 0.85 * dh_c + rate * (w.time() - t0);
        w.fluid.set_level(0, top_level + dh);
        w.step().unwrap();
        if open_dh.is_none() && w.dem.touching_pairs() < settled_contacts / 2 {
            open_dh = Some(dh);
        }
        if open_dh.is_some() && top(&w) > settled_top + d {
            heaved = true;
            break;
        }
    }
    let dh = open_dh.expect("the contacts open within 1.3 times the critical head");
    assert!(
        heaved,
        "the top rises by a grain diameter after the contacts open"
    );
    // the same comparison as a gradient over the column height, with its porosity
    let length = settled_top + 0.5 * d;
    let n = 1.0 - solid / (side * side * length);
    let ic = (RHO_S / 1000.0 - 1.0) * (1.0 - n);
    let i = dh / length;
    assert!(
        rel(i, ic) < 0.10,
        "heave at i = {i:.4}, Terzaghi i_c = {ic:.4} (n = {n:.3}, Δh {dh:.4} m vs {dh_c:.4} m)"
    );
}

/// The water's load on a structure: a box-shaped clump half above the fluid grid, in still
/// water whose level is above the box, feels the buoyancy ρ g V_box upwards within 0.5 %
/// (the grid's pressure on its lower half, the water level's hydrostatic pressure on its upper
/// half) and no horizontal force or moment (below 1e-6 of the buoyancy, in N and N·m/m); the
/// cells it covers are impervious and follow it when it moves.
#[test]
fn structure_buoyancy_from_face_pressure() {
    use levee::physics::clump::MemberSphere;
    use levee::physics::world::ClumpSpec;
    use nalgebra::Vector3;
    let params = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -G],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi: [0.1, 0.05, 0.1],
            periodic: [false; 3],
        },
    };
    let mut b = WorldBuilder::new(params, ContactTable::single(contact()));
    // a 40 × 20 × 30 mm box of 5 mm spheres, centred at (50, 25, 60) mm
    let r = 2.5e-3;
    let mut spheres = Vec::new();
    for k in 0..6 {
        for j in 0..4 {
            for i in 0..8 {
                spheres.push(MemberSphere {
                    pos: Vector3::new(
                        0.03 + r + 2.0 * r * i as f64,
                        0.015 + r + 2.0 * r * j as f64,
                        0.045 + r + 2.0 * r * k as f64,
                    ),
                    radius: r,
                });
            }
        }
    }
    b.add_clump(ClumpSpec {
        spheres,
        density: 2000.0,
        material: levee::physics::dem::particles::MaterialId(0),
        vel: [0.0; 3],
        angvel: [0.0; 3],
        planar: None,
    });
    let dem = b.build().unwrap();
    // grid up to z = 60 mm: the box's upper half is above it
    let grid = FluidGrid::over([0.0; 3], [0.1, 0.05, 0.06], [10, 5, 6]);
    let fl = Fluid::new(
        grid,
        FluidParams::default(),
        G,
        vec![Patch::whole(Face::ZMax, 0)],
    )
    .unwrap();
    let mut w = CoupledWorld::new(dem, fl, 1).unwrap();
    w.fluid.set_level(0, 0.09);
    w.step().unwrap();
    let bx = w.body_boxes()[0];
    let vol = (bx.hi - bx.lo).product();
    assert!(
        rel(vol, 0.04 * 0.02 * 0.03) < 1e-9,
        "box volume {vol:.6e} m³"
    );
    let c = &w.dem.clumps[0];
    let buoyancy = 1000.0 * G * vol;
    assert!(
        rel(c.ext_force.z, buoyancy) < 5e-3,
        "uplift {:.6e} N vs buoyancy {buoyancy:.6e} N",
        c.ext_force.z
    );
    assert!(c.ext_force.x.abs() + c.ext_force.y.abs() < 1e-6 * buoyancy);
    assert!(
        c.ext_torque.norm() < 1e-6 * buoyancy,
        "moment {:?}",
        c.ext_torque
    );
}

/// The coupled step keeps the DEM engine's determinism: a settling column of 3,000 grains in
/// water (three rayon chunks), run at 1, 2 and 3 threads, ends in bitwise identical particle
/// states and pressure fields.
/// A loose jittered lattice of 3,000 grains of about `d` (0.9–1.1 d), 10 × 10 × 30 at
/// 1.2 d, for a box of 12 d × 12 d × 48 d.
pub(crate) fn loose_bed(d: f64) -> Vec<SphereSpec> {
    let mut spheres = Vec::new();
    for k in 0..30 {
        for j in 0..10 {
            for i in 0..10 {
                let jitter = ((i * 7 + j * 13 + k * 29) % 17) as f64 / 17.0;
                let p = [
                    (i as f64 + 0.5) * 1.2 * d + 0.1 * d * jitter,
                    (j as f64 + 0.5) * 1.2 * d,
                    (k as f64 + 0.5) * 1.2 * d + 0.1 * d * jitter,
                ];
                spheres.push(SphereSpec::new(p, 0.5 * d * (0.9 + 0.2 * jitter), RHO_S));
            }
        }
    }
    spheres
}

#[test]
fn coupled_determinism_across_threads() {
    let d = 3e-3;
    let spheres = loose_bed(d);
    let hi = [12.0 * d, 12.0 * d, 48.0 * d];
    let run = |threads: usize| {
        crate::common::with_threads(threads, || {
            let fluid = FluidParams {
                viscosity: 0.01,
                ..FluidParams::default()
            };
            let mut w = coupled(
                &spheres,
                hi,
                [3, 3, 8],
                fluid,
                vec![Patch::whole(Face::ZMax, 0)],
                10,
            );
            w.fluid.set_level(0, 0.2);
            for _ in 0..15 {
                w.step().unwrap();
            }
            let p: Vec<u64> = w.fluid.pressure.iter().map(|x| x.to_bits()).collect();
            (w.dem.state_hash(), p, w.dem.kinetic_energy())
        })
    };
    let one = run(1);
    assert!(one.2 > 0.0, "the grains move");
    for t in [2, 3] {
        let other = run(t);
        assert_eq!(one.0, other.0, "particle state at {t} threads");
        assert_eq!(one.1, other.1, "pressure field at {t} threads");
    }
}

/// The water's load on a structure under seepage: a box-shaped clump resting on a frozen
/// permeable layer with the water 20 mm above its base upstream and 10 mm downstream. Its
/// vertical load equals the integral of the fluid's pressure along its base (the profile of
/// the grid cells under it, linear between their centres), its horizontal load the difference of the two hydrostatic
/// thrusts W ρ g (h_u² − h_d²)/2 on its sides, and its moment about the centre of mass the sum
/// of the moments of both, all within 1e-3 (relative to the uplift × base length for the
/// moment).
#[test]
fn structure_load_under_seepage() {
    use levee::physics::clump::MemberSphere;
    use levee::physics::world::ClumpSpec;
    use nalgebra::Vector3;
    let d = 2e-3;
    let h = 2.0 * d;
    let (nx, nz) = (24usize, 8usize);
    let (b0, b1) = (6usize, 12usize); // base over cells 6..12: two samples per cell
    let top = nz as f64 * h;
    let (x1, x2) = (b0 as f64 * h, b1 as f64 * h);
    let hs = 0.024; // box height: the water lines fall on sample boundaries
    let params = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -G],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi: [nx as f64 * h, h, 0.1],
            periodic: [false; 3],
        },
    };
    let mut b = WorldBuilder::new(params, ContactTable::single(contact()));
    for s in lattice(d, d, [2 * nx, 2, 2 * nz]) {
        b.add_sphere(s);
    }
    let r = 1e-3;
    let mut members = Vec::new();
    for k in 0..12 {
        for j in 0..2 {
            for i in 0..12 {
                members.push(MemberSphere {
                    pos: Vector3::new(
                        x1 + r + 2.0 * r * i as f64,
                        r + 2.0 * r * j as f64,
                        top + r + 2.0 * r * k as f64,
                    ),
                    radius: r,
                });
            }
        }
    }
    b.add_clump(ClumpSpec {
        spheres: members,
        density: 8000.0,
        material: levee::physics::dem::particles::MaterialId(0),
        vel: [0.0; 3],
        angvel: [0.0; 3],
        planar: None,
    });
    let dem = b.build().unwrap();
    let patches = vec![
        Patch {
            face: Face::ZMax,
            lo: [f64::NEG_INFINITY; 2],
            hi: [x1, f64::INFINITY],
            level: 0,
        },
        Patch {
            face: Face::ZMax,
            lo: [x2, f64::NEG_INFINITY],
            hi: [f64::INFINITY; 2],
            level: 1,
        },
    ];
    let grid = FluidGrid::over([0.0; 3], [nx as f64 * h, h, top], [nx, 1, nz]);
    let fluid = FluidParams {
        viscosity: 0.1,
        tolerance: 1e-12,
        ..FluidParams::default()
    };
    let fl = Fluid::new(grid, fluid, G, patches).unwrap();
    let mut w = CoupledWorld::new(dem, fl, 5).unwrap();
    let (hu, hd) = (top + 0.02, top + 0.01);
    w.fluid.set_level(0, hu);
    w.fluid.set_level(1, hd);
    for _ in 0..30 {
        w.step().unwrap();
    }
    let c = &w.dem.clumps[0];
    let (f, m) = w.body_pressure_load(0);
    let rho_g = 1000.0 * G;
    let width = h;
    // base: the pore pressure of the top row of cells under it, interpolated linearly between
    // the cells' centres along x, integrated along it (midpoint rule, 1000 points a cell)
    let zb = top;
    let cell_p = |i: usize| w.fluid.pressure[w.fluid.grid().index([i, 0, nz - 1])] - rho_g * zb;
    let mut uplift = 0.0;
    let mut m_base = 0.0;
    let points = 1000 * (b1 - b0);
    for s in 0..points {
        let x = x1 + (s as f64 + 0.5) / points as f64 * (x2 - x1);
        let t = x / h - 0.5;
        let i = t.floor() as usize;
        let p = (1.0 - (t - i as f64)) * cell_p(i) + (t - i as f64) * cell_p(i + 1);
        let fz = p * (x2 - x1) / points as f64 * width;
        uplift += fz;
        // torque about y of an upward force at x: −(x − x_c) F_z, with the arm from the box's
        // middle (the body has slid a few µm on the bed; its samples moved with it)
        m_base -= (x - 0.5 * (x1 + x2)) * fz;
    }
    // sides: hydrostatic, upstream pushes +x, downstream −x; torque about y: (z − z_c) F_x
    let thrust = |hw: f64| 0.5 * rho_g * hw * hw * width;
    // ∫ (z − z_c) ρ g (H − z) dz over [z_b, H]
    let moment = |level: f64| {
        let hw = level - zb;
        let zc = c.pos.z - zb;
        rho_g * width * (hw.powi(3) / 6.0 - zc * hw * hw / 2.0)
    };
    let fx = thrust(hu - zb) - thrust(hd - zb);
    let my = m_base + moment(hu) - moment(hd);
    assert!(uplift > 0.0);
    assert!(
        rel(f.z, uplift) < 1e-3,
        "F_z {:.6e} N vs base integral {uplift:.6e} N",
        f.z
    );
    assert!(
        rel(f.x, fx) < 1e-3,
        "F_x {:.6e} N vs thrusts {fx:.6e} N",
        f.x
    );
    assert!(
        (m.y - my).abs() < 1e-3 * uplift * (x2 - x1),
        "M_y {:.6e} vs {my:.6e} N·m",
        m.y
    );
    // nothing across the strip but the loads turned with the body: it rocks on the frozen
    // bed by a small rotation ω (up to 1e-4 rad), which turns the uplift (along the body's
    // z) and the thrust (along its x) into y by −ω_x F_z + ω_z F_x, and the moment about y
    // into x by −ω_z M_y; the rest is below 1e-6 of the uplift (and of uplift × height)
    let om = c.orientation.scaled_axis();
    assert!(om.norm() < 1e-3, "rotation {om:?}");
    let fy = -om.x * f.z + om.z * f.x;
    assert!(
        (f.y - fy).abs() < 1e-6 * uplift,
        "F_y {:.3e} N vs {fy:.3e} N from the rotation {om:?}",
        f.y
    );
    let mx = -om.z * m.y;
    assert!(
        (m.x - mx).abs() < 1e-6 * uplift * hs,
        "M_x {:.3e} vs {mx:.3e} N·m from the rotation {om:?}",
        m.x
    );
}

/// The porosity of the cells under a structure is the bed's: the soil inside the masked cells
/// of the structure's footprint is not pushed into the cells below. A simple-cubic bed of 4 mm
/// spheres (porosity 1 − π/6 = 0.476) fills z < 40 mm everywhere, and a structure box with its
/// base at 34 mm sits over the middle (its lowest members overlap the top grains; nothing is
/// stepped, only averaged); 10 mm cells, so the row 30–40 mm is masked under the box. The row
/// below (20–30 mm) under the box must have the porosity it has away from it, within 0.005
/// (it was much lower when the masked cells' shares moved into it).
#[test]
fn porosity_under_a_structure_is_the_beds() {
    use levee::physics::clump::MemberSphere;
    use levee::physics::world::ClumpSpec;
    use nalgebra::Vector3;
    let params = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -G],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi: [0.1, 0.02, 0.1],
            periodic: [false; 3],
        },
    };
    let mut b = WorldBuilder::new(params, ContactTable::single(contact()));
    let r = 2e-3;
    let (x0, base) = (0.03, 0.034);
    for k in 0..10 {
        for j in 0..5 {
            for i in 0..25 {
                let p = [
                    r + 2.0 * r * i as f64,
                    r + 2.0 * r * j as f64,
                    r + 2.0 * r * k as f64,
                ];
                b.add_sphere(SphereSpec::new(p, r, 2650.0));
            }
        }
    }
    let rm = 2.5e-3;
    let mut spheres = Vec::new();
    for k in 0..4 {
        for j in 0..4 {
            for i in 0..8 {
                spheres.push(MemberSphere {
                    pos: Vector3::new(
                        x0 + rm + 2.0 * rm * i as f64,
                        rm + 2.0 * rm * j as f64,
                        base + rm + 2.0 * rm * k as f64,
                    ),
                    radius: rm,
                });
            }
        }
    }
    b.add_clump(ClumpSpec {
        spheres,
        density: 2000.0,
        material: levee::physics::dem::particles::MaterialId(0),
        vel: [0.0; 3],
        angvel: [0.0; 3],
        planar: None,
    });
    let dem = b.build().unwrap();
    let grid = FluidGrid::over([0.0; 3], [0.1, 0.02, 0.06], [10, 1, 6]);
    let fl = Fluid::new(
        grid,
        FluidParams::default(),
        G,
        vec![Patch::whole(Face::ZMax, 0)],
    )
    .unwrap();
    let w = CoupledWorld::new(dem, fl, 1).unwrap();
    let g = *w.fluid.grid();
    let n_at = |i: usize, k: usize| w.fluid.porosity[g.index([i, 0, k])];
    // the covered cells: row 3 (30–40 mm) under the box is open below the base (0.4), row 4
    // (40–50 mm) is closed
    for k in 0..6 {
        eprintln!(
            "row {k}: {:?}",
            (0..10)
                .map(|i| w.fluid.open()[g.index([i, 0, k])])
                .collect::<Vec<_>>()
        );
    }
    eprintln!(
        "{:?} {:?} {:?}",
        w.dem.clumps[0].pos,
        w.dem.clumps[0].orientation,
        w.body_boxes()[0]
    );
    let o = w.fluid.open()[g.index([5, 0, 3])];
    assert!((o - 0.4).abs() < 1e-12, "open {o}");
    assert!(!w.fluid.active()[g.index([5, 0, 4])]);
    assert_eq!(w.fluid.open()[g.index([1, 0, 3])], 1.0);
    let away = n_at(1, 2);
    assert!(
        (away - (1.0 - std::f64::consts::PI / 6.0)).abs() < 0.03,
        "{away}"
    );
    for i in 4..6 {
        let under = n_at(i, 2);
        assert!(
            (under - away).abs() < 0.005,
            "porosity under the structure {under:.3}, away from it {away:.3}"
        );
    }
}

/// The open shares of an aligned box (a structure's base cutting cells at arbitrary places):
/// each cell's and face's share is the exact overlap, within 1e-12, however the box's faces
/// fall between the samples (a face's share is that of its control volume, centre to
/// centre); each cell's weight support share matches a direct 48³-point integration of its
/// trilinear weight outside the box within 1/(2 S²) for S samples a cell edge (1/128).
#[test]
fn body_cover_of_an_aligned_box_is_exact() {
    use levee::physics::coupling::{BodyBox, body_cover};
    use nalgebra::{UnitQuaternion, Vector3};
    let grid = FluidGrid::over([0.0; 3], [0.1, 0.02, 0.06], [10, 1, 6]);
    // across the strip the box reaches past the walls by more than half a sample (a face
    // plane within half a sample of the box's face reads a share on the ramp)
    let (lo, hi) = ([0.0321, -0.003, 0.0337], [0.07147, 0.023, 0.05413]);
    let centre = Vector3::from_fn(|a, _| 0.5 * (lo[a] + hi[a]));
    let b = BodyBox {
        lo: Vector3::from_fn(|a, _| lo[a] - centre[a]),
        hi: Vector3::from_fn(|a, _| hi[a] - centre[a]),
    };
    let cover = body_cover(&grid, &[(centre, UnitQuaternion::identity(), b)]);
    let overlap = |a: usize, x0: f64, x1: f64| (x1.min(hi[a]) - x0.max(lo[a])).max(0.0);
    let mut partial = 0;
    for c in 0..grid.cells() {
        let cc = grid.coords(c);
        let mut covered = 1.0;
        for (a, &i) in cc.iter().enumerate() {
            let x0 = grid.lo[a] + i as f64 * grid.cell[a];
            covered *= overlap(a, x0, x0 + grid.cell[a]) / grid.cell[a];
        }
        assert!(
            (cover.cells[c] - (1.0 - covered)).abs() < 1e-12,
            "cell {cc:?}: open {} vs exact {}",
            cover.cells[c],
            1.0 - covered
        );
        partial += (covered > 0.0 && covered < 1.0) as usize;
    }
    assert!(partial >= 8, "{partial} cells cut by the box");
    for a in 0..3 {
        let fd = grid.face_dims(a);
        for f in 0..fd[0] * fd[1] * fd[2] {
            let fc = [f % fd[0], (f / fd[0]) % fd[1], f / (fd[0] * fd[1])];
            // the face's control volume: half a cell either side, inside the grid
            let x = grid.lo[a] + fc[a] as f64 * grid.cell[a];
            let (x0, x1) = (
                (x - 0.5 * grid.cell[a]).max(grid.lo[a]),
                (x + 0.5 * grid.cell[a]).min(grid.hi()[a]),
            );
            let mut covered = overlap(a, x0, x1) / (x1 - x0);
            for u in (0..3).filter(|&u| u != a) {
                let x0 = grid.lo[u] + fc[u] as f64 * grid.cell[u];
                covered *= overlap(u, x0, x0 + grid.cell[u]) / grid.cell[u];
            }
            let open = cover.faces[a][grid.face_index(a, fc)];
            assert!(
                (open - (1.0 - covered)).abs() < 1e-12,
                "face {a} {fc:?}: open {open} vs exact {}",
                1.0 - covered
            );
        }
    }
    // the weight support: ∫ w_c outside the box over V, integrated directly
    let m = 48usize;
    let mut reach = vec![0.0; grid.cells()];
    for c in 0..grid.cells() {
        let cc = grid.coords(c);
        for s in 0..m * m * m {
            let sub = [s % m, (s / m) % m, s / (m * m)];
            let p: [f64; 3] = std::array::from_fn(|a| {
                grid.lo[a] + (cc[a] as f64 + (sub[a] as f64 + 0.5) / m as f64) * grid.cell[a]
            });
            if (0..3).all(|a| p[a] > lo[a] && p[a] < hi[a]) {
                continue;
            }
            for (k, w) in grid.weights(p) {
                reach[k] += w / (m * m * m) as f64;
            }
        }
    }
    let worst = cover
        .kernel
        .iter()
        .zip(&reach)
        .map(|(k, r)| (k - r).abs())
        .fold(0.0, f64::max);
    // the midpoint rule puts a cut sample's covered share at the sample's centre, where the
    // tent weight is off its mean over the covered part by at most half a sample's change:
    // below 1/(2 S²) of a support for S samples a cell edge
    let s = levee::physics::coupling::COVER_SAMPLES as f64;
    assert!(
        worst < 0.5 / (s * s),
        "weight support share off by {worst:.2e}"
    );
    assert!(
        reach.iter().any(|&r| r > 0.05 && r < 0.95),
        "the box cuts some supports"
    );
}

/// Seepage under a structure that moves across the cells: the discharge through the
/// downstream water face changes gradually with the structure's position, for a box aligned
/// with the grid and for one tilted by 2°, where masking whole cells by their centres makes it
/// jump. The structure, 8.4 cells long and embedded 0.6 cells in
/// a 24 × 8 permeable layer, moves 1.2 cells downstream in steps of 1/20 cell. No step
/// changes the discharge by 1 % (measured: 0.45 % and 0.33 %, at the step where the toe's
/// top face closes, the discharge having a kink there); the centre mask's largest change is
/// over 4 % and over 10 × ours (measured 5.6 % and 6.4 %). A short step after the body
/// moves pumps no water.
#[test]
fn flow_changes_continuously_as_a_structure_moves() {
    use levee::physics::coupling::{BodyBox, body_cover};
    use nalgebra::{UnitQuaternion, Vector3};
    let h = 4e-3;
    let (nx, nz) = (24usize, 8usize);
    let hi = [nx as f64 * h, h, nz as f64 * h];
    let grid = FluidGrid::over([0.0; 3], hi, [nx, 1, nz]);
    let patches = vec![
        Patch::top_x(f64::NEG_INFINITY, 12.0 * h, 0),
        Patch::top_x(12.0 * h, f64::INFINITY, 1),
    ];
    let params = FluidParams {
        viscosity: 0.1,
        tolerance: 1e-12,
        advection: false,
        ..FluidParams::default()
    };
    let new_fluid = || {
        let mut f = Fluid::new(grid, params, G, patches.clone()).unwrap();
        f.set_level(0, hi[2] + 0.02);
        f.set_level(1, hi[2] + 0.01);
        for c in 0..grid.cells() {
            f.porosity[c] = 0.4;
            f.diameter[c] = 2e-3;
        }
        f.accept_porosity();
        f
    };
    let (len, depth) = (8.4 * h, 0.6 * h);
    let body = |x0: f64, tilt_deg: f64| {
        let centre = Vector3::new(x0 + 0.5 * len, 0.5 * h, hi[2] - depth + 0.5 * 3.0 * h);
        let b = BodyBox {
            lo: Vector3::new(-0.5 * len, -h, -1.5 * h),
            hi: Vector3::new(0.5 * len, h, 1.5 * h),
        };
        let q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), tilt_deg.to_radians());
        (centre, q, b)
    };
    let discharge = |f: &Fluid| -> f64 {
        (12..nx)
            .map(|i| {
                let fi = grid.face_index(2, [i, 0, nz]);
                f.flux[2][fi] * f.face_open(2)[fi] * grid.face_area(2)
            })
            .sum()
    };
    let x_start = 7.3 * h;
    let positions: Vec<f64> = (0..=24).map(|k| x_start + 0.05 * h * k as f64).collect();
    for tilt in [0.0, 2.0] {
        let mut shares = Vec::new();
        let mut centres = Vec::new();
        for &x0 in &positions {
            let bodies = [body(x0, tilt)];
            let cover = body_cover(&grid, &bodies);
            let mut f = new_fluid();
            f.set_open(&cover.cells, &cover.faces);
            f.accept_porosity();
            for _ in 0..4 {
                f.step(1.0).unwrap();
            }
            shares.push(discharge(&f));
            // the centre mask: a cell is closed when its centre is inside the box
            let (c, q, b) = bodies[0];
            let active: Vec<bool> = (0..grid.cells())
                .map(|k| {
                    let l = q.inverse_transform_vector(
                        &(Vector3::from(grid.centre(grid.coords(k))) - c),
                    );
                    !(0..3).all(|a| l[a] > b.lo[a] && l[a] < b.hi[a])
                })
                .collect();
            let mut f = new_fluid();
            f.set_active(&active);
            f.accept_porosity();
            for _ in 0..4 {
                f.step(1.0).unwrap();
            }
            centres.push(discharge(&f));
        }
        let largest = |v: &[f64]| {
            v.windows(2)
                .map(|w| (w[1] - w[0]).abs())
                .fold(0.0, f64::max)
        };
        let q = shares[0];
        let (ours, theirs) = (largest(&shares) / q, largest(&centres) / q);
        eprintln!(
            "tilt {tilt}°: Q {:.4e}..{:.4e} m³/s; largest change {:.2} % of Q, centre mask {:.2} %",
            shares[0],
            shares[shares.len() - 1],
            100.0 * ours,
            100.0 * theirs
        );
        assert!(
            ours < 0.01,
            "tilt {tilt}°: a step of 1/20 cell changed Q by {:.2} %",
            100.0 * ours
        );
        assert!(
            theirs > 0.04 && theirs > 10.0 * ours,
            "tilt {tilt}°: the centre mask's largest change {:.2} % vs {:.2} %",
            100.0 * theirs,
            100.0 * ours
        );
    }

    // the body's own motion pumps no water (it rests on the grains by contact overlaps, whose
    // jitter would pump): a short step after a move of 0.05 cells down balances the water
    // faces' in- and outflow to 1e-9 of the discharge
    let mut f = new_fluid();
    let a = body(x_start, 0.0);
    let cover = body_cover(&grid, &[a]);
    f.set_open(&cover.cells, &cover.faces);
    f.accept_porosity();
    for _ in 0..4 {
        f.step(1.0).unwrap();
    }
    let q0 = discharge(&f);
    let (mut c, q, b) = a;
    c.z -= 0.05 * h;
    let cover = body_cover(&grid, &[(c, q, b)]);
    f.set_open(&cover.cells, &cover.faces);
    let r = f.step(1e-3).unwrap();
    assert_eq!(r.pore_volume_rate, 0.0);
    assert!(
        r.boundary_outflow.abs() <= 1e-9 * q0,
        "net outflow {:.3e} m³/s against a discharge of {q0:.3e} m³/s",
        r.boundary_outflow
    );
}

/// Grains outside the fluid grid: a grain above the grid's top but under the free
/// water's level feels its buoyancy ρ g V_p and no drag, however fast it moves; one above the
/// level feels nothing; neither adds to any cell's porosity (every cell reads what it reads
/// without them, to 1e-14, and the bed's grains feel the same forces to 1e-6 of a grain's
/// buoyancy: the pressure solve's rounding, the order of its sums being another). Folding them into the top cells, as clamped weights did, gave the
/// fast grain a drag and the top cells its volume.
#[test]
fn grains_outside_the_grid_feel_buoyancy_only() {
    let d = 2e-3;
    let m = [6, 4, 4];
    let grid_hi = [6.0 * d, 4.0 * d, 6.0 * d];
    let box_hi = [6.0 * d, 4.0 * d, 20.0 * d];
    let level = 12.0 * d;
    let build = |extra: &[SphereSpec]| {
        let params = DemParams {
            dt: None,
            gravity: [0.0, 0.0, -G],
            skin: None,
            local_damping: 0.0,
            domain: Domain {
                lo: [0.0; 3],
                hi: box_hi,
                periodic: [false; 3],
            },
        };
        let mut b = WorldBuilder::new(params, ContactTable::single(contact()));
        for s in lattice(d, d, m).iter().chain(extra) {
            b.add_sphere(*s);
        }
        let dem = b.build().expect("valid world");
        let grid = FluidGrid::over([0.0; 3], grid_hi, [3, 2, 3]);
        let fluid = FluidParams {
            viscosity: 0.1,
            ..FluidParams::default()
        };
        let fl = Fluid::new(grid, fluid, G, vec![Patch::whole(Face::ZMax, 0)]).unwrap();
        let mut w = CoupledWorld::new(dem, fl, 1).unwrap();
        w.fluid.set_level(0, level);
        w.step().unwrap();
        w
    };
    let mut wet = SphereSpec::new([3.0 * d, 2.0 * d, 6.0 * d + 0.6 * d], 0.5 * d, RHO_S);
    wet.vel = [0.05, 0.0, 0.3];
    let dry = SphereSpec::new([3.0 * d, 2.0 * d, level + 2.0 * d], 0.5 * d, RHO_S);
    let with = build(&[wet, dry]);
    let without = build(&[]);
    let n_bed = m.iter().product::<usize>();
    let f = with.particle_fluid_forces();
    let vp = std::f64::consts::PI / 6.0 * d.powi(3);
    let buoyancy = 1000.0 * G * vp;
    let fw = f[n_bed];
    assert_eq!(fw[0], 0.0, "drag along x on the wet grain: {fw:?}");
    assert_eq!(fw[1], 0.0, "{fw:?}");
    assert!(
        rel(fw[2], buoyancy) < 1e-12,
        "F_z {} against ρ g V_p {buoyancy}",
        fw[2]
    );
    assert_eq!(f[n_bed + 1], [0.0; 3], "the dry grain");
    for (c, (a, b)) in with
        .fluid
        .porosity
        .iter()
        .zip(&without.fluid.porosity)
        .enumerate()
    {
        // to rounding: the storage order, and so the order of a cell's sum, differs
        assert!(
            (a - b).abs() < 1e-14,
            "porosity of cell {c}: {a} against {b}"
        );
    }
    // the bed's grains feel what they feel without the two
    for (k, (a, b)) in f
        .iter()
        .zip(without.particle_fluid_forces())
        .take(n_bed)
        .enumerate()
    {
        for ax in 0..3 {
            assert!(
                (a[ax] - b[ax]).abs() < 1e-6 * buoyancy,
                "bed grain {k}: {a:?} against {b:?}"
            );
        }
    }
}

/// Clear water between two water levels, with nothing to resist it, accelerates without bound
/// (the momentum balance has drag but no viscous stress): the bench's scene, a bed under clear
/// water with the top held 10 mm higher on the left half than on the right. The explicit
/// upwind advection diverges once the flow crosses about 1.8 cells a step; the step must be
/// refused with [`PhysicsError::FluidCourant`] at the limit of one cell, while every flux is
/// still finite, at a face in the clear water.
#[test]
fn clear_water_past_the_courant_limit_is_refused() {
    use levee::physics::error::PhysicsError;
    use levee::physics::fluid::MAX_COURANT;
    let dims = [44, 3, 8];
    let mut f = levee::tools::bench::fluid_scene(dims, 981.0, 0.1).unwrap();
    let top = f.grid().hi()[2];
    let dt = 4e-4;
    let mut last = 0.0;
    let mut refused = None;
    for s in 0..2000u32 {
        match f.step(dt) {
            Ok(r) => {
                assert!(r.courant <= MAX_COURANT, "step {s}: Courant {}", r.courant);
                last = r.courant;
            }
            Err(e) => {
                refused = Some((s, e));
                break;
            }
        }
    }
    let (s, e) = refused.expect("the flow reaches the Courant limit within 2000 steps");
    let PhysicsError::FluidCourant {
        courant, axis, z, ..
    } = e.clone()
    else {
        panic!("step {s}: {e}");
    };
    // it grows by about 0.0025 a step here, so the refusal comes just past the limit
    assert!(
        courant > MAX_COURANT && courant < 1.05 * MAX_COURANT,
        "refused at {courant}"
    );
    assert!(
        last > 0.95 * MAX_COURANT,
        "the last accepted step had {last}"
    );
    assert_eq!(axis, 'x', "{e}");
    assert!(
        z > 0.6 * top,
        "face at z = {z} m, the bed's top at {}",
        0.6 * top
    );
    for a in 0..3 {
        assert!(
            f.flux[a].iter().all(|q| q.is_finite()),
            "axis {a}: a flux is not finite"
        );
    }
    assert!(f.pressure.iter().all(|p| p.is_finite()));
    assert!(e.to_string().contains("Courant number"), "{e}");
}
