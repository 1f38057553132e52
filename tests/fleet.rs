//! The fleet on the real PostgreSQL: one API node (`levee serve --workers 0`) and
//! three worker processes (`levee worker`) share a database and a data directory; one worker is
//! killed with SIGKILL in the middle of a job.

use std::process::Stdio;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::{Value, json};

use crate::common::KillOnDrop;
use crate::service::{get, pg_database, pg_drop, scratch, submit, tiny, wait_status};

/// A `levee` process with its data directory in `dir`, killed when dropped.
pub(crate) fn levee(args: &[&str], dir: &std::path::Path) -> KillOnDrop {
    KillOnDrop(
        crate::common::levee()
            .args(args)
            .arg("--data-dir")
            .arg(dir)
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// An API node without workers (`levee serve --workers 0`) on `url`'s database and a free
/// port, once it answers: the process, its base URL and its address.
pub(crate) fn api_node(
    rt: &tokio::runtime::Runtime,
    url: &str,
    dir: &std::path::Path,
) -> (KillOnDrop, String, String) {
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let base = format!("http://127.0.0.1:{port}");
    let bind = format!("127.0.0.1:{port}");
    let api = levee(
        &[
            "serve",
            "--workers",
            "0",
            "--database",
            url,
            "--bind",
            &bind,
        ],
        dir,
    );
    let c = reqwest::Client::new();
    rt.block_on(async {
        let t = Instant::now();
        while c.get(format!("{base}/readyz")).send().await.is_err() {
            assert!(t.elapsed() < Duration::from_secs(20), "the API node starts");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    (api, base, bind)
}

/// Twelve jobs through one API node and three workers; one worker is SIGKILLed while its job
/// runs, after the job saved a checkpoint. Every job ends `successful` with exactly one
/// successful attempt; no job has two attempts whose times overlap (each ended, by its worker
/// or by the reaper when its lease expired, before the next began); the killed job's next
/// attempt resumed from its checkpoint; and a subscriber on the API node receives, relayed
/// through PostgreSQL, one probe frame per row of the probe table of a job that ran on a
/// worker process.
#[test]
fn twelve_jobs_on_three_workers_survive_a_sigkill() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let Some((url, name)) = rt.block_on(pg_database()) else {
        crate::common::skipped(
            "fleet::twelve_jobs_on_three_workers_survive_a_sigkill",
            "LEVEE_TEST_PG_URL is not set (the fleet needs PostgreSQL)",
        );
        return;
    };
    let dir = scratch("fleet");
    let (api, base, bind) = api_node(&rt, &url, &dir);
    let c = reqwest::Client::new();
    let worker_args = [
        "worker",
        "--database",
        &url,
        "--lease-s",
        "2",
        "--checkpoint-interval-s",
        "0.2",
    ];
    let mut workers: Vec<KillOnDrop> = (0..3).map(|_| levee(&worker_args, &dir)).collect();

    let mut s = tiny();
    s["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(200);
    let ids: Vec<String> = rt.block_on(async {
        let mut ids = Vec::new();
        for _ in 0..12 {
            let (code, info) = submit(&c, &base, &s).await;
            assert_eq!(code, 201, "{info}");
            ids.push(info["jobID"].as_str().unwrap().to_string());
        }
        ids
    });
    // the last job's live stream, from the API node, while it is still queued
    let watched = ids[11].clone();
    let ws_url = format!("ws://{bind}/jobs/{watched}/stream");
    let watcher = rt.spawn(async move {
        let (mut ws, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
        let mut probes = 0usize;
        let mut last = Value::Null;
        while let Some(Ok(m)) = tokio::time::timeout(Duration::from_secs(180), ws.next())
            .await
            .expect("frames keep coming until the job ends")
        {
            if let tokio_tungstenite::tungstenite::Message::Text(t) = m {
                let v: Value = serde_json::from_str(&t).unwrap();
                probes += usize::from(v["type"] == "probe");
                last = v;
            }
        }
        (probes, last)
    });

    // kill the worker of the first running job that has saved a checkpoint
    let killed: String = rt.block_on(async {
        let t = Instant::now();
        loop {
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "a job runs and checkpoints"
            );
            for id in &ids {
                let (_, j) = get(&c, &format!("{base}/jobs/{id}")).await;
                if j["status"] != "running" {
                    continue;
                }
                let ckpt = dir.join("jobs").join(id).join("checkpoints/latest.ckpt");
                if !ckpt.exists() {
                    continue;
                }
                let store = levee::service::store::SqlStore::open(&url).await.unwrap();
                use levee::service::store::JobStore;
                let job = store
                    .get(uuid::Uuid::parse_str(id).unwrap())
                    .await
                    .unwrap()
                    .unwrap();
                let Some(w) = job.worker else { continue };
                // worker names are HOST-PID/SLOT
                let pid: u32 = w
                    .split('/')
                    .next()
                    .and_then(|h| h.rsplit('-').next())
                    .and_then(|p| p.parse().ok())
                    .unwrap();
                if let Some(k) = workers.iter().position(|c| c.id() == pid) {
                    let mut child = workers.remove(k);
                    child.kill().unwrap();
                    child.wait().unwrap();
                    eprintln!("killed worker {w} while it ran job {id}");
                    return id.clone();
                }
            }
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
    });

    rt.block_on(async {
        for id in &ids {
            let j = wait_status(&c, &base, id, "successful", Duration::from_secs(240)).await;
            assert_eq!(j["progress"], 100);
        }
    });
    let (probes, last) = rt.block_on(watcher).unwrap();
    let rows = std::fs::read_to_string(dir.join("jobs").join(&watched).join("probes.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(last["status"], "successful", "the final status is relayed");
    assert_eq!(
        probes, rows,
        "every probe sample reached the API node's subscriber"
    );

    rt.block_on(async {
        use levee::service::store::JobStore;
        let store = levee::service::store::SqlStore::open(&url).await.unwrap();
        for id in &ids {
            let a = store
                .attempts(uuid::Uuid::parse_str(id).unwrap())
                .await
                .unwrap();
            assert!(!a.is_empty(), "job {id} has attempts");
            let wins = a
                .iter()
                .filter(|x| x.outcome.as_deref() == Some("successful"))
                .count();
            assert_eq!(wins, 1, "job {id} succeeded exactly once: {a:?}");
            assert_eq!(a.last().unwrap().outcome.as_deref(), Some("successful"));
            for w in a.windows(2) {
                let end = w[0].ended_ms.expect("an earlier attempt ended");
                assert!(
                    end <= w[1].started_ms,
                    "job {id}: attempt {} ran until {end}, attempt {} began at {}",
                    w[0].attempt,
                    w[1].attempt,
                    w[1].started_ms
                );
            }
            if *id == killed {
                assert!(a.len() >= 2, "the killed job was taken over: {a:?}");
                assert_eq!(a[0].outcome.as_deref(), Some("lease expired"));
                let from = a[1].resumed_from_s.expect("the takeover resumed from a checkpoint");
                assert!(from > 0.0, "resumed from model time {from} s");
                eprintln!(
                    "job {id}: attempt 1 on {} lease expired; attempt 2 on {} resumed from {from:.4} s",
                    a[0].worker, a[1].worker
                );
            } else {
                assert_eq!(a.len(), 1, "job {id} ran once: {a:?}");
            }
        }
    });
    // the processes go before their database does
    drop(workers);
    drop(api);
    rt.block_on(pg_drop(&name));
}
