//! A blocking HTTP client of the cloud ingest API (`eds-cloud`, docs/api.md), shared by
//! `eds push` and, later, the link-aware uplink.
//!
//! Every call that fails with a connection error or with `502`/`503`/`504` is retried a few
//! times with a short, growing backoff (honouring a small `Retry-After`); every call of the API
//! is idempotent on the server side (re-sent records are acknowledged as duplicates, chunks
//! and checkpoints are create-if-absent), so a retry after a lost answer is safe. Any other
//! answer outside 2xx is returned as a [`Refusal`] carrying the server's error envelope
//! `{"error": {"code", "message", "index", "sequence"}}`.

use std::io::Read;
use std::time::Duration;

use eds_proto::record::Hash;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Media type of record streams (`EDSRECS1`).
pub const RECORDS_MEDIA_TYPE: &str = "application/vnd.edgesentry.records";

/// Largest JSON answer read into memory.
const MAX_JSON_BYTES: u64 = 16 << 20;

/// How often and how patiently to retry.
#[derive(Debug, Clone, Copy)]
pub struct RetryPolicy {
    /// Attempts in total (at least 1).
    pub attempts: u32,
    /// Wait before the first retry; doubled for each further one.
    pub first_backoff: Duration,
    /// Upper bound of one wait (also caps `Retry-After`).
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        RetryPolicy {
            attempts: 4,
            first_backoff: Duration::from_millis(250),
            max_backoff: Duration::from_secs(2),
        }
    }
}

/// Client settings.
#[derive(Debug, Clone, Copy)]
pub struct ClientOptions {
    /// Retries of transient failures.
    pub retry: RetryPolicy,
    /// Time to establish a connection.
    pub connect_timeout: Duration,
    /// Time to wait for data of an answer (the server verifies a whole batch before it
    /// answers).
    pub read_timeout: Duration,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            retry: RetryPolicy::default(),
            connect_timeout: Duration::from_secs(5),
            read_timeout: Duration::from_secs(120),
        }
    }
}

/// The server's answer to a request it did not accept.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    /// Request method.
    pub method: &'static str,
    /// Request URL.
    pub url: String,
    /// HTTP status.
    pub status: u16,
    /// Stable machine code of the error envelope (`unknown_device`, `equivocation`, ...);
    /// `None` when the body was not an envelope (e.g. a proxy's page).
    pub code: Option<String>,
    /// The envelope's message, or the start of the body.
    pub message: String,
    /// Position of the offending record in the batch, when the server names one.
    pub index: Option<u64>,
    /// Sequence of the offending record, when the server names one.
    pub sequence: Option<u64>,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {}: HTTP {} {}: {}",
            self.method,
            self.url,
            self.status,
            self.code.as_deref().unwrap_or("(no error code)"),
            self.message
        )?;
        if let Some(i) = self.index {
            write!(f, " (batch index {i}")?;
            if let Some(s) = self.sequence {
                write!(f, ", sequence {s}")?;
            }
            write!(f, ")")?;
        } else if let Some(s) = self.sequence {
            write!(f, " (sequence {s})")?;
        }
        Ok(())
    }
}

/// Why a call failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The server refused the request (4xx): retrying the same request will not help.
    #[error("{0}")]
    Refused(Box<Refusal>),
    /// The server failed (5xx), after the retries for the transient ones.
    #[error("server error after {attempts} attempt(s): {refusal}")]
    Server {
        /// The last answer.
        refusal: Box<Refusal>,
        /// Attempts made.
        attempts: u32,
    },
    /// No answer: connection refused or reset, timeout, DNS, TLS (after the retries).
    #[error("{method} {url}: no answer after {attempts} attempt(s): {message}")]
    Unreachable {
        /// Request method.
        method: &'static str,
        /// Request URL.
        url: String,
        /// The transport error.
        message: String,
        /// Attempts made.
        attempts: u32,
    },
    /// A 2xx answer that is not what the API documents.
    #[error("{method} {url}: unexpected answer: {message}")]
    Protocol {
        /// Request method.
        method: &'static str,
        /// Request URL.
        url: String,
        /// What is wrong.
        message: String,
    },
    /// The base URL is unusable.
    #[error("invalid server URL {url:?}: {message}")]
    InvalidUrl {
        /// The URL as given.
        url: String,
        /// Why.
        message: String,
    },
}

impl ClientError {
    /// The refusal, when the server answered 4xx.
    pub fn refusal(&self) -> Option<&Refusal> {
        match self {
            ClientError::Refused(r) => Some(r),
            _ => None,
        }
    }

    /// The server's error code, when it answered with an envelope (4xx or 5xx).
    pub fn code(&self) -> Option<&str> {
        match self {
            ClientError::Refused(r) | ClientError::Server { refusal: r, .. } => r.code.as_deref(),
            _ => None,
        }
    }
}

/// `GET /v1/devices/{id}/head`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct RemoteHead {
    /// Sequence of the last stored record.
    pub sequence: u64,
    /// Its record hash, hex.
    pub record_hash: String,
    /// Number of stored records.
    pub records: u64,
}

/// One record of a batch answer.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct RecordResult {
    /// Sequence number.
    pub sequence: u64,
    /// Record hash, hex.
    pub record_hash: String,
    /// `stored` or `duplicate`.
    pub status: String,
}

/// Answer to `POST /v1/devices/{id}/records`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct BatchOutcome {
    /// Per record, in batch order.
    pub results: Vec<RecordResult>,
    /// Records written now.
    pub stored: u64,
    /// Records that were already stored.
    pub duplicates: u64,
    /// The device head after the batch.
    pub head: Option<RemoteHead>,
}

/// Answer to `GET /v1/blobs/{hash}` and `PUT /v1/blobs/{hash}/chunks/{offset}`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct BlobStatus {
    /// BLAKE3, hex.
    pub hash: String,
    /// Length the referencing record states.
    pub length: u64,
    /// Whether the whole blob is stored and verified.
    pub complete: bool,
    /// Byte ranges `[start, end)` received so far.
    pub received: Vec<[u64; 2]>,
    /// Bytes still missing.
    pub missing_bytes: u64,
    /// Every chunk the server holds, with its BLAKE3 (from anyone: trust only those that match
    /// your own bytes, [`BlobStatus::own_chunks`]).
    #[serde(default)]
    pub chunks: Vec<ChunkInfo>,
}

/// A chunk the server holds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChunkInfo {
    /// Offset in the blob.
    pub offset: u64,
    /// Length.
    pub length: u64,
    /// BLAKE3 of its bytes, hex (`None` from an older server).
    #[serde(default)]
    pub blake3: Option<String>,
}

impl ChunkInfo {
    /// The chunk of `content` at `offset`.
    pub fn of(content: &[u8], offset: u64, length: u64) -> ChunkInfo {
        let bytes = &content[offset as usize..(offset + length) as usize];
        ChunkInfo {
            offset,
            length,
            blake3: Some(hex::encode(eds_shared::sign::blob_hash(bytes))),
        }
    }
}

impl BlobStatus {
    /// The server's chunks that are bytes of `content` (the blob the caller holds): a chunk
    /// sent by anyone else with other bytes is not among them.
    pub fn own_chunks(&self, content: &[u8]) -> Vec<ChunkInfo> {
        self.chunks
            .iter()
            .filter(|c| {
                c.offset
                    .checked_add(c.length)
                    .is_some_and(|end| end <= content.len() as u64)
                    && c.blake3.is_some()
                    && ChunkInfo::of(content, c.offset, c.length).blake3 == c.blake3
            })
            .cloned()
            .collect()
    }

    /// [`BlobStatus::missing_ranges`] counting only the chunks in `own`.
    pub fn missing_except(&self, own: &[ChunkInfo]) -> Vec<(u64, u64)> {
        BlobStatus {
            received: own
                .iter()
                .map(|c| [c.offset, c.offset + c.length])
                .collect(),
            ..self.clone()
        }
        .missing_ranges()
    }

    /// The byte ranges `[start, end)` of `0..length` the server does not have, in order.
    pub fn missing_ranges(&self) -> Vec<(u64, u64)> {
        if self.complete {
            return Vec::new();
        }
        let mut have: Vec<(u64, u64)> = self
            .received
            .iter()
            .map(|[s, e]| (*s.min(&self.length), *e.min(&self.length)))
            .filter(|(s, e)| s < e)
            .collect();
        have.sort_unstable();
        let mut out = Vec::new();
        let mut pos = 0;
        for (s, e) in have {
            if s > pos {
                out.push((pos, s));
            }
            pos = pos.max(e);
        }
        if pos < self.length {
            out.push((pos, self.length));
        }
        out
    }
}

/// Answer to `POST /v1/devices/{id}/checkpoints`: the countersigned checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct Receipt {
    /// Device.
    pub device_id: String,
    /// Tree size (records covered).
    pub size: u64,
    /// Merkle root, hex.
    pub root: String,
    /// The signed note, with the device's and the cloud's signatures.
    pub checkpoint: String,
    /// The cloud's public key, hex.
    pub cloud_public_key: String,
    /// The cloud's signed-note key name.
    pub cloud_name: String,
}

#[derive(Deserialize)]
struct Envelope {
    error: EnvelopeBody,
}

#[derive(Deserialize)]
struct EnvelopeBody {
    code: String,
    #[serde(default)]
    message: String,
    #[serde(default)]
    index: Option<u64>,
    #[serde(default)]
    sequence: Option<u64>,
}

/// The answer to a flag frame.
#[derive(Debug, Clone, Deserialize, PartialEq, Eq)]
pub struct FrameAck {
    /// Hash of the flag record the frame summarises, hex.
    pub record_hash: String,
    /// Its sequence.
    pub sequence: u64,
    /// `queued` or `duplicate`.
    pub status: String,
}

/// A blocking client of one ingest server.
#[derive(Debug, Clone)]
pub struct Client {
    agent: ureq::Agent,
    base: String,
    options: ClientOptions,
}

/// What one attempt produced.
enum Attempt {
    Ok(ureq::Response),
    /// Worth another try, after at least this long.
    Transient(ClientError, Option<Duration>),
    Final(ClientError),
}

impl Client {
    /// A client of the server at `base_url` (`http://host:port` or `https://...`, optionally
    /// with a path prefix).
    pub fn new(base_url: &str, options: ClientOptions) -> Result<Self, ClientError> {
        let base = base_url.trim_end_matches('/').to_owned();
        let invalid = |message: &str| ClientError::InvalidUrl {
            url: base_url.to_owned(),
            message: message.to_owned(),
        };
        let rest = base
            .strip_prefix("http://")
            .or_else(|| base.strip_prefix("https://"))
            .ok_or_else(|| invalid("must start with http:// or https://"))?;
        if rest.is_empty() || rest.starts_with('/') {
            return Err(invalid("no host"));
        }
        let agent = ureq::AgentBuilder::new()
            .timeout_connect(options.connect_timeout)
            .timeout_read(options.read_timeout)
            .timeout_write(options.read_timeout)
            .user_agent(concat!("eds/", env!("CARGO_PKG_VERSION")))
            .build();
        Ok(Client {
            agent,
            base,
            options,
        })
    }

    /// The base URL (without a trailing slash).
    pub fn base_url(&self) -> &str {
        &self.base
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Sends one request (with retries) and returns the 2xx response.
    fn send(
        &self,
        method: &'static str,
        path: &str,
        body: Option<(&str, &[u8])>,
    ) -> Result<ureq::Response, ClientError> {
        let url = self.url(path);
        let policy = self.options.retry;
        let attempts = policy.attempts.max(1);
        let mut backoff = policy.first_backoff;
        let mut attempt = 0;
        loop {
            attempt += 1;
            match self.attempt(method, &url, body, attempt) {
                Attempt::Ok(r) => return Ok(r),
                Attempt::Final(e) => return Err(e),
                Attempt::Transient(e, _) if attempt >= attempts => return Err(e),
                Attempt::Transient(_, retry_after) => {
                    let wait = retry_after.map_or(backoff, |r| r.max(backoff));
                    std::thread::sleep(wait.min(policy.max_backoff));
                    backoff = (backoff * 2).min(policy.max_backoff);
                }
            }
        }
    }

    fn attempt(
        &self,
        method: &'static str,
        url: &str,
        body: Option<(&str, &[u8])>,
        attempt: u32,
    ) -> Attempt {
        let req = self.agent.request(method, url);
        let result = match body {
            Some((content_type, bytes)) => req.set("Content-Type", content_type).send_bytes(bytes),
            None => req.call(),
        };
        match result {
            Ok(r) => Attempt::Ok(r),
            Err(ureq::Error::Status(status, resp)) => {
                let retry_after = resp
                    .header("Retry-After")
                    .and_then(|v| v.trim().parse::<u64>().ok())
                    .map(Duration::from_secs);
                let refusal = Box::new(refusal_of(method, url, status, resp));
                if status >= 500 {
                    let e = ClientError::Server {
                        refusal,
                        attempts: attempt,
                    };
                    if matches!(status, 502..=504) {
                        Attempt::Transient(e, retry_after)
                    } else {
                        Attempt::Final(e)
                    }
                } else {
                    Attempt::Final(ClientError::Refused(refusal))
                }
            }
            Err(ureq::Error::Transport(t)) => {
                let e = ClientError::Unreachable {
                    method,
                    url: url.to_owned(),
                    message: t.to_string(),
                    attempts: attempt,
                };
                match t.kind() {
                    // BadStatus: the connection closed before a whole answer (a server that
                    // died mid-request); every call is idempotent, so trying again is safe.
                    ureq::ErrorKind::ConnectionFailed
                    | ureq::ErrorKind::Io
                    | ureq::ErrorKind::BadStatus
                    | ureq::ErrorKind::Dns
                    | ureq::ErrorKind::ProxyConnect => Attempt::Transient(e, None),
                    ureq::ErrorKind::InvalidUrl | ureq::ErrorKind::UnknownScheme => {
                        Attempt::Final(ClientError::InvalidUrl {
                            url: url.to_owned(),
                            message: t.to_string(),
                        })
                    }
                    _ => Attempt::Final(e),
                }
            }
        }
    }

    fn json<T: DeserializeOwned>(
        &self,
        method: &'static str,
        path: &str,
        body: Option<(&str, &[u8])>,
    ) -> Result<T, ClientError> {
        let resp = self.send(method, path, body)?;
        let url = self.url(path);
        let mut bytes = Vec::new();
        resp.into_reader()
            .take(MAX_JSON_BYTES)
            .read_to_end(&mut bytes)
            .map_err(|e| ClientError::Unreachable {
                method,
                url: url.clone(),
                message: format!("reading the answer: {e}"),
                attempts: 1,
            })?;
        serde_json::from_slice(&bytes).map_err(|e| ClientError::Protocol {
            method,
            url,
            message: format!("{e}: {}", preview(&bytes)),
        })
    }

    /// `GET {path}`: the raw body of a 2xx answer (e.g. a bundle or a record stream).
    pub fn get_bytes(&self, path: &str) -> Result<Vec<u8>, ClientError> {
        let resp = self.send("GET", path, None)?;
        let mut bytes = Vec::new();
        resp.into_reader()
            .read_to_end(&mut bytes)
            .map_err(|e| ClientError::Unreachable {
                method: "GET",
                url: self.url(path),
                message: format!("reading the answer: {e}"),
                attempts: 1,
            })?;
        Ok(bytes)
    }

    /// The device's stored head; `None` when the server stores no record of it yet
    /// (`404 no_records`). An unregistered device is a [`ClientError::Refused`] with code
    /// `unknown_device`.
    pub fn head(&self, device: &str) -> Result<Option<RemoteHead>, ClientError> {
        match self.json("GET", &format!("/v1/devices/{device}/head"), None) {
            Ok(h) => Ok(Some(h)),
            Err(ClientError::Refused(r))
                if r.status == 404 && r.code.as_deref() == Some("no_records") =>
            {
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// Submits a record stream (`EDSRECS1` header and frames).
    pub fn submit_records(&self, device: &str, stream: &[u8]) -> Result<BatchOutcome, ClientError> {
        self.json(
            "POST",
            &format!("/v1/devices/{device}/records"),
            Some((RECORDS_MEDIA_TYPE, stream)),
        )
    }

    /// What the server holds of a blob (`409 blob_not_referenced` before a stored record
    /// references it).
    pub fn blob_status(&self, hash: &Hash) -> Result<BlobStatus, ClientError> {
        self.json("GET", &format!("/v1/blobs/{}", hex::encode(hash)), None)
    }

    /// Uploads the bytes of a blob at `offset`; returns the status after the chunk.
    pub fn put_chunk(
        &self,
        hash: &Hash,
        offset: u64,
        chunk: &[u8],
    ) -> Result<BlobStatus, ClientError> {
        self.json(
            "PUT",
            &format!("/v1/blobs/{}/chunks/{offset}", hex::encode(hash)),
            Some(("application/octet-stream", chunk)),
        )
    }

    /// Asks the server to join exactly these chunks (in offset order, together covering the
    /// blob) into the blob; returns the status after it.
    pub fn join_blob(&self, hash: &Hash, chunks: &[ChunkInfo]) -> Result<BlobStatus, ClientError> {
        let body =
            serde_json::to_vec(&serde_json::json!({ "chunks": chunks })).expect("chunks serialize");
        self.json(
            "POST",
            &format!("/v1/blobs/{}/join", hex::encode(hash)),
            Some(("application/json", &body)),
        )
    }

    /// Submits one compact signed flag frame (docs/formats.md § Uplink frames) ahead of its
    /// record.
    pub fn post_flag_frame(&self, device: &str, frame: &[u8]) -> Result<FrameAck, ClientError> {
        self.json(
            "POST",
            &format!("/v1/devices/{device}/flag-frames"),
            Some(("application/vnd.edgesentry.flag-frame", frame)),
        )
    }

    /// Submits AIS beacons (26 bytes each, concatenated), as a shore gateway would forward them.
    pub fn post_beacons(&self, beacons: &[u8]) -> Result<serde_json::Value, ClientError> {
        self.json(
            "POST",
            "/v1/beacons",
            Some(("application/vnd.edgesentry.beacons", beacons)),
        )
    }

    /// Submits a signed checkpoint; returns the cloud's receipt (the countersigned checkpoint).
    pub fn post_checkpoint(&self, device: &str, signed: &str) -> Result<Receipt, ClientError> {
        self.json(
            "POST",
            &format!("/v1/devices/{device}/checkpoints"),
            Some(("text/plain; charset=utf-8", signed.as_bytes())),
        )
    }
}

fn preview(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(200)]).into_owned();
    if text.is_empty() {
        "(empty body)".into()
    } else {
        text
    }
}

fn refusal_of(method: &'static str, url: &str, status: u16, resp: ureq::Response) -> Refusal {
    let mut bytes = Vec::new();
    let _ = resp.into_reader().take(64 * 1024).read_to_end(&mut bytes);
    match serde_json::from_slice::<Envelope>(&bytes) {
        Ok(Envelope { error: e }) => Refusal {
            method,
            url: url.to_owned(),
            status,
            code: Some(e.code),
            message: e.message,
            index: e.index,
            sequence: e.sequence,
        },
        Err(_) => Refusal {
            method,
            url: url.to_owned(),
            status,
            code: None,
            message: preview(&bytes).trim().to_owned(),
            index: None,
            sequence: None,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(length: u64, received: &[[u64; 2]]) -> BlobStatus {
        BlobStatus {
            hash: String::new(),
            length,
            complete: false,
            received: received.to_vec(),
            missing_bytes: 0,
            chunks: vec![],
        }
    }

    #[test]
    fn missing_ranges_are_the_complement_of_received() {
        assert_eq!(status(10, &[]).missing_ranges(), vec![(0, 10)]);
        assert_eq!(
            status(100, &[[10, 20], [15, 30], [50, 100]]).missing_ranges(),
            vec![(0, 10), (30, 50)]
        );
        assert_eq!(status(10, &[[0, 10]]).missing_ranges(), vec![]);
        let mut done = status(10, &[]);
        done.complete = true;
        assert!(done.missing_ranges().is_empty());
    }

    #[test]
    fn bad_base_urls_are_refused() {
        for url in ["localhost:8080", "ftp://x", "http://", "http:///v1"] {
            assert!(
                matches!(
                    Client::new(url, ClientOptions::default()),
                    Err(ClientError::InvalidUrl { .. })
                ),
                "{url}"
            );
        }
        let c = Client::new("http://127.0.0.1:1/", ClientOptions::default()).unwrap();
        assert_eq!(c.base_url(), "http://127.0.0.1:1");
    }
}
