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
    /// A position or velocity became NaN or infinite: the step is unstable (or the scene is).
    #[error("non-finite particle state at step {step} (t = {time:.6e} s): the motion is unstable")]
    NonFinite {
        /// Step at which it was detected.
        step: u64,
        /// Simulated time (s).
        time: f64,
    },
}
