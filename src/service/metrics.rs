//! The node's Prometheus metrics, named by Prometheus's rules and encoded by the
//! `prometheus-client` crate (OpenMetrics text): counters end in `_total`, durations are
//! histograms in seconds, and `svdeblur_build_info` says which build answers.
//!
//! - `svdeblur_jobs_finished_total{process,outcome}` and
//!   `svdeblur_job_duration_seconds{process,outcome}`: jobs this node finished since it started
//!   (`outcome` is `successful` or `failed`), counted by the worker that recorded the end.
//! - `svdeblur_http_requests_total{method,route,status}` and
//!   `svdeblur_http_request_duration_seconds{method,route}`: every request this node answered,
//!   by its route's template (`/jobs/{id}`, never the id, so the series stay few; a request that
//!   matched no route is `unmatched`).
//! - `svdeblur_jobs{status}` and `svdeblur_queue_depth`: the jobs of the whole service (every
//!   station, every node) by status, read from the store at each scrape; `svdeblur_workers_busy`:
//!   jobs running on this node.
//!
//! The numbers are the service's, not a station's, so who may read them is a setting of its
//! own (`--metrics-token`, `--metrics-bind`; see `auth::metrics_access`).

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::metrics::info::Info;
use prometheus_client::registry::{Registry, Unit};

use super::store::JobStatus;

/// The media type of the exposition (OpenMetrics text, which Prometheus scrapes).
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// A finished job's labels.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct JobLabels {
    process: String,
    outcome: String,
}

/// An answered request's labels.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    method: String,
    route: String,
    status: u16,
}

/// A request duration's labels.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabels {
    method: String,
    route: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabels {
    status: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct BuildLabels {
    version: String,
    commit: String,
}

/// Job durations: 0.1 s to about 7 h, doubling.
fn job_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.1, 2.0, 18))
}

/// Request durations: 1 ms to about 33 s, doubling.
fn request_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.001, 2.0, 16))
}

/// The metrics of one node.
pub struct Metrics {
    registry: Registry,
    jobs_finished: Family<JobLabels, Counter>,
    job_duration: Family<JobLabels, Histogram, fn() -> Histogram>,
    requests: Family<RequestLabels, Counter>,
    request_duration: Family<RouteLabels, Histogram, fn() -> Histogram>,
    jobs: Family<StatusLabels, Gauge>,
    queue_depth: Gauge,
    workers_busy: Gauge,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("svdeblur");
        let jobs_finished = Family::<JobLabels, Counter>::default();
        let job_duration: Family<JobLabels, Histogram, fn() -> Histogram> =
            Family::new_with_constructor(job_histogram);
        let requests = Family::<RequestLabels, Counter>::default();
        let request_duration: Family<RouteLabels, Histogram, fn() -> Histogram> =
            Family::new_with_constructor(request_histogram);
        let jobs = Family::<StatusLabels, Gauge>::default();
        let queue_depth = Gauge::default();
        let workers_busy = Gauge::default();
        registry.register(
            "build",
            "The build answering: crate version and git commit.",
            Info::new(BuildLabels {
                version: env!("CARGO_PKG_VERSION").into(),
                commit: env!("SVDEBLUR_GIT_COMMIT").into(),
            }),
        );
        registry.register(
            "jobs_finished",
            "Jobs this node finished since it started, by process and outcome.",
            jobs_finished.clone(),
        );
        registry.register_with_unit(
            "job_duration",
            "Wall time of the jobs this node finished, from claim to recorded end.",
            Unit::Seconds,
            job_duration.clone(),
        );
        registry.register(
            "http_requests",
            "HTTP requests this node answered, by method, route template and status.",
            requests.clone(),
        );
        registry.register_with_unit(
            "http_request_duration",
            "Time to the response's head of the HTTP requests this node answered.",
            Unit::Seconds,
            request_duration.clone(),
        );
        registry.register("jobs", "Jobs of the whole service by status.", jobs.clone());
        registry.register(
            "queue_depth",
            "Jobs accepted and waiting for a worker (whole service).",
            queue_depth.clone(),
        );
        registry.register(
            "workers_busy",
            "Jobs running on this node.",
            workers_busy.clone(),
        );
        Metrics {
            registry,
            jobs_finished,
            job_duration,
            requests,
            request_duration,
            jobs,
            queue_depth,
            workers_busy,
        }
    }

    /// A job this node finished (`successful` or `failed`), with its wall time.
    pub fn job_finished(&self, process: &str, status: JobStatus, elapsed: Duration) {
        let labels = JobLabels {
            process: process.to_string(),
            outcome: status.as_str().to_string(),
        };
        self.jobs_finished.get_or_create(&labels).inc();
        self.job_duration
            .get_or_create(&labels)
            .observe(elapsed.as_secs_f64());
    }

    /// A request this node answered; `route` is the matched route's template.
    pub fn request(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        self.requests
            .get_or_create(&RequestLabels {
                method: method.to_string(),
                route: route.to_string(),
                status,
            })
            .inc();
        self.request_duration
            .get_or_create(&RouteLabels {
                method: method.to_string(),
                route: route.to_string(),
            })
            .observe(elapsed.as_secs_f64());
    }

    /// The exposition, with the service's job counts (`counts`: status and number, as the
    /// store gives them) and this node's busy workers as of now.
    pub fn encode(&self, counts: &[(String, i64)], busy: usize) -> String {
        let count = |s: JobStatus| {
            counts
                .iter()
                .find(|(k, _)| k == s.as_str())
                .map_or(0, |(_, n)| *n)
        };
        for s in JobStatus::ALL {
            self.jobs
                .get_or_create(&StatusLabels {
                    status: s.as_str().to_string(),
                })
                .set(count(s));
        }
        self.queue_depth.set(count(JobStatus::Accepted));
        self.workers_busy
            .set(i64::try_from(busy).unwrap_or(i64::MAX));
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)
            .expect("writing to a String does not fail");
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The exposition follows Prometheus's naming rules: counters end in `_total`, the
    /// histograms in seconds carry `_bucket`, `_sum` and `_count`, the build is an info metric.
    #[test]
    fn names_follow_the_prometheus_rules() {
        let m = Metrics::new();
        m.job_finished("restore-tv", JobStatus::Successful, Duration::from_secs(3));
        m.job_finished("restore-tv", JobStatus::Failed, Duration::from_millis(200));
        m.request("GET", "/jobs/{id}", 200, Duration::from_millis(4));
        m.request("GET", "/jobs/{id}", 404, Duration::from_millis(1));
        let text = m.encode(&[("accepted".into(), 2), ("running".into(), 1)], 1);
        for line in [
            "svdeblur_jobs_finished_total{process=\"restore-tv\",outcome=\"successful\"} 1",
            "svdeblur_jobs_finished_total{process=\"restore-tv\",outcome=\"failed\"} 1",
            "svdeblur_job_duration_seconds_count{process=\"restore-tv\",outcome=\"successful\"} 1",
            "svdeblur_job_duration_seconds_sum{process=\"restore-tv\",outcome=\"successful\"} 3.0",
            "svdeblur_http_requests_total{method=\"GET\",route=\"/jobs/{id}\",status=\"200\"} 1",
            "svdeblur_http_requests_total{method=\"GET\",route=\"/jobs/{id}\",status=\"404\"} 1",
            "svdeblur_http_request_duration_seconds_count{method=\"GET\",route=\"/jobs/{id}\"} 2",
            "svdeblur_jobs{status=\"accepted\"} 2",
            "svdeblur_jobs{status=\"successful\"} 0",
            "svdeblur_queue_depth 2",
            "svdeblur_workers_busy 1",
            "# TYPE svdeblur_job_duration_seconds histogram",
            "# UNIT svdeblur_job_duration_seconds seconds",
            "# TYPE svdeblur_jobs_finished counter",
            "# TYPE svdeblur_build info",
        ] {
            assert!(text.contains(line), "missing {line:?} in\n{text}");
        }
        let build = text
            .lines()
            .find(|l| l.starts_with("svdeblur_build_info{"))
            .unwrap_or_else(|| panic!("no build_info in\n{text}"));
        assert!(
            build.contains(&format!("version=\"{}\"", env!("CARGO_PKG_VERSION"))),
            "{build}"
        );
        assert!(text.ends_with("# EOF\n"), "{text}");
        // Seconds, not milliseconds: the 3 s job is in the 3.2 s bucket, not below 1.6 s.
        let bucket = |le: &str| {
            text.lines()
                .find(|l| {
                    l.starts_with("svdeblur_job_duration_seconds_bucket{")
                        && l.contains("outcome=\"successful\"")
                        && l.contains(&format!("le=\"{le}\""))
                })
                .and_then(|l| l.rsplit(' ').next())
                .unwrap_or_else(|| panic!("no bucket le={le} in\n{text}"))
                .to_string()
        };
        assert_eq!(bucket("1.6"), "0");
        assert_eq!(bucket("3.2"), "1");
    }
}
