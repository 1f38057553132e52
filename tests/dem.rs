//! DEM engine verification (DESIGN §5). Each test names its reference and asserts numbers with a
//! stated tolerance.

use levee::physics::PhysicsError;
use levee::physics::dem::contact::{
    ContactProps, Damping, NormalLaw, damping_ratio_for_restitution, restitution_linear,
};
use levee::physics::dem::particles::{MaterialId, ParticleId};
use levee::physics::dem::walls::Wall;
use levee::physics::params::{ContactTable, DemParams, Domain};
use levee::physics::world::{SphereSpec, World, WorldBuilder};
use levee::tools::bench::{generate_init, settle_world};
use rand_core::{Rng, SeedableRng};

use crate::common::{RHO, mass, params, rel, with_threads, world};

const R: f64 = 2.5e-3;

/// Head-on collision of two equal spheres at ±v0 with no gravity; returns the restitution
/// measured from the separation velocity once the contact has ended.
fn binary_collision(c: ContactProps, dt: Option<f64>) -> (f64, World) {
    let v0 = 0.1;
    let mut a = SphereSpec::new([-R - 1e-5, 0.0, 0.0], R, RHO);
    a.vel = [v0, 0.0, 0.0];
    let mut b = SphereSpec::new([R + 1e-5, 0.0, 0.0], R, RHO);
    b.vel = [-v0, 0.0, 0.0];
    let mut w = world(params(dt, [0.0; 3], 0.05), c, &[a, b], &[]);
    // run until well after the contact ends
    while w.time() < 1e-3 {
        w.step().unwrap();
    }
    let va = w.particles.velocity(ParticleId(0))[0];
    let vb = w.particles.velocity(ParticleId(1))[0];
    ((vb - va) / (2.0 * v0), w)
}

/// Linear spring-dashpot with constant damping (the benchmark's 1.2689553 N·s/m for 5 mm
/// spheres): the rebound must match the Schwager & Pöschel (2007) closed form for the damping
/// ratio ζ = c / (2√(m* k)) with the no-tension cut-off, within 1 %.
#[test]
fn restitution_of_binary_collision_matches_analytic_value() {
    let c = 1.268_955_3;
    let props = ContactProps::linear(
        1e5,
        1e5,
        0.0,
        Damping::Absolute {
            normal: c,
            tangential: 0.0,
        },
    );
    let m_eff = 0.5 * mass(R);
    let zeta = c / (2.0 * (m_eff * 1e5).sqrt());
    let expected = restitution_linear(zeta);
    // without the cut-off the textbook value exp(−πζ/√(1−ζ²)) is 0.5 for these numbers
    let textbook = (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
    assert!(
        (textbook - 0.5).abs() < 1e-3,
        "textbook restitution {textbook}"
    );
    assert!(expected > textbook, "the cut-off makes the rebound larger");
    let (e, _) = binary_collision(props, Some(2e-7));
    assert!(
        rel(e, expected) < 0.01,
        "restitution {e}, analytic {expected}"
    );

    // Asking for e = 0.5 directly gives 0.5 (the damping ratio is inverted for the cut-off).
    let props = ContactProps::linear(1e5, 1e5, 0.0, Damping::Restitution(0.5));
    let (e, _) = binary_collision(props, Some(2e-7));
    assert!(rel(e, 0.5) < 0.01, "restitution {e}, asked for 0.5");
    assert!(rel(restitution_linear(damping_ratio_for_restitution(0.3)), 0.3) < 1e-10);
}

/// Elastic Hertz collision: contact duration `t_c = 2.868 (m*² / (R* E*² v))^{1/5}` (Johnson,
/// *Contact Mechanics*, §11.4; v the approach speed) within 1 %, rebound speed within 0.1 %.
#[test]
fn hertz_collision_duration_matches_johnson() {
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
    let mut a = SphereSpec::new([-R, 0.0, 0.0], R, RHO);
    a.vel = [v0, 0.0, 0.0];
    let mut b = SphereSpec::new([R, 0.0, 0.0], R, RHO);
    b.vel = [-v0, 0.0, 0.0];
    let mut w = world(params(Some(5e-8), [0.0; 3], 0.05), props, &[a, b], &[]);
    let (mut start, mut end) = (None, None);
    while end.is_none() {
        w.step().unwrap();
        let t = w.touching_pairs();
        if t == 1 && start.is_none() {
            start = Some(w.time());
        }
        if t == 0 && start.is_some() {
            end = Some(w.time());
        }
    }
    let tc = end.unwrap() - start.unwrap();
    let NormalLaw::HertzMindlin { young_eff, .. } = law else {
        unreachable!()
    };
    let m_eff = 0.5 * mass(R);
    let r_eff = 0.5 * R;
    let expected = 2.868 * (m_eff * m_eff / (r_eff * young_eff * young_eff * 2.0 * v0)).powf(0.2);
    assert!(
        rel(tc, expected) < 0.01,
        "contact time {tc:.4e} s, Johnson {expected:.4e} s"
    );
    let vb = w.particles.velocity(ParticleId(1))[0];
    assert!(rel(vb, v0) < 1e-3, "rebound {vb} m/s");
}

/// A sphere against a wall with restitution 0.5 rebounds at half its speed (the wall is a
/// partner of infinite mass: m* = m), within 1 %.
#[test]
fn wall_restitution() {
    let props = ContactProps::linear(1e5, 1e5, 0.0, Damping::Restitution(0.5));
    let mut s = SphereSpec::new([0.0, 0.0, R + 1e-5], R, RHO);
    s.vel = [0.0, 0.0, -0.2];
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let mut w = world(params(Some(2e-7), [0.0; 3], 0.05), props, &[s], &[floor]);
    while w.time() < 1e-3 {
        w.step().unwrap();
    }
    let vz = w.particles.velocity(ParticleId(0))[2];
    assert!(rel(vz, 0.1) < 0.01, "rebound {vz} m/s, expected 0.1");
}

/// A sphere resting on a floor under gravity tilted by θ (an incline). Returns the velocity
/// along the slope at times t1 and t2 and the displacement along it at t2.
fn incline(tan_theta: f64, rotation_locked: bool, mu: f64) -> (f64, f64, f64, f64) {
    let g = 9.81;
    let th = tan_theta.atan();
    let gravity = [g * th.sin(), 0.0, -g * th.cos()];
    let kn = 1e5;
    let props = ContactProps::linear(
        kn,
        kn,
        mu,
        Damping::Ratio {
            normal: 0.3,
            tangential: 0.3,
        },
    );
    let m = mass(R);
    // start at the static overlap so the normal force needs no settling
    let z0 = R - m * g * th.cos() / kn;
    let mut s = SphereSpec::new([0.0, 0.0, z0], R, RHO);
    s.rotation_locked = rotation_locked;
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let mut w = world(params(None, gravity, 1.0), props, &[s], &[floor]);
    let (t1, t2) = (0.05, 0.15);
    while w.time() < t1 {
        w.step().unwrap();
    }
    let t1 = w.time();
    let v1 = w.particles.velocity(ParticleId(0))[0];
    while w.time() < t2 {
        w.step().unwrap();
    }
    let t2 = w.time();
    let v2 = w.particles.velocity(ParticleId(0))[0];
    let x2 = w.particles.position(ParticleId(0))[0];
    ((v2 - v1) / (t2 - t1), v2, x2, g)
}

/// Coulomb friction on an incline (a rotation-locked sphere behaves as a block): below
/// tan θ = μ it sticks (the tangential spring holds it after a creep of about m g sin θ / k_t);
/// above, it slides with a = g (sin θ − μ cos θ), within 1 %.
#[test]
fn incline_sticks_below_and_slides_above_friction_angle() {
    let mu = 0.5;
    let (_, v, x, _) = incline(0.45, true, mu);
    assert!(v.abs() < 1e-5, "sticking sphere still moves at {v} m/s");
    assert!(x.abs() < 1e-6, "sticking sphere crept {x} m");

    let tan = 0.7;
    let (a, _, _, g) = incline(tan, true, mu);
    let th = f64::atan(tan);
    let expected = g * (th.sin() - mu * th.cos());
    assert!(
        rel(a, expected) < 0.01,
        "sliding acceleration {a}, analytic {expected}"
    );
}

/// A free sphere on an incline below tan θ = 7μ/2 rolls without slipping, a = (5/7) g sin θ
/// (rigid-body mechanics of a uniform sphere), within 1 %.
#[test]
fn sphere_rolls_down_incline_at_five_sevenths_g_sin_theta() {
    let tan = 0.4;
    let (a, _, _, g) = incline(tan, false, 0.5);
    let expected = 5.0 / 7.0 * g * f64::atan(tan).sin();
    assert!(
        rel(a, expected) < 0.01,
        "rolling acceleration {a}, analytic {expected}"
    );
}

/// Rolling resistance (constant directional torque, μ_r R* F_n): a sphere rolling on a level
/// floor decelerates at (5/7) μ_r g, within 1 %.
#[test]
fn rolling_resistance_decelerates_at_five_sevenths_mu_r_g() {
    let mu_r = 0.05;
    let g = 9.81;
    let mut props = ContactProps::linear(
        1e5,
        1e5,
        0.5,
        Damping::Ratio {
            normal: 0.3,
            tangential: 0.3,
        },
    );
    props.rolling_friction = mu_r;
    let z0 = R - mass(R) * g / 1e5;
    let v0 = 0.5;
    let mut s = SphereSpec::new([0.0, 0.0, z0], R, RHO);
    s.vel = [v0, 0.0, 0.0];
    s.angvel = [0.0, v0 / R, 0.0];
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let mut w = world(params(None, [0.0, 0.0, -g], 1.0), props, &[s], &[floor]);
    while w.time() < 0.02 {
        w.step().unwrap();
    }
    let (t1, v1) = (w.time(), w.particles.velocity(ParticleId(0))[0]);
    while w.time() < 0.12 {
        w.step().unwrap();
    }
    let (t2, v2) = (w.time(), w.particles.velocity(ParticleId(0))[0]);
    let a = (v2 - v1) / (t2 - t1);
    let expected = -5.0 / 7.0 * mu_r * g;
    assert!(
        rel(a, expected) < 0.01,
        "deceleration {a}, analytic {expected}"
    );
}

/// External forces are given by particle id and must follow their particles through the
/// re-sorts of the neighbour rebuilds. Sheets of spheres slide past each other along x (the
/// sort's slowest axis), odd sheets against even ones, so the storage order changes at the
/// rebuilds; no two spheres ever touch and there is no gravity, and each sphere has its own
/// constant force `F = m a`.
/// A force set between steps first acts in the next step's second half kick (the first half
/// uses the load stored at the end of the last step, here without it), so after n steps of
/// dt (t = n dt) velocity Verlet gives exactly `v0 + a (t - dt/2)` and
/// `x0 + v0 t + a t (t - dt) / 2`: checked to 1e-12 m/s and 1e-12 m (rounding only). A force
/// applied to the wrong sphere after a re-sort would be off by up to 2 m/s² × 0.02 s.
#[test]
fn particle_forces_follow_their_particles_through_resorts() {
    let props = ContactProps::linear(
        1e5,
        1e5,
        0.5,
        Damping::Absolute {
            normal: 0.0,
            tangential: 0.0,
        },
    );
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
    let mut u = move || 2.0 * ((rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64) - 1.0;
    let s = 4.0 * R;
    let (mut spheres, mut accel) = (Vec::new(), Vec::new());
    for j in 0..6 {
        for k in 0..3 {
            for i in 0..5 {
                let pos = [
                    -0.02 + i as f64 * s,
                    -0.025 + j as f64 * s,
                    -0.01 + k as f64 * s,
                ];
                let mut sp = SphereSpec::new(pos, R, RHO);
                sp.vel = [if j % 2 == 0 { 1.0 } else { -1.0 }, 0.0, 0.0];
                spheres.push(sp);
                accel.push([u(), u(), u()]);
            }
        }
    }
    let dt = 1e-5;
    let mut w = world(params(Some(dt), [0.0; 3], 0.05), props, &spheres, &[]);
    let m = mass(R);
    let forces = accel.iter().map(|a| a.map(|x| m * x)).collect();
    w.set_particle_forces(forces).unwrap();
    let start_order = w.particles.index_of.clone();
    w.counters.reset();
    w.run(2000).unwrap();
    let t = w.time();
    assert!((t - 0.02).abs() < 1e-12, "time {t}");
    assert!(
        w.counters.neighbor_rebuilds >= 5,
        "{} rebuilds",
        w.counters.neighbor_rebuilds
    );
    assert_ne!(
        w.particles.index_of, start_order,
        "the storage order never changed"
    );
    let mut worst = (0.0f64, 0.0f64);
    for (id, (sp, a)) in spheres.iter().zip(&accel).enumerate() {
        let (x, v) = (
            w.particles.position(ParticleId(id as u32)),
            w.particles.velocity(ParticleId(id as u32)),
        );
        for d in 0..3 {
            let v_exact = sp.vel[d] + a[d] * (t - 0.5 * dt);
            let x_exact = sp.pos[d] + sp.vel[d] * t + 0.5 * a[d] * t * (t - dt);
            worst.0 = worst.0.max((v[d] - v_exact).abs());
            worst.1 = worst.1.max((x[d] - x_exact).abs());
        }
    }
    assert!(worst.0 < 1e-12, "velocity off by {:.3e} m/s", worst.0);
    assert!(worst.1 < 1e-12, "position off by {:.3e} m", worst.1);
}

/// A granular gas with no damping and no friction in a fully periodic box (so particles also
/// collide across the periodic faces): total energy (kinetic + elastic) drifts less than 0.1 %
/// over 10,000 steps. Velocity Verlet is symplectic for the smooth part; the error comes from
/// contact onsets between steps, so the step is 1/20 of the stability limit here (stated).
#[test]
fn granular_gas_conserves_energy() {
    let props = ContactProps::linear(
        1e5,
        1e5,
        0.0,
        Damping::Absolute {
            normal: 0.0,
            tangential: 0.0,
        },
    );
    let l = 0.021;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
    let mut u = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let mut spheres = Vec::new();
    let n = 6;
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                let c = |q: usize| -l + (q as f64 + 0.5) * 2.0 * l / n as f64;
                let mut s = SphereSpec::new([c(i), c(j), c(k)], R * (0.8 + 0.4 * u()), RHO);
                s.vel = [2.0 * u() - 1.0, 2.0 * u() - 1.0, 2.0 * u() - 1.0];
                spheres.push(s);
            }
        }
    }
    let mut p = params(None, [0.0; 3], l);
    p.domain.periodic = [true; 3];
    let limit = world(p.clone(), props, &spheres, &[]).stability_limit();
    p.dt = Some(limit / 20.0);
    let mut w = world(p, props, &spheres, &[]);
    let e0 = w.kinetic_energy() + w.elastic_energy();
    let mut worst = 0.0f64;
    let mut collisions = 0usize;
    for _ in 0..10_000 {
        w.step().unwrap();
        collisions += w.touching_pairs();
        let e = w.kinetic_energy() + w.elastic_energy();
        worst = worst.max(rel(e, e0));
    }
    assert!(
        collisions > 10_000,
        "the gas must actually collide ({collisions} contact-steps)"
    );
    assert!(w.counters.neighbor_rebuilds > 10);
    assert!(worst < 1e-3, "energy drift {worst:.3e} (limit 1e-3)");
}

/// A column of grains settled on a floor in a laterally periodic box (no side walls, so no
/// Janssen arching): the floor carries the column's weight, within 1 %.
#[test]
fn settled_column_floor_reaction_equals_weight() {
    let props = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.3));
    let g = 9.81;
    let (lx, ly) = (0.03, 0.03);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
    let mut u = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let mut spheres = Vec::new();
    let mut weight = 0.0;
    for k in 0..12 {
        for j in 0..5 {
            for i in 0..5 {
                let r = 2.0e-3 + 0.8e-3 * u();
                let jitter = 1e-3 * (u() - 0.5);
                let pos = [
                    (i as f64 + 0.5) * lx / 5.0 + jitter,
                    (j as f64 + 0.5) * ly / 5.0 - jitter,
                    0.004 + k as f64 * 0.0062,
                ];
                spheres.push(SphereSpec::new(pos, r, RHO));
                weight += mass(r) * g;
            }
        }
    }
    let p = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -g],
        skin: None,
        local_damping: 0.3,
        domain: Domain {
            lo: [0.0; 3],
            hi: [lx, ly, 0.1],
            periodic: [true, true, false],
        },
    };
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let mut w = world(p, props, &spheres, &[floor]);
    // settle until at rest: kinetic energy below 1e-9 J (about 1e-8 of the potential energy
    // released), for at most 2 s
    while w.time() < 2.0 && (w.time() < 0.3 || w.kinetic_energy() > 1e-9) {
        w.step().unwrap();
    }
    let ke = w.kinetic_energy();
    assert!(ke < 1e-9, "column not at rest: kinetic energy {ke:.3e} J");
    // the reaction, averaged over 0.02 s of the settled state
    let (mut sum, mut n) = (0.0, 0);
    let t_end = w.time() + 0.02;
    while w.time() < t_end {
        w.step().unwrap();
        sum += -w.wall_reactions()[0][2];
        n += 1;
    }
    let reaction = sum / n as f64;
    assert!(
        rel(reaction, weight) < 0.01,
        "floor reaction {reaction} N, weight {weight} N"
    );
    let z = 2.0 * w.touching_pairs() as f64 / spheres.len() as f64;
    assert!(
        z > 3.0,
        "a packed column has more than 3 contacts per grain, found {z}"
    );
}

/// The contact history of a pair survives neighbour rebuilds (and the re-sort they do): a
/// rotation-locked sphere held by friction on top of a frozen one under tilted gravity stays
/// put while a fast third particle forces a rebuild every few steps. Without the history it
/// would creep a little at every rebuild.
#[test]
fn contact_history_survives_rebuilds() {
    let g = 9.81;
    let tan: f64 = 0.3;
    let th = tan.atan();
    let props = ContactProps::linear(
        1e5,
        1e5,
        0.5,
        Damping::Ratio {
            normal: 0.3,
            tangential: 0.3,
        },
    );
    let mut base = SphereSpec::new([0.0, 0.0, 0.0], R, RHO);
    base.frozen = true;
    let mut top = SphereSpec::new([0.0, 0.0, 2.0 * R - mass(R) * g * th.cos() / 1e5], R, RHO);
    top.rotation_locked = true;
    let mut runner = SphereSpec::new([0.0, 0.03, 0.0], R, RHO);
    runner.vel = [0.0, 0.0, 1.0];
    let mut p = params(None, [g * th.sin(), 0.0, -g * th.cos()], 1.0);
    p.skin = Some(1e-4);
    let mut w = world(p, props, &[base, top, runner], &[]);
    w.set_gravity([g * th.sin(), 0.0, -g * th.cos()]);
    let x0 = w.particles.position(ParticleId(1))[0];
    while w.time() < 0.1 {
        w.step().unwrap();
    }
    let dx = w.particles.position(ParticleId(1))[0] - x0;
    assert!(
        w.counters.neighbor_rebuilds > 100,
        "only {} rebuilds",
        w.counters.neighbor_rebuilds
    );
    // creep of the spring itself: m g sin θ / k_t ≈ 5e-8 m
    assert!(dx.abs() < 2e-7, "the held sphere moved {dx:.3e} m");
}

/// DESIGN §2.1: a step above the stability limit is refused with a message naming the limit.
/// The paper's table lists 4e-4 s as the DEM step; for 4 mm grains at k = 1e5 N/m the limit is
/// about 3.1e-5 s.
#[test]
fn step_above_stability_limit_is_refused() {
    let init = generate_init(500, 1);
    match settle_world(&init, 9.81, 4e-4, 1e-3) {
        Err(PhysicsError::TimeStepTooLarge { dt, limit, .. }) => {
            assert_eq!(dt, 4e-4);
            assert!(limit > 2.5e-5 && limit < 3.5e-5, "limit {limit}");
            let msg = PhysicsError::TimeStepTooLarge {
                dt,
                limit,
                detail: String::new(),
            }
            .to_string();
            assert!(
                msg.contains("stability limit") && msg.contains(&format!("{limit:.3e}")),
                "{msg}"
            );
        }
        other => panic!("expected a refusal, got {:?}", other.map(|w| w.dt())),
    }
    let mut w = settle_world(&init, 9.81, 2e-5, 1e-3).unwrap();
    // a changed step (a step study from one saved state) is held to the same limit
    let limit = w.stability_limit();
    match w.set_dt(1.01 * limit) {
        Err(PhysicsError::TimeStepTooLarge { dt, limit: l, .. }) => {
            assert_eq!((dt, l), (1.01 * limit, limit));
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert_eq!(w.dt(), 2e-5);
    w.set_dt(1e-5).unwrap();
    w.step().unwrap();
    assert_eq!((w.dt(), w.time()), (1e-5, 1e-5));
}

/// Invalid inputs are refused with a message that names them.
#[test]
fn invalid_parameters_are_refused() {
    let bad = ContactProps::linear(-1.0, 1e5, 0.5, Damping::Restitution(0.5));
    let mut b = WorldBuilder::new(params(None, [0.0; 3], 1.0), ContactTable::single(bad));
    b.add_sphere(SphereSpec::new([0.0; 3], R, RHO));
    let err = b.build().unwrap_err().to_string();
    assert!(
        err.contains("normal stiffness kn") && err.contains("-1"),
        "{err}"
    );

    let ok = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.5));
    let mut p = params(None, [0.0; 3], 0.005);
    p.domain.periodic = [true, false, false];
    let mut b = WorldBuilder::new(p, ContactTable::single(ok));
    b.add_sphere(SphereSpec::new([0.0; 3], R, RHO));
    assert!(matches!(
        b.build(),
        Err(PhysicsError::PeriodicBoxTooSmall { axis: 'x', .. })
    ));
}

/// The settle benchmark's physics at small size: one scene stepped on 1, 2 and 3 threads ends
/// in bitwise identical states (positions, velocities, contact counts), with neighbour rebuilds
/// and chunk-crossing contacts on the way.
#[test]
fn settle_scene_is_bitwise_identical_for_any_thread_count() {
    let init = generate_init(4000, 3);
    let run = |threads| {
        with_threads(threads, || {
            let mut w = settle_world(&init, 981.0, 2e-5, 1e-3).unwrap();
            w.run(400).unwrap();
            (
                w.state_hash(),
                w.touching_pairs(),
                w.counters.neighbor_rebuilds,
            )
        })
    };
    let one = run(1);
    assert!(
        one.1 > 1000 && one.2 > 3,
        "the scene must collide and rebuild: {one:?}"
    );
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

/// The scene of the test below: Hertz–Mindlin with restitution damping, rolling resistance,
/// local damping, two materials, a periodic axis, walls and a clump.
fn hertz_rolling_clump_world(init: &levee::tools::bench::SettleInit) -> World {
    use levee::physics::clump::MemberSphere;
    use levee::physics::world::ClumpSpec;
    use nalgebra::Vector3;
    let base = ContactProps {
        law: NormalLaw::hertz_mindlin(1e8, 0.25, 1e8, 0.25),
        damping: Damping::Restitution(0.4),
        friction: 0.4,
        rolling_friction: 0.1,
    };
    let mut table = ContactTable::uniform(2, base);
    table.set_pair(
        MaterialId(0),
        MaterialId(1),
        ContactProps {
            friction: 0.7,
            ..base
        },
    );
    let p = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -98.1],
        skin: Some(5e-4),
        local_damping: 0.1,
        domain: Domain {
            lo: [0.0; 3],
            hi: [init.length, 0.05, 0.3],
            periodic: [false, true, false],
        },
    };
    let mut b = WorldBuilder::new(p, table);
    for (k, s) in init.spheres.iter().enumerate() {
        let mut sp = SphereSpec::new(s.pos, 0.5 * s.diameter, RHO);
        sp.material = MaterialId((k % 2) as u16);
        let c = (k as f64 * 0.618_033_988_75).fract() - 0.5;
        sp.vel = [2.0 * c, (3.0 * c).fract(), -1.0 + c];
        b.add_sphere(sp);
    }
    b.add_clump(ClumpSpec {
        spheres: (0..4)
            .map(|k| MemberSphere {
                pos: Vector3::new(0.05 + 0.004 * k as f64, 0.025, 0.27),
                radius: 3e-3,
            })
            .collect(),
        density: 5000.0,
        material: MaterialId(1),
        vel: [0.0, 0.0, -1.0],
        angvel: [0.0, 3.0, 0.0],
        planar: None,
    });
    let m = MaterialId(0);
    b.add_wall(Wall::new([0.0; 3], [1.0, 0.0, 0.0], m));
    b.add_wall(Wall::new([init.length, 0.0, 0.0], [-1.0, 0.0, 0.0], m));
    b.add_wall(Wall::new([0.0; 3], [0.0, 0.0, 1.0], m));
    b.build().unwrap()
}

/// The other kernel paths (Hertz–Mindlin, ratio damping, rolling resistance, local damping,
/// several materials, a clump) are thread-count independent too, and so are the walls'
/// contacts and reactions.
#[test]
fn hertz_rolling_clump_scene_is_bitwise_identical_for_any_thread_count() {
    let init = generate_init(3000, 5);
    let run = |threads| {
        with_threads(threads, || {
            let mut w = hertz_rolling_clump_world(&init);
            w.run(600).unwrap();
            let reactions: Vec<[u64; 3]> = w
                .wall_reactions()
                .iter()
                .map(|f| f.map(f64::to_bits))
                .collect();
            (
                w.state_hash(),
                w.touching_pairs(),
                w.counters.neighbor_rebuilds,
                w.wall_contacts(),
                reactions,
            )
        })
    };
    let one = run(1);
    assert!(one.1 > 100, "the scene must collide: {one:?}");
    assert!(one.3 > 10, "the walls must be touched: {one:?}");
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

/// The force pass and the kick compiled for each instruction set this CPU runs (portable SSE2,
/// AVX2 with FMA) give bitwise the same states, on the settle scene and on the scene of the
/// other kernel paths. On a CPU without AVX2 only the portable kernel runs and there is nothing
/// to compare; the test says so.
#[test]
fn every_kernel_gives_bitwise_identical_states() {
    use levee::physics::dem::Kernel;
    let settle = generate_init(4000, 3);
    let other = generate_init(3000, 5);
    let run = |k: Kernel| {
        with_threads(2, || {
            let mut a = settle_world(&settle, 981.0, 2e-5, 1e-3).unwrap();
            let mut b = hertz_rolling_clump_world(&other);
            assert_eq!(a.set_kernel(k), k);
            assert_eq!(b.set_kernel(k), k);
            a.run(400).unwrap();
            b.run(600).unwrap();
            (
                a.state_hash(),
                a.touching_pairs(),
                b.state_hash(),
                b.touching_pairs(),
            )
        })
    };
    let portable = run(Kernel::Portable);
    assert!(portable.1 > 1000 && portable.3 > 100, "{portable:?}");
    if Kernel::detect() >= Kernel::Avx2 {
        assert_eq!(run(Kernel::Avx2), portable);
    } else {
        eprintln!("this CPU has no AVX2: only the portable kernel runs, nothing to compare");
    }
}

/// The pairs within reach (closer than the sum of the radii and the skin, under the periodic
/// image that brings them nearest), by a search of every pair, as (lower id, higher id, image
/// of the higher one in periods per axis).
fn pairs_within_reach(w: &World) -> Vec<(u32, u32, [i64; 3])> {
    let ps = &w.particles;
    let d = &w.params().domain;
    let len: [f64; 3] = std::array::from_fn(|a| d.hi[a] - d.lo[a]);
    let images = |a: usize| if d.periodic[a] { -2i64..=2 } else { 0..=0 };
    let clump_of = |k: usize| ps.clump[k];
    let mut out = Vec::new();
    for a in 0..ps.len() {
        for b in a + 1..ps.len() {
            let (sa, sb) = (ps.shape[a], ps.shape[b]);
            if clump_of(a) != u32::MAX && clump_of(a) == clump_of(b) {
                continue; // members of one body
            }
            if ps.motion[a].inv_mass == 0.0 && ps.motion[b].inv_mass == 0.0 {
                continue; // two frozen particles
            }
            let reach = sa.radius + sb.radius + w.skin();
            let mut found = Vec::new();
            for i in images(0) {
                for j in images(1) {
                    for k in images(2) {
                        let im = [i, j, k];
                        let r2: f64 = (0..3)
                            .map(|x| sb.pos[x] + im[x] as f64 * len[x] - sa.pos[x])
                            .map(|v| v * v)
                            .sum();
                        if r2 < reach * reach {
                            found.push(im);
                        }
                    }
                }
            }
            assert!(
                found.len() <= 1,
                "a pair in reach under two images: {found:?}"
            );
            if let Some(&im) = found.first() {
                let (ia, ib) = (ps.id[a].0, ps.id[b].0);
                out.push(if ia < ib {
                    (ia, ib, im)
                } else {
                    (ib, ia, im.map(|v| -v))
                });
            }
        }
    }
    out.sort_unstable();
    out
}

/// The listed pairs in the form of [`pairs_within_reach`], checking that none is listed twice.
fn listed_pairs(w: &World) -> Vec<(u32, u32, [i64; 3])> {
    let d = &w.params().domain;
    let len: [f64; 3] = std::array::from_fn(|a| d.hi[a] - d.lo[a]);
    let mut out: Vec<_> = w
        .listed_pairs_by_id()
        .into_iter()
        .map(|(a, b, shift)| {
            let im = std::array::from_fn(|x| (shift[x] / len[x]).round() as i64);
            if a.0 < b.0 {
                (a.0, b.0, im)
            } else {
                (b.0, a.0, im.map(|v: i64| -v))
            }
        })
        .collect();
    out.sort_unstable();
    let n = out.len();
    out.dedup_by_key(|p| (p.0, p.1));
    assert_eq!(out.len(), n, "a pair listed twice");
    out
}

/// The neighbour list holds exactly the pairs within reach, each once under the right periodic
/// image, as a search of every pair finds them: at the first build and after a rebuild by each
/// kernel, in boxes whose periodic axes have 2, 3 and 9 cells (where the stencil's cells wrap
/// and repeat), on a fully periodic box with a clump across its faces and frozen particles (the
/// list's exclusions), and in a bounded box. Reference: the definition of a Verlet list
/// (Allen & Tildesley, *Computer Simulation of Liquids*, §5.3).
#[test]
fn neighbour_list_holds_exactly_the_pairs_within_reach() {
    use levee::physics::clump::MemberSphere;
    use levee::physics::dem::Kernel;
    use levee::physics::world::ClumpSpec;
    use nalgebra::Vector3;
    let skin = 5e-4;
    let cutoff = 2.0 * 1.2e-3 + skin; // the largest radius is 1.2 mm
    let cases: [([f64; 3], [bool; 3], bool); 5] = [
        ([10.0, 2.5, 10.0], [false, true, false], false),
        ([10.0, 3.5, 10.0], [false, true, false], false),
        ([6.0, 9.5, 6.0], [false, true, false], false),
        ([4.5, 4.5, 4.5], [true, true, true], true),
        ([7.0, 5.0, 6.0], [false, false, false], false),
    ];
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(23);
    let mut u = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    for (cells, periodic, extras) in cases {
        let hi = cells.map(|c| c * cutoff);
        let p = DemParams {
            dt: None,
            gravity: [0.0; 3],
            skin: Some(skin),
            local_damping: 0.0,
            domain: Domain {
                lo: [0.0; 3],
                hi,
                periodic,
            },
        };
        let mut b = WorldBuilder::new(
            p,
            ContactTable::single(levee::tools::bench::settle_contact()),
        );
        // about 12 % solid: some overlaps, most pairs apart
        let n = (0.12 * hi.iter().product::<f64>() / (4.19 * 1e-9)) as usize;
        for k in 0..n {
            let pos = std::array::from_fn(|a| u() * hi[a]);
            let mut sp = SphereSpec::new(pos, 0.8e-3 + 0.4e-3 * u(), 2650.0);
            sp.vel = std::array::from_fn(|_| 10.0 * (u() - 0.5));
            sp.frozen = extras && k % 7 == 0;
            b.add_sphere(sp);
        }
        if extras {
            // a body across the upper y and z faces: members outside the box
            b.add_clump(ClumpSpec {
                spheres: (0..3)
                    .map(|k| MemberSphere {
                        pos: Vector3::new(
                            0.3 * hi[0],
                            hi[1] - 0.5e-3,
                            hi[2] - 1e-3 + 1e-3 * k as f64,
                        ),
                        radius: 1.0e-3,
                    })
                    .collect(),
                density: 2650.0,
                material: MaterialId(0),
                vel: [0.0, 5.0, 5.0],
                angvel: [0.0; 3],
                planar: None,
            });
        }
        let mut w = b.build().unwrap();
        let what = format!("{cells:?} cells, periodic {periodic:?}");
        let expect = pairs_within_reach(&w);
        assert!(
            expect.len() > 50,
            "{what}: too few pairs to check ({})",
            expect.len()
        );
        assert_eq!(listed_pairs(&w), expect, "{what}: first build");
        let mut kernels = vec![Kernel::Portable];
        if Kernel::detect() >= Kernel::Avx2 {
            kernels.push(Kernel::Avx2);
        }
        for k in kernels {
            assert_eq!(w.set_kernel(k), k);
            let rebuilds = w.counters.neighbor_rebuilds;
            let mut steps = 0;
            while w.counters.neighbor_rebuilds == rebuilds {
                w.step().unwrap();
                steps += 1;
                assert!(steps < 2000, "{what}: no rebuild");
            }
            assert_eq!(
                listed_pairs(&w),
                pairs_within_reach(&w),
                "{what}: rebuilt by {k:?}"
            );
        }
    }
}

/// `World::run` fuses each step's second half kick with the next step's first half: it must
/// give bitwise the same state as stepping one at a time.
#[test]
fn run_is_bitwise_identical_to_single_steps() {
    let init = generate_init(2000, 9);
    let mut a = settle_world(&init, 981.0, 2e-5, 1e-3).unwrap();
    let mut b = a.clone();
    a.run(300).unwrap();
    for _ in 0..300 {
        b.step().unwrap();
    }
    assert!(a.counters.neighbor_rebuilds > 2);
    assert_eq!(a.state_hash(), b.state_hash());
    assert_eq!(a.touching_pairs(), b.touching_pairs());
}

/// The in-place re-sort: every field of every particle moves to where the order says, for a
/// random permutation (long cycles) and for one that is nearly the identity (a re-sort).
#[test]
fn permute_moves_every_field() {
    use levee::physics::dem::particles::{Load, Motion, ParticleSet, Shape};
    let n = 5000usize;
    let make = || {
        let mut ps = ParticleSet::default();
        for k in 0..n {
            let f = k as f64;
            ps.shape.push(Shape {
                pos: [f, 2.0 * f, 3.0 * f],
                radius: f + 0.5,
            });
            ps.motion.push(Motion {
                vel: [-f; 3],
                inv_mass: f,
                angvel: [f * 7.0; 3],
                inv_inertia: f * 9.0,
            });
            ps.load.push(Load::new([f * 11.0; 3], [f * 13.0; 3]));
            ps.material.push(MaterialId((k % 7) as u16));
            ps.clump.push(k as u32 * 3);
            ps.id.push(ParticleId(k as u32));
            ps.index_of.push(k as u32);
        }
        ps
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let mut random: Vec<u32> = (0..n as u32).collect();
    for k in (1..n).rev() {
        random.swap(k, (rng.next_u64() % (k as u64 + 1)) as usize);
    }
    let mut near: Vec<u32> = (0..n as u32).collect();
    for k in (0..n - 3).step_by(97) {
        near.swap(k, k + 3);
    }
    for order in [random, near] {
        let mut ps = make();
        ps.permute(&order);
        for (k, &o) in order.iter().enumerate() {
            let f = o as f64;
            assert_eq!(ps.shape[k].pos, [f, 2.0 * f, 3.0 * f]);
            assert_eq!(ps.shape[k].radius, f + 0.5);
            assert_eq!(ps.motion[k].vel, [-f; 3]);
            assert_eq!(ps.motion[k].inv_inertia, f * 9.0);
            assert_eq!(ps.load[k].torque, [f * 13.0; 3]);
            assert_eq!(ps.material[k], MaterialId((o % 7) as u16));
            assert_eq!(ps.clump[k], o * 3);
            assert_eq!(ps.id[k], ParticleId(o));
            assert_eq!(ps.index_of[o as usize], k as u32);
        }
    }
}
