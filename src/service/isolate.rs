//! Each simulation in a child process of its own (`levee job-exec`, hidden): a job that runs
//! out of memory, panics or is killed ends `failed` with the cause, and nothing else in the
//! server is touched.
//!
//! The child is the same binary. The worker writes the job's stored inputs as the first line
//! of the child's standard input; later lines are requests (`stop`, `abandon`), and the end of
//! the input (the server is gone) abandons the run. The child answers on its standard output,
//! one line per message, a tag and a space before the JSON:
//!
//! * `F {frame}`: a live frame ([`crate::run::frame::Frame`]), passed on as it is;
//! * `P [percent, "message"]`: progress;
//! * `D {"summary": …, "peak_rss_bytes": …}`: the run finished;
//! * `E {"message": …, "stopped": …}`: the run ended without a summary (stopped on request,
//!   or failed with the message).
//!
//! The child limits its own data segment (`RLIMIT_DATA`: heap and private writable
//! mappings) to the size it is given, so an allocation beyond it fails inside the child
//! (Rust aborts with "memory allocation of N bytes failed"), which the worker reports. A child
//! that has not ended [`KILL_AFTER`] after a stop request is killed.

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::run::frame::Frame;
use crate::run::{LiveTap, Stop, Summary};
use crate::scenario::Limits;

/// The hidden subcommand that runs one job.
pub const SUBCOMMAND: &str = "job-exec";

/// How long a child may take to stop after a request before it is killed.
pub const KILL_AFTER: Duration = Duration::from_secs(2);

/// How a worker runs its simulations.
#[derive(Clone, Debug, PartialEq)]
pub enum Isolation {
    /// On a thread of the server's own process (tests and embedded use).
    Thread,
    /// In a child process of the given executable (`levee job-exec`), its data segment
    /// limited to `memory_limit_bytes` when given.
    Process {
        /// The `levee` executable.
        exe: PathBuf,
        /// The child's data-segment limit (bytes).
        memory_limit_bytes: Option<u64>,
    },
}

impl Isolation {
    /// Child processes of this executable, limited to `memory_limit_bytes`.
    pub fn current_exe(memory_limit_bytes: Option<u64>) -> std::io::Result<Isolation> {
        Ok(Isolation::Process {
            exe: std::env::current_exe()?,
            memory_limit_bytes,
        })
    }
}

/// The end of a child's run, as it reports it.
#[derive(Debug, Serialize, Deserialize)]
pub struct Done {
    /// The run's summary.
    pub summary: Summary,
    /// The child's peak resident set (bytes), where the system tells it.
    pub peak_rss_bytes: Option<u64>,
}

/// A run that ended without a summary.
#[derive(Debug, Serialize, Deserialize)]
pub struct Ended {
    /// Why.
    pub message: String,
    /// Whether it stopped on request (a dismissal, a shutdown, a lost lease).
    pub stopped: bool,
}

/// One line of a child's output.
#[derive(Debug)]
pub enum Line {
    /// A live frame and its JSON text.
    Frame(Frame, String),
    /// Progress: percent and message.
    Progress(i64, String),
    /// Finished.
    Done(Box<Done>),
    /// Ended without a summary.
    Ended(Ended),
}

impl Line {
    /// Reads one line of a child's output; `None` for what is not one (a stray print).
    pub fn parse(line: &str) -> Option<Line> {
        let (tag, json) = line.split_once(' ')?;
        match tag {
            "F" => {
                let f: Frame = serde_json::from_str(json).ok()?;
                Some(Line::Frame(f, json.to_string()))
            }
            "P" => {
                let (p, m): (i64, String) = serde_json::from_str(json).ok()?;
                Some(Line::Progress(p, m))
            }
            "D" => serde_json::from_str(json)
                .ok()
                .map(|d| Line::Done(Box::new(d))),
            "E" => serde_json::from_str(json).ok().map(Line::Ended),
            _ => None,
        }
    }
}

/// Writes one line to standard output (whole: the lock is held for it, so the simulation's
/// threads never interleave).
fn line(tag: &str, json: &str) {
    let mut w = std::io::stdout().lock();
    // a parent that is gone is noticed on standard input; nothing to do here
    let _ = writeln!(w, "{tag} {json}");
    let _ = w.flush();
}

/// Sets this process's data-segment limit (bytes).
fn limit_data(bytes: u64) -> std::io::Result<()> {
    let lim = libc::rlimit {
        rlim_cur: bytes as libc::rlim_t,
        rlim_max: bytes as libc::rlim_t,
    };
    // SAFETY: setrlimit reads the struct it is given and changes only this process's limit.
    let r = unsafe { libc::setrlimit(libc::RLIMIT_DATA, &lim) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The peak resident set of this process (bytes), from /proc/self/status.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The options of `levee job-exec`.
#[derive(Clone, Debug)]
pub struct ChildOptions {
    /// The job's folder.
    pub dir: PathBuf,
    /// Simulation threads.
    pub threads: usize,
    /// Wall seconds between checkpoints.
    pub checkpoint_interval_s: f64,
    /// What the stored scenario must keep within.
    pub limits: Limits,
    /// The data-segment limit (bytes).
    pub memory_limit_bytes: Option<u64>,
    /// Prepared deposits to reuse and store.
    pub deposits: Option<crate::run::Deposits>,
    /// The worker's DEM backend.
    pub backend: crate::gpu::Backend,
}

/// `levee job-exec`: runs the job whose inputs come on standard input's first line; exit 0
/// whenever it could report (the outcome is in the last line), 1 when it could not start.
pub fn child_main(o: ChildOptions) -> std::process::ExitCode {
    if let Some(b) = o.memory_limit_bytes
        && let Err(e) = limit_data(b)
    {
        eprintln!("levee job-exec: setting the memory limit: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let stdin = std::io::stdin();
    let mut inputs = String::new();
    if stdin.lock().read_line(&mut inputs).is_err() || inputs.trim().is_empty() {
        eprintln!("levee job-exec: no inputs on standard input");
        return std::process::ExitCode::FAILURE;
    }
    let stop = Arc::new(AtomicBool::new(false));
    let abandon = Arc::new(AtomicBool::new(false));
    {
        let (stop, abandon) = (stop.clone(), abandon.clone());
        // requests, and the end of the input: the server is gone, another worker will own
        // the job once its lease expires, so write nothing more
        std::thread::spawn(move || {
            let mut lines = std::io::stdin().lock().lines();
            loop {
                match lines.next() {
                    Some(Ok(l)) if l.trim() == "stop" => stop.store(true, Ordering::SeqCst),
                    Some(Ok(l)) if l.trim() == "abandon" => {
                        abandon.store(true, Ordering::SeqCst);
                        stop.store(true, Ordering::SeqCst);
                    }
                    Some(Ok(_)) => {}
                    Some(Err(_)) | None => {
                        abandon.store(true, Ordering::SeqCst);
                        stop.store(true, Ordering::SeqCst);
                        return;
                    }
                }
            }
        });
    }
    let tap = LiveTap(Arc::new(move |f: &Frame| line("F", &f.to_json())));
    let mut last = (-1i64, String::new());
    let mut on_progress = |p: i64, m: String| {
        if (p, &m) != (last.0, &last.1) {
            let json = serde_json::to_string(&(p, &m)).unwrap_or_default();
            line("P", &json);
            last = (p, m);
        }
    };
    let r = super::worker::simulate(
        &o.dir,
        inputs.trim_end(),
        &o.limits,
        o.threads,
        o.checkpoint_interval_s,
        o.deposits.clone(),
        o.backend,
        Stop::abandoning(stop, abandon),
        tap,
        &mut on_progress,
    );
    match r {
        Ok(summary) => {
            let d = Done {
                summary,
                peak_rss_bytes: peak_rss_bytes(),
            };
            line("D", &serde_json::to_string(&d).unwrap_or_default());
        }
        Err(e) => {
            let e = Ended {
                stopped: e.is_stop(),
                message: e.to_string(),
            };
            line("E", &serde_json::to_string(&e).unwrap_or_default());
        }
    }
    std::process::ExitCode::SUCCESS
}
