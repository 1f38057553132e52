//! `levee fews-adapter`: a Delft-FEWS General Adapter run from a PI run file and a
//! PI-XML upstream water level series, in a time zone an hour east of UTC and a datum two
//! metres above the model's floor.

use std::path::Path;

use levee::tools::fews;

pub(crate) const RUN: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<Run xmlns="http://www.wldelft.nl/fews/PI" version="1.5">
  <timeZone>1.0</timeZone>
  <startDateTime date="2026-12-13" time="06:50:00"/>
  <endDateTime date="2026-12-13" time="08:00:00"/>
  <time0 date="2026-12-13" time="07:00:00"/>
  <workDir>.</workDir>
  <inputTimeSeriesFile>input/upstream.xml</inputTimeSeriesFile>
  <outputDiagnosticFile>diag.xml</outputDiagnosticFile>
  <outputTimeSeriesFile>output/probes.xml</outputTimeSeriesFile>
  <properties>
    <string key="scenario" value="scenario.json"/>
    <string key="upstream_parameter" value="PARAM"/>
    <float key="floor_elevation_m" value="-2.0"/>
  </properties>
</Run>
"#;

/// Two series: a discharge (not the level) and the level in a datum where the floor is at
/// -2 m: -1.25 m before and at time zero, -1.15 m a second later, -1.05 m two seconds later,
/// with a missing value between.
pub(crate) const SERIES: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<TimeSeries xmlns="http://www.wldelft.nl/fews/PI" version="1.2">
  <timeZone>1.0</timeZone>
  <series>
    <header>
      <type>instantaneous</type><locationId>gauge</locationId><parameterId>Q.obs</parameterId>
      <timeStep unit="nonequidistant"/><startDate date="2026-12-13" time="07:00:00"/>
      <endDate date="2026-12-13" time="07:00:02"/><missVal>-999.0</missVal>
    </header>
    <event date="2026-12-13" time="07:00:00" value="12.0" flag="0"/>
    <event date="2026-12-13" time="07:00:02" value="14.0" flag="0"/>
  </series>
  <series>
    <header>
      <type>instantaneous</type><locationId>gauge</locationId><parameterId>H.obs</parameterId>
      <timeStep unit="nonequidistant"/><startDate date="2026-12-13" time="06:50:00"/>
      <endDate date="2026-12-13" time="07:00:02"/><missVal>-999.0</missVal>
    </header>
    <event date="2026-12-13" time="06:50:00" value="-1.60" flag="0"/>
    <event date="2026-12-13" time="07:00:00" value="-1.25" flag="0"/>
    <event date="2026-12-13" time="07:00:00.500" value="-999.0" flag="1"/>
    <event date="2026-12-13" time="07:00:01" value="-1.15" flag="0"/>
    <event date="2026-12-13" time="07:00:02" value="-1.05" flag="0"/>
  </series>
</TimeSeries>
"#;

fn setup(name: &str, parameter: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("levee-fews-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("input")).unwrap();
    std::fs::create_dir_all(d.join("output")).unwrap();
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tiny-levee.json"),
        d.join("scenario.json"),
    )
    .unwrap();
    std::fs::write(d.join("pi_run.xml"), RUN.replace("PARAM", parameter)).unwrap();
    std::fs::write(d.join("input/upstream.xml"), SERIES).unwrap();
    d
}

fn diag_lines(dir: &Path) -> Vec<(u8, String)> {
    let text = std::fs::read_to_string(dir.join("diag.xml")).expect("the diagnostics are written");
    let doc = roxmltree::Document::parse(&text).unwrap();
    assert_eq!(doc.root_element().tag_name().name(), "Diag");
    doc.root_element()
        .children()
        .filter(|n| n.is_element())
        .map(|n| {
            (
                n.attribute("level").unwrap().parse().unwrap(),
                n.attribute("description").unwrap().to_string(),
            )
        })
        .collect()
}

/// The level the hydrograph gives `t` seconds after time zero (heights above the floor).
fn hydrograph(t: f64) -> f64 {
    let p = [(0.0, 0.75), (1.0, 0.85), (2.0, 0.95)];
    if t >= 2.0 {
        return 0.95;
    }
    let k = if t < 1.0 { 0 } else { 1 };
    let f = (t - p[k].0) / (p[k + 1].0 - p[k].0);
    p[k].1 + f * (p[k + 1].1 - p[k].1)
}

#[test]
fn fews_adapter_runs_the_hydrograph_and_writes_pi_series_and_diagnostics() {
    let dir = setup("ok", "H.obs");
    let out = crate::common::levee()
        .arg("fews-adapter")
        .arg(dir.join("pi_run.xml"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let diag = diag_lines(&dir);
    assert!(diag.iter().all(|(l, _)| *l >= 3), "no errors: {diag:?}");
    assert!(
        diag.iter().any(|(_, t)| t.contains("3 points over 2 s")),
        "the hydrograph from time zero on, missing values left out: {diag:?}"
    );
    // the scenario the run used: time zero is the start of the rise, levels above the floor
    let used: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("levee-run/scenario.json")).unwrap(),
    )
    .unwrap();
    let up = &used["water_levels"]["upstream"];
    assert_eq!(up["initial_m"], 0.75);
    assert!(up.get("rise_rate_pa_s").is_none() && up.get("max_m").is_none());
    assert_eq!(up["hydrograph"][1]["time_s"], 1.0);
    assert!((up["hydrograph"][2]["level_m"].as_f64().unwrap() - 0.95).abs() < 1e-12);

    // the probe series: the upstream level follows the hydrograph from 06:00:00 UTC (07:00
    // at +01:00), at the level of the scenario before
    let xml = std::fs::read_to_string(dir.join("output/probes.xml")).unwrap();
    let doc = roxmltree::Document::parse(&xml).unwrap();
    let series = doc
        .root_element()
        .children()
        .find(|s| {
            s.descendants()
                .any(|n| n.tag_name().name() == "locationId" && n.text() == Some("upstream"))
                && s.descendants().any(|n| {
                    n.tag_name().name() == "parameterId" && n.text() == Some("water_level")
                })
        })
        .expect("the upstream level series");
    let t0: jiff::Timestamp = "2026-12-13T06:00:00Z".parse().unwrap();
    let (mut before, mut during) = (0, 0);
    for e in series.children().filter(|n| n.tag_name().name() == "event") {
        let at: jiff::Timestamp = format!(
            "{}T{}Z",
            e.attribute("date").unwrap(),
            e.attribute("time").unwrap()
        )
        .parse()
        .unwrap();
        let t = at.duration_since(t0).as_secs_f64();
        let v: f64 = e.attribute("value").unwrap().parse().unwrap();
        if t < -1e-3 {
            assert!((v - 0.75).abs() < 1e-12, "before the rise: {v} at {t} s");
            before += 1;
        } else {
            // the output times are rounded to the millisecond; the level rises 0.1 m/s
            assert!(
                (v - hydrograph(t)).abs() < 1e-4,
                "{v} m at {t} s after time zero, the hydrograph gives {}",
                hydrograph(t)
            );
            during += 1;
        }
    }
    assert!(
        before >= 4 && during > 10,
        "{before} samples before, {during} during"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fews_adapter_fails_clearly_without_its_series() {
    let dir = setup("missing", "H.forecast");
    let out = crate::common::levee()
        .arg("fews-adapter")
        .arg(dir.join("pi_run.xml"))
        .output()
        .unwrap();
    assert!(!out.status.success(), "a failed adapter run exits non-zero");
    let diag = diag_lines(&dir);
    let err = diag
        .iter()
        .find(|(l, _)| *l == 1)
        .expect("an error line in the diagnostics");
    assert!(
        err.1.contains("H.forecast") && err.1.contains("gauge/H.obs"),
        "names what it looked for and what there is: {}",
        err.1
    );
    assert!(!dir.join("output/probes.xml").exists());
    // the run file itself is read with the same care
    let info = fews::read_run_info(&dir.join("pi_run.xml")).unwrap();
    assert_eq!(
        info.time0,
        Some("2026-12-13T06:00:00Z".parse().unwrap()),
        "time zero in UTC"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
