//! Fetching an execute request's inputs given by reference (`{"href": ...}`), with the rules
//! that keep a URL from turning the service against its own network: only the allowed schemes
//! (`--fetch-schemes`, http and https; `file` never), no private, loopback, link-local,
//! unique-local, unspecified, multicast, documentation or otherwise reserved address unless
//! `--fetch-allow` lists it, every redirect hop checked again (at most `--fetch-max-redirects`),
//! a connect timeout and a total one, and a size limit: a `Content-Length` over it is refused
//! from the headers, a body is cut as soon as it passes it.
//!
//! The host's name is resolved here and the connection made to the address that was checked
//! (reqwest's `resolve` pins it), so a name that resolves differently a moment later (DNS
//! rebinding) cannot lead the connection elsewhere. The bytes go to the caller chunk by chunk:
//! the routes stream them into the same blob files and readers as an upload.

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

use reqwest::Url;

use super::config::{parse_cidr, Cidr, ServeArgs};

/// How references are fetched (from the `--fetch-*` flags).
#[derive(Debug, Clone)]
pub struct FetchPolicy {
    pub schemes: Vec<String>,
    pub allow: Vec<Cidr>,
    pub connect_timeout: Duration,
    pub timeout: Duration,
    pub max_redirects: usize,
}

impl FetchPolicy {
    pub fn of(config: &ServeArgs) -> Self {
        FetchPolicy {
            schemes: config.fetch_schemes.clone(),
            allow: config.fetch_allow.clone(),
            connect_timeout: Duration::from_secs(config.fetch_connect_timeout_seconds),
            timeout: Duration::from_secs(config.fetch_timeout_seconds),
            max_redirects: config.fetch_max_redirects as usize,
        }
    }

    /// Whether the service may connect to `ip`: listed by `--fetch-allow`, or a public address.
    pub fn may_connect(&self, ip: IpAddr) -> bool {
        self.allow.iter().any(|c| c.contains(ip)) || !is_reserved(ip)
    }
}

/// The blocks no reference may reach unless `--fetch-allow` lists them: this host, private
/// networks, link-local, unique-local, shared (carrier NAT), unspecified, broadcast,
/// multicast, documentation, benchmarking and reserved addresses, IPv4 and IPv6.
const RESERVED: &[&str] = &[
    "0.0.0.0/8",
    "10.0.0.0/8",
    "100.64.0.0/10",
    "127.0.0.0/8",
    "169.254.0.0/16",
    "172.16.0.0/12",
    "192.0.0.0/24",
    "192.0.2.0/24",
    "192.88.99.0/24",
    "192.168.0.0/16",
    "198.18.0.0/15",
    "198.51.100.0/24",
    "203.0.113.0/24",
    "224.0.0.0/4",
    "240.0.0.0/4",
    "::/128",
    "::1/128",
    "::/96",
    "64:ff9b::/96",
    "64:ff9b:1::/48",
    "100::/64",
    "2001::/23",
    "2001:db8::/32",
    "2002::/16",
    "3fff::/20",
    "fc00::/7",
    "fe80::/10",
    "fec0::/10",
    "ff00::/8",
];

/// Whether `ip` is in one of the [`RESERVED`] blocks (an IPv4-mapped IPv6 address is judged as
/// its IPv4 address).
pub fn is_reserved(ip: IpAddr) -> bool {
    RESERVED.iter().any(|b| {
        parse_cidr(b)
            .expect("the reserved blocks parse")
            .contains(ip)
    })
}

/// Why a reference could not be fetched; the text says it for the client.
#[derive(Debug, Clone, PartialEq)]
pub enum FetchError {
    /// Not an absolute URL, or one with no host.
    BadUrl(String),
    /// A scheme not in `--fetch-schemes`.
    Scheme(String),
    /// The host resolves only to addresses the service may not connect to.
    Refused { host: String, address: IpAddr },
    /// The name did not resolve.
    Resolve { host: String, message: String },
    /// Connecting or reading failed.
    Transfer(String),
    /// The total or connect timeout ran out.
    Timeout(Duration),
    /// The server answered other than 2xx (a redirect without `Location` included).
    Status { status: u16, url: String },
    /// More redirects than `--fetch-max-redirects`.
    Redirects(usize),
    /// Over the size limit: `declared` from `Content-Length`, else at least `received`.
    TooLarge {
        limit: u64,
        declared: Option<u64>,
        received: u64,
    },
    /// The receiver refused a chunk (it could not store it).
    Sink(String),
}

impl FetchError {
    /// The problem kind (`urn:svdeblur:problem:<kind>`).
    pub fn kind(&self) -> &'static str {
        match self {
            FetchError::BadUrl(_) | FetchError::Scheme(_) => "invalid-reference",
            FetchError::Refused { .. } => "reference-refused",
            FetchError::Timeout(_) => "reference-timeout",
            FetchError::TooLarge { .. } => "reference-too-large",
            _ => "reference-unavailable",
        }
    }
}

impl std::fmt::Display for FetchError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FetchError::BadUrl(m) => write!(f, "not a usable absolute URL: {m}"),
            FetchError::Scheme(s) => write!(
                f,
                "the scheme '{s}' is not fetched (the service fetches http and https references only, as --fetch-schemes allows)"
            ),
            FetchError::Refused { host, address } => write!(
                f,
                "'{host}' is {address}, an address the service does not connect to (private, loopback, link-local or otherwise reserved; --fetch-allow can allow it)"
            ),
            FetchError::Resolve { host, message } => {
                write!(f, "the host '{host}' did not resolve: {message}")
            }
            FetchError::Transfer(m) => write!(f, "fetching failed: {m}"),
            FetchError::Timeout(d) => write!(
                f,
                "fetching took longer than {} s (--fetch-timeout-seconds, --fetch-connect-timeout-seconds)",
                d.as_secs_f64()
            ),
            FetchError::Status { status, url } => {
                write!(f, "the server of {url} answered {status}")
            }
            FetchError::Redirects(n) => write!(f, "more than {n} redirects"),
            FetchError::TooLarge {
                limit,
                declared: Some(n),
                ..
            } => write!(
                f,
                "the resource is {n} bytes (Content-Length), {} over the limit of {limit} bytes",
                n - limit
            ),
            FetchError::TooLarge {
                limit, received, ..
            } => write!(
                f,
                "the resource is over the limit of {limit} bytes (cut after {received} bytes, {} over it)",
                received - limit
            ),
            FetchError::Sink(m) => write!(f, "storing what was fetched failed: {m}"),
        }
    }
}

/// What a fetch found, besides the bytes.
#[derive(Debug, Clone)]
pub struct Fetched {
    /// The URL the bytes came from (after redirects).
    pub url: String,
    /// The last path segment of that URL (`frame.tif`), for the readers' format guess.
    pub file_name: String,
    pub size: u64,
}

/// Checks `url`'s scheme and host and returns the address to connect to.
async fn checked_address(policy: &FetchPolicy, url: &Url) -> Result<SocketAddr, FetchError> {
    let scheme = url.scheme();
    if scheme == "file" || !policy.schemes.iter().any(|s| s == scheme) {
        return Err(FetchError::Scheme(scheme.to_string()));
    }
    let host = url
        .host()
        .ok_or_else(|| FetchError::BadUrl("the URL has no host".into()))?;
    let port = url
        .port_or_known_default()
        .ok_or_else(|| FetchError::BadUrl("the URL has no port".into()))?;
    let (name, addresses): (String, Vec<IpAddr>) = match host {
        url::Host::Ipv4(a) => (a.to_string(), vec![IpAddr::V4(a)]),
        url::Host::Ipv6(a) => (a.to_string(), vec![IpAddr::V6(a)]),
        url::Host::Domain(d) => {
            let found =
                tokio::net::lookup_host((d, port))
                    .await
                    .map_err(|e| FetchError::Resolve {
                        host: d.to_string(),
                        message: e.to_string(),
                    })?;
            (d.to_string(), found.map(|s| s.ip()).collect())
        }
    };
    let Some(first) = addresses.first().copied() else {
        return Err(FetchError::Resolve {
            host: name,
            message: "no address".into(),
        });
    };
    match addresses.iter().find(|ip| policy.may_connect(**ip)) {
        Some(ip) => Ok(SocketAddr::new(*ip, port)),
        None => Err(FetchError::Refused {
            host: name,
            address: first,
        }),
    }
}

fn transfer_error(e: reqwest::Error, policy: &FetchPolicy) -> FetchError {
    if e.is_timeout() {
        FetchError::Timeout(policy.connect_timeout)
    } else {
        // The innermost cause says what failed (connection refused, reset, TLS...).
        let mut message = e.to_string();
        let mut source = std::error::Error::source(&e);
        while let Some(s) = source {
            message = s.to_string();
            source = s.source();
        }
        FetchError::Transfer(message)
    }
}

/// Fetches `href` (at most `limit` bytes), handing the body to `sink` chunk by chunk.
pub async fn fetch(
    policy: &FetchPolicy,
    href: &str,
    limit: u64,
    sink: &mut (dyn FnMut(&[u8]) -> Result<(), String> + Send),
) -> Result<Fetched, FetchError> {
    match tokio::time::timeout(policy.timeout, fetch_within(policy, href, limit, sink)).await {
        Ok(result) => result,
        Err(_) => Err(FetchError::Timeout(policy.timeout)),
    }
}

async fn fetch_within(
    policy: &FetchPolicy,
    href: &str,
    limit: u64,
    sink: &mut (dyn FnMut(&[u8]) -> Result<(), String> + Send),
) -> Result<Fetched, FetchError> {
    let mut url = Url::parse(href.trim()).map_err(|e| FetchError::BadUrl(e.to_string()))?;
    let mut hops = 0;
    let mut response = loop {
        let address = checked_address(policy, &url).await?;
        let mut client = reqwest::Client::builder()
            .redirect(reqwest::redirect::Policy::none())
            .connect_timeout(policy.connect_timeout)
            .no_proxy();
        if let Some(url::Host::Domain(d)) = url.host() {
            client = client.resolve(d, address);
        }
        let client = client
            .build()
            .map_err(|e| FetchError::Transfer(e.to_string()))?;
        let response = client
            .get(url.clone())
            .send()
            .await
            .map_err(|e| transfer_error(e, policy))?;
        let status = response.status();
        if status.is_redirection() {
            let next = response
                .headers()
                .get(reqwest::header::LOCATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|l| url.join(l).ok());
            let Some(next) = next else {
                return Err(FetchError::Status {
                    status: status.as_u16(),
                    url: url.to_string(),
                });
            };
            hops += 1;
            if hops > policy.max_redirects {
                return Err(FetchError::Redirects(policy.max_redirects));
            }
            url = next;
            continue;
        }
        if !status.is_success() {
            return Err(FetchError::Status {
                status: status.as_u16(),
                url: url.to_string(),
            });
        }
        break response;
    };
    if let Some(n) = response.content_length().filter(|n| *n > limit) {
        return Err(FetchError::TooLarge {
            limit,
            declared: Some(n),
            received: 0,
        });
    }
    let mut size = 0u64;
    while let Some(chunk) = response
        .chunk()
        .await
        .map_err(|e| transfer_error(e, policy))?
    {
        size += chunk.len() as u64;
        if size > limit {
            return Err(FetchError::TooLarge {
                limit,
                declared: None,
                received: size,
            });
        }
        sink(&chunk).map_err(FetchError::Sink)?;
    }
    let file_name = url
        .path_segments()
        .and_then(|mut s| s.next_back())
        .filter(|s| !s.is_empty())
        .unwrap_or("input")
        .to_string();
    Ok(Fetched {
        url: url.to_string(),
        file_name,
        size,
    })
}

/// Fetches `href` into memory (JSON inputs, at most `limit` bytes).
pub async fn fetch_bytes(
    policy: &FetchPolicy,
    href: &str,
    limit: u64,
) -> Result<(Vec<u8>, Fetched), FetchError> {
    let mut bytes = Vec::new();
    let fetched = fetch(policy, href, limit, &mut |chunk| {
        bytes.extend_from_slice(chunk);
        Ok(())
    })
    .await?;
    Ok((bytes, fetched))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(allow: &[&str]) -> FetchPolicy {
        FetchPolicy {
            schemes: vec!["http".into(), "https".into()],
            allow: allow.iter().map(|c| parse_cidr(c).unwrap()).collect(),
            connect_timeout: Duration::from_secs(1),
            timeout: Duration::from_secs(2),
            max_redirects: 2,
        }
    }

    #[test]
    fn reserved_addresses_are_refused_unless_allowed() {
        let p = policy(&[]);
        for ip in [
            "127.0.0.1",
            "10.1.2.3",
            "172.20.0.1",
            "192.168.1.1",
            "169.254.169.254",
            "0.0.0.0",
            "224.0.0.1",
            "192.0.2.7",
            "198.51.100.1",
            "203.0.113.9",
            "100.64.0.1",
            "255.255.255.255",
            "::1",
            "::",
            "fe80::1",
            "fd00::1",
            "ff02::1",
            "2001:db8::1",
            "::ffff:127.0.0.1",
            "::ffff:10.0.0.1",
        ] {
            assert!(!p.may_connect(ip.parse().unwrap()), "{ip} allowed");
        }
        for ip in ["8.8.8.8", "1.1.1.1", "2606:4700:4700::1111", "151.101.1.1"] {
            assert!(p.may_connect(ip.parse().unwrap()), "{ip} refused");
        }
        let lo = policy(&["127.0.0.0/8"]);
        assert!(lo.may_connect("127.0.0.1".parse().unwrap()));
        assert!(!lo.may_connect("10.0.0.1".parse().unwrap()));
    }

    #[tokio::test]
    async fn schemes_and_addresses_are_checked_before_connecting() {
        let p = policy(&[]);
        let check = |u: &str| {
            let p = p.clone();
            let u = Url::parse(u).unwrap();
            async move { checked_address(&p, &u).await }
        };
        assert_eq!(
            check("file:///etc/passwd").await,
            Err(FetchError::Scheme("file".into()))
        );
        assert_eq!(
            check("ftp://example.org/x").await,
            Err(FetchError::Scheme("ftp".into()))
        );
        assert!(matches!(
            check("http://127.0.0.1:9/x").await,
            Err(FetchError::Refused { address, .. }) if address == "127.0.0.1".parse::<IpAddr>().unwrap()
        ));
        assert!(matches!(
            check("http://[::1]:9/x").await,
            Err(FetchError::Refused { .. })
        ));
        assert!(matches!(
            check("http://localhost:9/x").await,
            Err(FetchError::Refused { .. })
        ));
        let https_only = FetchPolicy {
            schemes: vec!["https".into()],
            ..policy(&["127.0.0.0/8"])
        };
        let u = Url::parse("http://127.0.0.1:9/x").unwrap();
        assert_eq!(
            checked_address(&https_only, &u).await,
            Err(FetchError::Scheme("http".into()))
        );
    }
}
