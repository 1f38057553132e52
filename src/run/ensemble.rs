//! Runs an ensemble's members locally (`levee ensemble`): `parallel` members at a time, each
//! on its own thread with its own pool of `threads`, each an ordinary run in
//! `DIR/members/<folder>/` (its `scenario.json`, `summary.json`, `probes.csv`,
//! `trajectory.mcap` and checkpoints).
//!
//! * `DIR/members.json` lists the members, their seeds and draws, before any runs.
//! * A member whose folder holds its `summary.json` and the same `scenario.json` is done and
//!   is not run again; one with a checkpoint resumes from it; one that ended in an error has
//!   its `error.txt` (the error with its causes) and runs again next time.
//! * Members that share a preparation (the same deposit key: the same grains, seed and
//!   settling, whatever the rise or the wet perturbations) prepare it once: while one member
//!   prepares a deposit, the others with its key wait and then start from it.
//! * A stop request ends the running members as `levee run` ends (their checkpoints kept) and
//!   starts no more.

use std::collections::{HashSet, VecDeque};
use std::path::Path;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::{Deposits, OutputError, Progress, RunOptions, Stop, Summary, deposit};
use crate::scenario::ensemble::{Drawn, Ensemble, Member};

/// A member as `members.json` lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MemberEntry {
    /// Index.
    pub index: usize,
    /// Seed.
    pub seed: u64,
    /// Its folder under `members/`.
    pub folder: String,
    /// What it drew.
    pub drawn: Vec<Drawn>,
}

/// `members.json`: the ensemble's name and its members.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MembersFile {
    /// The scenario's name.
    pub ensemble: String,
    /// The members.
    pub members: Vec<MemberEntry>,
}

impl MembersFile {
    /// The list of an ensemble's members.
    pub fn of(e: &Ensemble) -> MembersFile {
        MembersFile {
            ensemble: e.name.clone(),
            members: e
                .members
                .iter()
                .map(|m| MemberEntry {
                    index: m.index,
                    seed: m.seed,
                    folder: m.folder(),
                    drawn: m.drawn.clone(),
                })
                .collect(),
        }
    }
}

/// How to run an ensemble's members.
#[derive(Clone, Debug, Default)]
pub struct EnsembleOptions {
    /// Members at a time (at least 1).
    pub parallel: usize,
    /// Threads of each member's run (at least 1).
    pub threads: usize,
    /// Prepared deposits to start from and to store.
    pub deposits: Option<Deposits>,
    /// A stop request to watch.
    pub stop: Stop,
    /// Wall seconds between checkpoints within a stage.
    pub checkpoint_interval_s: f64,
}

/// How one member ended.
#[derive(Clone, Debug)]
pub enum MemberEnd {
    /// Its run finished now.
    Finished(Box<Summary>),
    /// It had finished before (its folder holds its summary).
    Done,
    /// Its run ended in this error (with its causes).
    Failed(String),
    /// A stop request ended it.
    Stopped,
}

/// What the runner reports as it goes.
#[derive(Debug)]
pub enum Note<'a> {
    /// A member's run starts.
    Started(&'a Member),
    /// A running member's progress: at each stage it enters and at most every
    /// [`PROGRESS_EVERY`] within one.
    Progress(&'a Member, &'a Progress),
    /// A member ended.
    Ended(&'a Member, &'a MemberEnd),
}

/// The longest a running member goes without a [`Note::Progress`] within a stage.
pub const PROGRESS_EVERY: Duration = Duration::from_secs(60);

/// The members not yet started, and the deposit keys being prepared now.
struct Queue {
    pending: VecDeque<usize>,
    preparing: HashSet<String>,
}

/// Runs the members of `e` in `dir`; returns each member's end, in index order (`None` for
/// members a stop left unstarted).
pub fn run_ensemble(
    e: &Ensemble,
    dir: &Path,
    opts: &EnsembleOptions,
    note: &(dyn Fn(Note<'_>) + Sync),
) -> Result<Vec<Option<MemberEnd>>, OutputError> {
    let members_dir = dir.join("members");
    write_members(e, dir)?;
    let keys: Vec<Option<String>> = e
        .members
        .iter()
        .map(|m| {
            opts.deposits
                .as_ref()
                .and_then(|_| deposit::key(&m.scenario))
        })
        .collect();
    let queue = Mutex::new(Queue {
        pending: (0..e.members.len()).collect(),
        preparing: HashSet::new(),
    });
    let wake = Condvar::new();
    let ends: Mutex<Vec<Option<MemberEnd>>> = Mutex::new(vec![None; e.members.len()]);
    let io_error: Mutex<Option<OutputError>> = Mutex::new(None);
    // the next member whose deposit is stored or not being prepared by another member
    let next = || -> Option<(usize, bool)> {
        let mut q = queue.lock().expect("the queue's lock");
        loop {
            if opts.stop.requested() || q.pending.is_empty() {
                return None;
            }
            let ready = q.pending.iter().position(|&k| match &keys[k] {
                None => true,
                Some(key) => {
                    !q.preparing.contains(key)
                        || opts
                            .deposits
                            .as_ref()
                            .is_some_and(|d| deposit::path(&d.dir, key).is_file())
                }
            });
            if let Some(pos) = ready {
                let k = q.pending.remove(pos).expect("a listed position");
                let prepares = keys[k].as_ref().is_some_and(|key| {
                    let stored = opts
                        .deposits
                        .as_ref()
                        .is_some_and(|d| d.reuse && deposit::path(&d.dir, key).is_file());
                    !stored && q.preparing.insert(key.clone())
                });
                return Some((k, prepares));
            }
            q = wake.wait(q).expect("the queue's lock");
        }
    };
    std::thread::scope(|scope| {
        for _ in 0..opts.parallel.max(1) {
            scope.spawn(|| {
                let pool = match rayon::ThreadPoolBuilder::new()
                    .num_threads(opts.threads.max(1))
                    .build()
                {
                    Ok(p) => p,
                    Err(err) => {
                        let mut slot = io_error.lock().expect("the error's lock");
                        slot.get_or_insert(OutputError::Thread(err.to_string()));
                        return;
                    }
                };
                while let Some((k, prepares)) = next() {
                    let m = &e.members[k];
                    let end = match run_member(m, &members_dir, opts, &pool, note) {
                        Ok(end) => end,
                        Err(err) => {
                            io_error
                                .lock()
                                .expect("the error's lock")
                                .get_or_insert(err);
                            MemberEnd::Failed("its folder could not be written".into())
                        }
                    };
                    note(Note::Ended(m, &end));
                    ends.lock().expect("the ends' lock")[k] = Some(end);
                    if prepares {
                        let mut q = queue.lock().expect("the queue's lock");
                        if let Some(key) = &keys[k] {
                            q.preparing.remove(key);
                        }
                    }
                    wake.notify_all();
                }
                wake.notify_all();
            });
        }
    });
    if let Some(err) = io_error.into_inner().expect("the error's lock") {
        return Err(err);
    }
    Ok(ends.into_inner().expect("the ends' lock"))
}

/// Writes `DIR/members.json` (and makes `DIR/members/`): the list the aggregate reads.
pub fn write_members(e: &Ensemble, dir: &Path) -> Result<(), OutputError> {
    let members_dir = dir.join("members");
    std::fs::create_dir_all(&members_dir).map_err(OutputError::io(&members_dir))?;
    let list = serde_json::to_vec_pretty(&MembersFile::of(e)).expect("the list serialises");
    let p = dir.join("members.json");
    std::fs::write(&p, list).map_err(OutputError::io(&p))
}

/// The folders under `DIR/members/` that hold a `summary.json` from another scenario than
/// their member's (the document changed since they ran): a run would run them again, and an
/// aggregate of them would mix two ensembles.
pub fn stale_members(e: &Ensemble, dir: &Path) -> Vec<String> {
    e.members
        .iter()
        .filter(|m| {
            let d = dir.join("members").join(m.folder());
            let doc = serde_json::to_vec_pretty(&m.document).expect("a JSON value serialises");
            d.join("summary.json").is_file()
                && std::fs::read(d.join("scenario.json")).map_or(true, |b| b != doc)
        })
        .map(Member::folder)
        .collect()
}

/// Runs one member in its folder under `members_dir` (or finds it done).
fn run_member(
    m: &Member,
    members_dir: &Path,
    opts: &EnsembleOptions,
    pool: &rayon::ThreadPool,
    note: &(dyn Fn(Note<'_>) + Sync),
) -> Result<MemberEnd, OutputError> {
    let d = members_dir.join(m.folder());
    let doc = serde_json::to_vec_pretty(&m.document).expect("a JSON value serialises");
    let scenario_file = d.join("scenario.json");
    let same = std::fs::read(&scenario_file).is_ok_and(|b| b == doc);
    if same && d.join("summary.json").is_file() {
        return Ok(MemberEnd::Done);
    }
    if !same && d.exists() {
        std::fs::remove_dir_all(&d).map_err(OutputError::io(&d))?;
    }
    std::fs::create_dir_all(&d).map_err(OutputError::io(&d))?;
    std::fs::write(&scenario_file, &doc).map_err(OutputError::io(&scenario_file))?;
    let error_file = d.join("error.txt");
    if error_file.is_file() {
        std::fs::remove_file(&error_file).map_err(OutputError::io(&error_file))?;
    }
    let latest = d.join("checkpoints").join("latest.ckpt");
    let ro = RunOptions {
        from: latest.is_file().then_some(latest),
        checkpoint_interval_s: opts.checkpoint_interval_s,
        submitted: Some(doc),
        threads: opts.threads.max(1),
        stop: opts.stop.clone(),
        deposits: opts.deposits.clone(),
        // the member's own ask (dem.backend), the CPU without one
        backend: m.scenario.spec.dem.backend.unwrap_or_default(),
        ..Default::default()
    };
    note(Note::Started(m));
    let mut last: Option<(super::Stage, Instant)> = None;
    let mut on_progress = |p: &Progress| {
        if last.is_none_or(|(stage, t)| stage != p.stage || t.elapsed() >= PROGRESS_EVERY) {
            last = Some((p.stage, Instant::now()));
            note(Note::Progress(m, p));
        }
    };
    let result = pool.install(|| super::run(&m.scenario, &d, &ro, &mut on_progress));
    Ok(match result {
        Ok(summary) => MemberEnd::Finished(Box::new(summary)),
        Err(err) if err.stopped().is_some() => MemberEnd::Stopped,
        Err(err) => {
            let mut text = err.to_string();
            let mut cause = std::error::Error::source(&err);
            while let Some(c) = cause {
                text += &format!(": {c}");
                cause = c.source();
            }
            std::fs::write(&error_file, format!("{text}\n"))
                .map_err(OutputError::io(&error_file))?;
            MemberEnd::Failed(text)
        }
    })
}
