//! The packing a preparation leaves and the equilibrium it is judged by
//! (`World::contact_census`, `summary.json`'s `packing`), and the preparation's own settings
//! (`stages.settle_force_ratio`, `settle_damping`, `settle_step_fraction`).

use levee::physics::dem::contact::{ContactProps, Damping};
use levee::physics::dem::particles::MaterialId;
use levee::physics::dem::walls::Wall;
use levee::physics::params::ContactTable;
use levee::physics::world::{SphereSpec, WorldBuilder};
use levee::run::{RunOptions, Stage, Summary};
use levee::scenario::{Limits, Scenario};

use crate::common::{RHO, mass, params, rel};

/// Five equal spheres stacked on a floor, damped to rest: four grain contacts and one with
/// the floor, every normal vertical (fabric_zz and the anisotropy 1), 9/5 contacts a grain and
/// the top one a rattler; the contacts carry the weight above them, 1 to 5 m g, so that the
/// mean normal force is 3 m g (within 0.1 %), and the forces balance (the unbalanced ratio
/// under 1e-3). Before any contact the ratio is infinite.
#[test]
fn a_resting_column_carries_its_weight_in_its_contacts() {
    let (r, g) = (2e-3, 9.81);
    let props = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.3));
    let mut p = params(None, [0.0, 0.0, -g], 0.1);
    p.local_damping = 0.5;
    let mut b = WorldBuilder::new(p, ContactTable::single(props));
    for k in 0..5 {
        b.add_sphere(SphereSpec::new(
            [0.0, 0.0, -0.05 + 1.05 * r + k as f64 * 2.05 * r],
            r,
            RHO,
        ));
    }
    b.add_wall(Wall::new([0.0, 0.0, -0.05], [0.0, 0.0, 1.0], MaterialId(0)));
    let mut w = b.build().unwrap();
    w.run(1).unwrap();
    assert_eq!(w.contact_census().unbalanced_ratio(), f64::INFINITY);
    w.run(60_000).unwrap();
    let c = w.contact_census();
    assert_eq!((c.grains, c.grain_contacts, c.wall_contacts), (5, 4, 1));
    assert_eq!(c.rattlers, 1);
    assert!(rel(c.coordination(), 1.8) < 1e-12);
    assert!(rel(c.fabric[2][2], 1.0) < 1e-9, "{:?}", c.fabric);
    assert!(rel(c.fabric_deviator(), 1.0) < 1e-9);
    let mg = mass(r) * g;
    assert!(
        rel(c.mean_normal_force, 3.0 * mg) < 1e-3,
        "mean normal force {} N, 3 m g {} N",
        c.mean_normal_force,
        3.0 * mg
    );
    assert!(c.unbalanced_ratio() < 1e-3, "{}", c.unbalanced_ratio());
}

fn tiny() -> serde_json::Value {
    let path = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn run(v: &serde_json::Value, name: &str, stop_after: Option<Stage>) -> Summary {
    let s = Scenario::parse(v.to_string().as_bytes(), &Limits::default()).unwrap();
    let d = std::env::temp_dir().join(format!("levee-packing-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let opts = RunOptions {
        stop_after,
        ..RunOptions::default()
    };
    let out = levee::run::run(&s, &d, &opts, &mut |_| {}).unwrap();
    std::fs::remove_dir_all(&d).ok();
    out
}

/// The summary reports the packing the preparation left: eight layers from the floor to the
/// ground whose solid volume adds up to the whole's, a porosity and a coordination number of
/// a settled deposit (0.3 to 0.55, 3 to 7), the fabric's vertical share within [0, 1]. With the
/// force-ratio criterion the deposit ends its preparation under that ratio.
#[test]
fn the_summary_reports_the_packing_of_the_deposit() {
    let v = tiny();
    let s = run(&v, "speed", Some(Stage::PlaceStructure));
    let p = s
        .packing
        .expect("a deposit with a structure reports its packing");
    assert_eq!(p.layers.len(), levee::run::packing::LAYERS);
    let mean = p.layers.iter().map(|l| 1.0 - l.porosity).sum::<f64>() / p.layers.len() as f64;
    assert!(rel(1.0 - mean, p.porosity) < 1e-12, "{p:?}");
    assert!((0.3..0.55).contains(&p.porosity), "{p:?}");
    assert!((3.0..7.0).contains(&p.coordination), "{p:?}");
    assert!(
        (0.0..=1.0).contains(&p.fabric_zz) && p.fabric_deviator < 1.0,
        "{p:?}"
    );
    let ground = s.ground_level_m.unwrap();
    assert!(rel(p.layers[7].to_m, ground) < 1e-12 && p.layers[0].from_m == 0.0);

    let mut r = v.clone();
    r["stages"]["settle_force_ratio"] = 0.02.into();
    let s = run(&r, "ratio", Some(Stage::PlaceStructure));
    let p = s.packing.unwrap();
    assert!(p.unbalanced_ratio < 0.02, "{p:?}");
}

/// A preparation with its own step fraction and damping hands the wet stages the run's own
/// step: the fluid steps times the fluid step cover the model time after the preparation
/// (within one fluid step), as they do with the default preparation. The summary splits the
/// wet stages' wall time between the DEM, the fluid and the coupling, and gives the fluid's
/// largest Courant number, a seepage flow's (0.041 with the default preparation), under a
/// tenth of the limit.
#[test]
fn the_wet_stages_keep_the_runs_step_after_a_preparation_of_its_own() {
    let mut v = tiny();
    v["stages"]["settle_step_fraction"] = 0.3.into();
    v["stages"]["settle_damping"] = 0.7.into();
    for (name, v) in [("default", tiny()), ("own", v)] {
        let s = run(&v, &format!("step-{name}"), None);
        let prepared = s
            .stages
            .iter()
            .find(|t| t.stage == Stage::PlaceStructure)
            .unwrap()
            .model_time_end_s;
        let fluid_dt = 20.0 * s.dem_dt_s;
        let wet = s.model_time_s - prepared;
        assert!(
            (s.fluid_steps as f64 * fluid_dt - wet).abs() <= fluid_dt,
            "{name}: {} fluid steps of {fluid_dt} s over {wet} s",
            s.fluid_steps
        );
        // and the wet stages' wall time is split between the DEM, the fluid and the coupling
        let w = s.wet_split_s;
        assert!(
            w.dem_s > 0.0 && w.fluid_s > 0.0 && w.coupling_s > 0.0,
            "{w:?}"
        );
        assert!(w.dem_s + w.fluid_s + w.coupling_s < s.wall_time_s, "{w:?}");
        // and the fluid's largest Courant number is a seepage flow's, far under the limit
        let c = s.max_fluid_courant.expect("a wet run's Courant number");
        assert!(c > 0.0 && c < 0.1, "{name}: {c}");
    }
}

/// The preparation's settings out of range are refused with their pointers, and nothing
/// runs; a preparation step above the default fraction is warned of with the ensemble's
/// finding; the default is not.
#[test]
fn the_preparation_settings_are_checked() {
    let parse =
        |v: &serde_json::Value| Scenario::parse(v.to_string().as_bytes(), &Limits::default());
    let bad: [(&str, f64); 6] = [
        ("settle_step_fraction", 0.0),
        ("settle_step_fraction", 0.6),
        ("settle_damping", -0.1),
        ("settle_damping", 0.95),
        ("settle_force_ratio", 0.0),
        ("settle_force_ratio", 1.5),
    ];
    for (field, x) in bad {
        let mut v = tiny();
        v["stages"][field] = x.into();
        let err = parse(&v).expect_err("out of range");
        let pointer = format!("/stages/{field}");
        assert!(
            err.0.iter().any(|p| p.pointer == pointer),
            "{field} = {x}: {:?}",
            err.0
        );
    }
    assert!(
        parse(&tiny())
            .unwrap()
            .warnings()
            .iter()
            .all(|w| !w.pointer.starts_with("/stages/"))
    );
    let mut v = tiny();
    v["stages"]["settle_step_fraction"] = 0.3.into();
    let s = parse(&v).unwrap();
    let w = s.warnings();
    let w = w
        .iter()
        .find(|w| w.pointer == "/stages/settle_step_fraction")
        .expect("a warning for 0.3");
    assert!(w.reason.contains("never came to rest"), "{}", w.reason);
}
