//! The state of a run between steps: what a checkpoint saves ([`RunState`]) so that a resumed
//! run goes on bitwise as if it had not stopped.

use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::checkpoint::{self, CheckpointError};
use super::probes::ProbeSample;
use super::stage::Stage;
use super::summary::Summary;
use crate::physics::PhysicsError;
use crate::physics::coupling::CoupledWorld;
use crate::physics::world::{SphereSpec, World};
use crate::scenario::Scenario;

/// The model time (s) at which a checkpoint of a run was saved.
pub fn checkpoint_model_time(path: &Path) -> Result<f64, CheckpointError> {
    let st: RunState = checkpoint::load(path)?;
    Ok(st.model_time())
}

/// The world of a run: DEM alone until the water comes in, then coupled.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) enum Phase {
    Dry(Box<World>),
    Wet(Box<CoupledWorld>),
    /// Only while the dry world is being moved into the coupled one.
    Moving,
}

impl Phase {
    /// The DEM world, in either phase.
    pub(crate) fn dem(&self) -> Option<&World> {
        match self {
            Phase::Dry(w) => Some(w),
            Phase::Wet(c) => Some(&c.dem),
            Phase::Moving => None,
        }
    }
}

/// The structure's reference pose: position and orientation.
pub(crate) type Pose = (Vector3<f64>, UnitQuaternion<f64>);

/// Everything a run needs to continue: saved in checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct RunState {
    /// The stage to run next (or in progress); `None` once every stage ran.
    pub(crate) stage: Option<Stage>,
    pub(crate) phase: Phase,
    /// Model time and DEM steps of worlds replaced by a rebuild.
    pub(crate) time_offset: f64,
    pub(crate) steps_offset: u64,
    /// Ground height (model m) and the structure's reference pose: seated, then the submerged
    /// equilibrium once the water's load is in.
    pub(crate) ground: f64,
    pub(crate) pose0: Pose,
    /// The structure's orientation as placed, level as built (what its absolute tilt is
    /// measured from).
    pub(crate) built: UnitQuaternion<f64>,
    pub(crate) seepage_end: Option<f64>,
    pub(crate) next_probe: f64,
    /// Model time of the next particle frame.
    pub(crate) next_frame: f64,
    pub(crate) rise_start: Option<f64>,
    pub(crate) first_settlement: bool,
    pub(crate) failed: bool,
    /// The smallest safety factor of the rise, with the head and the head difference then.
    pub(crate) min_fs: Option<(f64, f64, f64)>,
    /// The world time at which the settling stage in progress began, when a checkpoint was
    /// saved inside it (a resume goes on from there).
    pub(crate) settle_from: Option<f64>,
    pub(crate) samples: Vec<ProbeSample>,
    pub(crate) summary: Summary,
    /// Grain specifications (for rebuilding the world with the structure).
    pub(crate) specs: Vec<SphereSpec>,
}

impl RunState {
    /// The state of a run that starts: the scenario's grains in a dry world.
    pub(crate) fn start(s: &Scenario, specs: Vec<SphereSpec>, world: World) -> Self {
        RunState {
            stage: Some(Stage::Settle1g),
            phase: Phase::Dry(Box::new(world)),
            time_offset: 0.0,
            steps_offset: 0,
            ground: 0.0,
            pose0: (Vector3::zeros(), UnitQuaternion::identity()),
            built: UnitQuaternion::identity(),
            seepage_end: None,
            next_probe: 0.0,
            next_frame: 0.0,
            rise_start: None,
            first_settlement: false,
            failed: false,
            min_fs: None,
            settle_from: None,
            samples: Vec::new(),
            summary: Summary {
                scenario: s.spec.name.clone(),
                particles: specs.len(),
                dem_dt_s: s.dem_dt_s,
                failure_criteria: Some(s.spec.failure.clone()),
                scaling: s
                    .scaling
                    .table()
                    .into_iter()
                    .map(|f| (f.quantity.to_string(), f.model_over_prototype))
                    .collect(),
                ..Summary::default()
            },
            specs,
        }
    }

    /// Model time since the run's start (s): the replaced worlds' and the current one's.
    pub(crate) fn model_time(&self) -> f64 {
        self.time_offset
            + match &self.phase {
                Phase::Dry(w) => w.time(),
                Phase::Wet(c) => c.time(),
                Phase::Moving => 0.0,
            }
    }

    /// The scenario's DEM step, where it gives one, and its fluid substeps, for a run that
    /// starts from a checkpoint made with others (a study of the step from one settled
    /// deposit). The automatic step is left as the checkpoint has it: the same grains give the
    /// same step, and a resumed run must go on bitwise as it was.
    pub(crate) fn apply_steps(&mut self, s: &Scenario) -> Result<(), PhysicsError> {
        let sub = s.spec.dem.fluid_substeps;
        let dt = s.spec.dem.dt_s;
        match &mut self.phase {
            Phase::Dry(w) => {
                if let Some(dt) = dt.filter(|&dt| dt != w.dt()) {
                    w.set_dt(dt)?;
                }
            }
            Phase::Wet(c) => {
                let dt = dt.unwrap_or(c.dem.dt());
                if dt != c.dem.dt() || sub != c.substeps() {
                    c.set_steps(dt, sub)?;
                }
            }
            Phase::Moving => {}
        }
        if let Some(dt) = dt {
            self.summary.dem_dt_s = dt;
        }
        Ok(())
    }
}
