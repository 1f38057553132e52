//! `levee fews-adapter`: the execute step of a Delft-FEWS General Adapter run.
//!
//! FEWS exports a PI run file (`pi_run.xml`: time zero, work directory, input and output
//! files, properties) and the input time series as PI-XML, then calls the adapter. levee reads
//! the upstream water level series the run file points to, makes it the scenario's upstream
//! hydrograph (the rise stage starts at FEWS's time zero), runs the simulation in the work
//! directory, and writes the probe series as PI-XML (timed so that the rise start is time zero)
//! and the diagnostics as `pi_diag.xml`. A failure is written to the diagnostics as an error
//! line and the adapter exits non-zero, as the General Adapter expects.
//!
//! The run file's properties:
//! - `scenario` (required): the scenario document, relative to the work directory;
//! - `upstream_location`, `upstream_parameter` (optional): which input series is the upstream
//!   water level (the first series by default);
//! - `floor_elevation_m` (optional, 0 by default): the elevation of the model's floor in the
//!   series' datum (levels in the scenario are heights above the floor).

use std::path::{Path, PathBuf};

use super::error::{Result, ToolError, report};

use crate::run::{Progress, RunOptions};
use crate::scenario::{Limits, Scenario};
use crate::tools::export::{self, Format};

const PI: &str = "http://www.wldelft.nl/fews/PI";

/// What the PI run file says.
#[derive(Clone, Debug, Default)]
pub struct RunInfo {
    /// Time zero (UTC).
    pub time0: Option<jiff::Timestamp>,
    /// Work directory.
    pub work_dir: PathBuf,
    /// Input time series files.
    pub inputs: Vec<PathBuf>,
    /// Where the probe series go.
    pub output: Option<PathBuf>,
    /// Where the diagnostics go.
    pub diagnostics: Option<PathBuf>,
    /// The `<properties>`.
    pub properties: Vec<(String, String)>,
}

impl RunInfo {
    fn property(&self, key: &str) -> Option<&str> {
        self.properties
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

fn child<'a>(n: roxmltree::Node<'a, 'a>, name: &str) -> Option<roxmltree::Node<'a, 'a>> {
    n.children()
        .find(|c| c.is_element() && c.tag_name().name() == name)
}

fn children<'a>(
    n: roxmltree::Node<'a, 'a>,
    name: &'a str,
) -> impl Iterator<Item = roxmltree::Node<'a, 'a>> + 'a {
    n.children()
        .filter(move |c| c.is_element() && c.tag_name().name() == name)
}

/// A PI date and time (`date="2026-12-13" time="06:00:00"`) in a file of `tz` hours' offset.
fn pi_time(n: roxmltree::Node<'_, '_>, tz_hours: f64) -> Result<jiff::Timestamp> {
    let date = n
        .attribute("date")
        .ok_or_else(|| ToolError::invalid(format!("<{}> has no date", n.tag_name().name())))?;
    let time = n.attribute("time").unwrap_or("00:00:00");
    let t: jiff::Timestamp = format!("{date}T{time}Z")
        .parse()
        .map_err(|e| ToolError::invalid(format!("{date} {time} is not a PI date and time: {e}")))?;
    let offset = jiff::SignedDuration::try_from_secs_f64(tz_hours * 3600.0)
        .map_err(|e| ToolError::invalid(format!("a time zone of {tz_hours} hours: {e}")))?;
    t.checked_sub(offset)
        .map_err(|e| ToolError::invalid(format!("{date} {time}: {e}")))
}

fn time_zone(root: roxmltree::Node<'_, '_>) -> Result<f64> {
    match child(root, "timeZone").and_then(|n| n.text()) {
        Some(t) => t.trim().parse().map_err(|e| {
            ToolError::invalid(format!("timeZone {t:?} is not a number of hours: {e}"))
        }),
        None => Ok(0.0),
    }
}

/// Reads a PI run file; paths in it are taken relative to the work directory (and that one
/// relative to the run file's folder).
pub fn read_run_info(path: &Path) -> Result<RunInfo> {
    let text = crate::files::read_text_limited(path, crate::files::MAX_TABLE_BYTES, "PI run file")?;
    let doc = roxmltree::Document::parse(&text)
        .map_err(|e| ToolError::invalid(format!("{} is not XML: {e}", path.display())))?;
    let root = doc.root_element();
    if root.tag_name().name() != "Run" || root.tag_name().namespace() != Some(PI) {
        return Err(ToolError::invalid(format!(
            "{} is not a PI run file (a <Run> in {PI})",
            path.display()
        )));
    }
    let tz = time_zone(root)?;
    let base = path.parent().unwrap_or(Path::new("."));
    let work_dir = match child(root, "workDir").and_then(|n| n.text()) {
        Some(w) => base.join(w.trim()),
        None => base.to_path_buf(),
    };
    let file = |n: roxmltree::Node<'_, '_>| n.text().map(|t| work_dir.join(t.trim()));
    let mut info = RunInfo {
        time0: child(root, "time0").map(|n| pi_time(n, tz)).transpose()?,
        inputs: children(root, "inputTimeSeriesFile")
            .filter_map(file)
            .collect(),
        output: children(root, "outputTimeSeriesFile").find_map(file),
        diagnostics: child(root, "outputDiagnosticFile").and_then(file),
        work_dir: work_dir.clone(),
        properties: Vec::new(),
    };
    if let Some(p) = child(root, "properties") {
        for e in p.children().filter(|c| c.is_element()) {
            if let (Some(k), Some(v)) = (e.attribute("key"), e.attribute("value")) {
                info.properties.push((k.to_string(), v.to_string()));
            }
        }
    }
    Ok(info)
}

/// One input series: location, parameter and `(time, value)` events (missing values left
/// out).
#[derive(Clone, Debug)]
pub struct InputSeries {
    /// FEWS location id.
    pub location_id: String,
    /// FEWS parameter id.
    pub parameter_id: String,
    /// Events.
    pub events: Vec<(jiff::Timestamp, f64)>,
}

/// Reads the series of a PI-XML time series file.
pub fn read_series(path: &Path) -> Result<Vec<InputSeries>> {
    let text = crate::files::read_text_limited(
        path,
        crate::files::MAX_TABLE_BYTES,
        "PI time series file",
    )?;
    let doc = roxmltree::Document::parse(&text)
        .map_err(|e| ToolError::invalid(format!("{} is not XML: {e}", path.display())))?;
    let root = doc.root_element();
    if root.tag_name().name() != "TimeSeries" {
        return Err(ToolError::invalid(format!(
            "{} is not a PI time series file",
            path.display()
        )));
    }
    let tz = time_zone(root)?;
    let mut out = Vec::new();
    for s in children(root, "series") {
        let h =
            child(s, "header").ok_or_else(|| ToolError::invalid("a <series> without <header>"))?;
        let text_of = |name: &str| {
            child(h, name)
                .and_then(|n| n.text())
                .map(|t| t.trim().to_string())
        };
        let miss: Option<f64> = text_of("missVal").and_then(|t| t.parse().ok());
        let mut events = Vec::new();
        for e in children(s, "event") {
            let t = pi_time(e, tz)?;
            let v: f64 = e
                .attribute("value")
                .ok_or_else(|| ToolError::invalid("an <event> without a value"))?
                .parse()
                .map_err(|err| {
                    ToolError::invalid(format!("event value {:?}: {err}", e.attribute("value")))
                })?;
            if v.is_nan() || Some(v) == miss {
                continue;
            }
            events.push((t, v));
        }
        out.push(InputSeries {
            location_id: text_of("locationId").unwrap_or_default(),
            parameter_id: text_of("parameterId").unwrap_or_default(),
            events,
        });
    }
    Ok(out)
}

/// Writes a PI diagnostics file: `(level, text)` lines, level 0 fatal, 1 error, 2 warning,
/// 3 info, 4 debug.
pub fn write_diag(path: &Path, lines: &[(u8, String)]) -> Result<()> {
    let mut x = String::from(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<Diag xmlns=\"http://www.wldelft.nl/fews/PI\" \
         xmlns:xsi=\"http://www.w3.org/2001/XMLSchema-instance\" \
         xsi:schemaLocation=\"http://www.wldelft.nl/fews/PI \
         http://fews.wldelft.nl/schemas/version1.0/pi-schemas/pi_diag.xsd\" version=\"1.2\">\n",
    );
    for (level, text) in lines {
        x.push_str(&format!(
            "  <line level=\"{level}\" description=\"{}\"/>\n",
            export::xml_escape(text)
        ));
    }
    x.push_str("</Diag>\n");
    std::fs::write(path, x).map_err(ToolError::io("writing", path))
}

/// The outcome of an adapter run.
#[derive(Clone, Debug)]
pub struct AdapterRun {
    /// The run folder (in the work directory).
    pub out_dir: PathBuf,
    /// The probe series file written.
    pub output: PathBuf,
    /// Hydrograph points taken from the input.
    pub points: usize,
    /// The diagnostics written (also on success).
    pub diagnostics: Vec<(u8, String)>,
}

/// Runs the adapter for the PI run file at `run_file` with `threads` threads. On an error the
/// diagnostics file (when the run file names one) holds the error, and the error is returned.
pub fn adapter(run_file: &Path, threads: usize) -> Result<AdapterRun> {
    let info = read_run_info(run_file)?;
    let mut diag: Vec<(u8, String)> = Vec::new();
    let r = adapter_inner(&info, threads, &mut diag);
    if let Err(e) = &r {
        diag.push((1, report(e)));
    }
    if let Some(d) = &info.diagnostics {
        write_diag(d, &diag)?;
    }
    r.map(|(out_dir, output, points)| AdapterRun {
        out_dir,
        output,
        points,
        diagnostics: diag,
    })
}

fn adapter_inner(
    info: &RunInfo,
    threads: usize,
    diag: &mut Vec<(u8, String)>,
) -> Result<(PathBuf, PathBuf, usize)> {
    let time0 = info
        .time0
        .ok_or_else(|| ToolError::invalid("the run file has no <time0>"))?;
    let output = info
        .output
        .clone()
        .ok_or_else(|| ToolError::invalid("the run file has no <outputTimeSeriesFile>"))?;
    let scenario_path = info.work_dir.join(
        info.property("scenario")
            .ok_or_else(|| ToolError::invalid("the run file's properties have no \"scenario\" (the scenario document, relative to the work directory)"))?,
    );
    let points = upstream_hydrograph(info, time0, diag)?;
    let (s, bytes) = scenario_with_hydrograph(&scenario_path, &points)?;
    let out_dir = info.work_dir.join("levee-run");
    std::fs::create_dir_all(&out_dir).map_err(ToolError::io("creating", &out_dir))?;
    let written = out_dir.join("scenario.json");
    std::fs::write(&written, &bytes).map_err(ToolError::io("writing", &written))?;
    let opts = RunOptions {
        submitted: Some(bytes),
        threads,
        ..RunOptions::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| ToolError::invalid(format!("starting the thread pool: {e}")))?;
    let summary = pool.install(|| crate::run::run(&s, &out_dir, &opts, &mut |_: &Progress| {}))?;
    let rise_start = summary
        .events
        .iter()
        .find(|e| e.kind == crate::run::summary::stage_end(crate::run::Stage::Seepage))
        .map_or(0.0, |e| e.time_s);
    // the probe times are prototype seconds from the start of the run; the rise starts at
    // FEWS's time zero
    let t0 = time0
        .checked_sub(
            jiff::SignedDuration::try_from_secs_f64(rise_start)
                .map_err(|e| ToolError::invalid(format!("the rise's start {rise_start} s: {e}")))?,
        )
        .map_err(|e| ToolError::invalid(e.to_string()))?;
    let xml = export::export_dir(&out_dir, Format::PiXml, t0)?;
    std::fs::write(&output, xml).map_err(ToolError::io("writing", &output))?;
    diag.push((
        3,
        format!(
            "{}: {} grains, {} DEM steps in {:.1} s; failure {}; first settlement {}",
            summary.scenario,
            summary.particles,
            summary.dem_steps,
            summary.wall_time_s,
            summary
                .failure_head_m
                .map_or("not reached".to_string(), |h| format!(
                    "at a head of {h:.3} m"
                )),
            summary
                .first_settlement_head_m
                .map_or("not reached".to_string(), |h| format!(
                    "at a head of {h:.3} m"
                )),
        ),
    ));
    diag.push((3, format!("probe series written to {}", output.display())));
    Ok((out_dir, output, points.len()))
}

/// The upstream level's hydrograph from the run's input series (the one at the run file's
/// `upstream_location` and `upstream_parameter`, any when they are not given): its values
/// from `time0` on, as heights above the floor (less `floor_elevation_m`), in seconds from
/// `time0`. At least two points.
fn upstream_hydrograph(
    info: &RunInfo,
    time0: jiff::Timestamp,
    diag: &mut Vec<(u8, String)>,
) -> Result<Vec<serde_json::Value>> {
    let floor: f64 = match info.property("floor_elevation_m") {
        Some(v) => v.parse().map_err(|e| {
            ToolError::invalid(format!("floor_elevation_m {v:?} is not a number: {e}"))
        })?,
        None => 0.0,
    };
    let mut all = Vec::new();
    for f in &info.inputs {
        all.extend(read_series(f)?);
    }
    let (loc, par) = (
        info.property("upstream_location"),
        info.property("upstream_parameter"),
    );
    let series = all
        .iter()
        .find(|s| {
            loc.is_none_or(|l| s.location_id == l) && par.is_none_or(|p| s.parameter_id == p)
        })
        .ok_or_else(|| {
            let have: Vec<String> = all
                .iter()
                .map(|s| format!("{}/{}", s.location_id, s.parameter_id))
                .collect();
            ToolError::invalid(format!(
                "no input series for the upstream level (location {}, parameter {}); the inputs hold [{}]",
                loc.unwrap_or("any"),
                par.unwrap_or("any"),
                have.join(", ")
            ))
        })?;
    let points: Vec<serde_json::Value> = series
        .events
        .iter()
        .filter(|(t, _)| *t >= time0)
        .map(|(t, v)| {
            let dt = t.duration_since(time0).as_secs_f64();
            serde_json::json!({ "time_s": dt, "level_m": v - floor })
        })
        .collect();
    if points.len() < 2 {
        return Err(ToolError::invalid(format!(
            "the upstream series {}/{} has {} values at or after time0 {time0}; the hydrograph needs two",
            series.location_id,
            series.parameter_id,
            points.len()
        )));
    }
    diag.push((
        3,
        format!(
            "upstream hydrograph from {}/{}: {} points over {:.0} s from time0 {time0}",
            series.location_id,
            series.parameter_id,
            points.len(),
            points
                .last()
                .and_then(|p| p["time_s"].as_f64())
                .unwrap_or(0.0)
        ),
    ));
    Ok(points)
}

/// The scenario document at `path` with its upstream level driven by the hydrograph
/// `points` (from the first point's level), checked; and its bytes.
fn scenario_with_hydrograph(
    scenario_path: &Path,
    points: &[serde_json::Value],
) -> Result<(Scenario, Vec<u8>)> {
    let text = crate::files::read_text_limited(
        scenario_path,
        crate::files::MAX_SCENARIO_BYTES,
        "scenario",
    )?;
    let mut doc: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| ToolError::invalid(format!("{} is not JSON: {e}", scenario_path.display())))?;
    let up = doc
        .pointer_mut("/water_levels/upstream")
        .and_then(|u| u.as_object_mut())
        .ok_or_else(|| {
            ToolError::invalid(format!(
                "{} has no /water_levels/upstream to drive",
                scenario_path.display()
            ))
        })?;
    up.remove("rise_rate_pa_s");
    up.remove("max_m");
    up.insert("initial_m".into(), points[0]["level_m"].clone());
    up.insert(
        "hydrograph".into(),
        serde_json::Value::Array(points.to_vec()),
    );
    let bytes = serde_json::to_vec_pretty(&doc).expect("a JSON value always serialises");
    let s = Scenario::parse(&bytes, &Limits::default()).map_err(|e| {
        ToolError::invalid(format!(
            "the scenario with the FEWS hydrograph is not valid:\n{e}"
        ))
    })?;
    Ok((s, bytes))
}
