//! Errors of the physics layer.

use thiserror::Error;

/// What can go wrong building or stepping a world.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PhysicsError {
    /// A parameter is out of its range; the message names it, its value and the range.
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
    /// The requested time step is above the stability limit of the stiffest, lightest contact.
    #[error(
        "time step {dt:.3e} s is above the stability limit {limit:.3e} s ({detail}); \
         use a step of at most {limit:.3e} s or leave it automatic"
    )]
    TimeStepTooLarge {
        /// Requested step (s).
        dt: f64,
        /// Stability limit (s).
        limit: f64,
        /// Which contact sets the limit.
        detail: String,
    },
    /// A periodic axis is too short for the neighbour search's minimum-image convention.
    #[error(
        "periodic axis {axis} is {len:.4e} m long, which must exceed twice the neighbour cut-off \
         {cutoff:.4e} m (largest diameter plus skin)"
    )]
    PeriodicBoxTooSmall {
        /// Axis name (x, y or z).
        axis: char,
        /// Box length along it (m).
        len: f64,
        /// Neighbour cut-off (m).
        cutoff: f64,
    },
    /// The pore water crossed more than the explicit advection's limit of a cell per fluid step:
    /// past it the step is unstable and the flow grows without bound.
    #[error(
        "the pore water's Courant number {courant:.3} at the face at ({x:.4}, {y:.4}, {z:.4}) m \
         (model) across {axis} is above the explicit advection's limit {limit}: the water moves \
         at {speed:.3e} m/s there, more than a cell per fluid step of {dt:.3e} s. This happens \
         where clear water (no grains) joins two water levels and nothing resists the flow, which \
         then accelerates without bound: close that path (a structure up to the fluid grid's \
         top, or a grid top below the levels), since a shorter fluid step only delays it"
    )]
    FluidCourant {
        /// The largest face Courant number `|q/n| Δt / h`.
        courant: f64,
        /// The limit it exceeded.
        limit: f64,
        /// The face's normal axis (x, y or z).
        axis: char,
        /// The face centre (model m).
        x: f64,
        /// The face centre (model m).
        y: f64,
        /// The face centre (model m).
        z: f64,
        /// The interstitial speed `|q/n|` there (model m/s).
        speed: f64,
        /// The fluid step (s).
        dt: f64,
    },
    /// A position or velocity became NaN or infinite: the step is unstable (or the scene is).
    #[error("non-finite particle state at step {step} (t = {time:.6e} s): the motion is unstable")]
    NonFinite {
        /// Step at which it was detected.
        step: u64,
        /// Simulated time (s).
        time: f64,
    },
}
