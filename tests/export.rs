//! Probe exports for flood-forecasting platforms: Delft-FEWS PI-XML and PI-JSON time
//! series and long-format CSV, checked against the structure `pi_timeseries.xsd` requires.

use levee::run::PROFILE_POINTS;
use levee::run::probes::csv_header;
use levee::tools::export::{self, Format, MISSING};

const PI: &str = "http://www.wldelft.nl/fews/PI";

/// The header elements of a PI time series in the order `pi_timeseries.xsd` (HeaderComplexType)
/// sets; the first seven without `minOccurs="0"` there are required.
const XSD_ORDER: [&str; 19] = [
    "type",
    "moduleInstanceId",
    "locationId",
    "parameterId",
    "qualifierId",
    "ensembleId",
    "timeStep",
    "startDate",
    "endDate",
    "forecastDate",
    "missVal",
    "longName",
    "stationName",
    "lat",
    "lon",
    "x",
    "y",
    "z",
    "units",
];
const REQUIRED: [&str; 7] = [
    "type",
    "locationId",
    "parameterId",
    "timeStep",
    "startDate",
    "endDate",
    "missVal",
];

/// A probe table of three samples (the second without a safety factor) and a row cut short.
fn table() -> String {
    let head = csv_header();
    let profile = |base: f64| {
        (0..PROFILE_POINTS)
            .map(|k| format!(",{}", base - k as f64))
            .collect::<String>()
    };
    format!(
        "{head}\n\
         seepage,8,10.7,10.7,1.0,0,55.5,0.41,0.92,0.1,9.2,0.001,0,0.01,0.02,0,0.5,4.1,0,10.2{}\n\
         rise,8.5,10.75,10.7,1.05,0.05,56.0,0.42,0.91,0.2,,0.002,0,0.02,0.03,1e-5,0.6,4.0,0,10.2{}\n\
         rise,3600,12.5,10.7,2.8,1.8,70.25,0.45,0.88,0.5,1.76,0.06,0.01,0.3,0.31,2e-4,0.9,3.9,2,10.4{}\n\
         rise,3601,12.6\n",
        profile(110.0),
        profile(111.0),
        profile(130.0),
    )
}

fn t0() -> jiff::Timestamp {
    "2026-12-13T06:00:00Z".parse().unwrap()
}

#[test]
fn probe_table_becomes_one_series_per_probe_and_location() {
    let s = export::series_of_csv(&table()).unwrap();
    assert_eq!(s.len(), 14 + PROFILE_POINTS);
    let find = |loc: &str, par: &str| {
        s.iter()
            .find(|x| x.location_id == loc && x.parameter_id == par)
            .unwrap_or_else(|| panic!("{loc}/{par}"))
    };
    let up = find("upstream", "water_level");
    assert_eq!(up.units, "m");
    assert_eq!(up.events, vec![(8.0, 10.7), (8.5, 10.75), (3600.0, 12.5)]);
    let fs = find("toe", "safety_factor");
    assert!(fs.events[1].1.is_nan(), "an empty cell is a missing value");
    assert_eq!(find("structure", "uplift_force").events[2], (3600.0, 70.25));
    assert_eq!(find("structure", "tilt").events[2], (3600.0, 0.3));
    assert_eq!(find("structure", "absolute_tilt").events[2], (3600.0, 0.31));
    let p9 = find("base_p9", "uplift_pressure");
    assert_eq!(p9.units, "kPa");
    assert_eq!(p9.events[2].1, 130.0 - 9.0);
}

#[test]
fn pi_xml_has_the_structure_pi_timeseries_xsd_requires() {
    let s = export::series_of_csv(&table()).unwrap();
    let xml = export::write(&s, Format::PiXml, t0(), "El-Shamy & Aydin <2008>").unwrap();
    let doc = roxmltree::Document::parse(&xml).expect("well-formed XML");
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "TimeSeries");
    assert_eq!(root.tag_name().namespace(), Some(PI));
    let kids: Vec<_> = root.children().filter(|n| n.is_element()).collect();
    assert_eq!(kids[0].tag_name().name(), "timeZone");
    assert_eq!(kids[0].text(), Some("0.0"));
    let series: Vec<_> = kids[1..].to_vec();
    assert_eq!(series.len(), s.len());
    for (node, want) in series.iter().zip(&s) {
        assert_eq!(node.tag_name().name(), "series");
        let parts: Vec<_> = node.children().filter(|n| n.is_element()).collect();
        let header = parts[0];
        assert_eq!(header.tag_name().name(), "header");
        let names: Vec<&str> = header
            .children()
            .filter(|n| n.is_element())
            .map(|n| n.tag_name().name())
            .collect();
        // in the schema's order, every required element present
        let pos: Vec<usize> = names
            .iter()
            .map(|n| {
                XSD_ORDER
                    .iter()
                    .position(|x| x == n)
                    .unwrap_or_else(|| panic!("{n} is not a header element"))
            })
            .collect();
        assert!(pos.windows(2).all(|w| w[0] < w[1]), "order: {names:?}");
        for r in REQUIRED {
            assert!(names.contains(&r), "{r} in {names:?}");
        }
        let el = |name: &str| {
            header
                .children()
                .find(|n| n.tag_name().name() == name)
                .unwrap()
        };
        assert_eq!(el("locationId").text(), Some(want.location_id.as_str()));
        assert_eq!(el("parameterId").text(), Some(want.parameter_id.as_str()));
        assert_eq!(el("timeStep").attribute("unit"), Some("nonequidistant"));
        assert_eq!(el("startDate").attribute("date"), Some("2026-12-13"));
        assert_eq!(el("startDate").attribute("time"), Some("06:00:08"));
        assert_eq!(el("endDate").attribute("time"), Some("07:00:00"));
        assert_eq!(el("missVal").text(), Some("-999.0"));
        assert_eq!(
            el("stationName").text(),
            Some("El-Shamy & Aydin <2008>"),
            "escaped and read back"
        );
        let events = &parts[1..];
        assert_eq!(events.len(), 3, "one event per complete row");
        for (e, &(t, v)) in events.iter().zip(&want.events) {
            assert_eq!(e.tag_name().name(), "event");
            let value: f64 = e.attribute("value").unwrap().parse().unwrap();
            if v.is_nan() {
                assert_eq!(value, MISSING);
            } else {
                assert_eq!(value, v);
            }
            let time = e.attribute("time").unwrap();
            let secs: f64 = time[6..].parse().unwrap();
            let mins: f64 = time[3..5].parse().unwrap();
            let hours: f64 = time[..2].parse::<f64>().unwrap() - 6.0;
            assert!(
                (hours * 3600.0 + mins * 60.0 + secs - t).abs() < 1e-9,
                "{time} is T0 + {t} s"
            );
        }
        assert_eq!(events[1].attribute("time"), Some("06:00:08.500"));
    }
}

#[test]
fn pi_json_and_long_csv_carry_the_same_values() {
    let s = export::series_of_csv(&table()).unwrap();
    let j: serde_json::Value =
        serde_json::from_str(&export::write(&s, Format::PiJson, t0(), "x").unwrap()).unwrap();
    assert_eq!(j["timeZone"], "0.0");
    let ts = j["timeSeries"].as_array().unwrap();
    assert_eq!(ts.len(), s.len());
    let fs = ts
        .iter()
        .find(|t| t["header"]["parameterId"] == "safety_factor")
        .unwrap();
    for r in REQUIRED {
        assert!(!fs["header"][r].is_null(), "{r}");
    }
    let values: Vec<&str> = fs["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["value"].as_str().unwrap())
        .collect();
    assert_eq!(values, ["9.2", "-999.0", "1.76"]);
    assert_eq!(fs["events"][2]["date"], "2026-12-13");
    assert_eq!(fs["events"][2]["time"], "07:00:00");

    let csv = export::write(&s, Format::CsvLong, t0(), "x").unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "datetime,time_s,location_id,parameter_id,value,unit"
    );
    assert_eq!(lines.len(), 1 + 3 * s.len());
    assert!(
        lines.contains(&"2026-12-13T06:00:08.500Z,8.5,toe,safety_factor,,-"),
        "a missing value is an empty cell"
    );
    assert!(lines.contains(&"2026-12-13T07:00:00Z,3600,structure,uplift_force,70.25,kN/m"));
}

/// `levee export DIR --format F --t0 T -o FILE` writes what the library writes.
#[test]
fn export_command_writes_the_file() {
    let dir = std::env::temp_dir().join(format!("levee-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("probes.csv"), table()).unwrap();
    let out = dir.join("probes.pi.xml");
    let st = crate::common::levee()
        .arg("export")
        .arg(&dir)
        .args(["--format", "pi-xml", "--t0", "2026-12-13T06:00:00Z", "-o"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success());
    let want = export::export_dir(&dir, Format::PiXml, t0()).unwrap();
    assert_eq!(std::fs::read_to_string(&out).unwrap(), want);
    let bad = crate::common::levee()
        .arg("export")
        .arg(&dir)
        .args(["--format", "pi-xml", "--t0", "yesterday"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("RFC 3339"),
        "a bad T0 is named"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A probe table whose time is not a number, or so large that no date holds it, gives a clear
/// error from the library and from `levee export` (exit 1, no panic).
#[test]
fn a_damaged_time_is_an_error_not_a_panic() {
    let good = table();
    for bad_time in ["NaN", "1e19", "-1e300"] {
        let text = good.replacen("seepage,8,", &format!("seepage,{bad_time},"), 1);
        let s = export::series_of_csv(&text).unwrap();
        for f in [Format::PiXml, Format::PiJson, Format::CsvLong] {
            let err = export::write(&s, f, t0(), "x").unwrap_err().to_string();
            assert!(err.contains("is not a date and time"), "{bad_time}: {err}");
        }
        let dir = std::env::temp_dir().join(format!(
            "levee-export-bad-{}-{}",
            std::process::id(),
            bad_time.replace(['.', '-'], "_")
        ));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("probes.csv"), &text).unwrap();
        let out = crate::common::levee()
            .arg("export")
            .arg(&dir)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{bad_time}: {stderr}");
        assert!(stderr.contains("is not a date and time"), "{stderr}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
