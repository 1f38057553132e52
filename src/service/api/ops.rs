//! Health, readiness and the Prometheus metrics.

use super::*;

pub(super) async fn healthz() -> Json<Value> {
    Json(json!({ "status": "ok" }))
}

pub(super) async fn readyz(State((svc, _)): State<AppState>) -> Response {
    let db = svc.store.ping().await.is_ok();
    let alive = svc.workers_alive.load(std::sync::atomic::Ordering::SeqCst);
    let workers_ok = alive == svc.cfg.workers;
    let data = data_dir_writable(&svc).await;
    let ok = db && workers_ok && data.is_ok();
    let body = json!({
        "status": if ok { "ready" } else { "not ready" },
        "database": if db { "reachable" } else { "unreachable" },
        "data_directory": match &data { Ok(()) => "writable".to_string(), Err(e) => format!("not writable: {e}") },
        "workers": { "configured": svc.cfg.workers, "alive": alive },
    });
    let code = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(body)).into_response()
}

/// Whether a job's folder can be made now: a probe folder made and removed where the jobs'
/// folders go.
async fn data_dir_writable(svc: &Service) -> std::io::Result<()> {
    let probe = svc
        .job_dir(Uuid::nil())
        .with_file_name(format!(".ready-{}", Uuid::now_v7()));
    tokio::fs::create_dir_all(&probe).await?;
    tokio::fs::remove_dir(&probe).await
}

pub(super) async fn metrics(State((svc, _)): State<AppState>) -> ApiResult<Response> {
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
