//! The worker pool: loops that claim jobs from the store and run each simulation in a child
//! process of its own ([`super::isolate`]) or on a thread of this one, with its own rayon
//! pool, renewing the lease every half second. The heartbeat also records progress and carries
//! stop requests (a dismissal made on another node, a lost lease).
//!
//! A retried job (its worker died, or the server shut down) resumes from the job folder's
//! `checkpoints/latest.ckpt` when there is one.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;
use tokio::task::JoinHandle;
use uuid::Uuid;

use super::isolate::{self, Isolation};
use super::store::{Job, Outcome, Status};
use super::{RunningJob, Service, StopReason};
use crate::run::frame::{Frame, StatusFrame};
use crate::run::{self, LiveTap, Progress, RunError, RunOptions, Stop};
use crate::scenario::{Limits, Scenario};
use crate::tools::error::report;

/// How often a worker with nothing to do looks at the queue (besides wake-ups).
const POLL: Duration = Duration::from_secs(2);
/// How often a running job renews its lease.
const HEARTBEAT: Duration = Duration::from_millis(500);

/// Starts the configured number of worker loops.
pub fn start(svc: Arc<Service>) -> Vec<JoinHandle<()>> {
    (0..svc.cfg.workers)
        .map(|k| {
            let svc = svc.clone();
            tokio::spawn(async move {
                svc.workers_alive.fetch_add(1, Ordering::SeqCst);
                worker_loop(&svc, k).await;
                svc.workers_alive.fetch_sub(1, Ordering::SeqCst);
            })
        })
        .collect()
}

async fn worker_loop(svc: &Arc<Service>, k: usize) {
    let name = format!("{}/{k}", svc.node);
    while !svc.shutting_down.load(Ordering::SeqCst) {
        if let Err(e) = svc.store.reap().await {
            eprintln!(
                "levee: worker {name}: reaping expired leases: {}",
                report(&e)
            );
        }
        let backend = svc.cfg.backend.to_string();
        match svc.store.claim(&name, &backend, svc.cfg.lease).await {
            Ok(Some(job)) => {
                let wait = (job.started_ms.unwrap_or(job.created_ms) - job.created_ms).max(0);
                if job.attempt == 1 {
                    svc.metrics.queue_wait.observe(wait as f64 / 1e3);
                }
                run_job(svc, job).await;
            }
            Ok(None) => svc.store.wait_for_work(POLL).await,
            Err(e) => {
                eprintln!("levee: worker {name}: claiming a job: {}", report(&e));
                tokio::time::sleep(POLL).await;
            }
        }
    }
}

/// Requeues (or fails, after their last attempt) the jobs whose lease expired, every half
/// lease, whether or not a worker here is free: an API node without workers, or one whose
/// workers are all busy, still notices a dead worker elsewhere.
pub async fn reap_periodically(svc: Arc<Service>) {
    let mut tick = tokio::time::interval((svc.cfg.lease / 2).max(Duration::from_millis(200)));
    loop {
        tick.tick().await;
        if let Err(e) = svc.store.reap().await {
            eprintln!("levee: reaping expired leases: {}", report(&e));
        }
    }
}

/// How often the ensembles are brought up to date with their members.
const ENSEMBLE_TICK: Duration = Duration::from_secs(1);

/// Runs [`settle_ensembles`] every second.
pub async fn settle_periodically(svc: Arc<Service>) {
    let mut tick = tokio::time::interval(ENSEMBLE_TICK);
    loop {
        tick.tick().await;
        if let Err(e) = settle_ensembles(&svc).await {
            eprintln!("levee: updating the ensembles: {e}");
        }
    }
}

/// Brings each open ensemble (`levee-fragility`) up to date with its members: running once
/// one has started, its progress their mean; once every member has ended, its fragility from
/// those that finished (`fragility.json`, `fragility.csv` and the figures in its folder, the
/// results document naming the count), successful when one member finished at least, failed
/// otherwise. Any node may do it: the store records an ensemble's end once.
pub async fn settle_ensembles(svc: &Arc<Service>) -> Result<(), String> {
    let parents = svc.store.open_parents().await.map_err(|e| report(&e))?;
    for p in parents {
        let members = svc.store.members(p).await.map_err(|e| report(&e))?;
        let n = members.len();
        let ended = members.iter().filter(|m| m.status.is_final()).count();
        let progress = members
            .iter()
            .map(|m| if m.status.is_final() { 100 } else { m.progress })
            .sum::<i64>()
            / n.max(1) as i64;
        if ended < n {
            let started = members.iter().any(|m| m.status != Status::Accepted);
            let running = members
                .iter()
                .filter(|m| m.status == Status::Running)
                .count();
            let update = super::store::ParentUpdate {
                status: if started {
                    Status::Running
                } else {
                    Status::Accepted
                },
                progress: progress.min(99),
                message: format!("{ended} of {n} members ended, {running} running"),
                results: None,
                error: None,
            };
            let open = svc
                .store
                .update_parent(p, update)
                .await
                .map_err(|e| report(&e))?;
            // the curves so far, whenever another member has ended
            let settled = members
                .iter()
                .filter(|m| matches!(m.status, Status::Successful | Status::Failed))
                .count();
            if open
                && settled > 0
                && settled != aggregated(&svc.job_dir(p))
                && let Err(why) = write_aggregate(svc, p, &members, false).await?
            {
                eprintln!("levee: ensemble {p}'s curves so far: {why}");
            }
            continue;
        }
        let made = write_aggregate(svc, p, &members, true).await?;
        let dir = svc.job_dir(p);
        let update = match made {
            Ok(f) if f.members_finished > 0 => {
                if let Some(a) = &svc.artifacts
                    && let Err(e) = a.upload_job(p, &dir).await
                {
                    eprintln!("levee: uploading ensemble {p}'s files: {}", report(&e));
                }
                super::store::ParentUpdate {
                    status: Status::Successful,
                    progress: 100,
                    message: format!(
                        "{} of {n} members finished, {} failed, {} dismissed",
                        f.members_finished, f.members_failed, f.members_missing
                    ),
                    results: Some(ensemble_results(p, &f, &members, &dir)),
                    error: None,
                }
            }
            Ok(_) => super::store::ParentUpdate {
                status: Status::Failed,
                progress,
                message: "failed".into(),
                results: None,
                error: Some(format!(
                    "none of the {n} members finished: {}",
                    members
                        .iter()
                        .find_map(|m| m.error.clone())
                        .unwrap_or_else(|| "they were dismissed".into())
                )),
            },
            Err(why) => super::store::ParentUpdate {
                status: Status::Failed,
                progress,
                message: "failed".into(),
                results: None,
                error: Some(format!("the fragility could not be made: {why}")),
            },
        };
        svc.store
            .update_parent(p, update)
            .await
            .map_err(|e| report(&e))?;
    }
    Ok(())
}

/// The members (finished or failed) the fragility in `dir` was made of; 0 without one.
fn aggregated(dir: &std::path::Path) -> usize {
    std::fs::read(dir.join("fragility.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .map_or(0, |v| {
            (v["members_finished"].as_u64().unwrap_or(0)
                + v["members_failed"].as_u64().unwrap_or(0)) as usize
        })
}

/// Makes the fragility of ensemble `p` from its members' folders (fetched from the artifact
/// store where this node lacks them) and writes it into the ensemble's folder, with the
/// figures when `plots`. The outer error is the thread's; the inner one the aggregate's.
async fn write_aggregate(
    svc: &Arc<Service>,
    p: Uuid,
    members: &[Job],
    plots: bool,
) -> Result<Result<crate::tools::fragility::Fragility, String>, String> {
    if let Some(a) = &svc.artifacts {
        for m in members.iter().filter(|m| m.status == Status::Successful) {
            let d = svc.job_dir(m.id);
            for name in ["summary.json", "probes.csv"] {
                if !d.join(name).is_file() {
                    let _ = a.fetch(m.id, name, &d.join(name)).await;
                }
            }
        }
    }
    let dir = svc.job_dir(p);
    // a member's folder and, when it failed, its error; a running member's folder is not
    // read (its summary is not there yet, and its probes are not final)
    let member_dirs: Vec<(String, std::path::PathBuf, Option<String>)> = members
        .iter()
        .map(|m| {
            let error = match m.status {
                Status::Failed => Some(m.error.clone().unwrap_or_else(|| "failed".into())),
                _ => None,
            };
            let d = if m.status == Status::Successful {
                svc.job_dir(m.id)
            } else {
                dir.join("not-finished")
            };
            (m.id.to_string(), d, error)
        })
        .collect();
    tokio::task::spawn_blocking(move || -> Result<_, String> {
        use crate::tools::fragility;
        let list = fragility::read_members(&dir).map_err(|e| report(&e))?;
        let by_id: std::collections::HashMap<String, (std::path::PathBuf, Option<String>)> =
            member_dirs
                .into_iter()
                .map(|(id, d, e)| (id, (d, e)))
                .collect();
        let entries = list
            .members
            .into_iter()
            .map(|m| {
                let (d, e) = by_id
                    .get(&m.folder)
                    .cloned()
                    .unwrap_or_else(|| (dir.join("not-finished"), None));
                (m, d, e)
            })
            .collect();
        let f = fragility::aggregate_dirs(&list.ensemble, entries).map_err(|e| report(&e))?;
        fragility::write(&dir, &f).map_err(|e| report(&e))?;
        if plots {
            // figures where the machine can draw them (a font); the numbers stand without
            let _ = crate::tools::plot::plot_fragility(&dir);
        }
        Ok(f)
    })
    .await
    .map_err(|e| format!("the aggregate's thread: {e}"))
}

/// The results document of an ensemble: the fragility inline, links to it as JSON, CSV and
/// PI-XML and to its figures, and each member's job.
fn ensemble_results(
    id: Uuid,
    f: &crate::tools::fragility::Fragility,
    members: &[Job],
    dir: &std::path::Path,
) -> String {
    let base = format!("/jobs/{id}");
    let mut doc = json!({
        "fragility": f,
        "fragility_json": { "href": format!("{base}/fragility"), "type": "application/json", "title": "fragility curves (JSON)" },
        "fragility_csv": { "href": format!("{base}/fragility?f=csv"), "type": "text/csv", "title": "fragility curves (CSV)" },
        "fragility_pi_xml": { "href": format!("{base}/fragility?format=pi-xml"), "type": "application/xml", "title": "fragility curves along the rise (Delft-FEWS PI-XML)" },
        "members": members.iter().map(|m| json!({
            "jobID": m.id,
            "status": m.status.as_str(),
            "href": format!("/jobs/{}", m.id),
        })).collect::<Vec<_>>(),
    });
    for stem in ["fragility", "fragility_probes"] {
        for (ext, ty) in [("png", "image/png"), ("svg", "image/svg+xml")] {
            if dir.join("plots").join(format!("{stem}.{ext}")).is_file() {
                doc[format!("plot_{stem}_{ext}")] = json!({
                    "href": format!("{base}/plots/{stem}.{ext}"), "type": ty, "title": stem
                });
            }
        }
    }
    doc.to_string()
}

/// The progress slot a simulation writes and the heartbeat reads: percent and message.
type Slot = Arc<Mutex<(i64, String)>>;

/// Percent done of a run from its progress report.
fn percent(p: &Progress) -> i64 {
    let (lo, hi) = p.stage.progress_span();
    let f = match p.stage {
        run::Stage::Seepage => 0.0,
        run::Stage::Rise => p.rise_fraction,
        _ => p.stage_fraction,
    };
    (lo + (hi - lo) * f.clamp(0.0, 1.0)).floor() as i64
}

fn message(p: &Progress) -> String {
    match p.upstream_level_m {
        Some(h) => format!(
            "{}: upstream level {h:.2} m, model time {:.3} s",
            p.stage, p.model_time_s
        ),
        None => format!("{}: model time {:.3} s", p.stage, p.model_time_s),
    }
}

/// The status frame of the live stream.
pub fn status_frame(job: &Job, status: Status, progress: i64, message: &str) -> Frame {
    Frame::Status(StatusFrame {
        job_id: job.id.to_string(),
        process_id: job.process_id.clone(),
        status,
        progress,
        message: message.to_string(),
        info: serde_json::Map::new(),
    })
}

async fn run_job(svc: &Arc<Service>, job: Job) {
    let started = Instant::now();
    let id = job.id;
    let rj = Arc::new(RunningJob::new());
    svc.running
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .insert(id, rj.clone());
    if svc.shutting_down.load(Ordering::SeqCst) {
        rj.request_stop(StopReason::Shutdown);
    }
    let feed = svc.hub.open(id);
    let out = Outlet {
        feed: feed.clone(),
        relay: svc.relay.clone(),
        id,
    };
    out.send(&status_frame(
        &job,
        Status::Running,
        job.progress,
        "starting",
    ));
    let slot: Slot = Arc::new(Mutex::new((job.progress, "starting".into())));
    let ckpt = svc.job_dir(id).join("checkpoints").join("latest.ckpt");
    if ckpt.exists() {
        let c = ckpt.clone();
        match tokio::task::spawn_blocking(move || run::checkpoint_model_time(&c)).await {
            Ok(Ok(t)) => {
                if let Err(e) = svc.store.note_resume(id, job.attempt, t).await {
                    eprintln!("levee: job {id}: recording the resume: {}", report(&e));
                }
            }
            Ok(Err(e)) => eprintln!("levee: job {id}: {}", report(&e)),
            Err(_) => {}
        }
    }
    let result = supervise(svc, &job, &rj, &out, &slot).await;
    svc.metrics
        .run_time
        .observe(started.elapsed().as_secs_f64());
    let (outcome, status, msg) = outcome(svc, &job, &rj, result).await;
    let lost = rj.reason() == StopReason::LostLease;
    if !lost {
        match svc.store.finish(id, job.attempt, outcome).await {
            Ok(true) => {}
            Ok(false) => eprintln!(
                "levee: job {id}: attempt {} no longer owned the job; its outcome was dropped",
                job.attempt
            ),
            Err(e) => eprintln!("levee: job {id}: recording the outcome: {}", report(&e)),
        }
    }
    svc.running
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .remove(&id);
    let progress = if status == Status::Successful {
        100
    } else {
        slot.lock().unwrap_or_else(|e| e.into_inner()).0
    };
    let last = status_frame(&job, status, progress, &msg);
    if status.is_final() {
        out.relay(&last);
        feed.close(&last);
        svc.hub.retire(id);
    } else {
        out.send(&last);
    }
}

/// Runs the job's simulation (on its own thread, or in its own process: [`Isolation`]) and
/// supervises it until it ends: renews the lease every [`HEARTBEAT`], records progress, sends
/// status frames, and asks the simulation to stop when the job was dismissed or the lease is
/// lost (self-fencing: a worker that cannot renew its lease for half of it stops before
/// another worker may claim the job).
async fn supervise(
    svc: &Arc<Service>,
    job: &Job,
    rj: &Arc<RunningJob>,
    out: &Outlet,
    slot: &Slot,
) -> Result<run::Summary, Failure> {
    let beat = Beat {
        svc,
        job,
        rj,
        out,
        slot,
        last: (-1, String::new()),
        renewed: Instant::now(),
    };
    match &svc.cfg.isolation {
        Isolation::Thread => on_thread(beat).await,
        Isolation::Process {
            exe,
            memory_limit_bytes,
        } => in_child(beat, exe, *memory_limit_bytes).await,
    }
}

/// The heartbeat of a running job.
struct Beat<'a> {
    svc: &'a Arc<Service>,
    job: &'a Job,
    rj: &'a Arc<RunningJob>,
    out: &'a Outlet,
    slot: &'a Slot,
    /// The progress last sent.
    last: (i64, String),
    /// When the lease was last renewed.
    renewed: Instant,
}

impl Beat<'_> {
    /// Renews the lease, records progress, and requests a stop when the job is no longer
    /// this attempt's.
    async fn tick(&mut self) {
        let (svc, job, rj, id) = (self.svc, self.job, self.rj, self.job.id);
        let (p, m) = self.slot.lock().unwrap_or_else(|e| e.into_inner()).clone();
        match svc
            .store
            .heartbeat(id, job.attempt, svc.cfg.lease, p, &m)
            .await
        {
            Ok(hb) if !hb.owned => {
                // the job is no longer running under this attempt: dismissed (by a client on
                // any node) or taken over by another worker
                let dismissed =
                    matches!(svc.store.get(id).await, Ok(Some(j)) if j.status == Status::Dismissed);
                rj.request_stop(if dismissed {
                    StopReason::Dismissed
                } else {
                    StopReason::LostLease
                });
            }
            Ok(_) => self.renewed = Instant::now(),
            Err(e) => eprintln!("levee: job {id}: heartbeat: {}", report(&e)),
        }
        if self.renewed.elapsed() > svc.cfg.lease / 2 {
            eprintln!(
                "levee: job {id}: the lease could not be renewed for {:.1} s; stopping and \
                 leaving the job to another worker",
                self.renewed.elapsed().as_secs_f64()
            );
            rj.request_stop(StopReason::LostLease);
        }
        if (p, &m) != (self.last.0, &self.last.1) {
            self.out.send(&status_frame(job, Status::Running, p, &m));
            self.last = (p, m);
        }
    }
}

/// The simulation on a thread of this process.
async fn on_thread(mut b: Beat<'_>) -> Result<run::Summary, Failure> {
    let (svc, job, rj, out, slot) = (b.svc, b.job, b.rj, b.out, b.slot);
    let id = job.id;
    let (tx, mut rx) = tokio::sync::oneshot::channel::<Result<run::Summary, Failure>>();
    let dir = svc.job_dir(id);
    let threads = svc.cfg.threads_per_job.max(1);
    let limits = svc.cfg.limits;
    let interval = svc.cfg.checkpoint_interval_s;
    let inputs = job.inputs.clone();
    let deposits = svc.deposits();
    let backend = svc.cfg.backend;
    let stop = Stop::abandoning(rj.stop.clone(), rj.abandon.clone());
    let out2 = out.clone();
    let tap = LiveTap(Arc::new(move |f: &Frame| out2.send(f)));
    let slot2 = slot.clone();
    let spawned = std::thread::Builder::new()
        .name(format!("levee-job-{}", &id.to_string()[..8]))
        .spawn(move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let mut progress = |p: i64, m: String| {
                    *slot2.lock().unwrap_or_else(|e| e.into_inner()) = (p, m);
                };
                simulate(
                    &dir,
                    &inputs,
                    &limits,
                    threads,
                    interval,
                    deposits,
                    backend,
                    stop,
                    tap,
                    &mut progress,
                )
            }))
            .unwrap_or_else(|p| {
                let what = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown".into());
                Err(Failure::Other(format!("the simulation panicked: {what}")))
            });
            let _ = tx.send(r);
        });
    if let Err(e) = spawned {
        return Err(Failure::Other(format!(
            "could not start the simulation thread: {e}"
        )));
    }
    let mut beat = tokio::time::interval(HEARTBEAT);
    loop {
        tokio::select! {
            r = &mut rx => break r.unwrap_or_else(|_| Err(Failure::Other("the simulation thread ended without a result".into()))),
            _ = beat.tick() => b.tick().await,
        }
    }
}

/// How often a child's supervisor looks for a stop request to pass on.
const STOP_POLL: Duration = Duration::from_millis(100);

/// Lines of a child's standard error kept for its failure message.
const STDERR_TAIL: usize = 20;

/// The simulation in a child process (`levee job-exec`, [`super::isolate`]).
async fn in_child(
    mut b: Beat<'_>,
    exe: &std::path::Path,
    memory_limit_bytes: Option<u64>,
) -> Result<run::Summary, Failure> {
    use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
    let (svc, job, rj) = (b.svc, b.job, b.rj);
    let id = job.id;
    let short = id.to_string()[..8].to_string();
    let inputs: serde_json::Value = serde_json::from_str(&job.inputs)
        .map_err(|e| Failure::Other(format!("the stored inputs: {e}")))?;
    let mut cmd = tokio::process::Command::new(exe);
    cmd.arg(isolate::SUBCOMMAND)
        .arg("--dir")
        .arg(svc.job_dir(id))
        .arg("--threads")
        .arg(svc.cfg.threads_per_job.max(1).to_string())
        .arg("--checkpoint-interval-s")
        .arg(svc.cfg.checkpoint_interval_s.to_string())
        .arg("--max-memory-mb")
        .arg((svc.cfg.limits.max_memory_bytes / (1024.0 * 1024.0)).to_string())
        .arg("--backend")
        .arg(svc.cfg.backend.to_string())
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true);
    if let Some(m) = memory_limit_bytes {
        cmd.arg("--memory-limit-bytes").arg(m.to_string());
    }
    if let Some(d) = svc.deposits() {
        cmd.arg("--deposits").arg(d.dir);
        if !d.reuse {
            cmd.arg("--no-reuse");
        }
    }
    let mut child = cmd.spawn().map_err(|e| {
        Failure::Other(format!(
            "could not start the simulation process {}: {e}",
            exe.display()
        ))
    })?;
    let mut stdin = child.stdin.take();
    if let Some(i) = stdin.as_mut() {
        let first = format!("{inputs}\n");
        if let Err(e) = i.write_all(first.as_bytes()).await {
            eprintln!("levee: job {id}: handing the inputs to the simulation process: {e}");
        }
    }
    let stdout = child.stdout.take();
    let stderr = child.stderr.take();
    let (out, slot) = (b.out.clone(), b.slot.clone());
    let reader = tokio::spawn(async move {
        let mut end = None;
        let Some(stdout) = stdout else { return end };
        let mut lines = BufReader::new(stdout).lines();
        while let Ok(Some(l)) = lines.next_line().await {
            match isolate::Line::parse(&l) {
                Some(isolate::Line::Frame(f, text)) => out.send_text(&f, text),
                Some(isolate::Line::Progress(p, m)) => {
                    *slot.lock().unwrap_or_else(|e| e.into_inner()) = (p, m);
                }
                Some(l @ (isolate::Line::Done(_) | isolate::Line::Ended(_))) => end = Some(l),
                None => eprintln!("levee: job {id}: {l}"),
            }
        }
        end
    });
    let tail = Arc::new(Mutex::new(std::collections::VecDeque::<String>::new()));
    let tail2 = tail.clone();
    let errors = tokio::spawn(async move {
        let Some(stderr) = stderr else { return };
        let mut lines = BufReader::new(stderr).lines();
        while let Ok(Some(l)) = lines.next_line().await {
            eprintln!("levee: job {short}: {l}");
            let mut t = tail2.lock().unwrap_or_else(|e| e.into_inner());
            if t.len() == STDERR_TAIL {
                t.pop_front();
            }
            t.push_back(l);
        }
    });
    let mut beat = tokio::time::interval(HEARTBEAT);
    let mut poll = tokio::time::interval(STOP_POLL);
    let mut asked: Option<Instant> = None;
    let mut killed = false;
    let status = loop {
        tokio::select! {
            s = child.wait() => break s,
            _ = beat.tick() => b.tick().await,
            _ = poll.tick() => {
                if rj.stop.load(Ordering::SeqCst) && asked.is_none() {
                    let what: &[u8] = if rj.abandon.load(Ordering::SeqCst) { b"abandon\n" } else { b"stop\n" };
                    if let Some(i) = stdin.as_mut() {
                        let _ = i.write_all(what).await;
                        let _ = i.flush().await;
                    }
                    asked = Some(Instant::now());
                }
                if !killed && asked.is_some_and(|t| t.elapsed() > isolate::KILL_AFTER) {
                    eprintln!("levee: job {id}: the simulation process did not stop {:.0} s after the request; killing it", isolate::KILL_AFTER.as_secs_f64());
                    let _ = child.start_kill();
                    killed = true;
                }
            }
        }
    };
    drop(stdin);
    let end = reader.await.ok().flatten();
    let _ = errors.await;
    let tail: Vec<String> = tail
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .cloned()
        .collect();
    match end {
        Some(isolate::Line::Done(d)) => {
            if let Some(peak) = d.peak_rss_bytes {
                eprintln!(
                    "levee: job {id}: finished; the simulation process's peak memory was {:.0} MB",
                    peak as f64 / (1024.0 * 1024.0)
                );
            }
            Ok(d.summary)
        }
        Some(isolate::Line::Ended(e)) if e.stopped => Err(Failure::Stopped),
        Some(isolate::Line::Ended(e)) => Err(Failure::Other(e.message)),
        _ if killed => Err(Failure::Stopped),
        _ => Err(Failure::Other(child_death(
            status,
            &tail,
            memory_limit_bytes,
        ))),
    }
}

/// Why a child ended without reporting: its exit, the last lines it wrote, and what they mean.
fn child_death(
    status: std::io::Result<std::process::ExitStatus>,
    tail: &[String],
    memory_limit_bytes: Option<u64>,
) -> String {
    use std::os::unix::process::ExitStatusExt;
    let how = match status {
        Err(e) => format!("could not be waited for ({e})"),
        Ok(s) => match (s.code(), s.signal()) {
            (Some(c), _) => format!("exited with code {c}"),
            (None, Some(6)) => "aborted (SIGABRT)".to_string(),
            (None, Some(9)) => {
                "was killed (SIGKILL: the system's out-of-memory killer or an operator)".to_string()
            }
            (None, Some(11)) => "crashed (SIGSEGV)".to_string(),
            (None, Some(n)) => format!("ended by signal {n}"),
            (None, None) => "ended".to_string(),
        },
    };
    let oom = tail.iter().find(|l| l.contains("memory allocation of"));
    let last = tail
        .iter()
        .rev()
        .take(3)
        .rev()
        .cloned()
        .collect::<Vec<_>>()
        .join(" | ");
    match (oom, memory_limit_bytes) {
        (Some(l), Some(m)) => format!(
            "the simulation ran out of memory: its process is limited to {:.0} MB and {l}; the \
             scenario needs more than its estimate (levee validate prints it)",
            m as f64 / (1024.0 * 1024.0)
        ),
        (Some(l), None) => format!("the simulation ran out of memory: {l}"),
        _ if last.is_empty() => format!("the simulation process {how}"),
        _ => format!("the simulation process {how}; its last words: {last}"),
    }
}

/// The outcome of a job's run for the store, its final status and its message (after the
/// upload to object storage, where there is one).
async fn outcome(
    svc: &Arc<Service>,
    job: &Job,
    rj: &RunningJob,
    result: Result<run::Summary, Failure>,
) -> (Outcome, Status, String) {
    let id = job.id;
    let (outcome, status, msg) = match result {
        Ok(summary) => {
            let doc = results_document(job, &summary, &svc.job_dir(id));
            (
                Outcome::Successful(doc),
                Status::Successful,
                "done".to_string(),
            )
        }
        Err(e) if e.is_stop() => match rj.reason() {
            StopReason::Shutdown => (
                Outcome::Requeue,
                Status::Accepted,
                "requeued at shutdown; resumes from its checkpoint".to_string(),
            ),
            StopReason::LostLease => (
                Outcome::Requeue,
                Status::Running,
                "another worker owns the job now".to_string(),
            ),
            _ => (
                Outcome::Dismissed,
                Status::Dismissed,
                "dismissed".to_string(),
            ),
        },
        Err(e) => {
            let m = without_server_paths(&e.to_string(), &svc.job_dir(id), &svc.cfg.data_dir);
            (Outcome::Failed(m.clone()), Status::Failed, m)
        }
    };
    // with object storage, the files are there before the outcome is visible
    match (&svc.artifacts, outcome) {
        (Some(a), o @ (Outcome::Successful(_) | Outcome::Failed(_))) => {
            match a.upload_job(id, &svc.job_dir(id)).await {
                Ok(_) => (o, status, msg),
                Err(e) if matches!(o, Outcome::Successful(_)) => {
                    let m = format!(
                        "the simulation finished but its results could not be stored: {}",
                        report(&e)
                    );
                    (Outcome::Failed(m.clone()), Status::Failed, m)
                }
                Err(e) => {
                    eprintln!(
                        "levee: job {id}: uploading what the failed job wrote: {}",
                        report(&e)
                    );
                    (o, status, msg)
                }
            }
        }
        (_, o) => (o, status, msg),
    }
}

/// A failure message for clients: the server's paths left out (a file in the job's folder is
/// named by its path within it, the data directory as such).
fn without_server_paths(
    msg: &str,
    job_dir: &std::path::Path,
    data_dir: &std::path::Path,
) -> String {
    let mut m = msg.to_string();
    let forms = |p: &std::path::Path| {
        let mut v = vec![p.display().to_string()];
        if let Ok(c) = std::fs::canonicalize(p) {
            v.push(c.display().to_string());
        }
        v.sort_by_key(|s| std::cmp::Reverse(s.len()));
        v
    };
    for j in forms(job_dir) {
        m = m.replace(&format!("{j}/"), "");
    }
    for d in forms(data_dir) {
        m = m.replace(&d, "the data directory");
    }
    m
}

/// Where a job's frames go: this node's feed and, on PostgreSQL, the other nodes.
#[derive(Clone)]
struct Outlet {
    feed: Arc<super::live::Feed>,
    relay: super::live::Relay,
    id: uuid::Uuid,
}

impl Outlet {
    /// Sends a frame to the other nodes only.
    fn relay(&self, frame: &Frame) {
        if self.relay.enabled() {
            let particles = matches!(frame, Frame::Particles(_));
            self.relay.send(self.id, frame.to_json(), particles);
        }
    }

    /// Publishes a frame here and sends it to the other nodes, serialised once.
    fn send(&self, frame: &Frame) {
        self.send_text(frame, frame.to_json());
    }

    /// Publishes a frame with its JSON text here and sends it to the other nodes.
    fn send_text(&self, frame: &Frame, text: String) {
        if self.relay.enabled() {
            let particles = matches!(frame, Frame::Particles(_));
            self.relay.send(self.id, text.clone(), particles);
        }
        self.feed.publish_text(frame, text);
    }
}

/// Why a job's simulation did not give a summary: the run's own error (a stop among them),
/// or something around it (the stored inputs, the thread pool, a panic).
#[derive(Debug)]
pub(super) enum Failure {
    Run(RunError),
    /// The run stopped on request (reported by a child process, or a child killed after a
    /// stop request it did not answer in time).
    Stopped,
    Other(String),
}

impl Failure {
    /// Whether the run ended because it was asked to stop.
    pub(super) fn is_stop(&self) -> bool {
        matches!(self, Failure::Run(RunError::Stopped(_)) | Failure::Stopped)
    }
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Failure::Run(e) => f.write_str(&crate::tools::error::report(e)),
            Failure::Stopped => f.write_str("stopped on request"),
            Failure::Other(e) => f.write_str(e),
        }
    }
}

/// Runs a `levee-failure` job's scenario (blocking; on the job's own thread or in its child
/// process); `on_progress` takes the percent done and a message.
#[allow(clippy::too_many_arguments)]
pub(super) fn simulate(
    dir: &std::path::Path,
    inputs: &str,
    limits: &Limits,
    threads: usize,
    checkpoint_interval_s: f64,
    deposits: Option<run::Deposits>,
    backend: crate::gpu::Backend,
    stop: Stop,
    live: LiveTap,
    on_progress: &mut (dyn FnMut(i64, String) + Send),
) -> Result<run::Summary, Failure> {
    let doc: serde_json::Value = serde_json::from_str(inputs)
        .map_err(|e| Failure::Other(format!("the stored inputs: {e}")))?;
    let bytes = serde_json::to_vec_pretty(&doc["scenario"]).expect("a JSON value serialises");
    let s = Scenario::parse(&bytes, limits).map_err(|e| Failure::Other(e.to_string()))?;
    if let Some(asked) = s.spec.dem.backend
        && asked != backend
    {
        // the claim gives a job only to a worker of the backend it asks for
        return Err(Failure::Other(format!(
            "the scenario asks for the {asked} backend (/dem/backend) and this worker runs {backend}"
        )));
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|k| format!("levee-sim-{k}"))
        .build()
        .map_err(|e| Failure::Other(format!("starting the thread pool: {e}")))?;
    let ckpt = dir.join("checkpoints").join("latest.ckpt");
    let opts = RunOptions {
        from: ckpt.exists().then_some(ckpt),
        checkpoint_interval_s,
        submitted: Some(bytes),
        threads,
        stop,
        live: Some(live),
        deposits,
        backend,
        ..RunOptions::default()
    };
    let mut report_progress = |p: &Progress| on_progress(percent(p), message(p));
    let summary = pool
        .install(|| run::run(&s, dir, &opts, &mut report_progress))
        .map_err(Failure::Run)?;
    // the figures are a convenience: a run without probes (a dry scenario) has none
    if let Err(e) = crate::tools::plot::plot(dir) {
        eprintln!("levee: {}: no plots: {}", dir.display(), report(&e));
    }
    Ok(summary)
}

/// The results document of a successful `levee-failure` job: the summary inline and links
/// (relative to the server; the results route makes them absolute).
fn results_document(job: &Job, summary: &run::Summary, dir: &std::path::Path) -> String {
    let base = format!("/jobs/{}", job.id);
    let mut doc = json!({
        "summary": summary,
        "trajectory": { "href": format!("{base}/trajectory.mcap"), "type": "application/x-mcap", "title": "full trajectory (MCAP)" },
        "probes": { "href": format!("{base}/probes"), "type": "application/json", "title": "probe series" },
        "probes_csv": { "href": format!("{base}/probes?f=csv"), "type": "text/csv", "title": "probe series (CSV)" },
    });
    if let Ok(rd) = std::fs::read_dir(dir.join("plots")) {
        let mut names: Vec<String> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".png") || n.ends_with(".svg"))
            .collect();
        names.sort();
        for n in names {
            let (stem, ext) = n.rsplit_once('.').unwrap_or((&n, ""));
            let ty = if ext == "png" {
                "image/png"
            } else {
                "image/svg+xml"
            };
            doc[format!("plot_{stem}_{ext}")] =
                json!({ "href": format!("{base}/plots/{n}"), "type": ty, "title": stem });
        }
    }
    doc.to_string()
}
