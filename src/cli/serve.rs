//! `levee serve` and `levee apikey` (DESIGN §3.1, §3.2).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use levee::service::{self, Config};

/// The options of the simulations a process runs (`levee serve` and `levee worker`).
#[derive(Args, Debug)]
pub struct JobArgs {
    /// Threads of each simulation [default: the machine's cores shared between the workers,
    /// workers × threads ≤ cores].
    #[arg(long)]
    threads_per_job: Option<usize>,
    /// Seconds a worker's lease lasts without a heartbeat (a dead worker's job is taken over
    /// after it).
    #[arg(long, default_value_t = 30.0)]
    lease_s: f64,
    /// Wall seconds between checkpoints of a running simulation (what a job taken over
    /// resumes from).
    #[arg(long, default_value_t = 60.0)]
    checkpoint_interval_s: f64,
    /// Object storage for the job artifacts (s3://bucket/prefix with AWS_* settings, in a
    /// build with the s3 feature, or file:///path), for nodes that do not share the data
    /// directory.
    #[arg(long)]
    artifacts: Option<String>,
    /// Largest estimated peak memory of one job (MiB): a submission that needs more is
    /// refused with the estimate. Each simulation's process is limited to twice this.
    #[arg(long, default_value_t = 4096.0)]
    max_job_memory_mb: f64,
    /// Where simulations run: `process` (a child process each, so that one that fails
    /// cannot take the server with it) or `thread` (in this process).
    #[arg(long, default_value = "process", value_parser = ["process", "thread"])]
    isolation: String,
    /// Prepared deposits in DATA_DIR/deposits: `reuse` (a job whose preparation hashes the
    /// same as a stored deposit starts from it; one that prepares stores its own), `store`
    /// (prepare every job, and store) or `off`.
    #[arg(long, default_value = "reuse", value_parser = ["reuse", "store", "off"])]
    deposits: String,
    /// The workers' DEM backend: cpu, or gpu (a GPU with f64 shaders, checked at the start).
    /// A worker claims the jobs whose scenario asks for its backend (dem.backend) or for
    /// none, and runs them on it.
    #[arg(long, default_value = "cpu")]
    backend: levee::gpu::Backend,
}

impl JobArgs {
    /// Sets `cfg` from these options; `workers` is what was asked of the worker slots.
    fn apply(self, cfg: &mut Config, workers: Option<usize>) -> Result<()> {
        (cfg.workers, cfg.threads_per_job) =
            service::share_cores(workers, self.threads_per_job, service::cores());
        cfg.lease = std::time::Duration::from_secs_f64(self.lease_s.max(1.0));
        cfg.checkpoint_interval_s = self.checkpoint_interval_s.max(0.1);
        cfg.artifacts = self.artifacts;
        cfg.deposits = match self.deposits.as_str() {
            "off" => None,
            "store" => Some(false),
            _ => Some(true),
        };
        cfg.limits.max_memory_bytes = self.max_job_memory_mb.max(1.0) * 1024.0 * 1024.0;
        cfg.backend = self.backend;
        if self.backend == levee::gpu::Backend::Gpu && cfg.workers > 0 {
            let a = levee::gpu::preferred_adapter()
                .map_err(|e| anyhow::anyhow!("--backend gpu: {e}"))?;
            eprintln!(
                "levee: the workers run the DEM on the GPU: {} ({}, {})",
                a.name, a.backend, a.driver
            );
        }
        cfg.isolation = match self.isolation.as_str() {
            "thread" => service::isolate::Isolation::Thread,
            _ => service::isolate::Isolation::current_exe(Some(
                (2.0 * cfg.limits.max_memory_bytes) as u64,
            ))
            .map_err(|e| anyhow::anyhow!("finding this program to run simulations with: {e}"))?,
        };
        Ok(())
    }
}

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
    /// Simulations run at once by this process (0: the API alone; workers run elsewhere)
    /// [default: 1].
    #[arg(long)]
    workers: Option<usize>,
    /// Origins allowed by CORS (repeat, or `*`).
    #[arg(long = "cors-origin")]
    cors_origins: Vec<String>,
    /// Largest request body (MiB).
    #[arg(long, default_value_t = 8)]
    body_limit_mb: usize,
    /// Require API keys even on loopback (a key then reads and dismisses its own jobs).
    #[arg(long)]
    require_api_keys: bool,
    /// The base URL clients reach the server under, for links and Location headers
    /// (e.g. https://levee.example.org); the request's Host header when absent.
    #[arg(long)]
    public_url: Option<url::Url>,
    /// Believe X-Forwarded-Proto and X-Forwarded-Host (behind a reverse proxy that sets
    /// them); they are ignored otherwise.
    #[arg(long)]
    trust_proxy: bool,
    /// With keys required, let anyone read jobs (statuses, results, files, streams).
    #[arg(long)]
    public_read: bool,
    /// Most jobs waiting in the queue (0: no limit); a submission beyond it gets 429 with
    /// Retry-After.
    #[arg(long, default_value_t = 1000)]
    max_queued: usize,
    /// Most members of one ensemble (levee-fragility), and most ensemble members one API key
    /// may have queued or running at once.
    #[arg(long, default_value_t = 256)]
    max_ensemble_members: usize,
    /// Most HTTP connections open at once (one over it is closed as it is accepted).
    #[arg(long, default_value_t = 1024)]
    max_connections: usize,
    /// Seconds a client has to send a request's headers; also the longest a keep-alive
    /// connection stays open between requests.
    #[arg(long, default_value_t = 60.0)]
    header_timeout_s: f64,
    /// Longest gap (s) between the parts of a request's body.
    #[arg(long, default_value_t = 60.0)]
    body_timeout_s: f64,
    #[command(flatten)]
    jobs: JobArgs,
}

/// `levee worker` options.
#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// Database URL shared with the API nodes (postgres://…; a SQLite file works for workers
    /// on the same machine).
    #[arg(long)]
    database: String,
    /// Data directory shared with the API nodes: job folders, checkpoints, trajectories.
    #[arg(long, default_value = "./levee-data")]
    data_dir: PathBuf,
    /// Simulations run at once by this worker [default: 1].
    #[arg(long)]
    max_jobs: Option<usize>,
    #[command(flatten)]
    jobs: JobArgs,
}

/// Runs workers only, until SIGTERM or Ctrl-C.
pub fn worker(a: WorkerArgs) -> Result<()> {
    let mut cfg = Config::new(SocketAddr::from(([127, 0, 0, 1], 0)), a.data_dir);
    cfg.database = Some(a.database);
    a.jobs
        .apply(&mut cfg, Some(a.max_jobs.unwrap_or(1).max(1)))?;
    Ok(runtime()?.block_on(service::work(cfg))?)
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
        /// The key may read and dismiss every key's jobs.
        #[arg(long)]
        admin: bool,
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
    cfg.cors_origins = a.cors_origins;
    cfg.body_limit_bytes = a.body_limit_mb.max(1) << 20;
    cfg.max_queued = (a.max_queued > 0).then_some(a.max_queued);
    cfg.max_ensemble_members = a.max_ensemble_members.max(1);
    cfg.connections = service::listen::ConnectionLimits {
        max_connections: a.max_connections.max(1),
        header_timeout: std::time::Duration::from_secs_f64(a.header_timeout_s.max(0.1)),
        body_timeout: std::time::Duration::from_secs_f64(a.body_timeout_s.max(0.1)),
    };
    a.jobs.apply(&mut cfg, a.workers)?;
    if a.require_api_keys {
        cfg.require_api_keys = Some(true);
    }
    cfg.public_read = a.public_read;
    cfg.public_url = a.public_url.map(|u| u.to_string());
    cfg.trust_proxy = a.trust_proxy;
    Ok(runtime()?.block_on(service::serve(cfg))?)
}

/// `levee apikey …`.
pub fn apikey(c: ApiKeyCommand) -> Result<()> {
    match c {
        ApiKeyCommand::Create {
            name,
            max_jobs,
            admin,
            data_dir,
            database,
        } => {
            let key = runtime()?.block_on(service::create_api_key(
                &data_dir, database, &name, max_jobs, admin,
            ))?;
            println!("{key}");
            eprintln!(
                "{} API key for {name:?} (at most {max_jobs} jobs at once); it is not shown again",
                if admin { "An admin" } else { "An" }
            );
            Ok(())
        }
    }
}

/// `levee submit` options.
#[derive(Args, Debug)]
pub struct SubmitArgs {
    /// The scenario (JSON).
    scenario: PathBuf,
    /// The server.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// Follow the job: print progress and probe lines until it ends.
    #[arg(long)]
    follow: bool,
    /// API key (also read from LEVEE_API_KEY).
    #[arg(long, env = "LEVEE_API_KEY")]
    api_key: Option<String>,
}

/// Submits a scenario; with `--follow`, prints the job's live frames and exits 0 only when it
/// ends successful.
pub fn submit(a: SubmitArgs) -> Result<std::process::ExitCode> {
    runtime()?.block_on(submit_async(a))
}

async fn submit_async(a: SubmitArgs) -> Result<std::process::ExitCode> {
    use anyhow::Context;
    use futures_util::StreamExt;
    use serde_json::Value;
    use std::process::ExitCode;
    let text = std::fs::read_to_string(&a.scenario)
        .with_context(|| format!("reading {}", a.scenario.display()))?;
    let scenario: Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not JSON", a.scenario.display()))?;
    let base = a.server.trim_end_matches('/').to_string();
    let client = reqwest::Client::new();
    let mut req = client
        .post(format!("{base}/processes/levee-failure/execution"))
        .json(&serde_json::json!({ "inputs": { "scenario": scenario } }));
    if let Some(k) = &a.api_key {
        req = req.bearer_auth(k);
    }
    let r = req
        .send()
        .await
        .with_context(|| format!("reaching {base}"))?;
    let code = r.status();
    let body: Value = r.json().await.unwrap_or(Value::Null);
    if code.as_u16() != 201 {
        eprintln!(
            "error: the server answered {code}: {}",
            body["detail"].as_str().unwrap_or("")
        );
        for p in body["problems"].as_array().into_iter().flatten() {
            eprintln!(
                "  {}: {}",
                p["pointer"].as_str().unwrap_or(""),
                p["reason"].as_str().unwrap_or("")
            );
        }
        return Ok(ExitCode::from(2));
    }
    let id = body["jobID"].as_str().unwrap_or_default().to_string();
    println!("job {id} {}", body["status"].as_str().unwrap_or(""));
    if !a.follow {
        return Ok(ExitCode::SUCCESS);
    }
    let mut url = format!("{}/jobs/{id}/stream", base.replacen("http", "ws", 1));
    if let Some(k) = &a.api_key {
        url.push_str(&format!("?api_key={k}"));
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(&url)
        .await
        .with_context(|| format!("opening {url}"))?;
    let mut last = String::new();
    while let Some(m) = ws.next().await {
        let tokio_tungstenite::tungstenite::Message::Text(t) = m? else {
            continue;
        };
        let f: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
        match f["type"].as_str() {
            Some("status") => {
                last = f["status"].as_str().unwrap_or("").to_string();
                eprintln!(
                    "[{:>3}%] {} {}",
                    f["progress"],
                    last,
                    f["message"].as_str().unwrap_or("")
                );
            }
            Some("probe") => println!(
                "t={:.1} s  level {:.2} m  head {:.2} m  uplift {:.1} kN/m  FS {}  settlement {:.3} m  tilt {:.2}°",
                f["time_s"].as_f64().unwrap_or(f64::NAN),
                f["upstream_level_m"].as_f64().unwrap_or(f64::NAN),
                f["head_m"].as_f64().unwrap_or(f64::NAN),
                f["uplift_kn_per_m"].as_f64().unwrap_or(f64::NAN),
                f["safety_factor"]
                    .as_f64()
                    .map_or("-".to_string(), |x| format!("{x:.2}")),
                f["settlement_m"].as_f64().unwrap_or(f64::NAN),
                f["tilt_deg"].as_f64().unwrap_or(f64::NAN),
            ),
            Some("event") => eprintln!(
                "event {} at {:.1} s",
                f["kind"].as_str().unwrap_or(""),
                f["time_s"].as_f64().unwrap_or(f64::NAN)
            ),
            Some("lagged") => eprintln!("(missed {} frames)", f["missed"]),
            _ => {}
        }
    }
    println!("job {id} {last}");
    Ok(if last == "successful" {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
