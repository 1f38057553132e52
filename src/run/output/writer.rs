//! The writer thread: the run's file sinks live on their own thread and take records through
//! a bounded channel, so a slow disk delays the writer (and, once the channel is full, the
//! simulation), never the files' integrity. [`Writer`] is the simulation thread's side, itself
//! a [`FrameSink`].

use std::sync::mpsc::{SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::run::error::OutputError;
use crate::run::sink::{FanOut, FrameSink, Record};

/// Records the channel holds before the simulation waits.
const QUEUE: usize = 64;

enum Msg {
    Record(Record),
    /// Drop everything not yet written and touch the files no more.
    Abandon,
}

/// The simulation thread's side of the writer thread.
pub struct Writer {
    tx: Option<SyncSender<Msg>>,
    thread: Option<JoinHandle<Result<(), OutputError>>>,
}

impl Writer {
    /// Starts a writer thread that hands every record to `sinks`, pausing `delay` before each
    /// (a slow disk, for tests of the writer's isolation; zero in use).
    pub fn start(mut sinks: FanOut, delay: Duration) -> Result<Self, OutputError> {
        let (tx, rx) = sync_channel::<Msg>(QUEUE);
        let thread = std::thread::Builder::new()
            .name("levee-writer".into())
            .spawn(move || -> Result<(), OutputError> {
                let mut first_error: Option<OutputError> = None;
                for m in rx {
                    if first_error.is_some() {
                        continue; // keep draining so that the simulation never blocks
                    }
                    if !delay.is_zero() {
                        std::thread::sleep(delay);
                    }
                    match m {
                        Msg::Record(r) => {
                            if let Err(e) = sinks.write(&r) {
                                first_error = Some(e);
                            }
                        }
                        Msg::Abandon => {
                            sinks.abandon();
                            return Ok(());
                        }
                    }
                }
                match first_error {
                    Some(e) => Err(e),
                    None => sinks.finish(),
                }
            })
            .map_err(OutputError::io("the writer thread"))?;
        Ok(Writer {
            tx: Some(tx),
            thread: Some(thread),
        })
    }

    fn join(&mut self) -> Result<(), OutputError> {
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| OutputError::WriterPanicked)?,
            None => Ok(()),
        }
    }
}

impl FrameSink for Writer {
    fn write(&mut self, r: &Record) -> Result<(), OutputError> {
        self.tx
            .as_ref()
            .ok_or(OutputError::WriterStopped)?
            .send(Msg::Record(r.clone()))
            .map_err(|_| OutputError::WriterStopped)
    }

    /// Closes the channel and waits for the writer to finish the files.
    fn finish(&mut self) -> Result<(), OutputError> {
        drop(self.tx.take());
        self.join()
    }

    /// Makes the writer drop what it holds and stop, without writing.
    fn abandon(&mut self) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(Msg::Abandon);
        }
        let _ = self.join();
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        drop(self.tx.take());
        let _ = self.join();
    }
}
