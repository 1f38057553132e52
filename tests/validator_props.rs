//! A property of the validator: any document it accepts builds and runs its first steps (dry,
//! then coupled with the pore water) without a non-finite state or a refusal by the physics.
//! The documents are the tiny levee with one to three numeric fields scaled by up to 10⁴
//! either way or replaced by an extreme value.

use levee::physics::coupling::CoupledWorld;
use levee::scenario::{Limits, Scenario, build};
use proptest::prelude::*;

/// The numeric fields varied.
const FIELDS: &[&str] = &[
    "/soil/contact/normal_stiffness_n_m",
    "/soil/contact/shear_stiffness_n_m",
    "/soil/contact/friction",
    "/soil/contact/restitution",
    "/soil/density_kg_m3",
    "/soil/grading/d_min_m",
    "/soil/grading/d_max_m",
    "/soil/grading/d50_m",
    "/soil/grading/uniformity_coefficient",
    "/soil/source/depth_m",
    "/pore_fluid/viscosity_pa_s",
    "/pore_fluid/density_kg_m3",
    "/structures/0/density_kg_m3",
    "/structures/0/height_m",
    "/structures/0/length_m",
    "/structures/0/centre_x_m",
    "/water_levels/upstream/initial_m",
    "/water_levels/upstream/rise_rate_pa_s",
    "/water_levels/upstream/max_m",
    "/centrifuge/g_level",
    "/dem/dt_s",
    "/domain/length_m",
    "/domain/width_m",
    "/domain/height_m",
    "/fluid_grid/height_m",
    "/probes/interval_s",
];

/// A field's new value from its old one: scaled by 10^e, or an extreme.
fn value(old: f64, scale: f64, special: Option<usize>) -> f64 {
    match special {
        Some(k) => [0.0, -1.0, 1e308, -1e308, 1e-300, 5e-324][k % 6],
        None => old * 10f64.powf(scale),
    }
}

/// The tiny levee with every default written out (the checked document).
fn tiny() -> serde_json::Value {
    let p = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let s = Scenario::parse(&std::fs::read(p).unwrap(), &Limits::default()).unwrap();
    let mut v = serde_json::to_value(&s.spec).unwrap();
    drop_nulls(&mut v);
    v
}

/// Removes the absent optional fields (`null`), which the schema does not take.
fn drop_nulls(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|_, x| !x.is_null());
            m.values_mut().for_each(drop_nulls);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(drop_nulls),
        _ => {}
    }
}

/// Documents tried.
const CASES: u32 = 256;

/// The generator's seed: fixed, so that CI tries the same documents every time;
/// `LEVEE_PROPTEST_SEED` tries others.
fn seed() -> proptest::test_runner::RngSeed {
    let s = std::env::var("LEVEE_PROPTEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20261222);
    proptest::test_runner::RngSeed::Fixed(s)
}

/// Documents accepted so far (a run that accepts none would test nothing).
static ACCEPTED: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Builds the accepted scenario's world and takes its first steps.
fn first_steps(s: &Scenario) -> Result<(), String> {
    let grains = build::grains(s);
    let mut w = build::builder(s, &grains, s.model.gravity, 0.3)
        .and_then(|b| b.build())
        .map_err(|e| format!("building: {e}"))?;
    for _ in 0..200 {
        w.step().map_err(|e| format!("dry step: {e}"))?;
    }
    if let Some(f) = build::fluid(s, s.model.gravity).map_err(|e| format!("fluid: {e}"))? {
        let mut cw = CoupledWorld::new(w, f, s.spec.dem.fluid_substeps)
            .map_err(|e| format!("coupling: {e}"))?;
        for _ in 0..3 {
            cw.step().map_err(|e| format!("coupled step: {e}"))?;
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: CASES,
        failure_persistence: None,
        rng_seed: seed(),
        ..ProptestConfig::default()
    })]
    fn accepted_documents_run_their_first_steps(
        changes in prop::collection::vec(
            (0..FIELDS.len(), -4.0f64..4.0, prop::option::weighted(0.1, 0usize..6)),
            1..4,
        )
    ) {
        let mut doc = tiny();
        for (f, scale, special) in &changes {
            let field = doc.pointer_mut(FIELDS[*f]).unwrap();
            let old = field.as_f64().unwrap();
            let new = value(old, *scale, *special);
            // JSON has no infinities: a scaled extreme stays where it was
            if new.is_finite() {
                *field = serde_json::json!(new);
            }
        }
        let bytes = serde_json::to_vec(&doc).unwrap();
        if let Ok(s) = Scenario::parse(&bytes, &Limits::default()) {
            ACCEPTED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let what: Vec<String> = changes
                .iter()
                .map(|(f, _, _)| format!("{} = {}", FIELDS[*f], doc.pointer(FIELDS[*f]).unwrap()))
                .collect();
            prop_assert!(first_steps(&s).is_ok(), "accepted {what:?}, then: {:?}", first_steps(&s).err());
        }
    }
}

/// The property, over 256 documents of which at least 30 are accepted (a run that accepted
/// none would test nothing).
#[test]
fn accepted_documents_run_their_first_steps_property() {
    accepted_documents_run_their_first_steps();
    let n = ACCEPTED.load(std::sync::atomic::Ordering::Relaxed);
    eprintln!("{n} of {CASES} documents accepted");
    assert!(n >= 30, "only {n} of {CASES} documents were accepted");
}
