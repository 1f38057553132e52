//! Physical constants used across the layers.

/// Standard gravity (m/s²): the 1 g of the settling stage and of the centrifuge's N g, and the
/// g of prototype pressures.
pub const STANDARD_GRAVITY: f64 = 9.81;
