//! The blob store and the invariant that keeps a row from pointing at a deleted file: the files
//! ([`files`]), the blob lock, committing new blobs with the rows that refer to them, and
//! garbage collection. Nothing else puts a blob file in place or deletes one.
//!
//! The invariant: a blob file without a row appears only under the shared lock, and the rows
//! referring to it are written before the lock is released ([`Blobs::commit`]), while every
//! deletion (of unreferenced rows and their files, and of files no row knows) holds the lock
//! exclusively ([`Blobs::collect`], [`Blobs::sweep_orphans`]). So a commit finding a file
//! already there and keeping it is safe: no deletion can run until its row is written. When the
//! rows are not written (a dismissed job, a failed insert), the new files no row knows are
//! deleted at once, again under the exclusive lock; files left by a crash between a commit and
//! its row are swept by age.

mod files;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::RwLock;

pub use files::{BlobFiles, BlobWriter, PendingBlob};

use super::store::{Outcome, Store, StoreError};

/// Blob files no row knows are deleted once they are this old: a file younger may belong to
/// a write of another node (a shared store) still on its way to its row.
pub const ORPHAN_AGE: Duration = Duration::from_secs(3600);

/// The blob store of a node: its files, the database that refers to them, the lock.
#[derive(Clone)]
pub struct Blobs {
    files: BlobFiles,
    store: Arc<dyn Store>,
    /// Held shared while new blobs are committed and recorded, exclusively while blobs are
    /// deleted.
    lock: Arc<RwLock<()>>,
}

impl Blobs {
    /// Opens the files under `data_dir` (see [`BlobFiles::open`]), referred to by `store`.
    pub fn open(data_dir: &Path, store: Arc<dyn Store>) -> std::io::Result<Self> {
        Ok(Blobs {
            files: BlobFiles::open(data_dir)?,
            store,
            lock: Arc::new(RwLock::new(())),
        })
    }

    /// The files, for reading blobs and staging new ones.
    pub fn files(&self) -> &BlobFiles {
        &self.files
    }

    /// The file of blob `sha256`.
    pub fn path(&self, sha256: &str) -> PathBuf {
        self.files.path(sha256)
    }

    /// Commits `pending` into the store, then runs `record` with the commit's result; `record`
    /// writes the rows that refer to the blobs and answers `(its result, whether they were
    /// written)`. Both run under the shared lock; when the rows were not written, the files of
    /// `pending` that no row knows are deleted.
    pub async fn commit<T, F, Fut>(&self, pending: Vec<PendingBlob>, record: F) -> T
    where
        F: FnOnce(std::io::Result<()>) -> Fut,
        Fut: Future<Output = (T, bool)>,
    {
        let hashes: Vec<String> = pending.iter().map(|p| p.sha256.clone()).collect();
        let (result, recorded) = {
            let _shared = self.lock.read().await;
            let committed = {
                let files = self.files.clone();
                tokio::task::spawn_blocking(move || {
                    pending.into_iter().try_for_each(|p| files.commit(p))
                })
                .await
                .unwrap_or_else(|e| Err(std::io::Error::other(e)))
            };
            record(committed).await
        };
        if !recorded && !hashes.is_empty() {
            let _exclusive = self.lock.write().await;
            self.remove_unrecorded(hashes).await;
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
        let _exclusive = self.lock.write().await;
        match self.store.take_unreferenced_blobs().await {
            Ok(hashes) => {
                self.remove_files(&hashes);
                if !hashes.is_empty() {
                    tracing::info!(blobs = hashes.len(), "unreferenced blobs deleted");
                }
            }
            Err(e) => tracing::error!("finding unreferenced blobs failed: {e}"),
        }
    }

    /// Deletes the blob files older than `age` that no row knows (left by a crash or a full
    /// disk between a commit and its row). The listing needs no lock: a candidate that gets
    /// its row meanwhile is known by the time the check runs under the lock.
    pub async fn sweep_orphans(&self, age: Duration) {
        let files = self.files.clone();
        let old = tokio::task::spawn_blocking(move || files.files_older_than(age))
            .await
            .unwrap_or_else(|e| Err(std::io::Error::other(e)));
        match old {
            Ok(hashes) => {
                let _exclusive = self.lock.write().await;
                self.remove_unrecorded(hashes).await
            }
            Err(e) => tracing::error!("listing the blob files failed: {e}"),
        }
    }

    /// Deletes the files of those of `hashes` that have no blob row. The caller holds the lock
    /// exclusively (no write is between a file's commit and its row).
    async fn remove_unrecorded(&self, hashes: Vec<String>) {
        if hashes.is_empty() {
            return;
        }
        match self.store.unknown_blobs(&hashes).await {
            Ok(unknown) => {
                self.remove_files(&unknown);
                if !unknown.is_empty() {
                    tracing::info!(blobs = unknown.len(), "blob files no row knows deleted");
                }
            }
            Err(e) => tracing::error!("checking blob files against the store failed: {e}"),
        }
    }

    /// Deletes blob files, logging (not returning) failures.
    fn remove_files(&self, hashes: &[String]) {
        for h in hashes {
            if let Err(e) = self.files.remove(h) {
                tracing::error!(blob = %h, "deleting a blob failed: {e}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::store::{contract, JobStatus, ResultRow, SqliteStore};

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
        let deleting = blobs.lock.clone().write_owned().await;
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
}
