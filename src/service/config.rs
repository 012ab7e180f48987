//! `svdeblur serve` settings: command-line flags, each also read from an `SVDEBLUR_*` environment
//! variable (a flag wins). Limits are checked before anything is decoded. The public URL and
//! the trusted proxies (what absolute hrefs are built from) are validated here, at start.

use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Args;

use super::blobs::BlobsLocation;
use super::store::Database;
use crate::io::image::ImageLimits;

/// How `svdeblur serve` writes its log (standard error).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Lines for a person.
    #[default]
    Text,
    /// One JSON object per event (timestamp, level, target, message, fields, spans), for a
    /// log collector.
    Json,
}

/// Flags of `svdeblur serve`.
#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free port; the address is logged).
    #[arg(long, env = "SVDEBLUR_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Directory of the blob store, and of the SQLite database unless `--database` names
    /// another (created on first start).
    #[arg(long, env = "SVDEBLUR_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// The database: `postgres://USER[:PASSWORD]@HOST[:PORT]/DATABASE` (several nodes may
    /// share it) or `sqlite://PATH`; none is the SQLite file in `--data-dir`.
    #[arg(long, env = "SVDEBLUR_DATABASE_URL", hide_env_values = true)]
    pub database: Option<String>,
    /// Where blobs (uploads, PSF grids, results) are kept: `s3://BUCKET[/PREFIX]`, an
    /// S3-compatible object store (credentials, region and endpoint from the `AWS_*`
    /// environment variables; a local read cache in `--data-dir`); none is the folder in
    /// `--data-dir`.
    #[arg(long, env = "SVDEBLUR_BLOBS")]
    pub blobs: Option<String>,
    /// What this node does: `all` (the API and the workers, one process), `api` (the API, no
    /// workers) or `worker` (the workers, and on `--bind` only /healthz, /readyz and /metrics).
    #[arg(long, env = "SVDEBLUR_ROLE", value_enum, default_value_t = Role::All)]
    pub role: Role,
    /// Jobs run at once (none on an `api` node).
    #[arg(long, env = "SVDEBLUR_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Threads of the compute (rayon) pool shared by the running jobs; 0: one per core.
    #[arg(long, env = "SVDEBLUR_COMPUTE_THREADS", default_value_t = 0)]
    pub compute_threads: usize,
    /// Largest request body in bytes (a whole multipart upload); a larger `Content-Length` is
    /// refused (413) from the headers, before `100 Continue`.
    #[arg(long, env = "SVDEBLUR_MAX_BODY_BYTES", default_value_t = 512 * 1024 * 1024)]
    pub max_body_bytes: u64,
    /// Largest image part in bytes.
    #[arg(long, env = "SVDEBLUR_MAX_IMAGE_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_image_bytes: u64,
    /// Largest PSD stream part in bytes.
    #[arg(long, env = "SVDEBLUR_MAX_PSD_BYTES", default_value_t = 128 * 1024 * 1024)]
    pub max_psd_bytes: u64,
    /// Largest JSON body or `meta` part in bytes.
    #[arg(long, env = "SVDEBLUR_MAX_JSON_BYTES", default_value_t = 1024 * 1024)]
    pub max_json_bytes: u64,
    /// A request body that sends nothing for this many seconds while it is read is cut
    /// (answered 408, connection closed).
    #[arg(long, env = "SVDEBLUR_BODY_IDLE_TIMEOUT_SECONDS", default_value_t = 30,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub body_idle_timeout_seconds: u64,
    /// Memory one job may be estimated to need (`pipeline::budget`, the limit `svdeblur psf`
    /// and `restore` read from the same variable); a job over it is refused (400).
    #[arg(long, env = "SVDEBLUR_MAX_MEMORY_BYTES",
        default_value_t = crate::pipeline::budget::DEFAULT_MAX_MEMORY_BYTES,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub max_memory_bytes: u64,
    /// Largest image in pixels (width x height), checked from the header.
    #[arg(long, env = "SVDEBLUR_MAX_PIXELS", default_value_t = 64_000_000)]
    pub max_pixels: u64,
    /// Largest image side in pixels, checked from the header.
    #[arg(long, env = "SVDEBLUR_MAX_SIDE", default_value_t = 32_768)]
    pub max_side: u32,
    /// The most unfinished (queued and running) jobs one station may have; an execute beyond
    /// it is refused with 429 and `Retry-After`. Jobs are claimed fairly between stations
    /// whatever this is.
    #[arg(long, env = "SVDEBLUR_STATION_MAX_JOBS", default_value_t = 100,
        value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub station_max_jobs: u32,
    /// A running job whose worker has not reported for this many seconds may be taken over
    /// (at least 1: workers report every half second, and 0 would let any claim take over
    /// every running job).
    #[arg(long, env = "SVDEBLUR_LEASE_SECONDS", default_value_t = 60,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub lease_seconds: u64,
    /// A job whose outputs did not fit on a full disk waits this many seconds in the queue
    /// before it runs again, doubling at each further attempt (at most an hour); after
    /// `worker::FULL_DISK_ATTEMPTS` attempts it fails.
    #[arg(long, env = "SVDEBLUR_FULL_DISK_RETRY_SECONDS", default_value_t = 30,
        value_parser = clap::value_parser!(u64).range(1..=3600))]
    pub full_disk_retry_seconds: u64,
    /// On shutdown, how long running jobs may take to finish before they are re-queued.
    #[arg(long, env = "SVDEBLUR_SHUTDOWN_GRACE_SECONDS", default_value_t = 30)]
    pub shutdown_grace_seconds: u64,
    /// Delete finished jobs (and blobs nothing else uses) this many seconds after they
    /// finished; 0 keeps everything.
    #[arg(long, env = "SVDEBLUR_RETENTION_SECONDS", default_value_t = 0)]
    pub retention_seconds: u64,
    /// An `Idempotency-Key` is remembered this many seconds (less if what it created is
    /// deleted, dismissed or purged); a retry after that is a new request.
    #[arg(long, env = "SVDEBLUR_IDEMPOTENCY_SECONDS", default_value_t = DEFAULT_IDEMPOTENCY.as_secs(),
        value_parser = clap::value_parser!(u64).range(1..))]
    pub idempotency_seconds: u64,
    /// How far (seconds) an exposure window may overhang the stream's first or last sample, for
    /// captures whose `meta` gives no `window_tolerance_s`; default 1.5 median sample periods.
    #[arg(long, env = "SVDEBLUR_WINDOW_TOLERANCE_S", value_parser = crate::cli::parse_tolerance)]
    pub window_tolerance_s: Option<f64>,
    /// Bearer token that reading `/metrics` needs (at least 32 visible ASCII characters). The
    /// metrics are the whole service's, so a station's token does not open them. With neither
    /// this nor `--metrics-bind`, `/metrics` is served only while the service runs open.
    #[arg(long, env = "SVDEBLUR_METRICS_TOKEN", hide_env_values = true)]
    pub metrics_token: Option<String>,
    /// A second address serving `/metrics` (and `/healthz`) for the scraper, with no token
    /// unless `--metrics-token` is set; the main address then answers 404 at `/metrics`.
    #[arg(long, env = "SVDEBLUR_METRICS_BIND")]
    pub metrics_bind: Option<SocketAddr>,
    /// Log format on standard error (the level from `RUST_LOG`, default info).
    #[arg(long, env = "SVDEBLUR_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// `/readyz` fails when the data directory's file system has less free space than this.
    #[arg(long, env = "SVDEBLUR_MIN_FREE_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub min_free_bytes: u64,
    /// The URL clients reach the service at (`https://host[:port][/prefix]`): every href and
    /// `Location` is built from it. Without it, from the request's `Host` (and, from a trusted
    /// proxy, its `Forwarded` or `X-Forwarded-Proto`/`X-Forwarded-Host`).
    #[arg(long, env = "SVDEBLUR_PUBLIC_URL", value_parser = parse_public_url)]
    pub public_url: Option<PublicUrl>,
    /// Peers whose `Forwarded` and `X-Forwarded-*` headers are believed, as a comma-separated
    /// list of addresses or CIDR blocks (`10.0.0.0/8,::1`); from any other peer they are ignored.
    #[arg(long, env = "SVDEBLUR_TRUSTED_PROXIES", value_delimiter = ',', value_parser = parse_cidr)]
    pub trusted_proxies: Vec<Cidr>,
    /// Schemes an input given by reference (`{"href": ...}`) may use, comma-separated: `http`,
    /// `https` or both (`file` is never fetched).
    #[arg(long, env = "SVDEBLUR_FETCH_SCHEMES", value_delimiter = ',', default_value = "http,https",
        value_parser = parse_fetch_scheme)]
    pub fetch_schemes: Vec<String>,
    /// Addresses or CIDR blocks (comma-separated) references may reach although they are
    /// private, loopback, link-local or otherwise reserved, which are refused by default
    /// (`10.0.0.0/8,fd00::/8`). Checked on the resolved address, at every redirect.
    #[arg(long, env = "SVDEBLUR_FETCH_ALLOW", value_delimiter = ',', value_parser = parse_cidr)]
    pub fetch_allow: Vec<Cidr>,
    /// Longest a reference's connection may take to open, in seconds.
    #[arg(long, env = "SVDEBLUR_FETCH_CONNECT_TIMEOUT_SECONDS", default_value_t = 10,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub fetch_connect_timeout_seconds: u64,
    /// Longest fetching one reference may take, redirects and body included, in seconds.
    #[arg(long, env = "SVDEBLUR_FETCH_TIMEOUT_SECONDS", default_value_t = 120,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub fetch_timeout_seconds: u64,
    /// Most redirects followed for one reference (each hop is checked again).
    #[arg(long, env = "SVDEBLUR_FETCH_MAX_REDIRECTS", default_value_t = 5,
        value_parser = clap::value_parser!(u64).range(0..=20))]
    pub fetch_max_redirects: u64,
}

/// Parses one entry of `--fetch-schemes`.
pub fn parse_fetch_scheme(s: &str) -> Result<String, String> {
    match s.trim().to_ascii_lowercase().as_str() {
        s @ ("http" | "https") => Ok(s.to_string()),
        other => Err(format!("'{other}': references may use http or https only")),
    }
}

/// Longest public URL accepted.
pub const MAX_PUBLIC_URL_LEN: usize = 2048;

/// A validated public base URL: `http` or `https`, a host, an optional path prefix, no
/// user, query or fragment; kept without a trailing slash, so `{base}/jobs` is an href.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PublicUrl(String);

impl PublicUrl {
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

/// Parses `--public-url`.
pub fn parse_public_url(s: &str) -> Result<PublicUrl, String> {
    if s.len() > MAX_PUBLIC_URL_LEN {
        return Err(format!("longer than {MAX_PUBLIC_URL_LEN} characters"));
    }
    let url = reqwest::Url::parse(s.trim()).map_err(|e| format!("not an absolute URL: {e}"))?;
    if !matches!(url.scheme(), "http" | "https") {
        return Err(format!(
            "the scheme must be http or https, not '{}'",
            url.scheme()
        ));
    }
    if url.host_str().is_none_or(str::is_empty) {
        return Err("the URL has no host".into());
    }
    if !url.username().is_empty() || url.password().is_some() {
        return Err("the URL must not carry a user or password".into());
    }
    if url.query().is_some() || url.fragment().is_some() {
        return Err("the URL must not have a query or fragment".into());
    }
    Ok(PublicUrl(url.as_str().trim_end_matches('/').to_string()))
}

/// An IP address block (`192.0.2.0/24`, `2001:db8::/32`; a bare address is a block of one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cidr {
    pub network: IpAddr,
    pub prefix: u8,
}

impl Cidr {
    /// Whether `ip` lies in the block (an IPv4-mapped IPv6 address counts as its IPv4 one).
    pub fn contains(&self, ip: IpAddr) -> bool {
        let ip = match ip {
            IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
            v4 => v4,
        };
        match (self.network, ip) {
            (IpAddr::V4(n), IpAddr::V4(a)) => {
                let mask = u32::MAX
                    .checked_shl(32 - u32::from(self.prefix))
                    .unwrap_or(0);
                u32::from(n) & mask == u32::from(a) & mask
            }
            (IpAddr::V6(n), IpAddr::V6(a)) => {
                let mask = u128::MAX
                    .checked_shl(128 - u32::from(self.prefix))
                    .unwrap_or(0);
                u128::from(n) & mask == u128::from(a) & mask
            }
            _ => false,
        }
    }
}

/// Parses one entry of `--trusted-proxies`.
pub fn parse_cidr(s: &str) -> Result<Cidr, String> {
    let s = s.trim();
    let (addr, prefix) = match s.split_once('/') {
        Some((a, p)) => (a, Some(p)),
        None => (s, None),
    };
    let network: IpAddr = addr
        .parse()
        .map_err(|_| format!("'{s}' is not an IP address or CIDR block"))?;
    let max = if network.is_ipv4() { 32 } else { 128 };
    let prefix = match prefix {
        None => max,
        Some(p) => p
            .parse::<u8>()
            .ok()
            .filter(|p| *p <= max)
            .ok_or_else(|| format!("'{s}': the prefix length must be 0-{max}"))?,
    };
    Ok(Cidr { network, prefix })
}

/// What a `serve` node does (`--role`); nodes of different roles share one PostgreSQL database.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The API and the workers.
    All,
    /// The API only: jobs it queues are run by worker nodes.
    Api,
    /// The workers only, with health and metrics.
    Worker,
}

impl ServeArgs {
    /// Jobs this node runs at once: none on an `api` node.
    pub fn node_workers(&self) -> usize {
        match self.role {
            Role::Api => 0,
            Role::All | Role::Worker => self.workers,
        }
    }

    pub fn image_limits(&self) -> ImageLimits {
        ImageLimits {
            max_pixels: self.max_pixels,
            max_side: self.max_side,
        }
    }

    /// The blob store `--blobs` names (the data directory's folder when none).
    pub fn blobs(&self) -> crate::Result<BlobsLocation> {
        BlobsLocation::from_url(self.blobs.as_deref())
            .map_err(|e| crate::Error::input("--blobs", "value", e))
    }

    /// The database `--database` names (the data directory's SQLite file when none).
    pub fn database(&self) -> crate::Result<Database> {
        database(self.database.as_deref(), &self.data_dir)
    }

    /// Whether `peer`'s forwarding headers are believed.
    pub fn trusts_proxy(&self, peer: IpAddr) -> bool {
        self.trusted_proxies.iter().any(|c| c.contains(peer))
    }
}

/// How long an idempotency record lives unless `--idempotency-seconds` says (the commands that
/// open the store without serving use it).
pub const DEFAULT_IDEMPOTENCY: Duration = Duration::from_secs(24 * 3600);

/// The database flags of the commands that open the store without serving (`svdeblur token`).
#[derive(Args, Debug, Clone)]
pub struct DatabaseArgs {
    /// The service's data directory (its SQLite database is there unless `--database` says).
    #[arg(long, env = "SVDEBLUR_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// The service's database: `postgres://...` or `sqlite://PATH`, as `svdeblur serve
    /// --database`; none is the SQLite file in `--data-dir`.
    #[arg(long, env = "SVDEBLUR_DATABASE_URL", hide_env_values = true)]
    pub database: Option<String>,
}

impl DatabaseArgs {
    pub fn database(&self) -> crate::Result<Database> {
        database(self.database.as_deref(), &self.data_dir)
    }
}

fn database(url: Option<&str>, data_dir: &Path) -> crate::Result<Database> {
    Database::from_url(url, &database_file(data_dir))
        .map_err(|e| crate::Error::input("--database", "value", e))
}

/// The SQLite file of a data directory.
pub fn database_file(data_dir: &Path) -> PathBuf {
    data_dir.join("svdeblur.sqlite")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn public_urls_are_checked_and_kept_without_a_trailing_slash() {
        let ok = |s: &str| parse_public_url(s).map(|u| u.as_str().to_string());
        assert_eq!(
            ok("https://deblur.example.org/").unwrap(),
            "https://deblur.example.org"
        );
        assert_eq!(
            ok("http://10.1.2.3:8443/svdeblur/").unwrap(),
            "http://10.1.2.3:8443/svdeblur"
        );
        for bad in [
            "deblur.example.org",
            "ftp://x.org",
            "https://u:p@x.org",
            "https://x.org/?a=1",
            "https://x.org/#f",
            "http://",
        ] {
            assert!(ok(bad).is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn cidr_blocks_hold_their_addresses_only() {
        let c = parse_cidr("10.0.0.0/8").unwrap();
        assert!(c.contains("10.200.3.4".parse().unwrap()));
        assert!(!c.contains("11.0.0.1".parse().unwrap()));
        assert!(c.contains("::ffff:10.0.0.1".parse().unwrap()));
        let one = parse_cidr("127.0.0.1").unwrap();
        assert!(one.contains("127.0.0.1".parse().unwrap()));
        assert!(!one.contains("127.0.0.2".parse().unwrap()));
        let v6 = parse_cidr("2001:db8::/32").unwrap();
        assert!(v6.contains("2001:db8:1::5".parse().unwrap()));
        assert!(!v6.contains("2001:db9::5".parse().unwrap()));
        assert!(parse_cidr("0.0.0.0/0")
            .unwrap()
            .contains("8.8.8.8".parse().unwrap()));
        for bad in ["10.0.0.0/33", "::/129", "host.example", "10.0.0.0/x", ""] {
            assert!(parse_cidr(bad).is_err(), "{bad} accepted");
        }
    }
}
