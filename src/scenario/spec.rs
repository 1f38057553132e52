//! The scenario document's types, one to one with `api/schemas/scenario.schema.json` (the
//! schema is checked first, so deserialising a document that passed it cannot fail on its
//! shape). Defaults are the schema's.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// A scenario document.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// Name of the simulation.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Random seed (deposit generation).
    #[serde(default = "one_u64")]
    pub seed: u64,
    /// Centrifuge.
    #[serde(default)]
    pub centrifuge: Centrifuge,
    /// The box (prototype m).
    pub domain: DomainSpec,
    /// The pore-water grid; none: a dry run.
    #[serde(default)]
    pub fluid_grid: Option<FluidGridSpec>,
    /// The grains.
    pub soil: Soil,
    /// The pore fluid.
    #[serde(default)]
    pub pore_fluid: PoreFluid,
    /// Rigid structures.
    #[serde(default)]
    pub structures: Vec<Structure>,
    /// Named water levels.
    #[serde(default)]
    pub water_levels: BTreeMap<String, WaterLevel>,
    /// Faces held at a water level.
    #[serde(default)]
    pub boundaries: Vec<Boundary>,
    /// Stage controls.
    #[serde(default)]
    pub stages: Stages,
    /// Probe sampling.
    #[serde(default)]
    pub probes: Probes,
    /// Failure thresholds.
    #[serde(default)]
    pub failure: Failure,
    /// Output intervals.
    #[serde(default)]
    pub output: Output,
    /// DEM settings.
    #[serde(default)]
    pub dem: Dem,
}

fn one_u64() -> u64 {
    1
}

/// Centrifuge g-level.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Centrifuge {
    /// N (1: a 1 g model).
    #[serde(default = "one_f64")]
    pub g_level: f64,
}

impl Default for Centrifuge {
    fn default() -> Self {
        Centrifuge { g_level: 1.0 }
    }
}

fn one_f64() -> f64 {
    1.0
}

/// The box, prototype metres.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DomainSpec {
    /// Along x (the flow).
    pub length_m: f64,
    /// Along y.
    pub width_m: f64,
    /// Along z (up).
    pub height_m: f64,
    /// Periodic along y.
    #[serde(default = "yes")]
    pub periodic_width: bool,
}

fn yes() -> bool {
    true
}

/// Fluid grid.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FluidGridSpec {
    /// Cells per axis.
    pub cells: [usize; 3],
    /// Top of the grid (prototype m); the domain height when absent.
    #[serde(default)]
    pub height_m: Option<f64>,
}

/// Grains.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Soil {
    /// Size distribution.
    pub grading: Grading,
    /// Where the grains come from.
    pub source: Source,
    /// Held in place.
    #[serde(default)]
    pub frozen: bool,
    /// Grain density (kg/m³).
    #[serde(default = "quartz")]
    pub density_kg_m3: f64,
    /// Contact law parameters.
    #[serde(default)]
    pub contact: Contact,
}

fn quartz() -> f64 {
    2650.0
}

/// Size distribution (model = prototype: grains are not scaled).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Grading {
    /// Diameters in a range with a given uniformity coefficient.
    Uniformity {
        /// Smallest diameter (m).
        d_min_m: f64,
        /// Largest diameter (m).
        d_max_m: f64,
        /// C_u = d60 / d10.
        uniformity_coefficient: f64,
        /// Median diameter by mass, d50 (m). By default, for a deposit with both a depth and a
        /// particle count, the one with which that many grains fill that depth at the
        /// deposit porosity (0.40), kept inside the range; otherwise the middle of the range
        /// in log space.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        d50_m: Option<f64>,
    },
    /// An explicit gradation curve.
    Curve {
        /// (diameter, percent finer by mass), increasing.
        points: Vec<CurvePoint>,
    },
    /// One size.
    Single {
        /// Diameter (m).
        diameter_m: f64,
    },
}

/// A point of a gradation curve.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CurvePoint {
    /// Diameter (m).
    pub diameter_m: f64,
    /// Percent finer by mass.
    pub percent_finer: f64,
}

/// Where the grains come from.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Source {
    /// Rained in and settled to a depth.
    Deposit {
        /// Settled depth (prototype m).
        depth_m: f64,
        /// Grains to generate.
        #[serde(default)]
        particle_count: Option<u64>,
    },
    /// A simple-cubic lattice.
    Lattice {
        /// Grains per axis.
        counts: [u64; 3],
    },
    /// Explicit spheres (model coordinates).
    List {
        /// The spheres.
        spheres: Vec<SphereItem>,
    },
}

/// An explicit sphere.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SphereItem {
    /// Centre x (model m).
    pub x_m: f64,
    /// Centre y (model m).
    pub y_m: f64,
    /// Centre z (model m).
    pub z_m: f64,
    /// Diameter (m).
    pub diameter_m: f64,
}

/// Contact parameters (the paper's linear model).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Contact {
    /// k_n (N/m).
    #[serde(default = "stiffness")]
    pub normal_stiffness_n_m: f64,
    /// k_s (N/m).
    #[serde(default = "stiffness")]
    pub shear_stiffness_n_m: f64,
    /// μ.
    #[serde(default = "half")]
    pub friction: f64,
    /// Coefficient of restitution.
    #[serde(default = "half")]
    pub restitution: f64,
    /// Rolling-resistance coefficient.
    #[serde(default)]
    pub rolling_friction: f64,
}

impl Default for Contact {
    fn default() -> Self {
        Contact {
            normal_stiffness_n_m: stiffness(),
            shear_stiffness_n_m: stiffness(),
            friction: half(),
            restitution: half(),
            rolling_friction: 0.0,
        }
    }
}

fn stiffness() -> f64 {
    1e5
}

fn half() -> f64 {
    0.5
}

/// The pore fluid (model values).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PoreFluid {
    /// ρ (kg/m³).
    #[serde(default = "water")]
    pub density_kg_m3: f64,
    /// μ (Pa·s).
    #[serde(default = "water_mu")]
    pub viscosity_pa_s: f64,
    /// Drag law name.
    #[serde(default = "ergun")]
    pub drag: String,
    /// Porosity clamp.
    #[serde(default = "nmin")]
    pub porosity_min: f64,
}

impl Default for PoreFluid {
    fn default() -> Self {
        PoreFluid {
            density_kg_m3: water(),
            viscosity_pa_s: water_mu(),
            drag: ergun(),
            porosity_min: nmin(),
        }
    }
}

fn water() -> f64 {
    1000.0
}

fn water_mu() -> f64 {
    1e-3
}

fn ergun() -> String {
    "ergun".into()
}

fn nmin() -> f64 {
    0.2
}

/// A rigid box structure.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Structure {
    /// Centre along x (prototype m).
    pub centre_x_m: f64,
    /// Length along x (prototype m).
    pub length_m: f64,
    /// Height (prototype m).
    pub height_m: f64,
    /// Bulk density (kg/m³).
    pub density_kg_m3: f64,
    /// How its surface meets the soil.
    #[serde(default, skip_serializing_if = "Representation::is_sphere_clump")]
    pub representation: Representation,
    /// The structure–soil contact of a box (the soil's contact where a field is left out,
    /// with friction `tan(⅔ φ)` for the soil's `tan φ`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interface: Option<Interface>,
}

/// How a structure's surface meets the soil.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Representation {
    /// Member spheres on a lattice filling its box, touching the soil with the soil's contact
    /// (the reference paper's set-up).
    #[default]
    SphereClump,
    /// A rigid box with flat faces, touching the soil through its interface contact.
    Box,
}

impl Representation {
    fn is_sphere_clump(&self) -> bool {
        *self == Representation::SphereClump
    }
}

/// The structure–soil interface of a box: each field the soil's contact's where left out,
/// except the friction, `tan(⅔ φ)` of the soil's `tan φ` (an interface friction angle of two
/// thirds of the soil's, the common design value for concrete on sand).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Interface {
    /// Coulomb friction coefficient tan δ.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction: Option<f64>,
    /// k_n (N/m, model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normal_stiffness_n_m: Option<f64>,
    /// k_s (N/m, model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shear_stiffness_n_m: Option<f64>,
    /// Coefficient of restitution.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restitution: Option<f64>,
    /// Rolling-resistance coefficient.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rolling_friction: Option<f64>,
}

impl Interface {
    /// The default interface friction for a soil of friction `tan φ`: `tan(⅔ φ)`.
    pub fn default_friction(soil_friction: f64) -> f64 {
        (2.0 / 3.0 * soil_friction.atan()).tan()
    }
}

/// A water level.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WaterLevel {
    /// Initial height above the floor (prototype m).
    pub initial_m: f64,
    /// Rise of the pressure at the floor (prototype Pa/s).
    #[serde(default)]
    pub rise_rate_pa_s: f64,
    /// Highest level (prototype m).
    #[serde(default)]
    pub max_m: Option<f64>,
    /// The level as a time series (a flood hydrograph) instead of a rate: prototype time from
    /// the start of the rise stage and level, linear in between, the last level held after
    /// the last point (where the rise ends).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hydrograph: Option<Vec<LevelPoint>>,
}

/// A point of a hydrograph.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LevelPoint {
    /// Prototype time from the start of the rise stage (s).
    pub time_s: f64,
    /// Level above the floor (prototype m).
    pub level_m: f64,
}

impl WaterLevel {
    /// Whether the level changes during the rise stage.
    pub fn varies(&self) -> bool {
        self.rise_rate_pa_s > 0.0 || self.hydrograph.is_some()
    }

    /// Prototype seconds the rise takes for this level (0 for a fixed one).
    pub fn rise_duration_s(&self, rho_g: f64) -> f64 {
        match &self.hydrograph {
            Some(h) => h.last().map_or(0.0, |p| p.time_s),
            None if self.rise_rate_pa_s > 0.0 => {
                (self.max_m.unwrap_or(self.initial_m) - self.initial_m).max(0.0) * rho_g
                    / self.rise_rate_pa_s
            }
            None => 0.0,
        }
    }

    /// The level (prototype m) `t` prototype seconds into the rise stage, and whether it has
    /// reached its end (the maximum, or the hydrograph's last point).
    pub fn level_during_rise(&self, t: f64, rho_g: f64) -> (f64, bool) {
        if let Some(h) = &self.hydrograph {
            let Some(last) = h.last() else {
                return (self.initial_m, true);
            };
            if t >= last.time_s {
                return (last.level_m, true);
            }
            let k = h.partition_point(|p| p.time_s <= t);
            if k == 0 {
                return (h[0].level_m, false);
            }
            let (a, b) = (h[k - 1], h[k]);
            let f = (t - a.time_s) / (b.time_s - a.time_s);
            return (a.level_m + f * (b.level_m - a.level_m), false);
        }
        if self.rise_rate_pa_s > 0.0 {
            let mx = self.max_m.unwrap_or(self.initial_m);
            let h = self.initial_m + self.rise_rate_pa_s * t / rho_g;
            return (h.min(mx), h >= mx);
        }
        (self.initial_m, true)
    }
}

/// A face part held at a level.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Boundary {
    /// Face name.
    pub face: String,
    /// Lower in-face bounds (prototype m).
    #[serde(default)]
    pub from_m: Option<[f64; 2]>,
    /// Upper in-face bounds (prototype m).
    #[serde(default)]
    pub to_m: Option<[f64; 2]>,
    /// Name of the water level.
    pub level: String,
}

/// Stage controls.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stages {
    /// Longest settling stage (prototype s).
    #[serde(default = "settle_max")]
    pub settle_max_time_s: f64,
    /// Settled below this mean grain speed (model m/s).
    #[serde(default = "settle_v")]
    pub settle_velocity_m_s: f64,
    /// Settled instead when the mean unbalanced force on a grain over the mean contact
    /// force (PFC's equilibrium ratio) is below this, and every structure slower than
    /// `settle_velocity_m_s`; the speed criterion when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settle_force_ratio: Option<f64>,
    /// Local damping of the dry settling stages (0 to 0.9).
    #[serde(default = "settle_damping")]
    pub settle_damping: f64,
    /// The DEM step of the dry settling stages as a fraction of the stability limit; the
    /// run's step when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settle_step_fraction: Option<f64>,
    /// Steady seepage before the rise (prototype s).
    #[serde(default = "seepage")]
    pub seepage_time_s: f64,
}

impl Default for Stages {
    fn default() -> Self {
        Stages {
            settle_max_time_s: settle_max(),
            settle_velocity_m_s: settle_v(),
            settle_force_ratio: None,
            settle_damping: settle_damping(),
            settle_step_fraction: None,
            seepage_time_s: seepage(),
        }
    }
}

fn settle_max() -> f64 {
    100.0
}

fn settle_v() -> f64 {
    1e-3
}

fn settle_damping() -> f64 {
    0.3
}

fn seepage() -> f64 {
    10.0
}

/// Probe sampling.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Probes {
    /// Prototype seconds between samples.
    #[serde(default = "one_f64")]
    pub interval_s: f64,
}

impl Default for Probes {
    fn default() -> Self {
        Probes { interval_s: 1.0 }
    }
}

/// Failure thresholds (prototype).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Failure {
    /// First significant settlement (m).
    #[serde(default = "first_settlement")]
    pub first_settlement_m: f64,
    /// Complete failure settlement (m).
    #[serde(default = "failure_settlement")]
    pub failure_settlement_m: f64,
    /// Complete failure tilt (degrees).
    #[serde(default = "failure_tilt")]
    pub failure_tilt_deg: f64,
}

impl Default for Failure {
    fn default() -> Self {
        Failure {
            first_settlement_m: first_settlement(),
            failure_settlement_m: failure_settlement(),
            failure_tilt_deg: failure_tilt(),
        }
    }
}

fn first_settlement() -> f64 {
    0.05
}

fn failure_settlement() -> f64 {
    0.5
}

fn failure_tilt() -> f64 {
    5.0
}

/// Output intervals.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Output {
    /// Prototype seconds between particle and fluid frames.
    #[serde(default = "frames")]
    pub particles_interval_s: f64,
}

impl Default for Output {
    fn default() -> Self {
        Output {
            particles_interval_s: frames(),
        }
    }
}

fn frames() -> f64 {
    10.0
}

/// DEM settings.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Dem {
    /// Model DEM step (s); automatic when absent. A run started from another run's checkpoint
    /// (`levee run --from`) takes a given step from there on (a study of the step from one
    /// settled deposit); the automatic step stays the checkpoint's.
    #[serde(default)]
    pub dt_s: Option<f64>,
    /// The automatic step's fraction of the stability limit of the smallest grain
    /// ([`crate::physics::params::AUTO_DT_SAFETY`] when absent); not with `dt_s`.
    #[serde(default)]
    pub step_fraction: Option<f64>,
    /// Inertia scaling of the finest grains, for integration only; none when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inertia_scaling: Option<InertiaScaling>,
    /// DEM steps per fluid step (also taken from there on by a run started from a checkpoint).
    #[serde(default = "substeps")]
    pub fluid_substeps: u32,
    /// Where the DEM must step (`cpu`, `gpu`): the service gives the job only to a worker of
    /// that backend, and `levee run` takes it unless `--backend` says otherwise. None: the
    /// runner's own (a worker's `--backend`, `levee run`'s, the CPU by default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backend: Option<crate::gpu::Backend>,
}

impl Default for Dem {
    fn default() -> Self {
        Dem {
            dt_s: None,
            step_fraction: None,
            inertia_scaling: None,
            fluid_substeps: substeps(),
            backend: None,
        }
    }
}

/// Partial density scaling of the finest grains (Itasca's codes): a grain finer than
/// `min_diameter_m` integrates with the mass of a grain of that diameter, and its moment of
/// inertia by the same factor; its weight, buoyancy, drag, porosity share and every output keep
/// its own volume and mass. The DEM step's stability limit then follows that diameter.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InertiaScaling {
    /// Diameter (model m) below which grains integrate with this diameter's mass.
    pub min_diameter_m: f64,
}

fn substeps() -> u32 {
    20
}
