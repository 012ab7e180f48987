//! `POST /captures` (multipart `image`, `psd`, `meta`), `GET /captures/{id}` and
//! `DELETE /captures/{id}`. Parts stream to temporary files (hashed as they arrive, never held in
//! memory), are validated with the shared readers (`io::formats`, `io::image`; the image is
//! decoded strip by strip, one upload at a time, after its header passed the limits), then
//! committed into the blob store with the capture row ([`Blobs::commit`]) before the 201 is
//! sent ([`store_capture`], which an execute request that gives the capture's files by reference
//! goes through too). A retried upload with the same `Idempotency-Key` gets the first response
//! back.
//!
//! [`Blobs::commit`]: crate::service::blobs::Blobs::commit

use std::collections::BTreeMap;

use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::{Multipart, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use axum::routing;
use axum::Router;
use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use super::base::BaseUrl;
use super::{created_or_replay, idempotency_key, limited, replay_or_conflict};
use crate::io::formats::{self, Capture};
use crate::io::image;
use crate::service::auth::Station;
use crate::service::blobs::{BlobWriter, PendingBlob};
use crate::service::config::ServeArgs;
use crate::service::documents::Link;
use crate::service::problem::{io_problem, Json, Path, Problem};
use crate::service::state::AppState;
use crate::service::store::{
    BlobRef, CaptureDeletion, CaptureMeta, CaptureRow, Created, IdempotencyKey, Inserted,
};

/// The capture routes (upload bodies up to `--max-body-bytes`).
pub fn router(config: &ServeArgs) -> Router<AppState> {
    Router::new()
        .route(
            "/captures",
            limited(routing::post(create), config.max_body_bytes),
        )
        .route("/captures/{id}", routing::get(self::get).delete(delete))
}

/// The parts of a capture upload (for the API description: these three and no other; the
/// upload is read part by part, not through this type).
#[derive(ToSchema, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureUpload {
    /// The blurred image, PNG or TIFF (8/16-bit integer or 32-bit float).
    #[schema(value_type = String, format = Binary)]
    pub image: Vec<u8>,
    /// The PSD stream CSV: `t`, then `<id>.x`, `<id>.y` [, `<id>.sum`] or `<id>.i1`..`<id>.i4`.
    #[schema(value_type = String, format = Binary)]
    pub psd: Vec<u8>,
    /// JSON: `calibration_id`, optional `exposure_start_s`, `exposure_end_s`,
    /// `window_tolerance_s`, `tags` (object); other fields are kept and echoed in provenance.
    #[schema(value_type = Object)]
    pub meta: Value,
}

/// A stored capture.
#[derive(Debug, Serialize, ToSchema)]
pub struct CaptureInfo {
    pub id: String,
    pub calibration_id: String,
    #[schema(value_type = Object)]
    pub image: Value,
    #[schema(value_type = Object)]
    pub psd: Value,
    /// Exposure window in the stream's time base (absent bounds: the stream's ends).
    #[schema(value_type = Object)]
    pub exposure: Value,
    #[schema(value_type = Object)]
    pub tags: Value,
    pub created: String,
    pub links: Vec<Link>,
}

fn info(row: &CaptureRow, base: &BaseUrl) -> CaptureInfo {
    CaptureInfo {
        id: row.id.clone(),
        calibration_id: row.calibration_id.clone(),
        image: json!({"sha256": row.image_sha256, "name": row.image_name, "width": row.width, "height": row.height}),
        psd: json!({"sha256": row.psd_sha256, "samples": row.samples}),
        exposure: serde_json::to_value(&row.meta.capture).expect("a window serialises"),
        tags: Value::Object(row.meta.tags.clone()),
        created: row.created_at.clone(),
        links: vec![
            Link::new(
                base.href(&format!("/captures/{}", row.id)),
                "self",
                Some("application/json"),
            ),
            Link::new(
                base.href(&format!("/calibrations/{}", row.calibration_id)),
                "calibration",
                Some("application/json"),
            ),
        ],
    }
}

fn multipart_problem(e: MultipartError, limit: u64) -> Problem {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        Problem::too_large("body", limit)
    } else {
        Problem::bad_request(
            "invalid-multipart",
            format!("malformed multipart body: {}", e.body_text()),
        )
        .at("body", "multipart")
    }
}

/// Streams a file part into a blob writer, refusing it past `limit` bytes.
async fn stream_part(
    state: &AppState,
    mut field: Field<'_>,
    part: &str,
    limit: u64,
) -> Result<BlobWriter, Problem> {
    let mut w = state
        .blobs
        .files()
        .writer()
        .map_err(|e| io_problem("creating an upload file", &e))?;
    while let Some(chunk) = field
        .chunk()
        .await
        .map_err(|e| multipart_problem(e, state.config.max_body_bytes))?
    {
        if w.size() + chunk.len() as u64 > limit {
            return Err(Problem::too_large(part, limit));
        }
        tokio::task::block_in_place(|| w.write(&chunk))
            .map_err(|e| io_problem("writing an upload", &e))?;
    }
    Ok(w)
}

/// What the three parts were checked to be.
struct Checked {
    width: usize,
    height: usize,
    channels: usize,
    samples: usize,
}

fn meta_problem(location: &str, detail: impl Into<String>) -> Problem {
    Problem::unprocessable("invalid-meta", detail).at("meta", location)
}

/// Validates the stored parts against the calibration (on a blocking thread).
fn check_parts(
    image_path: &std::path::Path,
    image_name: &str,
    psd_path: &std::path::Path,
    calibration_doc: &str,
    capture: &Capture,
    window_tolerance_s: Option<f64>,
    limits: &image::ImageLimits,
) -> Result<Checked, Problem> {
    let calibration = formats::parse_calibration(calibration_doc, "calibration")?;
    formats::check_calibration_size(&calibration, limits, "calibration")?;
    let psd = std::fs::File::open(psd_path).map_err(|e| io_problem("reopening the upload", &e))?;
    let stream = formats::read_psd_csv(std::io::BufReader::new(psd), "psd", &calibration)?;
    // The window rule of the CLI and the jobs (`sensor::window`), with the server's tolerance
    // for a capture that gives none.
    capture
        .exposure_window(&stream, window_tolerance_s, "meta")
        .map_err(|e| match e {
            crate::Error::Input {
                location, message, ..
            } => meta_problem(&location, message),
            other => other.into(),
        })?;
    // Decoded strip by strip: an upload's pixels are never all in memory at once.
    let file =
        std::fs::File::open(image_path).map_err(|e| io_problem("reopening the upload", &e))?;
    let img = image::inspect_image(file, image_name, limits)?;
    let want = calibration.image;
    if (img.width, img.height) != (want.width as usize, want.height as usize) {
        return Err(Problem::unprocessable(
            "invalid-image",
            format!(
                "the image is {} x {} but its calibration is for {} x {}",
                img.width, img.height, want.width, want.height
            ),
        )
        .at("image", "size"));
    }
    Ok(Checked {
        width: img.width,
        height: img.height,
        channels: img.channels,
        samples: stream.len(),
    })
}

/// Splits `meta` into the calibration id and the rest (read by [`capture_meta`]).
fn parse_meta(bytes: &[u8]) -> Result<(String, Map<String, Value>), Problem> {
    let mut obj: Map<String, Value> = serde_json::from_slice(bytes).map_err(|e| {
        Problem::unprocessable("invalid-meta", format!("meta is not a JSON object: {e}"))
            .at("meta", format!("line {}, column {}", e.line(), e.column()))
    })?;
    let calibration_id = match obj.remove("calibration_id") {
        Some(Value::String(s)) => s,
        Some(other) => {
            return Err(meta_problem(
                "calibration_id",
                format!("meta.calibration_id must be a string, not {other}"),
            ))
        }
        None => {
            return Err(meta_problem(
                "calibration_id",
                "meta.calibration_id is required",
            ))
        }
    };
    Ok((calibration_id, obj))
}

/// Splits a capture's metadata (without its calibration id) into the exposure window (read by
/// `io::formats`) and the tags.
fn capture_meta(mut obj: Map<String, Value>) -> Result<(Capture, Map<String, Value>), Problem> {
    let tags = match obj.remove("tags") {
        None => Map::new(),
        Some(Value::Object(t)) => t,
        Some(other) => {
            return Err(meta_problem(
                "tags",
                format!("meta.tags must be an object, not {other}"),
            ))
        }
    };
    let capture = formats::parse_capture(&Value::Object(obj).to_string(), "meta")?;
    Ok((capture, tags))
}

/// A capture's files, written but not yet stored, and its metadata: what an upload or an
/// execute request that gives the capture itself hands to [`store_capture`].
pub struct NewCapture {
    pub image: PendingBlob,
    /// The image's file name (the readers tell PNG from TIFF by the content, and name it so).
    pub image_name: String,
    pub psd: PendingBlob,
    pub calibration_id: String,
    /// The metadata without `calibration_id`: exposure window, tolerance, tags, the rest.
    pub meta: Map<String, Value>,
    /// Where each input came from (see `CaptureMeta::origins`).
    pub origins: BTreeMap<String, String>,
}

/// A stored (or replayed) capture: the insert's outcome, the row, its `Location` and body.
pub struct StoredCapture {
    pub inserted: Inserted,
    pub row: CaptureRow,
    pub location: String,
    pub body: String,
}

/// THE capture commit: validates the files against the station's calibration with the shared
/// readers (one validation at a time) and stores them with the capture row owned by `station`
/// ([`Blobs::commit`]). Uploads and execute requests that give the capture both end here.
///
/// [`Blobs::commit`]: crate::service::blobs::Blobs::commit
pub async fn store_capture(
    state: &AppState,
    station: &str,
    base: &BaseUrl,
    new: NewCapture,
    key: Option<&IdempotencyKey>,
) -> Result<StoredCapture, Problem> {
    let cfg = &state.config;
    let NewCapture {
        image: image_blob,
        image_name,
        psd: psd_blob,
        calibration_id,
        meta,
        origins,
    } = new;
    let (capture, tags) = capture_meta(meta)?;
    let calibration = state
        .store
        .calibration(station, &calibration_id)
        .await?
        .ok_or_else(|| {
            meta_problem(
                "calibration_id",
                format!("no calibration '{calibration_id}'"),
            )
        })?;
    let checked = {
        let _validating = state
            .validation
            .acquire()
            .await
            .expect("semaphore is never closed");
        let limits = cfg.image_limits();
        let (image_path, psd_path) = (
            image_blob.path().to_path_buf(),
            psd_blob.path().to_path_buf(),
        );
        let (name, doc, meta) = (
            image_name.clone(),
            calibration.document.clone(),
            capture.clone(),
        );
        let tolerance = cfg.window_tolerance_s;
        tokio::task::spawn_blocking(move || {
            check_parts(
                &image_path,
                &name,
                &psd_path,
                &doc,
                &meta,
                tolerance,
                &limits,
            )
        })
        .await
        .map_err(|e| Problem::internal(format!("validation task: {e}")))??
    };

    let refs = [
        BlobRef {
            sha256: image_blob.sha256.clone(),
            size: image_blob.size,
        },
        BlobRef {
            sha256: psd_blob.sha256.clone(),
            size: psd_blob.size,
        },
    ];
    let row = CaptureRow {
        id: uuid::Uuid::new_v4().to_string(),
        station: station.to_string(),
        calibration_id,
        image_sha256: image_blob.sha256.clone(),
        image_name,
        psd_sha256: psd_blob.sha256.clone(),
        width: checked.width as i64,
        height: checked.height as i64,
        channels: checked.channels as i64,
        samples: checked.samples as i64,
        meta: CaptureMeta {
            capture,
            tags,
            window_tolerance_s: cfg.window_tolerance_s,
            origins,
        },
        created_at: state.store.now().await?,
    };
    let location = base.href(&format!("/captures/{}", row.id));
    let body = serde_json::to_string(&info(&row, base)).expect("capture info serialises");
    let created = Created {
        location: &location,
        body: &body,
    };
    // The blobs become visible with the row that refers to them (see `Blobs::commit`).
    let pending = vec![image_blob, psd_blob];
    let inserted = state
        .blobs
        .commit(pending, |committed| async {
            let inserted = match committed {
                Ok(()) => state
                    .store
                    .insert_capture(&row, &refs, key, created)
                    .await
                    .map_err(Problem::from),
                Err(e) => Err(io_problem("storing the upload", &e)),
            };
            let recorded = matches!(inserted, Ok(Inserted::New(())));
            (inserted, recorded)
        })
        .await?;
    if matches!(inserted, Inserted::New(())) {
        tracing::info!(capture = %row.id, station = %station, "capture stored");
    }
    Ok(StoredCapture {
        inserted,
        row,
        location,
        body,
    })
}

/// Upload a capture.
#[utoipa::path(post, path = "/captures", operation_id = "createCapture", tag = "data",
    request_body(content = CaptureUpload, content_type = "multipart/form-data"),
    params(("Idempotency-Key" = Option<String>, Header, description = "a retry with the same key returns the first response")),
    responses(
        (status = 201, description = "stored (or the first response to this Idempotency-Key)", body = CaptureInfo),
        (status = 400, description = "missing, duplicate or unknown part", body = Problem, content_type = "application/problem+json"),
        (status = 408, description = "the body stalled longer than the server's idle timeout", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "a part or the body over its limit (a Content-Length over the body limit is refused from the headers)", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "invalid image, stream or metadata (names part, line, field)", body = Problem, content_type = "application/problem+json"),
        (status = 507, description = "disk full; nothing was stored", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn create(
    State(state): State<AppState>,
    Station(station): Station,
    base: BaseUrl,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, Problem> {
    let mut multipart = multipart.map_err(|r| {
        Problem::bad_request("invalid-multipart", r.body_text()).at("body", "content-type")
    })?;
    let cfg = &state.config;
    let mut image_part: Option<(BlobWriter, String)> = None;
    let mut psd_part: Option<BlobWriter> = None;
    let mut meta: Option<Vec<u8>> = None;
    while let Some(field) = multipart
        .next_field()
        .await
        .map_err(|e| multipart_problem(e, cfg.max_body_bytes))?
    {
        let name = field.name().unwrap_or("").to_string();
        let duplicate = || {
            Problem::bad_request("invalid-multipart", format!("part '{name}' given twice"))
                .at(name.clone(), "part")
        };
        match name.as_str() {
            "image" => {
                if image_part.is_some() {
                    return Err(duplicate());
                }
                let file_name = field.file_name().unwrap_or("image").to_string();
                image_part = Some((
                    stream_part(&state, field, "image", cfg.max_image_bytes).await?,
                    file_name,
                ));
            }
            "psd" => {
                if psd_part.is_some() {
                    return Err(duplicate());
                }
                psd_part = Some(stream_part(&state, field, "psd", cfg.max_psd_bytes).await?);
            }
            "meta" => {
                if meta.is_some() {
                    return Err(duplicate());
                }
                let mut field = field;
                let mut buf = Vec::new();
                while let Some(chunk) = field
                    .chunk()
                    .await
                    .map_err(|e| multipart_problem(e, cfg.max_body_bytes))?
                {
                    if (buf.len() + chunk.len()) as u64 > cfg.max_json_bytes {
                        return Err(Problem::too_large("meta", cfg.max_json_bytes));
                    }
                    buf.extend_from_slice(&chunk);
                }
                meta = Some(buf);
            }
            other => {
                return Err(Problem::bad_request(
                    "invalid-multipart",
                    format!("unknown part '{other}' (expected image, psd, meta)"),
                )
                .at(other.to_string(), "part"))
            }
        }
    }
    let missing = |part: &str| {
        Problem::bad_request("invalid-multipart", format!("the '{part}' part is missing"))
            .at(part.to_string(), "part")
    };
    let (image_w, image_name) = image_part.ok_or_else(|| missing("image"))?;
    let psd_w = psd_part.ok_or_else(|| missing("psd"))?;
    let meta = meta.ok_or_else(|| missing("meta"))?;
    let (image_blob, psd_blob) = tokio::task::spawn_blocking(move || {
        let image = image_w
            .finish()
            .map_err(|e| io_problem("storing the image", &e))?;
        let psd = psd_w
            .finish()
            .map_err(|e| io_problem("storing the PSD stream", &e))?;
        Ok::<_, Problem>((image, psd))
    })
    .await
    .map_err(|e| Problem::internal(format!("storing task: {e}")))??;

    // A retry with the same key gets the first response; the same key with other content is
    // refused. The request is read whole first, so the client always receives the answer.
    let fingerprint = hex::encode(Sha256::digest(format!(
        "{}:{}:{}",
        image_blob.sha256,
        psd_blob.sha256,
        hex::encode(Sha256::digest(&meta))
    )));
    let key = idempotency_key(&headers, "captures", fingerprint)?;
    if let Some(key) = &key {
        if let Some(first) = state.store.idempotent_response(&station, key).await? {
            return replay_or_conflict(first, key);
        }
    }

    let (calibration_id, meta) = parse_meta(&meta)?;
    let new = NewCapture {
        image: image_blob,
        image_name,
        psd: psd_blob,
        calibration_id,
        meta,
        origins: BTreeMap::new(),
    };
    let stored = store_capture(&state, &station, &base, new, key.as_ref()).await?;
    created_or_replay(stored.inserted, key.as_ref(), stored.location, stored.body)
}

/// A stored capture.
#[utoipa::path(get, path = "/captures/{id}", operation_id = "getCapture", tag = "data",
    params(("id" = String, Path, description = "capture id")),
    responses((status = 200, body = CaptureInfo), (status = 404, body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn get(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    base: BaseUrl,
) -> Result<Json<CaptureInfo>, Problem> {
    let row = state
        .store
        .capture(&station, &id)
        .await?
        .ok_or_else(|| Problem::not_found("capture", &id))?;
    Ok(Json(info(&row, &base)))
}

/// Delete a capture (refused while a job uses it).
#[utoipa::path(delete, path = "/captures/{id}", operation_id = "deleteCapture", tag = "data",
    params(("id" = String, Path, description = "capture id")),
    responses(
        (status = 204, description = "deleted, with the blobs nothing else uses; its finished jobs keep their results and provenance"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "an unfinished job uses it", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn delete(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
) -> Result<StatusCode, Problem> {
    match state.store.delete_capture(&station, &id).await? {
        CaptureDeletion::Deleted => {
            state.blobs.collect().await;
            Ok(StatusCode::NO_CONTENT)
        }
        CaptureDeletion::NotFound => Err(Problem::not_found("capture", &id)),
        CaptureDeletion::InUse(n) => Err(Problem::new(
            StatusCode::CONFLICT,
            "capture-in-use",
            format!("capture '{id}' is used by {n} unfinished job(s); dismiss them first"),
        )),
    }
}
