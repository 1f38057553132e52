//! Jobs: execution, status, the job list, dismissal, results and the job's files.

use super::*;

/// `POST /processes/{id}/execution`: runs `echo` and `levee-screening` at once (or queues
/// `echo` with `Prefer: respond-async`), and queues a `levee-failure` job. Every problem of
/// the request is reported at once, and nothing is queued then.
pub(super) async fn execute(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
    Body_(body): Body_,
) -> ApiResult<Response> {
    if id != FAILURE && id != ECHO && id != SCREENING && id != FRAGILITY {
        return Err(no_process(&id));
    }
    let key = caller_key(&svc, &headers, kq.api_key.as_deref()).await?;
    if svc.shutting_down.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "urn:levee:error:shutting-down",
            "Shutting down",
            "the server is shutting down and takes no new jobs",
        ));
    }
    let mut req = ExecuteRequest::read(&id, &body, &headers)?;
    if id == ECHO {
        return execute_echo(&svc, req, key, &headers).await;
    }
    if id == FRAGILITY {
        return execute_fragility(&svc, req, key, &headers).await;
    }
    let (scenario_doc, parsed, prism_depth) = scenario_inputs(&id, &mut req, &svc.cfg.limits);
    if !req.problems.is_empty() {
        return Err(invalid(req.problems));
    }
    if id == SCREENING {
        let s = parsed.expect("a valid scenario when there are no problems");
        return match crate::scenario::screening::screen(&s, prism_depth) {
            Ok(r) => Ok((StatusCode::OK, Json(json!({ "screening": r }))).into_response()),
            Err(reason) => Err(invalid(vec![
                json!({ "pointer": "/inputs/scenario", "reason": reason }),
            ])),
        };
    }
    queue_room(&svc, 1).await?;
    key_room(&svc, key.as_ref()).await?;
    // the job's folder first: a data directory that cannot be written fails the request with
    // nothing queued (a queued job would fail for good when its worker met it)
    let id = Uuid::now_v7();
    let dir = svc.job_dir(id);
    if let Err(e) = tokio::fs::create_dir_all(&dir).await {
        return Err(storage_unavailable(format!(
            "the job's folder cannot be made in the data directory ({e})"
        )));
    }
    let job = svc
        .store
        .create(NewJob {
            id,
            process_id: FAILURE.into(),
            inputs: json!({ "scenario": scenario_doc }).to_string(),
            api_key_id: key.map(|k| k.id),
            max_attempts: svc.cfg.max_attempts,
            done_results: None,
            backend: parsed
                .as_ref()
                .and_then(|p| p.spec.dem.backend)
                .map(|b| b.to_string()),
        })
        .await;
    let job = match job {
        Ok(j) => j,
        Err(e) => {
            let _ = tokio::fs::remove_dir_all(&dir).await;
            return Err(storage_unavailable(format!(
                "the job cannot be recorded in the database ({})",
                crate::tools::error::report(&e)
            )));
        }
    };
    let warnings = parsed
        .as_ref()
        .map_or_else(Vec::new, |s| warnings_at("/inputs/scenario", s.warnings()));
    Ok(created(&svc, &job, &headers, warnings))
}

/// A scenario's warnings ([`Scenario::warnings`]) as the response that creates its job lists
/// them, each pointer under `at`, the input that holds the scenario.
fn warnings_at(at: &str, warnings: Vec<crate::scenario::Problem>) -> Vec<Value> {
    warnings
        .into_iter()
        .map(|w| json!({ "pointer": format!("{at}{}", w.pointer), "reason": w.reason }))
        .collect()
}

/// `levee-fragility`: validates the ensemble document (every problem at once, nothing
/// queued), then creates the parent job and its members (ordinary `levee-failure` jobs) in
/// one transaction, with a folder each and the parent's `members.json`.
async fn execute_fragility(
    svc: &Arc<Service>,
    mut req: ExecuteRequest,
    key: Option<crate::service::store::ApiKey>,
    headers: &HeaderMap,
) -> ApiResult<Response> {
    for k in req.inputs.keys() {
        if k != "ensemble" {
            req.problems.push(json!({ "pointer": format!("/inputs/{}", crate::scenario::pointer_escape(k)), "reason": "unknown input; levee-fragility takes `ensemble`" }));
        }
    }
    let doc = match req.inputs.get("ensemble") {
        Some(Value::Object(m)) if m.contains_key("value") && m.len() <= 2 => {
            Some(m["value"].clone())
        }
        Some(v) => Some(v.clone()),
        None => {
            if req.inputs_given {
                req.problems.push(json!({ "pointer": "/inputs/ensemble", "reason": "missing: the ensemble document (a scenario with an `ensemble` object)" }));
            }
            None
        }
    };
    let limits = crate::scenario::ensemble::EnsembleLimits {
        max_members: svc.cfg.max_ensemble_members,
    };
    let ensemble = doc.as_ref().and_then(|d| {
        let bytes = serde_json::to_vec(d).expect("a JSON value always serialises");
        match crate::scenario::ensemble::Ensemble::parse(&bytes, &svc.cfg.limits, &limits) {
            Ok(e) => Some(e),
            Err(inv) => {
                for p in inv.0 {
                    req.problems.push(json!({ "pointer": format!("/inputs/ensemble{}", p.pointer), "reason": p.reason }));
                }
                None
            }
        }
    });
    if !req.problems.is_empty() {
        return Err(invalid(req.problems));
    }
    let (Some(doc), Some(ensemble)) = (doc, ensemble) else {
        return Err(invalid(vec![
            json!({ "pointer": "/inputs/ensemble", "reason": "missing" }),
        ]));
    };
    let n = ensemble.members.len();
    queue_room(svc, n).await?;
    key_room(svc, key.as_ref()).await?;
    if let Some(k) = &key {
        let members = svc.store.active_members(&k.id).await?;
        let max = svc.cfg.max_ensemble_members as i64;
        if members + n as i64 > max {
            return Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "urn:levee:error:too-many-members",
                "Too many ensemble members",
                format!(
                    "the key {:?} has {members} ensemble members queued or running and this \
                     ensemble adds {n}: more than the {max} a key may have \
                     (levee serve --max-ensemble-members)",
                    k.name
                ),
            ));
        }
    }
    let parent_id = Uuid::now_v7();
    let ids: Vec<Uuid> = (0..n).map(|_| Uuid::now_v7()).collect();
    let list = crate::run::ensemble::MembersFile {
        ensemble: ensemble.name.clone(),
        members: ensemble
            .members
            .iter()
            .zip(&ids)
            .map(|(m, id)| crate::run::ensemble::MemberEntry {
                index: m.index,
                seed: m.seed,
                folder: id.to_string(),
                drawn: m.drawn.clone(),
            })
            .collect(),
    };
    let dirs: Vec<std::path::PathBuf> = std::iter::once(parent_id)
        .chain(ids.iter().copied())
        .map(|id| svc.job_dir(id))
        .collect();
    let made = async {
        for d in &dirs {
            tokio::fs::create_dir_all(d).await?;
        }
        let bytes = serde_json::to_vec_pretty(&list).expect("the list serialises");
        tokio::fs::write(dirs[0].join("members.json"), bytes).await
    }
    .await;
    let remove_all = || async {
        for d in &dirs {
            let _ = tokio::fs::remove_dir_all(d).await;
        }
    };
    if let Err(e) = made {
        remove_all().await;
        return Err(storage_unavailable(format!(
            "the ensemble's folders cannot be made in the data directory ({e})"
        )));
    }
    let key_id = key.map(|k| k.id);
    let parent = NewJob {
        id: parent_id,
        process_id: FRAGILITY.into(),
        inputs: json!({ "ensemble": doc }).to_string(),
        api_key_id: key_id.clone(),
        max_attempts: 1,
        done_results: None,
        backend: None,
    };
    let members = ensemble
        .members
        .iter()
        .zip(&ids)
        .map(|(m, id)| NewJob {
            id: *id,
            process_id: FAILURE.into(),
            inputs: json!({ "scenario": m.document }).to_string(),
            api_key_id: key_id.clone(),
            max_attempts: svc.cfg.max_attempts,
            done_results: None,
            backend: m.scenario.spec.dem.backend.map(|b| b.to_string()),
        })
        .collect();
    match svc.store.create_ensemble(parent, members).await {
        Ok(job) => {
            // the members differ in their seeds (and drawn values) only: the first speaks
            // for them, as `levee validate` does
            let warnings = ensemble.members.first().map_or_else(Vec::new, |m| {
                warnings_at("/inputs/ensemble", m.scenario.warnings())
            });
            Ok(created(svc, &job, headers, warnings))
        }
        Err(e) => {
            remove_all().await;
            Err(storage_unavailable(format!(
                "the ensemble cannot be recorded in the database ({})",
                crate::tools::error::report(&e)
            )))
        }
    }
}

/// 503 for a submission the server cannot store: nothing was queued.
fn storage_unavailable(cause: String) -> ApiError {
    eprintln!("levee: a submission was refused: {cause}");
    ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        "urn:levee:error:storage-unavailable",
        "Storage unavailable",
        format!("{cause}; nothing was queued: try again once the server's storage is back"),
    )
    .retry_after(QUEUE_FULL_RETRY_S)
}

/// Seconds a client is told to wait when the queue is full.
const QUEUE_FULL_RETRY_S: u64 = 30;

/// Refuses `adding` new jobs (429 with `Retry-After`) when the queue would hold more than the
/// server's most.
async fn queue_room(svc: &Service, adding: usize) -> ApiResult<()> {
    let Some(max) = svc.cfg.max_queued else {
        return Ok(());
    };
    let queued = svc
        .store
        .counts()
        .await?
        .into_iter()
        .find(|c| c.0 == Status::Accepted)
        .map_or(0, |c| c.1);
    if queued + adding as i64 > max as i64 {
        let what = if adding == 1 {
            format!("{queued} jobs are waiting, this server's limit")
        } else {
            format!(
                "{queued} jobs are waiting and the ensemble adds {adding}: more than this server's limit of {max}"
            )
        };
        return Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "urn:levee:error:queue-full",
            "Queue full",
            format!("{what} (levee serve --max-queued); try again later"),
        )
        .retry_after(QUEUE_FULL_RETRY_S));
    }
    Ok(())
}

/// Refuses a new job (429) of a key that has its most queued or running.
async fn key_room(svc: &Service, key: Option<&crate::service::store::ApiKey>) -> ApiResult<()> {
    if let Some(k) = key {
        let active = svc.store.active_jobs(&k.id).await?;
        if active >= k.max_concurrent_jobs {
            return Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "urn:levee:error:too-many-jobs",
                "Too many jobs",
                format!(
                    "the key {:?} has {active} queued or running jobs, its limit",
                    k.name
                ),
            ));
        }
    }
    Ok(())
}

/// An execute request's envelope: its inputs, whether it asks to run asynchronously, and the
/// problems found so far.
pub(super) struct ExecuteRequest {
    inputs: serde_json::Map<String, Value>,
    /// Whether the request had an `inputs` object.
    inputs_given: bool,
    prefer_async: bool,
    problems: Vec<Value>,
}

impl ExecuteRequest {
    /// Reads the body and the `Prefer` header of an execute request to process `id`.
    fn read(id: &str, body: &[u8], headers: &HeaderMap) -> ApiResult<Self> {
        let doc: Value = serde_json::from_slice(body)
            .map_err(|e| ApiError::bad(format!("the request body is not valid JSON: {e}")))?;
        let Value::Object(req) = &doc else {
            return Err(ApiError::bad(
                "the request body must be a JSON object with `inputs`",
            ));
        };
        let mut problems = Vec::new();
        for k in req.keys() {
            if !["inputs", "outputs", "response", "subscriber"].contains(&k.as_str()) {
                problems.push(json!({ "pointer": format!("/{}", crate::scenario::pointer_escape(k)), "reason": "unknown field; an execute request has inputs, outputs, response and subscriber" }));
            }
        }
        if let Some(r) = req.get("response")
            && r != "document"
            && r != "raw"
        {
            problems.push(
                json!({ "pointer": "/response", "reason": "must be \"document\" or \"raw\"" }),
            );
        }
        let inputs = match req.get("inputs") {
            Some(Value::Object(m)) => m.clone(),
            Some(_) => {
                problems.push(json!({ "pointer": "/inputs", "reason": "must be an object" }));
                serde_json::Map::new()
            }
            None if id == ECHO => serde_json::Map::new(),
            None => {
                let give = if id == FRAGILITY {
                    "ensemble"
                } else {
                    "scenario"
                };
                problems.push(
                    json!({ "pointer": "/inputs", "reason": format!("missing; give inputs.{give}") }),
                );
                serde_json::Map::new()
            }
        };
        let prefer_async = headers
            .get_all("prefer")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .any(|v| v.contains("respond-async"));
        Ok(ExecuteRequest {
            inputs,
            inputs_given: req.get("inputs").is_some_and(|v| v.is_object()),
            prefer_async,
            problems,
        })
    }
}

/// The `echo` process: its inputs back as outputs, at once or as a finished job.
async fn execute_echo(
    svc: &Service,
    mut req: ExecuteRequest,
    key: Option<crate::service::store::ApiKey>,
    headers: &HeaderMap,
) -> ApiResult<Response> {
    let names: Vec<&str> = echo_io().iter().map(|x| x.0).collect();
    for k in req.inputs.keys() {
        if !names.contains(&k.as_str()) {
            req.problems.push(json!({ "pointer": format!("/inputs/{}", crate::scenario::pointer_escape(k)), "reason": format!("unknown input; echo takes {}", names.join(", ")) }));
        }
    }
    if !req.problems.is_empty() {
        return Err(invalid(req.problems));
    }
    let outputs = Value::Object(
        req.inputs
            .iter()
            .map(|(k, v)| {
                let v = v.get("value").cloned().unwrap_or_else(|| v.clone());
                (k.clone(), v)
            })
            .collect(),
    );
    if !req.prefer_async {
        return Ok((StatusCode::OK, Json(outputs)).into_response());
    }
    queue_room(svc, 1).await?;
    let job = svc
        .store
        .create(NewJob {
            id: Uuid::now_v7(),
            process_id: ECHO.into(),
            inputs: Value::Object(req.inputs).to_string(),
            api_key_id: key.map(|k| k.id),
            max_attempts: 1,
            done_results: Some(outputs.to_string()),
            backend: None,
        })
        .await?;
    Ok(created(svc, &job, headers, Vec::new()))
}

/// The inputs of `levee-failure` and `levee-screening`: the scenario document as given, the
/// scenario parsed, and the screening's prism depth; their problems go into `req`.
fn scenario_inputs(
    id: &str,
    req: &mut ExecuteRequest,
    limits: &Limits,
) -> (Option<Value>, Option<Scenario>, Option<f64>) {
    let (inputs, problems) = (&req.inputs, &mut req.problems);
    for k in inputs.keys() {
        if k == "prism_depth_m" && id == SCREENING {
            continue;
        }
        if k != "scenario" {
            let takes = if id == SCREENING {
                "levee-screening takes `scenario` and `prism_depth_m`"
            } else {
                "levee-failure takes `scenario`"
            };
            problems.push(json!({ "pointer": format!("/inputs/{}", crate::scenario::pointer_escape(k)), "reason": format!("unknown input; {takes}") }));
        }
    }
    let prism_depth = match inputs.get("prism_depth_m") {
        None => None,
        Some(v) => match v.get("value").unwrap_or(v).as_f64() {
            Some(d) if d > 0.0 && d.is_finite() => Some(d),
            _ => {
                problems.push(json!({ "pointer": "/inputs/prism_depth_m", "reason": "must be a positive number of metres" }));
                None
            }
        },
    };
    let scenario = match inputs.get("scenario") {
        // a qualified value ({"value": …}) or the document itself
        Some(Value::Object(m)) if m.contains_key("value") && m.len() <= 2 => {
            Some(m["value"].clone())
        }
        Some(v) => Some(v.clone()),
        None => {
            if req.inputs_given {
                problems.push(json!({ "pointer": "/inputs/scenario", "reason": "missing: the scenario document" }));
            }
            None
        }
    };
    let Some(sv) = scenario else {
        return (None, None, prism_depth);
    };
    let bytes = serde_json::to_vec(&sv).expect("a JSON value always serialises");
    match Scenario::parse(&bytes, limits) {
        Ok(s) => (Some(sv), Some(s), prism_depth),
        Err(inv) => {
            for p in inv.0 {
                problems.push(json!({ "pointer": format!("/inputs/scenario{}", p.pointer), "reason": p.reason }));
            }
            (None, None, prism_depth)
        }
    }
}

/// The 201 answer to a new job: its statusInfo, with `warnings` (pointer and reason, as a
/// 400's problems) where its scenario is valid but outside the range in which the model is
/// meant to work.
pub(super) fn created(
    svc: &Service,
    job: &Job,
    headers: &HeaderMap,
    warnings: Vec<Value>,
) -> Response {
    let b = base(svc, headers);
    let mut info = status_info(job, &b);
    if !warnings.is_empty() {
        info["warnings"] = Value::Array(warnings);
    }
    let mut r = (StatusCode::CREATED, Json(info)).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("{b}/jobs/{}", job.id)) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    r
}

pub(super) fn rfc3339(ms: i64) -> Value {
    jiff::Timestamp::from_millisecond(ms).map_or(Value::Null, |t| Value::String(t.to_string()))
}

/// The statusInfo of a job.
pub fn status_info(j: &Job, b: &str) -> Value {
    let mut links = vec![
        link(
            format!("{b}/jobs/{}", j.id),
            "self",
            "application/json",
            "this job",
        ),
        link(
            format!("{b}/jobs/{}/stream", j.id),
            "monitor",
            "application/json",
            "live stream (WebSocket)",
        ),
    ];
    if j.status == Status::Successful {
        links.push(link(
            format!("{b}/jobs/{}/results", j.id),
            &format!("{REL}results"),
            "application/json",
            "results",
        ));
    }
    let mut v = json!({
        "processID": j.process_id,
        "type": "process",
        "jobID": j.id.to_string(),
        "status": j.status.as_str(),
        "message": match (&j.error, j.status) { (Some(e), Status::Failed) => e.clone(), _ => j.message.clone() },
        "progress": j.progress.clamp(0, 100),
        "created": rfc3339(j.created_ms),
        "updated": rfc3339(j.updated_ms),
        "links": links,
    });
    if let Some(s) = j.started_ms {
        v["started"] = rfc3339(s);
    }
    if let Some(f) = j.finished_ms {
        v["finished"] = rfc3339(f);
    }
    if let Some(b) = &j.backend {
        v["backend"] = json!(b);
    }
    v
}

pub(super) fn parse_id(id: &str) -> ApiResult<Uuid> {
    Uuid::parse_str(id).map_err(|_| ApiError::no_job(id))
}

pub(super) async fn load(svc: &Service, id: &str) -> ApiResult<Job> {
    let uid = parse_id(id)?;
    svc.store
        .get(uid)
        .await?
        .ok_or_else(|| ApiError::no_job(id))
}

pub(super) async fn job(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let j = readable(&svc, &headers, kq.api_key.as_deref(), &id).await?;
    Ok(Json(status_info(&j, &base(&svc, &headers))))
}

#[derive(serde::Deserialize)]
pub(super) struct ListQuery {
    #[serde(rename = "processID")]
    pub(super) process_id: Option<String>,
    #[serde(rename = "type")]
    pub(super) kind: Option<String>,
    pub(super) limit: Option<String>,
    pub(super) offset: Option<String>,
    pub(super) members: Option<String>,
}

pub(super) async fn jobs(
    State((svc, _)): State<AppState>,
    Query(q): Query<ListQuery>,
    Query(kq): Query<KeyQuery>,
    axum::extract::RawQuery(raw): axum::extract::RawQuery,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    // with reads by owner, a key lists its own jobs (an admin key all of them)
    let owner = if reads_by_owner(&svc) {
        caller_key(&svc, &headers, kq.api_key.as_deref())
            .await?
            .filter(|k| !k.admin)
            .map(|k| k.id)
    } else {
        None
    };
    let mut problems = Vec::new();
    // `status` repeated (OGC's array, exploded) or comma-separated; empty items name nothing
    let mut statuses = Vec::new();
    let given: Vec<String> = url::form_urlencoded::parse(raw.as_deref().unwrap_or("").as_bytes())
        .filter(|(k, _)| k == "status")
        .map(|(_, v)| v.into_owned())
        .collect();
    for s in given.iter().flat_map(|s| s.split(',')).map(str::trim) {
        if s.is_empty() {
            continue;
        }
        match Status::parse(s) {
            Some(x) if !statuses.contains(&x) => statuses.push(x),
            Some(_) => {}
            None => problems.push(json!({ "pointer": "status", "reason": format!("{:?} is not a status (accepted, running, successful, failed, dismissed)", s.chars().take(40).collect::<String>()) })),
        }
    }
    if let Some(t) = &q.kind
        && t != "process"
    {
        problems.push(json!({ "pointer": "type", "reason": "only \"process\" jobs exist" }));
    }
    let num = |v: &Option<String>,
               name: &str,
               lo: i64,
               hi: i64,
               def: i64,
               problems: &mut Vec<Value>|
     -> i64 {
        match v {
            None => def,
            Some(s) => match s.parse::<i64>() {
                Ok(n) if (lo..=hi).contains(&n) => n,
                _ => {
                    problems.push(json!({ "pointer": name, "reason": format!("must be an integer from {lo} to {hi}") }));
                    def
                }
            },
        }
    };
    let without_members = match q.members.as_deref() {
        None | Some("true") => false,
        Some("false") => true,
        Some(_) => {
            problems.push(json!({ "pointer": "members", "reason": "must be true or false (false leaves out the members of ensembles)" }));
            false
        }
    };
    let limit = num(&q.limit, "limit", 1, 1000, 10, &mut problems);
    let offset = num(&q.offset, "offset", 0, i64::MAX, 0, &mut problems);
    if !problems.is_empty() {
        return Err(invalid(problems));
    }
    let (list, total) = svc
        .store
        .list(&JobFilter {
            statuses: statuses.clone(),
            process_id: q.process_id.clone(),
            limit,
            offset,
            owner,
            without_members,
        })
        .await?;
    let b = base(&svc, &headers);
    let mut qs = String::new();
    if !statuses.is_empty() {
        let names: Vec<&str> = statuses.iter().map(|s| s.as_str()).collect();
        qs.push_str(&format!("&status={}", names.join(",")));
    }
    if let Some(p) = &q.process_id {
        let p: String = url::form_urlencoded::byte_serialize(p.as_bytes()).collect();
        qs.push_str(&format!("&processID={p}"));
    }
    if without_members {
        qs.push_str("&members=false");
    }
    let mut links = vec![link(
        format!("{b}/jobs?limit={limit}&offset={offset}{qs}"),
        "self",
        "application/json",
        "this page",
    )];
    // an offset near the largest integer has no next page (and no sum that wraps)
    if let Some(next) = offset.checked_add(limit).filter(|&n| n < total) {
        links.push(link(
            format!("{b}/jobs?limit={limit}&offset={next}{qs}"),
            "next",
            "application/json",
            "next page",
        ));
    }
    if offset > 0 {
        links.push(link(
            format!(
                "{b}/jobs?limit={limit}&offset={}{qs}",
                (offset - limit).max(0)
            ),
            "prev",
            "application/json",
            "previous page",
        ));
    }
    Ok(Json(json!({
        "jobs": list.iter().map(|j| status_info(j, &b)).collect::<Vec<_>>(),
        "numberMatched": total,
        "links": links,
    })))
}

pub(super) async fn dismiss(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let key = caller_key(&svc, &headers, kq.api_key.as_deref()).await?;
    let uid = parse_id(&id)?;
    let before = svc
        .store
        .get(uid)
        .await?
        .ok_or_else(|| ApiError::no_job(&id))?;
    if !may_read(&svc, key.as_ref(), &before) {
        return Err(ApiError::no_job(&id));
    }
    if !may_dismiss(&svc, key.as_ref(), &before) {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "urn:levee:error:forbidden",
            "Not your job",
            match key {
                Some(_) => {
                    "the job belongs to another API key; only that key or an admin key may dismiss it"
                }
                None => {
                    "the job was submitted with an API key; only that key or an admin key may dismiss it"
                }
            },
        ));
    }
    // an ensemble's members go with it
    if before.process_id == FRAGILITY {
        for m in svc.store.members(uid).await? {
            dismiss_one(&svc, &m).await?;
        }
    }
    let j = match dismiss_one(&svc, &before).await? {
        Some(j) => j,
        // a finished job was removed: its last status, dismissed
        None if before.status.is_final() => {
            let mut j = before.clone();
            j.status = Status::Dismissed;
            j.message = "dismissed".into();
            j
        }
        None => return Err(ApiError::no_job(&id)),
    };
    Ok(Json(status_info(&j, &base(&svc, &headers))))
}

/// Dismisses one job: a finished one is removed with its files and results (the standard's
/// dismiss: its id answers 404 from then on, and `None` comes back); a queued or running one
/// stays, dismissed, and a running one here is asked to stop (one on another node sees the
/// dismissal at its next heartbeat).
async fn dismiss_one(svc: &Service, before: &Job) -> ApiResult<Option<Job>> {
    let uid = before.id;
    if before.status.is_final() {
        svc.store.forget(uid).await?;
        let _ = std::fs::remove_dir_all(svc.job_dir(uid));
        return Ok(None);
    }
    let Some(j) = svc.store.dismiss(uid).await? else {
        return Ok(None);
    };
    if let Some(rj) = svc
        .running
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&uid)
    {
        rj.request_stop(StopReason::Dismissed);
    }
    if let Some(f) = svc.hub.get(uid)
        && before.status == Status::Accepted
    {
        f.close(&crate::service::worker::status_frame(
            &j,
            Status::Dismissed,
            j.progress,
            "dismissed",
        ));
    }
    Ok(Some(j))
}

#[derive(serde::Deserialize)]
pub(super) struct FragilityQuery {
    /// `json` (default) or `csv`.
    f: Option<String>,
    /// `pi-xml`, `pi-json` or `csv-long`: the curves as time series along the rise.
    format: Option<String>,
    /// The time the rise starts at in those (RFC 3339).
    t0: Option<String>,
}

/// An ensemble's fragility: `fragility.json` with each member's job as it is now (`job`:
/// status, progress), with `?f=csv` `fragility.csv`, or with `?format=pi-xml|pi-json|csv-long`
/// (and `t0`) the curves as Delft-FEWS series along the rise. The curves are those of the
/// members that had ended when it was last made (again each time another member ends, and
/// once all have).
pub(super) async fn fragility_file(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<FragilityQuery>,
    req: Request,
) -> ApiResult<Response> {
    let (name, ty) = match q.f.as_deref() {
        None | Some("json") => ("fragility.json", "application/json"),
        Some("csv") => ("fragility.csv", "text/csv"),
        Some(other) => {
            return Err(invalid(vec![json!({
                "pointer": "f",
                "reason": format!("{:?} is not a format of the fragility: json or csv", other.chars().take(40).collect::<String>()),
            })]));
        }
    };
    let export = match q.format.as_deref() {
        None => None,
        Some(f) => Some(crate::tools::export::Format::parse(f).ok_or_else(|| {
            invalid(vec![json!({
                "pointer": "format",
                "reason": format!("{:?}: the exports of the fragility are pi-xml, pi-json and csv-long", f.chars().take(40).collect::<String>()),
            })])
        })?),
    };
    let t0 = match q.t0.as_deref() {
        Some(t) => crate::tools::export::parse_t0(t)
            .map_err(|e| invalid(vec![json!({ "pointer": "t0", "reason": format!("{e:#}") })]))?,
        None => jiff::Timestamp::UNIX_EPOCH,
    };
    let who = asker(&req);
    if let Some(fmt) = export {
        let p = job_file(&svc, &who, &id, "fragility.json").await?;
        let bytes = tokio::fs::read(&p)
            .await
            .map_err(|e| ApiError::internal_msg(format!("reading {}: {e}", p.display())))?;
        let f: crate::tools::fragility::Fragility = serde_json::from_slice(&bytes)?;
        let body = crate::tools::fragility::export(&f, fmt, t0)
            .map_err(|e| invalid(vec![json!({ "pointer": "t0", "reason": format!("{e}") })]))?;
        return Ok(([(header::CONTENT_TYPE, fmt.media_type())], body).into_response());
    }
    let p = job_file(&svc, &who, &id, name).await?;
    if name == "fragility.csv" {
        return serve_file(p, ty, req).await;
    }
    // the curves as made last, with each member's job as it is now
    let bytes = tokio::fs::read(&p)
        .await
        .map_err(|e| ApiError::internal_msg(format!("reading {}: {e}", p.display())))?;
    let mut doc: Value = serde_json::from_slice(&bytes)?;
    let jobs = svc.store.members(parse_id(&id)?).await?;
    if let Some(Value::Array(members)) = doc.get_mut("members") {
        for (m, j) in members.iter_mut().zip(&jobs) {
            m["job"] = json!({
                "jobID": j.id.to_string(),
                "status": j.status.as_str(),
                "progress": j.progress.clamp(0, 100),
                "message": j.message,
            });
        }
    }
    Ok(Json(doc).into_response())
}

pub(super) async fn results(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let j = readable(&svc, &headers, kq.api_key.as_deref(), &id).await?;
    match j.status {
        Status::Successful => {
            let mut doc: Value = serde_json::from_str(j.results.as_deref().unwrap_or("{}"))?;
            let b = base(&svc, &headers);
            if let Value::Object(m) = &mut doc {
                // the links of the document's entries and of its lists' (an ensemble's members)
                for v in m.values_mut() {
                    let items: Vec<&mut Value> = match v {
                        Value::Array(a) => a.iter_mut().collect(),
                        v => vec![v],
                    };
                    for v in items {
                        if let Some(h) = v.get("href").and_then(|h| h.as_str())
                            && h.starts_with('/')
                        {
                            v["href"] = Value::String(format!("{b}{h}"));
                        }
                    }
                }
            }
            Ok(Json(doc))
        }
        // the job's failure is not the server's: 424 Failed Dependency, with the cause
        Status::Failed => Err(ApiError::new(
            StatusCode::FAILED_DEPENDENCY,
            "urn:levee:error:job-failed",
            "The job failed",
            j.error.unwrap_or_else(|| "the job failed".into()),
        )),
        Status::Dismissed => Err(ApiError::new(
            StatusCode::GONE,
            "urn:levee:error:job-dismissed",
            "The job was dismissed",
            "a dismissed job has no results",
        )),
        _ => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "result-not-ready",
            "Results not ready",
            format!(
                "the job is {}; results come when it is successful",
                j.status.as_str()
            ),
        )),
    }
}

/// The headers and the `api_key` query parameter of a request: who asks.
pub(super) fn asker(req: &Request) -> (HeaderMap, Option<String>) {
    let key = req.uri().query().and_then(|q| {
        url::form_urlencoded::parse(q.as_bytes())
            .find(|(k, _)| k == "api_key")
            .map(|(_, v)| v.into_owned())
    });
    (req.headers().clone(), key)
}

/// The path of file `name` of job `id`, if the caller may read the job (fetched from object
/// storage when the data directory does not have it).
pub(super) async fn job_file(
    svc: &Service,
    (headers, key): &(HeaderMap, Option<String>),
    id: &str,
    name: &str,
) -> ApiResult<std::path::PathBuf> {
    let j = readable(svc, headers, key.as_deref(), id).await?;
    let p = svc.job_dir(j.id).join(name);
    if p.is_file() {
        Ok(p)
    } else if let Some(a) = &svc.artifacts
        && j.status.is_final()
        && a.fetch(j.id, name, &p).await?
    {
        Ok(p)
    } else {
        Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "urn:levee:error:not-found",
            "Not found",
            format!("job {id} has no {name} (yet)"),
        ))
    }
}

pub(super) async fn serve_file(
    path: std::path::PathBuf,
    ty: &'static str,
    req: Request,
) -> ApiResult<Response> {
    use tower::ServiceExt;
    let r = tower_http::services::ServeFile::new_with_mime(
        path,
        &ty.parse()
            .map_err(|_| ApiError::internal_msg("media type"))?,
    )
    .oneshot(req)
    .await
    .map_err(|e| ApiError::internal_msg(format!("serving a file: {e}")))?;
    Ok(r.map(Body::new))
}

pub(super) async fn trajectory(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    req: Request,
) -> ApiResult<Response> {
    let who = asker(&req);
    let p = match job_file(&svc, &who, &id, "trajectory.mcap").await {
        Ok(p) => p,
        // a running job's file so far
        Err(_) => job_file(&svc, &who, &id, "trajectory.mcap.partial").await?,
    };
    serve_file(p, "application/x-mcap", req).await
}

#[derive(serde::Deserialize)]
pub(super) struct PlotQuery {
    /// `head_difference` (default) or `time`.
    x: Option<String>,
}

/// A job's figure: a probe figure (`STEM.svg` of [`PROBE_FIGURES`]) of a running job, or
/// against time, is drawn now from its probe table so far, with the failure criteria of its
/// scenario; the rest are the files `levee plot` wrote when it ended.
pub(super) async fn plot_file(
    State((svc, _)): State<AppState>,
    Path((id, file)): Path<(String, String)>,
    Query(q): Query<PlotQuery>,
    req: Request,
) -> ApiResult<Response> {
    use crate::tools::plot::{PROBE_FIGURES, XAxis};
    let ok = !file.contains('/')
        && !file.contains("..")
        && (file.ends_with(".png") || file.ends_with(".svg"));
    if !ok {
        return Err(ApiError::bad("a plot is NAME.png or NAME.svg"));
    }
    let x_axis = match q.x.as_deref() {
        None | Some("head_difference") => XAxis::HeadDifference,
        Some("time") => XAxis::Time,
        Some(_) => {
            return Err(invalid(vec![
                json!({ "pointer": "x", "reason": "the x axis is head_difference or time" }),
            ]));
        }
    };
    let who = asker(&req);
    let stem = file
        .strip_suffix(".svg")
        .filter(|s| PROBE_FIGURES.contains(s));
    if let Some(stem) = stem {
        let j = readable(&svc, &who.0, who.1.as_deref(), &id).await?;
        let written = svc.job_dir(j.id).join("plots").join(&file);
        if !(j.status.is_final() && x_axis == XAxis::HeadDifference && written.is_file()) {
            let table = job_file(&svc, &who, &id, "probes.csv").await?;
            let text = crate::files::read_text_limited(
                &table,
                crate::files::MAX_TABLE_BYTES,
                "probe table",
            )
            .map_err(|e| ApiError::internal_msg(format!("reading the probe table: {e}")))?;
            let samples = crate::run::probes::read_csv(&text)
                .map_err(|e| ApiError::internal_msg(format!("reading the probe table: {e}")))?;
            if samples.is_empty() {
                return Err(ApiError::new(
                    StatusCode::NOT_FOUND,
                    "urn:levee:error:not-found",
                    "Not found",
                    format!("job {id} has no probe samples yet"),
                ));
            }
            let criteria = failure_criteria(&j.inputs);
            let stem = stem.to_string();
            let svg = tokio::task::spawn_blocking(move || {
                crate::tools::plot::probe_figure_svg(&stem, &samples, &criteria, x_axis)
            })
            .await
            .map_err(|e| ApiError::internal_msg(format!("drawing a figure: {e}")))?
            .map_err(|e| ApiError::internal_msg(format!("drawing a figure: {e}")))?
            .ok_or_else(|| ApiError::internal_msg("not a probe figure"))?;
            return Ok((
                [
                    (header::CONTENT_TYPE, "image/svg+xml"),
                    (header::CACHE_CONTROL, "no-store"),
                ],
                svg,
            )
                .into_response());
        }
    }
    let p = job_file(&svc, &who, &id, &format!("plots/{file}")).await?;
    let ty = if file.ends_with(".png") {
        "image/png"
    } else {
        "image/svg+xml"
    };
    serve_file(p, ty, req).await
}

/// The failure criteria of a job's scenario (its inputs' `scenario.failure`), the defaults
/// where it names none.
fn failure_criteria(inputs: &str) -> crate::scenario::spec::Failure {
    serde_json::from_str::<Value>(inputs)
        .ok()
        .and_then(|v| serde_json::from_value(v["scenario"]["failure"].clone()).ok())
        .unwrap_or_default()
}
