//! Command-line front end (clap). Subcommands map one to one onto library entry points.

mod bench;
mod ensemble;
mod run;
mod serve;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// levee: coupled DEM / pore-water simulation of flood-induced failure of levees and hydraulic
/// structures.
#[derive(Parser, Debug)]
#[command(name = "levee", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Runs the service: the OGC API - Processes over HTTP, live streams, the dashboard and
    /// the workers.
    Serve(serve::ServeArgs),
    /// Runs workers only, sharing a database and a data directory with the API nodes.
    Worker(serve::WorkerArgs),
    /// Submits a scenario to a server; `--follow` prints its progress and probes live.
    Submit(serve::SubmitArgs),
    /// API keys for the service.
    #[command(subcommand)]
    Apikey(serve::ApiKeyCommand),
    /// Benchmarks (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Checks a scenario document: prints every problem (exit 2) or the scaling report.
    Validate {
        /// The scenario (JSON).
        scenario: std::path::PathBuf,
        /// Largest estimated peak memory of the run (MiB); the memory this machine has
        /// available by default.
        #[arg(long)]
        max_memory_mb: Option<f64>,
    },
    /// Runs a scenario locally: writes summary.json, probes.csv and trajectory.mcap.
    Run {
        /// The scenario (JSON).
        scenario: std::path::PathBuf,
        /// Output directory (created).
        #[arg(long)]
        out: std::path::PathBuf,
        /// Worker threads (the result is bitwise the same for any count) [default: the
        /// machine's cores].
        #[arg(long)]
        threads: Option<usize>,
        /// Stop after this stage (its checkpoint is in DIR/checkpoints/STAGE.ckpt).
        #[arg(long)]
        stop_after: Option<levee::run::Stage>,
        /// Resume the run in --out from its latest checkpoint.
        #[arg(long, conflicts_with = "from")]
        resume: bool,
        /// Start from a checkpoint of an earlier run with the same grains (a saved stage).
        #[arg(long)]
        from: Option<std::path::PathBuf>,
        /// Wall seconds between checkpoints within a stage.
        #[arg(long, default_value_t = 300.0)]
        checkpoint_interval_s: f64,
        /// Largest estimated peak memory of the run (MiB): a scenario that needs more is
        /// refused with the estimate; the memory this machine has available by default.
        #[arg(long)]
        max_memory_mb: Option<f64>,
        /// Folder of prepared deposits (`<key>.ckpt`): a run whose preparation (grains, seed,
        /// domain, g-level, structures, settling) hashes the same as a stored one starts from
        /// it, and a run that prepares stores its own; `off` for neither. The service keeps
        /// its own in DATA_DIR/deposits.
        #[arg(long, env = "LEVEE_DEPOSITS", default_value = "./levee-data/deposits")]
        deposits: std::path::PathBuf,
        /// Prepare the deposit even when one is stored (and store it in its place).
        #[arg(long)]
        no_reuse: bool,
        /// Where the DEM steps: cpu, or gpu (a GPU through wgpu with f64 shaders: every stage's
        /// grains, structures and clumps, the fluid of the coupled stages on the CPU). An error
        /// naming the reason when no adapter can run it, never a fallback [default: the
        /// scenario's dem.backend, else cpu].
        #[arg(long)]
        backend: Option<levee::gpu::Backend>,
        /// With --backend gpu, what each fluid step exchanges: `motion` (every grain's
        /// position and velocity to the CPU, its fluid force back) or `cells` (the grains'
        /// sums per fluid cell to the CPU, the cells' fields back: the averaging and the forces
        /// on the device, the grains read only at the probes).
        #[arg(long, default_value = "motion")]
        gpu_exchange: levee::gpu::Exchange,
    },
    /// Runs an ensemble's members locally and writes its fragility curves: fragility.json,
    /// fragility.csv and the figures.
    Ensemble(ensemble::EnsembleArgs),
    /// Runs the verification cases and prints case, reference, expected, measured, error,
    /// tolerance and pass; exit 0 only if all pass.
    Verify {
        /// The small versions (seconds).
        #[arg(long)]
        quick: bool,
        /// One JSON array instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Prints what a trajectory holds: channels, schemas, message counts, time range,
    /// metadata, attachments and events.
    Inspect {
        /// An MCAP file.
        file: std::path::PathBuf,
    },
    /// Rewrites every complete record of a truncated trajectory into a valid MCAP file.
    Recover {
        /// The damaged MCAP file.
        file: std::path::PathBuf,
        /// Where to write the recovered file.
        #[arg(short = 'o', long = "out")]
        out: std::path::PathBuf,
    },
    /// Draws a run's figures (or an ensemble's, from its fragility.json) into DIR/plots.
    Plot {
        /// A run's or an ensemble's output directory.
        dir: std::path::PathBuf,
    },
    /// Writes a run's probe series for a flood-forecasting platform: Delft-FEWS PI-XML or
    /// PI-JSON time series, or long-format CSV.
    Export {
        /// A run's output directory (with probes.csv).
        dir: std::path::PathBuf,
        /// pi-xml, pi-json or csv-long.
        #[arg(long, default_value = "pi-xml", value_parser = clap::builder::PossibleValuesParser::new(levee::tools::export::Format::NAMES))]
        format: String,
        /// The time of prototype time zero (RFC 3339); 1970-01-01T00:00:00Z by default.
        #[arg(long)]
        t0: Option<String>,
        /// Output file; standard output when absent.
        #[arg(short = 'o', long = "out")]
        out: Option<std::path::PathBuf>,
    },
    /// The execute step of a Delft-FEWS General Adapter: reads the PI run file and the
    /// upstream water level series it points to, runs the scenario with that hydrograph, and
    /// writes the probe series as PI-XML and the diagnostics as pi_diag.xml; exit 1 on failure.
    FewsAdapter {
        /// The PI run file (pi_run.xml).
        run_file: std::path::PathBuf,
        /// Threads of the simulation [default: the machine's cores].
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Runs one job of a worker in a process of its own (the worker starts it; hidden).
    #[command(name = "job-exec", hide = true)]
    JobExec {
        /// The job's folder.
        #[arg(long)]
        dir: std::path::PathBuf,
        /// Simulation threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Wall seconds between checkpoints.
        #[arg(long, default_value_t = 60.0)]
        checkpoint_interval_s: f64,
        /// The scenario's memory limit (MiB), as the server's admission.
        #[arg(long)]
        max_memory_mb: Option<f64>,
        /// This process's data-segment limit (bytes).
        #[arg(long)]
        memory_limit_bytes: Option<u64>,
        /// Folder of prepared deposits to reuse and store.
        #[arg(long)]
        deposits: Option<std::path::PathBuf>,
        /// Prepare the deposit even when one is stored.
        #[arg(long)]
        no_reuse: bool,
        /// The worker's DEM backend.
        #[arg(long, default_value = "cpu")]
        backend: levee::gpu::Backend,
    },
    /// Prints a preset scenario, or lists them.
    Preset {
        /// Preset name (see --list).
        name: Option<String>,
        /// List the presets.
        #[arg(long)]
        list: bool,
    },
}

/// Parses the arguments and runs the command; errors are printed with their causes.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(
        cli.command,
        Command::Serve(_) | Command::Worker(_) | Command::Submit(_) | Command::JobExec { .. }
    ) {
        // a command that prints ends quietly when its reader goes (`levee preset x | head`),
        // as other command-line tools do, instead of panicking on the broken pipe; the
        // server and the job's child keep ignoring the signal and handle the error
        // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    let result = match cli.command {
        Command::Bench(b) => bench::run(b),
        Command::Serve(a) => serve::serve(a),
        Command::Worker(a) => serve::worker(a),
        Command::Apikey(c) => serve::apikey(c),
        Command::Submit(a) => {
            return serve::submit(a).unwrap_or_else(|e| {
                eprintln!("error: {e:#}");
                ExitCode::FAILURE
            });
        }
        Command::Validate {
            scenario,
            max_memory_mb,
        } => return run::validate(&scenario, &run::local_limits(max_memory_mb)),
        Command::Run {
            scenario,
            out,
            threads,
            stop_after,
            resume,
            from,
            checkpoint_interval_s,
            max_memory_mb,
            deposits,
            no_reuse,
            backend,
            gpu_exchange,
        } => {
            let threads = threads.unwrap_or_else(levee::service::cores);
            let deposits = (deposits.as_os_str() != "off").then_some(levee::run::Deposits {
                dir: deposits,
                reuse: !no_reuse,
            });
            let from = if resume {
                Some(out.join("checkpoints").join("latest.ckpt"))
            } else {
                from
            };
            let opts = levee::run::RunOptions {
                stop_after,
                from,
                checkpoint_interval_s,
                submitted: levee::files::read_limited(
                    &scenario,
                    levee::files::MAX_SCENARIO_BYTES,
                    "scenario",
                )
                .ok(),
                threads,
                deposits,
                exchange: gpu_exchange,
                ..Default::default()
            };
            return run::run(
                &scenario,
                &out,
                threads,
                &run::local_limits(max_memory_mb),
                backend,
                opts,
            );
        }
        Command::Preset { name, list } => return run::preset(name.as_deref(), list),
        Command::JobExec {
            dir,
            threads,
            checkpoint_interval_s,
            max_memory_mb,
            memory_limit_bytes,
            deposits,
            no_reuse,
            backend,
        } => {
            let mut limits = levee::scenario::Limits::default();
            if let Some(mb) = max_memory_mb {
                limits.max_memory_bytes = mb * 1024.0 * 1024.0;
            }
            return levee::service::isolate::child_main(levee::service::isolate::ChildOptions {
                dir,
                threads,
                checkpoint_interval_s,
                limits,
                memory_limit_bytes,
                deposits: deposits.map(|dir| levee::run::Deposits {
                    dir,
                    reuse: !no_reuse,
                }),
                backend,
            });
        }
        Command::Verify { quick, json } => {
            return match levee::tools::verify::run_all(quick) {
                Ok(cases) => {
                    if json {
                        println!("{}", serde_json::to_string(&cases).unwrap_or_default());
                    } else {
                        print!("{}", levee::tools::verify::table(&cases));
                    }
                    if cases.iter().all(|c| c.pass) {
                        ExitCode::SUCCESS
                    } else {
                        ExitCode::FAILURE
                    }
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::FAILURE
                }
            };
        }
        Command::Inspect { file } => levee::tools::inspect::inspect(&file)
            .map(|r| print!("{r}"))
            .map_err(anyhow::Error::from),
        Command::Recover { file, out } => levee::tools::recover::recover(&file, &out)
            .map(|r| {
                println!(
                    "{}: {} messages, {} metadata records, {} attachments{}",
                    out.display(),
                    r.messages,
                    r.metadata,
                    r.attachments,
                    if r.truncated {
                        " (the input was truncated)"
                    } else {
                        ""
                    }
                );
            })
            .map_err(anyhow::Error::from),
        Command::Export {
            dir,
            format,
            t0,
            out,
        } => export(&dir, &format, t0.as_deref(), out.as_deref()),
        Command::FewsAdapter { run_file, threads } => {
            levee::tools::fews::adapter(&run_file, threads.unwrap_or_else(levee::service::cores))
                .map(|r| {
                    for (level, line) in &r.diagnostics {
                        eprintln!("levee: [{level}] {line}");
                    }
                })
                .map_err(anyhow::Error::from)
        }
        Command::Ensemble(a) => return ensemble::ensemble(a),
        Command::Plot { dir } => if dir.join("fragility.json").is_file() {
            levee::tools::plot::plot_fragility(&dir)
        } else {
            levee::tools::plot::plot(&dir)
        }
        .map(|files| {
            for f in files {
                println!("{}", f.display());
            }
        })
        .map_err(anyhow::Error::from),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn export(
    dir: &std::path::Path,
    format: &str,
    t0: Option<&str>,
    out: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    use levee::tools::export;
    let f = export::Format::parse(format).expect("clap checked the name");
    let t0 = match t0 {
        Some(s) => export::parse_t0(s)?,
        None => jiff::Timestamp::UNIX_EPOCH,
    };
    let text = export::export_dir(dir, f, t0)?;
    match out {
        Some(p) => {
            std::fs::write(p, text).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))
        }
        None => {
            print!("{text}");
            Ok(())
        }
    }
}
