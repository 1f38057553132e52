//! A checked scenario's times, loads and levels in model units, resolved once
//! ([`ModelSchedule`]): the runner reads these and never converts a prototype value itself.

use super::Scenario;
use super::scaling::Scaling;
use super::spec::{Spec, WaterLevel};
use crate::constants::STANDARD_GRAVITY;

/// A water level at one time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Level {
    /// Height above the floor (prototype m), for the probes.
    pub prototype_m: f64,
    /// Height above the floor (model m), for the fluid.
    pub model_m: f64,
    /// Whether the rise has reached its end (the maximum, or the hydrograph's last point).
    pub at_end: bool,
}

/// One water level over the run.
#[derive(Clone, Debug, PartialEq)]
pub struct LevelSchedule {
    level: WaterLevel,
    /// Prototype ρ g of the pore fluid (Pa/m): a rise rate in Pa/s over it is m/s.
    rho_g: f64,
    scaling: Scaling,
}

impl LevelSchedule {
    /// The level before the rise.
    pub fn initial(&self) -> Level {
        self.level_at(self.level.initial_m, false)
    }

    fn level_at(&self, prototype_m: f64, at_end: bool) -> Level {
        Level {
            prototype_m,
            model_m: self.scaling.length_to_model(prototype_m),
            at_end,
        }
    }

    /// Whether it changes during the rise.
    pub fn varies(&self) -> bool {
        self.level.varies()
    }

    /// The level `t` model seconds into the rise.
    pub fn during_rise(&self, t: f64) -> Level {
        let (h, at_end) = self
            .level
            .level_during_rise(self.scaling.time_to_prototype(t), self.rho_g);
        self.level_at(h, at_end)
    }
}

/// The model-unit schedule of a checked scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelSchedule {
    /// Gravity of the spun model, N g (m/s²).
    pub gravity: f64,
    /// Interval between probe samples (model s).
    pub probe_interval_s: f64,
    /// The settling stages' time limit (model s).
    pub settle_max_time_s: f64,
    /// Length of the seepage stage (model s).
    pub seepage_time_s: f64,
    /// Interval between particle frames (model s).
    pub particles_interval_s: f64,
    /// The fluid step (model s): the DEM step times the substeps.
    pub fluid_dt_s: f64,
    /// Specific gravity of the grains, G_s.
    pub specific_gravity: f64,
    /// The water levels, in the order of the fluid's level boundaries.
    pub levels: Vec<LevelSchedule>,
    /// Which level is the upstream one: the one named `upstream`, else the first that varies.
    pub upstream: Option<usize>,
    /// Which level is named `downstream`.
    pub downstream: Option<usize>,
    /// Prototype seconds the longest rise takes.
    pub rise_duration_s: f64,
}

impl ModelSchedule {
    /// The schedule of `spec` at the given DEM step (model s).
    pub fn new(spec: &Spec, dem_dt_s: f64) -> Self {
        let scaling = Scaling::new(spec.centrifuge.g_level);
        let t = |x: f64| scaling.time_to_model(x);
        let rho_g = spec.pore_fluid.density_kg_m3 * STANDARD_GRAVITY;
        let names: Vec<&String> = spec.water_levels.keys().collect();
        let levels: Vec<LevelSchedule> = spec
            .water_levels
            .values()
            .map(|w| LevelSchedule {
                level: w.clone(),
                rho_g,
                scaling,
            })
            .collect();
        ModelSchedule {
            gravity: spec.centrifuge.g_level * STANDARD_GRAVITY,
            probe_interval_s: t(spec.probes.interval_s),
            settle_max_time_s: t(spec.stages.settle_max_time_s),
            seepage_time_s: t(spec.stages.seepage_time_s),
            particles_interval_s: t(spec.output.particles_interval_s),
            fluid_dt_s: dem_dt_s * spec.dem.fluid_substeps as f64,
            specific_gravity: spec.soil.density_kg_m3 / spec.pore_fluid.density_kg_m3,
            upstream: names
                .iter()
                .position(|n| n.as_str() == "upstream")
                .or_else(|| levels.iter().position(|w| w.varies())),
            downstream: names.iter().position(|n| n.as_str() == "downstream"),
            rise_duration_s: spec
                .water_levels
                .values()
                .map(|w| w.rise_duration_s(rho_g))
                .fold(0.0, f64::max),
            levels,
        }
    }
}

impl Scenario {
    /// The fluid step (model s).
    pub fn fluid_dt_s(&self) -> f64 {
        self.model.fluid_dt_s
    }
}
