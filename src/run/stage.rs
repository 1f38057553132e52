//! The stages of a run (DESIGN §2.5) as a type: the runner, the checkpoints, the summary, the
//! probes and the service's progress all name a stage by [`Stage`]; its text form
//! (`settle_1g`, …) appears only in [`Stage::name`], [`std::fmt::Display`] and
//! [`std::str::FromStr`], and in serialised documents.

use serde::{Deserialize, Serialize};

/// A stage of a run, in the order they run.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The generated grains fall from their loose lattice at 1 g and settle (dry, damped).
    /// The first stage, and the default.
    #[default]
    #[serde(rename = "settle_1g")]
    Settle1g,
    /// The same at N g.
    #[serde(rename = "settle_ng")]
    SettleNg,
    /// Each structure is placed on the deposit surface, seated, and the whole settles again.
    PlaceStructure,
    /// The pore water comes in, and the levels stay at their initial heights.
    Seepage,
    /// The rising levels go up until failure or every level at its maximum.
    Rise,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 5] = [
        Stage::Settle1g,
        Stage::SettleNg,
        Stage::PlaceStructure,
        Stage::Seepage,
        Stage::Rise,
    ];

    /// The stage's name in documents and file names (`settle_1g`, …, `rise`).
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Settle1g => "settle_1g",
            Stage::SettleNg => "settle_ng",
            Stage::PlaceStructure => "place_structure",
            Stage::Seepage => "seepage",
            Stage::Rise => "rise",
        }
    }

    /// The stage after this one, `None` after the last.
    pub fn next(self) -> Option<Stage> {
        Stage::ALL.get(self as usize + 1).copied()
    }

    /// The names of every stage, joined by `", "` (for messages).
    pub fn names() -> String {
        Stage::ALL.map(Stage::name).join(", ")
    }

    /// The share of a whole run's progress (percent, start and end) that this stage covers:
    /// the settling stages and the placement by their share of the time limit, the rise by
    /// its share of the rise.
    pub fn progress_span(self) -> (f64, f64) {
        match self {
            Stage::Settle1g => (0.0, 10.0),
            Stage::SettleNg => (10.0, 15.0),
            Stage::PlaceStructure => (15.0, 20.0),
            Stage::Seepage => (20.0, 25.0),
            Stage::Rise => (25.0, 99.0),
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not a stage's.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a stage: the stages are {stages}", stages = Stage::names())]
pub struct UnknownStage(pub String);

impl std::str::FromStr for Stage {
    type Err = UnknownStage;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Stage::ALL
            .into_iter()
            .find(|x| x.name() == s)
            .ok_or_else(|| UnknownStage(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::Stage;

    #[test]
    fn names_round_trip_through_text_and_serde() {
        for s in Stage::ALL {
            assert_eq!(s.name().parse::<Stage>(), Ok(s));
            let json = serde_json::to_string(&s).unwrap();
            assert_eq!(json, format!("\"{}\"", s.name()));
            assert_eq!(serde_json::from_str::<Stage>(&json).unwrap(), s);
        }
        assert_eq!(Stage::Settle1g.next(), Some(Stage::SettleNg));
        assert_eq!(Stage::Rise.next(), None);
        assert!("settle".parse::<Stage>().is_err());
    }
}
