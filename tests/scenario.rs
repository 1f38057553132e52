//! The scenario document: schema and rule checks with JSON pointers, the examples,
//! the centrifuge scaling, and `levee validate`.

use levee::scenario::{Limits, Scenario};

fn example(name: &str) -> Vec<u8> {
    std::fs::read(format!(
        "{}/api/examples/{name}.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
}

/// Replaces the upstream level's rise by a hydrograph.
fn upstream_hydrograph(v: &mut serde_json::Value, points: serde_json::Value) {
    let up = v["water_levels"]["upstream"].as_object_mut().unwrap();
    up.remove("rise_rate_pa_s");
    up.remove("max_m");
    up.insert("hydrograph".into(), points);
}

fn pointers(bytes: &[u8]) -> Vec<String> {
    let err = Scenario::parse(bytes, &Limits::default()).expect_err("invalid");
    err.0.into_iter().map(|p| p.pointer).collect()
}

/// Every example in `api/examples` is valid (a scenario, or an ensemble with valid members); el-shamy's generated deposit matches the paper's
/// 22,303 grains, and its automatic DEM step is 0.15 of the damped limit of two 1.7 mm grains
/// (2 √(m*/k) (√(1+ζ²) − ζ), ζ = 0.2155 for e = 0.5), within 1e-9.
#[test]
fn examples_are_valid() {
    for entry in std::fs::read_dir(format!("{}/api/examples", env!("CARGO_MANIFEST_DIR"))).unwrap()
    {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        let parsed = if levee::scenario::ensemble::is_ensemble(&bytes) {
            levee::scenario::ensemble::Ensemble::parse(
                &bytes,
                &Limits::default(),
                &Default::default(),
            )
            .map(|_| ())
        } else {
            Scenario::parse(&bytes, &Limits::default()).map(|_| ())
        };
        if let Err(e) = parsed {
            panic!("{}: {e}", path.display());
        }
    }
    let s = Scenario::parse(&example("el-shamy"), &Limits::default()).unwrap();
    assert_eq!(s.particles, 22_303);
    // the step's limit is that of the smallest grain the build makes
    let grains = levee::scenario::build::grains(&s);
    assert_eq!(grains.len(), 22_303);
    let d_s = grains
        .iter()
        .map(|g| 2.0 * g.radius)
        .fold(f64::MAX, f64::min);
    assert!((0.0017..0.0085).contains(&d_s));
    // and it is the physics layer's limit for those grains
    let limit = levee::scenario::build::builder(&s, &grains, 9.81, 0.3)
        .unwrap()
        .build()
        .unwrap()
        .stability_limit();
    assert!((s.dem_dt_limit_s / limit - 1.0).abs() < 1e-9);
    assert!((s.dem_dt_s / (0.15 * limit) - 1.0).abs() < 1e-9);
    // with a depth and a count, the grading's median is chosen so that the grains fill the
    // depth at porosity 0.40: the paper's 22,303 grains and 9.7 m deposit (0.53 × 0.05 m of
    // model area), within 2 % (sampling)
    let fill = |grains: &[levee::physics::world::SphereSpec], area: f64| {
        let v: f64 = grains
            .iter()
            .map(|g| 4.0 / 3.0 * std::f64::consts::PI * g.radius.powi(3))
            .sum();
        v / 0.6 / area
    };
    let depth = fill(&grains, 0.53 * 0.05);
    assert!(
        (depth / 0.097 - 1.0).abs() < 0.02,
        "{depth} m of model deposit"
    );
    // without particle_count the count is the one that fills the depth at n = 0.4
    let mut v: serde_json::Value = serde_json::from_slice(&example("quick-levee")).unwrap();
    v["soil"]["source"]
        .as_object_mut()
        .unwrap()
        .remove("particle_count");
    let q = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap();
    let qd = fill(&levee::scenario::build::grains(&q), 0.2 * 0.03);
    assert!((qd / 0.05 - 1.0).abs() < 0.03, "{qd} m of model deposit");
}

/// Schema problems are all reported at once, each with its JSON pointer: an unknown field
/// (reported at the object that holds it), a wrong type, an out-of-range number and a missing
/// required field.
#[test]
fn schema_problems_all_at_once_with_pointers() {
    let mut v: serde_json::Value = serde_json::from_slice(&example("el-shamy")).unwrap();
    v["colour"] = "blue".into();
    v["seed"] = "one".into();
    v["centrifuge"]["g_level"] = 5000.into();
    v["domain"].as_object_mut().unwrap().remove("width_m");
    v["pore_fluid"]["drag"] = "stokes".into();
    let p = pointers(&serde_json::to_vec(&v).unwrap());
    for want in [
        "",
        "/seed",
        "/centrifuge/g_level",
        "/domain",
        "/pore_fluid/drag",
    ] {
        assert!(p.iter().any(|x| x == want), "{want:?} missing from {p:?}");
    }
    assert_eq!(p.len(), 5, "{p:?}");
    // not JSON at all: one problem at the root, naming the line
    let err = Scenario::parse(b"{ \"name\": ", &Limits::default()).unwrap_err();
    assert_eq!(err.0.len(), 1);
    assert!(err.0[0].reason.contains("line 1"), "{}", err.0[0].reason);
}

/// The rules beyond the schema, all at once with pointers: an inverted size range, a boundary
/// naming a level that does not exist, a DEM step above the stability limit (the message names
/// the limit), a structure outside the box, a rising level without a maximum, and a grain count
/// above the server's limit.
#[test]
fn rule_problems_all_at_once_with_pointers() {
    let mut v: serde_json::Value = serde_json::from_slice(&example("el-shamy")).unwrap();
    v["soil"]["grading"]["d_min_m"] = 0.009.into();
    v["boundaries"][1]["level"] = "tailwater".into();
    v["dem"]["dt_s"] = 4e-4.into();
    v["structures"][0]["centre_x_m"] = 52.0.into();
    v["water_levels"]["upstream"]
        .as_object_mut()
        .unwrap()
        .remove("max_m");
    v["soil"]["source"]["particle_count"] = 5_000_000.into();
    let err = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap_err();
    let p: Vec<&str> = err.0.iter().map(|x| x.pointer.as_str()).collect();
    for want in [
        "/soil/grading/d_max_m",
        "/boundaries/1/level",
        "/dem/dt_s",
        "/structures/0/centre_x_m",
        "/water_levels/upstream/max_m",
        "/soil/source/particle_count",
    ] {
        assert!(p.contains(&want), "{want:?} missing from {p:?}");
    }
    let dt = err.0.iter().find(|x| x.pointer == "/dem/dt_s").unwrap();
    assert!(dt.reason.contains("stability limit"), "{}", dt.reason);
}

/// A hydrograph replaces the rate: it may not come with one, its times increase
/// (the schema keeps them at 0 or later), its levels are heights above the floor; each problem
/// has its pointer. A valid one sets the rise's length (in the scaling report) and its levels.
#[test]
fn hydrograph_rules_and_levels() {
    let mut v: serde_json::Value = serde_json::from_slice(&example("el-shamy")).unwrap();
    v["water_levels"]["upstream"]["hydrograph"] = serde_json::json!([
        { "time_s": 0.0, "level_m": 10.7 },
        { "time_s": 100.0, "level_m": 11.0 },
        { "time_s": 100.0, "level_m": -1.0 }
    ]);
    let err = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap_err();
    let p: Vec<&str> = err.0.iter().map(|x| x.pointer.as_str()).collect();
    for want in [
        "/water_levels/upstream/hydrograph",
        "/water_levels/upstream/hydrograph/2/time_s",
        "/water_levels/upstream/hydrograph/2/level_m",
    ] {
        assert!(p.contains(&want), "{want:?} missing from {p:?}");
    }
    upstream_hydrograph(
        &mut v,
        serde_json::json!([
            { "time_s": 0.0, "level_m": 10.7 },
            { "time_s": 100.0, "level_m": 12.7 },
            { "time_s": 300.0, "level_m": 13.7 }
        ]),
    );
    let s = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap();
    let w = &s.spec.water_levels["upstream"];
    let rho_g = 1000.0 * 9.81;
    assert_eq!(w.rise_duration_s(rho_g), 300.0);
    for (t, want) in [(50.0, 11.7), (200.0, 13.2)] {
        let (h, end) = w.level_during_rise(t, rho_g);
        assert!((h - want).abs() < 1e-12 && !end, "{h} at {t} s");
    }
    assert_eq!(w.level_during_rise(300.0, rho_g), (13.7, true));
    assert_eq!(w.level_during_rise(1e4, rho_g), (13.7, true));
    let report = levee::scenario::scaling::report(&s);
    assert!(report.contains("hydrograph length (s)"), "{report}");
}

/// A water level held on the top face must not lie below the fluid grid's top (the grid
/// would clamp it to the top: a seepage face there, the water 0.5 m higher than asked in a
/// quick-levee with the grid's top under the tailwater). Checked at the level's lowest: its initial value or a
/// hydrograph's lowest point; a level at the top itself is accepted.
#[test]
fn top_face_levels_must_cover_the_fluid_grid() {
    let base: serde_json::Value = serde_json::from_slice(&example("el-shamy")).unwrap();
    let problems = |v: &serde_json::Value| match Scenario::parse(
        &serde_json::to_vec(v).unwrap(),
        &Limits::default(),
    ) {
        Ok(_) => Vec::new(),
        Err(e) => e.0.into_iter().map(|p| (p.pointer, p.reason)).collect(),
    };
    let mut v = base.clone();
    v["water_levels"]["downstream"]["initial_m"] = 10.5.into();
    let p = problems(&v);
    assert_eq!(p.len(), 1, "{p:?}");
    assert_eq!(p[0].0, "/boundaries/1/level");
    assert!(
        p[0].1.contains("10.5 m") && p[0].1.contains("10.6 m"),
        "{}",
        p[0].1
    );

    let mut v = base.clone();
    upstream_hydrograph(
        &mut v,
        serde_json::json!([
            { "time_s": 0.0, "level_m": 11.7 },
            { "time_s": 100.0, "level_m": 10.0 },
            { "time_s": 200.0, "level_m": 12.0 }
        ]),
    );
    let p = problems(&v);
    assert_eq!(p.len(), 1, "{p:?}");
    assert_eq!(p[0].0, "/boundaries/0/level");
    assert!(p[0].1.contains("10 m"), "{}", p[0].1);

    let mut v = base;
    v["water_levels"]["downstream"]["initial_m"] = 10.6.into();
    assert!(problems(&v).is_empty());
}

/// Centrifuge factors at 100 g (DESIGN §2.4): model = prototype × factor.
#[test]
fn scaling_factors_at_100g() {
    let s = levee::scenario::scaling::Scaling::new(100.0);
    let f = |q: &str| {
        s.table()
            .into_iter()
            .find(|x| x.quantity.starts_with(q))
            .unwrap()
            .model_over_prototype
    };
    assert_eq!(f("length"), 0.01);
    assert_eq!(f("time"), 0.01);
    assert_eq!(f("acceleration"), 100.0);
    assert_eq!(f("stress"), 1.0);
    assert_eq!(f("hydraulic gradient"), 1.0);
    assert!((f("force") - 1e-4).abs() < 1e-18);
    assert!((f("mass") - 1e-6).abs() < 1e-18);
    // the paper's rise of 100 Pa/s (prototype) is 1e4 Pa/s in the model
    assert_eq!(s.rate_to_model(100.0), 10_000.0);
}

/// `levee validate`: exit 0 with the scaling report for a valid file, 2 with every problem
/// (one per line, pointer first) for an invalid one.
#[test]
fn validate_command() {
    let bin = env!("CARGO_BIN_EXE_levee");
    let dir = std::env::temp_dir().join(format!("levee-validate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = format!("{}/api/examples/el-shamy.json", env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(bin)
        .args(["validate", &good])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("domain length (m)") && text.contains("0.530000"),
        "{text}"
    );
    let bad = dir.join("bad.json");
    std::fs::write(&bad, br#"{"name": "x", "domain": {"length_m": -1, "width_m": 1, "height_m": 1}, "soil": {}, "extra": 1}"#).unwrap();
    let out = std::process::Command::new(bin)
        .args(["validate", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    for want in ["/domain/length_m: ", "/soil: ", "(document): "] {
        assert!(err.contains(want), "{want:?} in {err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The DEM step the validator accepts is the one the run accepts: a step just under the
/// validator's limit builds, one just over it is refused by the validator (the two once
/// disagreed by 4 %: the validator's damping ratio for the restitution was not the physics
/// layer's).
#[test]
fn validator_and_physics_agree_on_the_step_limit() {
    let p = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    let s = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap();
    let limit = s.dem_dt_limit_s;
    v["dem"] = serde_json::json!({ "dt_s": 0.999 * limit });
    let s = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap();
    let grains = levee::scenario::build::grains(&s);
    let w = levee::scenario::build::builder(&s, &grains, 9.81, 0.3)
        .unwrap()
        .build()
        .expect("the run accepts the step the validator accepted");
    assert!(
        (w.stability_limit() - limit).abs() <= 1e-12 * limit,
        "physics {} s, validator {limit} s",
        w.stability_limit()
    );
    v["dem"] = serde_json::json!({ "dt_s": 1.001 * limit });
    let err = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default()).unwrap_err();
    assert!(err.0.iter().any(|p| p.pointer == "/dem/dt_s"), "{err}");
}

/// A single-size scenario (5 mm grains, model = prototype at 1 g) with `cells` fluid cells
/// over a 0.3 × 0.02 × 0.2 m box whose grid ends at 0.2 m, over a lattice bed.
fn cell_size_case(cells: [usize; 3]) -> serde_json::Value {
    serde_json::json!({
        "name": "cells",
        "centrifuge": { "g_level": 1 },
        "domain": { "length_m": 0.3, "width_m": 0.02, "height_m": 0.2 },
        "fluid_grid": { "cells": cells },
        "soil": {
            "grading": { "kind": "single", "diameter_m": 0.005 },
            "source": { "kind": "lattice", "counts": [60, 4, 10] }
        },
        "water_levels": { "top": { "initial_m": 0.2 } },
        "boundaries": [ { "face": "z_max", "from_m": [-1, -1], "to_m": [1, 1], "level": "top" } ]
    })
}

/// Fluid cells against the grains, on both sides of the edge of 3 d50: 19 cells over
/// 0.3 m of 5 mm grains (15.8 mm, 3.16 d50) pass without a warning; 21 (14.3 mm, 2.86 d50)
/// warn at `/fluid_grid/cells`, naming the axis and the ratio; cells under one d50 (61 cells:
/// 4.9 mm) are refused. The vertical edge counts too (0.2 m over 14 cells: 2.86 d50).
#[test]
fn fluid_cells_against_the_grain_size() {
    let parse = |v: &serde_json::Value| {
        Scenario::parse(&serde_json::to_vec(v).unwrap(), &Limits::default())
    };
    let ok = parse(&cell_size_case([19, 1, 10])).unwrap();
    assert!(ok.warnings().is_empty(), "{:?}", ok.warnings());
    let w = parse(&cell_size_case([21, 1, 10])).unwrap().warnings();
    assert_eq!(w.len(), 1, "{w:?}");
    assert_eq!(w[0].pointer, "/fluid_grid/cells");
    assert!(
        w[0].reason.contains("2.86 median grain diameters along x"),
        "{}",
        w[0].reason
    );
    let w = parse(&cell_size_case([19, 1, 14])).unwrap().warnings();
    assert!(w[0].reason.contains("along z"), "{}", w[0].reason);
    let err = parse(&cell_size_case([61, 1, 10])).expect_err("cells under one grain");
    assert!(
        err.0.iter().any(|p| p.pointer == "/fluid_grid/cells"),
        "{err}"
    );
}

/// A frozen generated deposit is refused: it would be frozen where the generator
/// put it, before it settles (a bed at porosity about 0.7), and the message says what to use
/// instead. A frozen lattice stays valid.
#[test]
fn a_frozen_deposit_is_refused() {
    let mut v: serde_json::Value = serde_json::from_slice(&example("quick-levee")).unwrap();
    v["soil"]["frozen"] = serde_json::json!(true);
    let err = Scenario::parse(&serde_json::to_vec(&v).unwrap(), &Limits::default())
        .expect_err("a frozen deposit");
    let p = err
        .0
        .iter()
        .find(|p| p.pointer == "/soil/frozen")
        .expect("/soil/frozen");
    assert!(
        p.reason.contains("before it") || p.reason.contains("settles"),
        "{}",
        p.reason
    );
    let mut lat = cell_size_case([19, 1, 10]);
    lat["soil"]["frozen"] = serde_json::json!(true);
    Scenario::parse(&serde_json::to_vec(&lat).unwrap(), &Limits::default()).unwrap();
}

/// quick-levee with one change.
fn quick_with(change: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let mut v: serde_json::Value = serde_json::from_slice(&example("quick-levee")).unwrap();
    change(&mut v);
    serde_json::to_vec(&v).unwrap()
}

/// Documents that passed validation and then ran away or ended "successful" with nothing
/// simulated are refused, each at its field: a grain of 1e-300 m (step 0), 16 structures in
/// one place, a grid of 10⁹ or 10⁶ cells, a 10 km domain (a structure of millions of member
/// spheres across it; 1,600 grains a centimetre deep along it), a rise of 10³⁰⁸ Pa/s (a jump
/// within one probe interval) or a falling rate, and a deposit 1e-12 m deep.
#[test]
fn runaway_documents_are_refused_with_their_pointers() {
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            quick_with(|v| v["soil"]["grading"]["d_min_m"] = 1e-300.into()),
            "/soil/grading/d_min_m",
        ),
        (
            quick_with(|v| {
                let s = v["structures"][0].clone();
                v["structures"] = serde_json::Value::Array(vec![s; 16]);
            }),
            "/structures/15/centre_x_m",
        ),
        (
            quick_with(|v| v["fluid_grid"]["cells"] = serde_json::json!([1000, 1000, 1000])),
            "/fluid_grid/cells",
        ),
        (
            quick_with(|v| v["fluid_grid"]["cells"] = serde_json::json!([1000, 1, 1000])),
            "/fluid_grid/cells",
        ),
        (
            quick_with(|v| {
                v["domain"]["length_m"] = 10_000.0.into();
                v["domain"]["width_m"] = 10_000.0.into();
            }),
            "/structures",
        ),
        (
            quick_with(|v| v["domain"]["length_m"] = 10_000.0.into()),
            "/soil/source/particle_count",
        ),
        (
            quick_with(|v| v["water_levels"]["upstream"]["rise_rate_pa_s"] = 1e308.into()),
            "/water_levels/upstream/rise_rate_pa_s",
        ),
        (
            quick_with(|v| v["water_levels"]["upstream"]["rise_rate_pa_s"] = (-1e-9).into()),
            "/water_levels/upstream/rise_rate_pa_s",
        ),
        (
            quick_with(|v| v["soil"]["source"]["depth_m"] = 1e-12.into()),
            "/soil/source/depth_m",
        ),
    ];
    for (doc, pointer) in cases {
        let found = pointers(&doc);
        assert!(
            found.iter().any(|p| p == pointer),
            "expected a problem at {pointer}, found {found:?}"
        );
    }
    // and the document they were made from is valid
    Scenario::parse(&example("quick-levee"), &Limits::default()).unwrap();
}

/// A large bad document gets a small answer: 250,000 empty hydrograph points (500,000
/// problems) are reported as the first 100 and a count of the rest, each reason at most about
/// 400 characters.
#[test]
fn problem_reports_are_capped() {
    let doc = quick_with(|v| {
        upstream_hydrograph(
            v,
            serde_json::Value::Array(vec![serde_json::json!({}); 250_000]),
        )
    });
    let err = Scenario::parse(&doc, &Limits::default()).expect_err("invalid");
    assert_eq!(err.0.len(), levee::scenario::MAX_PROBLEMS + 1);
    let last = &err.0.last().unwrap().reason;
    assert!(last.contains("more problem(s) not listed"), "{last}");
    let more: usize = last
        .split_whitespace()
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap();
    assert!(more >= 499_000, "{more} left out");
    assert!(err.0.iter().all(|p| p.reason.chars().count() <= 420));
    assert!(err.to_string().len() < 60_000);
}

/// The memory limit refuses a scenario whose estimate exceeds it, naming the estimate's
/// parts; the examples' estimates lie between their arrays' sizes and a few hundred MB.
#[test]
fn memory_estimate_gates_admission() {
    let s = Scenario::parse(&example("el-shamy"), &Limits::default()).unwrap();
    let m = s.memory();
    // 22,303 grains and the structure's members at 1,400 bytes, twice (state and
    // checkpoint); 48 bytes a sphere for each frame the writer may hold (at most 65: the
    // wet stages' frames, fewer here)
    let members = levee::scenario::budget::structure_members(&s.spec);
    assert!(members > 100.0 && members < 5_000.0, "{members}");
    let spheres = 22_303.0 + members;
    assert!(
        (m.grains / (2.0 * spheres * 1_400.0) - 1.0).abs() < 1e-9,
        "{m:?}"
    );
    let frames = m.frames / (spheres * 48.0);
    assert!(
        (frames - frames.round()).abs() < 1e-9 && (1.0..=65.0).contains(&frames),
        "{m:?}"
    );
    assert!(m.total() < 400e6 && m.total() > 64e6, "{m:?}");
    let tight = Limits {
        max_memory_bytes: 100e6,
        ..Limits::default()
    };
    let err = Scenario::parse(&example("el-shamy"), &tight).expect_err("over the limit");
    let p = err
        .0
        .iter()
        .find(|p| p.reason.contains("would need about"))
        .expect("a memory problem");
    assert_eq!(p.pointer, "/soil/source");
    assert!(
        p.reason.contains("grains") && p.reason.contains("fluid"),
        "{}",
        p.reason
    );
    // a grid that is the bulk of the estimate is named instead
    let doc = quick_with(|v| v["fluid_grid"]["cells"] = serde_json::json!([400, 1, 400]));
    let err = Scenario::parse(&doc, &tight).expect_err("over the limit");
    assert!(
        err.0
            .iter()
            .any(|p| p.pointer == "/fluid_grid/cells" && p.reason.contains("would need about")),
        "{err}"
    );
}

/// `dem.step_fraction` sets the automatic step's share of the stability limit: 0.3 gives a
/// step twice the default 0.15 in the validated scenario and in the world that runs it (the
/// tiny levee's first stage: model time over DEM steps, within 1e-9); it is refused at 0, above
/// 0.5 and beside a given `dt_s`, with its pointer.
#[test]
fn step_fraction_sets_the_automatic_step() {
    use levee::run::{RunOptions, Stage};
    let tiny: serde_json::Value = serde_json::from_slice(
        &std::fs::read(format!(
            "{}/tests/data/tiny-levee.json",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap(),
    )
    .unwrap();
    // the tiny levee gives its step; these take the automatic one
    let mut tiny = tiny;
    tiny["dem"].as_object_mut().unwrap().remove("dt_s");
    let with = |f: Option<f64>| {
        let mut v = tiny.clone();
        if let Some(f) = f {
            v["dem"]["step_fraction"] = f.into();
        }
        Scenario::parse(v.to_string().as_bytes(), &Limits::default()).unwrap()
    };
    let (base, fast) = (with(None), with(Some(0.3)));
    assert!((base.dem_dt_s / base.dem_dt_limit_s - 0.15).abs() < 1e-12);
    assert!((fast.dem_dt_s / fast.dem_dt_limit_s - 0.3).abs() < 1e-12);
    let world_dt = |s: &Scenario, name: &str| {
        let dir = std::env::temp_dir().join(format!("levee-frac-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let opts = RunOptions {
            stop_after: Some(Stage::Settle1g),
            ..RunOptions::default()
        };
        let sum = levee::run::run(s, &dir, &opts, &mut |_| {}).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        sum.model_time_s / sum.dem_steps as f64
    };
    // a fraction above the default is warned of, with the ensemble's finding
    assert!(
        base.warnings()
            .iter()
            .all(|w| w.pointer != "/dem/step_fraction")
    );
    let warned = fast.warnings();
    let w = warned
        .iter()
        .find(|w| w.pointer == "/dem/step_fraction")
        .expect("a warning for 0.3");
    assert!(w.reason.contains("never came to rest"), "{}", w.reason);
    let ratio = world_dt(&fast, "fast") / world_dt(&base, "base");
    assert!((ratio - 2.0).abs() < 1e-9, "the world's step ratio {ratio}");
    for (f, dt) in [(0.0, None), (0.6, None), (0.2, Some(1e-6))] {
        let mut v = tiny.clone();
        v["dem"]["step_fraction"] = f.into();
        if let Some(dt) = dt {
            v["dem"]["dt_s"] = dt.into();
        }
        let p = pointers(v.to_string().as_bytes());
        assert!(
            p.iter().any(|p| p == "/dem/step_fraction"),
            "{f} {dt:?}: {p:?}"
        );
    }
}

/// Clear water along the grid's top between two levels is warned of, where it is and why:
/// quick-levee's grid (5.5 m, under its structure's top) passes; raised to 9.9 m over the
/// structure's nominal top (5 m deposit + 4 m), the levels above it, it is warned of at
/// `/fluid_grid/height_m`, over the structure and, with the structure taken away, over the
/// deposit; a structure reaching the grid's top, or one level on both patches, passes again.
#[test]
fn clear_water_between_two_levels_is_warned_of() {
    let parse = |v: &serde_json::Value| {
        Scenario::parse(&serde_json::to_vec(v).unwrap(), &Limits::default())
            .unwrap()
            .warnings()
    };
    // quick-levee's deposit top within a cell of its grid's top is warned of at the same
    // pointer
    let path = |w: &[levee::scenario::Problem]| {
        w.iter()
            .find(|p| p.pointer == "/fluid_grid/height_m" && p.reason.contains("joins"))
            .map(|p| p.reason.clone())
    };
    let base: serde_json::Value = serde_json::from_slice(&example("quick-levee")).unwrap();
    assert_eq!(path(&parse(&base)), None);
    for name in ["el-shamy", "ergun-column"] {
        let v: serde_json::Value = serde_json::from_slice(&example(name)).unwrap();
        assert_eq!(path(&parse(&v)), None, "{name}");
    }
    let mut over = base.clone();
    over["fluid_grid"] = serde_json::json!({ "cells": [16, 1, 9], "height_m": 9.9 });
    over["water_levels"]["upstream"]["initial_m"] = 10.5.into();
    over["water_levels"]["upstream"]["max_m"] = 11.9.into();
    over["water_levels"]["downstream"]["initial_m"] = 10.0.into();
    let r = path(&parse(&over)).expect("a warning over the structure");
    assert!(r.contains("structure 0's top (about 9.00 m"), "{r}");
    assert!(
        r.contains(r#"the levels "upstream" and "downstream" (boundaries 0 and 1)"#),
        "{r}"
    );
    assert!(r.contains("Courant limit"), "{r}");
    let mut bare = over.clone();
    bare["structures"] = serde_json::json!([]);
    let r = path(&parse(&bare)).expect("a warning over the deposit");
    assert!(r.contains("the deposit's nominal top (5 m)"), "{r}");
    assert!(r.contains("more than a cell (1.100 m)"), "{r}");
    let mut tall = over.clone();
    tall["structures"][0]["height_m"] = 5.0.into();
    assert_eq!(path(&parse(&tall)), None);
    let mut one = over.clone();
    one["boundaries"][1]["level"] = "upstream".into();
    assert_eq!(path(&parse(&one)), None);
}
