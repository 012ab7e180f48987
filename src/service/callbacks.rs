//! OGC API - Processes callbacks (conformance class `callback`). An execute request may carry
//! `"subscriber": {"successUri": ..., "inProgressUri": ..., "failedUri": ...}`; it is stored with
//! the job (so a job re-queued after a restart still notifies), and the workers then POST, as
//! JSON, the job's `statusInfo` to `inProgressUri` when it starts running, the results document
//! (as `GET /jobs/{id}/results` answers) to `successUri` when it succeeds and the `statusInfo` to
//! `failedUri` when it fails.
//!
//! Delivery never blocks or fails a job: each notification is a background task with a timeout
//! per attempt and a few retries with exponential backoff (on a connection error, a timeout, a
//! 408, 429 or 5xx), logged with tracing. A receiver that answers another 4xx refused it: that
//! is logged and not retried. Notifications are best effort: one still being retried when the
//! server stops is dropped.

use std::time::Duration;

use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use super::problem::Problem;

/// Longest callback URI accepted.
const MAX_URI_LEN: usize = 2048;
/// Time one delivery attempt may take (connect, send, answer).
const ATTEMPT_TIMEOUT: Duration = Duration::from_secs(10);
/// Attempts per notification in all.
const ATTEMPTS: u32 = 4;
/// Delay before the first retry; doubled after each further failure (0.25 s, 0.5 s, 1 s).
const FIRST_RETRY: Duration = Duration::from_millis(250);

/// The callback URIs of a job (OGC `subscriber`). Each is an http or https URL with a host, at
/// most [`MAX_URI_LEN`] characters; the schema's pattern states a plain subset of those (the
/// server accepts any such URL).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Subscriber {
    /// Receives the results document when the job succeeds.
    #[serde(rename = "successUri")]
    #[schema(
        format = "uri",
        max_length = 2048,
        pattern = r"^https?://[a-z0-9]([a-z0-9.-]{0,60}[a-z0-9])?(:[0-9]{1,4})?(/[A-Za-z0-9._~/-]*)?$"
    )]
    pub success_uri: String,
    /// Receives the statusInfo when the job starts running.
    #[serde(
        rename = "inProgressUri",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    #[schema(
        format = "uri",
        max_length = 2048,
        pattern = r"^https?://[a-z0-9]([a-z0-9.-]{0,60}[a-z0-9])?(:[0-9]{1,4})?(/[A-Za-z0-9._~/-]*)?$"
    )]
    pub in_progress_uri: Option<String>,
    /// Receives the statusInfo when the job fails.
    #[serde(rename = "failedUri", default, skip_serializing_if = "Option::is_none")]
    #[schema(
        format = "uri",
        max_length = 2048,
        pattern = r"^https?://[a-z0-9]([a-z0-9.-]{0,60}[a-z0-9])?(:[0-9]{1,4})?(/[A-Za-z0-9._~/-]*)?$"
    )]
    pub failed_uri: Option<String>,
}

/// A 400 naming the subscriber field that is wrong.
fn subscriber_problem(field: &str, detail: impl Into<String>) -> Problem {
    Problem::bad_request("invalid-subscriber", detail).at("body", format!("subscriber.{field}"))
}

/// Checks one callback URI: an absolute http or https URL with a host.
fn check_uri(field: &str, v: &Value) -> Result<String, Problem> {
    let Value::String(s) = v else {
        return Err(subscriber_problem(
            field,
            format!("subscriber.{field} must be a URI string, not {v}"),
        ));
    };
    if s.len() > MAX_URI_LEN {
        return Err(subscriber_problem(
            field,
            format!("subscriber.{field} is longer than {MAX_URI_LEN} characters"),
        ));
    }
    let url = reqwest::Url::parse(s).map_err(|e| {
        subscriber_problem(
            field,
            format!("subscriber.{field} is not an absolute URI: {e}"),
        )
    })?;
    if !matches!(url.scheme(), "http" | "https") || url.host_str().is_none_or(str::is_empty) {
        return Err(subscriber_problem(
            field,
            format!("subscriber.{field} must be an http or https URL with a host, not '{s}'"),
        ));
    }
    Ok(s.clone())
}

impl Subscriber {
    /// Reads an execute request's `subscriber`, naming the field that is wrong: an object with
    /// `successUri` (required, as in the OGC schema) and optionally `inProgressUri` and
    /// `failedUri`, each an http or https URL.
    pub fn parse(v: &Value) -> Result<Self, Problem> {
        let Value::Object(obj) = v else {
            return Err(Problem::bad_request(
                "invalid-subscriber",
                format!("subscriber must be an object of callback URIs, not {v}"),
            )
            .at("body", "subscriber"));
        };
        const FIELDS: [&str; 3] = ["successUri", "inProgressUri", "failedUri"];
        if let Some(unknown) = obj.keys().find(|k| !FIELDS.contains(&k.as_str())) {
            return Err(subscriber_problem(
                unknown,
                format!("subscriber has no field '{unknown}' (fields: {FIELDS:?})"),
            ));
        }
        // null is absent, as for the inputs.
        let optional = |field: &str| {
            obj.get(field)
                .filter(|v| !v.is_null())
                .map(|v| check_uri(field, v))
                .transpose()
        };
        Ok(Subscriber {
            success_uri: match obj.get("successUri") {
                Some(v) => check_uri("successUri", v)?,
                None => {
                    return Err(subscriber_problem(
                        "successUri",
                        "subscriber.successUri is required",
                    ))
                }
            },
            in_progress_uri: optional("inProgressUri")?,
            failed_uri: optional("failedUri")?,
        })
    }
}

/// Which notification of a job.
#[derive(Debug, Clone, Copy)]
pub enum Event {
    InProgress,
    Success,
    Failed,
}

impl Event {
    fn name(self) -> &'static str {
        match self {
            Event::InProgress => "inProgressUri",
            Event::Success => "successUri",
            Event::Failed => "failedUri",
        }
    }

    /// The subscriber's URI for this event, if it gave one.
    pub fn uri(self, subscriber: &Subscriber) -> Option<&str> {
        match self {
            Event::InProgress => subscriber.in_progress_uri.as_deref(),
            Event::Success => Some(&subscriber.success_uri),
            Event::Failed => subscriber.failed_uri.as_deref(),
        }
    }
}

/// Sends notifications in the background.
#[derive(Clone)]
pub struct Notifier {
    http: reqwest::Client,
}

impl Notifier {
    /// A notifier whose requests time out after [`ATTEMPT_TIMEOUT`] and follow no redirect.
    pub fn new() -> Result<Self, reqwest::Error> {
        let http = reqwest::Client::builder()
            .timeout(ATTEMPT_TIMEOUT)
            .redirect(reqwest::redirect::Policy::none())
            .user_agent(concat!("svdeblur/", env!("CARGO_PKG_VERSION")))
            .build()?;
        Ok(Notifier { http })
    }

    /// POSTs `body` to the subscriber's URI for `event` of `job`, if it gave one, from a
    /// background task; returns at once.
    pub fn notify(&self, job: &str, subscriber: &Subscriber, event: Event, body: Value) {
        let Some(uri) = event.uri(subscriber) else {
            return;
        };
        let (http, uri, job) = (self.http.clone(), uri.to_string(), job.to_string());
        tokio::spawn(async move { deliver(&http, &job, event, &uri, &body).await });
    }
}

/// Whether a failed attempt is worth repeating.
fn transient(status: StatusCode) -> bool {
    status.is_server_error()
        || status == StatusCode::REQUEST_TIMEOUT
        || status == StatusCode::TOO_MANY_REQUESTS
}

/// Delivers one notification with retries, logging the outcome.
async fn deliver(http: &reqwest::Client, job: &str, event: Event, uri: &str, body: &Value) {
    let callback = event.name();
    let mut delay = FIRST_RETRY;
    for attempt in 1..=ATTEMPTS {
        let error = match http.post(uri).json(body).send().await {
            Ok(r) if r.status().is_success() => {
                tracing::info!(%job, callback, %uri, attempt, "callback delivered");
                return;
            }
            Ok(r) if !transient(r.status()) => {
                tracing::warn!(%job, callback, %uri, status = %r.status(), "callback refused by the receiver; not retried");
                return;
            }
            Ok(r) => format!("answered {}", r.status()),
            Err(e) => e.to_string(),
        };
        if attempt == ATTEMPTS {
            tracing::error!(%job, callback, %uri, attempts = ATTEMPTS, "callback not delivered: {error}");
            return;
        }
        tracing::warn!(%job, callback, %uri, attempt, "callback attempt failed: {error}; retrying in {delay:?}");
        tokio::time::sleep(delay).await;
        delay *= 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_subscriber_round_trips_through_its_stored_form() {
        let s = Subscriber::parse(
            &json!({"successUri": "https://a.example/ok", "failedUri": "http://10.0.0.1:9/f"}),
        )
        .unwrap();
        assert_eq!(s.in_progress_uri, None);
        let stored = crate::service::store::codec::encode_subscriber(&s);
        assert_eq!(serde_json::from_str::<Subscriber>(&stored).unwrap(), s);
    }

    #[test]
    fn bad_subscribers_name_their_field() {
        for (v, location) in [
            (json!("http://a/"), "subscriber"),
            (json!({}), "subscriber.successUri"),
            (json!({"successUri": "ftp://a/x"}), "subscriber.successUri"),
            (json!({"successUri": "/relative"}), "subscriber.successUri"),
            (json!({"successUri": 3}), "subscriber.successUri"),
            (
                json!({"successUri": "http://a/", "failedUri": "file:///etc/passwd"}),
                "subscriber.failedUri",
            ),
            (
                json!({"successUri": "http://a/", "inProgressUri": "mailto:x@y"}),
                "subscriber.inProgressUri",
            ),
            (
                json!({"successUri": "http://a/", "doneUri": "http://a/"}),
                "subscriber.doneUri",
            ),
        ] {
            let p = Subscriber::parse(&v).unwrap_err();
            assert_eq!(p.status, 400, "{v}");
            assert_eq!(p.location.as_deref(), Some(location), "{v}: {}", p.detail);
        }
    }
}
