//! The JSON documents the service sends about jobs, in one place for the handlers that answer
//! with them and the workers that POST them to callback subscribers: links (OGC API Common),
//! the OGC `statusInfo` and the results document. Built from typed rows, never from stored
//! strings. Every href is absolute: `base` (`scheme://host[/prefix]`, what the request or
//! `--public-url` gives) followed by the resource's path.

use serde::Serialize;
use serde_json::{json, Map, Value};
use utoipa::ToSchema;

use super::store::{JobRow, JobStatus, ResultRow};

/// A link (OGC API Common).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Link {
    pub href: String,
    pub rel: String,
    #[serde(rename = "type", skip_serializing_if = "Option::is_none")]
    pub media_type: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub title: Option<String>,
}

impl Link {
    pub fn new(href: impl Into<String>, rel: &str, media_type: Option<&str>) -> Self {
        Link {
            href: href.into(),
            rel: rel.to_string(),
            media_type: media_type.map(str::to_string),
            title: None,
        }
    }
}

/// OGC API - Processes `statusInfo`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StatusInfo {
    #[serde(rename = "processID")]
    pub process_id: String,
    /// Always "process".
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(rename = "jobID")]
    pub job_id: String,
    pub status: JobStatus,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// Percent done, 0-100.
    pub progress: u8,
    /// What the job is doing (extension).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    pub priority: i64,
    pub attempts: i64,
    pub created: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub started: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finished: Option<String>,
    pub updated: String,
    /// The quality preset the job runs (extension; restore-tv's `quality` input).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quality: Option<crate::presets::Quality>,
    /// The preset's expected wall time in seconds for the capture's frame on the reference
    /// machine of docs/scaling.md: the default preset's time fitted to that page's frame sizes,
    /// scaled by the preset's measured ratio to it and by the channels (extension).
    #[serde(rename = "expectedSeconds", skip_serializing_if = "Option::is_none")]
    pub expected_seconds: Option<f64>,
    pub links: Vec<Link>,
}

/// A job's progress fraction as the whole percent `statusInfo` reports.
pub fn percent(progress: f64) -> u8 {
    (progress.clamp(0.0, 1.0) * 100.0).round() as u8
}

impl StatusInfo {
    /// The statusInfo of job `j`, its links under `base`.
    pub fn of(j: &JobRow, base: &str) -> Self {
        let base = format!("{base}/jobs/{}", j.id);
        let expected = j.inputs.quality.zip(j.inputs.expected_seconds);
        let mut links = vec![
            Link::new(&base, "self", Some("application/json")),
            Link::new(
                format!("{base}/events"),
                "monitor",
                Some("text/event-stream"),
            ),
        ];
        if j.status == JobStatus::Successful {
            links.push(Link::new(
                format!("{base}/results"),
                "http://www.opengis.net/def/rel/ogc/1.0/results",
                Some("application/json"),
            ));
        }
        StatusInfo {
            process_id: j.process.id().to_string(),
            kind: "process".into(),
            job_id: j.id.clone(),
            status: j.status,
            message: j.message.clone().or_else(|| {
                expected.map(|(q, secs)| {
                    format!(
                        "quality {}: expected about {secs:.2} s on the reference machine",
                        q.as_str()
                    )
                })
            }),
            progress: percent(j.progress),
            stage: j.stage.clone(),
            priority: j.priority,
            attempts: j.attempts,
            created: j.created_at.clone(),
            started: j.started_at.clone(),
            finished: j.finished_at.clone(),
            updated: j.updated_at.clone(),
            quality: expected.map(|e| e.0),
            expected_seconds: expected.map(|e| e.1),
            links,
        }
    }
}

/// The statusInfo of `job` as JSON (a callback's body).
pub fn status_document(job: &JobRow, base: &str) -> Value {
    serde_json::to_value(StatusInfo::of(job, base)).expect("status serialises")
}

/// The results document of a successful job: output name -> link (href, type, sha256, size),
/// and `provenance` inline. What `GET /jobs/{id}/results` answers and the `successUri`
/// callback receives.
pub fn results_document(job: &JobRow, results: &[ResultRow], base: &str) -> Value {
    let id = &job.id;
    let mut doc = Map::new();
    for r in results {
        doc.insert(
            r.name.clone(),
            json!({"href": format!("{base}/jobs/{id}/results/{}", r.name), "type": r.media_type, "sha256": r.sha256, "size": r.size}),
        );
    }
    let provenance = job.provenance.clone().unwrap_or(Value::Null);
    doc.insert("provenance".into(), json!({"href": format!("{base}/jobs/{id}/provenance"), "type": "application/json", "value": provenance}));
    Value::Object(doc)
}
