//! What a new user meets first: the landing page a browser gets, the cores the server uses
//! by default and says it uses, and tests that say when they are skipped.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use crate::common::KillOnDrop;
use crate::service::{Server, scratch};

/// A browser (`Accept: text/html…`) and `f=html` get a page for a person with links to the
/// dashboard, the API document, the processes and the jobs; clients get the JSON document
/// (an `Accept` of `*/*` or JSON, or `f=json`); any other `f` is a 400 OGC exception.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_landing_page_answers_a_browser_in_html() {
    let srv = Server::start(&scratch("landing"), None, 0).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let browser = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8";
    for (query, accept) in [
        ("", browser),
        ("?f=html", "*/*"),
        ("?f=html", "application/json"),
    ] {
        let r = c
            .get(format!("{b}/{query}"))
            .header("accept", accept)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let kind = r.headers()["content-type"].to_str().unwrap().to_string();
        assert!(kind.starts_with("text/html"), "{query} {accept}: {kind}");
        let page = r.text().await.unwrap();
        for path in [
            "/dashboard\"",
            "/api\"",
            "/processes\"",
            "/jobs\"",
            "/?f=json\"",
        ] {
            assert!(
                page.contains(&format!("href=\"{b}{path}")),
                "{query} {accept}: no link to {path}"
            );
        }
        assert!(page.contains("levee-failure"), "the processes are named");
    }
    for (query, accept) in [
        ("", "*/*"),
        ("", "application/json"),
        ("", "application/json, text/html"),
        ("?f=json", browser),
    ] {
        let r = c
            .get(format!("{b}/{query}"))
            .header("accept", accept)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let kind = r.headers()["content-type"].to_str().unwrap().to_string();
        assert!(
            kind.starts_with("application/json"),
            "{query} {accept}: {kind}"
        );
        let doc: serde_json::Value = r.json().await.unwrap();
        let links = doc["links"].as_array().unwrap();
        assert!(
            links
                .iter()
                .any(|l| l["type"] == "text/html" && l["href"] == format!("{b}/?f=html")),
            "{doc}"
        );
    }
    let r = c.get(format!("{b}/?f=xml")).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let e: serde_json::Value = r.json().await.unwrap();
    assert_eq!(e["status"], 400, "{e}");
    assert!(
        e["problems"][0]["reason"]
            .as_str()
            .unwrap()
            .contains("json or html"),
        "{e}"
    );
    srv.shutdown().await;
}

/// The machine's cores are shared between the workers: one worker with every core by
/// default, `workers × threads ≤ cores`, never fewer than one thread, and what is asked wins.
#[test]
fn cores_are_shared_between_the_workers() {
    use levee::service::share_cores;
    assert_eq!(share_cores(None, None, 8), (1, 8));
    assert_eq!(share_cores(Some(2), None, 8), (2, 4));
    assert_eq!(share_cores(Some(3), None, 8), (3, 2));
    assert_eq!(share_cores(Some(3), None, 2), (3, 1));
    assert_eq!(share_cores(None, Some(3), 2), (1, 3));
    assert_eq!(share_cores(Some(0), None, 4), (0, 4));
    assert_eq!(share_cores(None, Some(0), 4), (1, 1));
}

/// The first line `levee serve` prints names its workers, threads and the machine's cores:
/// by default one worker with every core, and with `--workers 2` the cores shared.
#[test]
fn serve_says_how_it_uses_the_cores() {
    let cores = levee::service::cores();
    for (workers, line) in [
        (
            None,
            format!("1 worker(s) × {cores} thread(s) of {cores} core(s)"),
        ),
        (
            Some("2"),
            format!(
                "2 worker(s) × {} thread(s) of {cores} core(s)",
                (cores / 2).max(1)
            ),
        ),
    ] {
        let dir = scratch(&format!("cores-{}", workers.unwrap_or("default")));
        let mut cmd = crate::common::levee();
        cmd.args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(&dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        if let Some(w) = workers {
            cmd.args(["--workers", w]);
        }
        let mut child = KillOnDrop(cmd.spawn().unwrap());
        let mut first = String::new();
        BufReader::new(child.stderr.take().unwrap())
            .read_line(&mut first)
            .unwrap();
        assert!(first.contains(&line), "{first:?} lacks {line:?}");
    }
}

/// A test that cannot run here says so on the run's output (not only `ok`): the PostgreSQL
/// story, run by this binary without `LEVEE_TEST_PG_URL`, prints `SKIPPED` with the reason.
#[test]
fn a_skipped_test_says_so() {
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["service::service_story_on_postgres", "--exact"])
        .env_remove("LEVEE_TEST_PG_URL")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("1 passed"), "{stdout}");
    assert!(
        stderr.contains("SKIPPED service::service_story_on_postgres: LEVEE_TEST_PG_URL is not set"),
        "{stderr}"
    );
}

/// What the API document says is valid, the server accepts: a plain GET on a job's WebSocket
/// routes is 426 Upgrade Required for a job that exists (404 for one that does not), and the
/// dismissal of a finished job removes it, its files and results: its id answers 404 after.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_routes_and_a_finished_jobs_dismissal_agree_with_the_document() {
    use crate::service::{submit, tiny, wait_status};
    let srv = Server::start(&scratch("agree"), None, 1).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let (_, info) = submit(&c, b, &tiny()).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    wait_status(&c, b, &id, "successful", std::time::Duration::from_secs(60)).await;
    for route in ["stream", "foxglove"] {
        let r = c
            .get(format!("{b}/jobs/{id}/{route}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 426, "{route}");
        let e: serde_json::Value = r.json().await.unwrap();
        assert_eq!(e["status"], 426, "{e}");
        let none = uuid::Uuid::now_v7();
        let r = c
            .get(format!("{b}/jobs/{none}/{route}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 404, "{route} of no job");
    }
    let dir = srv.svc.job_dir(uuid::Uuid::parse_str(&id).unwrap());
    assert!(dir.join("summary.json").is_file());
    let r = c.delete(format!("{b}/jobs/{id}")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let s: serde_json::Value = r.json().await.unwrap();
    assert_eq!(s["status"], "dismissed", "{s}");
    for path in ["", "/results", "/probes"] {
        let r = c.get(format!("{b}/jobs/{id}{path}")).send().await.unwrap();
        assert_eq!(r.status(), 404, "GET /jobs/ID{path} after the dismissal");
    }
    assert!(!dir.exists(), "the job's folder is gone");
    srv.shutdown().await;
}
