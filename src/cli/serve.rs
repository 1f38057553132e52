//! `levee serve` and `levee apikey` (DESIGN §3.1, §3.2).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use levee::service::{self, Config};

/// `levee serve` options.
#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Address to listen on (a non-loopback address makes API keys mandatory for writes).
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: SocketAddr,
    /// Data directory: the SQLite database and one folder per job.
    #[arg(long, default_value = "./levee-data")]
    data_dir: PathBuf,
    /// Database URL (sqlite://PATH or postgres://…); SQLite in the data directory by default.
    #[arg(long)]
    database: Option<String>,
    /// Simulations run at once by this process (0: the API alone; workers run elsewhere).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Threads of each simulation.
    #[arg(long, default_value_t = 1)]
    threads_per_job: usize,
    /// Origins allowed by CORS (repeat, or `*`).
    #[arg(long = "cors-origin")]
    cors_origins: Vec<String>,
    /// Largest request body (MiB).
    #[arg(long, default_value_t = 8)]
    body_limit_mb: usize,
    /// Require API keys for writes even on loopback.
    #[arg(long)]
    require_api_keys: bool,
}

/// `levee apikey` commands.
#[derive(Subcommand, Debug)]
pub enum ApiKeyCommand {
    /// Makes a key and prints it (once: only its hash is stored).
    Create {
        /// Who the key is for.
        #[arg(long)]
        name: String,
        /// Queued and running jobs the key may have at once.
        #[arg(long, default_value_t = 4)]
        max_jobs: i64,
        /// Data directory (for the default SQLite database).
        #[arg(long, default_value = "./levee-data")]
        data_dir: PathBuf,
        /// Database URL.
        #[arg(long)]
        database: Option<String>,
    },
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
}

/// Runs the server until SIGTERM or Ctrl-C.
pub fn serve(a: ServeArgs) -> Result<()> {
    let mut cfg = Config::new(a.bind, a.data_dir);
    cfg.database = a.database;
    cfg.workers = a.workers;
    cfg.threads_per_job = a.threads_per_job.max(1);
    cfg.cors_origins = a.cors_origins;
    cfg.body_limit_bytes = a.body_limit_mb.max(1) << 20;
    if a.require_api_keys {
        cfg.require_api_keys = Some(true);
    }
    runtime()?.block_on(service::serve(cfg))
}

/// `levee apikey …`.
pub fn apikey(c: ApiKeyCommand) -> Result<()> {
    match c {
        ApiKeyCommand::Create {
            name,
            max_jobs,
            data_dir,
            database,
        } => {
            let key = runtime()?.block_on(service::create_api_key(
                &data_dir, database, &name, max_jobs,
            ))?;
            println!("{key}");
            eprintln!(
                "API key for {name:?} (at most {max_jobs} jobs at once); it is not shown again"
            );
            Ok(())
        }
    }
}
