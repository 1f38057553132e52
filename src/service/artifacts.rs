//! Job artifacts in object storage, for nodes that do not share a data directory.
//!
//! By default every node mounts one shared data directory and the artifacts are files there.
//! With `--artifacts URL` (`s3://bucket/prefix` for S3 or an S3-compatible store such as
//! MinIO or Ceph, configured by the usual `AWS_*` variables: `AWS_ENDPOINT`, `AWS_REGION`,
//! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_ALLOW_HTTP`, in a build with the cargo
//! feature `s3`; or `file:///path` for a directory, in any build, as in the tests), a worker uploads a finished job's files there (the summary,
//! the probe table, the trajectory, the plots: everything but checkpoints and live frames)
//! before it records the outcome, and an API node that lacks a file in its own data directory
//! fetches it from there on the first request and keeps it.
//!
//! Limits: a running job's files (the partial trajectory, the probe table so far) are not in
//! the object store until the job ends, so an API node on another machine serves them only
//! after the end (its live probe, event and status frames still arrive through PostgreSQL;
//! the particle frames, which go through the shared directory, do not);
//! checkpoints stay on the worker's disk, so a job taken over by a worker on another machine
//! without the shared directory starts again from the beginning.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use futures_util::StreamExt;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt};
use tokio::io::AsyncWriteExt;
use uuid::Uuid;

/// Why the artifact store could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactsError {
    /// The URL does not parse.
    #[error("artifacts URL {url:?}")]
    Url {
        /// The URL.
        url: String,
        /// Why.
        #[source]
        source: url::ParseError,
    },
    /// An S3 URL in a build without S3 support.
    #[error(
        "artifacts URL {0}: this levee was built without S3 support; build it with \
         `cargo build --release --features s3` (the deploy/Dockerfile does)"
    )]
    NoS3(String),
    /// The object store refused.
    #[error("{context}")]
    Store {
        /// What was being done.
        context: String,
        /// Why.
        #[source]
        source: object_store::Error,
    },
    /// A local file, or a transfer, failed.
    #[error("{context}")]
    Io {
        /// What was being done.
        context: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

/// An artifact operation's result.
pub type Result<T, E = ArtifactsError> = std::result::Result<T, E>;

fn io(context: String) -> impl FnOnce(std::io::Error) -> ArtifactsError {
    move |source| ArtifactsError::Io { context, source }
}

fn store(context: String) -> impl FnOnce(object_store::Error) -> ArtifactsError {
    move |source| ArtifactsError::Store { context, source }
}

/// The object store of a server's artifacts.
pub struct Artifacts {
    store: Arc<dyn ObjectStore>,
    prefix: ObjectPath,
    url: String,
}

/// Folders of a job that are never uploaded.
const KEPT_LOCAL: [&str; 2] = ["checkpoints", "live"];

impl Artifacts {
    /// Opens the store at `url` (`s3://…`, `file:///…`, `memory://`), with `AWS_*` settings
    /// from the environment.
    pub fn open(url: &str) -> Result<Artifacts> {
        let u = url::Url::parse(url).map_err(|source| ArtifactsError::Url {
            url: url.to_string(),
            source,
        })?;
        if matches!(u.scheme(), "s3" | "s3a") && !cfg!(feature = "s3") {
            return Err(ArtifactsError::NoS3(url.to_string()));
        }
        let opts: Vec<(String, String)> = std::env::vars()
            .filter(|(k, _)| k.starts_with("AWS_"))
            .map(|(k, v)| (k.to_ascii_lowercase(), v))
            .collect();
        let (store, prefix) = object_store::parse_url_opts(&u, opts)
            .map_err(self::store(format!("opening the artifact store {url}")))?;
        Ok(Artifacts {
            store: Arc::from(store),
            prefix,
            url: url.to_string(),
        })
    }

    fn object(&self, job: Uuid, rel: &str) -> ObjectPath {
        let mut p = self.prefix.clone();
        for part in ["jobs", &job.to_string()].into_iter().chain(rel.split('/')) {
            p = p.join(part);
        }
        p
    }

    /// Uploads a finished job's files from `dir` (not its checkpoints, live frames or partial
    /// files); returns how many.
    pub async fn upload_job(&self, job: Uuid, dir: &Path) -> Result<usize> {
        let mut files = Vec::new();
        collect(dir, dir, &mut files)?;
        for (rel, path) in &files {
            let f = tokio::fs::File::open(path)
                .await
                .map_err(io(format!("reading {}", path.display())))?;
            let mut w =
                object_store::buffered::BufWriter::new(self.store.clone(), self.object(job, rel));
            let mut r = tokio::io::BufReader::new(f);
            let what = || format!("uploading {rel} of job {job} to {}", self.url);
            tokio::io::copy(&mut r, &mut w).await.map_err(io(what()))?;
            w.shutdown().await.map_err(io(what()))?;
        }
        Ok(files.len())
    }

    /// Fetches the file `rel` of a job into `dest` (written aside and renamed); false when
    /// the store does not have it.
    pub async fn fetch(&self, job: Uuid, rel: &str, dest: &Path) -> Result<bool> {
        let got = match self.store.get(&self.object(job, rel)).await {
            Ok(g) => g,
            Err(object_store::Error::NotFound { .. }) => return Ok(false),
            Err(e) => return Err(store(format!("fetching {rel} of job {job}"))(e)),
        };
        if let Some(parent) = dest.parent() {
            tokio::fs::create_dir_all(parent)
                .await
                .map_err(io(format!("creating {}", parent.display())))?;
        }
        let tmp = dest.with_extension(format!("fetch-{}", Uuid::new_v4().simple()));
        let writing = || format!("writing {}", tmp.display());
        let mut out = tokio::fs::File::create(&tmp).await.map_err(io(writing()))?;
        let mut stream = got.into_stream();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(store(format!("fetching {rel} of job {job}")))?;
            out.write_all(&chunk).await.map_err(io(writing()))?;
        }
        out.flush().await.map_err(io(writing()))?;
        drop(out);
        tokio::fs::rename(&tmp, dest)
            .await
            .map_err(io(format!("renaming to {}", dest.display())))?;
        Ok(true)
    }
}

fn collect(root: &Path, dir: &Path, out: &mut Vec<(String, PathBuf)>) -> Result<()> {
    let listing = || format!("listing {}", dir.display());
    for e in std::fs::read_dir(dir).map_err(io(listing()))? {
        let e = e.map_err(io(listing()))?;
        let p = e.path();
        let rel = p
            .strip_prefix(root)
            .unwrap_or(&p)
            .to_string_lossy()
            .replace('\\', "/");
        if e.file_type().map_err(io(listing()))?.is_dir() {
            if !KEPT_LOCAL.contains(&rel.as_str()) {
                collect(root, &p, out)?;
            }
        } else if !rel.ends_with(".partial") && !rel.ends_with(".tmp") {
            out.push((rel, p));
        }
    }
    out.sort();
    Ok(())
}
