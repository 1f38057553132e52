//! The HTTP routes: OGC API – Processes – Part 1: Core 1.0 (OGC 18-062r2) with the
//! conformance classes core, ogc-process-description, json, oas30, job-list and dismiss, and
//! levee's extensions (live stream, trajectory, probes, plots, health, metrics).
//!
//! Every error is an OGC exception (`type`, `title`, `status`, `detail`); a bad scenario's
//! exception lists every problem with its JSON pointer under `/inputs/scenario`. Server errors
//! say only that something failed and log the cause.
//!
//! The router, the route table ([`ROUTES`], checked against `api/openapi.yaml`) and the
//! shared state are here; the handlers are grouped by what they serve: `ogc` (landing page,
//! dashboard, conformance, OpenAPI, processes), `jobs` (execution, status, list, dismissal,
//! results, files), `probes` (the probe series and exports), `stream` (the live WebSocket and
//! the Foxglove bridge), `ops` (health, readiness, metrics), `auth` (API keys) and `error`
//! (OGC exceptions). The handlers share this module's imports and helpers; the service's
//! jobs, store and feeds are in the modules beside it.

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
pub const OPENAPI_YAML: &str = include_str!("../../../api/openapi.yaml");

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
/// The ensemble process: members as levee-failure jobs, fragility curves from them.
pub const FRAGILITY: &str = "levee-fragility";

type AppState = (Arc<Service>, watch::Receiver<bool>);

mod auth;
mod error;
mod jobs;
mod ogc;
mod ops;
mod probes;
mod stream;

use auth::*;
use error::*;
pub use error::{ApiError, Body_};
use jobs::*;
use ogc::*;
use ops::*;
use probes::*;
use stream::*;

/// Every route (method, path), in the order of `api/openapi.yaml`; the router is built from
/// this list, and a test checks it against the document both ways.
pub const ROUTES: [(&str, &str); 20] = [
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
    ("get", "/jobs/{jobID}/fragility"),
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
        ("get", "/jobs/{jobID}/fragility") => get(fragility_file),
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
        .layer(middleware::from_fn(exceptions_only))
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

/// Every error is an OGC exception: the plain-text rejections of axum's extractors (a path
/// that is not UTF-8, a repeated query parameter, a WebSocket request without the upgrade)
/// are rewritten as one, their text the detail.
async fn exceptions_only(req: Request, next: Next) -> Response {
    let r = next.run(req).await;
    let plain = r
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("text/plain"));
    let status = r.status();
    if !(plain && (status.is_client_error() || status.is_server_error())) {
        return r;
    }
    let text = axum::body::to_bytes(r.into_body(), 64 << 10)
        .await
        .map(|b| String::from_utf8_lossy(&b).into_owned())
        .unwrap_or_default();
    let title = status.canonical_reason().unwrap_or("Error");
    ApiError::new(status, "urn:levee:error:invalid-request", title, text).into_response()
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
///
/// The configured public URL (`--public-url`) when there is one. Otherwise the request's
/// `Host` when it is a well-formed host and port (else the address the server listens on),
/// over `http`; the forwarded headers (`X-Forwarded-Proto`, `X-Forwarded-Host`) count only
/// behind a proxy the server is told to trust (`--trust-proxy`).
fn base(svc: &Service, h: &HeaderMap) -> String {
    if let Some(u) = &svc.cfg.public_url {
        return u.trim_end_matches('/').to_string();
    }
    let header = |name: &str| {
        h.get(name)
            .and_then(|v| v.to_str().ok())
            .map(|v| v.split(',').next().unwrap_or("").trim())
    };
    let authority = |v: Option<&str>| {
        v.filter(|v| {
            v.parse::<axum::http::uri::Authority>()
                .is_ok_and(|a| a.as_str() == *v && !v.contains('@'))
        })
        .map(str::to_string)
    };
    let forwarded = svc.cfg.trust_proxy;
    let host = forwarded
        .then(|| authority(header("x-forwarded-host")))
        .flatten()
        .or_else(|| authority(header(header::HOST.as_str())))
        .unwrap_or_else(|| svc.cfg.bind.to_string());
    let proto = match forwarded.then(|| header("x-forwarded-proto")).flatten() {
        Some("https") => "https",
        _ => "http",
    };
    format!("{proto}://{host}")
}

fn link(href: String, rel: &str, ty: &str, title: &str) -> Value {
    json!({ "href": href, "rel": rel, "type": ty, "title": title })
}
