//! The contract every [`Store`] keeps, as tests against `dyn Store`: each backend's test module
//! (`sqlite.rs`, `postgres.rs`) calls every check with a fresh, empty store of its kind, so both
//! are held to the same claim, lease, idempotency, retention and token semantics.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use super::{
    BlobRef, CalibrationRow, CaptureDeletion, CaptureMeta, CaptureRow, Created, IdempotencyKey,
    Inserted, JobFilter, JobRow, JobStatus, NewJob, Outcome, ResultRow, Store, StoreError,
};
use crate::pipeline::PsfOptions;
use crate::service::callbacks::Subscriber;
use crate::service::processes::{JobInputs, ProcessId};

const STATION: &str = "ground-1";
const LEASE: Duration = Duration::from_secs(60);
/// The idempotency lifetime of the store [`idempotency_records_expire`] is given.
pub const SHORT_KEY_TTL: Duration = Duration::from_millis(200);

/// Stores a calibration and a capture of `STATION`; returns the capture id.
pub async fn seed_capture(store: &dyn Store, id: &str) -> String {
    seed_capture_of(store, STATION, id).await
}

/// Stores a calibration and a capture of `station`; returns the capture id.
async fn seed_capture_of(store: &dyn Store, station: &str, id: &str) -> String {
    let now = store.now().await.unwrap();
    let calibration = CalibrationRow {
        id: format!("cal-{id}"),
        station: station.into(),
        sha256: "c".repeat(64),
        document: "{}".into(),
        created_at: now.clone(),
    };
    let created = Created {
        location: "/c",
        body: "{}",
    };
    store
        .insert_calibration(&calibration, None, created)
        .await
        .unwrap();
    let capture = CaptureRow {
        station: station.into(),
        ..capture_row(id, &calibration.id, &now)
    };
    let blobs = [BlobRef {
        sha256: capture.image_sha256.clone(),
        size: 1,
    }];
    let done = store.insert_capture(&capture, &blobs, None, created).await;
    assert!(matches!(done.unwrap(), Inserted::New(())));
    capture.id
}

fn capture_row(id: &str, calibration: &str, now: &str) -> CaptureRow {
    CaptureRow {
        id: id.into(),
        station: STATION.into(),
        calibration_id: calibration.into(),
        image_sha256: "a".repeat(64),
        image_name: "blurred.png".into(),
        psd_sha256: "a".repeat(64),
        width: 4,
        height: 3,
        channels: 1,
        samples: 10,
        meta: CaptureMeta::default(),
        created_at: now.into(),
    }
}

/// Queues a job on `capture` with `priority`.
pub async fn queue(store: &dyn Store, capture: &str, id: &str, priority: i64) {
    let done = store
        .insert_job(&new_job(capture, id, priority), None, &job_response)
        .await
        .unwrap();
    assert!(matches!(done, Inserted::New(_)));
}

/// What `insert_job` records for a job: its location.
fn job_response(row: &JobRow) -> (String, String) {
    (format!("/jobs/{}", row.id), String::new())
}

fn new_job(capture: &str, id: &str, priority: i64) -> NewJob {
    NewJob {
        id: id.into(),
        station: STATION.into(),
        process: ProcessId::Psf,
        inputs: JobInputs {
            capture: capture.into(),
            psf: PsfOptions::default(),
            restore: None,
            depth: None,
            quality: None,
            expected_seconds: None,
        },
        capture_id: capture.into(),
        priority,
        max_unfinished: None,
        subscriber: Some(Subscriber {
            success_uri: "http://127.0.0.1:9/ok".into(),
            in_progress_uri: None,
            failed_uri: None,
        }),
    }
}

async fn claim(store: &dyn Store, worker: &str, lease: Duration) -> Option<JobRow> {
    store.claim_job(worker, lease).await.unwrap()
}

/// The job list applies its whole filter in the query, before the page is cut: statuses,
/// process ids, creation bounds (inclusive, either end open) and duration bounds, combined.
pub async fn job_list_filters_before_paging(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    let mut created = Vec::new();
    for id in ["j1", "j2", "j3", "j4"] {
        queue(store, &capture, id, 0).await;
        created.push(store.job(STATION, id).await.unwrap().unwrap().created_at);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let list = |filter: JobFilter, limit: i64, offset: i64| async move {
        let rows = store
            .list_jobs(STATION, &filter, limit, offset)
            .await
            .unwrap();
        rows.into_iter().map(|j| j.id).collect::<Vec<_>>()
    };
    let from_to = |from: Option<usize>, to: Option<usize>| JobFilter {
        created_from: from.map(|i| created[i].clone()),
        created_to: to.map(|i| created[i].clone()),
        ..JobFilter::default()
    };
    assert_eq!(
        list(JobFilter::default(), 10, 0).await,
        ["j4", "j3", "j2", "j1"]
    );
    assert_eq!(list(from_to(Some(1), Some(2)), 10, 0).await, ["j3", "j2"]);
    assert_eq!(list(from_to(Some(2), None), 10, 0).await, ["j4", "j3"]);
    assert_eq!(list(from_to(None, Some(1)), 10, 0).await, ["j2", "j1"]);
    assert_eq!(list(from_to(Some(1), Some(1)), 10, 0).await, ["j2"]);
    // Pages count matching jobs only.
    assert_eq!(list(from_to(Some(1), None), 1, 1).await, ["j3"]);
    assert_eq!(list(from_to(Some(1), None), 2, 2).await, ["j2"]);
    assert!(list(from_to(Some(1), None), 2, 3).await.is_empty());

    // j1 runs, then fails after at least 30 ms: the only job with a duration.
    assert_eq!(claim(store, "w", LEASE).await.unwrap().id, "j1");
    let seconds = |min: Option<f64>, max: Option<f64>| JobFilter {
        min_duration_s: min,
        max_duration_s: max,
        ..JobFilter::default()
    };
    assert_eq!(
        list(seconds(Some(0.0), None), 10, 0).await,
        ["j1"],
        "running counts to now"
    );
    assert_eq!(list(seconds(None, Some(3600.0)), 10, 0).await, ["j1"]);
    assert!(list(seconds(Some(3600.0), None), 10, 0).await.is_empty());
    tokio::time::sleep(Duration::from_millis(40)).await;
    let failed = Outcome::Failed {
        message: "x".into(),
    };
    assert!(store.finish_job("j1", "w", &failed).await.unwrap());
    assert_eq!(list(seconds(Some(0.03), Some(60.0)), 10, 0).await, ["j1"]);
    assert!(list(seconds(None, Some(0.02)), 10, 0).await.is_empty());

    // Combined with the status and process lists.
    let combined = |status: Vec<JobStatus>, process: Vec<&str>, min: Option<f64>| JobFilter {
        status,
        process: process.into_iter().map(String::from).collect(),
        created_from: Some(created[0].clone()),
        min_duration_s: min,
        ..JobFilter::default()
    };
    let accepted = || vec![JobStatus::Accepted];
    assert_eq!(
        list(combined(accepted(), vec![], None), 10, 0).await,
        ["j4", "j3", "j2"]
    );
    assert_eq!(
        list(combined(accepted(), vec!["psf"], None), 2, 0).await,
        ["j4", "j3"]
    );
    assert!(list(combined(accepted(), vec!["restore-tv"], None), 10, 0)
        .await
        .is_empty());
    assert!(list(combined(accepted(), vec![], Some(0.0)), 10, 0)
        .await
        .is_empty());
    let failed_only = combined(vec![JobStatus::Failed], vec!["psf"], Some(0.0));
    assert_eq!(list(failed_only, 10, 0).await, ["j1"]);
}

/// Two workers claiming at the same time never get the same job, and together get all.
pub async fn claim_is_exclusive(store: Arc<dyn Store>) {
    let capture = seed_capture(store.as_ref(), "cap").await;
    let n = 24;
    for i in 0..n {
        queue(store.as_ref(), &capture, &format!("job-{i:02}"), 0).await;
    }
    let mut claimers = tokio::task::JoinSet::new();
    for w in 0..4 {
        let store = store.clone();
        claimers.spawn(async move {
            let mut got = Vec::new();
            while let Some(job) = claim(store.as_ref(), &format!("worker-{w}"), LEASE).await {
                assert_eq!(job.status, JobStatus::Running);
                got.push(job.id);
            }
            got
        });
    }
    let mut all = Vec::new();
    while let Some(got) = claimers.join_next().await {
        all.extend(got.unwrap());
    }
    let distinct: HashSet<&String> = all.iter().collect();
    assert_eq!(
        distinct.len(),
        all.len(),
        "a job was claimed twice: {all:?}"
    );
    assert_eq!(all.len(), n);
}

/// Claims take the highest priority first, then the oldest.
pub async fn claim_order_is_priority_then_fifo(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    for (id, priority) in [("a", 0), ("b", 5), ("c", 0), ("d", 5), ("e", 1)] {
        queue(store, &capture, id, priority).await;
    }
    let mut order = Vec::new();
    while let Some(job) = claim(store, "w", LEASE).await {
        order.push(job.id);
    }
    assert_eq!(order, ["b", "d", "e", "a", "c"]);
}

/// Queues a job of `station` on `capture` with `priority`, at most `limit` unfinished.
async fn queue_of(
    store: &dyn Store,
    station: &str,
    capture: &str,
    id: &str,
    priority: i64,
    limit: Option<i64>,
) -> Result<Inserted<(String, String)>, StoreError> {
    let job = NewJob {
        station: station.into(),
        max_unfinished: limit,
        ..new_job(capture, id, priority)
    };
    store.insert_job(&job, None, &job_response).await
}

/// Claims are fair between stations: a station with fewer running jobs goes first, stations
/// otherwise take turns (never served first, then by their last claim), and `priority` orders
/// only a station's own jobs. Station `a` queues first, `b`'s second job has a high priority.
pub async fn claims_take_turns_between_stations(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let mut captures = std::collections::HashMap::new();
    for station in ["a", "b", "c"] {
        let capture = seed_capture_of(store, station, &format!("cap-{station}")).await;
        captures.insert(station, capture);
    }
    for (station, id, priority) in [
        ("a", "a1", 0),
        ("a", "a2", 0),
        ("a", "a3", 0),
        ("b", "b1", 0),
        ("b", "b2", 50),
        ("c", "c1", 0),
    ] {
        let done = queue_of(store, station, &captures[station], id, priority, None).await;
        assert!(matches!(done.unwrap(), Inserted::New(_)));
    }
    let mut order = Vec::new();
    while let Some(job) = claim(store, "w", LEASE).await {
        order.push(job.id);
    }
    assert_eq!(order, ["a1", "b2", "c1", "a2", "b1", "a3"]);

    // With the others finished, the station left alone takes every claim; a finished job
    // frees its station's share: `c`, with nothing running, comes before `a` again.
    for id in ["a1", "a2", "a3", "b1", "b2", "c1"] {
        let outcome = Outcome::Failed {
            message: "done".into(),
        };
        assert!(store.finish_job(id, "w", &outcome).await.unwrap());
    }
    for (station, id) in [("a", "a4"), ("a", "a5"), ("c", "c2")] {
        let done = queue_of(store, station, &captures[station], id, 0, None).await;
        assert!(matches!(done.unwrap(), Inserted::New(_)));
    }
    let first = claim(store, "w", LEASE).await.unwrap();
    assert_eq!(first.id, "c2", "the station served longest ago goes first");
    let rest: Vec<String> = [
        claim(store, "w", LEASE).await,
        claim(store, "w", LEASE).await,
    ]
    .into_iter()
    .map(|j| j.unwrap().id)
    .collect();
    assert_eq!(rest, ["a4", "a5"]);
}

/// A station's unfinished jobs (queued and running) are limited when the insert asks for it:
/// the job over the limit is refused and not stored, other stations are not held back, and a
/// finished job makes room. An unknown capture stays an unknown capture at the limit.
pub async fn stations_are_held_to_their_limit(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let mine = seed_capture_of(store, "a", "cap-a").await;
    let theirs = seed_capture_of(store, "b", "cap-b").await;
    for id in ["a1", "a2"] {
        let done = queue_of(store, "a", &mine, id, 0, Some(2)).await;
        assert!(matches!(done.unwrap(), Inserted::New(_)));
    }
    assert_eq!(store.unfinished_jobs("a").await.unwrap(), 2);
    match queue_of(store, "a", &mine, "a3", 0, Some(2)).await {
        Err(StoreError::StationFull { station, limit }) => {
            assert_eq!((station.as_str(), limit), ("a", 2));
        }
        other => panic!("a job over the limit was not refused: {other:?}"),
    }
    assert!(store.job("a", "a3").await.unwrap().is_none());
    assert!(matches!(
        queue_of(store, "a", "no-such-capture", "a4", 0, Some(2)).await,
        Err(StoreError::UnknownCapture(_))
    ));
    let other = queue_of(store, "b", &theirs, "b1", 0, Some(2)).await;
    assert!(matches!(other.unwrap(), Inserted::New(_)));
    // A running job still counts; a finished one does not.
    let running = claim(store, "w", LEASE).await.unwrap();
    assert_eq!(running.station, "a");
    assert_eq!(store.unfinished_jobs("a").await.unwrap(), 2);
    let outcome = Outcome::Failed {
        message: "done".into(),
    };
    assert!(store.finish_job(&running.id, "w", &outcome).await.unwrap());
    assert_eq!(store.unfinished_jobs("a").await.unwrap(), 1);
    let again = queue_of(store, "a", &mine, "a5", 0, Some(2)).await;
    assert!(matches!(again.unwrap(), Inserted::New(_)));
}

/// A running job whose worker went silent past the lease is taken over (its old worker can
/// then neither heartbeat nor finish it); a job interrupted by a stop goes back to the queue.
pub async fn stale_and_interrupted_jobs_are_requeued(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    queue(store, &capture, "j1", 0).await;
    let first = claim(store, "old", LEASE).await.unwrap();
    assert_eq!((first.id.as_str(), first.attempts), ("j1", 1));
    assert!(
        first.subscriber.is_some(),
        "the subscriber is kept with the job"
    );
    assert!(
        claim(store, "new", LEASE).await.is_none(),
        "the lease holds"
    );
    tokio::time::sleep(Duration::from_millis(20)).await;
    let taken = claim(store, "new", Duration::from_millis(5)).await.unwrap();
    assert_eq!((taken.id.as_str(), taken.attempts), ("j1", 2));
    assert!(!store.heartbeat("j1", "old", 0.5, "x").await.unwrap());
    let failed = Outcome::Failed {
        message: "late".into(),
    };
    assert!(!store.finish_job("j1", "old", &failed).await.unwrap());
    assert!(store.heartbeat("j1", "new", 0.5, "x").await.unwrap());
    assert!(store.requeue_job("j1", "new").await.unwrap());
    let again = store.job(STATION, "j1").await.unwrap().unwrap();
    assert_eq!(again.status, JobStatus::Accepted);

    // A crash: every running job is back in the queue at the next start, subscriber and all.
    let running = claim(store, "crashed", LEASE).await.unwrap();
    assert_eq!(store.requeue_interrupted().await.unwrap(), 1);
    let back = claim(store, "restarted", LEASE).await.unwrap();
    assert_eq!(back.id, running.id);
    assert_eq!(back.subscriber, running.subscriber);
    assert!(store.finish_job("j1", "restarted", &failed).await.unwrap());
    let done = store.job(STATION, "j1").await.unwrap().unwrap();
    assert_eq!(
        (done.status, done.message.as_deref()),
        (JobStatus::Failed, Some("late"))
    );
}

/// A deferred job waits in the queue with its reason, is passed over by claims (others run
/// meanwhile) until its time comes, and is then claimed like any other.
pub async fn deferred_jobs_wait_their_turn(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    queue(store, &capture, "full", 5).await;
    let job = claim(store, "w", LEASE).await.unwrap();
    assert_eq!(job.id, "full");
    let wait = Duration::from_millis(400);
    assert!(
        !store.defer_job("full", "other", wait, "x").await.unwrap(),
        "not its worker's"
    );
    assert!(store
        .defer_job("full", "w", wait, "the disk was full")
        .await
        .unwrap());
    let waiting = store.job(STATION, "full").await.unwrap().unwrap();
    assert_eq!(waiting.status, JobStatus::Accepted);
    assert_eq!(waiting.message.as_deref(), Some("the disk was full"));
    assert_eq!(waiting.stage.as_deref(), Some("waiting"));
    // A later, lower-priority job is claimed while the deferred one waits.
    queue(store, &capture, "next", 0).await;
    assert_eq!(claim(store, "w", LEASE).await.unwrap().id, "next");
    assert!(
        claim(store, "w", LEASE).await.is_none(),
        "claimed before its time"
    );
    tokio::time::sleep(wait + Duration::from_millis(100)).await;
    let again = claim(store, "w", LEASE).await.unwrap();
    assert_eq!((again.id.as_str(), again.attempts), ("full", 2));
    assert_eq!(again.message, None, "the reason goes when it runs again");
    // Deferred once, not forever: a plain requeue is claimable at once.
    assert!(store.requeue_job("full", "w").await.unwrap());
    assert_eq!(claim(store, "w", LEASE).await.unwrap().id, "full");
}

/// A key's first response is recorded with the row and replayed for the same key (per station
/// and endpoint), and the replayed insert stores nothing.
pub async fn idempotency_records_round_trip(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    let key = IdempotencyKey {
        scope: "captures",
        key: "k-1".into(),
        fingerprint: "f-1".into(),
    };
    assert!(store
        .idempotent_response(STATION, &key)
        .await
        .unwrap()
        .is_none());
    let now = store.now().await.unwrap();
    let first = capture_row("cap-2", &format!("cal-{capture}"), &now);
    let created = Created {
        location: "/captures/cap-2",
        body: r#"{"id":"cap-2"}"#,
    };
    let done = store
        .insert_capture(&first, &[], Some(&key), created)
        .await
        .unwrap();
    assert!(matches!(done, Inserted::New(())));
    let stored = store
        .idempotent_response(STATION, &key)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        (
            stored.fingerprint.as_str(),
            stored.status,
            stored.location.as_str(),
            stored.body.as_str()
        ),
        ("f-1", 201, "/captures/cap-2", r#"{"id":"cap-2"}"#)
    );
    let retry = capture_row("cap-3", &format!("cal-{capture}"), &now);
    let other = Created {
        location: "/captures/cap-3",
        body: "{}",
    };
    match store
        .insert_capture(&retry, &[], Some(&key), other)
        .await
        .unwrap()
    {
        Inserted::Replay(r) => assert_eq!(r, stored),
        Inserted::New(()) => panic!("a used key stored a second capture"),
    }
    assert!(store.capture(STATION, "cap-3").await.unwrap().is_none());
    // Keys are per station and per endpoint.
    assert!(store
        .idempotent_response("ground-2", &key)
        .await
        .unwrap()
        .is_none());
    let calibrations = IdempotencyKey {
        scope: "calibrations",
        ..key.clone()
    };
    assert!(store
        .idempotent_response(STATION, &calibrations)
        .await
        .unwrap()
        .is_none());
    let cal = CalibrationRow {
        id: "cal-x".into(),
        station: STATION.into(),
        sha256: "d".repeat(64),
        document: "{}".into(),
        created_at: now,
    };
    let cal_created = Created {
        location: "/calibrations/cal-x",
        body: r#"{"id":"cal-x"}"#,
    };
    let cal_first = store
        .insert_calibration(&cal, Some(&calibrations), cal_created)
        .await
        .unwrap();
    assert!(matches!(cal_first, Inserted::New(())));
    let cal_again = CalibrationRow {
        id: "cal-y".into(),
        ..cal
    };
    match store
        .insert_calibration(&cal_again, Some(&calibrations), cal_created)
        .await
        .unwrap()
    {
        Inserted::Replay(r) => assert_eq!(r.location, "/calibrations/cal-x"),
        Inserted::New(()) => panic!("a used key stored a second calibration"),
    }
    assert!(store.calibration(STATION, "cal-y").await.unwrap().is_none());
}

/// An idempotency key of `scope`.
fn key(scope: &'static str, key: &str) -> IdempotencyKey {
    IdempotencyKey {
        scope,
        key: key.into(),
        fingerprint: format!("f-{key}"),
    }
}

/// Queues a job under idempotency key `k`.
async fn queue_with_key(store: &dyn Store, capture: &str, id: &str, k: &IdempotencyKey) {
    let done = store
        .insert_job(&new_job(capture, id, 0), Some(k), &job_response)
        .await
        .unwrap();
    assert!(matches!(done, Inserted::New(_)));
}

async fn has_key(store: &dyn Store, k: &IdempotencyKey) -> bool {
    store
        .idempotent_response(STATION, k)
        .await
        .unwrap()
        .is_some()
}

/// Deleting a capture keeps its finished jobs (results, provenance) and drops the capture's
/// idempotency record; a job on the deleted capture is refused with `UnknownCapture`; a
/// dismissed or purged job loses its records; only the capture's blobs become unreferenced.
pub async fn records_follow_their_resources(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    let upload = key("captures", "up");
    let now = store.now().await.unwrap();
    let keyed = capture_row("cap-k", &format!("cal-{capture}"), &now);
    let created = Created {
        location: "/captures/cap-k",
        body: "{}",
    };
    let done = store
        .insert_capture(&keyed, &[], Some(&upload), created)
        .await
        .unwrap();
    assert!(matches!(done, Inserted::New(())));

    let (kept, dismissed, purged) = (
        key("execution", "kept"),
        key("execution", "dismissed"),
        key("execution", "purged"),
    );
    queue_with_key(store, "cap-k", "j-kept", &kept).await;
    let result = ResultRow {
        name: "psf_grid.npy".into(),
        sha256: "b".repeat(64),
        media_type: "application/octet-stream".into(),
        size: 3,
    };
    let success = Outcome::Successful {
        results: vec![result.clone()],
        provenance: serde_json::json!({}),
    };
    assert_eq!(claim(store, "w", LEASE).await.unwrap().id, "j-kept");
    assert!(store.finish_job("j-kept", "w", &success).await.unwrap());

    assert_eq!(
        store.delete_capture(STATION, "cap-k").await.unwrap(),
        CaptureDeletion::Deleted
    );
    assert!(
        !has_key(store, &upload).await,
        "the capture's key outlived it"
    );
    let job = store.job(STATION, "j-kept").await.unwrap().unwrap();
    assert_eq!((job.status, job.capture_id), (JobStatus::Successful, None));
    assert_eq!(job.provenance, Some(serde_json::json!({})));
    assert_eq!(
        (job.process, &job.inputs),
        (ProcessId::Psf, &new_job("cap-k", "j-kept", 0).inputs)
    );
    assert_eq!(
        store.job_results("j-kept").await.unwrap(),
        std::slice::from_ref(&result)
    );
    assert!(has_key(store, &kept).await, "the kept job's key went");
    match store
        .insert_job(&new_job("cap-k", "j-late", 0), None, &job_response)
        .await
    {
        Err(StoreError::UnknownCapture(id)) => assert_eq!(id, "cap-k"),
        other => panic!("a job on a deleted capture: {other:?}"),
    }
    let gone = store.take_unreferenced_blobs().await.unwrap();
    assert!(!gone.contains(&result.sha256), "{gone:?}");
    let candidates = ["a".repeat(64), result.sha256.clone(), "e".repeat(64)];
    assert_eq!(
        store.unknown_blobs(&candidates).await.unwrap(),
        ["e".repeat(64)],
        "the capture blob 'a' is still the first capture's"
    );

    queue_with_key(store, &capture, "j-dismissed", &dismissed).await;
    store.dismiss_job(STATION, "j-dismissed").await.unwrap();
    assert!(!has_key(store, &dismissed).await, "a dismissed job's key");
    queue_with_key(store, &capture, "j-purged", &purged).await;
    assert_eq!(claim(store, "w", LEASE).await.unwrap().id, "j-purged");
    assert!(store.finish_job("j-purged", "w", &success).await.unwrap());
    tokio::time::sleep(Duration::from_millis(5)).await;
    assert_eq!(store.purge_finished(Duration::ZERO).await.unwrap(), 3);
    assert!(!has_key(store, &purged).await, "a purged job's key");
    assert!(!has_key(store, &kept).await, "a purged job's key");
}

/// A record older than the store's lifetime ([`SHORT_KEY_TTL`]) is not replayed: the key
/// stores a new resource, and the expired records can be purged.
pub async fn idempotency_records_expire(store: Arc<dyn Store>) {
    let store = store.as_ref();
    let capture = seed_capture(store, "cap").await;
    let (first, other) = (key("execution", "k"), key("execution", "other"));
    queue_with_key(store, &capture, "j-1", &first).await;
    queue_with_key(store, &capture, "j-old", &other).await;
    assert!(has_key(store, &first).await);
    tokio::time::sleep(SHORT_KEY_TTL + Duration::from_millis(50)).await;
    assert!(!has_key(store, &first).await, "an expired key replayed");
    queue_with_key(store, &capture, "j-2", &first).await;
    let replay = store
        .insert_job(&new_job(&capture, "j-3", 0), Some(&first), &job_response)
        .await
        .unwrap();
    match replay {
        Inserted::Replay(r) => assert_eq!(r.location, "/jobs/j-2"),
        Inserted::New(_) => panic!("the renewed key did not replay"),
    }
    assert_eq!(store.purge_expired_keys().await.unwrap(), 1, "only 'other'");
}

/// Revoking a station's tokens removes every one of them and no other station's; the revoked
/// tokens are unknown at once, and revoking again finds none.
pub async fn tokens_are_revoked_per_station(store: Arc<dyn Store>) {
    let store = store.as_ref();
    for (hash, station) in [("h-1", STATION), ("h-2", STATION), ("h-3", "ground-2")] {
        store.insert_token(hash, station).await.unwrap();
    }
    assert_eq!(store.token_count().await.unwrap(), 3);
    assert_eq!(store.revoke_tokens(STATION).await.unwrap(), 2);
    for hash in ["h-1", "h-2"] {
        assert_eq!(store.station_for_token(hash).await.unwrap(), None, "{hash}");
    }
    assert_eq!(
        store.station_for_token("h-3").await.unwrap().as_deref(),
        Some("ground-2")
    );
    assert_eq!(store.token_count().await.unwrap(), 1);
    assert_eq!(store.revoke_tokens(STATION).await.unwrap(), 0);
}
