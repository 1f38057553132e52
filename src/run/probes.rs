//! One probe sample ([`ProbeSample`], prototype units) and the one table of its columns
//! ([`COLUMNS`]): name, unit, description and Delft-FEWS location and parameter of each.
//! Everything that lists the probe's fields derives from that table: the header and rows of
//! `probes.csv` ([`csv_header`], [`csv_row`]), the one reader of it ([`read_csv`]), the
//! column series of the service's `/probes` route ([`column_series`]), the export series
//! (`tools::export`) and the schema check (`api/schemas/probe.schema.json`, tested against
//! the struct and the table). The MCAP and live JSON come from the struct's `Serialize`.
//!
//! Adding a probe: a field here, a row in [`COLUMNS`], a property in the schema, and the
//! measurement in `src/run/measure.rs`.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::stage::Stage;

/// Points of the base pressure profile.
pub const PROFILE_POINTS: usize = 10;

/// A number that a human-readable format (JSON) holds as null where it is not finite
/// (serde_json writes NaN as null); a binary format (a checkpoint) keeps its bits.
fn nullable<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    if d.is_human_readable() {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    } else {
        f64::deserialize(d)
    }
}

/// A probe that a sample written without it did not measure.
fn not_measured() -> f64 {
    f64::NAN
}

/// Numbers of which a human-readable format holds the non-finite as null.
fn nullable_all<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    if d.is_human_readable() {
        let v = Vec::<Option<f64>>::deserialize(d)?;
        Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    } else {
        Vec::<f64>::deserialize(d)
    }
}

/// One probe sample, prototype units. It reads back from its JSON, where a value that is not
/// finite (no downstream level, no structure) is null.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ProbeSample {
    /// The stage it was taken in.
    pub stage: Stage,
    /// Prototype time since the start of the run (s).
    #[serde(deserialize_with = "nullable")]
    pub time_s: f64,
    /// Upstream level above the floor (m).
    #[serde(deserialize_with = "nullable")]
    pub upstream_level_m: f64,
    /// Downstream level above the floor (m).
    #[serde(deserialize_with = "nullable")]
    pub downstream_level_m: f64,
    /// Upstream level above the ground (m): the head.
    #[serde(deserialize_with = "nullable")]
    pub head_m: f64,
    /// Upstream minus downstream level (m).
    #[serde(deserialize_with = "nullable")]
    pub head_difference_m: f64,
    /// Uplift force on the base per metre of levee (kN/m).
    #[serde(deserialize_with = "nullable")]
    pub uplift_kn_per_m: f64,
    /// Pore pressure at ten points along the base, upstream to downstream (kPa).
    #[serde(deserialize_with = "nullable_all")]
    pub uplift_profile_kpa: Vec<f64>,
    /// Porosity of the toe cell.
    #[serde(deserialize_with = "nullable")]
    pub toe_porosity: f64,
    /// Critical gradient (G_s − 1)(1 − n) at the toe.
    #[serde(deserialize_with = "nullable")]
    pub critical_gradient_toe: f64,
    /// Upward exit gradient at the toe: the head drop over the top cell height Δz of soil just
    /// downstream of the structure, from Δz below the ground (interpolated between cell
    /// centres) to the ground, where the head is the tailwater level; over Δz.
    #[serde(deserialize_with = "nullable")]
    pub exit_gradient_toe: f64,
    /// i_c / i (null when the flow at the toe is not upward).
    pub safety_factor: Option<f64>,
    /// Structure settlement (m, down positive) since the submerged equilibrium at the end of
    /// the water's arrival (the seated pose before it).
    #[serde(deserialize_with = "nullable")]
    pub settlement_m: f64,
    /// Structure horizontal displacement (m, downstream positive).
    #[serde(deserialize_with = "nullable")]
    pub horizontal_displacement_m: f64,
    /// Structure rotation since the submerged equilibrium at the end of the water's arrival
    /// (degrees): the tilt that `failure.failure_tilt_deg` is judged on.
    #[serde(deserialize_with = "nullable")]
    pub tilt_deg: f64,
    /// Structure rotation from its orientation as placed, level as built (degrees): the
    /// rotation of `/tf`, which includes what seating and the water's arrival turned it.
    #[serde(default = "not_measured", deserialize_with = "nullable")]
    pub absolute_tilt_deg: f64,
    /// Upward flow out of the ground downstream of the structure, per metre (m³/s/m).
    #[serde(deserialize_with = "nullable")]
    pub discharge_m3_s_per_m: f64,
    /// Kinetic energy of the grains (model J).
    #[serde(deserialize_with = "nullable")]
    pub kinetic_energy_j: f64,
    /// Mean contacts per grain.
    #[serde(deserialize_with = "nullable")]
    pub coordination: f64,
    /// Grains whose centre lies outside the fluid grid (above its top): they feel buoyancy
    /// under the free water and nothing above it, and count in no cell.
    pub grains_outside_grid: u64,
    /// The highest ground beside the structures (m above the floor): the mean of the highest
    /// grain tops across the width, in the highest strip two mean diameters wide along x.
    #[serde(deserialize_with = "nullable")]
    pub highest_ground_m: f64,
}

impl ProbeSample {
    /// A sample of `stage` at `time_s` with every measurement zero and no profile.
    pub fn new(stage: Stage, time_s: f64) -> Self {
        ProbeSample {
            stage,
            time_s,
            ..ProbeSample::default()
        }
    }
}

/// How a column holds its value, with the accessors of its field.
#[derive(Clone, Copy)]
pub enum Field {
    /// The stage (text).
    Stage,
    /// A number (NaN where there is none).
    Number(fn(&ProbeSample) -> f64, fn(&mut ProbeSample) -> &mut f64),
    /// A number that may be absent (an empty CSV cell, JSON null).
    Optional(
        fn(&ProbeSample) -> Option<f64>,
        fn(&mut ProbeSample) -> &mut Option<f64>,
    ),
    /// A count.
    Count(fn(&ProbeSample) -> u64, fn(&mut ProbeSample) -> &mut u64),
    /// Point `k` of the base pressure profile.
    Profile(usize),
}

/// One column of the probe table.
#[derive(Clone, Copy)]
pub struct Column {
    /// Name in `probes.csv` (the JSON field's, except the profile's points).
    pub name: &'static str,
    /// Unit (`-` for a ratio, empty for text).
    pub unit: &'static str,
    /// What it is.
    pub description: &'static str,
    /// Delft-FEWS location and parameter of its export series, when it has one.
    pub fews: Option<(&'static str, &'static str)>,
    /// The field.
    pub field: Field,
}

macro_rules! column {
    ($name:ident, $kind:ident, $unit:expr, $fews:expr, $desc:expr) => {
        Column {
            name: stringify!($name),
            unit: $unit,
            description: $desc,
            fews: $fews,
            field: Field::$kind(|p| p.$name, |p| &mut p.$name),
        }
    };
}

macro_rules! profile_point {
    ($k:expr, $name:expr, $loc:expr) => {
        Column {
            name: $name,
            unit: "kPa",
            description: "Pore pressure under the base at one of ten points, upstream (0) to \
                          downstream (9).",
            fews: Some(($loc, "uplift_pressure")),
            field: Field::Profile($k),
        }
    };
}

/// The columns of `probes.csv`, in order: the sample's fields, then the base profile's points
/// `uplift_p0_kpa` (upstream) to `uplift_p9_kpa`.
pub const COLUMNS: [Column; 20 + PROFILE_POINTS] = [
    Column {
        name: "stage",
        unit: "",
        description: "The stage the sample was taken in.",
        fews: None,
        field: Field::Stage,
    },
    column!(
        time_s,
        Number,
        "s",
        None,
        "Prototype time since the start of the run."
    ),
    column!(
        upstream_level_m,
        Number,
        "m",
        Some(("upstream", "water_level")),
        "Upstream level above the floor."
    ),
    column!(
        downstream_level_m,
        Number,
        "m",
        Some(("downstream", "water_level")),
        "Downstream level above the floor."
    ),
    column!(
        head_m,
        Number,
        "m",
        Some(("upstream", "head_above_ground")),
        "Upstream level above the ground."
    ),
    column!(
        head_difference_m,
        Number,
        "m",
        Some(("structure", "head_difference")),
        "Upstream minus downstream level."
    ),
    column!(
        uplift_kn_per_m,
        Number,
        "kN/m",
        Some(("structure", "uplift_force")),
        "Uplift force on the base per metre of levee."
    ),
    column!(
        toe_porosity,
        Number,
        "-",
        Some(("toe", "porosity")),
        "Porosity of the fluid cell just downstream of the structure that holds the ground."
    ),
    column!(
        critical_gradient_toe,
        Number,
        "-",
        Some(("toe", "critical_gradient")),
        "(G_s − 1)(1 − n) with the toe porosity."
    ),
    column!(
        exit_gradient_toe,
        Number,
        "-",
        Some(("toe", "exit_gradient")),
        "Upward exit gradient at the toe over the top cell height of soil."
    ),
    column!(
        safety_factor,
        Optional,
        "-",
        Some(("toe", "safety_factor")),
        "Critical over exit gradient; empty when the flow at the toe is not upward."
    ),
    column!(
        settlement_m,
        Number,
        "m",
        Some(("structure", "settlement")),
        "Structure settlement since the submerged equilibrium, down positive."
    ),
    column!(
        horizontal_displacement_m,
        Number,
        "m",
        Some(("structure", "horizontal_displacement")),
        "Structure horizontal displacement, downstream positive."
    ),
    column!(
        tilt_deg,
        Number,
        "deg",
        Some(("structure", "tilt")),
        "Structure rotation since the submerged equilibrium (the failure criterion's tilt)."
    ),
    column!(
        absolute_tilt_deg,
        Number,
        "deg",
        Some(("structure", "absolute_tilt")),
        "Structure rotation from its level orientation as placed (the rotation of /tf)."
    ),
    column!(
        discharge_m3_s_per_m,
        Number,
        "m3/s/m",
        Some(("structure", "seepage_discharge")),
        "Upward flow out of the ground downstream of the structure, per metre."
    ),
    column!(
        kinetic_energy_j,
        Number,
        "J",
        None,
        "Kinetic energy of the grains (model units)."
    ),
    column!(coordination, Number, "-", None, "Mean contacts per grain."),
    column!(
        grains_outside_grid,
        Count,
        "-",
        None,
        "Grains whose centre lies above the fluid grid's top."
    ),
    column!(
        highest_ground_m,
        Number,
        "m",
        None,
        "The highest ground beside the structures, above the floor."
    ),
    profile_point!(0, "uplift_p0_kpa", "base_p0"),
    profile_point!(1, "uplift_p1_kpa", "base_p1"),
    profile_point!(2, "uplift_p2_kpa", "base_p2"),
    profile_point!(3, "uplift_p3_kpa", "base_p3"),
    profile_point!(4, "uplift_p4_kpa", "base_p4"),
    profile_point!(5, "uplift_p5_kpa", "base_p5"),
    profile_point!(6, "uplift_p6_kpa", "base_p6"),
    profile_point!(7, "uplift_p7_kpa", "base_p7"),
    profile_point!(8, "uplift_p8_kpa", "base_p8"),
    profile_point!(9, "uplift_p9_kpa", "base_p9"),
];

/// The column called `name`.
pub fn column(name: &str) -> Option<&'static Column> {
    COLUMNS.iter().find(|c| c.name == name)
}

impl Column {
    /// The column's cell of `p` in `probes.csv`: numbers in Rust's shortest round-trip form,
    /// an absent value (or profile point) empty.
    pub fn write_cell(&self, p: &ProbeSample, out: &mut String) {
        let _ = match self.field {
            Field::Stage => write!(out, "{}", p.stage),
            Field::Number(get, _) => write!(out, "{}", get(p)),
            Field::Optional(get, _) => match get(p) {
                Some(v) => write!(out, "{v}"),
                None => Ok(()),
            },
            Field::Count(get, _) => write!(out, "{}", get(p)),
            Field::Profile(k) => match p.uplift_profile_kpa.get(k) {
                Some(v) => write!(out, "{v}"),
                None => Ok(()),
            },
        };
    }

    /// Sets the column's field of `p` from a CSV cell (an unreadable number reads as NaN, an
    /// empty optional one as absent).
    fn read_cell(&self, p: &mut ProbeSample, cell: &str) -> Result<(), ProbeTableError> {
        let number = |s: &str| s.parse::<f64>().unwrap_or(f64::NAN);
        match self.field {
            Field::Stage => {
                p.stage = cell
                    .parse()
                    .map_err(|e: super::stage::UnknownStage| ProbeTableError::Stage(e.0))?
            }
            Field::Number(_, set) => *set(p) = number(cell),
            Field::Optional(_, set) => *set(p) = (!cell.is_empty()).then(|| number(cell)),
            Field::Count(_, set) => *set(p) = cell.parse().unwrap_or(0),
            Field::Profile(k) => {
                if !cell.is_empty() {
                    if p.uplift_profile_kpa.len() <= k {
                        p.uplift_profile_kpa.resize(k + 1, f64::NAN);
                    }
                    p.uplift_profile_kpa[k] = number(cell);
                }
            }
        }
        Ok(())
    }

    /// The column's value of `p` as JSON: a number, null where there is none (absent or not
    /// finite), the stage as text.
    pub fn json(&self, p: &ProbeSample) -> Value {
        let num = |v: f64| {
            serde_json::Number::from_f64(v)
                .map(Value::Number)
                .unwrap_or(Value::Null)
        };
        match self.field {
            Field::Stage => Value::String(p.stage.name().to_string()),
            Field::Number(get, _) => num(get(p)),
            Field::Optional(get, _) => get(p).map_or(Value::Null, num),
            Field::Count(get, _) => Value::from(get(p)),
            Field::Profile(k) => p
                .uplift_profile_kpa
                .get(k)
                .copied()
                .map_or(Value::Null, num),
        }
    }

    /// The column's value of `p` as a number (NaN where there is none; the stage's index).
    pub fn number(&self, p: &ProbeSample) -> f64 {
        match self.field {
            Field::Stage => p.stage as usize as f64,
            Field::Number(get, _) => get(p),
            Field::Optional(get, _) => get(p).unwrap_or(f64::NAN),
            Field::Count(get, _) => get(p) as f64,
            Field::Profile(k) => p.uplift_profile_kpa.get(k).copied().unwrap_or(f64::NAN),
        }
    }
}

/// The header line of `probes.csv` (without the line end).
pub fn csv_header() -> String {
    COLUMNS.map(|c| c.name).join(",")
}

/// One row of `probes.csv` (without the line end).
pub fn csv_row(p: &ProbeSample) -> String {
    let mut out = String::with_capacity(320);
    for (i, c) in COLUMNS.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        c.write_cell(p, &mut out);
    }
    out
}

/// Why a probe table could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ProbeTableError {
    /// No header line.
    #[error("the probe table is empty")]
    Empty,
    /// A header without the time column.
    #[error("the probe table has no time_s column")]
    NoTime,
    /// A row naming no stage.
    #[error("the probe table names a stage {0:?} that does not exist")]
    Stage(String),
}

/// The samples of a probe table's text. Columns are found by their header's names (unknown
/// ones are ignored, missing ones read as zero or absent); a row with another number of cells
/// than the header (cut short by a running or killed run) is skipped.
pub fn read_csv(text: &str) -> Result<Vec<ProbeSample>, ProbeTableError> {
    let mut lines = text.lines();
    let head: Vec<Option<&'static Column>> = lines
        .next()
        .ok_or(ProbeTableError::Empty)?
        .split(',')
        .map(column)
        .collect();
    if !head.iter().flatten().any(|c| c.name == "time_s") {
        return Err(ProbeTableError::NoTime);
    }
    let mut out = Vec::new();
    for line in lines {
        if line.split(',').count() != head.len() {
            continue;
        }
        let mut p = ProbeSample::new(Stage::Seepage, 0.0);
        for (c, cell) in head.iter().zip(line.split(',')) {
            if let Some(c) = c {
                c.read_cell(&mut p, cell)?;
            }
        }
        out.push(p);
    }
    Ok(out)
}

/// Every column's values over `samples`, by column name (the service's `/probes` JSON).
pub fn column_series(samples: &[ProbeSample]) -> serde_json::Map<String, Value> {
    COLUMNS
        .iter()
        .map(|c| {
            let values = samples.iter().map(|p| c.json(p)).collect();
            (c.name.to_string(), Value::Array(values))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ProbeSample {
        ProbeSample {
            safety_factor: Some(1.25),
            uplift_profile_kpa: (0..PROFILE_POINTS).map(|k| 100.0 - k as f64).collect(),
            grains_outside_grid: 3,
            upstream_level_m: 10.7,
            ..ProbeSample::new(Stage::Rise, 8.5)
        }
    }

    #[test]
    fn a_row_reads_back_as_the_sample_it_was_written_from() {
        let mut p = sample();
        let mut q = ProbeSample::new(Stage::Seepage, 1.0);
        q.uplift_profile_kpa = vec![5.0; PROFILE_POINTS];
        p.head_m = 0.1 + 0.2;
        let text = format!("{}\n{}\n{}\n", csv_header(), csv_row(&p), csv_row(&q));
        assert_eq!(read_csv(&text).unwrap(), vec![p, q]);
    }

    #[test]
    fn rows_cut_short_are_skipped_and_bad_stages_refused() {
        let text = format!("{}\n{}\nrise,3\n", csv_header(), csv_row(&sample()));
        assert_eq!(read_csv(&text).unwrap().len(), 1);
        let bad = format!("{}\n{}\n", csv_header(), csv_row(&sample())).replace("rise,", "up,");
        assert!(matches!(read_csv(&bad), Err(ProbeTableError::Stage(s)) if s == "up"));
    }
}
