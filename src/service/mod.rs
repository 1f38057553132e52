//! The simulation service (DESIGN §3.2–3.5): OGC API – Processes – Part 1: Core over HTTP, live
//! WebSocket streams, the job store and the worker pool.
//!
//! Simulations never run on tokio's threads: each claimed job gets its own OS thread with its
//! own rayon pool ([`worker`]), and talks back through a stop flag, a progress slot read by the
//! job's heartbeat, and its live feed ([`live`]).
//!
//! The service owns the job store ([`store`]), the workers, the live feeds and their relay
//! between nodes, object storage ([`artifacts`]) and the routes ([`api`]). It is the last
//! layer: it uses the runner and the tools, and nothing in the library imports it.

pub mod api;
pub mod artifacts;
pub mod foxglove_ws;
pub mod isolate;
pub mod listen;
pub mod live;
pub mod metrics;
pub mod store;
pub mod worker;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Why the service could not start or serve.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The job store.
    #[error(transparent)]
    Store(#[from] store::StoreError),
    /// The artifact store.
    #[error(transparent)]
    Artifacts(#[from] artifacts::ArtifactsError),
    /// A file, a socket or the server itself.
    #[error("{context}")]
    Io {
        /// What was being done.
        context: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

/// A service operation's result.
pub type Result<T, E = ServiceError> = std::result::Result<T, E>;

fn io(context: String) -> impl FnOnce(std::io::Error) -> ServiceError {
    move |source| ServiceError::Io { context, source }
}
use sha2::{Digest, Sha256};
use uuid::Uuid;

use self::live::{Hub, Relay};
use self::store::{JobStore, SqlStore};

/// How `levee serve` runs.
#[derive(Clone, Debug)]
pub struct Config {
    /// Address to listen on.
    pub bind: SocketAddr,
    /// Data directory: the SQLite file and one folder per job.
    pub data_dir: PathBuf,
    /// Database URL; SQLite in the data directory when absent.
    pub database: Option<String>,
    /// Worker slots in this process (0: the API alone).
    pub workers: usize,
    /// rayon threads per simulation.
    pub threads_per_job: usize,
    /// Origins allowed by CORS (`*` for any; none when empty).
    pub cors_origins: Vec<String>,
    /// Largest request body (bytes).
    pub body_limit_bytes: usize,
    /// Worker lease; renewed every second by the job's heartbeat.
    pub lease: Duration,
    /// Whether writes need an API key: by default only when binding a non-loopback address.
    pub require_api_keys: Option<bool>,
    /// Attempts a job gets before the reaper fails it.
    pub max_attempts: i64,
    /// Wall seconds between checkpoints of a running simulation.
    pub checkpoint_interval_s: f64,
    /// How often an idle live stream is pinged.
    pub ws_ping: Duration,
    /// Object storage for the job artifacts (`s3://…`, `file:///…`), for nodes without a
    /// shared data directory.
    pub artifacts: Option<String>,
    /// What a job may ask for (grains, model time, memory…): a submission beyond them gets
    /// 400 with the estimate, and a worker refuses a stored job beyond its own.
    pub limits: crate::scenario::Limits,
    /// Where the simulations run: threads of this process, or child processes
    /// (`levee serve` and `levee worker` use children).
    pub isolation: isolate::Isolation,
    /// With keys required, whether anyone may read the jobs (statuses, results, files,
    /// streams); otherwise a key reads its own jobs and an admin key all.
    pub public_read: bool,
    /// The base URL clients reach the server under (`https://levee.example.org`), for the
    /// links and `Location` of every answer; the request's `Host` when absent.
    pub public_url: Option<String>,
    /// Whether `X-Forwarded-Proto` and `X-Forwarded-Host` are believed (behind a reverse
    /// proxy that sets them); they are ignored otherwise.
    pub trust_proxy: bool,
    /// Most jobs waiting in the queue; a submission beyond it gets 429 with `Retry-After`.
    pub max_queued: Option<usize>,
    /// The listener's connection limit and timeouts.
    pub connections: listen::ConnectionLimits,
    /// Keep prepared deposits in `data_dir/deposits` and start jobs from them
    /// ([`crate::run::deposit`]): `Some(true)` reuses and stores, `Some(false)` stores only.
    pub deposits: Option<bool>,
    /// Most members of one ensemble (`levee-fragility`), and most ensemble members one API
    /// key may have queued or running at once.
    pub max_ensemble_members: usize,
    /// The DEM backend of this process's workers: they claim the jobs that ask for it or for
    /// none, and run them on it.
    pub backend: crate::gpu::Backend,
}

impl Config {
    /// The defaults of `levee serve`.
    pub fn new(bind: SocketAddr, data_dir: PathBuf) -> Self {
        Config {
            bind,
            data_dir,
            database: None,
            workers: 1,
            threads_per_job: 1,
            cors_origins: Vec::new(),
            body_limit_bytes: 8 << 20,
            lease: Duration::from_secs(30),
            require_api_keys: None,
            max_attempts: 3,
            checkpoint_interval_s: 60.0,
            ws_ping: Duration::from_secs(15),
            artifacts: None,
            limits: crate::scenario::Limits::default(),
            isolation: isolate::Isolation::Thread,
            connections: listen::ConnectionLimits::default(),
            max_queued: Some(1000),
            public_read: false,
            public_url: None,
            trust_proxy: false,
            deposits: Some(true),
            max_ensemble_members: 256,
            backend: crate::gpu::Backend::Cpu,
        }
    }

    /// The database URL: the given one or SQLite in the data directory.
    pub fn database_url(&self) -> String {
        match &self.database {
            Some(u) => u.clone(),
            None => format!("sqlite://{}", self.data_dir.join("levee.sqlite").display()),
        }
    }

    /// Whether writes need a key.
    pub fn keys_required(&self) -> bool {
        self.require_api_keys
            .unwrap_or(!self.bind.ip().is_loopback())
    }
}

/// Why a running job was asked to stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum StopReason {
    /// Not asked.
    None = 0,
    /// A client dismissed it.
    Dismissed = 1,
    /// The server is shutting down (the job goes back to the queue).
    Shutdown = 2,
    /// The worker lost its lease (another worker owns the job now).
    LostLease = 3,
}

/// A job running in this process.
pub struct RunningJob {
    /// The flag the simulation watches.
    pub stop: Arc<AtomicBool>,
    /// Set with the stop when the worker lost the job: the simulation writes nothing more.
    pub abandon: Arc<AtomicBool>,
    reason: AtomicU8,
}

impl RunningJob {
    fn new() -> Self {
        RunningJob {
            stop: Arc::new(AtomicBool::new(false)),
            abandon: Arc::new(AtomicBool::new(false)),
            reason: AtomicU8::new(StopReason::None as u8),
        }
    }

    /// Asks the simulation to stop (the first reason given wins). A lost lease also abandons
    /// the outputs: another worker may be writing the job's folder by now.
    pub fn request_stop(&self, why: StopReason) {
        let _ = self.reason.compare_exchange(
            StopReason::None as u8,
            why as u8,
            Ordering::SeqCst,
            Ordering::SeqCst,
        );
        if self.reason() == StopReason::LostLease {
            self.abandon.store(true, Ordering::SeqCst);
        }
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Why it was asked to stop.
    pub fn reason(&self) -> StopReason {
        match self.reason.load(Ordering::SeqCst) {
            1 => StopReason::Dismissed,
            2 => StopReason::Shutdown,
            3 => StopReason::LostLease,
            _ => StopReason::None,
        }
    }
}

/// The state shared by the routes and the workers.
pub struct Service {
    /// The job store.
    pub store: Arc<dyn JobStore>,
    /// Live feeds.
    pub hub: Arc<Hub>,
    /// This node's live frames on their way to the other nodes.
    pub relay: Relay,
    /// The artifact store, when the artifacts live in object storage.
    pub artifacts: Option<Arc<artifacts::Artifacts>>,
    /// Configuration.
    pub cfg: Config,
    /// Jobs running in this process.
    pub running: Mutex<HashMap<Uuid, Arc<RunningJob>>>,
    /// Set on shutdown: workers stop claiming and running jobs stop at a checkpoint.
    pub shutting_down: AtomicBool,
    /// Prometheus metrics.
    pub metrics: metrics::Metrics,
    /// Worker loops alive.
    pub workers_alive: AtomicUsize,
    /// This process's worker id prefix.
    pub node: String,
}

impl Service {
    /// Opens the store (creating the data directory) and makes the state.
    pub async fn open(cfg: Config) -> Result<Arc<Service>> {
        std::fs::create_dir_all(cfg.data_dir.join("jobs"))
            .map_err(io(format!("creating {}", cfg.data_dir.display())))?;
        let store = SqlStore::open(&cfg.database_url()).await?;
        let node = format!(
            "{}-{}",
            std::env::var("HOSTNAME").unwrap_or_else(|_| "levee".into()),
            std::process::id()
        );
        let artifacts = cfg
            .artifacts
            .as_deref()
            .map(artifacts::Artifacts::open)
            .transpose()?
            .map(Arc::new);
        let hub = Arc::new(Hub::default());
        let jobs_dir = cfg.data_dir.join("jobs");
        let relay = Relay::start(store.clone(), node.clone(), jobs_dir.clone());
        live::receive_relayed(
            &(store.clone() as Arc<dyn JobStore>),
            hub.clone(),
            node.clone(),
            jobs_dir,
        );
        Ok(Arc::new(Service {
            store,
            hub,
            relay,
            artifacts,
            cfg,
            running: Mutex::new(HashMap::new()),
            shutting_down: AtomicBool::new(false),
            metrics: metrics::Metrics::new(),
            workers_alive: AtomicUsize::new(0),
            node,
        }))
    }

    /// The folder of a job's outputs.
    pub fn job_dir(&self, id: Uuid) -> PathBuf {
        self.cfg.data_dir.join("jobs").join(id.to_string())
    }

    /// The prepared deposits this process's jobs reuse and store, if it keeps them.
    pub fn deposits(&self) -> Option<crate::run::Deposits> {
        self.cfg.deposits.map(|reuse| crate::run::Deposits {
            dir: self.cfg.data_dir.join("deposits"),
            reuse,
        })
    }

    /// Asks every running job of this process to stop at a checkpoint.
    pub fn stop_all(&self, why: StopReason) {
        for j in self
            .running
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .values()
        {
            j.request_stop(why);
        }
    }
}

/// The SHA-256 (hex) under which an API key is stored.
pub fn key_hash(key: &str) -> String {
    let d = Sha256::digest(key.as_bytes());
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// The cores this process may use (1 when the system does not say).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Worker slots and threads per simulation from what was asked, sharing `cores` between them:
/// one worker unless asked, and as many threads each as leaves `workers × threads ≤ cores`
/// (at least one). An API-only node (0 workers) keeps the threads asked, or all the cores.
pub fn share_cores(workers: Option<usize>, threads: Option<usize>, cores: usize) -> (usize, usize) {
    let workers = workers.unwrap_or(1);
    let threads = threads
        .unwrap_or_else(|| cores.max(1) / workers.max(1))
        .max(1);
    (workers, threads)
}

/// A new random API key (`lv_` and 32 hex digits from two v4 UUIDs' random bits).
pub fn new_key() -> String {
    format!(
        "lv_{}{}",
        Uuid::new_v4().simple(),
        &Uuid::new_v4().simple().to_string()[..8]
    )
}

/// Runs the server until SIGTERM or Ctrl-C: binds, starts the workers, serves, and on the
/// signal stops taking jobs, checkpoints the running ones (they go back to the queue and
/// resume on the next start), closes the WebSockets with a reason, and returns.
pub async fn serve(cfg: Config) -> Result<()> {
    let svc = Service::open(cfg).await?;
    let listener = tokio::net::TcpListener::bind(svc.cfg.bind)
        .await
        .map_err(io(format!("binding {}", svc.cfg.bind)))?;
    let addr = listener
        .local_addr()
        .map_err(io("the listener's address".into()))?;
    eprintln!(
        "levee {} serving on http://{addr}/ (dashboard: http://{addr}/dashboard); database {}, {} worker(s) × {} thread(s) of {} core(s); data in {}",
        env!("CARGO_PKG_VERSION"),
        store::redact(&svc.cfg.database_url()),
        svc.cfg.workers,
        svc.cfg.threads_per_job,
        cores(),
        svc.cfg.data_dir.display(),
    );
    run_until(svc, listener, shutdown_signal()).await
}

/// Serves on `listener` until `signal` completes, then shuts down as [`serve`] describes.
pub async fn run_until(
    svc: Arc<Service>,
    listener: tokio::net::TcpListener,
    signal: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let workers = worker::start(svc.clone());
    let reaper = tokio::spawn(worker::reap_periodically(svc.clone()));
    let ensembles = tokio::spawn(worker::settle_periodically(svc.clone()));
    let (closing_tx, closing_rx) = tokio::sync::watch::channel(false);
    let app = api::router(svc.clone(), closing_rx);
    let svc2 = svc.clone();
    let graceful = async move {
        signal.await;
        eprintln!("levee: shutting down: no new jobs; running jobs checkpoint and requeue");
        svc2.shutting_down.store(true, Ordering::SeqCst);
        svc2.stop_all(StopReason::Shutdown);
        let _ = closing_tx.send(true);
    };
    listen::serve(listener, app, svc.cfg.connections, graceful).await;
    reaper.abort();
    ensembles.abort();
    // the workers end when their jobs have checkpointed
    let deadline = tokio::time::Instant::now() + Duration::from_secs(8);
    for w in workers {
        let _ = tokio::time::timeout_at(deadline, w).await;
    }
    Ok(())
}

/// `levee worker`: the worker loops without the HTTP API, until SIGTERM or Ctrl-C; then the
/// running jobs checkpoint and go back to the queue, as in [`serve`].
pub async fn work(cfg: Config) -> Result<()> {
    let svc = Service::open(cfg).await?;
    eprintln!(
        "levee {} worker {}: database {}, {} job(s) × {} thread(s) of {} core(s); data in {}",
        env!("CARGO_PKG_VERSION"),
        svc.node,
        store::redact(&svc.cfg.database_url()),
        svc.cfg.workers,
        svc.cfg.threads_per_job,
        cores(),
        svc.cfg.data_dir.display(),
    );
    let workers = worker::start(svc.clone());
    let reaper = tokio::spawn(worker::reap_periodically(svc.clone()));
    let ensembles = tokio::spawn(worker::settle_periodically(svc.clone()));
    shutdown_signal().await;
    reaper.abort();
    ensembles.abort();
    eprintln!("levee: worker shutting down: running jobs checkpoint and requeue");
    svc.shutting_down.store(true, Ordering::SeqCst);
    svc.stop_all(StopReason::Shutdown);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(8);
    for w in workers {
        let _ = tokio::time::timeout_at(deadline, w).await;
    }
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// `levee apikey create`: stores a new key's hash and returns the key (shown once).
pub async fn create_api_key(
    data_dir: &Path,
    database: Option<String>,
    name: &str,
    max_concurrent_jobs: i64,
    admin: bool,
) -> Result<String> {
    let mut cfg = Config::new(
        SocketAddr::from(([127, 0, 0, 1], 0)),
        data_dir.to_path_buf(),
    );
    cfg.database = database;
    std::fs::create_dir_all(data_dir).map_err(io(format!("creating {}", data_dir.display())))?;
    let store = SqlStore::open(&cfg.database_url()).await?;
    let key = new_key();
    store
        .add_api_key(name, &key_hash(&key), max_concurrent_jobs, admin)
        .await?;
    Ok(key)
}
