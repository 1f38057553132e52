//! Command-line front end (clap). Subcommands map one to one onto library entry points.

mod bench;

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
    /// Benchmarks (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Checks a scenario document: prints every problem (exit 2) or the scaling report.
    Validate {
        /// The scenario (JSON).
        scenario: std::path::PathBuf,
    },
}

/// Parses the arguments and runs the command; errors are printed with their causes.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Bench(b) => bench::run(b),
        Command::Validate { scenario } => return validate(&scenario),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// `levee validate`: exit 0 with the scaling report, 2 with every problem, 1 when the file
/// cannot be read.
fn validate(path: &std::path::Path) -> ExitCode {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("error: reading {}: {e}", path.display());
            return ExitCode::FAILURE;
        }
    };
    match levee::scenario::Scenario::parse(&bytes, &levee::scenario::Limits::default()) {
        Ok(s) => {
            print!("{}", levee::scenario::scaling::report(&s));
            ExitCode::SUCCESS
        }
        Err(invalid) => {
            eprint!("{}: {invalid}", path.display());
            ExitCode::from(2)
        }
    }
}
