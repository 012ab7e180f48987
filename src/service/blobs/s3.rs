//! The object-store backend of the blob store (`--blobs s3://BUCKET/PREFIX`): blob `abcdef...`
//! is the object `PREFIX/sha256/ab/abcdef...` of an S3-compatible store, reached through the
//! `object_store` crate with its credentials, region and endpoint from the environment
//! (`AmazonS3Builder::from_env`). Several nodes share one bucket, as they share one database.
//!
//! The rest of the service reads blobs as local files, so this backend keeps them as files
//! too: a committed blob is uploaded from its staged file (streamed, in parts when large) and
//! that file then becomes its entry in the local read cache ([`super::BlobFiles`]); a blob
//! read on another node is downloaded into the cache first (into a temporary file, hashed on
//! the way and checked against its name, then renamed). Deleting a blob deletes its object
//! and its cached file. Only [`super::Blobs`] calls these, under the blob lock.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use futures_util::StreamExt;
use object_store::aws::AmazonS3Builder;
use object_store::buffered::BufWriter;
use object_store::path::Path as ObjectPath;
use object_store::ObjectStore;
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use super::files::BlobFiles;

/// Bytes buffered before an upload turns into a multipart upload, and the size of its parts
/// (S3 wants parts of at least 5 MiB).
const PART_SIZE: usize = 8 * 1024 * 1024;

/// An S3 bucket and the prefix its blobs are under.
pub struct S3Blobs {
    store: Arc<dyn ObjectStore>,
    /// `PREFIX/sha256` (or `sha256` with no prefix): the blob keys' common prefix.
    root: ObjectPath,
    /// `s3://BUCKET/PREFIX`, for messages.
    url: String,
}

fn io_error(e: object_store::Error) -> std::io::Error {
    match e {
        object_store::Error::NotFound { .. } => {
            std::io::Error::new(std::io::ErrorKind::NotFound, e.to_string())
        }
        e => std::io::Error::other(e),
    }
}

/// Whether `name` is a blob's name (a lowercase SHA-256 in hex).
fn is_hash(name: &str) -> bool {
    name.len() == 64 && name.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

impl S3Blobs {
    /// The blobs under `prefix` of `bucket`, with `builder`'s settings (credentials, region,
    /// endpoint; [`AmazonS3Builder::from_env`] for the service).
    pub fn new(builder: AmazonS3Builder, bucket: &str, prefix: &str) -> Result<Self, String> {
        let store = builder
            .with_bucket_name(bucket)
            .build()
            .map_err(|e| format!("s3://{bucket}: {e}"))?;
        let prefix = prefix.trim_matches('/');
        let root = if prefix.is_empty() {
            ObjectPath::from("sha256")
        } else {
            ObjectPath::parse(format!("{prefix}/sha256"))
                .map_err(|e| format!("s3://{bucket}/{prefix}: not an object prefix: {e}"))?
        };
        let url = if prefix.is_empty() {
            format!("s3://{bucket}")
        } else {
            format!("s3://{bucket}/{prefix}")
        };
        Ok(S3Blobs {
            store: Arc::new(store),
            root,
            url,
        })
    }

    /// `s3://BUCKET/PREFIX`.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The object of blob `sha256`.
    fn key(&self, sha256: &str) -> ObjectPath {
        self.root.child(&sha256[..2]).child(sha256)
    }

    /// Checks that the bucket answers (at start: a wrong endpoint, bucket or credential is
    /// then a startup error, not the first upload's). One listing request: a missing bucket
    /// fails it, where a missing object would not tell.
    pub async fn check(&self) -> std::io::Result<()> {
        self.store
            .list_with_delimiter(Some(&self.root))
            .await
            .map(|_| ())
            .map_err(io_error)
    }

    /// Whether blob `sha256` is stored.
    pub async fn exists(&self, sha256: &str) -> std::io::Result<bool> {
        match self.store.head(&self.key(sha256)).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(io_error(e)),
        }
    }

    /// Uploads `file` as blob `sha256` unless it is stored already (identical content),
    /// streaming it: a file larger than [`PART_SIZE`] goes up as a multipart upload, which an
    /// error aborts (no partial object is left).
    pub async fn upload(&self, sha256: &str, file: &Path) -> std::io::Result<()> {
        if self.exists(sha256).await? {
            return Ok(());
        }
        let mut source = tokio::fs::File::open(file).await?;
        let mut writer = BufWriter::with_capacity(self.store.clone(), self.key(sha256), PART_SIZE);
        let copied = async {
            tokio::io::copy(&mut source, &mut writer).await?;
            writer.shutdown().await
        }
        .await;
        if let Err(e) = copied {
            if let Err(abort) = writer.abort().await {
                tracing::warn!(blob = %sha256, "aborting a failed upload failed: {abort}");
            }
            return Err(e);
        }
        Ok(())
    }

    /// Downloads blob `sha256` into `files` (its read cache), checking its content against
    /// its name.
    pub async fn download(&self, sha256: &str, files: &BlobFiles) -> std::io::Result<()> {
        let got = self.store.get(&self.key(sha256)).await.map_err(io_error)?;
        let temp = files.temp_file()?;
        let mut out = tokio::fs::File::from_std(temp.reopen()?);
        let mut hasher = Sha256::new();
        let mut stream = got.into_stream();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(io_error)?;
            hasher.update(&chunk);
            out.write_all(&chunk).await?;
        }
        out.flush().await?;
        out.sync_all().await?;
        drop(out);
        let got = hex::encode(hasher.finalize());
        if got != sha256 {
            return Err(std::io::Error::other(format!(
                "{}: object {} holds content of hash {got}",
                self.url,
                self.key(sha256)
            )));
        }
        let files = files.clone();
        let sha256 = sha256.to_string();
        tokio::task::spawn_blocking(move || files.install(temp, &sha256))
            .await
            .unwrap_or_else(|e| Err(std::io::Error::other(e)))
    }

    /// The hashes of the blobs stored more than `age` ago (by the store's modification times).
    pub async fn older_than(&self, age: Duration) -> std::io::Result<Vec<String>> {
        let cutoff = SystemTime::now() - age;
        let mut listing = self.store.list(Some(&self.root));
        let mut out = Vec::new();
        while let Some(meta) = listing.next().await {
            let meta = meta.map_err(io_error)?;
            let Some(name) = meta.location.filename() else {
                continue;
            };
            let in_place = is_hash(name) && meta.location == self.key(name);
            if in_place && SystemTime::from(meta.last_modified) < cutoff {
                out.push(name.to_string());
            }
        }
        Ok(out)
    }

    /// Deletes blob `sha256`'s object (gone already is fine).
    pub async fn delete(&self, sha256: &str) -> std::io::Result<()> {
        match self.store.delete(&self.key(sha256)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(io_error(e)),
        }
    }
}
