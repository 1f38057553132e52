//! The HTTP routes: OGC API – Processes – Part 1: Core 1.0 (OGC 18-062r2) with the
//! conformance classes core, ogc-process-description, json, oas30, job-list and dismiss, and
//! levee's extensions (live stream, trajectory, probes, plots, health, metrics).
//!
//! Every error is an OGC exception (`type`, `title`, `status`, `detail`); a bad scenario's
//! exception lists every problem with its JSON pointer under `/inputs/scenario`. Server errors
//! say only that something failed and log the cause.

use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, delete, get, post};
use axum::{Json, Router};
use serde_json::{Value, json};
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::watch;
use tower_http::cors::{AllowOrigin, CorsLayer};
use uuid::Uuid;

use super::store::{Job, JobFilter, NewJob, Status};
use super::{Service, StopReason, key_hash};
use crate::run::frame::{Frame, StatusFrame};
use crate::scenario::{Limits, Scenario};

/// The OpenAPI document, written by hand.
pub const OPENAPI_YAML: &str = include_str!("../../api/openapi.yaml");

const EXC: &str = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/";
const REL: &str = "http://www.opengis.net/def/rel/ogc/1.0/";
/// The conformance classes.
pub const CONFORMANCE: [&str; 6] = [
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/ogc-process-description",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/json",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/oas30",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/job-list",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/dismiss",
];

/// The simulation process.
pub const FAILURE: &str = "levee-failure";
/// The echo process of the OGC test suite.
pub const ECHO: &str = "echo";
/// The screening process: the classical design checks, synchronous.
pub const SCREENING: &str = "levee-screening";

type AppState = (Arc<Service>, watch::Receiver<bool>);

/// An OGC exception response.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    kind: String,
    title: String,
    detail: String,
    problems: Vec<Value>,
}

impl ApiError {
    fn new(status: StatusCode, kind: &str, title: &str, detail: impl Into<String>) -> Self {
        ApiError {
            status,
            kind: if kind.contains(':') {
                kind.to_string()
            } else {
                format!("{EXC}{kind}")
            },
            title: title.into(),
            detail: detail.into(),
            problems: Vec::new(),
        }
    }

    fn bad(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::BAD_REQUEST,
            "urn:levee:error:invalid-request",
            "Invalid request",
            detail,
        )
    }

    fn no_job(id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "no-such-job",
            "No such job",
            format!("there is no job {id:?}"),
        )
    }

    /// A server error: the cause goes to the log, not to the client.
    fn internal(e: anyhow::Error) -> Self {
        let token = Uuid::now_v7();
        eprintln!("levee: error {token}: {e:#}");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "urn:levee:error:internal",
            "Internal server error",
            format!("the server could not answer; the log names this error {token}"),
        )
    }
}

impl From<anyhow::Error> for ApiError {
    fn from(e: anyhow::Error) -> Self {
        ApiError::internal(e)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut body = json!({
            "type": self.kind,
            "title": self.title,
            "status": self.status.as_u16(),
            "detail": self.detail,
        });
        if !self.problems.is_empty() {
            body["problems"] = Value::Array(self.problems);
        }
        let mut r = (self.status, Json(body)).into_response();
        r.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if self.status == StatusCode::PAYLOAD_TOO_LARGE {
            // The body was left unread, so the connection cannot carry another request: say
            // so, or a client's pool reuses it and its next request dies with the socket.
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        r
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// The request body as bytes, with the body limit answered as an OGC 413.
pub struct Body_(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for Body_ {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Bytes::from_request(req, state).await {
            Ok(b) => Ok(Body_(b)),
            Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "urn:levee:error:payload-too-large",
                "Request body too large",
                "the request body is larger than the server's limit (see `levee serve --body-limit-mb`)",
            )),
            Err(e) => Err(ApiError::bad(format!("unreadable request body: {e}"))),
        }
    }
}

/// Every route (method, path), in the order of `api/openapi.yaml`; the router is built from
/// this list, and a test checks it against the document both ways.
pub const ROUTES: [(&str, &str); 19] = [
    ("get", "/"),
    ("get", "/dashboard"),
    ("get", "/conformance"),
    ("get", "/api"),
    ("get", "/processes"),
    ("get", "/processes/{processID}"),
    ("post", "/processes/{processID}/execution"),
    ("get", "/jobs"),
    ("get", "/jobs/{jobID}"),
    ("delete", "/jobs/{jobID}"),
    ("get", "/jobs/{jobID}/results"),
    ("get", "/jobs/{jobID}/stream"),
    ("get", "/jobs/{jobID}/foxglove"),
    ("get", "/jobs/{jobID}/trajectory.mcap"),
    ("get", "/jobs/{jobID}/probes"),
    ("get", "/jobs/{jobID}/plots/{file}"),
    ("get", "/healthz"),
    ("get", "/readyz"),
    ("get", "/metrics"),
];

fn handler(method: &str, path: &str) -> MethodRouter<AppState> {
    match (method, path) {
        ("get", "/") => get(landing),
        ("get", "/dashboard") => get(dashboard),
        ("get", "/conformance") => get(conformance),
        ("get", "/api") => get(openapi),
        ("get", "/processes") => get(processes),
        ("get", "/processes/{processID}") => get(process),
        ("post", "/processes/{processID}/execution") => post(execute),
        ("get", "/jobs") => get(jobs),
        ("get", "/jobs/{jobID}") => get(job),
        ("delete", "/jobs/{jobID}") => delete(dismiss),
        ("get", "/jobs/{jobID}/results") => get(results),
        ("get", "/jobs/{jobID}/stream") => get(stream),
        ("get", "/jobs/{jobID}/foxglove") => get(foxglove),
        ("get", "/jobs/{jobID}/trajectory.mcap") => get(trajectory),
        ("get", "/jobs/{jobID}/probes") => get(probes),
        ("get", "/jobs/{jobID}/plots/{file}") => get(plot_file),
        ("get", "/healthz") => get(healthz),
        ("get", "/readyz") => get(readyz),
        ("get", "/metrics") => get(metrics),
        _ => unreachable!("ROUTES names a route without a handler: {method} {path}"),
    }
}

/// The routes, with their layers.
pub fn router(svc: Arc<Service>, closing: watch::Receiver<bool>) -> Router {
    let cors = if svc.cfg.cors_origins.is_empty() {
        None
    } else if svc.cfg.cors_origins.iter().any(|o| o == "*") {
        Some(CorsLayer::permissive())
    } else {
        let origins: Vec<HeaderValue> = svc
            .cfg
            .cors_origins
            .iter()
            .filter_map(|o| o.parse().ok())
            .collect();
        Some(
            CorsLayer::new()
                .allow_origin(AllowOrigin::list(origins))
                .allow_methods([Method::GET, Method::POST, Method::DELETE])
                .allow_headers([header::CONTENT_TYPE, header::AUTHORIZATION]),
        )
    };
    let limit = svc.cfg.body_limit_bytes;
    let state: AppState = (svc.clone(), closing);
    let mut r: Router<AppState> = Router::new();
    let mut paths: Vec<&str> = ROUTES.iter().map(|x| x.1).collect();
    paths.dedup();
    for p in paths {
        let mut mr: Option<MethodRouter<AppState>> = None;
        for (m, _) in ROUTES.iter().filter(|x| x.1 == p) {
            let h = handler(m, p);
            mr = Some(match mr {
                Some(x) => x.merge(h),
                None => h,
            });
        }
        if let Some(mr) = mr {
            r = r.route(p, mr);
        }
    }
    let r = r
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(svc.clone(), count_requests))
        .with_state(state);
    match cors {
        Some(c) => r.layer(c),
        None => r,
    }
}

async fn count_requests(State(svc): State<Arc<Service>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched".to_string(), |m| m.as_str().to_string());
    let method = req.method().to_string();
    let r = next.run(req).await;
    svc.metrics.request(&route, &method, r.status().as_u16());
    r
}

async fn not_found() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "urn:levee:error:not-found",
        "Not found",
        "no such resource; GET / lists the API",
    )
}

/// `http://host` of the request, for absolute links.
fn base(h: &HeaderMap) -> String {
    let host = h
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("localhost");
    let proto = h
        .get("x-forwarded-proto")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("http");
    format!("{proto}://{host}")
}

fn link(href: String, rel: &str, ty: &str, title: &str) -> Value {
    json!({ "href": href, "rel": rel, "type": ty, "title": title })
}

async fn landing(headers: HeaderMap) -> Json<Value> {
    let b = base(&headers);
    Json(json!({
        "title": "levee",
        "description": "Coupled DEM / pore-fluid simulation of flood-induced failure of levees and hydraulic structures (OGC API - Processes).",
        "links": [
            link(format!("{b}/"), "self", "application/json", "this document"),
            link(format!("{b}/api"), "service-desc", "application/vnd.oai.openapi+json;version=3.0", "the API definition"),
            link(format!("{b}/conformance"), &format!("{REL}conformance"), "application/json", "conformance classes"),
            link(format!("{b}/processes"), &format!("{REL}processes"), "application/json", "processes"),
            link(format!("{b}/jobs"), &format!("{REL}job-list"), "application/json", "jobs"),
            link(format!("{b}/dashboard"), "alternate", "text/html", "dashboard"),
        ]
    }))
}

/// The dashboard page, with the presets written into it.
async fn dashboard() -> Response {
    let presets: Vec<Value> = crate::scenario::presets::PRESETS
        .iter()
        .map(|(n, d, doc)| json!({ "name": n, "description": d, "scenario": doc }))
        .collect();
    let page = include_str!("dashboard.html").replace(
        "/*PRESETS*/null",
        &Value::Array(presets).to_string().replace("</", "<\\/"),
    );
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], page).into_response()
}

async fn conformance() -> Json<Value> {
    Json(json!({ "conformsTo": CONFORMANCE }))
}

async fn openapi() -> ApiResult<Response> {
    let doc: Value = serde_yaml_ng::from_str(OPENAPI_YAML)
        .map_err(|e| anyhow::anyhow!("api/openapi.yaml: {e}"))?;
    let mut r = Json(doc).into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/vnd.oai.openapi+json;version=3.0"),
    );
    Ok(r)
}

fn process_summary(id: &str, b: &str) -> Value {
    let (title, description, control) = if id == FAILURE {
        (
            "Flood-induced failure of a hydraulic structure",
            "Runs a scenario document (api/schemas/scenario.schema.json) through settling, seepage and the rising flood until the structure fails; results: the summary inline and links to the trajectory (MCAP), the probe series and the plots.",
            json!(["async-execute", "dismiss"]),
        )
    } else if id == SCREENING {
        (
            "Screening: classical design checks of a structure",
            "For the same scenario document, in milliseconds: Bligh's creep ratio, Lane's weighted creep ratio, the uplift under the base and the exit gradient at the toe from the flat-floor seepage solution, and Terzaghi's heave safety factor; each with its value at the design flood, its limit, the head at which it reaches it, its formula and its reference.",
            json!(["sync-execute"]),
        )
    } else {
        (
            "Echo",
            "Returns its inputs as outputs of the same names (for the OGC API - Processes test suite).",
            json!(["sync-execute", "async-execute", "dismiss"]),
        )
    };
    json!({
        "id": id,
        "title": title,
        "description": description,
        "version": env!("CARGO_PKG_VERSION"),
        "jobControlOptions": control,
        "outputTransmission": ["value", "reference"],
        "links": [ link(format!("{b}/processes/{id}"), "self", "application/json", "process description") ],
    })
}

async fn processes(headers: HeaderMap) -> Json<Value> {
    let b = base(&headers);
    Json(json!({
        "processes": [process_summary(FAILURE, &b), process_summary(SCREENING, &b), process_summary(ECHO, &b)],
        "links": [ link(format!("{b}/processes"), "self", "application/json", "processes") ],
    }))
}

fn no_process(id: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "no-such-process",
        "No such process",
        format!("there is no process {id:?}; the processes are {FAILURE}, {SCREENING} and {ECHO}"),
    )
}

async fn process(Path(id): Path<String>, headers: HeaderMap) -> ApiResult<Json<Value>> {
    let b = base(&headers);
    let mut d = match id.as_str() {
        FAILURE | SCREENING | ECHO => process_summary(&id, &b),
        _ => return Err(no_process(&id)),
    };
    if id == SCREENING {
        d["inputs"] = json!({
            "scenario": scenario_input("The scenario of levee-failure; its first structure is screened at the highest upstream level.")?,
            "prism_depth_m": {
                "title": "Depth of Terzaghi's prism beside the toe (m)",
                "description": "Half the base length by default.",
                "minOccurs": 0, "maxOccurs": 1,
                "schema": { "type": "number", "exclusiveMinimum": 0 },
            }
        });
        d["outputs"] = json!({
            "screening": { "title": "The checks, their assumptions and the uplift profile", "schema": { "type": "object" } },
        });
    } else if id == FAILURE {
        d["inputs"] = json!({
            "scenario": scenario_input("One levee scenario (see `levee preset --list` for examples).")?,
        });
        d["outputs"] = json!({
            "summary": { "title": "Summary (summary.json)", "schema": { "type": "object" } },
            "trajectory": { "title": "Trajectory", "schema": { "type": "string", "contentMediaType": "application/x-mcap" } },
            "probes": { "title": "Probe series", "schema": { "type": "object" } },
            "probes_csv": { "title": "Probe series (CSV)", "schema": { "type": "string", "contentMediaType": "text/csv" } },
        });
    } else {
        let mut inputs = serde_json::Map::new();
        let mut outputs = serde_json::Map::new();
        for (name, schema) in echo_io() {
            inputs.insert(
                name.to_string(),
                json!({ "title": name, "minOccurs": 0, "maxOccurs": 1, "schema": schema }),
            );
            outputs.insert(name.to_string(), json!({ "title": name, "schema": schema }));
        }
        d["inputs"] = Value::Object(inputs);
        d["outputs"] = Value::Object(outputs);
    }
    Ok(Json(d))
}

/// The `scenario` input of a process description, with the scenario schema.
fn scenario_input(description: &str) -> ApiResult<Value> {
    let schema: Value =
        serde_json::from_str(crate::scenario::SCHEMA).map_err(anyhow::Error::from)?;
    Ok(json!({
        "title": "Scenario document",
        "description": description,
        "minOccurs": 1, "maxOccurs": 1,
        "schema": schema,
    }))
}

/// The echo process's inputs (each comes back as the output of the same name).
fn echo_io() -> Vec<(&'static str, Value)> {
    vec![
        (
            "stringInput",
            json!({ "type": "string", "enum": ["Value1", "Value2", "Value3"] }),
        ),
        (
            "measureInput",
            json!({ "type": "object", "required": ["measurement", "uom"], "properties": { "measurement": { "type": "number" }, "uom": { "type": "string" }, "reference": { "type": "string", "format": "uri" } } }),
        ),
        (
            "dateInput",
            json!({ "type": "string", "format": "date-time" }),
        ),
        (
            "doubleInput",
            json!({ "type": "number", "format": "double", "minimum": 0, "maximum": 10, "default": 5, "exclusiveMaximum": true }),
        ),
        (
            "arrayInput",
            json!({ "type": "array", "minItems": 2, "maxItems": 10, "items": { "type": "integer" } }),
        ),
        (
            "complexObjectInput",
            json!({ "type": "object", "required": ["property1", "property5"], "properties": { "property1": { "type": "string" }, "property2": { "type": "string", "format": "uri" }, "property3": { "type": "number" }, "property4": { "type": "string", "format": "date-time" }, "property5": { "type": "boolean" } } }),
        ),
        ("geometryInput", json!({ "type": "object" })),
        (
            "boundingBoxInput",
            json!({ "type": "object", "required": ["bbox"], "properties": { "bbox": { "type": "array", "items": { "type": "number" } }, "crs": { "type": "string" } } }),
        ),
        (
            "imagesInput",
            json!({ "type": "string", "contentEncoding": "binary", "contentMediaType": "image/tiff; application=geotiff" }),
        ),
        ("featureCollectionInput", json!({ "type": "object" })),
    ]
}

/// The API key of a request, checked against the store: None when none was given.
async fn caller_key(
    svc: &Service,
    headers: &HeaderMap,
    query_key: Option<&str>,
) -> ApiResult<Option<super::store::ApiKey>> {
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()))
        .or(query_key);
    match given {
        None if svc.cfg.keys_required() => Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "urn:levee:error:unauthorized",
            "API key required",
            "this server needs an API key for this request: send `Authorization: Bearer KEY` (keys are made with `levee apikey create`)",
        )),
        None => Ok(None),
        Some(k) => match svc.store.api_key(&key_hash(k.trim())).await? {
            Some(key) => Ok(Some(key)),
            None => Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "urn:levee:error:unauthorized",
                "Unknown API key",
                "the API key is not known to this server",
            )),
        },
    }
}

#[derive(serde::Deserialize)]
struct KeyQuery {
    api_key: Option<String>,
}

async fn execute(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
    Body_(body): Body_,
) -> ApiResult<Response> {
    if id != FAILURE && id != ECHO && id != SCREENING {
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
    let doc: Value = serde_json::from_slice(&body)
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
        problems
            .push(json!({ "pointer": "/response", "reason": "must be \"document\" or \"raw\"" }));
    }
    let inputs = match req.get("inputs") {
        Some(Value::Object(m)) => m.clone(),
        Some(_) => {
            problems.push(json!({ "pointer": "/inputs", "reason": "must be an object" }));
            serde_json::Map::new()
        }
        None if id == ECHO => serde_json::Map::new(),
        None => {
            problems
                .push(json!({ "pointer": "/inputs", "reason": "missing; give inputs.scenario" }));
            serde_json::Map::new()
        }
    };
    let prefer_async = headers
        .get_all("prefer")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("respond-async"));
    if id == ECHO {
        let names: Vec<&str> = echo_io().iter().map(|x| x.0).collect();
        for k in inputs.keys() {
            if !names.contains(&k.as_str()) {
                problems.push(json!({ "pointer": format!("/inputs/{}", crate::scenario::pointer_escape(k)), "reason": format!("unknown input; echo takes {}", names.join(", ")) }));
            }
        }
        if !problems.is_empty() {
            return Err(invalid(problems));
        }
        let outputs = Value::Object(
            inputs
                .iter()
                .map(|(k, v)| {
                    let v = v.get("value").cloned().unwrap_or_else(|| v.clone());
                    (k.clone(), v)
                })
                .collect(),
        );
        if !prefer_async {
            return Ok((StatusCode::OK, Json(outputs)).into_response());
        }
        let job = svc
            .store
            .create(NewJob {
                process_id: ECHO.into(),
                inputs: Value::Object(inputs).to_string(),
                api_key_id: key.map(|k| k.id),
                max_attempts: 1,
                done_results: Some(outputs.to_string()),
            })
            .await?;
        return Ok(created(&job, &headers));
    }
    // levee-failure and levee-screening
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
            if req.get("inputs").is_some_and(|v| v.is_object()) {
                problems.push(json!({ "pointer": "/inputs/scenario", "reason": "missing: the scenario document" }));
            }
            None
        }
    };
    let mut scenario_doc = None;
    let mut parsed = None;
    if let Some(sv) = scenario {
        let bytes = serde_json::to_vec(&sv).map_err(anyhow::Error::from)?;
        match Scenario::parse(&bytes, &Limits::default()) {
            Ok(s) => {
                scenario_doc = Some(sv);
                parsed = Some(s);
            }
            Err(inv) => {
                for p in inv.0 {
                    problems.push(json!({ "pointer": format!("/inputs/scenario{}", p.pointer), "reason": p.reason }));
                }
            }
        }
    }
    if !problems.is_empty() {
        return Err(invalid(problems));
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
    if let Some(k) = &key {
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
    let job = svc
        .store
        .create(NewJob {
            process_id: FAILURE.into(),
            inputs: json!({ "scenario": scenario_doc }).to_string(),
            api_key_id: key.map(|k| k.id),
            max_attempts: svc.cfg.max_attempts,
            done_results: None,
        })
        .await?;
    Ok(created(&job, &headers))
}

fn invalid(problems: Vec<Value>) -> ApiError {
    let n = problems.len();
    let mut e = ApiError::new(
        StatusCode::BAD_REQUEST,
        "urn:levee:error:invalid-inputs",
        "Invalid inputs",
        format!(
            "{n} problem(s) in the request; nothing was queued: {}",
            problems
                .iter()
                .map(|p| format!(
                    "{}: {}",
                    p["pointer"].as_str().unwrap_or(""),
                    p["reason"].as_str().unwrap_or("")
                ))
                .collect::<Vec<_>>()
                .join("; ")
        ),
    );
    e.problems = problems;
    e
}

fn created(job: &Job, headers: &HeaderMap) -> Response {
    let b = base(headers);
    let mut r = (StatusCode::CREATED, Json(status_info(job, &b))).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("{b}/jobs/{}", job.id)) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    r
}

fn rfc3339(ms: i64) -> Value {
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
    v
}

fn parse_id(id: &str) -> ApiResult<Uuid> {
    Uuid::parse_str(id).map_err(|_| ApiError::no_job(id))
}

async fn load(svc: &Service, id: &str) -> ApiResult<Job> {
    let uid = parse_id(id)?;
    svc.store
        .get(uid)
        .await?
        .ok_or_else(|| ApiError::no_job(id))
}

async fn job(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let j = load(&svc, &id).await?;
    Ok(Json(status_info(&j, &base(&headers))))
}

#[derive(serde::Deserialize)]
struct ListQuery {
    status: Option<String>,
    #[serde(rename = "processID")]
    process_id: Option<String>,
    #[serde(rename = "type")]
    kind: Option<String>,
    limit: Option<String>,
    offset: Option<String>,
}

async fn jobs(
    State((svc, _)): State<AppState>,
    Query(q): Query<ListQuery>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let mut problems = Vec::new();
    let mut statuses = Vec::new();
    for s in q.status.iter().flat_map(|s| s.split(',')) {
        match Status::parse(s.trim()) {
            Some(x) => statuses.push(x),
            None => problems.push(json!({ "pointer": "status", "reason": format!("{s:?} is not a status (accepted, running, successful, failed, dismissed)") })),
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
    let limit = num(&q.limit, "limit", 1, 1000, 10, &mut problems);
    let offset = num(&q.offset, "offset", 0, i64::MAX, 0, &mut problems);
    if !problems.is_empty() {
        return Err(invalid(problems));
    }
    let (list, total) = svc
        .store
        .list(&JobFilter {
            statuses,
            process_id: q.process_id.clone(),
            limit,
            offset,
        })
        .await?;
    let b = base(&headers);
    let mut qs = String::new();
    if let Some(s) = &q.status {
        qs.push_str(&format!("&status={s}"));
    }
    if let Some(p) = &q.process_id {
        qs.push_str(&format!("&processID={p}"));
    }
    let mut links = vec![link(
        format!("{b}/jobs?limit={limit}&offset={offset}{qs}"),
        "self",
        "application/json",
        "this page",
    )];
    if offset + limit < total {
        links.push(link(
            format!("{b}/jobs?limit={limit}&offset={}{qs}", offset + limit),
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

async fn dismiss(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    caller_key(&svc, &headers, kq.api_key.as_deref()).await?;
    let uid = parse_id(&id)?;
    let before = svc
        .store
        .get(uid)
        .await?
        .ok_or_else(|| ApiError::no_job(&id))?;
    let j = svc
        .store
        .dismiss(uid)
        .await?
        .ok_or_else(|| ApiError::no_job(&id))?;
    if let Some(rj) = svc
        .running
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&uid)
    {
        rj.request_stop(StopReason::Dismissed);
    }
    // a finished job's artifacts go with it (the standard's dismiss); a running one keeps
    // what it wrote until it has stopped
    if before.status.is_final() && before.status != Status::Dismissed {
        let _ = std::fs::remove_dir_all(svc.job_dir(uid));
    }
    if let Some(f) = svc.hub.get(uid)
        && before.status == Status::Accepted
    {
        f.close(&super::worker::status_frame(
            &j,
            Status::Dismissed,
            j.progress,
            "dismissed",
        ));
    }
    Ok(Json(status_info(&j, &base(&headers))))
}

async fn results(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let j = load(&svc, &id).await?;
    match j.status {
        Status::Successful => {
            let mut doc: Value = serde_json::from_str(j.results.as_deref().unwrap_or("{}"))
                .map_err(anyhow::Error::from)?;
            let b = base(&headers);
            if let Value::Object(m) = &mut doc {
                for v in m.values_mut() {
                    if let Some(h) = v.get("href").and_then(|h| h.as_str())
                        && h.starts_with('/')
                    {
                        v["href"] = Value::String(format!("{b}{h}"));
                    }
                }
            }
            Ok(Json(doc))
        }
        Status::Failed => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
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

async fn job_file(svc: &Service, id: &str, name: &str) -> ApiResult<std::path::PathBuf> {
    let j = load(svc, id).await?;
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

async fn serve_file(
    path: std::path::PathBuf,
    ty: &'static str,
    req: Request,
) -> ApiResult<Response> {
    use tower::ServiceExt;
    let r = tower_http::services::ServeFile::new_with_mime(
        path,
        &ty.parse().map_err(|_| anyhow::anyhow!("media type"))?,
    )
    .oneshot(req)
    .await
    .map_err(|e| anyhow::anyhow!("serving a file: {e}"))?;
    Ok(r.map(Body::new))
}

async fn trajectory(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    req: Request,
) -> ApiResult<Response> {
    let p = match job_file(&svc, &id, "trajectory.mcap").await {
        Ok(p) => p,
        // a running job's file so far
        Err(_) => job_file(&svc, &id, "trajectory.mcap.partial").await?,
    };
    serve_file(p, "application/x-mcap", req).await
}

#[derive(serde::Deserialize)]
struct FormatQuery {
    f: Option<String>,
    /// `pi-xml`, `pi-json`, `csv-long` (or `json`, `csv`: the same as `f`).
    format: Option<String>,
    /// T0 of a Delft-FEWS export (RFC 3339).
    t0: Option<String>,
}

async fn probes(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(fq): Query<FormatQuery>,
) -> ApiResult<Response> {
    let p = job_file(&svc, &id, "probes.csv").await?;
    let text = tokio::fs::read_to_string(&p)
        .await
        .map_err(anyhow::Error::from)?;
    if let (Some(_), Some(_)) = (&fq.f, &fq.format) {
        return Err(invalid(vec![
            json!({ "pointer": "format", "reason": "give f or format, not both" }),
        ]));
    }
    let name = fq.format.as_deref().or(fq.f.as_deref());
    if let Some(fmt) = name.and_then(crate::tools::export::Format::parse) {
        let t0 = match fq.t0.as_deref() {
            Some(t) => crate::tools::export::parse_t0(t).map_err(|e| {
                invalid(vec![json!({ "pointer": "t0", "reason": format!("{e:#}") })])
            })?,
            None => jiff::Timestamp::UNIX_EPOCH,
        };
        let series = crate::tools::export::series_of_csv(&text)?;
        let body = crate::tools::export::write(&series, fmt, t0, &format!("levee job {id}"));
        return Ok(([(header::CONTENT_TYPE, fmt.media_type())], body).into_response());
    }
    match name {
        Some("csv") => {
            Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], text).into_response())
        }
        None | Some("json") => {
            let samples = crate::run::probes::read_csv(&text).map_err(anyhow::Error::from)?;
            let series = crate::run::probes::column_series(&samples);
            Ok(Json(json!({ "jobID": id, "units": "prototype (see the column names)", "series": series })).into_response())
        }
        Some(other) => Err(invalid(vec![
            json!({ "pointer": "format", "reason": format!("{other:?}: the formats are json, csv, pi-xml, pi-json and csv-long") }),
        ])),
    }
}

async fn plot_file(
    State((svc, _)): State<AppState>,
    Path((id, file)): Path<(String, String)>,
    req: Request,
) -> ApiResult<Response> {
    let ok = !file.contains('/')
        && !file.contains("..")
        && (file.ends_with(".png") || file.ends_with(".svg"));
    if !ok {
        return Err(ApiError::bad("a plot is NAME.png or NAME.svg"));
    }
    let p = job_file(&svc, &id, &format!("plots/{file}")).await?;
    let ty = if file.ends_with(".png") {
        "image/png"
    } else {
        "image/svg+xml"
    };
    serve_file(p, ty, req).await
}

async fn healthz() -> Json<Value> {
    Json(json!({ "status": "ok" }))
}

async fn readyz(State((svc, _)): State<AppState>) -> Response {
    let db = svc.store.ping().await.is_ok();
    let alive = svc.workers_alive.load(std::sync::atomic::Ordering::SeqCst);
    let workers_ok = alive == svc.cfg.workers;
    let ok = db && workers_ok;
    let body = json!({
        "status": if ok { "ready" } else { "not ready" },
        "database": if db { "reachable" } else { "unreachable" },
        "workers": { "configured": svc.cfg.workers, "alive": alive },
    });
    let code = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(body)).into_response()
}

async fn metrics(State((svc, _)): State<AppState>) -> ApiResult<Response> {
    for (s, n) in svc.store.counts().await? {
        svc.metrics
            .jobs
            .get_or_create(&vec![("status".into(), s.as_str().into())])
            .set(n);
    }
    Ok((
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        svc.metrics.render(),
    )
        .into_response())
}

/// The job of a WebSocket route; a key given as `?api_key=` must be known (reads need none).
async fn socket_job(svc: &Service, id: &str, kq: &KeyQuery, headers: &HeaderMap) -> ApiResult<Job> {
    if kq.api_key.is_some() {
        caller_key(svc, headers, kq.api_key.as_deref()).await?;
    }
    load(svc, id).await
}

async fn stream(
    State((svc, closing)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> ApiResult<Response> {
    let j = socket_job(&svc, &id, &kq, &headers).await?;
    let b = base(&headers);
    Ok(ws.on_upgrade(move |socket| feed_socket(svc, j, b, socket, closing)))
}

async fn foxglove(
    State((svc, closing)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> ApiResult<Response> {
    let j = socket_job(&svc, &id, &kq, &headers).await?;
    Ok(ws
        .protocols(super::foxglove_ws::SUBPROTOCOLS)
        .on_upgrade(move |socket| super::foxglove_ws::serve_client(svc, j, socket, closing)))
}

/// The first frame of a connection: the job's whole statusInfo as a status frame.
fn first_status(job: &Job, b: &str) -> Frame {
    let mut info = match status_info(job, b) {
        Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    // the statusInfo's `type` ("process") gives way to the frame's
    info.remove("type");
    let mut text = |k: &str| match info.remove(k) {
        Some(Value::String(s)) => s,
        _ => String::new(),
    };
    let (job_id, process_id, message) = (text("jobID"), text("processID"), text("message"));
    info.remove("status");
    let progress = info
        .remove("progress")
        .and_then(|v| v.as_i64())
        .unwrap_or(0);
    Frame::Status(StatusFrame {
        job_id,
        process_id,
        status: job.status,
        progress,
        message,
        info,
    })
}

/// Sends a job's frames to one WebSocket client: the status, the frames so far, then the
/// live ones; `lagged` when it fell behind; pings every 15 s (`Config::ws_ping`); closes after
/// the final status, or with 1001 and a reason when the server shuts down.
async fn feed_socket(
    svc: Arc<Service>,
    job: Job,
    b: String,
    mut socket: WebSocket,
    mut closing: watch::Receiver<bool>,
) {
    svc.metrics.ws_clients.inc();
    let _ = socket
        .send(Message::Text(first_status(&job, &b).to_json().into()))
        .await;
    let Some(feed) = svc
        .hub
        .get(job.id)
        .or_else(|| (!job.status.is_final()).then(|| svc.hub.open(job.id)))
    else {
        // a job that ended before this server started: its status is all there is live
        let _ = socket
            .send(Message::Close(Some(CloseFrame {
                code: 1000,
                reason: "the job has ended; GET /jobs/{id}/probes holds its series".into(),
            })))
            .await;
        svc.metrics.ws_clients.dec();
        return;
    };
    let (replay, closed, mut rx) = feed.subscribe();
    let mut last = 0u64;
    let mut done = false;
    for f in replay {
        last = f.seq;
        done = f.last;
        if socket
            .send(Message::Text(f.text.to_string().into()))
            .await
            .is_err()
        {
            svc.metrics.ws_clients.dec();
            return;
        }
    }
    let mut ping = tokio::time::interval(svc.cfg.ws_ping);
    ping.tick().await;
    while !(done || closed && rx.is_empty()) {
        tokio::select! {
            m = rx.recv() => match m {
                Ok(f) => {
                    if f.seq <= last { continue; }
                    last = f.seq;
                    done = f.last;
                    if socket.send(Message::Text(f.text.to_string().into())).await.is_err() { break; }
                }
                Err(RecvError::Lagged(n)) => {
                    svc.metrics.dropped_frames.inc_by(n);
                    let t = Frame::Lagged { missed: n }.to_json();
                    if socket.send(Message::Text(t.into())).await.is_err() { break; }
                }
                Err(RecvError::Closed) => break,
            },
            _ = ping.tick() => {
                if socket.send(Message::Ping(Bytes::new())).await.is_err() { break; }
            }
            _ = closing.changed() => {
                let _ = socket.send(Message::Close(Some(CloseFrame { code: 1001, reason: "the server is shutting down; the job resumes when it restarts".into() }))).await;
                svc.metrics.ws_clients.dec();
                return;
            }
            m = socket.recv() => match m {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                _ => {}
            },
        }
    }
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code: 1000,
            reason: "the job has ended".into(),
        })))
        .await;
    svc.metrics.ws_clients.dec();
}
