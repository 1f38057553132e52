//! What a run reports: `summary.json` ([`Summary`], DESIGN §3.1, prototype units), the wall
//! time of each stage ([`StageTime`]) and the events ([`Event`]).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::placement;
use super::stage::Stage;

/// The kind of the event of the ground beside the structures first rising within one cell of
/// the fluid grid's top.
pub const GROUND_NEAR_GRID_TOP: &str = "ground_near_grid_top";
/// The kind of the event of the first significant settlement.
pub const FIRST_SETTLEMENT: &str = "first_settlement";
/// The kind of the event of complete failure.
pub const FAILURE: &str = "failure";

/// The kind of the event of a stage's end: `stage_end:<stage>`.
pub fn stage_end(stage: Stage) -> String {
    format!("stage_end:{stage}")
}

/// An event, with the head when it happened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// What happened.
    pub kind: String,
    /// Prototype time (s).
    pub time_s: f64,
    /// Head (m) at the time, when there is a structure and water.
    pub head_m: Option<f64>,
}

/// `summary.json` (DESIGN §3.1), prototype units.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// Head at the first significant settlement: the upstream level above the ground
    /// (`ground_level_m`, m).
    pub first_settlement_head_m: Option<f64>,
    /// The upstream level minus the downstream level then (m): the head difference H that the
    /// paper's figures are plotted against.
    pub first_settlement_head_difference_m: Option<f64>,
    /// Head at complete failure: the upstream level above the ground (m).
    pub failure_head_m: Option<f64>,
    /// The upstream minus the downstream level then (m).
    pub failure_head_difference_m: Option<f64>,
    /// Critical gradient at the toe at the start of the rise.
    pub initial_critical_gradient_toe: Option<f64>,
    /// Safety factor at the first significant settlement.
    pub safety_factor_at_first_settlement: Option<f64>,
    /// Smallest safety factor.
    pub min_safety_factor: Option<f64>,
    /// Head at the smallest safety factor: the upstream level above the ground (m).
    pub min_safety_factor_head_m: Option<f64>,
    /// The upstream minus the downstream level then (m).
    pub min_safety_factor_head_difference_m: Option<f64>,
    /// The ground under the first structure's footprint (m above the floor), the reference
    /// of the heads: the surface grains' tops there ([`placement`]).
    pub ground_level_m: Option<f64>,
    /// How each structure was placed and seated.
    pub placement: Vec<placement::PlacementReport>,
    /// How far the structure settled (m, down positive) while the water's load came in, from
    /// its seated pose to the submerged equilibrium; settlements, displacements and tilts of
    /// the probes are measured from that equilibrium.
    pub wetting_settlement_m: Option<f64>,
    /// How far it turned then (degrees).
    pub wetting_tilt_deg: Option<f64>,
    /// Settlement at the end (m).
    pub final_settlement_m: Option<f64>,
    /// Tilt at the end since the submerged equilibrium (degrees; the probes' `tilt_deg`).
    pub final_tilt_deg: Option<f64>,
    /// Tilt at the end from the level orientation as placed (degrees; the probes'
    /// `absolute_tilt_deg`, the rotation of `/tf`).
    #[serde(default)]
    pub final_absolute_tilt_deg: Option<f64>,
    /// The thresholds the first settlement and the failure were judged on (the scenario's
    /// `failure`).
    #[serde(default)]
    pub failure_criteria: Option<crate::scenario::spec::Failure>,
    /// The prepared deposit the run started from (`reused`) or prepared and stored; none when
    /// the run keeps no deposits. (Always written: checkpoints hold the summary in a format
    /// without field names.)
    #[serde(default)]
    pub deposit: Option<super::deposit::DepositUse>,
    /// The packing the preparation left, at the end of the structures' seating (none without
    /// a structure). (Always written, as `deposit`.)
    #[serde(default)]
    pub packing: Option<super::packing::Packing>,
    /// Grains.
    pub particles: usize,
    /// DEM steps.
    pub dem_steps: u64,
    /// Fluid steps.
    pub fluid_steps: u64,
    /// DEM step (model s).
    pub dem_dt_s: f64,
    /// Model time simulated (s).
    pub model_time_s: f64,
    /// Wall time (s).
    pub wall_time_s: f64,
    /// Each stage with its wall time (s).
    pub stages: Vec<StageTime>,
    /// The events.
    pub events: Vec<Event>,
    /// The centrifuge factor table (model / prototype).
    pub scaling: BTreeMap<String, f64>,
    /// Hash of the final particle state (for resume and determinism checks).
    pub final_state_hash: String,
    /// Whether every stage ran (false when stopped after a stage).
    pub completed: bool,
    /// Simulation-thread time spent handing output to the writer thread in this invocation
    /// (s): encoding particle frames and poses, queueing messages (probe sampling excluded).
    pub output_s: f64,
    /// Simulation-thread time spent computing the probe samples (s).
    pub sampling_s: f64,
    /// The wet stages' wall time in the DEM substeps (s, every thread at work), in the fluid
    /// steps and in the coupling (averaging the grains onto the cells and the structure's
    /// cover of them, on one thread; the drag and pressure forces, in parallel).
    #[serde(default)]
    pub wet_split_s: WetSplit,
    /// Grains whose centre is inside a box structure at the end (0 in a sound run: a grain
    /// there passed through the body); none without a box structure.
    #[serde(default)]
    pub grains_inside_structures: Option<usize>,
    /// The largest face Courant number `|u| Δt / h` of the run's fluid steps (the fluid
    /// refuses a step above [`crate::physics::fluid::MAX_COURANT`], 1); none for a run that
    /// took no fluid step.
    #[serde(default)]
    pub max_fluid_courant: Option<f64>,
}

/// Where the wet stages' wall time went (s).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WetSplit {
    /// The DEM substeps.
    pub dem_s: f64,
    /// The fluid steps (the pressure solve and the velocity update, on one thread).
    pub fluid_s: f64,
    /// The coupling: averaging, the structure's cover of the cells, the fluid's forces.
    pub coupling_s: f64,
}

/// A stage's wall time.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageTime {
    /// The stage.
    pub stage: Stage,
    /// Wall time (s).
    pub wall_s: f64,
    /// Model time at its end (s).
    pub model_time_end_s: f64,
}
