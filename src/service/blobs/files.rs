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
    tmp: PathBuf,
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
    /// Creates `data_dir/blobs/sha256` and `data_dir/tmp` (emptying stale temporary files).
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
        let tmp = data_dir.join("tmp");
        std::fs::create_dir_all(&root)?;
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)?;
        }
        std::fs::create_dir_all(&tmp)?;
        Ok(BlobFiles { root, tmp })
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
