//! How a run is steered from outside: a stop request ([`Stop`]), progress reports
//! ([`Progress`]) and how a stage ended ([`Flow`]).

use super::stage::Stage;

/// What a progress callback sees.
#[derive(Clone, Debug)]
pub struct Progress {
    /// Current stage.
    pub stage: Stage,
    /// Model time (s).
    pub model_time_s: f64,
    /// Upstream level (prototype m above the floor), when there is one.
    pub upstream_level_m: Option<f64>,
    /// Fraction of the rise done (0–1) in the last stage; 0 before.
    pub rise_fraction: f64,
    /// Fraction of the current stage's time limit used (settling stages), else 0.
    pub stage_fraction: f64,
    /// Mean grain speed (model m/s) in the settling stages.
    pub mean_speed_m_s: Option<f64>,
}

/// Steps between two looks at a stop request while settling.
pub(crate) const STOP_CHECK_STEPS: u64 = 500;

/// A request to stop a run early (a dismissed job, a server shutting down), shared with whoever
/// may ask. The run looks at it every fluid step and every few hundred DEM steps; when it sees it
/// the wet stages save `latest.ckpt` (the settling stages keep the last one, saved at a stage end
/// or inside `settle_1g` or `settle_ng` at the checkpoint interval), the trajectory is closed
/// with what it holds, and the run returns [`RunError::Stopped`](super::RunError::Stopped).
///
/// A stop can also ask the run to *abandon* its outputs: it then writes nothing more (no
/// checkpoint, no last chunk, no rename), because another worker may own the job folder by now.
#[derive(Clone, Debug, Default)]
pub struct Stop {
    flag: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    abandon: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl Stop {
    /// A stop that can be requested through `flag`.
    pub fn new(flag: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Self {
        Stop {
            flag: Some(flag),
            abandon: None,
        }
    }

    /// A stop requested through `flag` that abandons the outputs when `abandon` is set too.
    pub fn abandoning(
        flag: std::sync::Arc<std::sync::atomic::AtomicBool>,
        abandon: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ) -> Self {
        Stop {
            flag: Some(flag),
            abandon: Some(abandon),
        }
    }

    /// Whether a stop was requested.
    pub fn requested(&self) -> bool {
        self.flag
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::Relaxed))
    }

    /// Whether the outputs are to be abandoned.
    pub fn abandons(&self) -> bool {
        self.abandon
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::SeqCst))
    }
}

/// How a stage ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flow {
    /// It ran to its end.
    Done,
    /// A stop was requested.
    Stopped,
    /// A settling stage stopped at the end of a check for a checkpoint, to go on after it.
    Paused,
}
