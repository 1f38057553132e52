//! The files of a run folder (DESIGN §3.1) as [`FrameSink`]s: `probes.csv` ([`csv`]) and
//! `trajectory.mcap` ([`mcap`]), both on the writer thread ([`writer`]).

pub mod csv;
pub mod mcap;
pub mod writer;

use std::path::Path;
use std::time::Duration;

use super::error::OutputError;
use super::sink::{FanOut, FrameSink};
use crate::scenario::Scenario;

/// Opens the run folder's files on a writer thread: the probe table and the trajectory
/// (with the scenario as `submitted`, and the frames of an earlier part of the run).
pub fn open(
    dir: &Path,
    s: &Scenario,
    submitted: &[u8],
    build: &mcap::BuildInfo,
    earlier: Vec<(String, u64, Vec<u8>)>,
    delay: Duration,
) -> Result<writer::Writer, OutputError> {
    let files: Vec<Box<dyn FrameSink>> = vec![
        Box::new(csv::ProbeCsv::create(dir)?),
        Box::new(mcap::Trajectory::create(dir, s, submitted, build, earlier)?),
    ];
    writer::Writer::start(FanOut(files), delay)
}
