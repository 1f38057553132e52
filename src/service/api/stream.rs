//! The live stream of a job over WebSocket (JSON frames) and its Foxglove bridge.

use super::*;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;

/// The job of a WebSocket route, if the caller may read it (browsers give the key as
/// `?api_key=`: a WebSocket request carries no headers of the page's choosing).
pub(super) async fn socket_job(
    svc: &Service,
    id: &str,
    kq: &KeyQuery,
    headers: &HeaderMap,
) -> ApiResult<Job> {
    if kq.api_key.is_some() {
        caller_key(svc, headers, kq.api_key.as_deref()).await?;
    }
    readable(svc, headers, kq.api_key.as_deref(), id).await
}

pub(super) async fn stream(
    State((svc, closing)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    let j = socket_job(&svc, &id, &kq, &headers).await?;
    let ws = ws.map_err(upgrade_required)?;
    let b = base(&svc, &headers);
    Ok(ws.on_upgrade(move |socket| feed_socket(svc, j, b, socket, closing)))
}

pub(super) async fn foxglove(
    State((svc, closing)): State<AppState>,
    Path(id): Path<String>,
    Query(kq): Query<KeyQuery>,
    headers: HeaderMap,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> ApiResult<Response> {
    let j = socket_job(&svc, &id, &kq, &headers).await?;
    let ws = ws.map_err(upgrade_required)?;
    Ok(ws
        .protocols(crate::service::foxglove_ws::SUBPROTOCOLS)
        .on_upgrade(move |socket| {
            crate::service::foxglove_ws::serve_client(svc, j, socket, closing)
        }))
}

/// The answer to a plain request on a WebSocket route of a job that exists: 426 Upgrade
/// Required, as an OGC exception with the reason.
fn upgrade_required(e: WebSocketUpgradeRejection) -> ApiError {
    ApiError::new(
        StatusCode::UPGRADE_REQUIRED,
        "urn:levee:error:upgrade-required",
        "Upgrade required",
        format!("this route is a WebSocket: open it with a WebSocket client ({e})"),
    )
}

/// The first frame of a connection: the job's whole statusInfo as a status frame.
pub(super) fn first_status(job: &Job, b: &str) -> Frame {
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
pub(super) async fn feed_socket(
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
