//! `/jobs/{id}/foxglove`: a running job over the Foxglove WebSocket protocol (subprotocols
//! `foxglove.sdk.v1` and `foxglove.websocket.v1`), so that Foxglove or Lichtblick can watch it
//! live with the trajectory's channels and schemas: `/probes` and `/events` (JSON, the
//! `api/schemas` JSON Schemas), `/particles` (`foxglove.PointCloud`), `/tf` (the structure's
//! `foxglove.FrameTransform`), `/structure` (its box, `foxglove.SceneUpdate`) and `/fluid`
//! (the pore water's section, `foxglove.Grid`), protobuf.
//!
//! The server sends `serverInfo` and `advertise`; a client `subscribe`s to channels and gets
//! each message as a binary frame (opcode 1, subscription id, log time in ns, payload), the
//! frames so far first. Log times are the prototype times, as in the MCAP file. When the job
//! ends (its final status), the server closes the socket with the status as the reason.

use std::collections::HashMap;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use base64::Engine;
use serde_json::{Value, json};
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::watch;

use super::Service;
use super::live::Published;
use super::store::Job;
use crate::run::frame::{Frame, FrameKind};
use crate::run::output::mcap::{EVENT_SCHEMA, PROBE_SCHEMA};

/// The subprotocols accepted.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

const PROBES: u32 = 1;
const EVENTS: u32 = 2;
const PARTICLES: u32 = 3;
const TF: u32 = 4;
const STRUCTURE: u32 = 5;
const FLUID: u32 = 6;

/// A protobuf channel of a well-known schema.
fn proto_channel<T: foxglove::Encode>(id: u32, topic: &str) -> Value {
    let s = T::get_schema().expect("well-known schemas have one");
    json!({ "id": id, "topic": topic, "encoding": "protobuf", "schemaName": s.name,
            "schema": base64::engine::general_purpose::STANDARD.encode(&s.data),
            "schemaEncoding": "protobuf" })
}

fn advertise() -> Value {
    use foxglove::messages::{FrameTransform, Grid, PointCloud, SceneUpdate};
    json!({
        "op": "advertise",
        "channels": [
            { "id": PROBES, "topic": "/probes", "encoding": "json", "schemaName": "levee.Probe",
              "schema": PROBE_SCHEMA, "schemaEncoding": "jsonschema" },
            { "id": EVENTS, "topic": "/events", "encoding": "json", "schemaName": "levee.Event",
              "schema": EVENT_SCHEMA, "schemaEncoding": "jsonschema" },
            proto_channel::<PointCloud>(PARTICLES, "/particles"),
            proto_channel::<FrameTransform>(TF, "/tf"),
            proto_channel::<SceneUpdate>(STRUCTURE, "/structure"),
            proto_channel::<Grid>(FLUID, "/fluid"),
        ]
    })
}

/// The channels and payloads of a live frame (none, one, or two for a structure's pose and
/// box).
fn translate(f: &Published) -> Vec<(u32, u64, Vec<u8>)> {
    let Some(t) = f.time_s else {
        return Vec::new();
    };
    let ns = crate::run::log_time(t);
    let text = || f.text.as_bytes().to_vec();
    match f.kind {
        FrameKind::Probe => vec![(PROBES, ns, text())],
        FrameKind::Event => vec![(EVENTS, ns, text())],
        FrameKind::Particles | FrameKind::Structure | FrameKind::Fluid => match f.frame() {
            Some(Frame::Particles(p)) => particles(&p)
                .map(|m| vec![(PARTICLES, ns, m)])
                .unwrap_or_default(),
            Some(Frame::Structure(s)) => {
                use crate::run::output::mcap::{encode_pose, encode_scene};
                [(TF, encode_pose(&s)), (STRUCTURE, encode_scene(&s))]
                    .into_iter()
                    .filter_map(|(ch, m)| Some((ch, ns, m.ok()?)))
                    .collect()
            }
            Some(Frame::Fluid(g)) => crate::run::output::mcap::encode_fluid(&g)
                .map(|m| vec![(FLUID, ns, m)])
                .unwrap_or_default(),
            _ => Vec::new(),
        },
        _ => Vec::new(),
    }
}

/// The point cloud of a live particle frame, without the structure's members (as the
/// trajectory's `/particles`).
fn particles(p: &crate::run::frame::ParticlesFrame) -> Option<Vec<u8>> {
    let members: std::collections::HashSet<u32> = p.structure.iter().copied().collect();
    let n = p.x.len().min(p.z.len()).min(p.r.len()).min(p.speed.len());
    let mut data = Vec::with_capacity(n * 20);
    for i in (0..n).filter(|i| !members.contains(&(*i as u32))) {
        for v in [p.x[i], 0.0, p.z[i], p.r[i], p.speed[i]] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    crate::run::point_cloud(p.time_s, data).ok()
}

/// The close frame of a job that ended: its final status as the reason.
fn ended(f: &Published) -> Message {
    let status = f
        .frame()
        .and_then(|fr| match fr {
            Frame::Status(s) => Some(s.status.as_str()),
            _ => None,
        })
        .unwrap_or("ended");
    Message::Close(Some(CloseFrame {
        code: 1000,
        reason: format!("the job has ended ({status}); its trajectory.mcap holds everything")
            .into(),
    }))
}

fn binary(sub: u32, ns: u64, payload: &[u8]) -> Message {
    let mut b = Vec::with_capacity(13 + payload.len());
    b.push(1u8);
    b.extend_from_slice(&sub.to_le_bytes());
    b.extend_from_slice(&ns.to_le_bytes());
    b.extend_from_slice(payload);
    Message::Binary(Bytes::from(b))
}

/// Serves one Foxglove client.
pub async fn serve_client(
    svc: Arc<Service>,
    job: Job,
    mut socket: WebSocket,
    mut closing: watch::Receiver<bool>,
) {
    svc.metrics.ws_clients.inc();
    let info = json!({
        "op": "serverInfo",
        "name": format!("levee {} job {}", env!("CARGO_PKG_VERSION"), job.id),
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": { "jobID": job.id.to_string(), "status": job.status.as_str() },
        "sessionId": job.id.to_string(),
    });
    let feed = svc
        .hub
        .get(job.id)
        .or_else(|| (!job.status.is_final()).then(|| svc.hub.open(job.id)));
    let ok = socket
        .send(Message::Text(info.to_string().into()))
        .await
        .is_ok()
        && socket
            .send(Message::Text(advertise().to_string().into()))
            .await
            .is_ok();
    let Some(feed) = feed.filter(|_| ok) else {
        let _ = socket
            .send(Message::Close(Some(CloseFrame {
                code: 1000,
                reason: "the job has ended; its trajectory.mcap holds everything".into(),
            })))
            .await;
        svc.metrics.ws_clients.dec();
        return;
    };
    // subscription id per channel
    let mut subs: HashMap<u32, u32> = HashMap::new();
    let (_, ended_before, mut rx) = feed.subscribe();
    // a client of a job that ended before it came has this long to subscribe to its frames
    let linger = tokio::time::sleep(std::time::Duration::from_secs(10));
    tokio::pin!(linger);
    let mut last = 0u64;
    loop {
        tokio::select! {
            _ = &mut linger, if ended_before => {
                let _ = socket.send(Message::Close(Some(CloseFrame {
                    code: 1000,
                    reason: "the job has ended; its trajectory.mcap holds everything".into(),
                }))).await;
                break;
            }
            m = socket.recv() => match m {
                Some(Ok(Message::Text(t))) => {
                    let v: Value = serde_json::from_str(&t).unwrap_or_default();
                    match v["op"].as_str() {
                        Some("subscribe") => {
                            let mut new = Vec::new();
                            for s in v["subscriptions"].as_array().into_iter().flatten() {
                                if let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) {
                                    subs.insert(ch as u32, id as u32);
                                    new.push(ch as u32);
                                }
                            }
                            // the frames so far, of the channels just subscribed; a job
                            // that has ended closes the socket after them
                            let (replay, _, _) = feed.subscribe();
                            let mut end = None;
                            'replay: for f in replay {
                                last = last.max(f.seq);
                                if f.last {
                                    end = Some(ended(&f));
                                }
                                for (ch, ns, p) in translate(&f) {
                                    if new.contains(&ch)
                                        && socket.send(binary(subs[&ch], ns, &p)).await.is_err()
                                    {
                                        break 'replay;
                                    }
                                }
                            }
                            if let Some(close) = end {
                                let _ = socket.send(close).await;
                                break;
                            }
                        }
                        Some("unsubscribe") => {
                            let ids: Vec<u64> = v["subscriptionIds"].as_array().into_iter().flatten().filter_map(|x| x.as_u64()).collect();
                            subs.retain(|_, s| !ids.contains(&(*s as u64)));
                        }
                        _ => {}
                    }
                }
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                _ => {}
            },
            m = rx.recv() => match m {
                Ok(f) => {
                    if f.seq <= last { continue; }
                    last = f.seq;
                    if f.last {
                        let _ = socket.send(ended(&f)).await;
                        break;
                    }
                    let mut gone = false;
                    for (ch, ns, p) in translate(&f) {
                        if let Some(&sub) = subs.get(&ch) {
                            gone |= socket.send(binary(sub, ns, &p)).await.is_err();
                        }
                    }
                    if gone { break; }
                }
                Err(RecvError::Lagged(n)) => {
                    svc.metrics.dropped_frames.inc_by(n);
                }
                Err(RecvError::Closed) => break,
            },
            _ = closing.changed() => {
                let _ = socket.send(Message::Close(Some(CloseFrame { code: 1001, reason: "the server is shutting down".into() }))).await;
                break;
            }
        }
    }
    svc.metrics.ws_clients.dec();
}
