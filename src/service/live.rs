//! Live feeds of running jobs (DESIGN §3.3): each job's frames ([`crate::run::frame::Frame`],
//! serialised once when published), kept in a bounded replay buffer for late subscribers and
//! broadcast to the connected ones. Publishing never waits: a subscriber that falls behind the broadcast buffer is told
//! how many frames it missed (`lagged`) and goes on from the newest.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use serde_json::{Value, json};
use tokio::sync::{broadcast, mpsc};
use uuid::Uuid;

use super::store::{JobStore, RELAY_MAX_BYTES};
use crate::run::frame::{Frame, FrameKind};

/// Frames kept for late subscribers, per job.
pub const REPLAY_FRAMES: usize = 20_000;
/// Frames a subscriber may fall behind before it is told it lagged.
pub const BROADCAST_FRAMES: usize = 1_024;
/// Feeds of finished jobs kept in memory (the oldest go first).
const FINISHED_FEEDS: usize = 64;

/// One published frame: its sequence number, its JSON text, and what the feed's readers need
/// to know of it without parsing the text.
#[derive(Clone, Debug)]
pub struct Published {
    /// Sequence number in the feed, from 1.
    pub seq: u64,
    /// The frame as JSON.
    pub text: Arc<str>,
    /// Whether it is the job's final status.
    pub last: bool,
    /// Its prototype time (s), where it has one.
    pub time_s: Option<f64>,
    /// Its kind.
    pub kind: FrameKind,
}

impl Published {
    /// The frame, read back from its text.
    pub fn frame(&self) -> Option<Frame> {
        serde_json::from_str(&self.text).ok()
    }
}

/// The feed of one job.
pub struct Feed {
    inner: Mutex<FeedInner>,
    tx: broadcast::Sender<Published>,
}

struct FeedInner {
    seq: u64,
    replay: VecDeque<Published>,
    /// The latest `structure` and `fluid` frames: snapshots, of which a late subscriber needs
    /// only the last (kept out of `replay`, so they do not crowd the probes out of it).
    snapshots: [Option<Published>; 2],
    closed: bool,
}

impl Feed {
    fn new() -> Self {
        Feed {
            inner: Mutex::new(FeedInner {
                seq: 0,
                replay: VecDeque::new(),
                snapshots: [None, None],
                closed: false,
            }),
            tx: broadcast::channel(BROADCAST_FRAMES).0,
        }
    }

    /// Publishes a frame.
    pub fn publish(&self, frame: &Frame) {
        self.publish_text(frame, frame.to_json());
    }

    /// Publishes a frame with its JSON text (made once by whoever has it already).
    pub fn publish_text(&self, frame: &Frame, text: String) {
        let mut g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        g.seq += 1;
        let f = Published {
            seq: g.seq,
            text: Arc::from(text),
            last: frame.is_final_status(),
            time_s: frame.time_s(),
            kind: frame.kind(),
        };
        match f.kind {
            FrameKind::Structure => g.snapshots[0] = Some(f.clone()),
            FrameKind::Fluid => g.snapshots[1] = Some(f.clone()),
            _ => {
                if g.replay.len() == REPLAY_FRAMES {
                    g.replay.pop_front();
                }
                g.replay.push_back(f.clone());
            }
        }
        // no receivers is fine
        let _ = self.tx.send(f);
    }

    /// Publishes the last frame (the final status) and marks the feed closed.
    pub fn close(&self, frame: &Frame) {
        self.publish(frame);
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).closed = true;
    }

    /// Marks the feed closed (after its final status).
    fn mark_closed(&self) {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).closed = true;
    }

    /// The frames so far (the latest structure and fluid snapshots among them), in order,
    /// whether the feed is closed, and a receiver for the ones to come (taken together, so
    /// that nothing falls between them).
    pub fn subscribe(&self) -> (Vec<Published>, bool, broadcast::Receiver<Published>) {
        let g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let rx = self.tx.subscribe();
        let mut frames: Vec<Published> = g.replay.iter().cloned().collect();
        for s in g.snapshots.iter().flatten() {
            let at = frames.partition_point(|f| f.seq < s.seq);
            frames.insert(at, s.clone());
        }
        (frames, g.closed, rx)
    }

    /// Connected subscribers.
    pub fn subscribers(&self) -> usize {
        self.tx.receiver_count()
    }
}

/// The feeds of this process's jobs.
#[derive(Default)]
pub struct Hub {
    feeds: Mutex<HubInner>,
}

#[derive(Default)]
struct HubInner {
    map: HashMap<Uuid, Arc<Feed>>,
    finished: VecDeque<Uuid>,
}

impl Hub {
    /// The feed of a job, made when missing.
    pub fn open(&self, id: Uuid) -> Arc<Feed> {
        let mut g = self.feeds.lock().unwrap_or_else(|e| e.into_inner());
        g.map
            .entry(id)
            .or_insert_with(|| Arc::new(Feed::new()))
            .clone()
    }

    /// The feed of a job, when this process has one.
    pub fn get(&self, id: Uuid) -> Option<Arc<Feed>> {
        let g = self.feeds.lock().unwrap_or_else(|e| e.into_inner());
        g.map.get(&id).cloned()
    }

    /// Keeps a finished job's feed among the last few.
    pub fn retire(&self, id: Uuid) {
        let mut g = self.feeds.lock().unwrap_or_else(|e| e.into_inner());
        g.finished.push_back(id);
        while g.finished.len() > FINISHED_FEEDS {
            if let Some(old) = g.finished.pop_front() {
                g.map.remove(&old);
            }
        }
    }

    /// Subscribers over all feeds.
    pub fn subscribers(&self) -> usize {
        let g = self.feeds.lock().unwrap_or_else(|e| e.into_inner());
        g.map.values().map(|f| f.subscribers()).sum()
    }
}

/// Frames queued for the other nodes; a frame that finds the queue full is dropped.
const RELAY_QUEUE: usize = 4096;

/// The frames of this node's jobs on their way to the API nodes elsewhere (PostgreSQL only):
/// probe, event and status frames travel in `NOTIFY levee_frames`; a particle frame, too large
/// for a notification, is written to the job folder (`live/particles.json`, shared by the
/// nodes) and the notification only says that it is there. Sending never waits: when the
/// queue is full the frame is dropped, and the other nodes' subscribers see a gap.
#[derive(Clone, Default)]
pub struct Relay {
    tx: Option<mpsc::Sender<(Uuid, String, bool)>>,
}

impl Relay {
    /// Starts relaying through `store` when it carries frames between nodes.
    pub fn start(store: Arc<dyn JobStore>, node: String, jobs_dir: std::path::PathBuf) -> Relay {
        if store.relayed().is_none() {
            return Relay::default();
        }
        let (tx, mut rx) = mpsc::channel::<(Uuid, String, bool)>(RELAY_QUEUE);
        tokio::spawn(async move {
            while let Some((job, text, particles)) = rx.recv().await {
                let payload = if particles {
                    let dir = jobs_dir.join(job.to_string()).join("live");
                    let tmp = dir.join("particles.json.tmp");
                    let wrote = async {
                        tokio::fs::create_dir_all(&dir).await?;
                        tokio::fs::write(&tmp, text.as_bytes()).await?;
                        tokio::fs::rename(&tmp, dir.join("particles.json")).await
                    };
                    if wrote.await.is_err() {
                        continue;
                    }
                    json!({ "node": node, "job": job, "particles_file": true }).to_string()
                } else {
                    format!(
                        "{{\"node\":{},\"job\":\"{job}\",\"frame\":{text}}}",
                        Value::String(node.clone())
                    )
                };
                if payload.len() > RELAY_MAX_BYTES {
                    continue;
                }
                if let Err(e) = store.relay(&payload).await {
                    eprintln!(
                        "levee: relaying a live frame of job {job}: {}",
                        crate::tools::error::report(&e)
                    );
                }
            }
        });
        Relay { tx: Some(tx) }
    }

    /// Whether frames go anywhere.
    pub fn enabled(&self) -> bool {
        self.tx.is_some()
    }

    /// Queues a frame of `job` (`particles`: a particle frame).
    pub fn send(&self, job: Uuid, text: String, particles: bool) {
        if let Some(tx) = &self.tx {
            let _ = tx.try_send((job, text, particles));
        }
    }
}

/// Feeds this node's hub with the frames other nodes relay: each goes into its job's feed (a
/// final status closes it), particle frames are read from the shared job folder. Frames of
/// this node's own jobs are skipped (they are in the hub already).
pub fn receive_relayed(
    store: &Arc<dyn JobStore>,
    hub: Arc<Hub>,
    node: String,
    jobs_dir: std::path::PathBuf,
) {
    let Some(mut rx) = store.relayed() else {
        return;
    };
    tokio::spawn(async move {
        loop {
            let payload = match rx.recv().await {
                Ok(p) => p,
                Err(broadcast::error::RecvError::Lagged(_)) => continue,
                Err(broadcast::error::RecvError::Closed) => return,
            };
            let Ok(v) = serde_json::from_str::<Value>(&payload) else {
                continue;
            };
            if v["node"].as_str() == Some(node.as_str()) {
                continue;
            }
            let Some(job) = v["job"].as_str().and_then(|j| Uuid::parse_str(j).ok()) else {
                continue;
            };
            let text = if v["particles_file"] == true {
                let f = jobs_dir
                    .join(job.to_string())
                    .join("live")
                    .join("particles.json");
                match tokio::fs::read_to_string(f).await {
                    Ok(t) => t,
                    Err(_) => continue,
                }
            } else {
                v["frame"].to_string()
            };
            let Ok(frame) = serde_json::from_str::<Frame>(&text) else {
                continue;
            };
            let feed = hub.open(job);
            let last = frame.is_final_status();
            feed.publish_text(&frame, text);
            if last {
                feed.mark_closed();
                hub.retire(job);
            }
        }
    });
}
