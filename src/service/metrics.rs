//! `/metrics` (Prometheus text format): requests by route, jobs by status, queue wait, run
//! time, WebSocket clients and dropped live frames.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

type Labels = Vec<(String, String)>;

/// The service's metrics.
pub struct Metrics {
    registry: Registry,
    /// Requests by route, method and status code.
    pub requests: Family<Labels, Counter>,
    /// Jobs by status (set at each scrape from the store).
    pub jobs: Family<Labels, Gauge>,
    /// Seconds from submission to a worker's claim.
    pub queue_wait: Histogram,
    /// Seconds a simulation ran (per attempt).
    pub run_time: Histogram,
    /// WebSocket clients connected.
    pub ws_clients: Gauge,
    /// Live frames a slow WebSocket client missed.
    pub dropped_frames: Counter,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Registers the metrics.
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("levee");
        let requests = Family::<Labels, Counter>::default();
        registry.register("http_requests", "HTTP requests by route", requests.clone());
        let jobs = Family::<Labels, Gauge>::default();
        registry.register("jobs", "Jobs by status", jobs.clone());
        let queue_wait = Histogram::new(exponential_buckets(0.01, 4.0, 10));
        registry.register(
            "job_queue_wait_seconds",
            "Seconds from submission to claim",
            queue_wait.clone(),
        );
        let run_time = Histogram::new(exponential_buckets(1.0, 3.0, 10));
        registry.register(
            "job_run_seconds",
            "Seconds a simulation attempt ran",
            run_time.clone(),
        );
        let ws_clients = Gauge::default();
        registry.register(
            "websocket_clients",
            "WebSocket clients connected",
            ws_clients.clone(),
        );
        let dropped_frames = Counter::default();
        registry.register(
            "dropped_frames",
            "Live frames slow WebSocket clients missed",
            dropped_frames.clone(),
        );
        Metrics {
            registry,
            requests,
            jobs,
            queue_wait,
            run_time,
            ws_clients,
            dropped_frames,
        }
    }

    /// Counts one request.
    pub fn request(&self, route: &str, method: &str, status: u16) {
        self.requests
            .get_or_create(&vec![
                ("route".into(), route.into()),
                ("method".into(), method.into()),
                ("status".into(), status.to_string()),
            ])
            .inc();
    }

    /// The text exposition.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let _ = encode(&mut s, &self.registry);
        s
    }
}
