//! The blob store and the invariant that keeps a row from pointing at a deleted blob: the
//! backends (the local folder of [`files`], an S3-compatible object store of [`s3`]), the blob
//! lock, committing new blobs with the rows that refer to them, and garbage collection. Nothing
//! else puts a blob in place or deletes one.
//!
//! The invariant: a blob without a row appears only under the shared lock, and the rows
//! referring to it are written before the lock is released ([`Blobs::commit`]), while every
//! deletion (of unreferenced rows and their blobs, and of blobs no row knows) holds the lock
//! exclusively ([`Blobs::collect`], [`Blobs::sweep_orphans`]). So a commit finding a blob
//! already there and keeping it is safe: no deletion can run until its row is written. When the
//! rows are not written (a dismissed job, a failed insert), the new blobs no row knows are
//! deleted at once, again under the exclusive lock; blobs left by a crash between a commit and
//! its row are swept by age. The lock is the database's ([`Store::blob_lock`]): in process for
//! SQLite (one node), an advisory lock for PostgreSQL, so it holds across every node sharing
//! the database and the blob store.
//!
//! Readers get blobs as local files ([`Blobs::fetch`], then [`Blobs::path`]): the folder's own
//! files, or the object store's local read cache.

mod files;
mod s3;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

pub use files::{BlobFiles, BlobWriter, PendingBlob};
pub use s3::S3Blobs;

use super::store::{BlobLock, LockMode, Outcome, Store, StoreError};

/// Blobs no row knows are deleted once they are this old: a blob younger may belong to a
/// write on its way to its row that another process started without the lock (a store
/// shared by other means than the database).
pub const ORPHAN_AGE: Duration = Duration::from_secs(3600);

/// Where the blobs are kept (`--blobs`, `SVDEBLUR_BLOBS`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BlobsLocation {
    /// The folder `blobs/` in `--data-dir` (a folder mounted on every node may be shared).
    Folder,
    /// An S3-compatible bucket (`s3://BUCKET[/PREFIX]`).
    S3 { bucket: String, prefix: String },
}

impl BlobsLocation {
    /// The location a `--blobs` value names: none, the data directory's folder;
    /// `s3://BUCKET[/PREFIX]` a bucket. `Err` says what is accepted.
    pub fn from_url(url: Option<&str>) -> Result<Self, String> {
        let Some(url) = url.map(str::trim).filter(|u| !u.is_empty()) else {
            return Ok(BlobsLocation::Folder);
        };
        let accepted = "s3://BUCKET or s3://BUCKET/PREFIX (or nothing: the folder in --data-dir)";
        let Some(rest) = url.strip_prefix("s3://") else {
            let scheme = url.split_once("://").map_or(url, |(s, _)| s);
            return Err(format!(
                "'{url}': unsupported blob store '{scheme}': give {accepted}"
            ));
        };
        if rest.contains(['?', '#']) {
            return Err(format!("'{url}': no options are accepted: give {accepted}"));
        }
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(format!("'{url}': the bucket is missing: give {accepted}"));
        }
        let valid_bucket = (3..=63).contains(&bucket.len())
            && bucket
                .bytes()
                .all(|b| matches!(b, b'a'..=b'z' | b'0'..=b'9' | b'.' | b'-'));
        if !valid_bucket {
            return Err(format!(
                "'{url}': '{bucket}' is not a bucket name (3 to 63 lowercase letters, digits, dots and hyphens)"
            ));
        }
        let prefix = prefix.trim_matches('/');
        if prefix.split('/').any(|p| p == "." || p == "..") || prefix.contains("//") {
            return Err(format!(
                "'{url}': the prefix '{prefix}' has an empty, '.' or '..' part"
            ));
        }
        Ok(BlobsLocation::S3 {
            bucket: bucket.to_string(),
            prefix: prefix.to_string(),
        })
    }
}

impl std::fmt::Display for BlobsLocation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BlobsLocation::Folder => f.write_str("folder"),
            BlobsLocation::S3 { bucket, prefix } if prefix.is_empty() => {
                write!(f, "s3://{bucket}")
            }
            BlobsLocation::S3 { bucket, prefix } => write!(f, "s3://{bucket}/{prefix}"),
        }
    }
}

/// Where committed blobs go.
#[derive(Clone)]
enum Backend {
    /// [`Blobs::files`] are the blobs.
    Folder,
    /// The objects are the blobs; [`Blobs::files`] is their read cache.
    S3(Arc<S3Blobs>),
}

/// The blob store of a node: its backend, its local files, the database that refers to them
/// and holds the lock.
#[derive(Clone)]
pub struct Blobs {
    files: BlobFiles,
    backend: Backend,
    store: Arc<dyn Store>,
}

impl Blobs {
    /// The folder backend: the files under `data_dir` (see [`BlobFiles::open`]), referred to
    /// by `store`.
    pub fn open(data_dir: &Path, store: Arc<dyn Store>) -> std::io::Result<Self> {
        Ok(Blobs {
            files: BlobFiles::open(data_dir)?,
            backend: Backend::Folder,
            store,
        })
    }

    /// The object-store backend `s3`, with its read cache and staging files under `data_dir`.
    pub fn open_s3(data_dir: &Path, s3: S3Blobs, store: Arc<dyn Store>) -> std::io::Result<Self> {
        Ok(Blobs {
            files: BlobFiles::open_cache(data_dir)?,
            backend: Backend::S3(Arc::new(s3)),
            store,
        })
    }

    /// The blob store `location` names (the S3 settings from the environment), checked: an
    /// unreachable bucket is an error here.
    pub async fn open_location(
        data_dir: &Path,
        location: &BlobsLocation,
        store: Arc<dyn Store>,
    ) -> Result<Self, String> {
        match location {
            BlobsLocation::Folder => Self::open(data_dir, store)
                .map_err(|e| format!("opening the blob folder in {}: {e}", data_dir.display())),
            BlobsLocation::S3 { bucket, prefix } => {
                let builder = object_store::aws::AmazonS3Builder::from_env();
                let s3 =
                    S3Blobs::new(builder, bucket, prefix).map_err(|e| format!("--blobs {e}"))?;
                s3.check().await.map_err(|e| {
                    format!("--blobs {}: the bucket does not answer: {e}", s3.url())
                })?;
                Self::open_s3(data_dir, s3, store)
                    .map_err(|e| format!("opening the blob cache in {}: {e}", data_dir.display()))
            }
        }
    }

    /// The local files: the blobs (folder) or their read cache (object store), and the
    /// staging of new ones.
    pub fn files(&self) -> &BlobFiles {
        &self.files
    }

    /// The local file of blob `sha256`: with an object store it is there once [`Blobs::fetch`]
    /// returned (or this node committed the blob).
    pub fn path(&self, sha256: &str) -> PathBuf {
        self.files.path(sha256)
    }

    /// The local file of blob `sha256`, downloaded into the read cache first when the blobs
    /// are in an object store and it is not cached yet.
    pub async fn fetch(&self, sha256: &str) -> std::io::Result<PathBuf> {
        let path = self.files.path(sha256);
        if let Backend::S3(s3) = &self.backend {
            if !tokio::fs::try_exists(&path).await? {
                s3.download(sha256, &self.files).await?;
            }
        }
        Ok(path)
    }

    /// Whether blob `sha256` is stored (in the backend, not merely cached).
    pub async fn stored(&self, sha256: &str) -> std::io::Result<bool> {
        match &self.backend {
            Backend::Folder => tokio::fs::try_exists(self.files.path(sha256)).await,
            Backend::S3(s3) => s3.exists(sha256).await,
        }
    }

    /// Takes the blob lock from the store.
    async fn lock(&self, mode: LockMode) -> std::io::Result<BlobLock> {
        self.store
            .blob_lock(mode)
            .await
            .map_err(|e| std::io::Error::other(format!("taking the blob lock: {e}")))
    }

    /// Puts `pending` in the backend (the caller holds the lock shared).
    async fn put(&self, pending: Vec<PendingBlob>) -> std::io::Result<()> {
        for p in pending {
            if let Backend::S3(s3) = &self.backend {
                s3.upload(&p.sha256, p.path()).await?;
            }
            // The folder's blob, or the object's entry in the read cache.
            let files = self.files.clone();
            tokio::task::spawn_blocking(move || files.commit(p))
                .await
                .unwrap_or_else(|e| Err(std::io::Error::other(e)))?;
        }
        Ok(())
    }

    /// Commits `pending` into the store, then runs `record` with the commit's result; `record`
    /// writes the rows that refer to the blobs and answers `(its result, whether they were
    /// written)`. Both run under the shared lock; when the rows were not written, the blobs of
    /// `pending` that no row knows are deleted.
    pub async fn commit<T, F, Fut>(&self, pending: Vec<PendingBlob>, record: F) -> T
    where
        F: FnOnce(std::io::Result<()>) -> Fut,
        Fut: Future<Output = (T, bool)>,
    {
        let hashes: Vec<String> = pending.iter().map(|p| p.sha256.clone()).collect();
        let (result, recorded) = match self.lock(LockMode::Shared).await {
            Ok(shared) => {
                let committed = self.put(pending).await;
                let answer = record(committed).await;
                shared.release().await;
                answer
            }
            // Nothing was stored: the rows must not be written.
            Err(e) => {
                drop(pending);
                let (result, _) = record(Err(e)).await;
                return result;
            }
        };
        if !recorded && !hashes.is_empty() {
            match self.lock(LockMode::Exclusive).await {
                Ok(exclusive) => {
                    self.remove_unrecorded(hashes).await;
                    exclusive.release().await;
                }
                // Swept by age later.
                Err(e) => tracing::error!("deleting blobs no row knows: {e}"),
            }
        }
        result
    }

    /// Moves a job's `pending` outputs into the store and records its end (an output that
    /// cannot be stored fails the job); returns the outcome recorded and whether it was.
    pub async fn finish_job(
        &self,
        id: &str,
        worker: &str,
        outcome: Outcome,
        pending: Vec<PendingBlob>,
    ) -> (Outcome, Result<bool, StoreError>) {
        self.commit(pending, |committed| async move {
            let outcome = match committed {
                Ok(()) => outcome,
                Err(e) => Outcome::Failed {
                    message: format!("storing the results: {e}"),
                },
            };
            let finished = self.store.finish_job(id, worker, &outcome).await;
            let kept = matches!(
                (&outcome, &finished),
                (Outcome::Successful { .. }, Ok(true))
            );
            ((outcome, finished), kept)
        })
        .await
    }

    /// Deletes the blobs no capture or job result refers to any more (after a retention sweep,
    /// a capture deletion or a dismissal).
    pub async fn collect(&self) {
        let exclusive = match self.lock(LockMode::Exclusive).await {
            Ok(lock) => lock,
            Err(e) => {
                tracing::error!("collecting unreferenced blobs: {e}");
                return;
            }
        };
        match self.store.take_unreferenced_blobs().await {
            Ok(hashes) => {
                self.remove_blobs(&hashes).await;
                if !hashes.is_empty() {
                    tracing::info!(blobs = hashes.len(), "unreferenced blobs deleted");
                }
            }
            Err(e) => tracing::error!("finding unreferenced blobs failed: {e}"),
        }
        exclusive.release().await;
    }

    /// Deletes the blobs older than `age` that no row knows (left by a crash or a full disk
    /// between a commit and its row), and with an object store the cached files no row knows.
    /// The listing needs no lock: a candidate that gets its row meanwhile is known by the
    /// time the check runs under the lock.
    pub async fn sweep_orphans(&self, age: Duration) {
        let files = self.files.clone();
        let mut old = tokio::task::spawn_blocking(move || files.files_older_than(age))
            .await
            .unwrap_or_else(|e| Err(std::io::Error::other(e)));
        if let (Backend::S3(s3), Ok(cached)) = (&self.backend, &mut old) {
            match s3.older_than(age).await {
                Ok(objects) => {
                    cached.extend(objects);
                    cached.sort();
                    cached.dedup();
                }
                Err(e) => old = Err(e),
            }
        }
        match old {
            Ok(hashes) => match self.lock(LockMode::Exclusive).await {
                Ok(exclusive) => {
                    self.remove_unrecorded(hashes).await;
                    exclusive.release().await;
                }
                Err(e) => tracing::error!("sweeping blobs no row knows: {e}"),
            },
            Err(e) => tracing::error!("listing the blobs failed: {e}"),
        }
    }

    /// Deletes those of `hashes` that have no blob row. The caller holds the lock exclusively
    /// (no write is between a blob's commit and its row).
    async fn remove_unrecorded(&self, hashes: Vec<String>) {
        if hashes.is_empty() {
            return;
        }
        match self.store.unknown_blobs(&hashes).await {
            Ok(unknown) => {
                self.remove_blobs(&unknown).await;
                if !unknown.is_empty() {
                    tracing::info!(blobs = unknown.len(), "blobs no row knows deleted");
                }
            }
            Err(e) => tracing::error!("checking blobs against the store failed: {e}"),
        }
    }

    /// Deletes blobs (objects and cached files, or the folder's files), logging (not
    /// returning) failures.
    async fn remove_blobs(&self, hashes: &[String]) {
        for h in hashes {
            if let Backend::S3(s3) = &self.backend {
                if let Err(e) = s3.delete(h).await {
                    tracing::error!(blob = %h, "deleting a blob's object failed: {e}");
                    continue;
                }
            }
            if let Err(e) = self.files.remove(h) {
                tracing::error!(blob = %h, "deleting a blob's file failed: {e}");
            }
        }
    }
}

#[cfg(test)]
impl Blobs {
    /// The hashes of every stored blob (not the cached ones).
    async fn stored_hashes(&self) -> Vec<String> {
        let mut hashes = match &self.backend {
            Backend::Folder => self.files.files_older_than(Duration::ZERO).unwrap(),
            Backend::S3(s3) => s3.older_than(Duration::ZERO).await.unwrap(),
        };
        hashes.sort();
        hashes
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::local_s3;
    use crate::service::store::{contract, JobStatus, PostgresStore, ResultRow, SqliteStore};

    async fn open() -> (tempfile::TempDir, Arc<SqliteStore>, Blobs) {
        let dir = tempfile::tempdir().unwrap();
        let store = Arc::new(SqliteStore::open(&dir.path().join("db")).await.unwrap());
        let blobs = Blobs::open(dir.path(), store.clone()).unwrap();
        (dir, store, blobs)
    }

    /// Stages a file of `content` as a job output; returns it with its result row.
    fn output(blobs: &Blobs, dir: &Path, content: &[u8]) -> (PendingBlob, ResultRow) {
        let path = dir.join(hex::encode(content));
        std::fs::write(&path, content).unwrap();
        let blob = blobs.files().stage_file(&path).unwrap();
        let row = ResultRow {
            name: hex::encode(content),
            sha256: blob.sha256.clone(),
            media_type: "application/octet-stream".into(),
            size: blob.size as i64,
        };
        (blob, row)
    }

    fn success(results: Vec<ResultRow>) -> Outcome {
        Outcome::Successful {
            results,
            provenance: serde_json::json!({}),
        }
    }

    /// A result dropped because its job was dismissed at the end leaves none of its new output
    /// files behind, while an output identical to a blob another job's result refers to stays.
    #[tokio::test]
    async fn a_dropped_result_leaves_no_file_behind() {
        let (_dir, store, blobs) = open().await;
        let scratch = blobs.files().scratch_dir().unwrap();
        let capture = contract::seed_capture(store.as_ref(), "cap").await;
        let lease = Duration::from_secs(60);
        let finish = |id: &'static str, pending: Vec<(PendingBlob, ResultRow)>| {
            let (pending, results): (Vec<_>, Vec<_>) = pending.into_iter().unzip();
            blobs.finish_job(id, "w", success(results), pending)
        };

        contract::queue(store.as_ref(), &capture, "kept", 0).await;
        assert_eq!(
            store.claim_job("w", lease).await.unwrap().unwrap().id,
            "kept"
        );
        let shared = output(&blobs, scratch.path(), b"shared");
        let shared_file = blobs.path(&shared.0.sha256);
        let (_, done) = finish("kept", vec![shared]).await;
        assert!(done.unwrap());
        assert!(shared_file.exists());

        contract::queue(store.as_ref(), &capture, "late", 0).await;
        assert_eq!(
            store.claim_job("w", lease).await.unwrap().unwrap().id,
            "late"
        );
        store
            .dismiss_job("ground-1", "late")
            .await
            .unwrap()
            .unwrap();
        let again = output(&blobs, scratch.path(), b"shared");
        let own = output(&blobs, scratch.path(), b"own");
        let own_file = blobs.path(&own.0.sha256);
        let (_, done) = finish("late", vec![again, own]).await;
        assert!(!done.unwrap(), "a dismissed job's result was recorded");
        assert!(!own_file.exists(), "the dropped result's file stayed");
        assert!(
            shared_file.exists(),
            "a blob a result refers to was deleted"
        );
    }

    /// Outputs are committed and recorded only under the shared blob lock: while a deletion
    /// holds it exclusively the job's end waits, so no deletion runs between an output's file
    /// and the row referring to it.
    #[tokio::test]
    async fn outputs_wait_for_a_deletion_holding_the_blob_lock() {
        let (_dir, store, blobs) = open().await;
        let scratch = blobs.files().scratch_dir().unwrap();
        let capture = contract::seed_capture(store.as_ref(), "cap").await;
        contract::queue(store.as_ref(), &capture, "j", 0).await;
        store.claim_job("w", Duration::from_secs(60)).await.unwrap();
        let (blob, row) = output(&blobs, scratch.path(), b"out");
        let file = blobs.path(&blob.sha256);
        let deleting = store.blob_lock(LockMode::Exclusive).await.unwrap();
        let end = {
            let blobs = blobs.clone();
            tokio::spawn(async move {
                let done = blobs.finish_job("j", "w", success(vec![row]), vec![blob]);
                done.await.1
            })
        };
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(!file.exists(), "an output was committed during a deletion");
        let job = store.job("ground-1", "j").await.unwrap().unwrap();
        assert_eq!(job.status, JobStatus::Running);
        drop(deleting);
        assert!(end.await.unwrap().unwrap());
        assert!(file.exists());
    }

    /// An upload whose rows are not written (a failed insert) leaves no file behind.
    #[tokio::test]
    async fn blobs_whose_rows_were_not_written_are_deleted() {
        let (_dir, _store, blobs) = open().await;
        let scratch = blobs.files().scratch_dir().unwrap();
        let (blob, _) = output(&blobs, scratch.path(), b"upload");
        let file = blobs.path(&blob.sha256);
        let during = file.clone();
        let answer = blobs
            .commit(vec![blob], |committed| async move {
                assert!(committed.is_ok());
                assert!(during.exists(), "committed before the rows are written");
                ("insert failed", false)
            })
            .await;
        assert_eq!(answer, "insert failed");
        assert!(!file.exists(), "a file no row knows stayed");
    }

    // ---- the contract of both backends ----

    /// Which backend a contract test runs on.
    #[derive(Clone, Copy)]
    enum Kind {
        Folder,
        S3,
    }

    /// A node's blob store on a fresh SQLite database, and `reader`: another node's view of
    /// the same blobs with an empty cache (for the folder, the same store).
    struct Node {
        _dirs: Vec<tempfile::TempDir>,
        store: Arc<SqliteStore>,
        blobs: Blobs,
        reader: Blobs,
    }

    async fn node(kind: Kind) -> Node {
        let dir = tempfile::tempdir().unwrap();
        let store = Arc::new(SqliteStore::open(&dir.path().join("db")).await.unwrap());
        match kind {
            Kind::Folder => {
                let blobs = Blobs::open(dir.path(), store.clone()).unwrap();
                Node {
                    _dirs: vec![dir],
                    store,
                    reader: blobs.clone(),
                    blobs,
                }
            }
            Kind::S3 => {
                let bucket = tokio::task::spawn_blocking(local_s3::test_bucket)
                    .await
                    .unwrap()
                    .unwrap_or_else(|e| panic!("{e}"));
                let open = |dir: &Path| {
                    let s3 = S3Blobs::new(bucket.builder(), &bucket.bucket, "node/blobs").unwrap();
                    Blobs::open_s3(dir, s3, store.clone()).unwrap()
                };
                let other = tempfile::tempdir().unwrap();
                let blobs = open(dir.path());
                blobs.backend_check().await;
                let reader = open(other.path());
                Node {
                    _dirs: vec![dir, other],
                    store,
                    blobs,
                    reader,
                }
            }
        }
    }

    impl Blobs {
        async fn backend_check(&self) {
            if let Backend::S3(s3) = &self.backend {
                s3.check().await.unwrap();
            }
        }
    }

    /// Deterministic bytes of `len` (content that compresses nowhere and repeats no part).
    fn content(seed: u8, len: usize) -> Vec<u8> {
        let mut out = Vec::with_capacity(len + 32);
        let mut block = Sha256::digest([seed]);
        while out.len() < len {
            out.extend_from_slice(&block);
            block = Sha256::digest(block);
        }
        out.truncate(len);
        out
    }

    use sha2::{Digest, Sha256};

    /// Stages `bytes` under `name` as a job output.
    fn output_of(blobs: &Blobs, dir: &Path, name: &str, bytes: &[u8]) -> (PendingBlob, ResultRow) {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        let blob = blobs.files().stage_file(&path).unwrap();
        let row = ResultRow {
            name: name.into(),
            sha256: blob.sha256.clone(),
            media_type: "application/octet-stream".into(),
            size: blob.size as i64,
        };
        (blob, row)
    }

    /// Queues, claims and finishes job `id` with `outputs` (name, content); returns their hashes.
    async fn run_job(
        node: &Node,
        capture: &str,
        id: &str,
        outputs: &[(&str, &[u8])],
    ) -> Vec<String> {
        let scratch = node.blobs.files().scratch_dir().unwrap();
        contract::queue(node.store.as_ref(), capture, id, 0).await;
        let claimed = node
            .store
            .claim_job("w", Duration::from_secs(60))
            .await
            .unwrap();
        assert_eq!(claimed.unwrap().id, id);
        let (pending, rows): (Vec<_>, Vec<_>) = outputs
            .iter()
            .map(|(name, bytes)| output_of(&node.blobs, scratch.path(), name, bytes))
            .unzip();
        let hashes = rows.iter().map(|r| r.sha256.clone()).collect();
        let (_, done) = node.blobs.finish_job(id, "w", success(rows), pending).await;
        assert!(done.unwrap(), "job {id} was not recorded");
        hashes
    }

    /// Commits `bytes` without writing a row, as a crash between a commit and its row leaves it.
    async fn commit_without_row(node: &Node, bytes: &[u8]) -> String {
        let scratch = node.blobs.files().scratch_dir().unwrap();
        let (blob, row) = output_of(&node.blobs, scratch.path(), "orphan", bytes);
        node.blobs
            .commit(vec![blob], |committed| async move {
                committed.unwrap();
                ((), true)
            })
            .await;
        row.sha256
    }

    /// Committed blobs read back byte for byte (on another node too: downloaded into its
    /// cache), a large one as well (a multipart upload on S3); identical content is stored once.
    async fn blobs_read_back_and_are_stored_once(kind: Kind) {
        let node = node(kind).await;
        let capture = contract::seed_capture(node.store.as_ref(), "cap").await;
        let large = content(1, 9 * 1024 * 1024 + 17);
        let small = content(2, 1000);
        let first = run_job(
            &node,
            &capture,
            "j1",
            &[("large", &large), ("small", &small)],
        )
        .await;
        let again = run_job(&node, &capture, "j2", &[("same", &small)]).await;
        assert_eq!(again[0], first[1], "identical content has one hash");
        let mut expected = first.clone();
        expected.sort();
        assert_eq!(
            node.blobs.stored_hashes().await,
            expected,
            "one blob per content"
        );
        for (hash, bytes) in first.iter().zip([&large, &small]) {
            assert_eq!(
                hash,
                &hex::encode(Sha256::digest(bytes)),
                "named by its SHA-256"
            );
            assert!(node.blobs.stored(hash).await.unwrap());
            for view in [&node.blobs, &node.reader] {
                let path = view.fetch(hash).await.unwrap();
                assert_eq!(
                    &std::fs::read(&path).unwrap(),
                    bytes,
                    "read back byte for byte"
                );
                assert_eq!(path, view.path(hash));
            }
        }
    }

    /// A commit whose rows were not written leaves no blob (nor a cached file) behind.
    async fn an_unrecorded_commit_leaves_no_blob(kind: Kind) {
        let node = node(kind).await;
        let scratch = node.blobs.files().scratch_dir().unwrap();
        let (blob, row) = output_of(&node.blobs, scratch.path(), "upload", &content(3, 5000));
        let answer = node
            .blobs
            .commit(vec![blob], |committed| async move {
                assert!(committed.is_ok());
                ("insert failed", false)
            })
            .await;
        assert_eq!(answer, "insert failed");
        assert!(
            !node.blobs.stored(&row.sha256).await.unwrap(),
            "the blob stayed"
        );
        assert!(node.blobs.stored_hashes().await.is_empty());
        assert!(
            !node.blobs.path(&row.sha256).exists(),
            "its local file stayed"
        );
    }

    /// Collection deletes the blobs nothing refers to any more, and only those.
    async fn collection_deletes_unreferenced_blobs(kind: Kind) {
        let node = node(kind).await;
        let capture = contract::seed_capture(node.store.as_ref(), "cap").await;
        let old = run_job(&node, &capture, "old", &[("out", &content(4, 2000))]).await;
        node.blobs.collect().await;
        assert!(
            node.blobs.stored(&old[0]).await.unwrap(),
            "a referenced blob was collected"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(node.store.purge_finished(Duration::ZERO).await.unwrap(), 1);
        let kept = run_job(&node, &capture, "kept", &[("out", &content(5, 2000))]).await;
        node.blobs.collect().await;
        assert!(
            !node.blobs.stored(&old[0]).await.unwrap(),
            "an unreferenced blob stayed"
        );
        assert!(!node.blobs.path(&old[0]).exists(), "its local file stayed");
        assert_eq!(node.blobs.stored_hashes().await, kept);
    }

    /// The sweep deletes the blobs no row knows once they are old enough, and keeps younger
    /// ones and the blobs rows know.
    async fn the_sweep_deletes_old_unknown_blobs_only(kind: Kind) {
        let node = node(kind).await;
        let capture = contract::seed_capture(node.store.as_ref(), "cap").await;
        let known = run_job(&node, &capture, "j", &[("out", &content(6, 3000))]).await;
        let old = commit_without_row(&node, &content(7, 3000)).await;
        // Object stores may keep whole seconds: the young blob is well within the age.
        tokio::time::sleep(Duration::from_millis(2600)).await;
        let young = commit_without_row(&node, &content(8, 3000)).await;
        node.blobs.sweep_orphans(Duration::from_millis(1500)).await;
        assert!(
            !node.blobs.stored(&old).await.unwrap(),
            "an old orphan stayed"
        );
        assert!(
            !node.blobs.path(&old).exists(),
            "an old orphan's file stayed"
        );
        assert!(
            node.blobs.stored(&young).await.unwrap(),
            "a young blob was swept"
        );
        assert!(
            node.blobs.stored(&known[0]).await.unwrap(),
            "a known blob was swept"
        );
        let mut left = vec![known[0].clone(), young];
        left.sort();
        assert_eq!(node.blobs.stored_hashes().await, left);
    }

    #[tokio::test]
    async fn folder_blobs_read_back_and_are_stored_once() {
        blobs_read_back_and_are_stored_once(Kind::Folder).await;
    }

    #[tokio::test]
    async fn s3_blobs_read_back_and_are_stored_once() {
        blobs_read_back_and_are_stored_once(Kind::S3).await;
    }

    #[tokio::test]
    async fn folder_an_unrecorded_commit_leaves_no_blob() {
        an_unrecorded_commit_leaves_no_blob(Kind::Folder).await;
    }

    #[tokio::test]
    async fn s3_an_unrecorded_commit_leaves_no_blob() {
        an_unrecorded_commit_leaves_no_blob(Kind::S3).await;
    }

    #[tokio::test]
    async fn folder_collection_deletes_unreferenced_blobs() {
        collection_deletes_unreferenced_blobs(Kind::Folder).await;
    }

    #[tokio::test]
    async fn s3_collection_deletes_unreferenced_blobs() {
        collection_deletes_unreferenced_blobs(Kind::S3).await;
    }

    #[tokio::test]
    async fn folder_the_sweep_deletes_old_unknown_blobs_only() {
        the_sweep_deletes_old_unknown_blobs_only(Kind::Folder).await;
    }

    #[tokio::test]
    async fn s3_the_sweep_deletes_old_unknown_blobs_only() {
        the_sweep_deletes_old_unknown_blobs_only(Kind::S3).await;
    }

    /// `--blobs` values: none is the folder; `s3://BUCKET[/PREFIX]`; anything else is refused
    /// saying why.
    #[test]
    fn blob_store_urls_name_a_bucket() {
        assert_eq!(BlobsLocation::from_url(None), Ok(BlobsLocation::Folder));
        assert_eq!(
            BlobsLocation::from_url(Some(" ")),
            Ok(BlobsLocation::Folder)
        );
        assert_eq!(
            BlobsLocation::from_url(Some("s3://svdeblur-blobs/site/a/")),
            Ok(BlobsLocation::S3 {
                bucket: "svdeblur-blobs".into(),
                prefix: "site/a".into()
            })
        );
        let root = BlobsLocation::from_url(Some("s3://blobs")).unwrap();
        assert_eq!(root.to_string(), "s3://blobs");
        let refused = |url: &str, says: &str| {
            let e = BlobsLocation::from_url(Some(url)).unwrap_err();
            assert!(e.contains(says), "{url}: {e}");
        };
        refused("s3://", "the bucket is missing");
        refused("s3:///prefix", "the bucket is missing");
        refused("gs://bucket/x", "unsupported blob store 'gs'");
        refused("/mnt/blobs", "unsupported blob store");
        refused("s3://Bucket_1", "not a bucket name");
        refused("s3://bucket/a/../b", "'..'");
        refused("s3://bucket/x?region=eu", "no options");
    }

    /// Two nodes on one PostgreSQL database: a commit on one waits while the other holds the
    /// blob lock exclusively (a deletion), so no deletion on any node runs between a blob and
    /// the row referring to it.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_commit_waits_for_a_deletion_on_another_node() {
        let url = tokio::task::spawn_blocking(crate::service::local_postgres::test_database)
            .await
            .unwrap()
            .unwrap_or_else(|e| panic!("{e}"));
        let deleting_node: Arc<dyn Store> = Arc::new(PostgresStore::connect(&url).await.unwrap());
        let committing_node: Arc<dyn Store> = Arc::new(PostgresStore::connect(&url).await.unwrap());
        let (dir_a, dir_b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let a = Blobs::open(dir_a.path(), deleting_node.clone()).unwrap();
        let b = Blobs::open(dir_b.path(), committing_node.clone()).unwrap();
        let capture = contract::seed_capture(committing_node.as_ref(), "cap").await;
        contract::queue(committing_node.as_ref(), &capture, "j", 0).await;
        committing_node
            .claim_job("w", Duration::from_secs(60))
            .await
            .unwrap()
            .unwrap();
        let scratch = b.files().scratch_dir().unwrap();
        let (blob, row) = output(&b, scratch.path(), b"out");
        let file = b.path(&blob.sha256);

        let deleting = deleting_node.blob_lock(LockMode::Exclusive).await.unwrap();
        let end = {
            let b = b.clone();
            tokio::spawn(async move {
                b.finish_job("j", "w", success(vec![row]), vec![blob])
                    .await
                    .1
            })
        };
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert!(
            !file.exists(),
            "an output was committed during another node's deletion"
        );
        let job = committing_node.job("ground-1", "j").await.unwrap().unwrap();
        assert_eq!(job.status, JobStatus::Running);
        // Dropped, as an error path would: the hold ends all the same.
        drop(deleting);
        let done = tokio::time::timeout(Duration::from_secs(10), end)
            .await
            .expect("the commit goes on once the deletion let go");
        assert!(done.unwrap().unwrap());
        assert!(file.exists());
        a.collect().await;
        assert!(file.exists(), "a collection deleted a referenced blob");
    }
}
