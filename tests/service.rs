//! The service: the OGC API story on SQLite and on the real PostgreSQL, bad input,
//! dismissal, the live stream, the OpenAPI document against the routes, and the migrations.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use levee::service::{Config, Service, run_until};
use serde_json::{Value, json};

pub(crate) struct Server {
    pub(crate) base: String,
    pub(crate) svc: Arc<Service>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<levee::service::Result<()>>,
}

impl Server {
    pub(crate) async fn start(dir: &Path, database: Option<String>, workers: usize) -> Server {
        let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.to_path_buf());
        cfg.database = database;
        cfg.workers = workers;
        cfg.body_limit_bytes = 1 << 20;
        Server::with(cfg).await
    }

    pub(crate) async fn with(cfg: Config) -> Server {
        let svc = Service::open(cfg).await.unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(run_until(svc.clone(), listener, async {
            let _ = rx.await;
        }));
        Server {
            base,
            svc,
            stop: Some(tx),
            handle,
        }
    }

    pub(crate) async fn shutdown(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(Duration::from_secs(10), self.handle)
            .await
            .expect("the server stops within 10 s")
            .unwrap()
            .unwrap();
    }
}

pub(crate) fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("levee-svc-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub(crate) fn tiny() -> Value {
    let p = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// The tiny levee with a rise that would take hours: a job that runs until stopped.
fn endless() -> Value {
    let mut s = tiny();
    s["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(0.5);
    s
}

pub(crate) async fn get(c: &reqwest::Client, url: &str) -> (u16, Value) {
    let r = c.get(url).send().await.unwrap();
    let code = r.status().as_u16();
    (code, r.json().await.unwrap_or(Value::Null))
}

/// The first PNG plot link of a results document.
fn plot_link(res: &Value) -> String {
    res.as_object()
        .unwrap()
        .iter()
        .find(|(k, _)| k.ends_with("_png"))
        .map(|(_, v)| v["href"].as_str().unwrap().to_string())
        .expect("a plot link")
}

/// The body of a GET as text.
pub(crate) async fn text(c: &reqwest::Client, url: impl reqwest::IntoUrl) -> String {
    c.get(url).send().await.unwrap().text().await.unwrap()
}

pub(crate) async fn submit(c: &reqwest::Client, base: &str, scenario: &Value) -> (u16, Value) {
    let r = c
        .post(format!("{base}/processes/levee-failure/execution"))
        .json(&json!({ "inputs": { "scenario": scenario } }))
        .send()
        .await
        .unwrap();
    let code = r.status().as_u16();
    (code, r.json().await.unwrap())
}

pub(crate) async fn wait_status(
    c: &reqwest::Client,
    base: &str,
    id: &str,
    want: &str,
    limit: Duration,
) -> Value {
    let t = Instant::now();
    loop {
        let (_, j) = get(c, &format!("{base}/jobs/{id}")).await;
        if j["status"] == want {
            return j;
        }
        assert!(
            t.elapsed() < limit,
            "job {id} did not become {want} within {limit:?}: {j}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A fresh PostgreSQL database for one test, from `LEVEE_TEST_PG_URL` (None without it).
pub(crate) async fn pg_database() -> Option<(String, String)> {
    let url = std::env::var("LEVEE_TEST_PG_URL").ok()?;
    use sqlx::Executor;
    let pool = sqlx::postgres::PgPool::connect(&url).await.unwrap();
    let name = format!("levee_t_{}", uuid::Uuid::now_v7().simple());
    pool.execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .await
        .unwrap();
    let base = url.rsplit_once('/').unwrap().0;
    Some((format!("{base}/{name}"), name))
}

pub(crate) async fn pg_drop(name: &str) {
    let url = std::env::var("LEVEE_TEST_PG_URL").unwrap();
    use sqlx::Executor;
    let pool = sqlx::postgres::PgPool::connect(&url).await.unwrap();
    let _ = pool
        .execute(sqlx::AssertSqlSafe(format!(
            "DROP DATABASE IF EXISTS {name} WITH (FORCE)"
        )))
        .await;
}

/// The whole OGC API story on one store: landing page, conformance, processes, a description
/// with the scenario schema, execution (201 and Location), the live stream from submission to
/// the final status (every probe sample as a frame, the same count as the probe CSV's rows),
/// the results with the summary and working links (the trajectory with a Range request, the
/// probes as JSON and CSV, a plot), a late subscriber who gets the same frames, the job list
/// filtered and paged, echo, and the metrics counting it all.
async fn story(database: Option<String>, tag: &str) {
    let dir = scratch(tag);
    let srv = Server::start(&dir, database, 1).await;
    let c = reqwest::Client::new();
    let b = &srv.base;

    let (code, landing) = get(&c, &format!("{b}/")).await;
    assert_eq!(code, 200);
    let rels: Vec<&str> = landing["links"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["rel"].as_str().unwrap())
        .collect();
    for r in [
        "service-desc",
        "http://www.opengis.net/def/rel/ogc/1.0/conformance",
        "http://www.opengis.net/def/rel/ogc/1.0/processes",
        "http://www.opengis.net/def/rel/ogc/1.0/job-list",
    ] {
        assert!(rels.contains(&r), "landing page links {r}: {rels:?}");
    }
    let (_, conf) = get(&c, &format!("{b}/conformance")).await;
    assert_eq!(conf["conformsTo"].as_array().unwrap().len(), 6);
    let (_, procs) = get(&c, &format!("{b}/processes")).await;
    let ids: Vec<&str> = procs["processes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["id"].as_str().unwrap())
        .collect();
    assert_eq!(
        ids,
        [
            "levee-failure",
            "levee-fragility",
            "levee-screening",
            "echo"
        ]
    );
    let (_, desc) = get(&c, &format!("{b}/processes/levee-fragility")).await;
    let schema = &desc["inputs"]["ensemble"]["schema"];
    assert!(schema["properties"]["ensemble"]["properties"]["perturb"].is_object());
    assert!(schema["properties"]["soil"].is_object());
    let (_, desc) = get(&c, &format!("{b}/processes/levee-failure")).await;
    assert_eq!(
        desc["jobControlOptions"],
        json!(["async-execute", "dismiss"])
    );
    assert!(desc["inputs"]["scenario"]["schema"]["properties"]["centrifuge"].is_object());
    let (code, e) = get(&c, &format!("{b}/processes/nope")).await;
    assert_eq!(code, 404);
    assert!(e["type"].as_str().unwrap().ends_with("no-such-process"));

    let r = c
        .post(format!("{b}/processes/levee-failure/execution"))
        .json(&json!({ "inputs": { "scenario": tiny() } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let info: Value = r.json().await.unwrap();
    let id = info["jobID"].as_str().unwrap().to_string();
    assert_eq!(location, format!("{b}/jobs/{id}"));
    assert!(["accepted", "running"].contains(&info["status"].as_str().unwrap()));
    let (code, e) = get(&c, &format!("{b}/jobs/{id}/results")).await;
    assert_eq!(code, 404, "{e}");
    assert!(e["type"].as_str().unwrap().ends_with("result-not-ready"));

    // the live stream, from just after submission to the end
    let ws_url = format!("{}/jobs/{id}/stream", b.replace("http://", "ws://"));
    let (mut ws, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
    let mut frames: Vec<Value> = Vec::new();
    let t = Instant::now();
    while let Some(m) = tokio::time::timeout(Duration::from_secs(120), ws.next())
        .await
        .expect("the stream goes on until the job ends")
    {
        match m.unwrap() {
            tokio_tungstenite::tungstenite::Message::Text(t) => {
                frames.push(serde_json::from_str(&t).unwrap())
            }
            tokio_tungstenite::tungstenite::Message::Close(_) => break,
            _ => {}
        }
    }
    eprintln!(
        "{tag}: the tiny job ran in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    assert_eq!(frames[0]["type"], "status", "the first frame is the status");
    let last = frames.last().unwrap();
    assert_eq!(last["type"], "status");
    assert_eq!(last["status"], "successful", "{last}");
    assert_eq!(last["progress"], 100);
    let probe_frames = frames.iter().filter(|f| f["type"] == "probe").count();
    let events: Vec<&str> = frames
        .iter()
        .filter(|f| f["type"] == "event")
        .map(|f| f["kind"].as_str().unwrap())
        .collect();
    assert!(events.contains(&"stage_end:rise"), "{events:?}");
    let progress: Vec<i64> = frames
        .iter()
        .filter(|f| f["type"] == "status")
        .map(|f| f["progress"].as_i64().unwrap())
        .collect();
    assert!(
        progress.windows(2).all(|w| w[0] <= w[1]),
        "progress never goes back: {progress:?}"
    );

    let j = wait_status(&c, b, &id, "successful", Duration::from_secs(10)).await;
    assert!(j["finished"].is_string() && j["started"].is_string());
    let (code, res) = get(&c, &format!("{b}/jobs/{id}/results")).await;
    assert_eq!(code, 200);
    assert_eq!(res["summary"]["particles"], 100);
    assert_eq!(res["summary"]["completed"], true);

    let csv = text(&c, res["probes_csv"]["href"].as_str().unwrap()).await;
    let rows = csv.lines().count() - 1;
    assert!(rows > 5);
    assert_eq!(probe_frames, rows, "one probe frame per probe sample");
    let (_, pj) = get(&c, res["probes"]["href"].as_str().unwrap()).await;
    assert_eq!(pj["series"]["head_m"].as_array().unwrap().len(), rows);
    // the Delft-FEWS export of the same series
    let r = c
        .get(format!(
            "{b}/jobs/{id}/probes?format=pi-xml&t0=2026-12-13T06:00:00Z"
        ))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("application/xml")
    );
    let xml = r.text().await.unwrap();
    let series = xml.matches("<series>").count();
    assert!(series >= 13, "{series} series");
    assert_eq!(
        xml.matches("<event ").count(),
        series * rows,
        "every sample of every series"
    );
    assert!(xml.contains("date=\"2026-12-13\""));
    let (code, e) = get(&c, &format!("{b}/jobs/{id}/probes?format=pi-xml&t0=soon")).await;
    assert_eq!(code, 400, "{e}");
    // `f` is json or csv, also beside a `format` that wins
    let (code, e) = get(&c, &format!("{b}/jobs/{id}/probes?format=csv&f=")).await;
    assert_eq!(code, 400, "{e}");
    assert_eq!(e["problems"][0]["pointer"], "f", "{e}");

    let traj = res["trajectory"]["href"].as_str().unwrap();
    let full = c.get(traj).send().await.unwrap().bytes().await.unwrap();
    assert_eq!(&full[..8], b"\x89MCAP0\r\n", "an MCAP file");
    let part = c
        .get(traj)
        .header("range", "bytes=0-7")
        .send()
        .await
        .unwrap();
    assert_eq!(part.status().as_u16(), 206);
    assert_eq!(part.bytes().await.unwrap().len(), 8);
    let plot = plot_link(&res);
    let png = c.get(&plot).send().await.unwrap().bytes().await.unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // a late subscriber gets the same frames
    let (mut ws, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
    let mut late = 0;
    while let Some(Ok(m)) = ws.next().await {
        if let tokio_tungstenite::tungstenite::Message::Text(t) = m {
            let v: Value = serde_json::from_str(&t).unwrap();
            late += usize::from(v["type"] == "probe");
        }
    }
    assert_eq!(late, probe_frames);

    // echo, synchronous and asynchronous
    let r = c
        .post(format!("{b}/processes/echo/execution"))
        .json(&json!({ "inputs": { "stringInput": "Value2", "doubleInput": 3.5 } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let out: Value = r.json().await.unwrap();
    assert_eq!(out, json!({ "stringInput": "Value2", "doubleInput": 3.5 }));
    let r = c
        .post(format!("{b}/processes/echo/execution"))
        .header("prefer", "respond-async")
        .json(&json!({ "inputs": { "arrayInput": [1, 2, 3] } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let echo_id = r.json::<Value>().await.unwrap()["jobID"]
        .as_str()
        .unwrap()
        .to_string();
    let (_, er) = get(&c, &format!("{b}/jobs/{echo_id}/results")).await;
    assert_eq!(er["arrayInput"], json!([1, 2, 3]));

    // the list: filters and pages
    let (_, all) = get(&c, &format!("{b}/jobs")).await;
    assert_eq!(all["numberMatched"], 2);
    let (_, page) = get(&c, &format!("{b}/jobs?limit=1")).await;
    assert_eq!(page["jobs"].as_array().unwrap().len(), 1);
    assert_eq!(page["jobs"][0]["jobID"], echo_id.as_str(), "newest first");
    let next = page["links"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["rel"] == "next")
        .expect("a next link")["href"]
        .as_str()
        .unwrap()
        .to_string();
    let (_, p2) = get(&c, &next).await;
    assert_eq!(p2["jobs"][0]["jobID"], id.as_str());
    let (_, f) = get(
        &c,
        &format!("{b}/jobs?status=successful&processID=levee-failure"),
    )
    .await;
    assert_eq!(f["numberMatched"], 1);
    let (_, none) = get(&c, &format!("{b}/jobs?status=running")).await;
    assert_eq!(none["numberMatched"], 0);

    let m = text(&c, format!("{b}/metrics")).await;
    assert!(m.contains("levee_jobs{status=\"successful\"} 2"), "{m}");
    assert!(m.contains("route=\"/jobs/{jobID}\""));
    // one levee-failure job claimed and run (echo runs at once, without a worker)
    assert!(m.contains("levee_job_queue_wait_seconds_count 1\n"), "{m}");
    assert!(m.contains("levee_job_run_seconds_count 1\n"), "{m}");
    assert!(
        m.contains(
            "route=\"/processes/{processID}/execution\",method=\"POST\",status=\"201\"} 2\n"
        ),
        "{m}"
    );
    let (code, ready) = get(&c, &format!("{b}/readyz")).await;
    assert_eq!(code, 200, "{ready}");
    srv.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn service_story_on_sqlite() {
    story(None, "story-sqlite").await;
}

/// The same story on the real PostgreSQL (skipped without `LEVEE_TEST_PG_URL`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn service_story_on_postgres() {
    let Some((url, name)) = pg_database().await else {
        crate::common::skipped(
            "service::service_story_on_postgres",
            "LEVEE_TEST_PG_URL is not set",
        );
        return;
    };
    story(Some(url), "story-pg").await;
    pg_drop(&name).await;
}

/// Bad requests get 400 (or 413) with an OGC exception that names every bad field; nothing
/// is queued and the server goes on serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn service_rejects_bad_input_and_queues_nothing() {
    let dir = scratch("bad");
    let srv = Server::start(&dir, None, 0).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let url = format!("{b}/processes/levee-failure/execution");

    let r = c
        .post(&url)
        .header("content-type", "application/json")
        .body("{\"inputs\": {")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    let e: Value = r.json().await.unwrap();
    assert!(
        e["detail"].as_str().unwrap().contains("not valid JSON"),
        "{e}"
    );

    // three problems at once: an unknown field, a wrong type, a value out of range
    let mut s = tiny();
    s["colour"] = json!("blue");
    s["seed"] = json!("one");
    s["centrifuge"]["g_level"] = json!(-5);
    let (code, e) = submit(&c, b, &s).await;
    assert_eq!(code, 400, "{e}");
    let pointers: Vec<&str> = e["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pointer"].as_str().unwrap())
        .collect();
    for p in [
        "/inputs/scenario",
        "/inputs/scenario/seed",
        "/inputs/scenario/centrifuge/g_level",
    ] {
        assert!(pointers.contains(&p), "{p} named: {pointers:?}");
    }
    assert!(
        e["problems"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p["reason"].as_str().unwrap().contains("colour"))
    );

    let r = c
        .post(&url)
        .json(&json!({ "inputs": { "scenario": tiny(), "extra": 1 }, "mode": "sync" }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    let e: Value = r.json().await.unwrap();
    let pointers: Vec<&str> = e["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pointer"].as_str().unwrap())
        .collect();
    assert_eq!(pointers, ["/mode", "/inputs/extra"]);

    let big = format!(
        "{{\"inputs\": {{\"scenario\": \"{}\"}}}}",
        "x".repeat(2 << 20)
    );
    // The server answers 413 from the length without reading the body and closes the
    // connection; a client still writing the rest may see that close (a broken pipe) before
    // the answer, a race of the transport, not of the service. So up to five tries, of which
    // one must read the 413 (and none queues anything: checked below).
    let mut answered = None;
    for _ in 0..5 {
        match c
            .post(&url)
            .header("content-type", "application/json")
            .body(big.clone())
            .send()
            .await
        {
            Ok(r) => {
                answered = Some(r);
                break;
            }
            Err(e) => assert!(e.is_request(), "{e}"),
        }
    }
    let r = answered.expect("one of five over-limit requests read its answer");
    assert_eq!(r.status().as_u16(), 413);
    assert_eq!(
        r.headers().get("connection").map(|v| v.as_bytes()),
        Some(&b"close"[..]),
        "the unread body's connection is closed, not pooled"
    );
    let e: Value = r.json().await.unwrap();
    assert!(e["type"].as_str().unwrap().contains("payload-too-large"));

    let (code, _) = get(&c, &format!("{b}/jobs/not-a-job")).await;
    assert_eq!(code, 404);
    let (code, _) = get(&c, &format!("{b}/jobs?limit=0")).await;
    assert_eq!(code, 400);
    let (code, _) = get(&c, &format!("{b}/jobs?status=finished")).await;
    assert_eq!(code, 400);
    // an offset at the largest integer: an empty page whose links do not wrap around
    let (code, page) = get(&c, &format!("{b}/jobs?offset=9223372036854775807")).await;
    assert_eq!(code, 200, "{page}");
    assert_eq!(page["jobs"].as_array().map(|j| j.len()), Some(0));
    for l in page["links"].as_array().unwrap() {
        let href = l["href"].as_str().unwrap();
        assert!(!href.contains("offset=-"), "{href}");
    }

    let (code, list) = get(&c, &format!("{b}/jobs")).await;
    assert_eq!(code, 200, "still serving");
    assert_eq!(list["numberMatched"], 0, "nothing was queued");
    srv.shutdown().await;
}

/// A job whose scenario is valid but outside the model's range is queued, and the 201 lists
/// `levee validate`'s warnings at their pointers in the request: the tiny levee's cells (1.58
/// d50 along x) and its deposit's top within a cell of the grid's; with coarser cells, a
/// deposit lower under the grid's top and a structure tall enough to reach it, nothing is
/// warned of and there is no `warnings` field. The job list shows none (they belong to the
/// answer).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_job_answers_with_its_scenarios_warnings() {
    let dir = scratch("warnings");
    let srv = Server::start(&dir, None, 0).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let (code, j) = submit(&c, b, &tiny()).await;
    assert_eq!(code, 201, "{j}");
    let w = j["warnings"].as_array().expect("warnings");
    let pointers: Vec<&str> = w.iter().map(|p| p["pointer"].as_str().unwrap()).collect();
    assert_eq!(
        pointers,
        [
            "/inputs/scenario/fluid_grid/cells",
            "/inputs/scenario/fluid_grid/height_m"
        ]
    );
    assert!(
        w[0]["reason"]
            .as_str()
            .unwrap()
            .contains("1.58 median grain diameters along x"),
        "{w:?}"
    );
    let mut quiet = tiny();
    quiet["fluid_grid"]["cells"] = json!([2, 1, 3]);
    quiet["soil"]["source"]["depth_m"] = json!(0.4);
    quiet["structures"][0]["height_m"] = json!(0.3);
    let (code, j) = submit(&c, b, &quiet).await;
    assert_eq!(code, 201, "{j}");
    assert!(j.get("warnings").is_none(), "{j}");
    let (_, list) = get(&c, &format!("{b}/jobs")).await;
    assert_eq!(list["numberMatched"], 2);
    assert!(
        list["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .all(|j| j.get("warnings").is_none())
    );
    srv.shutdown().await;
}

/// `DELETE /jobs/{id}`: a queued job is dismissed at once; a running one stops within 2 s
/// (its simulation thread ends) and stays dismissed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn service_dismisses_queued_and_running_jobs() {
    let dir = scratch("dismiss");
    let srv = Server::start(&dir, None, 1).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let (_, running) = submit(&c, b, &endless()).await;
    let (_, queued) = submit(&c, b, &endless()).await;
    let (rid, qid) = (
        running["jobID"].as_str().unwrap(),
        queued["jobID"].as_str().unwrap(),
    );
    wait_status(&c, b, rid, "running", Duration::from_secs(10)).await;
    let r = c.delete(format!("{b}/jobs/{qid}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "dismissed");

    // let it get into its stages, then dismiss it
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let t = Instant::now();
    let r = c.delete(format!("{b}/jobs/{rid}")).send().await.unwrap();
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "dismissed");
    loop {
        if srv.svc.running.lock().unwrap().is_empty() {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "the running job stops within 2 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    eprintln!(
        "stopped {:.3} s after the DELETE",
        t.elapsed().as_secs_f64()
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    for id in [rid, qid] {
        let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
        assert_eq!(j["status"], "dismissed", "{j}");
    }
    let (code, e) = get(&c, &format!("{b}/jobs/{rid}/results")).await;
    assert_eq!(code, 410, "{e}");
    srv.shutdown().await;
}

/// The OpenAPI document and the router agree: every documented path and method is a route,
/// and every route is documented.
#[test]
fn openapi_document_matches_the_routes() {
    let doc: Value = serde_yaml_ng::from_str(levee::service::api::OPENAPI_YAML).unwrap();
    assert_eq!(
        doc["openapi"].as_str().unwrap().split('.').next(),
        Some("3")
    );
    let mut documented: Vec<(String, String)> = Vec::new();
    for (path, ops) in doc["paths"].as_object().unwrap() {
        for m in ops.as_object().unwrap().keys() {
            if ["get", "post", "put", "delete", "patch"].contains(&m.as_str()) {
                documented.push((m.clone(), path.clone()));
            }
        }
    }
    let mut routes: Vec<(String, String)> = levee::service::api::ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    documented.sort();
    routes.sort();
    assert_eq!(documented, routes);
}

/// Both dialects' migrations have the same versions and names.
#[test]
fn migrations_have_matching_versions() {
    let list = |d: &str| -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(format!("{}/migrations/{d}", env!("CARGO_MANIFEST_DIR")))
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
        v.sort();
        v
    };
    let (a, b) = (list("sqlite"), list("postgres"));
    assert!(!a.is_empty());
    assert_eq!(a, b);
}

/// With keys required (as on a non-loopback address), writes need a known key, reads do not;
/// a key's limit of queued and running jobs is enforced; the WebSocket takes the key as a
/// query parameter.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn service_api_keys_and_per_key_limits() {
    let dir = scratch("keys");
    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.clone());
    cfg.workers = 0;
    cfg.require_api_keys = Some(true);
    let svc = Service::open(cfg).await.unwrap();
    let key = levee::service::new_key();
    svc.store
        .add_api_key("tester", &levee::service::key_hash(&key), 1, false)
        .await
        .unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let b = format!("http://{}", listener.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let h = tokio::spawn(run_until(svc.clone(), listener, async {
        let _ = rx.await;
    }));
    let c = reqwest::Client::new();
    let (code, e) = submit(&c, &b, &tiny()).await;
    assert_eq!(code, 401, "{e}");
    let post = |k: &str| {
        c.post(format!("{b}/processes/levee-failure/execution"))
            .bearer_auth(k)
            .json(&json!({ "inputs": { "scenario": tiny() } }))
            .send()
    };
    assert_eq!(post("lv_wrong").await.unwrap().status().as_u16(), 401);
    let r = post(&key).await.unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let id = r.json::<Value>().await.unwrap()["jobID"]
        .as_str()
        .unwrap()
        .to_string();
    let r = post(&key).await.unwrap();
    assert_eq!(r.status().as_u16(), 429, "the key's one job is queued");
    let (code, _) = get(&c, &format!("{b}/jobs/{id}")).await;
    assert_eq!(code, 401, "with keys required, reads need a key too");
    let (code, _) = get(&c, &format!("{b}/jobs/{id}?api_key={key}")).await;
    assert_eq!(code, 200, "the job's own key reads it");
    let r = c.delete(format!("{b}/jobs/{id}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let r = c
        .delete(format!("{b}/jobs/{id}?api_key={key}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        post(&key).await.unwrap().status().as_u16(),
        201,
        "a slot again"
    );
    let ws = format!(
        "{}/jobs/{id}/stream?api_key=nope",
        b.replace("http://", "ws://")
    );
    assert!(tokio_tungstenite::connect_async(&ws).await.is_err());
    let _ = tx.send(());
    h.await.unwrap().unwrap();
}

/// A server shut down while a job runs puts it back in the queue with a checkpoint; the next
/// server resumes it, and its final state is bitwise that of an uninterrupted `levee run`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_requeues_and_the_job_resumes_bitwise() {
    let dir = scratch("requeue");
    let mut s = tiny();
    s["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(100);
    // the reference, uninterrupted
    let scen = dir.join("scenario.json");
    std::fs::write(&scen, serde_json::to_vec(&s).unwrap()).unwrap();
    let out = crate::common::levee()
        .args(["run", scen.to_str().unwrap(), "--out"])
        .arg(dir.join("reference"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let reference: Value =
        serde_json::from_slice(&std::fs::read(dir.join("reference/summary.json")).unwrap())
            .unwrap();

    let data = dir.join("data");
    let srv = Server::start(&data, None, 1).await;
    let c = reqwest::Client::new();
    let (_, info) = submit(&c, &srv.base, &s).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    let t = Instant::now();
    loop {
        let (_, j) = get(&c, &format!("{}/jobs/{id}", srv.base)).await;
        if j["message"].as_str().unwrap_or("").starts_with("rise") {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "{j}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    srv.shutdown().await;
    let uid = uuid::Uuid::parse_str(&id).unwrap();
    {
        let svc = Service::open(Config::new("127.0.0.1:0".parse().unwrap(), data.clone()))
            .await
            .unwrap();
        let j = svc.store.get(uid).await.unwrap().unwrap();
        assert_eq!(j.status.as_str(), "accepted", "{}", j.message);
        assert_eq!(j.attempt, 1);
        assert!(svc.job_dir(uid).join("checkpoints/latest.ckpt").is_file());
    }
    let srv = Server::start(&data, None, 1).await;
    wait_status(&c, &srv.base, &id, "successful", Duration::from_secs(60)).await;
    let (_, res) = get(&c, &format!("{}/jobs/{id}/results", srv.base)).await;
    assert_eq!(
        res["summary"]["final_state_hash"], reference["final_state_hash"],
        "resumed bitwise"
    );
    assert_eq!(res["summary"]["dem_steps"], reference["dem_steps"]);
    let j = srv.svc.store.get(uid).await.unwrap().unwrap();
    assert_eq!(j.attempt, 2);
    srv.shutdown().await;
}

/// The service's jobs keep their prepared deposits in `DATA_DIR/deposits`: of two jobs of the
/// tiny levee, the second starts from the first's deposit and ends bitwise equal; a third with
/// a faster rise starts from it too; with `deposits` off a job keeps none.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_start_from_the_deposits_of_earlier_jobs() {
    let dir = scratch("deposits");
    let srv = Server::start(&dir, None, 1).await;
    let c = reqwest::Client::new();
    let mut summaries = Vec::new();
    let mut fast = tiny();
    fast["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(2000);
    for s in [tiny(), tiny(), fast] {
        let (_, info) = submit(&c, &srv.base, &s).await;
        let id = info["jobID"].as_str().unwrap().to_string();
        wait_status(&c, &srv.base, &id, "successful", Duration::from_secs(60)).await;
        let (_, res) = get(&c, &format!("{}/jobs/{id}/results", srv.base)).await;
        summaries.push(res["summary"].clone());
    }
    let key = summaries[0]["deposit"]["key"].as_str().unwrap().to_string();
    assert!(dir.join("deposits").join(format!("{key}.ckpt")).is_file());
    assert_eq!(summaries[0]["deposit"]["reused"], false);
    for s in &summaries[1..] {
        assert_eq!(s["deposit"]["key"], key.as_str());
        assert_eq!(s["deposit"]["reused"], true);
    }
    assert_eq!(
        summaries[1]["final_state_hash"],
        summaries[0]["final_state_hash"]
    );
    assert_ne!(
        summaries[2]["final_state_hash"],
        summaries[0]["final_state_hash"]
    );
    srv.shutdown().await;

    let off = scratch("deposits-off");
    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), off.clone());
    cfg.deposits = None;
    let srv = Server::with(cfg).await;
    let (_, info) = submit(&c, &srv.base, &tiny()).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    wait_status(&c, &srv.base, &id, "successful", Duration::from_secs(60)).await;
    let (_, res) = get(&c, &format!("{}/jobs/{id}/results", srv.base)).await;
    assert!(res["summary"]["deposit"].is_null(), "{}", res["summary"]);
    assert!(!off.join("deposits").exists());
    srv.shutdown().await;
}

/// SIGKILL of the server process loses nothing: after a restart the queued jobs are still
/// queued and run, and the job that was running is requeued when its lease expires and
/// finishes.
#[test]
fn sigkill_and_restart_lose_no_job() {
    let dir = scratch("sigkill");
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let base = format!("http://127.0.0.1:{port}");
    let start = || {
        let child = crate::common::levee()
            .args([
                "serve",
                "--bind",
                &format!("127.0.0.1:{port}"),
                "--lease-s",
                "2",
            ])
            .arg("--data-dir")
            .arg(&dir)
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        crate::common::KillOnDrop(child)
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let c = reqwest::Client::new();
    let ready = |c: &reqwest::Client| {
        let t = Instant::now();
        rt.block_on(async {
            while c.get(format!("{base}/healthz")).send().await.is_err() {
                assert!(t.elapsed() < Duration::from_secs(20), "the server starts");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        })
    };
    let mut child = start();
    ready(&c);
    let mut s = tiny();
    s["water_levels"]["upstream"]["rise_rate_pa_s"] = json!(200);
    let ids: Vec<String> = rt.block_on(async {
        let mut ids = Vec::new();
        for _ in 0..3 {
            let (code, info) = submit(&c, &base, &s).await;
            assert_eq!(code, 201);
            ids.push(info["jobID"].as_str().unwrap().to_string());
        }
        wait_status(&c, &base, &ids[0], "running", Duration::from_secs(20)).await;
        tokio::time::sleep(Duration::from_millis(700)).await;
        ids
    });
    child.kill().unwrap();
    child.wait().unwrap();
    let child = start();
    ready(&c);
    rt.block_on(async {
        let (_, j) = get(&c, &format!("{base}/jobs/{}", ids[2])).await;
        assert!(
            ["accepted", "running"].contains(&j["status"].as_str().unwrap()),
            "{j}"
        );
        for id in &ids {
            let j = wait_status(&c, &base, id, "successful", Duration::from_secs(120)).await;
            assert_eq!(j["progress"], 100);
        }
    });
    drop(child);
}

/// `/jobs/{id}/foxglove` speaks the Foxglove WebSocket protocol: the subprotocol is
/// negotiated, `serverInfo` and `advertise` name the trajectory's channels with their schemas,
/// and a subscriber gets binary message frames (opcode 1, its subscription id, the prototype
/// log time) of every probe sample (JSON), particle frames, and the structure's pose, box and
/// the fluid's section (protobuf, decoded here), the earlier ones first; the job having ended,
/// the server then closes the socket with the final status as the reason.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_websocket_protocol() {
    use tokio_tungstenite::tungstenite::Message as M;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let dir = scratch("foxglove");
    let srv = Server::start(&dir, None, 1).await;
    let c = reqwest::Client::new();
    let (_, info) = submit(&c, &srv.base, &tiny()).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    wait_status(&c, &srv.base, &id, "successful", Duration::from_secs(60)).await;
    let url = format!(
        "{}/jobs/{id}/foxglove",
        srv.base.replace("http://", "ws://")
    );
    let mut req = url.into_client_request().unwrap();
    req.headers_mut().insert(
        "sec-websocket-protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let (mut ws, resp) = tokio_tungstenite::connect_async(req).await.unwrap();
    assert_eq!(
        resp.headers()["sec-websocket-protocol"],
        "foxglove.websocket.v1"
    );
    let mut texts = Vec::new();
    while texts.len() < 2 {
        match ws.next().await.unwrap().unwrap() {
            M::Text(t) => texts.push(serde_json::from_str::<Value>(&t).unwrap()),
            other => panic!("expected text, got {other:?}"),
        }
    }
    assert_eq!(texts[0]["op"], "serverInfo");
    let adv = texts[1].clone();
    assert_eq!(adv["op"], "advertise");
    let chans = adv["channels"].as_array().unwrap();
    let by_topic = |t: &str| chans.iter().find(|c| c["topic"] == t).unwrap().clone();
    assert_eq!(by_topic("/particles")["schemaName"], "foxglove.PointCloud");
    assert_eq!(by_topic("/probes")["encoding"], "json");
    assert_eq!(by_topic("/tf")["schemaName"], "foxglove.FrameTransform");
    assert_eq!(by_topic("/structure")["schemaName"], "foxglove.SceneUpdate");
    assert_eq!(by_topic("/fluid")["schemaName"], "foxglove.Grid");
    let sub = json!({ "op": "subscribe", "subscriptions": [
        { "id": 7, "channelId": by_topic("/probes")["id"] },
        { "id": 9, "channelId": by_topic("/particles")["id"] },
        { "id": 11, "channelId": by_topic("/tf")["id"] },
        { "id": 12, "channelId": by_topic("/structure")["id"] },
        { "id": 13, "channelId": by_topic("/fluid")["id"] } ] });
    ws.send(M::Text(sub.to_string().into())).await.unwrap();
    let rows = {
        let p =
            levee::service::Service::open(Config::new("127.0.0.1:0".parse().unwrap(), dir.clone()))
                .await
                .unwrap()
                .job_dir(uuid::Uuid::parse_str(&id).unwrap())
                .join("probes.csv");
        std::fs::read_to_string(p).unwrap().lines().count() - 1
    };
    let (mut n_probe, mut n_particles, mut last_t) = (0, 0, 0u64);
    let (mut n_tf, mut n_box, mut n_fluid) = (0, 0, 0);
    let close = loop {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .expect("frames come, then the close")
            .unwrap()
            .unwrap();
        if let M::Close(c) = m {
            break c;
        }
        let M::Binary(b) = m else { continue };
        assert_eq!(b[0], 1, "message data opcode");
        let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
        let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
        match sub {
            7 => {
                let v: Value = serde_json::from_slice(&b[13..]).unwrap();
                assert!(v["head_m"].is_number());
                assert!(t >= last_t, "probe times in order");
                last_t = t;
                n_probe += 1;
            }
            9 => {
                // a PointCloud of 100 grains holds at least their 2,000 bytes of points
                assert!(b.len() > 13 + 2000, "{} bytes", b.len());
                n_particles += 1;
            }
            11 => {
                use foxglove::Decode;
                let tf = foxglove::messages::FrameTransform::decode(&b[13..]).unwrap();
                assert_eq!(tf.child_frame_id, "structure");
                let q = tf.rotation.unwrap();
                let norm = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
                assert!((norm - 1.0).abs() < 1e-9, "a unit quaternion: {norm}");
                n_tf += 1;
            }
            12 => {
                use foxglove::Decode;
                let s = foxglove::messages::SceneUpdate::decode(&b[13..]).unwrap();
                assert_eq!(s.entities[0].cubes.len(), 1);
                n_box += 1;
            }
            13 => {
                use foxglove::Decode;
                let g = foxglove::messages::Grid::decode(&b[13..]).unwrap();
                // the 6 × 3 section of the tiny levee's grid, four float32 fields per cell
                assert_eq!((g.column_count, g.data.len()), (6, 6 * 3 * 16));
                n_fluid += 1;
            }
            other => panic!("unknown subscription {other}"),
        }
    };
    assert_eq!(n_probe, rows);
    assert!(n_particles >= 1);
    // the job has ended: the latest pose, box and fluid section
    assert_eq!((n_tf, n_box, n_fluid), (1, 1, 1));
    let reason = close
        .expect("a close frame with a reason")
        .reason
        .to_string();
    assert!(reason.contains("successful"), "{reason}");
    srv.shutdown().await;
}

/// A slow client (a 4 KiB receive buffer, reading nothing while frames pour in) never slows
/// the publisher: 20,000 frames of 2 KB are published in well under two seconds; the client,
/// reading at last, gets `lagged` notices whose `missed` counts plus the frames it received
/// make exactly the frames published, in order, then the final status; `/metrics` counts the
/// dropped frames and the connected client.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_subscriber_gets_lagged_notices_and_never_slows_the_job() {
    use tokio_tungstenite::tungstenite::Message as M;
    const N: u64 = 20_000;
    let dir = scratch("lagged");
    // no workers: the job stays queued and the test publishes its frames itself
    let srv = Server::start(&dir, None, 0).await;
    let c = reqwest::Client::new();
    let b = srv.base.clone();
    let (_, info) = submit(&c, &b, &endless()).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    let feed = srv.svc.hub.open(uuid::Uuid::parse_str(&id).unwrap());

    let addr: std::net::SocketAddr = b.trim_start_matches("http://").parse().unwrap();
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let stream = sock.connect(addr).await.unwrap();
    let url = format!("ws://{addr}/jobs/{id}/stream");
    let (mut ws, _) = tokio_tungstenite::client_async(url, stream).await.unwrap();
    let t = Instant::now();
    while feed.subscribers() == 0 {
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "the client subscribes"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let m = text(&c, format!("{b}/metrics")).await;
    assert!(m.contains("levee_websocket_clients 1\n"), "{m}");

    use levee::run::frame::{Frame, JobStatus, StatusFrame};
    // probe frames numbered by their time, each padded to about 2 kB by a long profile
    let probe = |n: u64| {
        let mut p = levee::run::ProbeSample::new(levee::run::Stage::Rise, n as f64);
        p.uplift_profile_kpa = vec![1.234567; 250];
        Frame::Probe(p)
    };
    let t = Instant::now();
    for n in 1..=N {
        feed.publish(&probe(n));
    }
    let publish_s = t.elapsed().as_secs_f64();
    feed.close(&Frame::Status(StatusFrame {
        job_id: id.clone(),
        process_id: "levee-failure".into(),
        status: JobStatus::Successful,
        progress: 100,
        message: String::new(),
        info: serde_json::Map::new(),
    }));
    eprintln!("published {N} frames in {publish_s:.3} s with a stalled subscriber");
    assert!(
        publish_s < 2.0,
        "publishing waited for the slow client: {publish_s} s"
    );

    let (mut got, mut missed, mut last_n, mut notices) = (0u64, 0u64, 0u64, 0);
    let mut final_status = Value::Null;
    while let Some(m) = tokio::time::timeout(Duration::from_secs(30), ws.next())
        .await
        .expect("the stream ends after the final status")
    {
        let M::Text(t) = m.unwrap() else { continue };
        let v: Value = serde_json::from_str(&t).unwrap();
        match v["type"].as_str().unwrap() {
            "probe" => {
                let n = v["time_s"].as_f64().unwrap() as u64;
                assert!(n > last_n, "frames in order: {n} after {last_n}");
                last_n = n;
                got += 1;
            }
            "lagged" => {
                missed += v["missed"].as_u64().unwrap();
                notices += 1;
            }
            "status" => final_status = v,
            other => panic!("unexpected frame {other}"),
        }
    }
    eprintln!("received {got} frames, {notices} lagged notices for {missed} missed");
    assert!(
        notices >= 1 && missed > 0,
        "the slow client was told it lagged"
    );
    assert_eq!(
        got + missed,
        N,
        "received plus missed is every frame published"
    );
    assert_eq!(last_n, N, "the newest frame arrives");
    assert_eq!(final_status["status"], "successful");
    let m = text(&c, format!("{b}/metrics")).await;
    assert!(
        m.contains(&format!("levee_dropped_frames_total {missed}\n")),
        "{m}"
    );
    srv.shutdown().await;
}

/// A job whose disk is full (its probe table goes to `/dev/full`, which answers every write
/// with ENOSPC) ends `failed` with a message that names the file and the cause, keeps what it
/// wrote, and the server goes on serving: the next job succeeds.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_fails_the_job_not_the_server() {
    let dir = scratch("fulldisk");
    let c = reqwest::Client::new();
    // queue the job with no workers, point its probe table at /dev/full, then serve it
    let srv = Server::start(&dir, None, 0).await;
    let (_, info) = submit(&c, &srv.base, &tiny()).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    let job_dir = srv.svc.job_dir(uuid::Uuid::parse_str(&id).unwrap());
    std::fs::create_dir_all(&job_dir).unwrap();
    std::os::unix::fs::symlink("/dev/full", job_dir.join("probes.csv")).unwrap();
    srv.shutdown().await;

    let srv = Server::start(&dir, None, 1).await;
    let b = &srv.base;
    let j = wait_status(&c, b, &id, "failed", Duration::from_secs(60)).await;
    let msg = j["message"].as_str().unwrap();
    assert!(
        msg.contains("probes.csv") && msg.contains("No space left on device"),
        "the message names the file and the cause: {msg}"
    );
    let (code, e) = get(&c, &format!("{b}/jobs/{id}/results")).await;
    assert_eq!(code, 424, "a failed job is not a server error: {e}");
    assert!(e["type"].as_str().unwrap().ends_with("job-failed"), "{e}");
    // the server's paths stay on the server: the file is named within the job's folder
    let job_path = job_dir.display().to_string();
    assert!(!msg.contains(&job_path), "{msg}");
    assert!(!e["detail"].as_str().unwrap().contains(&job_path), "{e}");
    assert!(
        job_dir.join("trajectory.mcap.partial").exists(),
        "what the job wrote is kept"
    );
    let (code, _) = get(&c, &format!("{b}/healthz")).await;
    assert_eq!(code, 200);
    let (_, next) = submit(&c, b, &tiny()).await;
    let next = next["jobID"].as_str().unwrap();
    wait_status(&c, b, next, "successful", Duration::from_secs(60)).await;
    srv.shutdown().await;
}

/// CORS answers the configured origin's preflight and no other; an idle live stream is pinged;
/// at shutdown the stream is closed with 1001 and a reason, and the server is gone within
/// 10 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_pings_and_closing_streams_at_shutdown() {
    use tokio_tungstenite::tungstenite::Message as M;
    let dir = scratch("cors");
    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.clone());
    cfg.workers = 0;
    cfg.cors_origins = vec!["https://flood.example".into()];
    cfg.ws_ping = Duration::from_millis(200);
    let srv = Server::with(cfg).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let pre = |origin: &'static str| {
        c.request(
            reqwest::Method::OPTIONS,
            format!("{b}/processes/levee-failure/execution"),
        )
        .header("origin", origin)
        .header("access-control-request-method", "POST")
        .header("access-control-request-headers", "content-type")
        .send()
    };
    let ok = pre("https://flood.example").await.unwrap();
    assert_eq!(
        ok.headers()
            .get("access-control-allow-origin")
            .map(|v| v.to_str().unwrap()),
        Some("https://flood.example")
    );
    let other = pre("https://elsewhere.example").await.unwrap();
    assert!(other.headers().get("access-control-allow-origin").is_none());

    // a queued job (no workers): its stream stays open and idle
    let (_, info) = submit(&c, b, &endless()).await;
    let id = info["jobID"].as_str().unwrap();
    let url = format!("{}/jobs/{id}/stream", b.replace("http://", "ws://"));
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    let first = ws.next().await.unwrap().unwrap();
    assert!(matches!(first, M::Text(_)), "the status first: {first:?}");
    let t = Instant::now();
    loop {
        let m = tokio::time::timeout(Duration::from_secs(5), ws.next())
            .await
            .expect("a ping comes")
            .unwrap()
            .unwrap();
        if matches!(m, M::Ping(_)) {
            break;
        }
    }
    eprintln!("pinged after {:.2} s of silence", t.elapsed().as_secs_f64());
    let reader = tokio::spawn(async move {
        while let Some(Ok(m)) = ws.next().await {
            if let M::Close(Some(f)) = m {
                return Some((u16::from(f.code), f.reason.to_string()));
            }
        }
        None
    });
    srv.shutdown().await;
    let (code, reason) = tokio::time::timeout(Duration::from_secs(5), reader)
        .await
        .unwrap()
        .unwrap()
        .expect("a close frame");
    assert_eq!(code, 1001, "going away");
    assert!(reason.contains("shutting down"), "{reason}");
}

/// Without a shared data directory: an API node and a worker node with data
/// directories of their own share a database and an artifact store (`file://` here, the same
/// code as `s3://`). The worker uploads the finished job's files before the job reads
/// `successful`; the API node, which never saw them, serves the trajectory (with a Range
/// request), the probe table and a plot from the store, and keeps what it fetched.
/// Checkpoints stay with the worker.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn artifacts_in_object_storage_reach_an_api_node_without_the_data_directory() {
    let root = scratch("objects");
    let (objects, db_dir) = (root.join("objects"), root.join("db"));
    for d in [&objects, &db_dir] {
        std::fs::create_dir_all(d).unwrap();
    }
    let db = format!("sqlite://{}", db_dir.join("levee.sqlite").display());
    let store_url = format!("file://{}", objects.display());
    let node = |dir: PathBuf, workers: usize| {
        let mut c = Config::new("127.0.0.1:0".parse().unwrap(), dir);
        c.database = Some(db.clone());
        c.workers = workers;
        c.artifacts = Some(store_url.clone());
        c
    };
    let api = Server::with(node(root.join("api"), 0)).await;
    let worker = Server::with(node(root.join("worker"), 1)).await;
    let c = reqwest::Client::new();
    let b = &api.base;
    let (_, info) = submit(&c, b, &tiny()).await;
    let id = info["jobID"].as_str().unwrap().to_string();
    let uid = uuid::Uuid::parse_str(&id).unwrap();
    wait_status(&c, b, &id, "successful", Duration::from_secs(90)).await;
    let local = api.svc.job_dir(uid);
    assert!(
        !local.join("trajectory.mcap").exists(),
        "the API node has no copy yet"
    );
    let (code, res) = get(&c, &format!("{b}/jobs/{id}/results")).await;
    assert_eq!(code, 200, "{res}");
    let traj = res["trajectory"]["href"].as_str().unwrap();
    let bytes = c.get(traj).send().await.unwrap().bytes().await.unwrap();
    assert_eq!(&bytes[..8], b"\x89MCAP0\r\n");
    let worker_copy = std::fs::read(worker.svc.job_dir(uid).join("trajectory.mcap")).unwrap();
    assert_eq!(bytes.len(), worker_copy.len(), "the whole trajectory");
    let part = c
        .get(traj)
        .header("range", "bytes=0-7")
        .send()
        .await
        .unwrap();
    assert_eq!(part.status().as_u16(), 206);
    let csv = text(&c, format!("{b}/jobs/{id}/probes?f=csv")).await;
    let worker_csv = std::fs::read_to_string(worker.svc.job_dir(uid).join("probes.csv")).unwrap();
    assert_eq!(csv, worker_csv);
    let plot = plot_link(&res);
    let png = c.get(&plot).send().await.unwrap().bytes().await.unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(
        local.join("trajectory.mcap").is_file(),
        "kept after the fetch"
    );
    let stored = objects.join("jobs").join(&id);
    assert!(stored.join("summary.json").is_file());
    assert!(
        !stored.join("checkpoints").exists(),
        "checkpoints stay local"
    );
    api.shutdown().await;
    worker.shutdown().await;
    #[cfg(not(feature = "s3"))]
    {
        let e = levee::service::artifacts::Artifacts::open("s3://bucket/levee")
            .err()
            .expect("no S3 in this build");
        assert!(format!("{e:#}").contains("--features s3"), "{e:#}");
    }
}

/// A scenario may ask for a DEM backend (`dem.backend`): its job's status says so ("queued for
/// a gpu worker") and a worker claims, oldest first, only the jobs that ask for its own
/// backend or for none; a backend that does not exist is refused with its pointer.
async fn jobs_wait_for_a_worker_of_their_backend(database: Option<String>, tag: &str) {
    let dir = scratch(tag);
    let srv = Server::start(&dir, database, 0).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let mut ids = Vec::new();
    for asked in [Some("gpu"), Some("cpu"), None, Some("gpu")] {
        let mut s = tiny();
        if let Some(a) = asked {
            s["dem"]["backend"] = json!(a);
        }
        let (code, j) = submit(&c, b, &s).await;
        assert_eq!(code, 201, "{j}");
        match asked {
            Some(a) => {
                assert_eq!(j["backend"], a, "{j}");
                assert_eq!(j["message"], format!("queued for a {a} worker"), "{j}");
            }
            None => {
                assert!(j.get("backend").is_none(), "{j}");
                assert_eq!(j["message"], "queued", "{j}");
            }
        }
        ids.push(j["jobID"].as_str().unwrap().to_string());
    }
    let mut bad = tiny();
    bad["dem"]["backend"] = json!("tpu");
    let (code, j) = submit(&c, b, &bad).await;
    assert_eq!(code, 400, "{j}");
    assert!(
        j["problems"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p["pointer"] == "/inputs/scenario/dem/backend"),
        "{j}"
    );
    let (_, list) = get(&c, &format!("{b}/jobs")).await;
    let listed = list["jobs"].as_array().unwrap();
    assert_eq!(listed.len(), 4, "nothing more was queued: {list}");
    assert!(
        listed
            .iter()
            .any(|j| j["jobID"] == ids[0].as_str() && j["backend"] == "gpu"),
        "{list}"
    );
    let store = &srv.svc.store;
    let lease = Duration::from_secs(60);
    let claim = async |worker: &str, backend: &str| {
        store
            .claim(worker, backend, lease)
            .await
            .unwrap()
            .map(|j| j.id.to_string())
    };
    // the CPU worker passes over the older job that asks for the GPU
    assert_eq!(
        claim("cpu/0", "cpu").await.as_deref(),
        Some(ids[1].as_str())
    );
    assert_eq!(
        claim("cpu/0", "cpu").await.as_deref(),
        Some(ids[2].as_str())
    );
    assert_eq!(claim("cpu/1", "cpu").await, None, "the GPU's jobs are left");
    assert_eq!(
        claim("gpu/0", "gpu").await.as_deref(),
        Some(ids[0].as_str())
    );
    assert_eq!(
        claim("gpu/0", "gpu").await.as_deref(),
        Some(ids[3].as_str())
    );
    assert_eq!(claim("gpu/1", "gpu").await, None);
    srv.shutdown().await;
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_wait_for_a_worker_of_their_backend_on_sqlite() {
    jobs_wait_for_a_worker_of_their_backend(None, "backend-sqlite").await;
}

/// The same on the real PostgreSQL (skipped without `LEVEE_TEST_PG_URL`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_wait_for_a_worker_of_their_backend_on_postgres() {
    let Some((url, name)) = pg_database().await else {
        crate::common::skipped(
            "service::jobs_wait_for_a_worker_of_their_backend_on_postgres",
            "LEVEE_TEST_PG_URL is not set",
        );
        return;
    };
    jobs_wait_for_a_worker_of_their_backend(Some(url), "backend-pg").await;
    pg_drop(&name).await;
}

/// A worker with `--backend gpu` (lavapipe in CI): it leaves a job that asks for the CPU
/// queued and runs one that asks for the GPU on the device (its trajectory's log says the
/// stages ran there) to the end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gpu_worker_runs_the_jobs_that_ask_for_the_gpu() {
    let test = "service::a_gpu_worker_runs_the_jobs_that_ask_for_the_gpu";
    if !crate::gpu::has_adapter(test) {
        return;
    }
    let dir = scratch("gpu-worker");
    let mut cfg = Config::new("127.0.0.1:0".parse().unwrap(), dir.clone());
    cfg.workers = 1;
    cfg.backend = levee::gpu::Backend::Gpu;
    let srv = Server::with(cfg).await;
    let c = reqwest::Client::new();
    let b = &srv.base;
    let mut on_cpu = tiny();
    on_cpu["dem"]["backend"] = json!("cpu");
    let (_, cpu_job) = submit(&c, b, &on_cpu).await;
    let mut on_gpu = tiny();
    on_gpu["dem"]["backend"] = json!("gpu");
    // a shorter seepage and rise: on lavapipe each fluid step's hand-over costs a millisecond
    on_gpu["stages"]["seepage_time_s"] = json!(0.2);
    on_gpu["water_levels"]["upstream"]["max_m"] = json!(0.8);
    let (_, gpu_job) = submit(&c, b, &on_gpu).await;
    let gpu_id = gpu_job["jobID"].as_str().unwrap();
    wait_status(&c, b, gpu_id, "successful", Duration::from_secs(120)).await;
    let job_dir = srv.svc.job_dir(uuid::Uuid::parse_str(gpu_id).unwrap());
    let log = crate::gpu::log_lines(&job_dir);
    for stage in ["settle_1g", "rise"] {
        assert!(
            log.iter()
                .any(|l| l.starts_with(&format!("stage {stage}: on the GPU"))),
            "{log:?}"
        );
    }
    let (_, j) = get(
        &c,
        &format!("{b}/jobs/{}", cpu_job["jobID"].as_str().unwrap()),
    )
    .await;
    assert_eq!(j["status"], "accepted", "{j}");
    assert_eq!(j["message"], "queued for a cpu worker", "{j}");
    srv.shutdown().await;
    std::fs::remove_dir_all(&dir).ok();
}
