//! The probe's one description: `api/schemas/probe.schema.json`, the struct
//! [`levee::run::ProbeSample`] and the column table behind `probes.csv` must agree, and what
//! the sinks write must read back as what the runner handed them.

use levee::run::frame::Frame;
use levee::run::probes::{self, COLUMNS, Field, PROFILE_POINTS, ProbeSample};
use levee::run::sink::{FrameSink, Record, Recording};
use levee::run::{Event, Stage};
use serde_json::Value;

fn schema() -> Value {
    serde_json::from_str(levee::run::output::mcap::PROBE_SCHEMA).unwrap()
}

fn sample() -> ProbeSample {
    ProbeSample {
        safety_factor: Some(2.5),
        uplift_profile_kpa: (0..PROFILE_POINTS).map(|k| 50.0 + k as f64).collect(),
        grains_outside_grid: 4,
        head_m: 1.25,
        ..ProbeSample::new(Stage::Rise, 12.0)
    }
}

/// The schema's property names are exactly the struct's serialised fields.
#[test]
fn probe_schema_and_struct_name_the_same_fields() {
    let v = serde_json::to_value(sample()).unwrap();
    let mut fields: Vec<&String> = v.as_object().unwrap().keys().collect();
    let s = schema();
    let mut props: Vec<&String> = s["properties"].as_object().unwrap().keys().collect();
    fields.sort();
    props.sort();
    assert_eq!(fields, props);
    // and a sample is valid under the schema
    let validator = jsonschema::validator_for(&s).unwrap();
    assert!(validator.is_valid(&v), "{v}");
    let mut bad = v.clone();
    bad["grains_outside_grid"] = (-1).into();
    assert!(!validator.is_valid(&bad), "the check can fail");
}

/// Every column of the table is a schema property of the matching type (the profile's points
/// are the items of `uplift_profile_kpa`), and the CSV header is the table's names in order.
#[test]
fn csv_columns_match_the_schema_and_the_header() {
    let s = schema();
    let props = s["properties"].as_object().unwrap();
    let types = |name: &str| -> Vec<String> {
        match &props[name]["type"] {
            Value::String(t) => vec![t.clone()],
            Value::Array(a) => a.iter().map(|t| t.as_str().unwrap().to_string()).collect(),
            other => panic!("{name}: type {other}"),
        }
    };
    let mut profile = 0;
    for c in COLUMNS {
        let want: &[&str] = match c.field {
            Field::Stage => &["string"],
            Field::Number(..) => &["number"],
            Field::Optional(..) => &["number", "null"],
            Field::Count(..) => &["integer"],
            Field::Profile(k) => {
                assert_eq!(k, profile, "{}: profile points in order", c.name);
                assert_eq!(c.name, format!("uplift_p{k}_kpa"));
                profile += 1;
                continue;
            }
        };
        assert!(
            props.contains_key(c.name),
            "{} is not in the schema",
            c.name
        );
        let got = types(c.name);
        for t in want {
            assert!(got.iter().any(|g| g == t), "{}: {got:?} lacks {t}", c.name);
        }
    }
    assert_eq!(profile, PROFILE_POINTS);
    assert_eq!(props["uplift_profile_kpa"]["type"], "array");
    // every property but the profile has its column
    for name in props.keys().filter(|n| *n != "uplift_profile_kpa") {
        assert!(probes::column(name).is_some(), "{name} has no column");
    }
    let header = probes::csv_header();
    let names: Vec<&str> = header.split(',').collect();
    assert_eq!(names.len(), COLUMNS.len());
    assert_eq!(names[0], "stage");
    assert_eq!(names[COLUMNS.len() - 1], "uplift_p9_kpa");
}

/// The probe table's sink writes the header and one row per sample, which read back as the
/// samples; other records leave it alone.
#[test]
fn the_probe_table_sink_round_trips_its_samples() {
    let dir = std::env::temp_dir().join(format!("levee-frames-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut csv = levee::run::output::csv::ProbeCsv::create(&dir).unwrap();
    let (a, mut b) = (sample(), sample());
    b.stage = Stage::Seepage;
    b.safety_factor = None;
    b.time_s = 0.1 + 0.2;
    for r in [
        Record::Probe(a.clone()),
        Record::Event(Event {
            kind: "failure".into(),
            time_s: 1.0,
            head_m: None,
        }),
        Record::Probe(b.clone()),
    ] {
        csv.write(&r).unwrap();
    }
    csv.finish().unwrap();
    let text = std::fs::read_to_string(dir.join("probes.csv")).unwrap();
    assert_eq!(text.lines().next().unwrap(), probes::csv_header());
    assert_eq!(text.lines().count(), 3);
    assert_eq!(probes::read_csv(&text).unwrap(), vec![a, b]);
    std::fs::remove_dir_all(&dir).ok();
}

/// The runner knows no format: run into a recording sink, the tiny levee hands over the
/// same probe samples that a run into the files writes to `probes.csv`, with a structure pose
/// for each, particle frames at every stage end, and a stage-end event per stage; its live
/// tap sees the same samples as frames.
#[test]
fn a_run_into_a_recording_sink_hands_over_what_the_files_hold() {
    use levee::run::{LiveTap, RunOptions};
    use levee::scenario::{Limits, Scenario};
    use std::sync::{Arc, Mutex};
    let bytes = std::fs::read(format!(
        "{}/tests/data/tiny-levee.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let s = Scenario::parse(&bytes, &Limits::default()).unwrap();
    let base = std::env::temp_dir().join(format!("levee-frames-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let live: Arc<Mutex<Vec<Frame>>> = Arc::default();
    let seen = live.clone();
    let opts = RunOptions {
        live: Some(LiveTap(Arc::new(move |f: &Frame| {
            seen.lock().unwrap().push(f.clone())
        }))),
        stop_after: Some(Stage::Seepage),
        ..RunOptions::default()
    };
    let files = levee::run::run(&s, &base.join("files"), &opts, &mut |_| {}).unwrap();
    let mut rec = Recording::default();
    let recorded =
        levee::run::run_into(&s, &base.join("rec"), &opts, &mut rec, &mut |_| {}).unwrap();
    assert_eq!(files.final_state_hash, recorded.final_state_hash);
    let text = std::fs::read_to_string(base.join("files/probes.csv")).unwrap();
    let table = probes::read_csv(&text).unwrap();
    assert!(table.len() > 3, "{} samples", table.len());
    let records = rec.records.lock().unwrap();
    let got: Vec<&ProbeSample> = records
        .iter()
        .filter_map(|r| match r {
            Record::Probe(p) => Some(p),
            _ => None,
        })
        .collect();
    assert_eq!(got.len(), table.len());
    for (a, b) in table.iter().zip(&got) {
        assert_eq!(probes::csv_row(a), probes::csv_row(b));
    }
    let count = |f: fn(&Record) -> bool| records.iter().filter(|r| f(r)).count();
    assert_eq!(count(|r| matches!(r, Record::Structure(_))), table.len());
    // one particle frame per stage end at least (and more at the particle interval)
    assert!(count(|r| matches!(r, Record::Particles(_))) >= recorded.stages.len());
    let ends = count(|r| matches!(r, Record::Event(e) if e.kind.starts_with("stage_end:")));
    assert_eq!(ends, recorded.stages.len());
    // the live tap of the run into the files saw every sample as a probe frame
    let frames = live.lock().unwrap();
    let live_probes: Vec<String> = frames
        .iter()
        .filter_map(|f| match f {
            Frame::Probe(p) => Some(probes::csv_row(p)),
            _ => None,
        })
        .collect();
    let rows: Vec<String> = table.iter().map(probes::csv_row).collect();
    assert_eq!(live_probes, rows);
    std::fs::remove_dir_all(&base).ok();
}
