//! `levee run`, `levee validate` and `levee preset` (DESIGN §3.1).

use std::io::IsTerminal;
use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use levee::run::Progress;
use levee::scenario::presets::PRESETS;
use levee::scenario::{Limits, Scenario};

/// `levee preset NAME` / `--list`.
pub fn preset(name: Option<&str>, list: bool) -> ExitCode {
    if list || name.is_none() {
        for (n, d, _) in PRESETS {
            println!("{n:<14} {d}");
        }
        return ExitCode::SUCCESS;
    }
    let name = name.unwrap_or_default();
    match PRESETS.iter().find(|p| p.0 == name) {
        Some(p) => {
            print!("{}", p.2);
            ExitCode::SUCCESS
        }
        None => {
            let names: Vec<&str> = PRESETS.iter().map(|p| p.0).collect();
            eprintln!(
                "error: no preset {name:?}; the presets are {}",
                names.join(", ")
            );
            ExitCode::FAILURE
        }
    }
}

fn load(path: &Path, limits: &Limits) -> Result<Scenario, ExitCode> {
    let bytes = levee::files::read_limited(path, levee::files::MAX_SCENARIO_BYTES, "scenario")
        .map_err(|e| {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        })?;
    if levee::scenario::ensemble::is_ensemble(&bytes) {
        eprintln!(
            "error: {} is an ensemble document (it has an `ensemble` object): run it with \
             `levee ensemble {} --out DIR`",
            path.display(),
            path.display()
        );
        return Err(ExitCode::from(2));
    }
    Scenario::parse(&bytes, limits).map_err(|invalid| {
        eprint!("{}: {invalid}", path.display());
        ExitCode::from(2)
    })
}

/// The limits of a local run: the server's, with the memory this machine has available
/// (`MemAvailable` of /proc/meminfo, where there is one) or the given one.
pub fn local_limits(max_memory_mb: Option<f64>) -> Limits {
    let available = || {
        let text = std::fs::read_to_string("/proc/meminfo").ok()?;
        let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024.0)
    };
    Limits {
        max_memory_bytes: match max_memory_mb {
            Some(mb) => mb * 1024.0 * 1024.0,
            None => available().unwrap_or(f64::INFINITY),
        },
        ..Limits::default()
    }
}

/// `levee validate`: exit 0 with the scaling report, 2 with every problem, 1 when the file
/// cannot be read.
pub fn validate(path: &Path, limits: &Limits) -> ExitCode {
    let bytes = levee::files::read_limited(path, levee::files::MAX_SCENARIO_BYTES, "scenario")
        .unwrap_or_default();
    if levee::scenario::ensemble::is_ensemble(&bytes) {
        let ens = levee::scenario::ensemble::EnsembleLimits::default();
        return match super::ensemble::load(path, limits, &ens) {
            Ok(e) => {
                print!("{}", super::ensemble::members_table(&e, 50));
                if let Some(m) = e.members.first() {
                    println!("member 0:");
                    print!("{}", levee::scenario::scaling::report(&m.scenario));
                    for w in m.scenario.warnings() {
                        println!("warning: {w}");
                    }
                }
                ExitCode::SUCCESS
            }
            Err(code) => code,
        };
    }
    match load(path, limits) {
        Ok(s) => {
            print!("{}", levee::scenario::scaling::report(&s));
            for w in s.warnings() {
                println!("warning: {w}");
            }
            ExitCode::SUCCESS
        }
        Err(code) => code,
    }
}

/// `levee run SCENARIO --out DIR [--threads N] [--stop-after STAGE] [--resume | --from CKPT]`.
///
/// Ctrl-C (SIGINT) or SIGTERM stops the run as the service's dismissal does: the wet stages
/// save `latest.ckpt` where they are (a settling stage keeps its last one), the trajectory and
/// `probes.csv` keep what ran, and the command says how to resume and exits with 128 + the
/// signal's number. A second signal ends the process at once.
pub fn run(
    path: &Path,
    out: &Path,
    threads: usize,
    limits: &Limits,
    backend: Option<levee::gpu::Backend>,
    mut opts: levee::run::RunOptions,
) -> ExitCode {
    let s = match load(path, limits) {
        Ok(s) => s,
        Err(code) => return code,
    };
    opts.backend = match (backend, s.spec.dem.backend) {
        (Some(b), Some(asked)) if b != asked => {
            eprintln!(
                "error: the scenario asks for the {asked} backend (/dem/backend) and --backend \
                 says {b}: change one of them"
            );
            return ExitCode::FAILURE;
        }
        (Some(b), _) | (None, Some(b)) => b,
        (None, None) => levee::gpu::Backend::Cpu,
    };
    for w in s.warnings() {
        eprintln!("warning: {w}");
    }
    if threads == 0 {
        eprintln!("error: --threads must be at least 1");
        return ExitCode::FAILURE;
    }
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: starting the thread pool: {e}");
            return ExitCode::FAILURE;
        }
    };
    eprintln!(
        "{} thread(s) of {} core(s)",
        threads,
        levee::service::cores()
    );
    let signal = match on_signals() {
        Ok((flag, signal)) => {
            opts.stop = levee::run::Stop::new(flag);
            signal
        }
        Err(e) => {
            eprintln!("error: installing the Ctrl-C handler: {e}");
            return ExitCode::FAILURE;
        }
    };
    let tty = std::io::stderr().is_terminal();
    let bar = if tty {
        let b = ProgressBar::new(1000);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {msg} (ETA {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b.enable_steady_tick(Duration::from_millis(200));
        Some(b)
    } else {
        None
    };
    let mut last_stage = None;
    let mut last_log = Instant::now();
    let n = s.scaling.n;
    let mut on_progress = |p: &Progress| {
        let level = p
            .upstream_level_m
            .map(|h| format!(", upstream level {h:.2} m"))
            .unwrap_or_default()
            + &p.mean_speed_m_s
                .map(|v| {
                    format!(
                        ", mean grain speed {v:.2e} m/s, {:.0} % of the stage's time limit",
                        100.0 * p.stage_fraction
                    )
                })
                .unwrap_or_default();
        let msg = format!(
            "{}: t = {:.2} s prototype ({:.4} s model){level}",
            p.stage,
            p.model_time_s * n,
            p.model_time_s
        );
        match &bar {
            Some(b) => {
                b.set_position((1000.0 * p.rise_fraction) as u64);
                b.set_message(msg);
            }
            None => {
                if Some(p.stage) != last_stage || last_log.elapsed() > Duration::from_secs(5) {
                    eprintln!("{msg}");
                    last_log = Instant::now();
                }
            }
        }
        last_stage = Some(p.stage);
    };
    let opts_deposits = opts.deposits.as_ref().map(|d| d.dir.clone());
    let result = pool.install(|| levee::run::run(&s, out, &opts, &mut on_progress));
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    match result {
        Ok(summary) => {
            if let Some(d) = &summary.deposit {
                if d.reused {
                    eprintln!(
                        "started from the prepared deposit {} (its preparation took {:.1} s; \
                         --no-reuse prepares it again)",
                        d.key, d.preparation_wall_s
                    );
                } else if let Some(dir) = opts_deposits.as_ref() {
                    eprintln!("stored the prepared deposit {} in {}", d.key, dir.display());
                }
            }
            eprintln!(
                "done in {:.1} s: {} grains, {} DEM and {} fluid steps; outputs in {}",
                summary.wall_time_s,
                summary.particles,
                summary.dem_steps,
                summary.fluid_steps,
                out.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => match e.stopped() {
            Some(stopped) => {
                let sig = signal.load(Ordering::SeqCst);
                eprintln!("{}", interrupted(path, out, stopped, n, sig));
                ExitCode::from(128 + sig.min(127) as u8)
            }
            None => {
                eprintln!("error: {:#}", anyhow::Error::from(e));
                ExitCode::FAILURE
            }
        },
    }
}

/// Makes SIGINT and SIGTERM set a stop flag (and note which signal came) instead of killing
/// the process; a second one, with the flag already set, ends the process at once.
fn on_signals() -> std::io::Result<(Arc<AtomicBool>, Arc<AtomicUsize>)> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let flag = Arc::new(AtomicBool::new(false));
    let which = Arc::new(AtomicUsize::new(0));
    for sig in [SIGINT, SIGTERM] {
        // the shutdown first: on the first signal the flag is still false
        signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, Arc::clone(&flag))?;
        signal_hook::flag::register_usize(sig, Arc::clone(&which), sig as usize)?;
        signal_hook::flag::register(sig, Arc::clone(&flag))?;
    }
    Ok((flag, which))
}

/// What an interrupted run tells its user: where it stopped, what it kept, how to go on.
fn interrupted(
    scenario: &Path,
    out: &Path,
    stopped: &levee::run::Stopped,
    n: f64,
    sig: usize,
) -> String {
    let name = match sig {
        2 => "SIGINT".to_string(),
        15 => "SIGTERM".to_string(),
        other => format!("signal {other}"),
    };
    let mut msg = format!(
        "interrupted ({name}) in stage {} at t = {:.2} s prototype; probes.csv and \
         trajectory.mcap in {} hold what ran",
        stopped.stage,
        stopped.model_time_s * n,
        out.display()
    );
    let latest = out.join("checkpoints").join("latest.ckpt");
    match levee::run::checkpoint_model_time(&latest) {
        Ok(t) => {
            // the same sum of the same saved numbers (the checkpoint keeps every bit)
            let from = if t == stopped.model_time_s {
                "from where it stopped".to_string()
            } else {
                format!(
                    "from the last checkpoint, t = {:.2} s prototype (what ran after it runs \
                     again)",
                    t * n
                )
            };
            msg += &format!(
                "\nresume it {from} with:\n  levee run {} --out {} --resume",
                scenario.display(),
                out.display()
            );
        }
        Err(_) => msg += "\nno checkpoint was saved yet: a new run starts from the beginning",
    }
    msg
}
