//! Live feeds of running jobs (DESIGN §3.3): each job's probe, event and status frames as JSON
//! text, kept in a bounded replay buffer for late subscribers and broadcast to the connected
//! ones. Publishing never waits: a subscriber that falls behind the broadcast buffer is told
//! how many frames it missed (`lagged`) and goes on from the newest.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use tokio::sync::broadcast;
use uuid::Uuid;

/// Frames kept for late subscribers, per job.
pub const REPLAY_FRAMES: usize = 20_000;
/// Frames a subscriber may fall behind before it is told it lagged.
pub const BROADCAST_FRAMES: usize = 1_024;
/// Feeds of finished jobs kept in memory (the oldest go first).
const FINISHED_FEEDS: usize = 64;

/// One frame: its sequence number and its JSON text.
pub type Frame = (u64, Arc<str>);

/// The feed of one job.
pub struct Feed {
    inner: Mutex<FeedInner>,
    tx: broadcast::Sender<Frame>,
}

struct FeedInner {
    seq: u64,
    replay: VecDeque<Frame>,
    closed: bool,
}

impl Feed {
    fn new() -> Self {
        Feed {
            inner: Mutex::new(FeedInner {
                seq: 0,
                replay: VecDeque::new(),
                closed: false,
            }),
            tx: broadcast::channel(BROADCAST_FRAMES).0,
        }
    }

    /// Publishes a frame (a JSON object with a `type`).
    pub fn publish(&self, text: String) {
        let mut g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        g.seq += 1;
        let f: Frame = (g.seq, Arc::from(text));
        if g.replay.len() == REPLAY_FRAMES {
            g.replay.pop_front();
        }
        g.replay.push_back(f.clone());
        // no receivers is fine
        let _ = self.tx.send(f);
    }

    /// Publishes the last frame (the final status) and marks the feed closed.
    pub fn close(&self, text: String) {
        self.publish(text);
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).closed = true;
    }

    /// The frames so far, whether the feed is closed, and a receiver for the ones to come
    /// (taken together, so that nothing falls between them).
    pub fn subscribe(&self) -> (Vec<Frame>, bool, broadcast::Receiver<Frame>) {
        let g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let rx = self.tx.subscribe();
        (g.replay.iter().cloned().collect(), g.closed, rx)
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
