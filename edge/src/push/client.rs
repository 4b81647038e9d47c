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
use std::sync::Arc;
use std::time::Duration;

use eds_proto::record::Hash;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Media type of record streams (`EDSRECS1`).
pub const RECORDS_MEDIA_TYPE: &str = "application/vnd.edgesentry.records";

/// Media type of the compact binary acknowledgements (docs/formats.md §3.1), asked for with
/// [`ClientOptions::compact_acks`].
pub const ACK_MEDIA_TYPE: &str = "application/vnd.edgesentry.ack";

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
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// Retries of transient failures.
    pub retry: RetryPolicy,
    /// Time to establish a connection.
    pub connect_timeout: Duration,
    /// Time to wait for data of an answer (the server verifies a whole batch before it
    /// answers).
    pub read_timeout: Duration,
    /// Ask for the compact binary acknowledgements of record batches and blob chunks
    /// (`Accept: application/vnd.edgesentry.ack`, docs/formats.md §3.1): a few dozen bytes
    /// instead of JSON that grows with the batch or the upload, for narrow links. A server
    /// that answers JSON anyway is understood too (the answer's `Content-Type` decides).
    pub compact_acks: bool,
    /// A bearer token sent with every request (`Authorization: Bearer …`): the ingest's read
    /// routes need one when it has scoped access configured (docs/api.md § Access).
    pub bearer: Option<String>,
    /// TLS: the CA to trust and the client certificate (`--ca-file`, `--client-cert`,
    /// `--client-key`; [`tls_config`]); `None`: the public web roots, no client certificate.
    pub tls: Option<Arc<rustls::ClientConfig>>,
}

/// The rustls configuration of `tls` (CA file, client certificate and key), `None` when
/// nothing is set; the error names the file.
pub fn tls_config(
    tls: &eds_shared::tls::ClientTls,
) -> Result<Option<Arc<rustls::ClientConfig>>, String> {
    if tls.is_empty() {
        return Ok(None);
    }
    eds_shared::tls::client_config(tls, || {
        rustls::RootCertStore::from_iter(webpki_roots::TLS_SERVER_ROOTS.iter().cloned())
    })
    .map(Some)
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            retry: RetryPolicy::default(),
            connect_timeout: Duration::from_secs(5),
            read_timeout: Duration::from_secs(120),
            compact_acks: false,
            bearer: None,
            tls: None,
        }
    }
}

/// Reads a bearer token from a file (the token on its first line); the error names the file.
pub fn read_token_file(path: &std::path::Path) -> Result<String, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let t = text.lines().next().unwrap_or("").trim();
    if t.is_empty() || t.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(format!(
            "{}: expected a bearer token on the first line",
            path.display()
        ));
    }
    Ok(t.to_owned())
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
        /// Whether the connection was never made (refused, no route, DNS), so no byte of the
        /// request left.
        before_connect: bool,
    },
    /// The TLS handshake failed on a certificate (the server's is not vouched for by the CA
    /// trusted, or ours was refused): retrying cannot help; the configuration must change.
    #[error(
        "{method} {url}: TLS failed: {message} (the server's certificate must be issued by the \
         CA of --ca-file / ca_file; a client certificate by the ingest's client CA)"
    )]
    Tls {
        /// Request method.
        method: &'static str,
        /// Request URL.
        url: String,
        /// The TLS error.
        message: String,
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
    /// Per record, in batch order (empty for a compact answer: see `compact`).
    pub results: Vec<RecordResult>,
    /// Records written now.
    pub stored: u64,
    /// Records that were already stored.
    pub duplicates: u64,
    /// The device head after the batch. From a compact answer only when the batch's last
    /// record is the head (the head's hash is not in it otherwise).
    pub head: Option<RemoteHead>,
    /// Set when the server answered with the compact acknowledgement (docs/formats.md §3.1):
    /// what it acknowledges instead of one result per record.
    #[serde(skip)]
    pub compact: Option<CompactBatchAck>,
}

/// The commitment of a compact records acknowledgement: the server stores, for the batch of
/// `count` records from `first`, a chain whose record at `first + count - 1` has the hash
/// `last_hash`. Records are hash-chained, so that hash being the one of the last record sent
/// acknowledges every record of the batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CompactBatchAck {
    /// Sequence of the batch's first record.
    pub first: u64,
    /// Records in the batch.
    pub count: u64,
    /// The device's stored record count after the batch (`first + count`, or more when the
    /// batch re-sent records below the head).
    pub head_records: u64,
    /// Record hash stored at sequence `first + count - 1`.
    pub last_hash: Hash,
}

/// Length of a compact records acknowledgement.
const RECORDS_ACK_LEN: usize = 62;
/// Length of a compact chunk acknowledgement without its ranges.
const CHUNK_ACK_FIXED_LEN: usize = 23;

fn be_u64(b: &[u8]) -> u64 {
    u64::from_be_bytes(b.try_into().expect("8 bytes"))
}

fn be_u32(b: &[u8]) -> u64 {
    u64::from(u32::from_be_bytes(b.try_into().expect("4 bytes")))
}

fn ack_header(b: &[u8], tag: u8, what: &str) -> Result<(), String> {
    match b {
        [] => Err(format!("empty {what} acknowledgement")),
        [t, ..] if *t != tag => Err(format!(
            "not a {what} acknowledgement: first byte 0x{t:02x}, expected 0x{tag:02x}"
        )),
        [_] => Err(format!("{what} acknowledgement truncated after 1 byte")),
        [_, v, ..] if *v != 1 => Err(format!(
            "{what} acknowledgement version {v}, this client reads version 1"
        )),
        _ => Ok(()),
    }
}

/// Decodes a compact records acknowledgement (docs/formats.md §3.1): exactly 62 bytes, tag
/// `R`, version 1, a non-empty batch with `stored + duplicates = count` and
/// `head_records >= first + count`. The error says what is wrong.
pub fn decode_records_ack(b: &[u8]) -> Result<BatchOutcome, String> {
    ack_header(b, b'R', "records")?;
    if b.len() != RECORDS_ACK_LEN {
        return Err(format!(
            "records acknowledgement of {} bytes, expected {RECORDS_ACK_LEN}",
            b.len()
        ));
    }
    let first = be_u64(&b[2..10]);
    let count = be_u32(&b[10..14]);
    let stored = be_u32(&b[14..18]);
    let duplicates = be_u32(&b[18..22]);
    let head_records = be_u64(&b[22..30]);
    let last_hash: Hash = b[30..62].try_into().expect("32 bytes");
    if count == 0 {
        return Err("records acknowledgement of an empty batch".into());
    }
    if stored + duplicates != count {
        return Err(format!(
            "records acknowledgement counts {stored} stored + {duplicates} duplicates for {count} records"
        ));
    }
    let end = first
        .checked_add(count)
        .filter(|end| *end <= head_records)
        .ok_or_else(|| {
            format!(
                "records acknowledgement of records {first}..{} with a head of {head_records} records",
                first.saturating_add(count)
            )
        })?;
    Ok(BatchOutcome {
        results: Vec::new(),
        stored,
        duplicates,
        head: (head_records == end).then(|| RemoteHead {
            sequence: end - 1,
            record_hash: hex::encode(last_hash),
            records: end,
        }),
        compact: Some(CompactBatchAck {
            first,
            count,
            head_records,
            last_hash,
        }),
    })
}

/// Decodes a compact chunk acknowledgement of blob `hash` (docs/formats.md §3.1) into the
/// status it stands for (without the chunk list: `GET /v1/blobs/{hash}` has it): tag `C`,
/// version 1, complete 0 or 1, the ranges sorted, disjoint, not touching and inside the blob,
/// none when complete, `missing_bytes` the length they leave, nothing after them.
pub fn decode_chunk_ack(b: &[u8], hash: &Hash) -> Result<BlobStatus, String> {
    ack_header(b, b'C', "chunk")?;
    if b.len() < CHUNK_ACK_FIXED_LEN {
        return Err(format!(
            "chunk acknowledgement truncated: {} bytes, at least {CHUNK_ACK_FIXED_LEN} expected",
            b.len()
        ));
    }
    let complete = match b[2] {
        0 => false,
        1 => true,
        x => {
            return Err(format!(
                "chunk acknowledgement complete flag {x}, expected 0 or 1"
            ))
        }
    };
    let length = be_u64(&b[3..11]);
    let missing_bytes = be_u64(&b[11..19]);
    let n = be_u32(&b[19..23]);
    let want = (n as usize)
        .checked_mul(16)
        .and_then(|r| r.checked_add(CHUNK_ACK_FIXED_LEN));
    if want != Some(b.len()) {
        return Err(format!(
            "chunk acknowledgement of {} bytes for {n} ranges ({} expected)",
            b.len(),
            CHUNK_ACK_FIXED_LEN as u128 + 16 * u128::from(n)
        ));
    }
    let mut received: Vec<[u64; 2]> = Vec::with_capacity(n as usize);
    let mut have = 0u64;
    for r in b[CHUNK_ACK_FIXED_LEN..].chunks_exact(16) {
        let (start, end) = (be_u64(&r[..8]), be_u64(&r[8..]));
        let after_previous = received.last().is_none_or(|[_, e]| start > *e);
        if !(start < end && end <= length && after_previous) {
            return Err(format!(
                "chunk acknowledgement range {start}..{end} is empty, past the blob's {length} bytes or not after the previous range"
            ));
        }
        have += end - start;
        received.push([start, end]);
    }
    if complete && (n > 0 || missing_bytes > 0) {
        return Err(format!(
            "chunk acknowledgement of a complete blob with {n} ranges and {missing_bytes} missing bytes"
        ));
    }
    if !complete && missing_bytes != length - have {
        return Err(format!(
            "chunk acknowledgement says {missing_bytes} bytes missing, its ranges leave {}",
            length - have
        ));
    }
    Ok(BlobStatus {
        hash: hex::encode(hash),
        length,
        complete,
        received,
        missing_bytes,
        chunks: Vec::new(),
    })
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

/// Whether a transport error is a certificate problem (rustls's `invalid peer certificate`,
/// or an alert the server sent about ours), not a network one.
fn is_certificate_error(t: &ureq::Transport) -> bool {
    let m = t.to_string();
    m.contains("invalid peer certificate")
        || m.contains("received fatal alert: Bad")
        || m.contains("CertificateRequired")
        || m.contains("UnknownCA")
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
        let mut agent = ureq::AgentBuilder::new()
            .timeout_connect(options.connect_timeout)
            .timeout_read(options.read_timeout)
            .timeout_write(options.read_timeout)
            .user_agent(concat!("eds/", env!("CARGO_PKG_VERSION")));
        if let Some(tls) = &options.tls {
            agent = agent.tls_config(tls.clone());
        }
        let agent = agent.build();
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
        self.send_accepting(method, path, body, None)
    }

    /// [`Client::send`] with an `Accept` header.
    fn send_accepting(
        &self,
        method: &'static str,
        path: &str,
        body: Option<(&str, &[u8])>,
        accept: Option<&str>,
    ) -> Result<ureq::Response, ClientError> {
        let url = self.url(path);
        let policy = self.options.retry;
        let attempts = policy.attempts.max(1);
        let mut backoff = policy.first_backoff;
        let mut attempt = 0;
        loop {
            attempt += 1;
            match self.attempt(method, &url, body, accept, attempt) {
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
        accept: Option<&str>,
        attempt: u32,
    ) -> Attempt {
        let mut req = self.agent.request(method, url);
        if let Some(t) = &self.options.bearer {
            req = req.set("Authorization", &format!("Bearer {t}"));
        }
        if let Some(accept) = accept {
            req = req.set("Accept", accept);
        }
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
            Err(ureq::Error::Transport(t)) if is_certificate_error(&t) => {
                Attempt::Final(ClientError::Tls {
                    method,
                    url: url.to_owned(),
                    message: t.to_string(),
                })
            }
            Err(ureq::Error::Transport(t)) => {
                let e = ClientError::Unreachable {
                    method,
                    url: url.to_owned(),
                    message: t.to_string(),
                    attempts: attempt,
                    before_connect: matches!(
                        t.kind(),
                        ureq::ErrorKind::ConnectionFailed | ureq::ErrorKind::Dns
                    ),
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
                before_connect: false,
            })?;
        serde_json::from_slice(&bytes).map_err(|e| ClientError::Protocol {
            method,
            url,
            message: format!("{e}: {}", preview(&bytes)),
        })
    }

    /// A call of `route` whose 2xx answer may be a compact acknowledgement: asks for one when
    /// [`ClientOptions::compact_acks`] is set, and decodes the answer by its `Content-Type`
    /// (`decode` for [`ACK_MEDIA_TYPE`], JSON otherwise, e.g. from a server that predates it).
    fn ack<T: DeserializeOwned>(
        &self,
        method: &'static str,
        route: &str,
        path: &str,
        body: Option<(&str, &[u8])>,
        decode: impl FnOnce(&[u8]) -> Result<T, String>,
    ) -> Result<T, ClientError> {
        let accept = self.options.compact_acks.then_some(ACK_MEDIA_TYPE);
        let resp = self.send_accepting(method, path, body, accept)?;
        let url = self.url(path);
        let compact = resp
            .header("Content-Type")
            .is_some_and(|v| is_media_type(v, ACK_MEDIA_TYPE));
        let mut bytes = Vec::new();
        resp.into_reader()
            .take(MAX_JSON_BYTES)
            .read_to_end(&mut bytes)
            .map_err(|e| ClientError::Unreachable {
                method,
                url: url.clone(),
                message: format!("reading the answer: {e}"),
                attempts: 1,
                before_connect: false,
            })?;
        let result = if compact {
            decode(&bytes).map_err(|m| {
                format!(
                    "malformed compact acknowledgement of {method} {route} ({} bytes): {m}",
                    bytes.len()
                )
            })
        } else {
            serde_json::from_slice(&bytes).map_err(|e| format!("{e}: {}", preview(&bytes)))
        };
        result.map_err(|message| ClientError::Protocol {
            method,
            url,
            message,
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
                before_connect: false,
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
    /// With [`ClientOptions::compact_acks`] the answer is decoded from the compact form when the
    /// server sends it: `results` is then empty and `compact` set; check it with
    /// [`crate::push::check_batch_answer`].
    pub fn submit_records(&self, device: &str, stream: &[u8]) -> Result<BatchOutcome, ClientError> {
        self.ack(
            "POST",
            "/v1/devices/{id}/records",
            &format!("/v1/devices/{device}/records"),
            Some((RECORDS_MEDIA_TYPE, stream)),
            decode_records_ack,
        )
    }

    /// What the server holds of a blob (`409 blob_not_referenced` before a stored record
    /// references it).
    pub fn blob_status(&self, hash: &Hash) -> Result<BlobStatus, ClientError> {
        self.json("GET", &format!("/v1/blobs/{}", hex::encode(hash)), None)
    }

    /// Uploads the bytes of a blob at `offset`; returns the status after the chunk. With
    /// [`ClientOptions::compact_acks`] (and a server that knows them) the status has no chunk
    /// list: ask [`Client::blob_status`] for it.
    pub fn put_chunk(
        &self,
        hash: &Hash,
        offset: u64,
        chunk: &[u8],
    ) -> Result<BlobStatus, ClientError> {
        self.ack(
            "PUT",
            "/v1/blobs/{hash}/chunks/{offset}",
            &format!("/v1/blobs/{}/chunks/{offset}", hex::encode(hash)),
            Some(("application/octet-stream", chunk)),
            |b| decode_chunk_ack(b, hash),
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

/// Whether a `Content-Type` value names `media` (case-insensitive, parameters ignored).
fn is_media_type(value: &str, media: &str) -> bool {
    value
        .split(';')
        .next()
        .is_some_and(|m| m.trim().eq_ignore_ascii_case(media))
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

    // ---- compact acknowledgements (docs/formats.md §3.1) -------------------------------------

    /// The records example of docs/formats.md §3.1.
    const RECORDS_EXAMPLE: &str = "520100000000000000020000000300000003000000000000000000000005df427abb6b6f28c2bcd9335f3208543d4ea1de72b783b9de05128be509d87b30";
    /// The chunk example of docs/formats.md §3.1.
    const CHUNK_EXAMPLE: &str = "43010000000000000027100000000000001000000000020000000000000000000000000000100000000000000020000000000000002710";

    fn unhex(s: &str) -> Vec<u8> {
        hex::decode(s).unwrap()
    }

    /// `b` with the big-endian `v` written at `at`.
    fn with(mut b: Vec<u8>, at: usize, v: &[u8]) -> Vec<u8> {
        b[at..at + v.len()].copy_from_slice(v);
        b
    }

    #[test]
    fn records_ack_decodes_the_formats_example_and_refuses_the_malformed() {
        let b = unhex(RECORDS_EXAMPLE);
        let o = decode_records_ack(&b).unwrap();
        let last: Hash = b[30..].try_into().unwrap();
        assert_eq!((o.stored, o.duplicates), (3, 0));
        assert!(o.results.is_empty());
        assert_eq!(
            o.compact,
            Some(CompactBatchAck {
                first: 2,
                count: 3,
                head_records: 5,
                last_hash: last,
            })
        );
        assert_eq!(
            o.head,
            Some(RemoteHead {
                sequence: 4,
                record_hash: hex::encode(last),
                records: 5
            })
        );
        // Head beyond the batch (a re-sent batch of duplicates): no head hash is known.
        let beyond = with(
            with(b.clone(), 14, &[0, 0, 0, 0, 0, 0, 0, 3]),
            22,
            &9u64.to_be_bytes(),
        );
        let o = decode_records_ack(&beyond).unwrap();
        assert_eq!((o.stored, o.duplicates, o.head), (0, 3, None));

        let bad: Vec<(Vec<u8>, &str)> = vec![
            (vec![], "empty"),
            (b[..1].to_vec(), "truncated"),
            (b[..61].to_vec(), "61 bytes, expected 62"),
            ([b.as_slice(), &[0]].concat(), "63 bytes, expected 62"),
            (with(b.clone(), 0, b"C"), "first byte 0x43"),
            (with(b.clone(), 1, &[2]), "version 2"),
            (with(b.clone(), 10, &0u32.to_be_bytes()), "empty batch"),
            (
                with(b.clone(), 18, &1u32.to_be_bytes()),
                "3 stored + 1 duplicates for 3",
            ),
            (
                with(b.clone(), 22, &4u64.to_be_bytes()),
                "head of 4 records",
            ),
            (
                with(b.clone(), 2, &u64::MAX.to_be_bytes()),
                "head of 5 records",
            ),
        ];
        for (bytes, want) in bad {
            let e = decode_records_ack(&bytes).unwrap_err();
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
    }

    #[test]
    fn chunk_ack_decodes_the_formats_example_and_refuses_the_malformed() {
        let hash = [9u8; 32];
        let b = unhex(CHUNK_EXAMPLE);
        let s = decode_chunk_ack(&b, &hash).unwrap();
        assert_eq!(
            s,
            BlobStatus {
                hash: hex::encode(hash),
                length: 10_000,
                complete: false,
                received: vec![[0, 4096], [8192, 10_000]],
                missing_bytes: 4096,
                chunks: vec![],
            }
        );
        assert_eq!(s.missing_ranges(), vec![(4096, 8192)]);
        let done = [&b"C\x01\x01"[..], &10_000u64.to_be_bytes(), &[0; 12]].concat();
        let s = decode_chunk_ack(&done, &hash).unwrap();
        assert!(s.complete && s.received.is_empty() && s.missing_ranges().is_empty());

        let bad: Vec<(Vec<u8>, &str)> = vec![
            (vec![], "empty"),
            (b[..22].to_vec(), "truncated: 22 bytes"),
            (b[..50].to_vec(), "50 bytes for 2 ranges (55 expected)"),
            ([b.as_slice(), &[0]].concat(), "56 bytes for 2 ranges"),
            (with(b.clone(), 0, b"R"), "first byte 0x52"),
            (with(b.clone(), 1, &[0]), "version 0"),
            (with(b.clone(), 2, &[2]), "complete flag 2"),
            (
                with(b.clone(), 19, &u32::MAX.to_be_bytes()),
                "for 4294967295 ranges",
            ),
            // The second range touches the first (not coalesced), overlaps it, is empty, or
            // ends past the blob.
            (
                with(b.clone(), 39, &4096u64.to_be_bytes()),
                "not after the previous range",
            ),
            (
                with(b.clone(), 39, &100u64.to_be_bytes()),
                "not after the previous range",
            ),
            (
                with(b.clone(), 47, &8192u64.to_be_bytes()),
                "range 8192..8192",
            ),
            (
                with(b.clone(), 47, &10_001u64.to_be_bytes()),
                "past the blob's 10000 bytes",
            ),
            (
                with(b.clone(), 11, &4095u64.to_be_bytes()),
                "4095 bytes missing, its ranges leave 4096",
            ),
            (with(b.clone(), 2, &[1]), "complete blob with 2 ranges"),
        ];
        for (bytes, want) in bad {
            let e = decode_chunk_ack(&bytes, &hash).unwrap_err();
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
    }

    /// A compact outcome for records `first..first + hashes.len()`, as the server would send.
    fn compact_outcome(first: u64, hashes: &[String], head_records: u64) -> BatchOutcome {
        let mut b = vec![b'R', 1];
        b.extend_from_slice(&first.to_be_bytes());
        b.extend_from_slice(&(hashes.len() as u32).to_be_bytes());
        b.extend_from_slice(&(hashes.len() as u32).to_be_bytes());
        b.extend_from_slice(&0u32.to_be_bytes());
        b.extend_from_slice(&head_records.to_be_bytes());
        b.extend_from_slice(&hex::decode(hashes.last().unwrap()).unwrap());
        decode_records_ack(&b).unwrap()
    }

    #[test]
    fn check_batch_answer_verifies_the_compact_form() {
        use crate::push::check_batch_answer;
        let hashes: Vec<String> = (1..=4u8).map(|i| hex::encode([i; 32])).collect();
        let ok = compact_outcome(10, &hashes, 14);
        check_batch_answer(10, &hashes, &ok).unwrap();
        // Upper-case hex of our own hashes is the same hash.
        let upper: Vec<String> = hashes.iter().map(|h| h.to_ascii_uppercase()).collect();
        check_batch_answer(10, &upper, &ok).unwrap();

        // A wrong head hash: the server stores another last record.
        let mut wrong = ok.clone();
        wrong.compact.as_mut().unwrap().last_hash = [0xee; 32];
        let e = check_batch_answer(10, &hashes, &wrong).unwrap_err();
        assert!(e.contains("acknowledges record hash eeee"), "{e}");
        assert!(e.contains("at sequence 13, not the one sent"), "{e}");
        // Another range, another count, inconsistent counts, a head short of the batch.
        let e = check_batch_answer(11, &hashes, &ok).unwrap_err();
        assert!(e.contains("acknowledges records 10..14"), "{e}");
        let e = check_batch_answer(10, &hashes[..3], &ok).unwrap_err();
        assert!(e.contains("acknowledges records 10..14"), "{e}");
        let mut counts = ok.clone();
        counts.duplicates = 1;
        let e = check_batch_answer(10, &hashes, &counts).unwrap_err();
        assert!(e.contains("counts 4 stored and 1 duplicates"), "{e}");
        let mut head = ok.clone();
        head.compact.as_mut().unwrap().head_records = 20;
        let e = check_batch_answer(10, &hashes, &head).unwrap_err();
        assert!(e.contains("head of 20 records after storing 4"), "{e}");
        // The JSON form is still checked record by record.
        let json = BatchOutcome {
            results: hashes
                .iter()
                .enumerate()
                .map(|(i, h)| RecordResult {
                    sequence: 10 + i as u64,
                    record_hash: h.clone(),
                    status: "stored".into(),
                })
                .collect(),
            stored: 4,
            duplicates: 0,
            head: None,
            compact: None,
        };
        check_batch_answer(10, &hashes, &json).unwrap();
        let mut other = json.clone();
        other.results[2].record_hash = hex::encode([0xee; 32]);
        assert!(check_batch_answer(10, &hashes, &other).is_err());
    }

    /// A one-shot HTTP server: answers each of `answers` (content type, body) to one request,
    /// in order, then stops; the join handle returns the request heads (lower case).
    fn canned_server(
        answers: Vec<(&'static str, Vec<u8>)>,
    ) -> (String, std::thread::JoinHandle<Vec<String>>) {
        use std::io::Write;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let handle = std::thread::spawn(move || {
            let mut heads = Vec::new();
            for (content_type, body) in answers {
                let (mut s, _) = listener.accept().unwrap();
                let mut buf = Vec::new();
                let mut byte = [0u8; 1];
                while !buf.ends_with(b"\r\n\r\n") {
                    assert_eq!(s.read(&mut byte).unwrap(), 1, "request head cut");
                    buf.push(byte[0]);
                }
                let head = String::from_utf8_lossy(&buf).to_ascii_lowercase();
                let length: usize = head
                    .lines()
                    .find_map(|l| l.strip_prefix("content-length:"))
                    .map_or(0, |v| v.trim().parse().unwrap());
                let mut body_in = vec![0u8; length];
                s.read_exact(&mut body_in).unwrap();
                heads.push(head);
                write!(
                    s,
                    "HTTP/1.1 200 OK\r\ncontent-type: {content_type}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
                    body.len()
                )
                .unwrap();
                s.write_all(&body).unwrap();
            }
            heads
        });
        (url, handle)
    }

    fn compact_client(url: &str) -> Client {
        Client::new(
            url,
            ClientOptions {
                compact_acks: true,
                ..ClientOptions::default()
            },
        )
        .unwrap()
    }

    #[test]
    fn a_json_answer_to_a_compact_request_is_understood() {
        let hash = hex::encode([1u8; 32]);
        let records = serde_json::json!({
            "results": [{"sequence": 0, "record_hash": hash, "status": "stored"}],
            "stored": 1, "duplicates": 0,
            "head": {"sequence": 0, "record_hash": hash, "records": 1},
        });
        let chunk = serde_json::json!({
            "hash": hex::encode([2u8; 32]), "length": 10, "complete": false,
            "received": [[0, 4]], "missing_bytes": 6,
            "chunks": [{"offset": 0, "length": 4, "blake3": hash}],
        });
        let (url, server) = canned_server(vec![
            ("application/json", records.to_string().into_bytes()),
            ("application/json", chunk.to_string().into_bytes()),
        ]);
        let c = compact_client(&url);
        let o = c.submit_records("robot-7", b"EDSRECS1").unwrap();
        assert_eq!((o.results.len(), o.stored, o.compact), (1, 1, None));
        crate::push::check_batch_answer(0, std::slice::from_ref(&hash), &o).unwrap();
        let s = c.put_chunk(&[2u8; 32], 0, b"abcd").unwrap();
        assert_eq!((s.received.clone(), s.chunks.len()), (vec![[0, 4]], 1));
        for head in server.join().unwrap() {
            assert!(
                head.contains("\r\naccept: application/vnd.edgesentry.ack\r\n"),
                "{head}"
            );
        }
        // Without the option, no Accept of ours.
        let (url, server) =
            canned_server(vec![("application/json", records.to_string().into_bytes())]);
        Client::new(&url, ClientOptions::default())
            .unwrap()
            .submit_records("robot-7", b"EDSRECS1")
            .unwrap();
        assert!(!server.join().unwrap()[0].contains("vnd.edgesentry.ack"));
    }

    #[test]
    fn a_malformed_compact_answer_is_a_protocol_error_naming_the_route() {
        let records = unhex(RECORDS_EXAMPLE);
        let (url, server) = canned_server(vec![
            (ACK_MEDIA_TYPE, records[..40].to_vec()),
            ("Application/Vnd.EdgeSentry.Ack; v=1", b"garbage".to_vec()),
            (ACK_MEDIA_TYPE, unhex(CHUNK_EXAMPLE)[..30].to_vec()),
        ]);
        let c = compact_client(&url);
        let protocol = |e: ClientError| match e {
            ClientError::Protocol { message, .. } => message,
            other => panic!("not a protocol error: {other:?}"),
        };
        let m = protocol(c.submit_records("robot-7", b"EDSRECS1").unwrap_err());
        assert!(
            m.contains(
                "malformed compact acknowledgement of POST /v1/devices/{id}/records (40 bytes)"
            ) && m.contains("records acknowledgement of 40 bytes, expected 62"),
            "{m}"
        );
        let m = protocol(c.submit_records("robot-7", b"EDSRECS1").unwrap_err());
        assert!(
            m.contains("not a records acknowledgement: first byte 0x67"),
            "{m}"
        );
        let m = protocol(c.put_chunk(&[3u8; 32], 0, b"abcd").unwrap_err());
        assert!(
            m.contains("of PUT /v1/blobs/{hash}/chunks/{offset} (30 bytes)")
                && m.contains("30 bytes for 2 ranges (55 expected)"),
            "{m}"
        );
        server.join().unwrap();
    }

    // ---- against a real `eds-cloud serve` ------------------------------------------------------

    /// The `eds-cloud` binary: from `EDS_BIN_DIR` when set (used as it is), else built (once
    /// per test process) into this test's target directory, as `tests/src/lib.rs` does.
    fn eds_cloud_bin() -> std::path::PathBuf {
        use std::path::PathBuf;
        if let Some(dir) = std::env::var_os("EDS_BIN_DIR") {
            return PathBuf::from(dir).join("eds-cloud");
        }
        static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
        BUILT
            .get_or_init(|| {
                let exe = std::env::current_exe().unwrap();
                let dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
                let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
                let mut cmd = std::process::Command::new(cargo);
                // The very command tests/src/lib.rs runs, so the two builds resolve features
                // alike and the second is a no-op (`-p eds-cloud` alone rebuilt half the AWS
                // SDK with other features: minutes in CI).
                cmd.args([
                    "build",
                    "--quiet",
                    "--bins",
                    "-p",
                    "eds-edge",
                    "-p",
                    "eds-shared",
                    "-p",
                    "eds-cloud",
                ]);
                if dir.ends_with("release") {
                    cmd.arg("--release");
                }
                // Not the variables cargo set for this test (build scripts tracking them would
                // rebuild for every plain `cargo build` after).
                for (name, _) in std::env::vars_os() {
                    let name = name.to_string_lossy();
                    if name.starts_with("CARGO_PKG_")
                        || name.starts_with("CARGO_BIN_")
                        || [
                            "CARGO_MANIFEST_DIR",
                            "CARGO_MANIFEST_PATH",
                            "CARGO_MANIFEST_LINKS",
                            "CARGO_CRATE_NAME",
                            "CARGO_PRIMARY_PACKAGE",
                            "CARGO_TARGET_TMPDIR",
                            "OUT_DIR",
                        ]
                        .contains(&name.as_ref())
                    {
                        cmd.env_remove(name.as_ref());
                    }
                }
                let status = cmd
                    .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
                    .status()
                    .expect("run cargo build -p eds-cloud");
                assert!(status.success(), "cargo build -p eds-cloud failed");
                dir.join("eds-cloud")
            })
            .clone()
    }

    /// A running `eds-cloud serve` over a local store, killed when dropped.
    struct Cloud {
        child: std::process::Child,
        url: String,
        _dir: tempfile::TempDir,
    }

    impl Drop for Cloud {
        fn drop(&mut self) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    fn start_cloud(device: &str, public_key: &str) -> Cloud {
        use std::io::BufRead;
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("cloud.toml");
        std::fs::write(
            &config,
            format!(
                "cloud_key = {:?}\n[limits]\nout_of_order_hold_ms = 100\n[store]\nkind = \"local\"\ndir = {:?}\n[[devices]]\nid = {device:?}\nkeys = [{{ public_key = {public_key:?} }}]\n",
                dir.path().join("cloud.key").display().to_string(),
                dir.path().join("store").display().to_string(),
            ),
        )
        .unwrap();
        let mut child = std::process::Command::new(eds_cloud_bin())
            .args(["serve", "--listen", "127.0.0.1:0", "--config"])
            .arg(&config)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("start eds-cloud");
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| panic!("eds-cloud printed {line:?}"))
            .to_owned();
        Cloud {
            child,
            url,
            _dir: dir,
        }
    }

    /// A signed chain of `n` records of `device`, record 1 referencing `blob`.
    fn chain(
        key: &ed25519_dalek::SigningKey,
        device: &str,
        n: u64,
        blob: &[u8],
    ) -> Vec<eds_shared::sign::SignedRecord> {
        use eds_proto::record::{BlobDescriptor, DeviceId, RecordBody, RecordKind};
        let mut out: Vec<eds_shared::sign::SignedRecord> = Vec::new();
        for seq in 0..n {
            let body = RecordBody {
                kind: if seq == 0 {
                    RecordKind::MissionStart
                } else {
                    RecordKind::Sweep
                },
                device_id: DeviceId::new(device.to_owned()).unwrap(),
                key_id: eds_shared::keys::key_id(&key.verifying_key()),
                sequence: seq,
                timestamp_ms: 1_765_000_000_000 + seq * 1000,
                prev_hash: out
                    .last()
                    .map_or(eds_proto::record::GENESIS_PREV_HASH, |r| r.hash),
                sensor_serial: "SN-1".into(),
                reference_model: None,
                software_version: "eds/test".into(),
                blobs: if seq == 1 {
                    vec![BlobDescriptor {
                        name: "scan.bin".into(),
                        media_type: "application/octet-stream".into(),
                        length: blob.len() as u64,
                        blake3: eds_shared::sign::blob_hash(blob),
                    }]
                } else {
                    vec![]
                },
                payload: format!("{{\"sweep\":{seq}}}").into_bytes(),
            };
            out.push(eds_shared::sign::sign_record(body, key).unwrap());
        }
        out
    }

    fn stream_of(records: &[eds_shared::sign::SignedRecord]) -> (Vec<u8>, Vec<String>) {
        let mut body = Vec::new();
        eds_proto::stream::write_header(&mut body);
        for r in records {
            eds_proto::stream::write_frame(&mut body, &r.bytes);
        }
        (body, records.iter().map(|r| hex::encode(r.hash)).collect())
    }

    #[test]
    fn records_and_chunks_round_trip_through_eds_cloud_in_both_forms() {
        use crate::push::check_batch_answer;
        let key = ed25519_dalek::SigningKey::from_bytes(&[7; 32]);
        let device = "robot-7";
        let blob: Vec<u8> = (0..10_000u32).map(|i| (i % 251) as u8).collect();
        let records = chain(&key, device, 12, &blob);
        let cloud = start_cloud(device, &hex::encode(key.verifying_key().as_bytes()));
        let json = Client::new(&cloud.url, ClientOptions::default()).unwrap();
        let compact = compact_client(&cloud.url);

        // JSON: one result per record.
        let (body, hashes) = stream_of(&records[0..4]);
        let o = json.submit_records(device, &body).unwrap();
        assert_eq!((o.results.len(), o.stored, o.compact), (4, 4, None));
        check_batch_answer(0, &hashes, &o).unwrap();
        // Compact: the commitment only, checked the same way.
        let (body, hashes) = stream_of(&records[4..9]);
        let o = compact.submit_records(device, &body).unwrap();
        assert!(o.results.is_empty());
        assert_eq!((o.stored, o.duplicates), (5, 0));
        let c = o.compact.unwrap();
        assert_eq!(
            (c.first, c.count, c.head_records, c.last_hash),
            (4, 5, 9, records[8].hash)
        );
        assert_eq!(o.head.as_ref().unwrap().record_hash, hashes[4]);
        check_batch_answer(4, &hashes, &o).unwrap();
        // A wrong head hash is caught: records 4..9 answered for a batch whose last record
        // would have been another.
        let mut other = hashes.clone();
        other[4] = hex::encode(records[7].hash);
        assert!(check_batch_answer(4, &other, &o).is_err());
        // A re-sent batch below the head: duplicates, still acknowledged.
        let (body, hashes) = stream_of(&records[0..4]);
        let o = compact.submit_records(device, &body).unwrap();
        assert_eq!((o.stored, o.duplicates, o.head.clone()), (0, 4, None));
        assert_eq!(o.compact.unwrap().head_records, 9);
        check_batch_answer(0, &hashes, &o).unwrap();
        // Refusals stay JSON envelopes, in both modes (here after the server's short hold).
        let (body, _) = stream_of(&records[10..12]);
        for c in [&json, &compact] {
            let e = c.submit_records(device, &body).unwrap_err();
            assert_eq!(e.code(), Some("sequence_gap"), "{e}");
        }

        // Chunks: compact and JSON answers describe the same state; only JSON lists chunks.
        let hash = eds_shared::sign::blob_hash(&blob);
        let a = compact.put_chunk(&hash, 0, &blob[..4096]).unwrap();
        assert_eq!(
            (
                a.complete,
                a.received.clone(),
                a.missing_bytes,
                a.chunks.len()
            ),
            (false, vec![[0, 4096]], 5904, 0)
        );
        assert_eq!(a.hash, hex::encode(hash));
        let b = json.put_chunk(&hash, 8192, &blob[8192..]).unwrap();
        assert_eq!(
            (b.received.clone(), b.missing_bytes, b.chunks.len()),
            (vec![[0, 4096], [8192, 10_000]], 4096, 2)
        );
        let via_get = compact.blob_status(&hash).unwrap();
        assert_eq!(via_get, b);
        let done = compact.put_chunk(&hash, 4096, &blob[4096..8192]).unwrap();
        assert!(done.complete && done.received.is_empty() && done.missing_bytes == 0);
        assert!(json.blob_status(&hash).unwrap().complete);
        assert_eq!(
            json.get_bytes(&format!("/v1/blobs/{}/content", hex::encode(hash)))
                .unwrap(),
            blob
        );
    }
}
