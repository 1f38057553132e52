//! The DEM on the device (`levee::gpu`), on whatever adapter wgpu finds: in CI Mesa's
//! software Vulkan (lavapipe). Each scene runs on the CPU engine and on the device from the
//! same built world; short, non-chaotic motions agree to rounding, chaotic ones in their
//! statistics. Without an adapter the tests say they are skipped and why, unless
//! `LEVEE_TEST_GPU=require` (set by `.ci/run` where it installed lavapipe) makes that a failure.

use levee::gpu::{GpuError, GpuState, GpuWorld};
use levee::physics::dem::contact::{
    ContactProps, Damping, NormalLaw, damping_ratio_for_restitution,
};
use levee::physics::dem::particles::MaterialId;
use levee::physics::dem::walls::Wall;
use levee::physics::params::{ContactTable, DemParams, Domain};
use levee::physics::world::{SphereSpec, World, WorldBuilder};
use levee::tools::bench::{generate_init, settle_world};

use crate::common::{RHO, mass, params, skipped, world};

/// A test without an adapter is skipped (and says why), unless `LEVEE_TEST_GPU=require` makes
/// that a failure.
fn no_adapter(test: &str, why: &str) {
    if std::env::var("LEVEE_TEST_GPU").as_deref() == Ok("require") {
        panic!("{test}: LEVEE_TEST_GPU=require but {why}");
    }
    skipped(test, why);
}

/// Whether wgpu finds an adapter that runs the DEM ([`no_adapter`] where not).
pub(crate) fn has_adapter(test: &str) -> bool {
    match levee::gpu::preferred_adapter() {
        Ok(_) => true,
        Err(GpuError::NoAdapter(why)) => {
            no_adapter(test, &why);
            false
        }
        Err(e) => panic!("{test}: {e}"),
    }
}

/// The world on the device, or `None` (with the reason printed) where there is no adapter.
fn on_device(w: &World, test: &str) -> Option<GpuWorld> {
    match GpuWorld::new(w) {
        Ok(g) => Some(g),
        Err(GpuError::NoAdapter(why)) => {
            no_adapter(test, &why);
            None
        }
        Err(e) => panic!("{test}: {e}"),
    }
}

/// The CPU world's positions, velocities and angular velocities in the order the device
/// world was uploaded in (the CPU engine re-sorts its rows at each rebuild).
fn cpu_rows(cpu: &World, order: &[u32]) -> GpuState {
    let ps = &cpu.particles;
    let mut s = GpuState::default();
    for &id in order {
        let k = ps.index_of[id as usize] as usize;
        s.pos.push(ps.shape[k].pos);
        s.vel.push(ps.motion[k].vel);
        s.angvel.push(ps.motion[k].angvel);
    }
    s.touching_pairs = cpu.touching_pairs();
    s.wall_contacts = cpu.wall_contacts();
    s
}

fn ids(w: &World) -> Vec<u32> {
    w.particles.id.iter().map(|i| i.0).collect()
}

/// Largest difference of a vector field between two states, each component.
fn max_diff(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| (0..3).map(move |k| (x[k] - y[k]).abs()))
        .fold(0.0, f64::max)
}

/// The two engines' states agree to rounding: positions to 1e-12 m, velocities to 1e-9 m/s,
/// spins to 1e-6 rad/s.
fn same_path(c: &GpuState, g: &GpuState) {
    let (dx, dv, dw) = (
        max_diff(&c.pos, &g.pos),
        max_diff(&c.vel, &g.vel),
        max_diff(&c.angvel, &g.angvel),
    );
    assert!(
        dx < 1e-12 && dv < 1e-9 && dw < 1e-6,
        "position {dx:.2e} m, velocity {dv:.2e} m/s, spin {dw:.2e} rad/s"
    );
}

/// Steps `w` `n` steps on both engines and returns (cpu, device) states by upload order.
fn both(w: World, n: u64, test: &str) -> Option<(GpuState, GpuState)> {
    let mut gpu = on_device(&w, test)?;
    let order = ids(&w);
    let mut cpu = w;
    cpu.run(n).unwrap();
    gpu.run(n).unwrap();
    assert_eq!(gpu.steps(), cpu.steps());
    Some((cpu_rows(&cpu, &order), gpu.state().unwrap()))
}

fn frictional(e: f64, mu: f64) -> ContactProps {
    ContactProps {
        law: NormalLaw::Linear { kn: 1e5, kt: 1e5 },
        damping: Damping::Restitution(e),
        friction: mu,
        rolling_friction: 0.0,
    }
}

#[test]
fn gpu_a_spinning_sphere_landing_on_a_floor_follows_the_cpu() {
    // 4 mm sphere thrown sideways with backspin onto a frictional floor: it bounces, slides,
    // and rolls; its whole path, position, velocity and spin, agrees with the CPU engine's to
    // rounding (1e-12 m, 1e-9 m/s, 1e-6 rad/s after 4000 steps, 0.06 s)
    let r = 0.002;
    let mut s = SphereSpec::new([0.0, 0.0, 0.003], r, RHO);
    s.vel = [0.3, 0.05, -0.2];
    s.angvel = [0.0, 40.0, 5.0];
    let floor = Wall::new([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], MaterialId(0));
    let w = world(
        params(Some(1e-5), [0.0, 0.0, -9.81], 0.1),
        frictional(0.5, 0.5),
        &[s],
        &[floor],
    );
    let Some((c, g)) = both(
        w,
        6000,
        "gpu_a_spinning_sphere_landing_on_a_floor_follows_the_cpu",
    ) else {
        return;
    };
    assert_eq!(g.wall_contacts, 1, "resting on the floor at the end");
    assert_eq!(c.wall_contacts, 1);
    same_path(&c, &g);
    // and it did move: the comparison is not of two spheres at rest
    assert!(g.pos[0][0] > 0.005, "{:?}", g.pos[0]);
}

#[test]
fn gpu_an_oblique_frictional_hertz_collision_follows_the_cpu() {
    // two unequal spheres, Hertz-Mindlin with rolling resistance and ratio damping, meeting
    // off-centre: the force, the tangential spring, its Coulomb limit and the rolling torque
    // all act; both engines end the same to rounding
    let mut a = SphereSpec::new([-0.004, 0.0, 0.0], 0.0025, RHO);
    a.vel = [0.5, 0.0, 0.0];
    a.angvel = [0.0, 0.0, 30.0];
    let mut b = SphereSpec::new([0.004, 0.0015, 0.0005], 0.002, RHO);
    b.vel = [-0.3, 0.0, 0.05];
    let c = ContactProps {
        law: NormalLaw::hertz_mindlin(5e7, 0.3, 5e7, 0.3),
        damping: Damping::Restitution(0.6),
        friction: 0.4,
        rolling_friction: 0.1,
    };
    let w = world(params(Some(1e-6), [0.0; 3], 0.1), c, &[a, b], &[]);
    let Some((c, g)) = both(
        w,
        6000,
        "gpu_an_oblique_frictional_hertz_collision_follows_the_cpu",
    ) else {
        return;
    };
    same_path(&c, &g);
    // they collided: a's velocity turned and both spin
    assert!(
        g.vel[0][0] < 0.4 && g.angvel[1][2].abs() > 1.0,
        "{:?} {:?}",
        g.vel,
        g.angvel
    );
}

#[test]
fn gpu_binary_collision_rebounds_with_the_restitution_asked_for() {
    // head-on, no gravity, linear law with the damping ratio for e = 0.5 and the no-tension
    // cut-off: the rebound speed is e times the approach speed, within 1 % at 1/200 of the
    // contact time a step (as the CPU engine's test), and the CPU engine's to rounding
    let r = 0.0025;
    let v0 = 0.2;
    let mut a = SphereSpec::new([-r - 1e-4, 0.0, 0.0], r, RHO);
    a.vel = [v0, 0.0, 0.0];
    let mut b = SphereSpec::new([r + 1e-4, 0.0, 0.0], r, RHO);
    b.vel = [-v0, 0.0, 0.0];
    let kn = 1e5;
    let m_eff = 0.5 * mass(r);
    let tc = std::f64::consts::PI * (m_eff / kn).sqrt();
    let w = world(
        params(Some(tc / 200.0), [0.0; 3], 0.1),
        frictional(0.5, 0.0),
        &[a, b],
        &[],
    );
    let Some((c, g)) = both(
        w,
        2000,
        "gpu_binary_collision_rebounds_with_the_restitution_asked_for",
    ) else {
        return;
    };
    assert_eq!(g.touching_pairs, 0, "apart again");
    let e = (g.vel[1][0] - g.vel[0][0]) / (2.0 * v0);
    assert!(
        max_diff(&c.vel, &g.vel) < 1e-12,
        "{:?} against the CPU's {:?}",
        g.vel,
        c.vel
    );
    assert!(
        (e - 0.5).abs() < 0.005,
        "restitution {e}, damping ratio {}",
        damping_ratio_for_restitution(0.5)
    );
}

#[test]
fn gpu_periodic_gas_keeps_its_energy() {
    // 125 frictionless elastic spheres in a box periodic on all three axes, no gravity: the
    // kinetic plus elastic energy stays within 1e-4 of its start over 6,000 steps (a step of
    // 1/50 of the contact time), with many collisions across the periodic faces
    let r = 0.002;
    let l = 0.03;
    let mut spheres = Vec::new();
    let mut k = 0u64;
    for x in 0..5 {
        for y in 0..5 {
            for z in 0..5 {
                let c = |i: i32| (i as f64 + 0.5) * l / 5.0;
                let mut s = SphereSpec::new([c(x), c(y), c(z)], r, RHO);
                // a fixed spread of velocities, summing to zero by pairs
                k = k
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = |b: u32| ((k >> b) & 0xffff) as f64 / 65535.0 - 0.5;
                s.vel = [u(0), u(16), u(32)];
                spheres.push(s);
            }
        }
    }
    let p = DemParams {
        dt: Some(std::f64::consts::PI * (0.5 * mass(r) / 1e5).sqrt() / 50.0),
        gravity: [0.0; 3],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi: [l; 3],
            periodic: [true; 3],
        },
    };
    let c = ContactProps {
        law: NormalLaw::Linear { kn: 1e5, kt: 0.0 },
        damping: Damping::Restitution(1.0),
        friction: 0.0,
        rolling_friction: 0.0,
    };
    let w = world(p, c, &spheres, &[]);
    let Some(mut g) = on_device(&w, "gpu_periodic_gas_keeps_its_energy") else {
        return;
    };
    let energy = |g: &GpuWorld, s: &GpuState| {
        let mut el = 0.0;
        for i in 0..s.pos.len() {
            for j in i + 1..s.pos.len() {
                let mut d2 = 0.0;
                for a in 0..3 {
                    let mut d = s.pos[j][a] - s.pos[i][a];
                    d -= l * (d / l).round();
                    d2 += d * d;
                }
                let delta = 2.0 * r - d2.sqrt();
                if delta > 0.0 {
                    el += 0.5 * 1e5 * delta * delta;
                }
            }
        }
        g.kinetic_energy(s).0 + el
    };
    let e0 = energy(&g, &g.state().unwrap());
    g.run(6000).unwrap();
    let s = g.state().unwrap();
    let e1 = energy(&g, &s);
    assert!(
        ((e1 - e0) / e0).abs() < 1e-4,
        "energy {e0:.6e} -> {e1:.6e} J"
    );
    // the grains crossed the periodic faces (wrapped back into the box) and rebuilt lists
    assert!(s.rebuilds > 10, "{} rebuilds", s.rebuilds);
    assert!(
        s.pos
            .iter()
            .all(|p| p.iter().all(|&x| (-0.01..l + 0.01).contains(&x)))
    );
}

#[test]
fn gpu_contact_history_survives_rebuilds() {
    // a sphere that may not roll, held on a frictional floor by gravity and pushed sideways by
    // a steady external force under its Coulomb limit, with a skin so small that the list is
    // rebuilt again and again as it creeps: the tangential spring carries the force across
    // every rebuild, so the sphere stops one spring stretch (push / kt, 2.6 nm) along, where
    // the CPU engine's stops (a history lost at a rebuild would let it slip on by another
    // stretch each time)
    let r = 0.002;
    let m = mass(r);
    let mut s = SphereSpec::new([0.0, 0.0, r - m * 9.81 / 1e5], r, RHO);
    s.rotation_locked = true;
    let mut p = params(Some(1e-5), [0.0, 0.0, -9.81], 0.1);
    p.skin = Some(2e-10);
    let floor = Wall::new([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], MaterialId(0));
    let mut w = world(p, frictional(0.3, 0.5), &[s], &[floor]);
    let push = 0.3 * m * 9.81; // 0.6 of the limit
    w.set_particle_forces(vec![[push, 0.0, 0.0]]).unwrap();
    let Some(mut g) = on_device(&w, "gpu_contact_history_survives_rebuilds") else {
        return;
    };
    let mut cpu = w;
    cpu.run(5000).unwrap();
    g.run(5000).unwrap();
    let s = g.state().unwrap();
    let x = s.pos[0][0];
    assert!(
        (x - cpu.particles.shape[0].pos[0]).abs() < 1e-15,
        "device {x:.6e} m, cpu {:.6e} m",
        cpu.particles.shape[0].pos[0]
    );
    assert!(s.rebuilds > 5, "{} rebuilds", s.rebuilds);
    let stretch = push / 1e5;
    assert!(
        (x - stretch).abs() < 0.05 * stretch,
        "stopped at {x:.4e} m, one stretch {stretch:.4e} m"
    );
}

#[test]
fn gpu_runs_are_bitwise_the_same_and_settle_like_the_cpu() {
    // 1000 grains of the settle benchmark, 8,000 steps: two device runs end with the same
    // bits; against the CPU engine, whose chaotic settling differs in its bits, the contacts
    // per grain and the kinetic energy agree within the spread of the CPU over three seeds
    let steps = 8000;
    let dev = |seed: u64| -> Option<(u64, f64, f64)> {
        let w = settle_world(&generate_init(1000, seed), 9.81, 2e-5, 1e-3).unwrap();
        let mut g = on_device(&w, "gpu_runs_are_bitwise_the_same_and_settle_like_the_cpu")?;
        g.run(steps).unwrap();
        let s = g.state().unwrap();
        let cpp = 2.0 * s.touching_pairs as f64 / s.pos.len() as f64;
        Some((GpuWorld::state_hash(&s), cpp, g.kinetic_energy(&s).0))
    };
    let Some(a) = dev(1) else {
        return;
    };
    let b = dev(1).unwrap();
    assert_eq!(a.0, b.0, "two device runs of one world differ");
    let cpu: Vec<(f64, f64)> = (1..=3)
        .map(|seed| {
            let mut w = settle_world(&generate_init(1000, seed), 9.81, 2e-5, 1e-3).unwrap();
            w.run(steps).unwrap();
            let n = w.particles.len() as f64;
            (
                2.0 * w.touching_pairs() as f64 / n,
                w.particles.kinetic_energy_translational(),
            )
        })
        .collect();
    let range = |k: usize| {
        let v: Vec<f64> = cpu.iter().map(|c| if k == 0 { c.0 } else { c.1 }).collect();
        (
            v.iter().cloned().fold(f64::INFINITY, f64::min),
            v.iter().cloned().fold(0.0, f64::max),
        )
    };
    let (lo, hi) = range(0);
    let pad = 0.5 * (hi - lo) + 0.02 * hi;
    assert!(
        a.1 > lo - pad && a.1 < hi + pad,
        "contacts per grain {} against the CPU's {lo}..{hi}",
        a.1
    );
    let (lo, hi) = range(1);
    assert!(
        a.2 > 0.5 * lo && a.2 < 2.0 * hi,
        "kinetic energy {} J against the CPU's {lo}..{hi}",
        a.2
    );
}

/// A sphere resting on a floor under gravity tilted by θ, on the device: its acceleration
/// along the slope between 0.02 and 0.07 s, its velocity and position then; `None` without an
/// adapter.
fn incline_on_device(
    tan_theta: f64,
    rotation_locked: bool,
    mu: f64,
    roll: f64,
    v0: f64,
) -> Option<(f64, f64, f64)> {
    let g = 9.81;
    let th = tan_theta.atan();
    let r = 0.0025;
    let gravity = [g * th.sin(), 0.0, -g * th.cos()];
    let mut props = ContactProps::linear(
        1e5,
        1e5,
        mu,
        Damping::Ratio {
            normal: 0.3,
            tangential: 0.3,
        },
    );
    props.rolling_friction = roll;
    let mut s = SphereSpec::new([0.0, 0.0, r - mass(r) * g * th.cos() / 1e5], r, RHO);
    s.rotation_locked = rotation_locked;
    s.vel = [v0, 0.0, 0.0];
    s.angvel = [0.0, v0 / r, 0.0];
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let w = world(params(None, gravity, 1.0), props, &[s], &[floor]);
    let mut d = on_device(&w, "gpu_incline")?;
    let steps = |t: f64| (t / d.dt()).round() as u64;
    let (n1, n2) = (steps(0.02), steps(0.07));
    d.run(n1).unwrap();
    let v1 = d.state().unwrap().vel[0][0];
    d.run(n2 - n1).unwrap();
    let s2 = d.state().unwrap();
    let a = (s2.vel[0][0] - v1) / ((n2 - n1) as f64 * d.dt());
    Some((a, s2.vel[0][0], s2.pos[0][0]))
}

#[test]
fn gpu_incline_sticks_slides_and_rolls_as_the_closed_forms() {
    // the CPU engine's incline tests on the device, with their closed forms and 1 %:
    // a rotation-locked sphere sticks below tan θ = μ and slides above it at
    // g (sin θ − μ cos θ); a free one rolls at (5/7) g sin θ; rolling resistance decelerates
    // a rolling sphere on the level at (5/7) μ_r g
    let g = 9.81;
    let mu = 0.5;
    let Some((_, v, x)) = incline_on_device(0.45, true, mu, 0.0, 0.0) else {
        return;
    };
    assert!(
        v.abs() < 1e-5 && x.abs() < 1e-6,
        "sticking sphere moves at {v} m/s, crept {x} m"
    );
    let (a, _, _) = incline_on_device(0.7, true, mu, 0.0, 0.0).unwrap();
    let th = 0.7f64.atan();
    let slide = g * (th.sin() - mu * th.cos());
    assert!(
        (a - slide).abs() < 0.01 * slide,
        "sliding at {a}, closed form {slide} m/s²"
    );
    let (a, _, _) = incline_on_device(0.4, false, mu, 0.0, 0.0).unwrap();
    let rollg = 5.0 / 7.0 * g * 0.4f64.atan().sin();
    assert!(
        (a - rollg).abs() < 0.01 * rollg,
        "rolling at {a}, closed form {rollg} m/s²"
    );
    let (a, _, _) = incline_on_device(0.0, false, mu, 0.05, 0.5).unwrap();
    let resist = -5.0 / 7.0 * 0.05 * g;
    assert!(
        (a - resist).abs() < 0.01 * resist.abs(),
        "rolling resistance {a}, closed form {resist} m/s²"
    );
}

#[test]
fn gpu_hertz_contact_lasts_as_johnson_says() {
    // two 5 mm spheres, Hertz–Mindlin without damping, head-on at ±0.1 m/s: the contact lasts
    // 2.868 (m*² / (R* E*² v))^(1/5) (Johnson), within 1 %, and they part at their speed
    let r = 0.0025;
    let law = NormalLaw::hertz_mindlin(5e7, 0.3, 5e7, 0.3);
    let props = ContactProps {
        law,
        damping: Damping::Ratio {
            normal: 0.0,
            tangential: 0.0,
        },
        friction: 0.0,
        rolling_friction: 0.0,
    };
    let v0 = 0.1;
    let mut a = SphereSpec::new([-r, 0.0, 0.0], r, RHO);
    a.vel = [v0, 0.0, 0.0];
    let mut b = SphereSpec::new([r, 0.0, 0.0], r, RHO);
    b.vel = [-v0, 0.0, 0.0];
    let dt = 5e-8;
    let w = world(params(Some(dt), [0.0; 3], 0.05), props, &[a, b], &[]);
    let Some(mut d) = on_device(&w, "gpu_hertz_contact_lasts_as_johnson_says") else {
        return;
    };
    // in blocks of 10 steps: the contact's start and end to 10 steps of its ~330
    let (mut start, mut end, mut k) = (None, None, 0u64);
    while end.is_none() && k < 20_000 {
        d.run(10).unwrap();
        k += 10;
        let t = d.state().unwrap().touching_pairs;
        if t == 1 && start.is_none() {
            start = Some(k);
        }
        if t == 0 && start.is_some() {
            end = Some(k);
        }
    }
    let tc = (end.unwrap() - start.unwrap()) as f64 * dt;
    let NormalLaw::HertzMindlin { young_eff, .. } = law else {
        unreachable!()
    };
    let m_eff = 0.5 * mass(r);
    let johnson = 2.868 * (m_eff * m_eff / (0.5 * r * young_eff * young_eff * 2.0 * v0)).powf(0.2);
    assert!(
        (tc - johnson).abs() < 0.01 * johnson,
        "contact {tc:.4e} s, Johnson {johnson:.4e} s"
    );
    let vb = d.state().unwrap().vel[1][0];
    assert!((vb - v0).abs() < 1e-3 * v0, "rebound {vb} m/s");
}

#[test]
fn gpu_refuses_what_it_does_not_run() {
    // a neighbour list larger than the adapter's largest storage binding (ten grains with
    // 2^26 slots each, 16 GB of history): refused with the reason, before anything is made
    let w = world(
        params(Some(1e-5), [0.0, 0.0, -9.81], 0.1),
        frictional(0.5, 0.5),
        &(0..10)
            .map(|k| SphereSpec::new([0.005 * k as f64 - 0.02, 0.0, 0.0], 0.002, RHO))
            .collect::<Vec<_>>(),
        &[],
    );
    match GpuWorld::with_capacity(&w, 1 << 26) {
        Err(GpuError::Unsupported(why)) => {
            assert!(why.contains("largest storage binding"), "{why}")
        }
        Err(GpuError::NoAdapter(why)) => no_adapter("gpu_refuses_what_it_does_not_run", &why),
        Ok(_) => panic!("a list of 16 GB was made"),
        Err(e) => panic!("{e}"),
    }
}

/// A tray of 10 × 6 free grains of 2.5 mm (a square lattice, wall to wall in x, periodic in y
/// with the lattice spanning the period) and a steel box of 24 × 8 mm spanning the period (its
/// `through` axis), dropped on them turning about y, with an interface of its own (friction
/// 0.4 against the grains' 0.5) and local damping 0.5. (No rolling resistance: its torque's
/// direction flips with the sign of a near-zero relative spin, and one grain rocking on the
/// box parts the engines' paths by 1e-2 rad/s within a few steps.)
fn box_tray() -> World {
    let r = 2.5e-3;
    let pitch = 2.0 * r * 1.0001;
    let (nx, ny) = (10, 6);
    let ly = ny as f64 * pitch;
    let side = 0.5 * nx as f64 * pitch;
    let mut p = params(None, [0.0, 0.0, -9.81], 0.05);
    p.local_damping = 0.5;
    p.domain.lo[1] = -0.5 * ly;
    p.domain.hi[1] = 0.5 * ly;
    p.domain.periodic[1] = true;
    let mut b = WorldBuilder::new(p, ContactTable::single(frictional(0.5, 0.5)));
    for i in 0..nx {
        for j in 0..ny {
            let x = (i as f64 - 0.5 * (nx - 1) as f64) * pitch;
            let y = (j as f64 + 0.5) * pitch - 0.5 * ly;
            b.add_sphere(SphereSpec::new([x, y, r], r, RHO));
        }
    }
    let m = MaterialId(0);
    b.add_wall(Wall::new([0.0; 3], [0.0, 0.0, 1.0], m));
    b.add_wall(Wall::new([-side, 0.0, 0.0], [1.0, 0.0, 0.0], m));
    b.add_wall(Wall::new([side, 0.0, 0.0], [-1.0, 0.0, 0.0], m));
    let interface = frictional(0.5, 0.4);
    let mut bx = levee::physics::world::BoxSpec::new(
        [0.002, 0.0, 2.0 * r + 0.004 + 2e-4],
        [0.012, 0.5 * ly, 0.004],
        7800.0,
        interface,
    );
    bx.vel = [0.02, 0.0, -0.05];
    bx.angvel = [0.0, 0.5, 0.0];
    b.add_box(bx);
    b.build().unwrap()
}

/// The largest difference of a box body's centre (m), orientation and velocity (m/s) between
/// a CPU world's clump and the device's.
fn body_diff(cpu: &World, dev: &GpuWorld) -> (f64, f64, f64) {
    let d = dev.clumps().unwrap()[0];
    let c = &cpu.clumps[0];
    let q = c.orientation.coords;
    let most = |f: &dyn Fn(usize) -> f64, n: usize| (0..n).map(f).fold(0.0, f64::max);
    (
        most(&|k| (c.pos[k] - d.pos[k]).abs(), 3),
        most(&|k| (q[k] - d.orientation[k]).abs(), 4),
        most(&|k| (c.vel[k] - d.vel[k]).abs(), 3),
    )
}

#[test]
fn gpu_a_box_dropped_on_grains_follows_the_cpu() {
    // the box lands on the grains (edge first, turning) and the grains' box contacts, through
    // the body's own interface and across the periodic seam, reduce to it as on the CPU: the
    // grains and the body agree with the CPU's to rounding after 2500 steps, with the same
    // number of grain-box contacts and the same load on the body; handed back to a CPU world
    // (with every grain-box spring), the next step agrees too
    let w = box_tray();
    assert_eq!(
        w.clumps[0].cuboid.unwrap().through,
        Some(1),
        "the box spans the period"
    );
    let Some(mut dev) = on_device(&w, "gpu_a_box_dropped_on_grains_follows_the_cpu") else {
        return;
    };
    let order = ids(&w);
    let mut back = w.clone();
    let mut synced = w.clone();
    let mut cpu = w;
    cpu.run(2500).unwrap();
    dev.run(2500).unwrap();
    same_path(&cpu_rows(&cpu, &order), &dev.state().unwrap());
    let (dx, dq, dv) = body_diff(&cpu, &dev);
    assert!(
        dx < 1e-12 && dq < 1e-12 && dv < 1e-9,
        "the body: centre {dx:.2e} m, orientation {dq:.2e}, velocity {dv:.2e} m/s"
    );
    // the device's contact count and load on the body, as the coupling and the probes read them
    dev.sync_motion(&mut synced).unwrap();
    let id = levee::physics::clump::ClumpId(0);
    assert!(
        cpu.body_contacts() >= 3,
        "the box must rest on grains: {} contacts",
        cpu.body_contacts()
    );
    assert_eq!(synced.body_contacts(), cpu.body_contacts());
    let (fc, tc) = cpu.body_contact_load(id);
    let (fd, td) = synced.body_contact_load(id);
    // as the positions agree: 1e-12 m in one of its 1e5 N/m springs is 1e-7 N, at a lever
    // of the box's 12 mm half length 1.2e-9 N m
    assert!(
        (fc - fd).norm() < 1e-7 && (tc - td).norm() < 1.2e-9,
        "load on the body: CPU {fc:?} {tc:?}, device {fd:?} {td:?}"
    );
    assert!(
        fc.z > 0.0,
        "the grains carry the box: {fc:?} N (its weight {:.3} N)",
        cpu.clumps[0].mass * 9.81
    );
    dev.download(&mut back).unwrap();
    assert_eq!(back.body_contacts(), cpu.body_contacts());
    back.run(1).unwrap();
    dev.run(1).unwrap();
    same_path(&cpu_rows(&back, &order), &dev.state().unwrap());
    let (dx, _, dv) = body_diff(&back, &dev);
    assert!(
        dx < 1e-12 && dv < 1e-12,
        "after the hand-over: the body's centre {dx:.2e} m, velocity {dv:.2e} m/s"
    );
}

#[test]
fn gpu_a_scaled_sphere_falls_with_its_own_weight() {
    // a sphere integrated with eight times its mass falls at an eighth of g on the device, as
    // on the CPU (tests/inertia.rs), and the device's kinetic energy is the sphere's own
    let r = 1e-3;
    let m = mass(r);
    let g = 9.81;
    let mut s = SphereSpec::new([0.0; 3], r, RHO);
    s.angvel = [0.0, 3.0, 0.0];
    let mut b = WorldBuilder::new(
        params(Some(1e-5), [0.0, 0.0, -g], 1.0),
        ContactTable::single(frictional(0.5, 0.5)),
    );
    b.set_inertia_floor(8.0 * m);
    b.add_sphere(s);
    let w = b.build().unwrap();
    assert_eq!(w.inertia_scaled().0, 1);
    let Some(mut dev) = on_device(&w, "gpu_a_scaled_sphere_falls_with_its_own_weight") else {
        return;
    };
    dev.run(1000).unwrap();
    let st = dev.state().unwrap();
    let v = st.vel[0][2];
    assert!(
        (v - -g / 8.0 * dev.time()).abs() < 1e-12 * g * dev.time(),
        "v {v} m/s after {} s",
        dev.time()
    );
    let (tr, rot) = dev.kinetic_energy(&st);
    let spin = 0.5 * 0.4 * m * r * r * 9.0;
    assert!(
        (tr - 0.5 * m * v * v).abs() < 1e-12 * tr,
        "{tr} J against {}",
        0.5 * m * v * v
    );
    assert!((rot - spin).abs() < 1e-12 * spin, "{rot} J against {spin}");
}

#[test]
fn gpu_a_scaled_bed_follows_the_cpu() {
    // the settle benchmark's 600 grains, lowered onto the floor, with those under the median
    // size integrated with a median grain's mass, at 2e-5 s: the first 400 steps agree
    // with the CPU's to rounding, and after 6000 on the device (the lattice collapsing) the
    // state handed back to the CPU steps as the device's does, with the same kinetic energy
    // (own masses)
    let init = generate_init(600, 7);
    let bench = settle_world(&init, 9.81, 1e-6, 2e-4).unwrap();
    let mut p = bench.params().clone();
    p.dt = Some(2e-5);
    let mut radii: Vec<f64> = init.spheres.iter().map(|s| 0.5 * s.diameter).collect();
    radii.sort_by(f64::total_cmp);
    let mut b = WorldBuilder::new(
        p,
        ContactTable::single(levee::tools::bench::settle_contact()),
    );
    b.set_inertia_floor(mass(radii[radii.len() / 2]));
    // the lattice lowered onto the floor, so that the grains meet from the first steps
    let drop = init
        .spheres
        .iter()
        .map(|s| s.pos[2] - 0.5 * s.diameter)
        .fold(f64::INFINITY, f64::min);
    for s in &init.spheres {
        let p = [s.pos[0], s.pos[1], s.pos[2] - drop + 1e-6];
        b.add_sphere(SphereSpec::new(p, 0.5 * s.diameter, RHO));
    }
    for wall in bench.walls() {
        b.add_wall(*wall);
    }
    let w = b.build().unwrap();
    assert!(w.inertia_scaled().0 >= 250, "{:?}", w.inertia_scaled());
    let mut later = w.clone();
    let Some((c, d)) = both(w, 400, "gpu_a_scaled_bed_follows_the_cpu") else {
        return;
    };
    same_path(&c, &d);
    let order = ids(&later);
    let mut dev = GpuWorld::new(&later).unwrap();
    dev.run(6000).unwrap();
    dev.download(&mut later).unwrap();
    let s = dev.state().unwrap();
    assert!(
        s.touching_pairs > 200,
        "{} pairs: the bed lands",
        s.touching_pairs
    );
    let (tr, rot) = dev.kinetic_energy(&s);
    assert!(
        (later.kinetic_energy() - (tr + rot)).abs() < 1e-12 * (tr + rot),
        "CPU {} J, device {} J",
        later.kinetic_energy(),
        tr + rot
    );
    later.run(1).unwrap();
    dev.run(1).unwrap();
    same_path(&cpu_rows(&later, &order), &dev.state().unwrap());
}

/// A world of one clump of `spheres` (world-frame centres, radii) with velocity and spin, and
/// free `grains`, under gravity `g`, over `walls`, with a step of 1e-5 s.
fn clump_scene(
    spheres: &[([f64; 3], f64)],
    planar: Option<usize>,
    vel: [f64; 3],
    angvel: [f64; 3],
    grains: &[SphereSpec],
    g: [f64; 3],
    walls: &[Wall],
) -> World {
    let mut b = WorldBuilder::new(
        params(Some(1e-5), g, 0.1),
        ContactTable::single(frictional(0.5, 0.5)),
    );
    for s in grains {
        b.add_sphere(*s);
    }
    b.add_clump(levee::physics::world::ClumpSpec {
        spheres: spheres
            .iter()
            .map(|&(p, r)| levee::physics::clump::MemberSphere {
                pos: nalgebra::Vector3::from(p),
                radius: r,
            })
            .collect(),
        density: RHO,
        material: MaterialId(0),
        vel,
        angvel,
        planar,
    });
    for w in walls {
        b.add_wall(*w);
    }
    b.build().unwrap()
}

#[test]
fn gpu_a_tumbling_clump_follows_the_cpu_and_keeps_its_momentum() {
    // four unequal spheres without a symmetry axis, spinning about a non-principal axis with
    // no load: on the device the body tumbles as on the CPU (centre, orientation and angular
    // momentum to rounding after 5000 steps) and its world angular momentum stays put to 1e-9
    let members = [
        ([0.0, 0.0, 0.0], 3e-3),
        ([6e-3, 1e-3, 0.0], 2e-3),
        ([1e-3, 5e-3, 2e-3], 2.5e-3),
        ([-2e-3, 1e-3, 7e-3], 1.5e-3),
    ];
    let w = clump_scene(
        &members,
        None,
        [0.01, 0.0, 0.0],
        [20.0, 7.0, -13.0],
        &[],
        [0.0; 3],
        &[],
    );
    let Some(mut g) = on_device(
        &w,
        "gpu_a_tumbling_clump_follows_the_cpu_and_keeps_its_momentum",
    ) else {
        return;
    };
    let c0 = w.clumps[0].angular_momentum();
    let mut cpu = w;
    cpu.run(5000).unwrap();
    g.run(5000).unwrap();
    let d = g.clumps().unwrap()[0];
    let c = &cpu.clumps[0];
    let q = c.orientation.coords;
    let dq = (0..4)
        .map(|k| (q[k] - d.orientation[k]).abs())
        .fold(0.0, f64::max);
    let dx = (0..3)
        .map(|k| (c.pos[k] - d.pos[k]).abs())
        .fold(0.0, f64::max);
    let dl = (0..3)
        .map(|k| (c.ang_mom_body[k] - d.ang_mom_body[k]).abs())
        .fold(0.0, f64::max);
    let l = c.ang_mom_body.norm();
    assert!(
        dq < 1e-10 && dx < 1e-12 && dl < 1e-9 * l,
        "orientation {dq:.2e}, centre {dx:.2e} m, momentum {dl:.2e} of {l:.2e}"
    );
    // the world frame's angular momentum: q L_b q*, the same at the start and the end
    let world_l = |q: [f64; 4], lb: [f64; 3]| {
        let u = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[3], q[0], q[1], q[2],
        ));
        u.transform_vector(&nalgebra::Vector3::from(lb))
    };
    let l1 = world_l(d.orientation, d.ang_mom_body);
    assert!((l1 - c0).norm() < 1e-9 * c0.norm(), "{l1:?} against {c0:?}");
    // it did tumble: the orientation moved far from the start
    assert!(d.orientation[3].abs() < 0.99, "{:?}", d.orientation);
}

#[test]
fn gpu_a_clump_landing_among_grains_follows_the_cpu() {
    // a dumbbell thrown with spin onto a frictional floor beside three grains, one of which it
    // hits: the members' contacts with the grain and the floor reduce to the body as on the
    // CPU, and the grains and the body agree with the CPU's to rounding after 2500 steps (the
    // bouncing body is chaotic: the difference, 1e-19 m at the start, grows about tenfold a
    // bounce, to 1e-8 m by 6000 steps, smoothly, with the same contacts at every step)
    let members = [
        ([-0.003, 0.0, 0.006], 0.0025),
        ([0.003, 0.0, 0.006], 0.0025),
    ];
    let grains: Vec<SphereSpec> = [0.009, 0.0135, -0.009]
        .iter()
        .map(|&x| SphereSpec::new([x, 0.0, 0.002], 0.002, RHO))
        .collect();
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let w = clump_scene(
        &members,
        None,
        [0.2, 0.0, -0.1],
        [0.0, 30.0, 10.0],
        &grains,
        [0.0, 0.0, -9.81],
        &[floor],
    );
    let Some(mut dev) = on_device(&w, "gpu_a_clump_landing_among_grains_follows_the_cpu") else {
        return;
    };
    let order = ids(&w);
    let mut back = w.clone();
    let mut cpu = w;
    cpu.run(2500).unwrap();
    dev.run(2500).unwrap();
    let g = dev.state().unwrap();
    same_path(&cpu_rows(&cpu, &order), &g);
    let d = dev.clumps().unwrap()[0];
    let cl = &cpu.clumps[0];
    let dx = (0..3)
        .map(|k| (cl.pos[k] - d.pos[k]).abs())
        .fold(0.0, f64::max);
    assert!(dx < 1e-12, "the body's centre {dx:.2e} m from the CPU's");
    // handed back to a CPU world, the body and the grains go on as on the device
    dev.download(&mut back).unwrap();
    back.run(1).unwrap();
    dev.run(1).unwrap();
    same_path(&cpu_rows(&back, &order), &dev.state().unwrap());
    let dc = dev.clumps().unwrap()[0];
    let dv = (0..3)
        .map(|k| (back.clumps[0].vel[k] - dc.vel[k]).abs())
        .fold(0.0, f64::max);
    assert!(
        dv < 1e-12,
        "the body's velocity after the hand-over {dv:.2e} m/s from the device's"
    );
    // the grain in its way was knocked along (it started at x = 9 mm, at rest)
    let hit = order.iter().position(|&id| id == 0).unwrap();
    assert!(g.pos[hit][0] > 0.0095, "{:?}", g.pos[hit]);
}

#[test]
fn gpu_a_planar_clump_stays_in_its_plane_as_on_the_cpu() {
    // a dumbbell held to the x-z plane (a structure across a periodic strip), thrown with a
    // velocity and a spin out of the plane onto a floor: on the device as on the CPU it moves
    // in x and z only and turns about y only, and ends where the CPU's does
    let members = [
        ([-0.003, 0.0, 0.006], 0.0025),
        ([0.003, 0.0, 0.006], 0.0025),
    ];
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let w = clump_scene(
        &members,
        Some(1),
        [0.1, 0.3, -0.1],
        [5.0, 20.0, 8.0],
        &[],
        [0.0, 0.0, -9.81],
        &[floor],
    );
    let Some(mut dev) = on_device(&w, "gpu_a_planar_clump_stays_in_its_plane_as_on_the_cpu") else {
        return;
    };
    let y0 = w.clumps[0].pos[1];
    let mut cpu = w;
    cpu.run(2000).unwrap();
    dev.run(2000).unwrap();
    let d = dev.clumps().unwrap()[0];
    let c = &cpu.clumps[0];
    assert_eq!(d.vel[1], 0.0);
    assert_eq!(d.pos[1], y0);
    let u = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        d.orientation[3],
        d.orientation[0],
        d.orientation[1],
        d.orientation[2],
    ));
    let w_body = nalgebra::Vector3::from(d.ang_mom_body).component_div(&c.inertia);
    let w_world = u.transform_vector(&w_body);
    assert!(
        w_world.x.abs() < 1e-12 && w_world.z.abs() < 1e-12 && w_world.y.abs() > 1.0,
        "{w_world:?}"
    );
    let dx = (0..3)
        .map(|k| (c.pos[k] - d.pos[k]).abs())
        .fold(0.0, f64::max);
    assert!(dx < 1e-12, "centre {dx:.2e} m from the CPU's");
}

#[test]
fn gpu_bench_without_an_adapter_names_the_reason() {
    // no Vulkan driver to be found: `--backend gpu` fails with the reason, never falls back to
    // the CPU engine
    let out = crate::common::levee()
        .args([
            "bench",
            "dem",
            "--backend",
            "gpu",
            "--particles",
            "50",
            "--steps",
            "5",
        ])
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("no usable GPU adapter"), "{err}");
    assert!(String::from_utf8_lossy(&out.stdout).trim().is_empty());
}

#[test]
fn levee_run_takes_the_backend_the_scenario_asks_for() {
    // a scenario that asks for the GPU (dem.backend) runs on it without --backend: with no
    // Vulkan driver the run fails naming the reason, never on the CPU; --backend cpu against
    // the scenario's ask is refused before anything runs
    let root = std::env::temp_dir().join(format!("levee-gpu-ask-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let tiny = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let mut doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&tiny).unwrap()).unwrap();
    doc["dem"]["backend"] = "gpu".into();
    let input = root.join("asks-gpu.json");
    std::fs::write(&input, doc.to_string()).unwrap();
    let run = |extra: &[&str]| {
        let out = crate::common::levee()
            .args(["run", input.to_str().unwrap(), "--threads", "1", "--out"])
            .arg(root.join("out"))
            .args(extra)
            .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
            .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let err = run(&[]);
    assert!(err.contains("no usable GPU adapter"), "{err}");
    let err = run(&["--backend", "cpu"]);
    assert!(
        err.contains("asks for the gpu backend (/dem/backend)") && err.contains("--backend"),
        "{err}"
    );
    assert!(
        !root.join("out").join("summary.json").exists(),
        "nothing ran"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn gpu_hands_its_state_back_to_the_cpu_with_every_contact() {
    // 1000 grains settle on the device, then the state goes back to the CPU world (positions,
    // velocities, loads and every tangential spring, by particle id): one more step on each
    // engine agrees to rounding (a spring lost in the hand-over would change a grain's
    // velocity by about μ g dt = 1e-4 m/s), and the CPU world's contact count is the device's
    let mut w = settle_world(&generate_init(1000, 7), 9.81, 2e-5, 1e-3).unwrap();
    let Some(mut g) = on_device(&w, "gpu_hands_its_state_back_to_the_cpu_with_every_contact")
    else {
        return;
    };
    g.run(6000).unwrap();
    g.download(&mut w).unwrap();
    let s = g.state().unwrap();
    assert_eq!(w.steps(), g.steps());
    assert_eq!(w.touching_pairs(), s.touching_pairs);
    assert!(
        s.touching_pairs > 300,
        "{} touching pairs: the bed is landing",
        s.touching_pairs
    );
    let order: Vec<u32> = {
        // the device's rows are the world's storage order at the upload
        let w0 = settle_world(&generate_init(1000, 7), 9.81, 2e-5, 1e-3).unwrap();
        ids(&w0)
    };
    w.run(1).unwrap();
    g.run(1).unwrap();
    let c = cpu_rows(&w, &order);
    let d = g.state().unwrap();
    let (dx, dv) = (max_diff(&c.pos, &d.pos), max_diff(&c.vel, &d.vel));
    assert!(
        dx < 1e-12 && dv < 1e-9,
        "after the hand-over: position {dx:.2e} m, velocity {dv:.2e} m/s"
    );
    assert_eq!(w.touching_pairs(), d.touching_pairs);
}

/// The `/log` lines of a run's trajectory.
pub(crate) fn log_lines(run: &std::path::Path) -> Vec<String> {
    let bytes = std::fs::read(run.join("trajectory.mcap")).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == "/log")
        .map(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            v["message"].as_str().unwrap().to_string()
        })
        .collect()
}

#[test]
fn gpu_settles_the_tiny_levee_in_a_run_like_the_cpu() {
    // `levee run --backend gpu`: every stage on the device (the log says so; the coupled
    // ones with the fluid on the CPU, and their hand-over logged), the run complete; the
    // packing the dry stages leave (porosity, contacts per grain) within the CPU engine's
    // spread over three seeds, widened by 0.03 and 0.3. The coupled steps themselves are
    // checked against the CPU's in `gpu_coupled_steps_follow_the_cpu`
    let test = "gpu_settles_the_tiny_levee_in_a_run_like_the_cpu";
    if !has_adapter(test) {
        return;
    }
    let root = std::env::temp_dir().join(format!("levee-gpu-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let tiny = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let run = |backend: &str, seed: u64| -> serde_json::Value {
        let mut doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&tiny).unwrap()).unwrap();
        doc["seed"] = seed.into();
        // a shorter seepage and rise: on lavapipe each fluid step's hand-over costs a
        // millisecond or so
        doc["stages"]["seepage_time_s"] = 0.2.into();
        doc["water_levels"]["upstream"]["max_m"] = 0.8.into();
        let input = root.join(format!("tiny-{seed}.json"));
        std::fs::write(&input, doc.to_string()).unwrap();
        let out = root.join(format!("{backend}-{seed}"));
        let st = crate::common::levee()
            .args([
                "run",
                input.to_str().unwrap(),
                "--threads",
                "1",
                "--backend",
                backend,
                "--out",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        if backend == "gpu" {
            let log = log_lines(&out);
            for stage in [
                "settle_1g",
                "settle_ng",
                "place_structure",
                "seepage",
                "rise",
            ] {
                assert!(
                    log.iter()
                        .any(|l| l.starts_with(&format!("stage {stage}: on the GPU"))),
                    "{log:?}"
                );
            }
            for stage in ["seepage", "rise"] {
                assert!(
                    log.iter()
                        .any(|l| l.starts_with(&format!("stage {stage}: "))
                            && l.contains("fluid steps with the grains on the GPU")),
                    "{log:?}"
                );
            }
        }
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(s["completed"], true);
        s["packing"].clone()
    };
    let g = run("gpu", 1);
    let cpu: Vec<serde_json::Value> = (1..=3).map(|seed| run("cpu", seed)).collect();
    for (field, pad) in [("porosity", 0.03), ("coordination", 0.3)] {
        let v: Vec<f64> = cpu.iter().map(|p| p[field].as_f64().unwrap()).collect();
        let (lo, hi) = (
            v.iter().cloned().fold(f64::INFINITY, f64::min),
            v.iter().cloned().fold(0.0, f64::max),
        );
        let x = g[field].as_f64().unwrap();
        assert!(
            x > lo - pad && x < hi + pad,
            "{field}: device {x}, CPU seeds {v:?}"
        );
    }
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_device_settled_deposit_has_a_key_of_its_own() {
    // a deposit settled on a device is the CPU's in its statistics, not its bits: its key
    // names the device, and the CPU engine's key is unchanged by the field
    let path = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let s = levee::scenario::Scenario::parse(
        std::fs::read_to_string(path).unwrap().as_bytes(),
        &levee::scenario::Limits::default(),
    )
    .unwrap();
    let cpu = levee::run::deposit::key(&s).unwrap();
    assert_eq!(levee::run::deposit::key_on(&s, None).unwrap(), cpu);
    let a = levee::run::deposit::key_on(&s, Some("gpu llvmpipe Mesa 22.3.6")).unwrap();
    let b = levee::run::deposit::key_on(&s, Some("gpu NVIDIA H100 580.1")).unwrap();
    assert!(a != cpu && b != cpu && a != b, "{cpu} {a} {b}");
}

#[test]
fn gpu_list_overflow_is_an_error_and_a_larger_list_runs() {
    // one 10 mm sphere that 300 of 1 mm close in on from 2 mm away: more neighbours than the
    // capped estimate of 256 slots. The device says so (never a contact silently lost), and a
    // world made again with room for them runs
    let (big, small) = (0.01, 0.001);
    let mut spheres = vec![SphereSpec::new([0.0; 3], big, RHO)];
    let n = 300;
    let rr = big + small + 2e-3;
    for k in 0..n {
        // a Fibonacci lattice on the sphere of radius rr
        let z = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
        let phi = k as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let s = (1.0 - z * z).sqrt();
        let u = [s * phi.cos(), s * phi.sin(), z];
        let mut b = SphereSpec::new([rr * u[0], rr * u[1], rr * u[2]], small, RHO);
        b.vel = [-u[0], -u[1], -u[2]];
        spheres.push(b);
    }
    let mut p = params(Some(1e-6), [0.0; 3], 0.1);
    p.skin = Some(2e-4);
    let w = world(p, frictional(0.5, 0.5), &spheres, &[]);
    let Some(mut g) = on_device(&w, "gpu_list_overflow_is_an_error_and_a_larger_list_runs") else {
        return;
    };
    assert_eq!(g.capacity(), 256);
    let found = match g.run(3000) {
        Err(GpuError::ListOverflow { found, capacity }) => {
            assert_eq!(capacity, 256);
            found
        }
        other => panic!("expected a list overflow, got {:?}", other.map(|_| ())),
    };
    assert!(found >= n as u32, "{found} neighbours of the big sphere");
    let mut g = GpuWorld::with_capacity(&w, found).unwrap();
    // the ring meets the sphere at 2 ms (2000 steps) and touches it for about 33 steps
    g.run(2015).unwrap();
    assert_eq!(g.capacity(), found);
    let t = g.state().unwrap().touching_pairs;
    assert!(t >= n, "{t} touching pairs: the whole ring on the sphere");
}

/// The largest difference in position (m) and velocity (m/s) of any particle between two
/// coupled worlds, by particle id.
fn coupled_diff(
    a: &levee::physics::coupling::CoupledWorld,
    b: &levee::physics::coupling::CoupledWorld,
) -> (f64, f64) {
    use levee::physics::dem::particles::ParticleId;
    let (mut dx, mut dv) = (0.0f64, 0.0f64);
    for i in 0..a.dem.particles.len() {
        let id = ParticleId(i as u32);
        let (pa, pb) = (a.dem.particles.position(id), b.dem.particles.position(id));
        let (va, vb) = (a.dem.particles.velocity(id), b.dem.particles.velocity(id));
        for k in 0..3 {
            dx = dx.max((pa[k] - pb[k]).abs());
            dv = dv.max((va[k] - vb[k]).abs());
        }
    }
    (dx, dv)
}

#[test]
fn gpu_coupled_steps_follow_the_cpu() {
    // the coupled stages with the grains on the device (the fluid on the CPU, the particles'
    // forces down and their motion up at every fluid step) follow the CPU engine's coupled
    // steps: one sphere settling in a viscous fluid to its terminal velocity (1,200 DEM steps,
    // Di Felice drag) and a loose bed of 3,000 grains falling into water (400 DEM steps), to
    // 1e-12 m and 1e-9 m/s, with the same pressure field to 1e-9 of its range; the step's
    // time goes to the DEM's counter. A hand-over that dropped the fluid's forces leaves the
    // sphere falling freely: 0.04 m/s off the CPU's by the end
    use levee::physics::coupling::drag::DragLaw;
    use levee::physics::fluid::{Face, FluidParams, Patch};
    let test = "gpu_coupled_steps_follow_the_cpu";
    let d = 4e-3;
    let h = 0.04;
    let mut sp = SphereSpec::new([1.5 * h, 1.5 * h, 5.5 * h], 0.5 * d, 2650.0);
    sp.rotation_locked = true;
    let fluid = FluidParams {
        viscosity: 0.1,
        drag: DragLaw::DiFelice,
        ..FluidParams::default()
    };
    let hi = [3.0 * h, 3.0 * h, 6.0 * h];
    let mut cpu = crate::fluid::coupled(&[sp], hi, [3, 3, 6], fluid, vec![], 10);
    let mut dev_w = cpu.clone();
    let Some(mut g) = on_device(&dev_w.dem, test) else {
        return;
    };
    for _ in 0..120 {
        cpu.step().unwrap();
        g.coupled_step(&mut dev_w).unwrap();
    }
    let (dx, dv) = coupled_diff(&cpu, &dev_w);
    let v = cpu
        .dem
        .particles
        .velocity(levee::physics::dem::particles::ParticleId(0))[2];
    assert!(v < -0.01, "the sphere sinks ({v} m/s)");
    assert!(dx < 1e-12 && dv < 1e-9, "sphere: {dx:.2e} m, {dv:.2e} m/s");
    assert!((dev_w.time() - cpu.time()).abs() < 1e-12);
    assert!(dev_w.counters.dem_time > std::time::Duration::ZERO);

    let d = 3e-3;
    let spheres = crate::fluid::loose_bed(d);
    let fluid = FluidParams {
        viscosity: 0.01,
        ..FluidParams::default()
    };
    let hi = [12.0 * d, 12.0 * d, 48.0 * d];
    let mut cpu = crate::fluid::coupled(
        &spheres,
        hi,
        [3, 3, 8],
        fluid,
        vec![Patch::whole(Face::ZMax, 0)],
        10,
    );
    cpu.fluid.set_level(0, 0.2);
    let mut dev_w = cpu.clone();
    let mut g = on_device(&dev_w.dem, test).unwrap();
    for _ in 0..40 {
        cpu.step().unwrap();
        g.coupled_step(&mut dev_w).unwrap();
    }
    let (dx, dv) = coupled_diff(&cpu, &dev_w);
    assert!(cpu.dem.kinetic_energy() > 0.0, "the grains move");
    assert!(dx < 1e-12 && dv < 1e-9, "bed: {dx:.2e} m, {dv:.2e} m/s");
    let range = cpu
        .fluid
        .pressure
        .iter()
        .fold(0.0f64, |m, p| m.max(p.abs()));
    let dp = cpu
        .fluid
        .pressure
        .iter()
        .zip(&dev_w.fluid.pressure)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(dp < 1e-9 * range, "pressure {dp:.2e} of {range:.2e} Pa");
    assert_eq!(dev_w.dem.touching_pairs(), cpu.dem.touching_pairs());
}

#[test]
fn gpu_runs_the_tiny_levee_with_a_box_structure() {
    // the tiny levee with its structure a box, every stage on the device (the log says so),
    // the coupled ones with the cells' exchange (the averaging and the forces on the device,
    // the grains read back at the probes): the run completes, no grain's centre is inside the
    // box at the end, it seats between its placement and the ground (the device's contacts
    // against the CPU's are `gpu_a_box_dropped_on_grains_follows_the_cpu`, the exchange's
    // steps against the CPU's `gpu_the_cells_exchange_follows_the_cpu`)
    let test = "gpu_runs_the_tiny_levee_with_a_box_structure";
    if !has_adapter(test) {
        return;
    }
    let tiny = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let mut doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&tiny).unwrap()).unwrap();
    doc["structures"][0]["representation"] = "box".into();
    doc["stages"]["seepage_time_s"] = 0.2.into();
    doc["water_levels"]["upstream"]["max_m"] = 0.8.into();
    let s = levee::scenario::Scenario::parse(
        doc.to_string().as_bytes(),
        &levee::scenario::Limits::default(),
    )
    .unwrap();
    let root = std::env::temp_dir().join(format!("levee-gpu-box-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let opts = levee::run::RunOptions {
        backend: levee::gpu::Backend::Gpu,
        exchange: levee::gpu::Exchange::Cells,
        threads: 1,
        ..Default::default()
    };
    let a = levee::run::run(&s, &root.join("a"), &opts, &mut |_| {}).unwrap();
    assert!(a.completed);
    assert_eq!(a.grains_inside_structures, Some(0));
    let p = &a.placement[0];
    assert!(p.base_seated_m < p.base_placed_m, "{p:?}");
    assert!(p.base_seated_m > p.ground_level_m - 0.008, "{p:?}");
    let log = log_lines(&root.join("a"));
    for stage in [
        "settle_1g",
        "settle_ng",
        "place_structure",
        "seepage",
        "rise",
    ] {
        assert!(
            log.iter()
                .any(|l| l.starts_with(&format!("stage {stage}: on the GPU"))),
            "{stage}: {log:?}"
        );
    }
    for stage in ["seepage", "rise"] {
        assert!(
            log.iter()
                .any(|l| l.starts_with(&format!("stage {stage}: on the GPU"))
                    && l.contains("the cells' sums back")),
            "{stage}: {log:?}"
        );
    }
    // the probes read the grains as the device has them: grains left as they were handed to
    // the stage would give one kinetic energy at every sample
    let probes = std::fs::read_to_string(root.join("a").join("probes.csv")).unwrap();
    let ke_col = probes
        .lines()
        .next()
        .unwrap()
        .split(',')
        .position(|c| c == "kinetic_energy_j")
        .unwrap();
    let mut ke: Vec<&str> = probes
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(ke_col).unwrap())
        .collect();
    let rows = ke.len();
    ke.sort();
    ke.dedup();
    assert!(rows >= 5 && ke.len() == rows, "{probes}");
    std::fs::remove_dir_all(&root).ok();
}

/// A coupled scene for the cells' exchange: the loose bed of 3,000 grains (those under the
/// median size inertia-scaled to a median grain's mass), a clump of eight spheres over it, a
/// grid that stops under the bed's top (the top rows in the free water over it), and two
/// top-face patches at different levels, one under some of the grains outside the grid.
fn cells_scene() -> levee::physics::coupling::CoupledWorld {
    use levee::physics::fluid::{Fluid, FluidGrid, FluidParams, Patch};
    let d = 3e-3;
    let spheres = crate::fluid::loose_bed(d);
    let hi = [12.0 * d, 12.0 * d, 60.0 * d];
    let p = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -9.81],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi,
            periodic: [false; 3],
        },
    };
    let mut b = WorldBuilder::new(p, ContactTable::single(frictional(0.5, 0.5)));
    let mut radii: Vec<f64> = spheres.iter().map(|s| s.radius).collect();
    radii.sort_by(f64::total_cmp);
    b.set_inertia_floor(mass(radii[radii.len() / 2]));
    for s in &spheres {
        b.add_sphere(*s);
    }
    let members = (0..8)
        .map(|m| levee::physics::clump::MemberSphere {
            pos: nalgebra::Vector3::new(
                (4.5 + (m % 4) as f64) * d,
                (5.5 + (m / 4) as f64) * d,
                40.0 * d,
            ),
            radius: 0.5 * d,
        })
        .collect();
    b.add_clump(levee::physics::world::ClumpSpec {
        spheres: members,
        density: 2000.0,
        material: MaterialId(0),
        vel: [0.0, 0.0, -0.1],
        angvel: [0.0; 3],
        planar: None,
    });
    let dem = b.build().unwrap();
    let grid = FluidGrid::over([0.0; 3], [hi[0], hi[1], 30.0 * d], [3, 3, 6]);
    let fluid = FluidParams {
        viscosity: 0.01,
        ..FluidParams::default()
    };
    let patches = vec![
        Patch::top_x(0.0, 6.0 * d, 0),
        Patch::top_x(6.0 * d, 12.0 * d, 1),
    ];
    let mut f = Fluid::new(grid, fluid, 9.81, patches).unwrap();
    f.set_level(0, 33.0 * d);
    f.set_level(1, 0.2);
    levee::physics::coupling::CoupledWorld::new(dem, f, 10).unwrap()
}

#[test]
fn gpu_the_cells_exchange_follows_the_cpu() {
    // the averaging and the fluid's forces on the device (`Exchange::Cells`): the device's
    // sums per cell are the CPU's to 1e-12 of the largest (clump members left out, grains
    // above the grid too); 40 coupled steps (400 DEM steps) with the cells' fields crossing
    // follow the CPU's coupled steps, grains to 1e-12 m and 1e-9 m/s, the clump to 1e-12 m,
    // the pressure to 1e-9 of its range, over grains in the free water above the grid under
    // one patch's level and over another's, and inertia-scaled grains. The clock follows the
    // device at every step, the grains only when synced. Forces left out would put the bed
    // 1e-2 m/s off the CPU's
    use levee::physics::dem::particles::ParticleId;
    let test = "gpu_the_cells_exchange_follows_the_cpu";
    let mut cpu = cells_scene();
    let mut dev_w = cpu.clone();
    let Some(mut g) = on_device(&dev_w.dem, test) else {
        return;
    };
    let top = 30.0 * 3e-3;
    let above: Vec<[f64; 3]> = (0..cpu.dem.particles.len())
        .map(|i| cpu.dem.particles.position(ParticleId(i as u32)))
        .filter(|p| p[2] > top)
        .collect();
    let wet = above
        .iter()
        .filter(|p| p[0] < 6.0 * 3e-3 && p[2] < 33.0 * 3e-3)
        .count();
    let dry = above
        .iter()
        .filter(|p| p[0] < 6.0 * 3e-3 && p[2] > 33.0 * 3e-3)
        .count();
    assert!(
        wet > 20 && dry > 20,
        "{wet} wet and {dry} dry grains above the grid"
    );
    assert!(cpu.dem.inertia_scaled().0 > 1000);

    let (c, d) = (cpu.cell_sums(), g.cell_sums(&dev_w).unwrap());
    let big = c.solid.iter().cloned().fold(0.0, f64::max);
    assert!(big > 0.0);
    for k in 0..c.solid.len() {
        assert!((c.solid[k] - d.solid[k]).abs() <= 1e-12 * big, "cell {k}");
        assert!((c.d3[k] - d.d3[k]).abs() <= 1e-12 * c.d3[k].abs().max(1e-30));
        assert!((c.d2[k] - d.d2[k]).abs() <= 1e-12 * c.d2[k].abs().max(1e-30));
        for a in 0..3 {
            assert!((c.momentum[k][a] - d.momentum[k][a]).abs() <= 1e-12 * big);
        }
    }

    let clump0 = cpu.dem.clumps[0].pos;
    for _ in 0..40 {
        cpu.step().unwrap();
        g.coupled_step_cells(&mut dev_w).unwrap();
    }
    assert!((dev_w.time() - cpu.time()).abs() < 1e-12);
    assert_eq!(dev_w.dem.steps(), cpu.dem.steps());
    let (stale, _) = coupled_diff(&cpu, &dev_w);
    assert!(stale > 1e-6, "the grains stay on the device until synced");
    g.sync_motion(&mut dev_w.dem).unwrap();
    let (cc, dc) = (&cpu.dem.clumps[0], &dev_w.dem.clumps[0]);
    assert!(
        (cc.pos - dc.pos).norm() < 1e-12 && (cc.pos - clump0).norm() > 1e-5,
        "clump {:?} against {:?}",
        dc.pos,
        cc.pos
    );
    let (dx, dv) = coupled_diff(&cpu, &dev_w);
    assert!(cpu.dem.kinetic_energy() > 0.0, "the grains move");
    assert!(dx < 1e-12 && dv < 1e-9, "bed: {dx:.2e} m, {dv:.2e} m/s");
    let range = cpu
        .fluid
        .pressure
        .iter()
        .fold(0.0f64, |m, p| m.max(p.abs()));
    let dp = cpu
        .fluid
        .pressure
        .iter()
        .zip(&dev_w.fluid.pressure)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(dp < 1e-9 * range, "pressure {dp:.2e} of {range:.2e} Pa");
    // a fluid step moves 64 bytes a cell each way, three header words and two patches down
    // and the clump's words, against 136 bytes a grain (the 3,008 rows, the clump's members
    // included)
    assert_eq!(g.cells_handover_bytes(54, 2), 54 * 128 + 8 * (3 + 10) + 368);
    assert_eq!(g.handover_bytes(), 3008 * 136 + 368);
}
