//! The simulated box.

use crate::physics::math::V3;

/// The simulated box. Particles live in `[lo, hi]`; an axis is either periodic or bounded by
/// whatever walls the world has (a particle that leaves a non-periodic axis is still simulated,
/// it just has no neighbours there).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Domain {
    /// Lower corner (m).
    pub lo: V3,
    /// Upper corner (m).
    pub hi: V3,
    /// Periodic axes (x, y, z).
    pub periodic: [bool; 3],
}

impl Domain {
    /// Edge lengths (m).
    pub fn len(&self) -> V3 {
        [
            self.hi[0] - self.lo[0],
            self.hi[1] - self.lo[1],
            self.hi[2] - self.lo[2],
        ]
    }
}
