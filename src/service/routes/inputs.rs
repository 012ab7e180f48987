//! The capture an execute request gives itself (`image`, `psd`, `calibration`, `meta` by
//! reference or inline, instead of a stored `capture`), so that one request is a whole
//! restoration for a generic OGC client. References are fetched under the service's rules
//! ([`fetch`](crate::service::fetch)) into the same blob files as an upload, then stored by the
//! same commits as `POST /calibrations` and `POST /captures` ([`store_calibration`],
//! [`store_capture`]): one reader per format, one validation. What is refused is a 400 naming
//! the input and its pointer (`inputs.image.href`).

use std::collections::BTreeMap;

use axum::http::StatusCode;
use serde_json::{Map, Value};

use super::base::BaseUrl;
use super::calibrations::store_calibration;
use super::captures::{store_capture, NewCapture};
use crate::service::blobs::PendingBlob;
use crate::service::fetch::{self, FetchError, FetchPolicy};
use crate::service::problem::{io_problem, Problem};
use crate::service::processes::{CalibrationInput, GivenCapture, JsonInput, Reference};
use crate::service::state::AppState;
use crate::service::store::CaptureRow;

/// What the origin of an inline input is recorded as.
pub const INLINE: &str = "inline";

/// A refused reference, as the problem of input `pointer` (`image.href`).
fn fetch_problem(pointer: &str, href: &str, e: &FetchError) -> Problem {
    Problem::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        e.kind(),
        format!("inputs.{pointer} ({href}): {e}"),
    )
    .at("inputs", pointer)
}

/// A problem the shared readers or the commit found in input `pointer`, as a 422 naming it (a
/// server-side failure stays what it is).
fn as_input(p: Problem, pointer: &str) -> Problem {
    if p.status >= 500 {
        return p;
    }
    let within = match (&p.source, &p.location) {
        (_, Some(l)) if l != "size" && l != "header" && l != "part" => format!(" (at {l})"),
        _ => String::new(),
    };
    Problem::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        p.kind,
        format!("inputs.{pointer}: {}{within}", p.detail),
    )
    .at("inputs", pointer)
}

/// Fetches the file `reference` of input `name` into a blob file of at most `limit` bytes.
async fn fetch_file(
    state: &AppState,
    policy: &FetchPolicy,
    name: &str,
    reference: &Reference,
    limit: u64,
) -> Result<(PendingBlob, fetch::Fetched), Problem> {
    let pointer = format!("{name}.href");
    let mut w = state
        .blobs
        .files()
        .writer()
        .map_err(|e| io_problem("creating an upload file", &e))?;
    let mut failed: Option<std::io::Error> = None;
    let fetched = {
        let mut sink = |chunk: &[u8]| {
            tokio::task::block_in_place(|| w.write(chunk)).map_err(|e| {
                let text = e.to_string();
                failed = Some(e);
                text
            })
        };
        fetch::fetch(policy, &reference.href, limit, &mut sink).await
    };
    let fetched = match (fetched, failed) {
        (Err(FetchError::Sink(_)), Some(e)) => return Err(io_problem("storing an input", &e)),
        (Err(e), _) => return Err(fetch_problem(&pointer, &reference.href, &e)),
        (Ok(f), _) => f,
    };
    let blob = tokio::task::spawn_blocking(move || w.finish())
        .await
        .map_err(|e| Problem::internal(format!("storing task: {e}")))?
        .map_err(|e| io_problem("storing an input", &e))?;
    Ok((blob, fetched))
}

/// The JSON document of input `name` (inline, or fetched: at most `--max-json-bytes`), with the
/// pointer its problems name and its origin.
async fn json_document(
    policy: &FetchPolicy,
    limit: u64,
    name: &str,
    input: &JsonInput,
) -> Result<(Value, String, String), Problem> {
    match input {
        JsonInput::Inline(inline) => Ok((
            inline.value.clone(),
            format!("{name}.value"),
            INLINE.to_string(),
        )),
        JsonInput::Reference(r) => {
            let pointer = format!("{name}.href");
            let (bytes, fetched) = fetch::fetch_bytes(policy, &r.href, limit)
                .await
                .map_err(|e| fetch_problem(&pointer, &r.href, &e))?;
            let value: Value = serde_json::from_slice(&bytes).map_err(|e| {
                Problem::unprocessable(
                    "invalid-input",
                    format!(
                        "inputs.{pointer} ({}): not JSON: {e} (line {}, column {})",
                        r.href,
                        e.line(),
                        e.column()
                    ),
                )
                .at("inputs", pointer.clone())
            })?;
            Ok((value, pointer, fetched.url))
        }
    }
}

/// Fetches and stores the capture `given` in an execute request as a capture of `station`
/// (its calibration too when given as JSON), and returns the stored row.
pub async fn store_given_capture(
    state: &AppState,
    station: &str,
    base: &BaseUrl,
    given: &GivenCapture,
) -> Result<CaptureRow, Problem> {
    let cfg = &state.config;
    let policy = FetchPolicy::of(cfg);
    let mut origins = BTreeMap::new();

    // The calibration first: it is the smallest, and the capture is checked against it.
    let (calibration_id, calibration_pointer) = match &given.calibration {
        CalibrationInput::Stored(id) => {
            origins.insert("calibration".to_string(), format!("calibration {id}"));
            (id.clone(), "calibration".to_string())
        }
        CalibrationInput::Json(input) => {
            let (value, pointer, origin) =
                json_document(&policy, cfg.max_json_bytes, "calibration", input).await?;
            let text = serde_json::to_string(&value).expect("JSON serialises");
            let stored = store_calibration(state, station, base, &text, None)
                .await
                .map_err(|p| as_input(p, &pointer))?;
            origins.insert("calibration".to_string(), origin);
            (stored.row.id, pointer)
        }
    };

    let (meta, meta_pointer) = match &given.meta {
        None => (Map::new(), "meta".to_string()),
        Some(input) => {
            let (value, pointer, origin) =
                json_document(&policy, cfg.max_json_bytes, "meta", input).await?;
            let Value::Object(meta) = value else {
                return Err(Problem::unprocessable(
                    "invalid-meta",
                    format!("inputs.{pointer}: the capture metadata must be a JSON object"),
                )
                .at("inputs", pointer));
            };
            if meta.contains_key("calibration_id") {
                return Err(Problem::unprocessable(
                    "invalid-meta",
                    format!(
                        "inputs.{pointer}: calibration_id has no place here: give the calibration as inputs.calibration"
                    ),
                )
                .at("inputs", pointer));
            }
            origins.insert("meta".to_string(), origin);
            (meta, pointer)
        }
    };

    let (image, image_fetched) = fetch_file(
        state,
        &policy,
        "image",
        &given.image,
        cfg.max_image_bytes.min(cfg.max_body_bytes),
    )
    .await?;
    let (psd, psd_fetched) = fetch_file(
        state,
        &policy,
        "psd",
        &given.psd,
        cfg.max_psd_bytes.min(cfg.max_body_bytes),
    )
    .await?;
    origins.insert("image".to_string(), image_fetched.url);
    origins.insert("psd".to_string(), psd_fetched.url);

    let new = NewCapture {
        image,
        image_name: image_fetched.file_name,
        psd,
        calibration_id,
        meta,
        origins,
    };
    let stored = store_capture(state, station, base, new, None)
        .await
        .map_err(|p| {
            // Which input the shared readers' problem is in, by the part they name.
            let pointer = match (p.source.as_deref(), p.location.as_deref()) {
                (Some("psd"), _) => "psd.href".to_string(),
                (Some("meta"), Some("calibration_id")) | (Some("calibration"), _) => {
                    calibration_pointer.clone()
                }
                (Some("meta"), _) => meta_pointer.clone(),
                _ => "image.href".to_string(),
            };
            as_input(p, &pointer)
        })?;
    Ok(stored.row)
}
