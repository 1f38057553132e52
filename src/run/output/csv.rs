//! `probes.csv`: one row per probe sample, the columns of [`crate::run::probes::COLUMNS`].

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::run::error::OutputError;
use crate::run::probes;
use crate::run::sink::{FrameSink, Record};

/// Samples between two flushes of the table.
const FLUSH_EVERY: u64 = 64;

/// The probe table of a run folder, written as samples come.
pub struct ProbeCsv {
    out: Option<BufWriter<File>>,
    path: PathBuf,
    samples: u64,
}

impl ProbeCsv {
    /// Creates `dir/probes.csv` with its header.
    pub fn create(dir: &Path) -> Result<Self, OutputError> {
        let path = dir.join("probes.csv");
        let file = File::create(&path).map_err(OutputError::io(&path))?;
        let mut out = BufWriter::new(file);
        writeln!(out, "{}", probes::csv_header()).map_err(OutputError::io(&path))?;
        Ok(ProbeCsv {
            out: Some(out),
            path,
            samples: 0,
        })
    }

    fn out(&mut self) -> Result<&mut BufWriter<File>, OutputError> {
        self.out.as_mut().ok_or(OutputError::WriterStopped)
    }

    fn flush(&mut self) -> Result<(), OutputError> {
        let path = self.path.clone();
        self.out()?.flush().map_err(OutputError::io(path))
    }
}

impl FrameSink for ProbeCsv {
    fn write(&mut self, r: &Record) -> Result<(), OutputError> {
        match r {
            Record::Probe(p) => {
                let path = self.path.clone();
                writeln!(self.out()?, "{}", probes::csv_row(p)).map_err(OutputError::io(path))?;
                self.samples += 1;
                if self.samples.is_multiple_of(FLUSH_EVERY) {
                    self.flush()?;
                }
                Ok(())
            }
            Record::Flush => self.flush(),
            _ => Ok(()),
        }
    }

    fn finish(&mut self) -> Result<(), OutputError> {
        self.flush()?;
        self.out = None;
        Ok(())
    }

    /// Drops what is buffered without writing it.
    fn abandon(&mut self) {
        if let Some(out) = self.out.take() {
            drop(out.into_parts());
        }
    }
}
