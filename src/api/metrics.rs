//! Prometheus metrics: request latency histograms (REST by route, gRPC by method), jobs by
//! state and kind, and queue depth. Job figures are read from the store at scrape time, so they
//! are right even after a restart.

use std::sync::Mutex;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::store::{JobState, Store};

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct HttpLabels {
    pub method: String,
    pub route: String,
    pub status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct GrpcLabels {
    pub method: String,
    pub status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct JobLabels {
    pub state: String,
    pub kind: String,
}

fn latency() -> Histogram {
    Histogram::new(exponential_buckets(0.0005, 2.0, 18))
}

pub struct Metrics {
    registry: Mutex<Registry>,
    pub http: Family<HttpLabels, Histogram, fn() -> Histogram>,
    pub grpc: Family<GrpcLabels, Histogram, fn() -> Histogram>,
    jobs: Family<JobLabels, Gauge>,
    queue_depth: Gauge,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::default();
        let http = Family::<HttpLabels, Histogram, fn() -> Histogram>::new_with_constructor(latency as fn() -> Histogram);
        let grpc = Family::<GrpcLabels, Histogram, fn() -> Histogram>::new_with_constructor(latency as fn() -> Histogram);
        let jobs = Family::<JobLabels, Gauge>::default();
        let queue_depth = Gauge::default();
        registry.register("gg_http_request_duration_seconds", "REST request latency", http.clone());
        registry.register("gg_grpc_request_duration_seconds", "gRPC request latency (to the response head)", grpc.clone());
        registry.register("gg_jobs", "Jobs by state and kind", jobs.clone());
        registry.register("gg_queue_depth", "Jobs queued or running", queue_depth.clone());
        Metrics { registry: Mutex::new(registry), http, grpc, jobs, queue_depth }
    }
}

impl Metrics {
    /// Refreshes the job gauges from the store and renders the text exposition format.
    pub async fn render(&self, store: &Store, kinds: &[&str]) -> Result<String, crate::store::StoreError> {
        let counts = store.job_counts().await?;
        let depth = store.queue_depth().await?;
        self.jobs.clear();
        for state in JobState::ALL {
            for kind in kinds {
                self.jobs.get_or_create(&JobLabels { state: state.as_str().into(), kind: (*kind).into() }).set(0);
            }
        }
        for (state, kind, n) in counts {
            self.jobs.get_or_create(&JobLabels { state: state.as_str().into(), kind }).set(n as i64);
        }
        self.queue_depth.set(depth as i64);
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry.lock().expect("metrics registry"))
            .expect("writing to a String cannot fail");
        Ok(out)
    }
}
