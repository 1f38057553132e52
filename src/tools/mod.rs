//! The tools around runs, each a `levee` subcommand over a run's files or the library: the
//! verification cases (`verify`), the figures (`plot`), the flood-forecasting exports
//! (`export`) and the Delft-FEWS adapter (`fews`), a look inside an output file
//! (`inspect`), the recovery of a cut trajectory (`recover`), and the benchmark scenes
//! (`bench`). They use the runner and the physics; nothing below them uses a tool. Their
//! errors are [`error::ToolError`]s.

pub mod bench;
pub mod error;
pub mod export;
pub mod fews;
pub mod fragility;
pub mod inspect;
pub mod plot;
pub mod recover;
pub mod verify;
