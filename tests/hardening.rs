//! Hardening: one bad job never takes the server down (each simulation in its own process,
//! its memory limited), and a dismissed child that does not stop is killed.

use std::time::{Duration, Instant};

use levee::service::Config;
use levee::service::isolate::Isolation;
use serde_json::{Value, json};

use crate::service::{Server, get, scratch, submit, tiny, wait_status};

/// The configuration of a test server without workers in a fresh data directory.
fn api_only(name: &str) -> Config {
    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), scratch(name));
    cfg.workers = 0;
    cfg
}

/// A service whose simulations run in child processes of the `levee` binary, each limited to
/// `memory_mb` of data segment.
async fn isolated(name: &str, workers: usize, memory_mb: u64) -> (Server, std::path::PathBuf) {
    let dir = scratch(name);
    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.clone());
    cfg.workers = workers;
    cfg.body_limit_bytes = 1 << 20;
    cfg.isolation = Isolation::Process {
        exe: env!("CARGO_BIN_EXE_levee").into(),
        memory_limit_bytes: Some(memory_mb << 20),
    };
    (Server::with(cfg).await, dir)
}

/// quick-levee 2 km long: 215,371 grains, about 820 MB by the estimate (under the server's
/// 4 GiB admission limit), far over a 96 MB process.
fn hog() -> Value {
    let p = format!(
        "{}/api/examples/quick-levee.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let mut s: Value = serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    s["domain"]["length_m"] = json!(2000.0);
    s["soil"]["source"]
        .as_object_mut()
        .unwrap()
        .remove("particle_count");
    s
}

/// A job whose allocations exceed its process's limit ends `failed` with the cause (out of
/// memory, the limit), while a job beside it on the same server runs to `successful` and the
/// server keeps answering. In one process (the former design) the failed allocation aborted
/// the server with every job in it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_out_of_memory_fails_alone() {
    let (srv, _dir) = isolated("oom", 2, 96).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let (code, hog) = submit(&c, b, &hog()).await;
    assert_eq!(code, 201, "{hog}");
    let (code, small) = submit(&c, b, &tiny()).await;
    assert_eq!(code, 201, "{small}");
    let hog_id = hog["jobID"].as_str().unwrap();
    let small_id = small["jobID"].as_str().unwrap();
    let failed = wait_status(&c, b, hog_id, "failed", Duration::from_secs(30)).await;
    let msg = failed["message"].as_str().unwrap();
    assert!(
        msg.contains("ran out of memory") && msg.contains("96 MB"),
        "{msg}"
    );
    wait_status(&c, b, small_id, "successful", Duration::from_secs(60)).await;
    let (code, _) = get(&c, &format!("{b}/healthz")).await;
    assert_eq!(code, 200);
    // one attempt: a job that fails in its process is not retried into the same wall
    let (_, j) = get(&c, &format!("{b}/jobs/{hog_id}")).await;
    assert_eq!(j["status"], "failed", "{j}");
    srv.shutdown().await;
}

/// The pids of the child processes running job `id` (children of this process running
/// `job-exec` in the job's folder), from /proc.
fn job_children(id: &str) -> Vec<u32> {
    let me = std::process::id();
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid …
        let Some(after) = stat.rsplit_once(')').map(|x| x.1) else {
            continue;
        };
        let ppid: u32 = after
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse().ok())
            .unwrap_or(0);
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let cmd = String::from_utf8_lossy(&cmd);
        if ppid == me && cmd.contains("job-exec") && cmd.contains(id) {
            out.push(pid);
        }
    }
    out
}

/// A dismissed job's process ends within 2 s of the request (it stops at its next poll; the
/// supervisor kills one that does not), and a child killed from outside fails its job with
/// the signal named, nothing else touched.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dismissal_and_a_killed_child() {
    let (srv, _dir) = isolated("child", 1, 1024).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let mut endless = tiny();
    endless["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(0.5);
    let (_, job) = submit(&c, b, &endless).await;
    let id = job["jobID"].as_str().unwrap().to_string();
    wait_status(&c, b, &id, "running", Duration::from_secs(10)).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let before = job_children(&id);
    assert_eq!(before.len(), 1, "one child runs the job: {before:?}");
    let t = Instant::now();
    let r = c.delete(format!("{b}/jobs/{id}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    while !job_children(&id).is_empty() {
        assert!(
            t.elapsed() < Duration::from_millis(2500),
            "the child ends within 2 s of the dismissal"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
    assert_eq!(j["status"], "dismissed", "{j}");

    // a child killed by a signal: its job fails with the cause
    let (_, job) = submit(&c, b, &endless).await;
    let id = job["jobID"].as_str().unwrap().to_string();
    wait_status(&c, b, &id, "running", Duration::from_secs(10)).await;
    let t = Instant::now();
    let pid = loop {
        if let Some(p) = job_children(&id).first() {
            break *p;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "a child starts");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let killed = std::process::Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let failed = wait_status(&c, b, &id, "failed", Duration::from_secs(10)).await;
    let msg = failed["message"].as_str().unwrap();
    assert!(msg.contains("SIGKILL"), "{msg}");
    let (code, _) = get(&c, &format!("{b}/healthz")).await;
    assert_eq!(code, 200);
    srv.shutdown().await;
}

/// Reads and drops what `s` sends until the server closes it; the time that took, or `None`
/// when it was still open after `limit`.
async fn closed_within(s: &mut tokio::net::TcpStream, limit: Duration) -> Option<Duration> {
    use tokio::io::AsyncReadExt;
    let t = Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        let left = limit.checked_sub(t.elapsed())?;
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(t.elapsed()),
            Ok(Ok(_)) => {}
        }
    }
}

/// Idle, slow-header, half-sent-body and idle keep-alive connections are closed after the
/// timeouts (1 s here), and a connection over the limit (8 here) is closed as it comes while
/// /healthz answers again once the idle ones are gone. Without the timeouts all four stayed
/// open past 70 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_idle_connections_are_closed() {
    use tokio::io::AsyncWriteExt;
    use tokio::net::TcpStream;
    let mut cfg = api_only("conns");
    cfg.connections = levee::service::listen::ConnectionLimits {
        max_connections: 8,
        header_timeout: Duration::from_secs(1),
        body_timeout: Duration::from_secs(1),
    };
    let srv = Server::with(cfg).await;
    let addr = srv.base.trim_start_matches("http://").to_string();
    let limit = Duration::from_secs(4);

    let mut idle = TcpStream::connect(&addr).await.unwrap();
    let mut slow = TcpStream::connect(&addr).await.unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let mut half = TcpStream::connect(&addr).await.unwrap();
    half.write_all(
        b"POST /processes/echo/execution HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"inputs\":",
    )
    .await
    .unwrap();
    let mut kept = TcpStream::connect(&addr).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    for (name, s) in [
        ("idle", &mut idle),
        ("slow header", &mut slow),
        ("half-sent body", &mut half),
        ("idle keep-alive", &mut kept),
    ] {
        let t = closed_within(s, limit).await;
        assert!(
            t.is_some(),
            "the {name} connection is still open after {limit:?}"
        );
        eprintln!("{name}: closed after {:.2} s", t.unwrap().as_secs_f64());
    }

    // the limit: 8 held open, the 9th closed at once
    let mut held = Vec::new();
    for _ in 0..8 {
        held.push(TcpStream::connect(&addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut over = TcpStream::connect(&addr).await.unwrap();
    let t = closed_within(&mut over, Duration::from_millis(500)).await;
    assert!(t.is_some(), "a connection over the limit is closed at once");
    // once the held ones time out, the server answers again
    tokio::time::sleep(Duration::from_millis(1800)).await;
    let c = reqwest::Client::new();
    let (code, _) = get(&c, &format!("{}/healthz", srv.base)).await;
    assert_eq!(code, 200);
    drop(held);
    srv.shutdown().await;
}

/// With `max_queued` jobs waiting, a submission gets 429 with `Retry-After` and nothing is
/// queued; and a job whose worker stopped renewing its lease is requeued by the periodic
/// reaper on a node with no free worker (before, only an idle worker reaped, so the job
/// showed `running` with no worker).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queue_limit_and_periodic_reaper() {
    let mut cfg = api_only("queue");
    cfg.max_queued = Some(2);
    cfg.lease = Duration::from_secs(1);
    let srv = Server::with(cfg).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let (code, first) = submit(&c, b, &tiny()).await;
    assert_eq!(code, 201, "{first}");
    let (code, _) = submit(&c, b, &tiny()).await;
    assert_eq!(code, 201);
    let r = c
        .post(format!("{b}/processes/levee-failure/execution"))
        .json(&json!({ "inputs": { "scenario": tiny() } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 429);
    assert_eq!(r.headers()["retry-after"], "30");
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["type"], "urn:levee:error:queue-full", "{e}");
    let (_, list) = get(&c, &format!("{b}/jobs")).await;
    assert_eq!(
        list["jobs"].as_array().unwrap().len(),
        2,
        "nothing more was queued"
    );

    // a worker elsewhere claims a job and dies: its lease (1 s) expires, the reaper requeues it
    let claimed = srv
        .svc
        .store
        .claim("ghost/0", "cpu", Duration::from_secs(1))
        .await
        .unwrap()
        .expect("a queued job");
    let id = claimed.id.to_string();
    let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
    assert_eq!(j["status"], "running");
    let j = wait_status(&c, b, &id, "accepted", Duration::from_secs(4)).await;
    assert!(j["message"].as_str().unwrap().contains("requeued"), "{j}");
    srv.shutdown().await;
}

/// A job belongs to the key that submitted it: another key can neither dismiss it (403, with
/// Bearer, X-Api-Key or ?api_key= alike) nor see it (404, absent from its list); without a key
/// nothing is readable; an admin key reads and dismisses every job; the scheme is
/// case-insensitive; `public_read` opens reads and nothing else.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_own_their_jobs() {
    for public_read in [false, true] {
        let mut cfg = api_only(&format!("owners-{public_read}"));
        cfg.require_api_keys = Some(true);
        cfg.public_read = public_read;
        let srv = Server::with(cfg).await;
        let mut keys = Vec::new();
        for (name, admin) in [("alice", false), ("bob", false), ("ops", true)] {
            let k = levee::service::new_key();
            srv.svc
                .store
                .add_api_key(name, &levee::service::key_hash(&k), 4, admin)
                .await
                .unwrap();
            keys.push(k);
        }
        let (alice, bob, ops) = (&keys[0], &keys[1], &keys[2]);
        let c = reqwest::Client::new();
        let b = &srv.base;
        let r = c
            .post(format!("{b}/processes/levee-failure/execution"))
            .header("Authorization", format!("bearer {alice}"))
            .json(&json!({ "inputs": { "scenario": tiny() } }))
            .send()
            .await
            .unwrap();
        assert_eq!(
            r.status().as_u16(),
            201,
            "a lower-case scheme is a Bearer key"
        );
        let id = r.json::<Value>().await.unwrap()["jobID"]
            .as_str()
            .unwrap()
            .to_string();
        let status =
            |r: reqwest::RequestBuilder| async move { r.send().await.unwrap().status().as_u16() };
        let job = format!("{b}/jobs/{id}");
        // bob may not dismiss it, however he gives his key
        assert_eq!(
            status(c.delete(&job).bearer_auth(bob)).await,
            if public_read { 403 } else { 404 }
        );
        assert_eq!(
            status(c.delete(&job).header("X-Api-Key", bob.as_str())).await,
            if public_read { 403 } else { 404 }
        );
        assert_eq!(
            status(c.delete(format!("{job}?api_key={bob}"))).await,
            if public_read { 403 } else { 404 }
        );
        // reads
        let read = if public_read { 200 } else { 404 };
        assert_eq!(status(c.get(&job).bearer_auth(bob)).await, read);
        assert_eq!(status(c.get(&job).bearer_auth(alice)).await, 200);
        assert_eq!(
            status(c.get(&job)).await,
            if public_read { 200 } else { 401 }
        );
        let list = |k: &str| {
            let req = c.get(format!("{b}/jobs")).bearer_auth(k);
            async move {
                req.send().await.unwrap().json::<Value>().await.unwrap()["numberMatched"]
                    .as_i64()
                    .unwrap()
            }
        };
        assert_eq!(list(alice).await, 1);
        assert_eq!(list(bob).await, if public_read { 1 } else { 0 });
        assert_eq!(list(ops).await, 1);
        if !public_read {
            assert_eq!(status(c.get(format!("{b}/jobs"))).await, 401);
        }
        // the admin key reads and dismisses it
        assert_eq!(status(c.get(&job).bearer_auth(ops)).await, 200);
        assert_eq!(status(c.delete(&job).bearer_auth(ops)).await, 200);
        let (_, j) = get(&c, &format!("{job}?api_key={alice}")).await;
        assert_eq!(j["status"], "dismissed", "{j}");
        srv.shutdown().await;
    }
}

/// Links and `Location` come from `public_url` when it is set; otherwise from a well-formed
/// `Host` (a malformed one falls back to the listening address), and the forwarded headers
/// count only with `trust_proxy`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn links_use_the_configured_base() {
    let c = reqwest::Client::new();
    let self_link = |doc: &Value| {
        doc["links"]
            .as_array()
            .unwrap()
            .iter()
            .find(|l| l["rel"] == "self")
            .unwrap()["href"]
            .as_str()
            .unwrap()
            .to_string()
    };
    for (public_url, trust_proxy) in [
        (None, false),
        (Some("https://levee.example.org/"), false),
        (None, true),
    ] {
        let mut cfg = api_only(&format!("base-{}-{trust_proxy}", public_url.is_some()));
        cfg.public_url = public_url.map(String::from);
        cfg.trust_proxy = trust_proxy;
        let srv = Server::with(cfg).await;
        let b = &srv.base;
        let landing = |host: &'static str| {
            c.get(format!("{b}/"))
                .header("Host", host)
                .header("X-Forwarded-Proto", "https")
                .header("X-Forwarded-Host", "proxy.example.org")
                .send()
        };
        let doc: Value = landing("levee.local:8080")
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let want = match (public_url, trust_proxy) {
            (Some(_), _) => "https://levee.example.org/",
            (None, true) => "https://proxy.example.org/",
            (None, false) => "http://levee.local:8080/",
        };
        assert_eq!(self_link(&doc), want);
        if public_url.is_none() && !trust_proxy {
            // a Host that is not a host and port is not copied
            let doc: Value = landing("x\"><script>").await.unwrap().json().await.unwrap();
            assert!(self_link(&doc).starts_with("http://127.0.0.1:"), "{doc}");
        }
        // the Location of a new job
        let r = c
            .post(format!("{b}/processes/levee-failure/execution"))
            .header("Host", "levee.local:8080")
            .json(&json!({ "inputs": { "scenario": tiny() } }))
            .send()
            .await
            .unwrap();
        let loc = r.headers()["location"].to_str().unwrap().to_string();
        let root = match public_url {
            Some(_) => "https://levee.example.org/jobs/",
            None => "http://levee.local:8080/jobs/",
        };
        assert!(loc.starts_with(root), "{loc}");
        srv.shutdown().await;
    }
}

/// Every 4xx is an OGC exception (application/problem+json with a type), including the
/// extractors' own: a path that is not UTF-8 and a repeated single-valued query parameter.
/// (`status` is an array: repeated, it lists jobs of either status.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn extractor_errors_are_ogc_exceptions() {
    let dir = scratch("plain400");
    let srv = Server::start(&dir, None, 0).await;
    let c = reqwest::Client::new();
    for path in ["/jobs/%ff", "/jobs?limit=1&limit=2", "/jobs/x/stream"] {
        let r = c.get(format!("{}{path}", srv.base)).send().await.unwrap();
        let code = r.status().as_u16();
        assert!((400..500).contains(&code), "{path}: {code}");
        let ty = r.headers()["content-type"].to_str().unwrap().to_string();
        assert_eq!(ty, "application/problem+json", "{path}");
        let e: Value = r.json().await.unwrap();
        assert!(
            e["type"].as_str().is_some_and(|t| !t.is_empty()),
            "{path}: {e}"
        );
        assert_eq!(e["status"], code, "{path}: {e}");
    }
    let (code, list) = get(
        &c,
        &format!("{}/jobs?status=running&status=failed,", srv.base),
    )
    .await;
    assert_eq!(code, 200, "{list}");
    let own = list["links"][0]["href"].as_str().unwrap();
    assert!(own.contains("status=running,failed"), "{own}");
    srv.shutdown().await;
}

/// A database that cannot be used is named at once with what is wrong and what to do: a
/// SQLite file that is not a database, and a PostgreSQL URL where nothing listens (before,
/// both gave "pool timed out" after 10 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unusable_databases_are_named_at_start() {
    let dir = scratch("baddb");
    std::fs::write(dir.join("levee.sqlite"), vec![0x5a; 8192]).unwrap();
    let cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.clone());
    let t = Instant::now();
    let err = match levee::service::Service::open(cfg).await {
        Ok(_) => panic!("a damaged database file opened"),
        Err(e) => levee::tools::error::report(&e),
    };
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    assert!(
        err.contains("levee.sqlite") && err.contains("not a SQLite database"),
        "{err}"
    );

    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.clone());
    cfg.database = Some("postgres://postgres:secret@127.0.0.1:1/test".into());
    let t = Instant::now();
    let err = match levee::service::Service::open(cfg).await {
        Ok(_) => panic!("a database where nothing listens opened"),
        Err(e) => levee::tools::error::report(&e),
    };
    assert!(t.elapsed() < Duration::from_secs(6), "{:?}", t.elapsed());
    assert!(
        err.contains("127.0.0.1:1") && err.contains("PostgreSQL runs"),
        "{err}"
    );
    assert!(!err.contains("secret"), "the password is not shown: {err}");
}

/// A job whose folder is deleted while it runs fails at its next probe sample (a tenth of a
/// prototype second here) with the cause, not at its next checkpoint a minute later.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deleted_job_folder_fails_the_job_at_once() {
    let dir = scratch("gone");
    let srv = Server::start(&dir, None, 1).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let mut endless = tiny();
    endless["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(0.5);
    let (_, job) = submit(&c, b, &endless).await;
    let id = job["jobID"].as_str().unwrap().to_string();
    // into the wet stages, where the probes are sampled
    let t = Instant::now();
    loop {
        let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
        if j["message"]
            .as_str()
            .is_some_and(|m| m.starts_with("rise") || m.starts_with("seepage"))
        {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the job reaches its wet stages: {j}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    std::fs::remove_dir_all(srv.svc.job_dir(uuid::Uuid::parse_str(&id).unwrap())).unwrap();
    let t = Instant::now();
    let failed = wait_status(&c, b, &id, "failed", Duration::from_secs(5)).await;
    eprintln!(
        "failed {:.2} s after the folder went",
        t.elapsed().as_secs_f64()
    );
    let msg = failed["message"].as_str().unwrap();
    assert!(msg.contains("folder is gone"), "{msg}");
    srv.shutdown().await;
}

/// Marks `paths` immutable (`chattr +i`, which holds even for root) or clears the mark; false
/// when the file system or the user cannot.
fn immutable(paths: &[&std::path::Path], on: bool) -> bool {
    paths.iter().all(|p| {
        std::process::Command::new("chattr")
            .arg(if on { "+i" } else { "-i" })
            .arg(p)
            .status()
            .is_ok_and(|s| s.success())
    })
}

/// A data directory that cannot be written fails a submission with 503 and nothing queued,
/// `/readyz` says so meanwhile, and once it can be written again submissions succeed with no
/// restart (the database's connections that saw the fault are replaced). Without that, a
/// read-only directory takes submissions that then fail for good, and writes keep failing after
/// the fault is gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_read_only_data_directory_refuses_and_recovers() {
    let cfg = api_only("readonly");
    let dir = cfg.data_dir.clone();
    let srv = Server::with(cfg).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let (code, first) = submit(&c, b, &tiny()).await;
    assert_eq!(code, 201, "{first}");
    let jobs = dir.join("jobs");
    let db = dir.join("levee.sqlite");
    // the database file and the jobs' folder (not the WAL index, which SQLite maps into
    // memory: a write to a mapped immutable page is a SIGBUS)
    let files: Vec<&std::path::Path> = vec![&jobs, &db];
    if !immutable(&files, true) {
        immutable(&files, false);
        crate::common::skipped(
            "hardening::a_read_only_data_directory_refuses_and_recovers",
            "chattr +i is not available here",
        );
        srv.shutdown().await;
        return;
    }
    let (code, e) = submit(&c, b, &tiny()).await;
    let (ready, r) = get(&c, &format!("{b}/readyz")).await;
    // reads at once while the file is read-only: the pool opens new connections, which SQLite
    // opens read-only (and which stay so)
    let reads: Vec<_> = (0..8).map(|_| c.get(format!("{b}/jobs")).send()).collect();
    for r in futures_util::future::join_all(reads).await {
        assert!(r.unwrap().status().is_success());
    }
    immutable(&files, false);
    assert_eq!(code, 503, "{e}");
    assert!(
        e["detail"].as_str().unwrap().contains("nothing was queued"),
        "{e}"
    );
    assert_eq!(ready, 503, "{r}");
    assert!(
        r["data_directory"]
            .as_str()
            .unwrap()
            .starts_with("not writable"),
        "{r}"
    );
    let (_, list) = get(&c, &format!("{b}/jobs")).await;
    assert_eq!(list["numberMatched"], 1, "nothing was queued: {list}");
    // the fault is gone: a write that meets a connection opened read-only replaces the pool
    // and is tried once more, so the writes recover within a few submissions (without the
    // replacement, three in four kept failing for good)
    let mut outcomes = Vec::new();
    for _ in 0..12 {
        let (code, e) = submit(&c, b, &tiny()).await;
        assert!(code == 201 || code == 503, "{code}: {e}");
        outcomes.push(code == 201);
    }
    let ok = outcomes.iter().filter(|&&w| w).count();
    assert!(
        outcomes[8..].iter().all(|&w| w),
        "a write after the eighth still failed: {outcomes:?}"
    );
    assert!(
        ok >= 8,
        "{ok} of 12 writes after the fault succeeded: {outcomes:?}"
    );
    let (ready, r) = get(&c, &format!("{b}/readyz")).await;
    assert_eq!(ready, 200, "{r}");
    let (_, list) = get(&c, &format!("{b}/jobs")).await;
    assert_eq!(list["numberMatched"], 1 + ok, "{list}");
    srv.shutdown().await;
}
