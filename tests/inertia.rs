//! Inertia scaling of the lightest spheres (`WorldBuilder::set_inertia_floor`, scenario field
//! `dem.inertia_scaling`): the scaled grains keep their own weight and their own mass in every
//! energy, the stability limit follows the floor, and a floor below every grain changes no bit.

use levee::physics::dem::contact::{ContactProps, Damping};
use levee::physics::dem::particles::{MaterialId, ParticleId};
use levee::physics::dem::walls::Wall;
use levee::physics::params::{ContactTable, DemParams, Domain};
use levee::physics::world::{SphereSpec, World, WorldBuilder};
use levee::scenario::{Limits, MAX_ADDED_INERTIA, Scenario};
use rand_core::{Rng, SeedableRng};

use crate::common::{RHO, mass, params, rel, with_threads};

fn built(p: DemParams, spheres: &[SphereSpec], walls: &[Wall], floor: f64) -> World {
    let props = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.3));
    let mut b = WorldBuilder::new(p, ContactTable::single(props));
    b.set_inertia_floor(floor);
    for s in spheres {
        b.add_sphere(*s);
    }
    for w in walls {
        b.add_wall(*w);
    }
    b.build().expect("valid world")
}

/// A sphere integrated with eight times its mass falls, in vacuum, at an eighth of g (its own
/// weight over its integration mass) and, after gravity doubles, at a quarter; its kinetic
/// energy (translation and spin) uses its own mass and moment of inertia, and so does its
/// potential energy: the fall releases m g |Δz| and gains an eighth of it as kinetic energy.
/// Velocity Verlet is exact for a constant force: within 1e-12 relative (1e-9 for sums).
#[test]
fn a_scaled_sphere_keeps_its_own_weight_and_energy() {
    let r = 1e-3;
    let m = mass(r);
    let g = 9.81;
    let mut s = SphereSpec::new([0.0; 3], r, RHO);
    s.angvel = [0.0, 3.0, 0.0];
    let mut w = built(params(Some(1e-5), [0.0, 0.0, -g], 1.0), &[s], &[], 8.0 * m);
    assert_eq!(w.inertia_scaled().0, 1);
    assert!(rel(w.inertia_scaled().1, 7.0 * m) < 1e-12);
    let e0 = w.kinetic_energy() + w.potential_energy();
    let spin = 0.5 * 0.4 * m * r * r * 9.0;
    assert!(
        rel(w.kinetic_energy(), spin) < 1e-12,
        "{}",
        w.kinetic_energy()
    );
    w.run(1000).unwrap();
    let v = w.particles.velocity(ParticleId(0))[2];
    assert!(
        rel(v, -g / 8.0 * w.time()) < 1e-12,
        "v {v} after {} s",
        w.time()
    );
    let ke = w.kinetic_energy();
    assert!(rel(ke, 0.5 * m * v * v + spin) < 1e-12, "{ke}");
    // the potential energy released is the own weight's work, m g |Δz| (not the kinetic
    // energy gained: the scaled inertia slows the fall, so that this much of it is not)
    let z = w.particles.position(ParticleId(0))[2];
    let released = e0 - spin - w.potential_energy();
    assert!(
        rel(released, m * g * -z) < 1e-9,
        "released {released}, m g dz {}",
        -m * g * z
    );
    assert!(
        rel(ke - spin, released / 8.0) < 1e-9,
        "{ke} against {released}"
    );
    // gravity changes: the weight correction follows it
    w.set_gravity([0.0, 0.0, -2.0 * g]);
    let (t0, v0) = (w.time(), v);
    w.run(1000).unwrap();
    let v = w.particles.velocity(ParticleId(0))[2];
    assert!(rel(v - v0, -2.0 * g / 8.0 * (w.time() - t0)) < 1e-9, "{v}");
}

/// 200 grains of radii 2.0 to 2.8 mm settled on a floor in a laterally periodic box, those under
/// 2.6 mm integrated with the mass of a 2.6 mm grain (about 28 % more mass in all): the floor
/// carries the grains' own weight, within 1 % (without the weight correction it would carry
/// their integration mass's, 28 % more), and the stability limit is that of a pair of 2.6 mm
/// grains, √(m_floor / m_min) times the unscaled world's, within 1e-12.
#[test]
fn a_scaled_column_rests_with_its_own_weight() {
    let g = 9.81;
    let (lx, ly) = (0.03, 0.03);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
    let mut u = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let mut spheres = Vec::new();
    let (mut weight, mut scaled_weight) = (0.0, 0.0);
    let floor = mass(2.6e-3);
    for k in 0..8 {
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
                scaled_weight += mass(r).max(floor) * g;
            }
        }
    }
    assert!(
        scaled_weight > 1.1 * weight,
        "the test needs a large scaling"
    );
    let mut p = DemParams {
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
    let wall = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let plain = built(p.clone(), &spheres, &[wall], 0.0);
    let scaled = built(p.clone(), &spheres, &[wall], floor);
    let m_min = spheres
        .iter()
        .map(|s| mass(s.radius))
        .fold(f64::INFINITY, f64::min);
    let gain = scaled.stability_limit() / plain.stability_limit();
    assert!(
        rel(gain, (floor / m_min).sqrt()) < 1e-12,
        "limit gain {gain}"
    );
    assert!(rel(scaled.dt(), 0.15 * scaled.stability_limit()) < 1e-12);
    // at the unscaled world's step: at the scaled one (0.15 of the larger limit) three
    // quarters of these grains sit at the largest step fraction, and the column does not come
    // to 1e-9 J in 3 s (its kinetic energy hovers about 1e-8 to 1e-6 J)
    p.dt = Some(plain.dt());
    let mut w = built(p, &spheres, &[wall], floor);
    while w.time() < 2.0 && (w.time() < 0.3 || w.kinetic_energy() > 1e-9) {
        w.step().unwrap();
    }
    assert!(
        w.kinetic_energy() < 1e-9,
        "not at rest: {:.3e} J",
        w.kinetic_energy()
    );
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
        "floor reaction {reaction} N, own weight {weight} N, integration weight {scaled_weight} N"
    );
}

/// The settle benchmark's scene, with a floor below its lightest grain, steps to bitwise the
/// state of the scene without one; with a floor that scales grains, it steps to bitwise the
/// same state on one and two threads.
#[test]
fn inertia_floor_is_bitwise_neutral_below_the_grains_and_thread_independent() {
    let init = levee::tools::bench::generate_init(600, 7);
    let bench = levee::tools::bench::settle_world(&init, 9.81, 1e-6, 2e-4).unwrap();
    let mut p = bench.params().clone();
    p.dt = None;
    let spheres: Vec<SphereSpec> = init
        .spheres
        .iter()
        .map(|s| SphereSpec::new(s.pos, 0.5 * s.diameter, RHO))
        .collect();
    let run = |floor: f64, threads: usize| {
        with_threads(threads, || {
            let mut w = built(p.clone(), &spheres, bench.walls(), floor);
            w.run(400).unwrap();
            (w.state_hash(), w.inertia_scaled().0)
        })
    };
    let r_min = spheres
        .iter()
        .map(|s| s.radius)
        .fold(f64::INFINITY, f64::min);
    let r_max = spheres.iter().map(|s| s.radius).fold(0.0, f64::max);
    let (none, n0) = run(0.0, 1);
    let (below, n1) = run(0.5 * mass(r_min), 1);
    assert_eq!((n0, n1), (0, 0));
    assert_eq!(none, below, "a floor below every grain changed the state");
    let mid = mass(0.5 * (r_min + r_max));
    let (one, n) = run(mid, 1);
    let (two, _) = run(mid, 2);
    assert!(n > 0, "the floor scales some grains");
    assert_ne!(one, none);
    assert_eq!(one, two, "thread count changed a scaled world's state");
}

/// el-shamy's grading as the build draws it (22,303 grains, seed 1): the validator counts the
/// grains a floor scales and the mass it adds, and the limit grows as (d0 / d_smallest)^1.5.
/// The shares are those of this generator's draw, stated to 0.005 percentage points; each
/// scaling is warned of with its share and the quick-levee ensemble's finding, the unscaled
/// preset is not. A floor adding more than `MAX_ADDED_INERTIA` is refused with its pointer, and
/// so is a given step above the scaled limit.
#[test]
fn validator_reports_and_limits_the_inertia_scaling() {
    let (_, _, text) = levee::scenario::presets::PRESETS
        .iter()
        .find(|p| p.0 == "el-shamy")
        .unwrap();
    let doc: serde_json::Value = serde_json::from_str(text).unwrap();
    let at = |d0: Option<f64>, dt: Option<f64>| {
        let mut v = doc.clone();
        if let Some(d0) = d0 {
            v["dem"]["inertia_scaling"] = serde_json::json!({ "min_diameter_m": d0 });
        }
        if let Some(dt) = dt {
            v["dem"]["dt_s"] = dt.into();
        }
        Scenario::parse(v.to_string().as_bytes(), &Limits::default())
    };
    let base = at(None, None).unwrap();
    assert!(base.inertia.is_none());
    let d_small = levee::scenario::build::sample_diameters(
        &base.spec.soil.grading,
        base.particles as usize,
        base.spec.seed,
    )
    .into_iter()
    .fold(f64::INFINITY, f64::min);
    for (d0, share, added) in EL_SHAMY_DRAW {
        let s = at(Some(d0), None).unwrap();
        let r = s.inertia.unwrap();
        assert_eq!(r.grains, 22_303);
        let got = 100.0 * r.scaled as f64 / r.grains as f64;
        assert!(
            (got - share).abs() < 0.005,
            "{d0}: {got:.2} % scaled, expected {share}"
        );
        let got = 100.0 * r.added_share;
        assert!(
            (got - added).abs() < 0.005,
            "{d0}: {got:.3} % added, expected {added}"
        );
        let gain = s.dem_dt_limit_s / base.dem_dt_limit_s;
        assert!(
            rel(gain, (d0 / d_small).powf(1.5)) < 1e-9,
            "{d0}: gain {gain}"
        );
        assert!(rel(s.dem_dt_s / base.dem_dt_s, gain) < 1e-12);
        let text = levee::scenario::scaling::report(&s);
        assert!(
            text.contains(&format!("inertia scaling: {} of 22303 grains", r.scaled)),
            "{text}"
        );
        // and it is warned of, with the ensemble's finding
        let w = s.warnings();
        let w = w
            .iter()
            .find(|w| w.pointer == "/dem/inertia_scaling")
            .expect("a warning for the scaling");
        assert!(
            w.reason.contains(&format!("{} of 22303 grains", r.scaled))
                && w.reason
                    .contains(&format!("+{:.2} %", 100.0 * r.added_share))
                && w.reason.contains("28 members against 21"),
            "{}",
            w.reason
        );
    }
    assert!(
        base.warnings()
            .iter()
            .all(|w| w.pointer != "/dem/inertia_scaling")
    );
    let pointer = "/dem/inertia_scaling/min_diameter_m";
    let refused = at(Some(4.5e-3), None).unwrap_err();
    let p = refused
        .0
        .iter()
        .find(|p| p.pointer == pointer)
        .expect("refused");
    assert!(
        p.reason
            .contains(&format!("{:.0} %", 100.0 * MAX_ADDED_INERTIA)),
        "{}",
        p.reason
    );
    // a step between the unscaled and the scaled limit is accepted only with the scaling
    let s = at(Some(3.5e-3), None).unwrap();
    let dt = 0.5 * (base.dem_dt_limit_s + s.dem_dt_limit_s);
    assert!(at(None, Some(dt)).is_err());
    assert!(at(Some(3.5e-3), Some(dt)).is_ok());
    assert!(at(Some(3.5e-3), Some(1.01 * s.dem_dt_limit_s)).is_err());
}

/// (floor diameter m, grains scaled %, mass added %) of el-shamy's draw.
const EL_SHAMY_DRAW: [(f64, f64, f64); 3] = [
    (3.0e-3, 1.910, 0.074),
    (3.5e-3, 7.999, 0.629),
    (4.0e-3, 21.329, 2.955),
];
