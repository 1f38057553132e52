//! `levee ensemble DOC --out DIR [--parallel P]`: runs an ensemble's members locally, then
//! writes the fragility (`fragility.json`, `fragility.csv`, `fragility.xml`) and its figures;
//! with `--aggregate-only`, only the fragility of the members already finished there.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use levee::run::ensemble::{EnsembleOptions, MemberEnd, Note, run_ensemble};
use levee::scenario::Limits;
use levee::scenario::ensemble::{Ensemble, EnsembleLimits};

/// The arguments of `levee ensemble`.
#[derive(clap::Args, Debug)]
pub struct EnsembleArgs {
    /// The ensemble document (a scenario with an `ensemble` object).
    pub document: PathBuf,
    /// Output directory: members.json, members/<member>/, fragility.json, fragility.csv,
    /// fragility.xml, plots/. Members already finished there are not run again.
    #[arg(long)]
    pub out: PathBuf,
    /// Members at a time.
    #[arg(long, default_value_t = 1)]
    pub parallel: usize,
    /// Threads in all, split between the members running at a time [default: the machine's
    /// cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Most members an ensemble may have here.
    #[arg(long, default_value_t = EnsembleLimits::default().max_members)]
    pub max_members: usize,
    /// Folder of prepared deposits (as `levee run`'s); members that share a preparation
    /// prepare it once. `off` for none.
    #[arg(long, env = "LEVEE_DEPOSITS", default_value = "./levee-data/deposits")]
    pub deposits: PathBuf,
    /// Prepare every deposit even when one is stored.
    #[arg(long)]
    pub no_reuse: bool,
    /// Wall seconds between checkpoints within a stage.
    #[arg(long, default_value_t = 300.0)]
    pub checkpoint_interval_s: f64,
    /// Largest estimated peak memory of one member (MiB).
    #[arg(long)]
    pub max_memory_mb: Option<f64>,
    /// Run no member: write the fragility of the members already finished in DIR (members
    /// gathered from other machines, or a look at an ensemble still running elsewhere).
    #[arg(long)]
    pub aggregate_only: bool,
}

/// Parses an ensemble document, printing every problem (exit 2) or the read error (exit 1).
pub fn load(path: &Path, limits: &Limits, ens: &EnsembleLimits) -> Result<Ensemble, ExitCode> {
    let bytes = levee::files::read_limited(path, levee::files::MAX_SCENARIO_BYTES, "ensemble")
        .map_err(|e| {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        })?;
    Ensemble::parse(&bytes, limits, ens).map_err(|invalid| {
        eprint!(
            "{}: {}",
            path.display(),
            invalid
                .to_string()
                .replacen("in the scenario", "in the ensemble", 1)
        );
        ExitCode::from(2)
    })
}

/// The members' table: index, seed and draws (the first `max` rows).
pub fn members_table(e: &Ensemble, max: usize) -> String {
    let mut out = format!(
        "ensemble {:?}: {} member(s), {} perturbed field(s)\n",
        e.name,
        e.members.len(),
        e.spec.perturb.len()
    );
    for m in e.members.iter().take(max) {
        let drawn: Vec<String> = m
            .drawn
            .iter()
            .map(|d| format!("{} = {:.6}", d.field, d.value))
            .collect();
        out += &format!(
            "  member {:>4}  seed {:>6}  {}\n",
            m.index,
            m.seed,
            drawn.join(", ")
        );
    }
    if e.members.len() > max {
        out += &format!("  … and {} more\n", e.members.len() - max);
    }
    out
}

/// `levee ensemble`.
pub fn ensemble(a: EnsembleArgs) -> ExitCode {
    let limits = super::run::local_limits(a.max_memory_mb);
    let ens_limits = EnsembleLimits {
        max_members: a.max_members,
    };
    let e = match load(&a.document, &limits, &ens_limits) {
        Ok(e) => e,
        Err(code) => return code,
    };
    if a.parallel == 0 {
        eprintln!("error: --parallel must be at least 1");
        return ExitCode::FAILURE;
    }
    eprint!("{}", members_table(&e, 12));
    if a.aggregate_only {
        let stale = levee::run::ensemble::stale_members(&e, &a.out);
        if !stale.is_empty() {
            eprintln!(
                "error: {} ran from another scenario than this document's member: {}",
                a.out.join("members").display(),
                stale.join(", ")
            );
            return ExitCode::FAILURE;
        }
        if let Err(err) = levee::run::ensemble::write_members(&e, &a.out) {
            eprintln!("error: {:#}", anyhow::Error::from(err));
            return ExitCode::FAILURE;
        }
        return match write_fragility(&a.out) {
            Ok(f) => {
                println!("{}", summary_line(&f));
                ExitCode::SUCCESS
            }
            Err(code) => code,
        };
    }
    let total = a.threads.unwrap_or_else(levee::service::cores).max(1);
    let parallel = a.parallel.min(e.members.len()).max(1);
    let threads = (total / parallel).max(1);
    eprintln!(
        "{parallel} member(s) at a time, {threads} thread(s) each, of {} core(s)",
        levee::service::cores()
    );
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        let registered =
            signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, Arc::clone(&flag))
                .and_then(|_| signal_hook::flag::register(sig, Arc::clone(&flag)));
        if let Err(err) = registered {
            eprintln!("error: installing the Ctrl-C handler: {err}");
            return ExitCode::FAILURE;
        }
    }
    let opts = EnsembleOptions {
        parallel,
        threads,
        deposits: (a.deposits.as_os_str() != "off").then(|| levee::run::Deposits {
            dir: a.deposits.clone(),
            reuse: !a.no_reuse,
        }),
        stop: levee::run::Stop::new(Arc::clone(&flag)),
        checkpoint_interval_s: a.checkpoint_interval_s,
    };
    let done = AtomicUsize::new(0);
    let n = e.members.len();
    let wall = Instant::now();
    let note = |note: Note<'_>| match note {
        Note::Started(m) => eprintln!("member {} (seed {}) started", m.index, m.seed),
        Note::Progress(m, p) => {
            let mut what = format!("{}, {:.4} s model", p.stage, p.model_time_s);
            if let Some(v) = p.mean_speed_m_s {
                what += &format!(", mean grain speed {v:.2e} m/s");
            }
            if let Some(h) = p.upstream_level_m {
                what += &format!(", upstream level {h:.2} m");
            }
            if p.stage == levee::run::Stage::Rise {
                what += &format!(", {:.0} % of the rise", 100.0 * p.rise_fraction);
            }
            eprintln!(
                "[{:.0} s] member {} (seed {}): {what}",
                wall.elapsed().as_secs_f64(),
                m.index,
                m.seed
            );
        }
        Note::Ended(m, end) => {
            let k = done.fetch_add(1, Ordering::SeqCst) + 1;
            let what = match end {
                MemberEnd::Finished(s) => format!(
                    "finished in {:.1} s: first settlement at H = {}, failure at H = {}{}",
                    s.wall_time_s,
                    head(s.first_settlement_head_difference_m),
                    head(s.failure_head_difference_m),
                    if s.deposit.as_ref().is_some_and(|d| d.reused) {
                        " (from a stored deposit)"
                    } else {
                        ""
                    }
                ),
                MemberEnd::Done => "finished before".into(),
                MemberEnd::Failed(why) => format!("failed: {why}"),
                MemberEnd::Stopped => "stopped (its checkpoint kept)".into(),
            };
            eprintln!(
                "[{k}/{n}, {:.0} s] member {} (seed {}) {what}",
                wall.elapsed().as_secs_f64(),
                m.index,
                m.seed
            );
        }
    };
    let ends = match run_ensemble(&e, &a.out, &opts, &note) {
        Ok(ends) => ends,
        Err(err) => {
            eprintln!("error: {:#}", anyhow::Error::from(err));
            return ExitCode::FAILURE;
        }
    };
    let stopped = flag.load(Ordering::SeqCst);
    let f = match write_fragility(&a.out) {
        Ok(f) => f,
        Err(code) => return code,
    };
    println!("{}", summary_line(&f));
    if stopped {
        let left = ends.iter().filter(|e| e.is_none()).count();
        eprintln!(
            "interrupted: {left} member(s) not started; the same command goes on where it \
             stopped"
        );
        return ExitCode::from(130);
    }
    ExitCode::SUCCESS
}

/// Aggregates the finished members in `out` and writes the fragility and its figures (a
/// warning without them).
fn write_fragility(out: &Path) -> Result<levee::tools::fragility::Fragility, ExitCode> {
    let f = levee::tools::fragility::aggregate(out)
        .and_then(|f| {
            levee::tools::fragility::write(out, &f)?;
            Ok(f)
        })
        .map_err(|err| {
            eprintln!("error: {}", levee::tools::error::report(&err));
            ExitCode::FAILURE
        })?;
    if let Err(err) = levee::tools::plot::plot_fragility(out) {
        eprintln!("warning: no figures: {}", levee::tools::error::report(&err));
    }
    Ok(f)
}

fn head(h: Option<f64>) -> String {
    h.map_or_else(|| "-".into(), |h| format!("{h:.2} m"))
}

/// One line on the ensemble's fragility.
pub fn summary_line(f: &levee::tools::fragility::Fragility) -> String {
    let failures = f.members.iter().filter(|m| m.failed == Some(true)).count();
    let fit = match (&f.failure.lognormal, &f.failure.lognormal_problem) {
        (Some(l), _) => format!(
            "log-normal fragility: median H = {:.2} m ({:.2}–{:.2}), beta = {:.3} ({:.3}–{:.3})",
            l.median_m,
            l.median_interval_m[0],
            l.median_interval_m[1],
            l.beta,
            l.beta_interval[0],
            l.beta_interval[1]
        ),
        (None, Some(why)) => format!("no log-normal fit: {why}"),
        (None, None) => "no log-normal fit".into(),
    };
    format!(
        "{} of {} member(s) finished ({} failed to run, {} not run, {} from a stored \
         deposit); {failures} failed by the top of the rise; {fit}",
        f.members_finished, f.members_total, f.members_failed, f.members_missing, f.deposits_reused
    )
}
