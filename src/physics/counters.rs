//! Per-stage timers and work counters, printed by benchmarks (after rapier's `Counters`).

use std::time::{Duration, Instant};

/// Work and wall time per stage of the DEM step, accumulated since the world was built (or since
/// [`Counters::reset`]).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    /// DEM steps taken.
    pub steps: u64,
    /// Neighbour-list rebuilds (each includes the spatial re-sort of the particles).
    pub neighbor_rebuilds: u64,
    /// Wall time in neighbour rebuilds: re-sort, list build, history transfer.
    pub neighbor_time: Duration,
    /// Wall time in contact forces: particle pairs (with the gather of spilled forces) and walls.
    pub contact_time: Duration,
    /// Wall time in integration: kicks, drift, gravity, local damping and clumps.
    pub integrate_time: Duration,
}

impl Counters {
    /// Zeroes every counter (a benchmark calls this after its set-up).
    pub fn reset(&mut self) {
        *self = Counters::default();
    }
}

/// Adds the time since `start` to `slot` and returns a new start instant.
#[inline]
pub(crate) fn lap(slot: &mut Duration, start: Instant) -> Instant {
    let now = Instant::now();
    *slot += now - start;
    now
}
