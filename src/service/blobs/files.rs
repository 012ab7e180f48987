//! The content-addressed files of the blob store: every uploaded part and every job output is a
//! file named by its SHA-256 under `blobs/sha256/ab/abcdef...`. Uploads stream into a temporary
//! file in `tmp/` (same file system) while they are hashed and counted; the file is fsynced,
//! renamed into place and the directory fsynced, so a blob is either whole or absent. Identical
//! content is stored once, which also makes re-run jobs idempotent. Putting a file in place and
//! deleting one are for [`super::Blobs`] alone, which does both under the blob lock.
//!
//! With the folder backend these files are the store itself (`blobs/sha256/`); with an object
//! store they are its local read cache (`cache/blobs/sha256/`): the same layout, filled by
//! commits and downloads, valid forever as a blob never changes. Uploads are staged in `tmp/`
//! either way.
//!
//! Several nodes may share one `--data-dir` (a shared mount), so each process stages in a folder
//! of its own, `tmp/node-<uuid>/`, and holds an exclusive lock on its `.lock` file for as long as
//! it runs. A starting node removes the staging folders whose lock it can take (their process is
//! gone: a crash's leftovers) and keeps those of live nodes; entries of any other form (written
//! by an earlier version) go once they are an hour old.

use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use sha2::{Digest, Sha256};
use tempfile::NamedTempFile;

/// Where blobs and temporary files live.
#[derive(Debug, Clone)]
pub struct BlobFiles {
    root: PathBuf,
    /// This process's staging folder, `tmp/node-<uuid>`.
    tmp: PathBuf,
    /// The locked `.lock` file of `tmp`: held while any clone lives.
    _node_lock: std::sync::Arc<File>,
}

/// The name of a node's staging folder's lock file.
const NODE_LOCK: &str = ".lock";
/// A staging folder whose lock is free is removed only when it is at least this old: a node
/// takes its lock right after creating it.
const UNLOCKED_GRACE: Duration = Duration::from_secs(60);
/// Entries of `tmp/` that are no node's staging folder go when they are this old.
const FOREIGN_TMP_AGE: Duration = Duration::from_secs(3600);

/// Whether `path` was last modified more than `age` ago.
fn older_than(path: &Path, age: Duration) -> bool {
    let modified = std::fs::symlink_metadata(path).and_then(|m| m.modified());
    modified.is_ok_and(|m| m.elapsed().is_ok_and(|e| e >= age))
}

/// Removes the staging folders of `tmp` no running process holds, and old foreign entries.
fn clear_stale_staging(tmp: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(tmp)? {
        let path = entry?.path();
        let is_node = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("node-"))
            && path.is_dir();
        let stale = if is_node {
            // A folder whose lock can be taken belongs to no running process.
            older_than(&path, UNLOCKED_GRACE)
                && match File::open(path.join(NODE_LOCK)) {
                    Ok(lock) => lock.try_lock().is_ok(),
                    Err(e) => e.kind() == std::io::ErrorKind::NotFound,
                }
        } else {
            older_than(&path, FOREIGN_TMP_AGE)
        };
        if stale {
            let removed = if path.is_dir() {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            match removed {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => tracing::info!(path = %path.display(), "stale staging files removed"),
            }
        }
    }
    Ok(())
}

/// A blob being written: bytes go to a temporary file and into the hash.
pub struct BlobWriter {
    file: NamedTempFile,
    hasher: Sha256,
    size: u64,
}

/// A fully written, fsynced temporary file and its hash, not yet in the store.
pub struct PendingBlob {
    file: NamedTempFile,
    pub sha256: String,
    pub size: u64,
}

fn fsync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

impl BlobFiles {
    /// Creates `data_dir/blobs/sha256` and this process's staging folder in `data_dir/tmp`
    /// (removing those of processes that are gone; see the module documentation).
    pub fn open(data_dir: &Path) -> std::io::Result<Self> {
        Self::open_at(data_dir, &data_dir.join("blobs").join("sha256"))
    }

    /// The read cache of an object store: `data_dir/cache/blobs/sha256`, and `data_dir/tmp`.
    pub fn open_cache(data_dir: &Path) -> std::io::Result<Self> {
        Self::open_at(
            data_dir,
            &data_dir.join("cache").join("blobs").join("sha256"),
        )
    }

    fn open_at(data_dir: &Path, root: &Path) -> std::io::Result<Self> {
        let root = root.to_path_buf();
        let staging = data_dir.join("tmp");
        std::fs::create_dir_all(&root)?;
        std::fs::create_dir_all(&staging)?;
        clear_stale_staging(&staging)?;
        let tmp = staging.join(format!("node-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir(&tmp)?;
        let lock = File::create(tmp.join(NODE_LOCK))?;
        lock.try_lock()
            .map_err(|e| std::io::Error::other(format!("locking {}: {e}", tmp.display())))?;
        Ok(BlobFiles {
            root,
            tmp,
            _node_lock: std::sync::Arc::new(lock),
        })
    }

    /// The file of blob `sha256` (which must be a hash this store produced).
    pub fn path(&self, sha256: &str) -> PathBuf {
        self.root.join(&sha256[..2]).join(sha256)
    }

    /// A scratch directory for a job's outputs, removed when dropped.
    pub fn scratch_dir(&self) -> std::io::Result<tempfile::TempDir> {
        tempfile::Builder::new()
            .prefix("job-")
            .tempdir_in(&self.tmp)
    }

    pub fn writer(&self) -> std::io::Result<BlobWriter> {
        Ok(BlobWriter {
            file: NamedTempFile::new_in(&self.tmp)?,
            hasher: Sha256::new(),
            size: 0,
        })
    }

    /// Moves a pending blob into place (durably); content already stored is kept as it is.
    pub(super) fn commit(&self, pending: PendingBlob) -> std::io::Result<()> {
        let target = self.path(&pending.sha256);
        let dir = target.parent().expect("blob paths have a parent");
        std::fs::create_dir_all(dir)?;
        if target.exists() {
            return Ok(());
        }
        pending.file.persist(&target).map_err(|e| e.error)?;
        fsync_dir(dir)?;
        fsync_dir(&self.root)
    }

    /// A new temporary file in `tmp/` (a download on its way into the cache).
    pub(super) fn temp_file(&self) -> std::io::Result<NamedTempFile> {
        NamedTempFile::new_in(&self.tmp)
    }

    /// Puts a downloaded, fsynced temporary file in place as blob `sha256`.
    pub(super) fn install(&self, file: NamedTempFile, sha256: &str) -> std::io::Result<()> {
        let target = self.path(sha256);
        let dir = target.parent().expect("blob paths have a parent");
        std::fs::create_dir_all(dir)?;
        file.persist(&target).map_err(|e| e.error)?;
        Ok(())
    }

    /// Copies an existing file (a job output) into a fsynced temporary file and hashes it; the
    /// caller commits it.
    pub fn stage_file(&self, path: &Path) -> std::io::Result<PendingBlob> {
        let mut w = self.writer()?;
        let mut src = File::open(path)?;
        let mut buf = vec![0u8; 1 << 16];
        loop {
            let n = src.read(&mut buf)?;
            if n == 0 {
                break;
            }
            w.write(&buf[..n])?;
        }
        w.finish()
    }

    /// The hashes of the blob files last modified more than `age` ago.
    pub(super) fn files_older_than(&self, age: Duration) -> std::io::Result<Vec<String>> {
        let cutoff = SystemTime::now() - age;
        let mut out = Vec::new();
        for dir in std::fs::read_dir(&self.root)? {
            let dir = dir?;
            if !dir.file_type()?.is_dir() {
                continue;
            }
            for file in std::fs::read_dir(dir.path())? {
                let file = file?;
                let name = file.file_name().to_string_lossy().into_owned();
                let is_blob = name.len() == 64
                    && name.bytes().all(|b| b.is_ascii_hexdigit())
                    && dir.file_name().to_str() == Some(&name[..2]);
                if is_blob && file.metadata()?.modified()? < cutoff {
                    out.push(name);
                }
            }
        }
        Ok(out)
    }

    /// Deletes a blob's file (after the store forgot it).
    pub(super) fn remove(&self, sha256: &str) -> std::io::Result<()> {
        match std::fs::remove_file(self.path(sha256)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }
}

impl BlobWriter {
    pub fn write(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.file.write_all(bytes)?;
        self.hasher.update(bytes);
        self.size += bytes.len() as u64;
        Ok(())
    }

    pub fn size(&self) -> u64 {
        self.size
    }

    /// Flushes and fsyncs the data.
    pub fn finish(mut self) -> std::io::Result<PendingBlob> {
        self.file.flush()?;
        self.file.as_file().sync_all()?;
        Ok(PendingBlob {
            sha256: hex::encode(self.hasher.finalize()),
            size: self.size,
            file: self.file,
        })
    }
}

impl PendingBlob {
    /// The temporary file, for validation before the blob is committed.
    pub fn path(&self) -> &Path {
        self.file.path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Makes `path` look `age` old.
    fn age(path: &Path, age: Duration) {
        let then = SystemTime::now() - age;
        File::open(path).unwrap().set_modified(then).unwrap();
    }

    /// Nodes sharing one data directory keep each other's staged files; a node that is gone
    /// leaves its staging folder to the next node that starts, and foreign entries go by age.
    #[test]
    fn a_starting_node_keeps_live_nodes_staging_and_clears_the_dead() {
        let dir = tempfile::tempdir().unwrap();
        let first = BlobFiles::open(dir.path()).unwrap();
        let mut staged = first.writer().unwrap();
        staged.write(b"on its way").unwrap();
        let staged = staged.finish().unwrap();
        let first_tmp = first.tmp.clone();
        age(&first_tmp, Duration::from_secs(7200));
        let old_foreign = dir.path().join("tmp").join("upload-from-an-old-version");
        let young_foreign = dir.path().join("tmp").join("something-new");
        std::fs::write(&old_foreign, b"x").unwrap();
        std::fs::write(&young_foreign, b"x").unwrap();
        age(&old_foreign, Duration::from_secs(7200));

        let second = BlobFiles::open(dir.path()).unwrap();
        assert_ne!(second.tmp, first_tmp);
        assert!(
            staged.path().exists(),
            "a live node's staged file was removed"
        );
        assert!(!old_foreign.exists(), "an old foreign entry stayed");
        assert!(young_foreign.exists(), "a young foreign entry was removed");

        // The first node is gone (its lock released): the next start clears its folder, but
        // not the second node's.
        drop(staged);
        drop(first);
        age(&first_tmp, Duration::from_secs(7200));
        // A process that another test spawns meanwhile shares the lock's descriptor from its
        // fork until its exec closes it: wait (a bounded while) for the lock to be free, as it
        // is once the node's process is gone.
        let lock = first_tmp.join(NODE_LOCK);
        let free = (0..500).any(|_| {
            let free = File::open(&lock).unwrap().try_lock().is_ok();
            if !free {
                std::thread::sleep(Duration::from_millis(10));
            }
            free
        });
        assert!(free, "a dropped node's lock stayed taken for 5 s");
        let third = BlobFiles::open(dir.path()).unwrap();
        assert!(!first_tmp.exists(), "a dead node's staging folder stayed");
        assert!(second.tmp.exists() && third.tmp.exists());
    }
}
