//! The job store (DESIGN §3.5): jobs, their leases and the API keys, in SQLite (the embedded
//! default) or PostgreSQL.
//!
//! Claiming takes the oldest accepted job, sets it running under a lease that the worker renews
//! with a heartbeat, and bumps its attempt number. Every later write by the worker names that
//! attempt and only lands while the job is still running under it (fencing): a worker that lost
//! its lease (it stalled, the reaper requeued the job, another worker took it) can no longer
//! change the job. The reaper requeues running jobs whose lease expired, up to their maximum
//! number of attempts, after which the job fails.
//!
//! Both dialects run the same statements through sqlx's `Any` driver (SQLite reads `$1`
//! parameters too), with their own migrations (`migrations/sqlite`, `migrations/postgres`, the
//! same versions). Where they differ: PostgreSQL claims with `FOR UPDATE SKIP LOCKED` (SQLite
//! has one writer at a time, so its claim statement is atomic as it is) and wakes workers on
//! every node with `NOTIFY levee_jobs`; SQLite wakes the workers of its own process. Both also
//! poll, so a lost wake-up costs at most the poll interval.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use async_trait::async_trait;
use serde::Serialize;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Row};
use tokio::sync::Notify;
use uuid::Uuid;

/// Why the job store could not answer.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A database URL of neither dialect.
    #[error("unsupported database URL {0:?}: use sqlite://PATH or postgres://…")]
    Url(String),
    /// The database could not be reached.
    #[error("connecting to {url}")]
    Connect {
        /// The URL, its password redacted.
        url: String,
        /// Why.
        #[source]
        source: sqlx::Error,
    },
    /// The database answered, but cannot be used (a damaged file, a refused login, …).
    #[error("the database {url} cannot be used: {what}; {hint}")]
    Unusable {
        /// The URL, its password redacted.
        url: String,
        /// What is wrong.
        what: String,
        /// What to do.
        hint: &'static str,
    },
    /// The migrations failed.
    #[error("migrating the database")]
    Migrate(#[source] sqlx::migrate::MigrateError),
    /// A query failed.
    #[error(transparent)]
    Database(#[from] sqlx::Error),
    /// A stored value that this build cannot read.
    #[error("{0} in the store")]
    Corrupt(String),
}

/// A store operation's result.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// A job's status (OGC API – Processes `statusCode`): the live frames' type.
pub use crate::run::frame::JobStatus as Status;

/// A job as stored.
#[derive(Clone, Debug)]
pub struct Job {
    /// Job id.
    pub id: Uuid,
    /// Process id (`levee-failure`, `echo`).
    pub process_id: String,
    /// Status.
    pub status: Status,
    /// Progress, 0–100.
    pub progress: i64,
    /// Human-readable state (stage, upstream level).
    pub message: String,
    /// The execute request's inputs (JSON).
    pub inputs: String,
    /// The API key that submitted it.
    pub api_key_id: Option<String>,
    /// Times, milliseconds since the Unix epoch.
    pub created_ms: i64,
    /// Set when first claimed.
    pub started_ms: Option<i64>,
    /// Set when it ended.
    pub finished_ms: Option<i64>,
    /// Last change.
    pub updated_ms: i64,
    /// Attempt number (0 before the first claim): the fencing token.
    pub attempt: i64,
    /// Attempts allowed before the reaper fails the job.
    pub max_attempts: i64,
    /// The worker holding the lease.
    pub worker: Option<String>,
    /// When the lease expires.
    pub lease_until_ms: Option<i64>,
    /// A client asked to dismiss it while it ran.
    pub dismiss_requested: bool,
    /// The results document (JSON) of a successful job.
    pub results: Option<String>,
    /// Why it failed.
    pub error: Option<String>,
    /// The DEM backend it asks for (`cpu`, `gpu`); none: any worker's.
    pub backend: Option<String>,
}

/// A job to create.
#[derive(Clone, Debug)]
pub struct NewJob {
    /// The job's id (chosen by the caller, who may have made its folder already).
    pub id: Uuid,
    /// Process id.
    pub process_id: String,
    /// The inputs (JSON).
    pub inputs: String,
    /// Submitting key.
    pub api_key_id: Option<String>,
    /// Attempts allowed.
    pub max_attempts: i64,
    /// For a process that ran at once (synchronous `echo` submitted asynchronously): the job
    /// is stored already successful with these results.
    pub done_results: Option<String>,
    /// The DEM backend it asks for (its scenario's `dem.backend`): only a worker of that
    /// backend claims it; none: any worker.
    pub backend: Option<String>,
}

/// An ensemble's state, from its members.
#[derive(Clone, Debug)]
pub struct ParentUpdate {
    /// Its status.
    pub status: Status,
    /// Its progress (the members' mean).
    pub progress: i64,
    /// What it is doing.
    pub message: String,
    /// Its results document, once it ends successful.
    pub results: Option<String>,
    /// Why it failed.
    pub error: Option<String>,
}

/// Which jobs to list.
#[derive(Clone, Debug, Default)]
pub struct JobFilter {
    /// Only these statuses (all when empty).
    pub statuses: Vec<Status>,
    /// Only this process.
    pub process_id: Option<String>,
    /// Page size.
    pub limit: i64,
    /// Jobs to skip (newest first).
    pub offset: i64,
    /// Only the jobs of this API key (by id).
    pub owner: Option<String>,
    /// Leave out the members of ensembles (their parents stay).
    pub without_members: bool,
}

/// What a heartbeat learns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// The worker still holds the job under its attempt (false once it was dismissed, which
    /// ends the running status at once, or taken over by another worker).
    pub owned: bool,
}

/// How a worker's attempt ended.
#[derive(Clone, Debug)]
pub enum Outcome {
    /// Results document (JSON).
    Successful(String),
    /// Error message.
    Failed(String),
    /// Back to the queue (the worker is shutting down; the job resumes from its checkpoint).
    Requeue,
    /// The dismissal it was asked for is done.
    Dismissed,
}

/// One claim of a job by a worker, as recorded.
#[derive(Clone, Debug, Serialize)]
pub struct Attempt {
    /// The attempt number (the fencing token).
    pub attempt: i64,
    /// The worker that claimed it.
    pub worker: String,
    /// When it was claimed (ms since the Unix epoch).
    pub started_ms: i64,
    /// When it ended: the worker's own report, or the reaper's when the lease expired.
    pub ended_ms: Option<i64>,
    /// `successful`, `failed`, `requeued`, `dismissed`, `lease expired`, `lost lease`.
    pub outcome: Option<String>,
    /// The model time (s) of the checkpoint the attempt resumed from.
    pub resumed_from_s: Option<f64>,
}

/// An API key as stored (the key itself is never stored, only its SHA-256).
#[derive(Clone, Debug)]
pub struct ApiKey {
    /// Key id.
    pub id: String,
    /// Who it is for.
    pub name: String,
    /// Accepted and running jobs allowed at once.
    pub max_concurrent_jobs: i64,
    /// Whether the key may read and dismiss every key's jobs.
    pub admin: bool,
}

/// The job store.
#[async_trait]
pub trait JobStore: Send + Sync {
    /// The dialect's name (`sqlite`, `postgres`).
    fn dialect(&self) -> &'static str;
    /// Whether the database answers.
    async fn ping(&self) -> Result<()>;
    /// Queues a job.
    async fn create(&self, new: NewJob) -> Result<Job>;
    /// One job.
    async fn get(&self, id: Uuid) -> Result<Option<Job>>;
    /// A page of jobs, newest first, and the number matching.
    async fn list(&self, filter: &JobFilter) -> Result<(Vec<Job>, i64)>;
    /// Claims the oldest accepted job for `worker`, whose DEM backend is `backend` (`cpu`,
    /// `gpu`), with a lease of `lease`: a job that asks for another backend is left for a
    /// worker of that one.
    async fn claim(&self, worker: &str, backend: &str, lease: Duration) -> Result<Option<Job>>;
    /// Renews the lease and records progress, fenced by `attempt`.
    async fn heartbeat(
        &self,
        id: Uuid,
        attempt: i64,
        lease: Duration,
        progress: i64,
        message: &str,
    ) -> Result<Heartbeat>;
    /// Ends an attempt, fenced by `attempt`; false when the worker no longer owned the job.
    async fn finish(&self, id: Uuid, attempt: i64, outcome: Outcome) -> Result<bool>;
    /// Dismisses a job: a queued or finished one at once, a running one is marked and its
    /// worker stops it. None when there is no such job.
    async fn dismiss(&self, id: Uuid) -> Result<Option<Job>>;
    /// Removes a job that has ended, with its attempts (the dismissal of a finished job: it
    /// is gone, and its id answers 404 from then on). `false` when there was no such job.
    async fn forget(&self, id: Uuid) -> Result<bool>;
    /// Requeues (or, past their attempts, fails) running jobs whose lease expired.
    async fn reap(&self) -> Result<u64>;
    /// Jobs per status.
    async fn counts(&self) -> Result<Vec<(Status, i64)>>;
    /// Waits until a job may be waiting, or `timeout`.
    async fn wait_for_work(&self, timeout: Duration);
    /// Stores a new API key's hash.
    async fn add_api_key(
        &self,
        name: &str,
        hash: &str,
        max_concurrent_jobs: i64,
        admin: bool,
    ) -> Result<ApiKey>;
    /// The key with this hash.
    async fn api_key(&self, hash: &str) -> Result<Option<ApiKey>>;
    /// Accepted and running jobs of a key.
    async fn active_jobs(&self, api_key_id: &str) -> Result<i64>;
    /// The attempts of a job, in order.
    async fn attempts(&self, id: Uuid) -> Result<Vec<Attempt>>;
    /// Ensemble members of an API key queued or running.
    async fn active_members(&self, api_key_id: &str) -> Result<i64>;
    /// Creates an ensemble's parent job (never claimed by a worker) and its members (ordinary
    /// jobs, queued), in one transaction: all or nothing.
    async fn create_ensemble(&self, parent: NewJob, members: Vec<NewJob>) -> Result<Job>;
    /// An ensemble's members, in their order.
    async fn members(&self, parent: Uuid) -> Result<Vec<Job>>;
    /// The ensemble a job is a member of.
    async fn parent_of(&self, member: Uuid) -> Result<Option<Uuid>>;
    /// The ensembles not ended yet.
    async fn open_parents(&self) -> Result<Vec<Uuid>>;
    /// Records an ensemble's state; false when it had ended (or been dismissed) already.
    async fn update_parent(&self, id: Uuid, update: ParentUpdate) -> Result<bool>;
    /// Records that an attempt resumed from a checkpoint at `model_time_s`.
    async fn note_resume(&self, id: Uuid, attempt: i64, model_time_s: f64) -> Result<()>;
    /// Sends a live frame to the other nodes (PostgreSQL `NOTIFY levee_frames`; nothing on
    /// SQLite, whose jobs all run in one process).
    async fn relay(&self, payload: &str) -> Result<()>;
    /// The frames other nodes relay, when this store carries them.
    fn relayed(&self) -> Option<tokio::sync::broadcast::Receiver<String>>;
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// SQL dialect of a store.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dialect {
    /// SQLite, one file, WAL.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

/// The store on SQLite or PostgreSQL.
pub struct SqlStore {
    /// The pool; replaced by a fresh one after a write failed on SQLite ([`SqlStore::fault`]).
    pool: std::sync::RwLock<AnyPool>,
    /// Set when a write failed in a way that leaves SQLite's connections unusable (a
    /// read-only or failing file): the next use opens new connections.
    reset: std::sync::atomic::AtomicBool,
    /// The URL connections are made with.
    connect_url: String,
    /// The pool's settings, for a fresh pool.
    options: AnyPoolOptions,
    dialect: Dialect,
    wake: Arc<Notify>,
    url: String,
    frames: tokio::sync::broadcast::Sender<String>,
}

/// The columns of a job list: the job's documents (inputs and results, megabytes each for a
/// listed deposit) are left out.
const LIST_COLUMNS: &str = "id, process_id, status, progress, message, '' AS inputs, \
     api_key_id, created_ms, started_ms, finished_ms, updated_ms, attempt, max_attempts, \
     worker, lease_until_ms, dismiss_requested, NULL AS results, error, backend";

/// The PostgreSQL notification channel that wakes workers.
const CHANNEL: &str = "levee_jobs";
/// The PostgreSQL notification channel that carries live frames between nodes.
const FRAMES: &str = "levee_frames";
/// The largest `NOTIFY` payload PostgreSQL takes is 8,000 bytes.
pub const RELAY_MAX_BYTES: usize = 7_900;

/// The pool's settings: a few connections, SQLite in WAL mode with a busy timeout.
fn pool_options(dialect: Dialect) -> AnyPoolOptions {
    let opts = AnyPoolOptions::new()
        .max_connections(match dialect {
            Dialect::Sqlite => 4,
            Dialect::Postgres => 8,
        })
        .acquire_timeout(Duration::from_secs(10));
    if dialect == Dialect::Sqlite {
        opts.after_connect(|conn, _| {
            Box::pin(async move {
                sqlx::raw_sql(
                    "PRAGMA journal_mode = WAL; PRAGMA busy_timeout = 10000; \
                     PRAGMA synchronous = NORMAL;",
                )
                .execute(conn)
                .await?;
                Ok(())
            })
        })
    } else {
        opts
    }
}

/// The schema's migrations of each dialect, `(version, description, SQL)`, embedded in the
/// binary from `migrations/`.
const MIGRATIONS: [(i64, &str, &str, &str); 5] = [
    (
        1,
        "jobs",
        include_str!("../../migrations/sqlite/0001_jobs.sql"),
        include_str!("../../migrations/postgres/0001_jobs.sql"),
    ),
    (
        2,
        "attempts",
        include_str!("../../migrations/sqlite/0002_attempts.sql"),
        include_str!("../../migrations/postgres/0002_attempts.sql"),
    ),
    (
        3,
        "admin keys",
        include_str!("../../migrations/sqlite/0003_admin_keys.sql"),
        include_str!("../../migrations/postgres/0003_admin_keys.sql"),
    ),
    (
        4,
        "ensembles",
        include_str!("../../migrations/sqlite/0004_ensembles.sql"),
        include_str!("../../migrations/postgres/0004_ensembles.sql"),
    ),
    (
        5,
        "backends",
        include_str!("../../migrations/sqlite/0005_backends.sql"),
        include_str!("../../migrations/postgres/0005_backends.sql"),
    ),
];

/// The migrator of `dialect`: the embedded migrations with the checksums (SHA-384 of each
/// file) that sqlx's `migrate!` computes, so a database it migrated is recognised.
fn migrator(dialect: Dialect) -> sqlx::migrate::Migrator {
    use sqlx::SqlSafeStr;
    use sqlx::migrate::{Migration, MigrationType, Migrator};
    let migrations = MIGRATIONS
        .iter()
        .map(|&(version, description, sqlite, postgres)| {
            let sql = match dialect {
                Dialect::Sqlite => sqlite,
                Dialect::Postgres => postgres,
            };
            Migration::new(
                version,
                description.into(),
                MigrationType::Simple,
                sql.into_sql_str(),
                sql.starts_with("-- no-transaction"),
            )
        })
        .collect();
    Migrator::with_migrations(migrations)
}

/// Whether a SQLite error is the file's (read-only, full, unreadable, locked out of its
/// journal) rather than the query's: SQLite's primary codes 8, 10, 13 and 14, in their
/// extended forms too.
fn write_fault(e: &sqlx::Error) -> bool {
    let sqlx::Error::Database(d) = e else {
        return matches!(e, sqlx::Error::Io(_));
    };
    let primary = d
        .code()
        .and_then(|c| c.parse::<i64>().ok())
        .map(|c| c & 0xff);
    matches!(primary, Some(8 | 10 | 13 | 14)) || d.message().contains("readonly")
}

/// How long the first connection may take before the start is given up.
const FIRST_CONNECT: Duration = Duration::from_secs(5);

/// One connection and one query before the pool is made, so that a database that cannot be
/// used is named at once with what is wrong (the pool alone answers "pool timed out" after its
/// acquire timeout, whatever the cause).
async fn check_first(connect_url: &str, url: &str, dialect: Dialect) -> Result<()> {
    use sqlx::Connection;
    let unusable = |what: String| {
        let hint = match dialect {
            Dialect::Sqlite => {
                "the file is not a SQLite database or is damaged: move it aside (its jobs are \
                 lost) or give another with --database sqlite://PATH"
            }
            Dialect::Postgres => {
                "check that PostgreSQL runs and listens there, and the URL's host, port, user, \
                 password and database name"
            }
        };
        StoreError::Unusable {
            url: redact(url),
            what,
            hint,
        }
    };
    let first = async {
        let mut c = sqlx::AnyConnection::connect(connect_url).await?;
        sqlx::query("SELECT 1").execute(&mut c).await?;
        if dialect == Dialect::Sqlite {
            // a file that is not a database fails on its first read of the schema
            sqlx::query("SELECT COUNT(*) FROM sqlite_master")
                .execute(&mut c)
                .await?;
        }
        c.close().await
    };
    match tokio::time::timeout(FIRST_CONNECT, first).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(unusable(e.to_string())),
        Err(_) => Err(unusable(format!(
            "no answer within {} s",
            FIRST_CONNECT.as_secs()
        ))),
    }
}

impl SqlStore {
    /// Opens (creating a SQLite file if needed) and migrates the database at `url`
    /// (`sqlite://PATH` or `postgres://…`).
    pub async fn open(url: &str) -> Result<Arc<SqlStore>> {
        sqlx::any::install_default_drivers();
        let dialect = if url.starts_with("sqlite:") {
            Dialect::Sqlite
        } else if url.starts_with("postgres:") || url.starts_with("postgresql:") {
            Dialect::Postgres
        } else {
            return Err(StoreError::Url(url.to_string()));
        };
        let connect_url = match dialect {
            Dialect::Sqlite if !url.contains('?') => format!("{url}?mode=rwc"),
            _ => url.to_string(),
        };
        check_first(&connect_url, url, dialect).await?;
        let opts = pool_options(dialect);
        let pool =
            opts.clone()
                .connect(&connect_url)
                .await
                .map_err(|source| StoreError::Connect {
                    url: redact(url),
                    source,
                })?;
        migrator(dialect)
            .run(&pool)
            .await
            .map_err(StoreError::Migrate)?;
        let store = Arc::new(SqlStore {
            pool: std::sync::RwLock::new(pool),
            reset: std::sync::atomic::AtomicBool::new(false),
            connect_url,
            options: opts,
            dialect,
            wake: Arc::new(Notify::new()),
            url: url.to_string(),
            frames: tokio::sync::broadcast::channel(4096).0,
        });
        if dialect == Dialect::Postgres {
            store.listen();
        }
        Ok(store)
    }

    /// The pool, fresh after a write fault on SQLite: connections that saw the database
    /// read-only (or failing) keep failing after the fault is gone, new ones do not.
    fn pool(&self) -> AnyPool {
        if self.reset.swap(false, Ordering::SeqCst) {
            let fresh = self.options.clone().connect_lazy(&self.connect_url);
            match fresh {
                Ok(p) => {
                    let old = std::mem::replace(
                        &mut *self.pool.write().unwrap_or_else(|e| e.into_inner()),
                        p,
                    );
                    warn("a write failed: the database's connections were reopened");
                    tokio::spawn(async move { old.close().await });
                }
                Err(e) => warn(&format!("reopening the database's connections: {e}")),
            }
        }
        self.pool.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// A query's error, noted: on SQLite a read-only, full or failing file marks the pool for
    /// renewal.
    fn fault(&self, e: sqlx::Error) -> StoreError {
        if self.dialect == Dialect::Sqlite && write_fault(&e) {
            self.reset.store(true, Ordering::SeqCst);
        }
        StoreError::Database(e)
    }

    /// Forwards `NOTIFY levee_jobs` from other nodes to this process's workers, reconnecting
    /// when the connection drops.
    fn listen(&self) {
        let wake = self.wake.clone();
        let url = self.url.clone();
        let frames = self.frames.clone();
        tokio::spawn(async move {
            loop {
                match sqlx::postgres::PgListener::connect(&url).await {
                    Ok(mut l) => {
                        if l.listen_all([CHANNEL, FRAMES]).await.is_ok() {
                            while let Ok(n) = l.recv().await {
                                if n.channel() == FRAMES {
                                    let _ = frames.send(n.payload().to_string());
                                } else {
                                    wake.notify_waiters();
                                }
                            }
                        }
                    }
                    Err(e) => warn(&format!("job notifications: {e}")),
                }
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
        });
    }

    async fn announce(&self) {
        self.wake.notify_waiters();
        if self.dialect == Dialect::Postgres {
            let _ = sqlx::query("SELECT pg_notify('levee_jobs', '')")
                .execute(&self.pool())
                .await;
        }
    }

    /// Marks an attempt ended (the first report wins).
    async fn end_attempt(&self, id: Uuid, attempt: i64, now: i64, outcome: &str) -> Result<()> {
        sqlx::query(
            "UPDATE attempts SET ended_ms = $1, outcome = $2 \
             WHERE job_id = $3 AND attempt = $4 AND ended_ms IS NULL",
        )
        .bind(now)
        .bind(outcome.to_string())
        .bind(id.to_string())
        .bind(attempt)
        .execute(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        Ok(())
    }

    async fn one(&self, sql: &'static str, id: Uuid) -> Result<Option<Job>> {
        let row = sqlx::query(sql)
            .bind(id.to_string())
            .fetch_optional(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        row.map(|r| job_of(&r)).transpose()
    }
}

/// A URL without its password.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(a), Some(b)) if b > a => {
            let cred = &url[a + 3..b];
            match cred.find(':') {
                Some(c) => format!("{}{}:***{}", &url[..a + 3], &cred[..c], &url[b..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

fn warn(msg: &str) {
    eprintln!("levee: warning: {msg}");
}

fn job_of(r: &AnyRow) -> Result<Job> {
    let id: String = r.try_get("id")?;
    let status: String = r.try_get("status")?;
    Ok(Job {
        id: Uuid::parse_str(&id)
            .map_err(|e| StoreError::Corrupt(format!("job id {id:?} ({e})")))?,
        process_id: r.try_get("process_id")?,
        status: Status::parse(&status)
            .ok_or_else(|| StoreError::Corrupt(format!("status {status:?}")))?,
        progress: r.try_get("progress")?,
        message: r.try_get("message")?,
        inputs: r.try_get("inputs")?,
        api_key_id: r.try_get("api_key_id")?,
        created_ms: r.try_get("created_ms")?,
        started_ms: r.try_get("started_ms")?,
        finished_ms: r.try_get("finished_ms")?,
        updated_ms: r.try_get("updated_ms")?,
        attempt: r.try_get("attempt")?,
        max_attempts: r.try_get("max_attempts")?,
        worker: r.try_get("worker")?,
        lease_until_ms: r.try_get("lease_until_ms")?,
        dismiss_requested: r.try_get::<i64, _>("dismiss_requested")? != 0,
        results: r.try_get("results")?,
        error: r.try_get("error")?,
        backend: r.try_get("backend")?,
    })
}

macro_rules! sql_job {
    ($head:literal) => {
        concat!(
            $head,
            " RETURNING id, process_id, status, progress, message, inputs, api_key_id, \
             created_ms, started_ms, finished_ms, updated_ms, attempt, max_attempts, worker, \
             lease_until_ms, dismiss_requested, results, error, backend"
        )
    };
}

impl SqlStore {
    /// Inserts a new job once.
    async fn create_once(&self, new: NewJob) -> Result<Job> {
        let now = now_ms();
        let id = new.id;
        let done = new.done_results.is_some();
        let row = sqlx::query(sql_job!(
            "INSERT INTO jobs (id, process_id, status, progress, message, inputs, api_key_id, \
             created_ms, started_ms, finished_ms, updated_ms, max_attempts, results, backend) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $9, $8, $10, $11, $12)"
        ))
        .bind(id.to_string())
        .bind(new.process_id)
        .bind(if done { "successful" } else { "accepted" })
        .bind(if done { 100i64 } else { 0 })
        .bind(match (&new.backend, done) {
            (_, true) => "done".to_string(),
            (Some(b), false) => format!("queued for a {b} worker"),
            (None, false) => "queued".to_string(),
        })
        .bind(new.inputs)
        .bind(new.api_key_id)
        .bind(now)
        .bind(done.then_some(now))
        .bind(new.max_attempts)
        .bind(new.done_results)
        .bind(new.backend)
        .fetch_one(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        let job = job_of(&row)?;
        if !done {
            self.announce().await;
        }
        Ok(job)
    }
}

#[async_trait]
impl JobStore for SqlStore {
    fn dialect(&self) -> &'static str {
        match self.dialect {
            Dialect::Sqlite => "sqlite",
            Dialect::Postgres => "postgres",
        }
    }

    async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1")
            .execute(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        Ok(())
    }

    async fn create(&self, new: NewJob) -> Result<Job> {
        // once more on a fresh pool after a fault of the file: a connection SQLite opened
        // read-only while the file was read-only stays so, and the first write after the
        // fault would fail on it
        match self.create_once(new.clone()).await {
            Err(StoreError::Database(e)) if self.dialect == Dialect::Sqlite && write_fault(&e) => {
                self.create_once(new).await
            }
            r => r,
        }
    }

    async fn get(&self, id: Uuid) -> Result<Option<Job>> {
        self.one(
            "SELECT id, process_id, status, progress, message, inputs, api_key_id, created_ms, \
             started_ms, finished_ms, updated_ms, attempt, max_attempts, worker, lease_until_ms, \
             dismiss_requested, results, error, backend FROM jobs WHERE id = $1",
            id,
        )
        .await
    }

    async fn list(&self, f: &JobFilter) -> Result<(Vec<Job>, i64)> {
        // the status filter as a bit set keeps the statement static
        let mask: i64 = if f.statuses.is_empty() {
            31
        } else {
            f.statuses
                .iter()
                .map(|s| 1i64 << Status::ALL.iter().position(|x| x == s).unwrap_or(0))
                .fold(0, |a, b| a | b)
        };
        let status_bit = "(CASE status WHEN 'accepted' THEN 1 WHEN 'running' THEN 2 \
             WHEN 'successful' THEN 4 WHEN 'failed' THEN 8 ELSE 16 END)";
        let filter = format!(
            "(({status_bit} & $1) <> 0) AND ($2 = '' OR process_id = $2) \
             AND ($3 = '' OR api_key_id = $3){}",
            if f.without_members {
                " AND NOT EXISTS (SELECT 1 FROM ensemble_members e WHERE e.member_id = jobs.id)"
            } else {
                ""
            }
        );
        // a list shows statuses: the documents (inputs, results) stay in the database
        let sql = format!(
            "SELECT {LIST_COLUMNS} FROM jobs WHERE {filter} \
             ORDER BY created_ms DESC, id DESC LIMIT $4 OFFSET $5"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(mask)
            .bind(f.process_id.clone().unwrap_or_default())
            .bind(f.owner.clone().unwrap_or_default())
            .bind(f.limit)
            .bind(f.offset)
            .fetch_all(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        let count_sql = format!("SELECT COUNT(*) AS n FROM jobs WHERE {filter}");
        let n: i64 = sqlx::query(sqlx::AssertSqlSafe(count_sql))
            .bind(mask)
            .bind(f.process_id.clone().unwrap_or_default())
            .bind(f.owner.clone().unwrap_or_default())
            .fetch_one(&self.pool())
            .await
            .map_err(|e| self.fault(e))?
            .try_get("n")?;
        let jobs = rows.iter().map(job_of).collect::<Result<Vec<_>>>()?;
        Ok((jobs, n))
    }

    async fn claim(&self, worker: &str, backend: &str, lease: Duration) -> Result<Option<Job>> {
        let now = now_ms();
        let sql = match self.dialect {
            Dialect::Sqlite => sql_job!(
                "UPDATE jobs SET status = 'running', attempt = attempt + 1, worker = $1, \
                 lease_until_ms = $2, started_ms = COALESCE(started_ms, $3), updated_ms = $3, \
                 message = 'starting' \
                 WHERE id = (SELECT id FROM jobs WHERE status = 'accepted' \
                 AND process_id <> 'levee-fragility' AND (backend IS NULL OR backend = $4) \
                 ORDER BY created_ms, id LIMIT 1)"
            ),
            Dialect::Postgres => sql_job!(
                "UPDATE jobs SET status = 'running', attempt = attempt + 1, worker = $1, \
                 lease_until_ms = $2, started_ms = COALESCE(started_ms, $3), updated_ms = $3, \
                 message = 'starting' \
                 WHERE id = (SELECT id FROM jobs WHERE status = 'accepted' \
                 AND process_id <> 'levee-fragility' AND (backend IS NULL OR backend = $4) \
                 ORDER BY created_ms, id LIMIT 1 FOR UPDATE SKIP LOCKED)"
            ),
        };
        let mut tx = self.pool().begin().await.map_err(|e| self.fault(e))?;
        let row = sqlx::query(sql)
            .bind(worker.to_string())
            .bind(now + lease.as_millis() as i64)
            .bind(now)
            .bind(backend.to_string())
            .fetch_optional(&mut *tx)
            .await
            .map_err(|e| self.fault(e))?;
        let job = row.map(|r| job_of(&r)).transpose()?;
        if let Some(j) = &job {
            sqlx::query(
                "INSERT INTO attempts (job_id, attempt, worker, started_ms) VALUES ($1, $2, $3, $4)",
            )
            .bind(j.id.to_string())
            .bind(j.attempt)
            .bind(worker.to_string())
            .bind(now)
            .execute(&mut *tx)
            .await.map_err(|e| self.fault(e))?;
        }
        tx.commit().await.map_err(|e| self.fault(e))?;
        Ok(job)
    }

    async fn heartbeat(
        &self,
        id: Uuid,
        attempt: i64,
        lease: Duration,
        progress: i64,
        message: &str,
    ) -> Result<Heartbeat> {
        let now = now_ms();
        let row = sqlx::query(
            "UPDATE jobs SET lease_until_ms = $1, progress = $2, message = $3, updated_ms = $4 \
             WHERE id = $5 AND attempt = $6 AND status = 'running' RETURNING id",
        )
        .bind(now + lease.as_millis() as i64)
        .bind(progress)
        .bind(message.to_string())
        .bind(now)
        .bind(id.to_string())
        .bind(attempt)
        .fetch_optional(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        Ok(Heartbeat {
            owned: row.is_some(),
        })
    }

    async fn finish(&self, id: Uuid, attempt: i64, outcome: Outcome) -> Result<bool> {
        let now = now_ms();
        let q = match &outcome {
            Outcome::Successful(results) => sqlx::query(
                "UPDATE jobs SET status = 'successful', progress = 100, message = 'done', \
                 results = $1, finished_ms = $2, updated_ms = $2, worker = NULL, \
                 lease_until_ms = NULL WHERE id = $3 AND attempt = $4 AND status = 'running'",
            )
            .bind(results.clone()),
            Outcome::Failed(err) => sqlx::query(
                "UPDATE jobs SET status = 'failed', message = 'failed', error = $1, \
                 finished_ms = $2, updated_ms = $2, worker = NULL, lease_until_ms = NULL \
                 WHERE id = $3 AND attempt = $4 AND status = 'running'",
            )
            .bind(err.clone()),
            Outcome::Requeue => sqlx::query(
                "UPDATE jobs SET status = 'accepted', message = $1, updated_ms = $2, \
                 worker = NULL, lease_until_ms = NULL \
                 WHERE id = $3 AND attempt = $4 AND status = 'running'",
            )
            .bind("requeued at a worker's shutdown; resumes from its checkpoint".to_string()),
            Outcome::Dismissed => sqlx::query(
                "UPDATE jobs SET message = $1, updated_ms = $2, worker = NULL, \
                 lease_until_ms = NULL WHERE id = $3 AND attempt = $4 AND status = 'dismissed'",
            )
            .bind("dismissed; stopped".to_string()),
        };
        let r = q
            .bind(now)
            .bind(id.to_string())
            .bind(attempt)
            .execute(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        let owned = r.rows_affected() == 1;
        let ended = match (&outcome, owned) {
            (_, false) => "lost lease",
            (Outcome::Successful(_), _) => "successful",
            (Outcome::Failed(_), _) => "failed",
            (Outcome::Requeue, _) => "requeued",
            (Outcome::Dismissed, _) => "dismissed",
        };
        self.end_attempt(id, attempt, now, ended).await?;
        if matches!(outcome, Outcome::Requeue) {
            self.announce().await;
        }
        Ok(owned)
    }

    async fn dismiss(&self, id: Uuid) -> Result<Option<Job>> {
        let now = now_ms();
        let row = sqlx::query(sql_job!(
            "UPDATE jobs SET dismiss_requested = CASE WHEN status = 'running' THEN 1 ELSE \
             dismiss_requested END, status = 'dismissed', message = 'dismissed', \
             finished_ms = COALESCE(finished_ms, $1), updated_ms = $1 WHERE id = $2"
        ))
        .bind(now)
        .bind(id.to_string())
        .fetch_optional(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        row.map(|r| job_of(&r)).transpose()
    }

    async fn forget(&self, id: Uuid) -> Result<bool> {
        let mut tx = self.pool().begin().await.map_err(|e| self.fault(e))?;
        sqlx::query("DELETE FROM attempts WHERE job_id = $1")
            .bind(id.to_string())
            .execute(&mut *tx)
            .await
            .map_err(|e| self.fault(e))?;
        sqlx::query("DELETE FROM ensemble_members WHERE member_id = $1 OR parent_id = $1")
            .bind(id.to_string())
            .execute(&mut *tx)
            .await
            .map_err(|e| self.fault(e))?;
        let gone = sqlx::query("DELETE FROM jobs WHERE id = $1")
            .bind(id.to_string())
            .execute(&mut *tx)
            .await
            .map_err(|e| self.fault(e))?
            .rows_affected();
        tx.commit().await.map_err(|e| self.fault(e))?;
        Ok(gone > 0)
    }

    async fn reap(&self) -> Result<u64> {
        let now = now_ms();
        let failed = sqlx::query(
            "UPDATE jobs SET status = 'failed', message = 'failed', \
             error = 'the job was given up after its last attempt''s worker stopped answering', \
             finished_ms = $1, updated_ms = $1, worker = NULL, lease_until_ms = NULL \
             WHERE status = 'running' AND lease_until_ms < $1 AND attempt >= max_attempts \
             RETURNING id, attempt",
        )
        .bind(now)
        .fetch_all(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        let requeued = sqlx::query(
            "UPDATE jobs SET status = 'accepted', \
             message = 'requeued after its worker stopped answering', updated_ms = $1, \
             worker = NULL, lease_until_ms = NULL \
             WHERE status = 'running' AND lease_until_ms < $1 RETURNING id, attempt",
        )
        .bind(now)
        .fetch_all(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        for r in failed.iter().chain(&requeued) {
            let id: String = r.try_get("id")?;
            let attempt: i64 = r.try_get("attempt")?;
            if let Ok(id) = Uuid::parse_str(&id) {
                self.end_attempt(id, attempt, now, "lease expired").await?;
            }
        }
        if !requeued.is_empty() {
            self.announce().await;
        }
        Ok((failed.len() + requeued.len()) as u64)
    }

    async fn counts(&self) -> Result<Vec<(Status, i64)>> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status")
            .fetch_all(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        let mut out: Vec<(Status, i64)> = Status::ALL.iter().map(|s| (*s, 0)).collect();
        for r in rows {
            let s: String = r.try_get("status")?;
            let n: i64 = r.try_get("n")?;
            if let Some(e) = out.iter_mut().find(|e| e.0.as_str() == s) {
                e.1 = n;
            }
        }
        Ok(out)
    }

    async fn wait_for_work(&self, timeout: Duration) {
        let _ = tokio::time::timeout(timeout, self.wake.notified()).await;
    }

    async fn add_api_key(
        &self,
        name: &str,
        hash: &str,
        max_concurrent_jobs: i64,
        admin: bool,
    ) -> Result<ApiKey> {
        let id = Uuid::now_v7().to_string();
        sqlx::query(
            "INSERT INTO api_keys (id, name, hash, max_concurrent_jobs, created_ms, admin) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(id.clone())
        .bind(name.to_string())
        .bind(hash.to_string())
        .bind(max_concurrent_jobs)
        .bind(now_ms())
        .bind(admin as i64)
        .execute(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        Ok(ApiKey {
            id,
            name: name.to_string(),
            max_concurrent_jobs,
            admin,
        })
    }

    async fn api_key(&self, hash: &str) -> Result<Option<ApiKey>> {
        let row = sqlx::query(
            "SELECT id, name, max_concurrent_jobs, admin FROM api_keys WHERE hash = $1",
        )
        .bind(hash.to_string())
        .fetch_optional(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        row.map(|r| -> Result<ApiKey> {
            Ok(ApiKey {
                id: r.try_get("id")?,
                name: r.try_get("name")?,
                max_concurrent_jobs: r.try_get("max_concurrent_jobs")?,
                admin: r.try_get::<i64, _>("admin")? != 0,
            })
        })
        .transpose()
    }

    async fn active_jobs(&self, api_key_id: &str) -> Result<i64> {
        Ok(sqlx::query(
            "SELECT COUNT(*) AS n FROM jobs WHERE api_key_id = $1 \
             AND status IN ('accepted', 'running') \
             AND id NOT IN (SELECT member_id FROM ensemble_members)",
        )
        .bind(api_key_id.to_string())
        .fetch_one(&self.pool())
        .await
        .map_err(|e| self.fault(e))?
        .try_get("n")?)
    }

    async fn active_members(&self, api_key_id: &str) -> Result<i64> {
        Ok(sqlx::query(
            "SELECT COUNT(*) AS n FROM jobs WHERE api_key_id = $1 \
             AND status IN ('accepted', 'running') \
             AND id IN (SELECT member_id FROM ensemble_members)",
        )
        .bind(api_key_id.to_string())
        .fetch_one(&self.pool())
        .await
        .map_err(|e| self.fault(e))?
        .try_get("n")?)
    }

    async fn create_ensemble(&self, parent: NewJob, members: Vec<NewJob>) -> Result<Job> {
        let now = now_ms();
        let mut tx = self.pool().begin().await.map_err(|e| self.fault(e))?;
        let insert = sql_job!(
            "INSERT INTO jobs (id, process_id, status, progress, message, inputs, api_key_id, \
             created_ms, updated_ms, max_attempts, backend) \
             VALUES ($1, $2, 'accepted', 0, $3, $4, $5, $6, $6, $7, $8)"
        );
        let row = sqlx::query(insert)
            .bind(parent.id.to_string())
            .bind(parent.process_id)
            .bind(format!("queued: {} members", members.len()))
            .bind(parent.inputs)
            .bind(parent.api_key_id)
            .bind(now)
            .bind(parent.max_attempts)
            .bind(parent.backend)
            .fetch_one(&mut *tx)
            .await
            .map_err(|e| self.fault(e))?;
        let job = job_of(&row)?;
        for (k, m) in members.into_iter().enumerate() {
            let member_id = m.id.to_string();
            sqlx::query(insert)
                .bind(member_id.clone())
                .bind(m.process_id)
                .bind(match &m.backend {
                    Some(b) => format!("queued for a {b} worker"),
                    None => "queued".to_string(),
                })
                .bind(m.inputs)
                .bind(m.api_key_id)
                .bind(now)
                .bind(m.max_attempts)
                .bind(m.backend)
                .fetch_one(&mut *tx)
                .await
                .map_err(|e| self.fault(e))?;
            sqlx::query(
                "INSERT INTO ensemble_members (member_id, parent_id, member_index) \
                 VALUES ($1, $2, $3)",
            )
            .bind(member_id)
            .bind(parent.id.to_string())
            .bind(k as i64)
            .execute(&mut *tx)
            .await
            .map_err(|e| self.fault(e))?;
        }
        tx.commit().await.map_err(|e| self.fault(e))?;
        self.announce().await;
        Ok(job)
    }

    async fn members(&self, parent: Uuid) -> Result<Vec<Job>> {
        let rows = sqlx::query(
            "SELECT j.id, j.process_id, j.status, j.progress, j.message, j.inputs, \
             j.api_key_id, j.created_ms, j.started_ms, j.finished_ms, j.updated_ms, j.attempt, \
             j.max_attempts, j.worker, j.lease_until_ms, j.dismiss_requested, j.results, \
             j.error, j.backend FROM ensemble_members e JOIN jobs j ON j.id = e.member_id \
             WHERE e.parent_id = $1 ORDER BY e.member_index",
        )
        .bind(parent.to_string())
        .fetch_all(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        rows.iter().map(job_of).collect()
    }

    async fn parent_of(&self, member: Uuid) -> Result<Option<Uuid>> {
        let row = sqlx::query("SELECT parent_id FROM ensemble_members WHERE member_id = $1")
            .bind(member.to_string())
            .fetch_optional(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        row.map(|r| {
            let id: String = r.try_get("parent_id")?;
            Uuid::parse_str(&id).map_err(|e| StoreError::Corrupt(format!("parent id {id:?}: {e}")))
        })
        .transpose()
    }

    async fn open_parents(&self) -> Result<Vec<Uuid>> {
        let rows = sqlx::query(
            "SELECT id FROM jobs WHERE process_id = 'levee-fragility' \
             AND status IN ('accepted', 'running') ORDER BY created_ms",
        )
        .fetch_all(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        rows.iter()
            .map(|r| {
                let id: String = r.try_get("id")?;
                Uuid::parse_str(&id).map_err(|e| StoreError::Corrupt(format!("job id {id:?}: {e}")))
            })
            .collect()
    }

    async fn update_parent(&self, id: Uuid, u: ParentUpdate) -> Result<bool> {
        let now = now_ms();
        let ended = u.status.is_final();
        let r = sqlx::query(
            "UPDATE jobs SET status = $1, progress = $2, message = $3, results = $4, \
             error = $5, updated_ms = $6, started_ms = CASE WHEN $1 = 'accepted' THEN \
             started_ms ELSE COALESCE(started_ms, $6) END, finished_ms = CASE WHEN $7 = 1 \
             THEN $6 ELSE finished_ms END WHERE id = $8 AND status IN ('accepted', 'running')",
        )
        .bind(u.status.as_str())
        .bind(u.progress)
        .bind(u.message)
        .bind(u.results)
        .bind(u.error)
        .bind(now)
        .bind(i64::from(ended))
        .bind(id.to_string())
        .execute(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        Ok(r.rows_affected() == 1)
    }

    async fn attempts(&self, id: Uuid) -> Result<Vec<Attempt>> {
        let rows = sqlx::query(
            "SELECT attempt, worker, started_ms, ended_ms, outcome, resumed_from_s \
             FROM attempts WHERE job_id = $1 ORDER BY attempt",
        )
        .bind(id.to_string())
        .fetch_all(&self.pool())
        .await
        .map_err(|e| self.fault(e))?;
        rows.iter()
            .map(|r| {
                Ok(Attempt {
                    attempt: r.try_get("attempt")?,
                    worker: r.try_get("worker")?,
                    started_ms: r.try_get("started_ms")?,
                    ended_ms: r.try_get("ended_ms")?,
                    outcome: r.try_get("outcome")?,
                    resumed_from_s: r.try_get("resumed_from_s")?,
                })
            })
            .collect()
    }

    async fn note_resume(&self, id: Uuid, attempt: i64, model_time_s: f64) -> Result<()> {
        sqlx::query("UPDATE attempts SET resumed_from_s = $1 WHERE job_id = $2 AND attempt = $3")
            .bind(model_time_s)
            .bind(id.to_string())
            .bind(attempt)
            .execute(&self.pool())
            .await
            .map_err(|e| self.fault(e))?;
        Ok(())
    }

    async fn relay(&self, payload: &str) -> Result<()> {
        if self.dialect == Dialect::Postgres {
            sqlx::query("SELECT pg_notify('levee_frames', $1)")
                .bind(payload.to_string())
                .execute(&self.pool())
                .await
                .map_err(|e| self.fault(e))?;
        }
        Ok(())
    }

    fn relayed(&self) -> Option<tokio::sync::broadcast::Receiver<String>> {
        (self.dialect == Dialect::Postgres).then(|| self.frames.subscribe())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The embedded migrations keep the versions and checksums that databases of this schema
    /// hold in `_sqlx_migrations` (the first 16 bytes of each file's SHA-384, as sqlx's
    /// `migrate!` records them): a changed checksum would refuse every existing database, so
    /// a released migration file is never edited.
    #[test]
    fn migrations_keep_their_checksums() {
        let expected = [
            (
                Dialect::Sqlite,
                [
                    "a39ffc41003f02c7187b49fb98d872ad",
                    "44e69d2c070e18528ad816890e6f0f13",
                    "2eb0e4e9901f96b75bbaa36857f210ad",
                    "0cf9faf2710f20681c0db3252eae30a1",
                    "892ab48d820b01537cbfb0cf7958c066",
                ],
            ),
            (
                Dialect::Postgres,
                [
                    "c1beffc4756ba4c6d37415311b3c7a86",
                    "171c0fc0705254e84f8be673e0c1095c",
                    "2eb0e4e9901f96b75bbaa36857f210ad",
                    "0cf9faf2710f20681c0db3252eae30a1",
                    "892ab48d820b01537cbfb0cf7958c066",
                ],
            ),
        ];
        for (dialect, sums) in expected {
            let m = migrator(dialect);
            assert_eq!(m.migrations.len(), sums.len());
            for (k, (mig, sum)) in m.migrations.iter().zip(sums).enumerate() {
                assert_eq!(mig.version, k as i64 + 1);
                let hex: String = mig.checksum[..16]
                    .iter()
                    .map(|b| format!("{b:02x}"))
                    .collect();
                assert_eq!(hex, sum, "{dialect:?} migration {}", mig.version);
            }
        }
    }
}
