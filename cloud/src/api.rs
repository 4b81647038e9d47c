//! The HTTP API (axum). Routes, bodies and error codes: docs/api.md and docs/openapi.yaml.
//!
//! Every route has a body limit; every error is `{"error": {"code", "message", ...}}` with a
//! stable code; internal details of storage failures are logged, not returned.

use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde::Deserialize;

use crate::blobs::parse_hash;
use crate::config::Limits;
use crate::gate::{Gate, GateError};

/// Shared state of the handlers.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The verification gate.
    pub gate: Arc<Gate>,
    /// Body limits.
    pub limits: Limits,
    /// Start time, for `/healthz`.
    pub started: Instant,
    /// Who may read what (`[access]`); `None`: reads are open (loopback development).
    pub access: Option<Arc<crate::access::Access>>,
    /// Request rate limits (`[rate]`); `None`: none.
    pub rate: Option<Arc<crate::rate::Limiter>>,
    /// Longest a request may take.
    pub request_timeout: std::time::Duration,
    /// `[tls] require_client_cert`: every request but the health probes needs a valid client
    /// certificate.
    pub require_client_cert: bool,
}

/// Media type of record streams.
pub const RECORDS_MEDIA_TYPE: &str = "application/vnd.edgesentry.records";

/// Largest `POST …/flag-frames` body (a flag frame is at most 248 bytes).
pub const MAX_FLAG_FRAME_BODY: usize = 1024;
/// Largest `POST /v1/beacons` body (157 beacons of 26 bytes).
pub const MAX_BEACONS_BODY: usize = 4096;

/// Longest echo of client input (a device id, a path) in an error message, in characters.
pub const MAX_ECHO_CHARS: usize = 64;
/// Longest error message, in characters.
pub const MAX_MESSAGE_CHARS: usize = 512;

/// `s` cut to `max` characters, with `…` when cut.
pub fn truncated(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_owned(),
    }
}

/// An error response.
#[derive(Debug)]
pub struct AppError(GateError);

impl From<GateError> for AppError {
    fn from(e: GateError) -> Self {
        AppError(e)
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let e = self.0;
        let status = StatusCode::from_u16(e.status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let message = if status.is_server_error() {
            tracing::error!(code = e.code(), error = %e, "request failed");
            match e {
                GateError::Store(_) => "the object store is unavailable; retry later".to_string(),
                _ => "internal error; see the server log".to_string(),
            }
        } else if let GateError::UnknownDevice(d) = &e {
            // The id comes from the path: echoed, but never more than a few dozen characters.
            format!(
                "device {:?} is not registered",
                truncated(d, MAX_ECHO_CHARS)
            )
        } else {
            truncated(&e.to_string(), MAX_MESSAGE_CHARS)
        };
        let mut body = serde_json::json!({"error": {"code": e.code(), "message": message}});
        if let Some(i) = e.index() {
            body["error"]["index"] = i.into();
        }
        if let Some(s) = e.sequence() {
            body["error"]["sequence"] = s.into();
        }
        let mut resp = (status, Json(body)).into_response();
        if status == StatusCode::SERVICE_UNAVAILABLE {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        } else if status == StatusCode::TOO_MANY_REQUESTS {
            // over_quota: pending uploads complete or expire; a minute is a fair wait.
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("60"));
        }
        resp
    }
}

type ApiResult<T> = Result<T, AppError>;

/// The router.
pub fn app(state: AppState) -> Router {
    let l = state.limits;
    let small = DefaultBodyLimit::max(64 * 1024);
    Router::new()
        .route(
            "/v1/devices/{device}/records",
            post(submit_records)
                .layer(DefaultBodyLimit::max(l.max_batch_bytes))
                .get(get_records),
        )
        .route("/v1/devices/{device}/head", get(head))
        .route(
            "/v1/devices/{device}/checkpoints",
            post(post_checkpoint).layer(small),
        )
        .route("/v1/devices/{device}/checkpoint", get(get_checkpoint))
        .route("/v1/devices/{device}/proof", get(proof))
        .route("/v1/devices/{device}/bundle", get(bundle))
        .route(
            "/v1/devices/{device}/flag-frames",
            post(post_flag_frame).layer(DefaultBodyLimit::max(MAX_FLAG_FRAME_BODY)),
        )
        .route("/v1/devices/{device}/beacons", get(list_beacons))
        .route(
            "/v1/beacons",
            post(post_beacons).layer(DefaultBodyLimit::max(MAX_BEACONS_BODY)),
        )
        .route("/v1/blobs/{hash}", get(blob_status))
        .route(
            "/v1/blobs/{hash}/chunks/{offset}",
            put(put_chunk).layer(DefaultBodyLimit::max(l.max_chunk_bytes)),
        )
        .route(
            "/v1/blobs/{hash}/join",
            post(join_blob).layer(DefaultBodyLimit::max(MAX_JOIN_BODY)),
        )
        .route("/v1/blobs/{hash}/content", get(blob_content))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .fallback(unknown_route)
        .layer(small)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            authorize,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            bind_client,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            limit_rate,
        ))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            state.request_timeout,
        ))
        .layer(axum::middleware::from_fn(json_errors))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .with_state(state)
}

/// Runs a gate call as its own task, so that it completes even when the client goes away
/// mid-request (hyper then drops the handler): a cut link must never leave a batch half
/// processed or a device's cached state dropped, which would cost the next request a reload.
async fn detached<T, F>(s: &AppState, f: impl FnOnce(Arc<Gate>) -> F) -> Result<T, GateError>
where
    F: std::future::Future<Output = Result<T, GateError>> + Send + 'static,
    T: Send + 'static,
{
    match tokio::spawn(f(s.gate.clone())).await {
        Ok(r) => r,
        Err(e) => Err(GateError::Store(crate::store::StoreError::Backend(
            format!("request task failed: {e}"),
        ))),
    }
}

/// Abuse limits ([`crate::rate`]): a token per request from the client address's bucket and,
/// under `/v1/devices/{device}/`, the device's; `429 rate_limited` with `Retry-After` when a
/// bucket is empty (health probes pass).
async fn limit_rate(
    State(s): State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let Some(rate) = s.rate.clone() else {
        return next.run(req).await;
    };
    let path = req.uri().path();
    if matches!(path, "/healthz" | "/readyz") {
        return next.run(req).await;
    }
    let now = Instant::now();
    let source = req
        .extensions()
        .get::<axum::extract::ConnectInfo<crate::conn::Peer>>()
        .map(|c| c.0.addr.ip().to_string());
    let device = path
        .strip_prefix("/v1/devices/")
        .and_then(|r| r.split('/').next())
        .map(percent_decode);
    let verdict = match (&rate.source, source) {
        (Some(b), Some(ip)) => b.take(&ip, now).map_err(|w| ("source", w, ip)),
        _ => Ok(()),
    }
    // A device's bucket is checked first and charged only for requests that were its own
    // (accepted: a verified write, a granted read), so that a stranger's refused requests
    // naming the device cannot drain it; the stranger's own address bucket bounds those.
    .and_then(|()| match (&rate.device, &device) {
        (Some(b), Some(d)) => b.check(d, now).map_err(|w| ("device", w, d.clone())),
        _ => Ok(()),
    });
    match verdict {
        Ok(()) => {
            let resp = next.run(req).await;
            if let (Some(b), Some(d)) = (&rate.device, &device) {
                if resp.status().is_success() {
                    b.charge(d);
                }
            }
            resp
        }
        Err((scope, wait, who)) => {
            s.gate
                .metrics
                .inc(&format!("eds_rate_limited_total{{scope=\"{scope}\"}}"));
            let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
            let mut r = envelope(
                StatusCode::TOO_MANY_REQUESTS,
                "rate_limited",
                format!(
                    "too many requests from this {scope} ({}); retry after {secs} s",
                    truncated(&who, MAX_ECHO_CHARS)
                ),
            );
            if let Ok(v) = HeaderValue::from_str(&secs.to_string()) {
                r.headers_mut().insert(header::RETRY_AFTER, v);
            }
            r
        }
    }
}

/// The TLS client identity of the connection ([`crate::tls`]), before any work: a refused
/// certificate (`client_cert_invalid`), none where one is required (`client_cert_required`),
/// and a device's writes over a connection authenticated as another device, or without one of
/// the device's pinned certificates (`device_cert_mismatch`, `device_cert_required`), all 403.
async fn bind_client(
    State(s): State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    use crate::tls::ClientIdentity;
    let path = req.uri().path();
    if matches!(path, "/healthz" | "/readyz") {
        return next.run(req).await;
    }
    let client = req
        .extensions()
        .get::<axum::extract::ConnectInfo<crate::conn::Peer>>()
        .map(|c| c.0.client.clone())
        .unwrap_or_default();
    let forbidden = |code: &str, message: String| {
        s.gate
            .metrics
            .inc(&format!("eds_client_cert_refused_total{{code=\"{code}\"}}"));
        envelope(StatusCode::FORBIDDEN, code, message)
    };
    let registry = &s.gate.registry;
    let cert_device = match &client {
        ClientIdentity::Invalid(why) => {
            return forbidden(
                "client_cert_invalid",
                format!("the connection's client certificate is refused: {why}"),
            )
        }
        ClientIdentity::None if s.require_client_cert => {
            return forbidden(
                "client_cert_required",
                "this service needs a client certificate issued by its client CA".into(),
            )
        }
        ClientIdentity::None => None,
        ClientIdentity::Cert(fp) => registry.device_of_cert(fp),
    };
    let write = !matches!(
        *req.method(),
        axum::http::Method::GET | axum::http::Method::HEAD
    );
    let device = path
        .strip_prefix("/v1/devices/")
        .and_then(|r| r.split('/').next())
        .map(percent_decode);
    if let (true, Some(device)) = (write, device) {
        match cert_device {
            Some(owner) if owner != device => {
                return forbidden(
                    "device_cert_mismatch",
                    format!(
                        "the connection is authenticated as device {owner:?}; this request is \
                         for device {:?}",
                        truncated(&device, MAX_ECHO_CHARS)
                    ),
                )
            }
            None if registry.has_pinned_cert(&device) => {
                let (code, what) = match client {
                    ClientIdentity::None => ("device_cert_required", "no client certificate"),
                    _ => (
                        "device_cert_mismatch",
                        "a client certificate not pinned to it",
                    ),
                };
                return forbidden(
                    code,
                    format!(
                        "device {device:?} writes only over a connection with one of its \
                         pinned client certificates (client_cert_sha256); this one has {what}"
                    ),
                );
            }
            _ => {}
        }
    }
    next.run(req).await
}

/// The device a connection's client certificate is pinned to, if any.
fn cert_device<'a>(
    s: &'a AppState,
    peer: &Option<axum::extract::ConnectInfo<crate::conn::Peer>>,
) -> Option<&'a str> {
    match peer.as_ref().map(|c| &c.0.client) {
        Some(crate::tls::ClientIdentity::Cert(fp)) => s.gate.registry.device_of_cert(fp),
        _ => None,
    }
}

fn peer_of(req: &axum::extract::Request) -> Option<axum::extract::ConnectInfo<crate::conn::Peer>> {
    req.extensions()
        .get::<axum::extract::ConnectInfo<crate::conn::Peer>>()
        .cloned()
}

/// Scoped read access ([`crate::access`]): every read route but the health probes needs a
/// bearer token granting its device (or `admin` for `/metrics`); writes pass (the records'
/// signatures authenticate them). A device the token does not grant answers exactly as an
/// unregistered one, a blob only such devices reference as an unreferenced one.
async fn authorize(
    State(s): State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    use crate::access::{Denied, Want};
    let Some(access) = s.access.clone() else {
        return next.run(req).await;
    };
    if !matches!(
        *req.method(),
        axum::http::Method::GET | axum::http::Method::HEAD
    ) {
        return next.run(req).await;
    }
    let path = req.uri().path().to_owned();
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
    let verdict = match parts.as_slice() {
        ["healthz"] | ["readyz"] => return next.run(req).await,
        ["metrics"] => access
            .check(auth.as_deref(), Want::Admin)
            .map_err(|d| (d, None)),
        ["v1", "devices", device, ..]
            if cert_device(&s, &peer_of(&req)) == Some(&percent_decode(device)) =>
        {
            // A device reads its own chain with its client certificate, no token needed.
            return next.run(req).await;
        }
        ["v1", "devices", device, ..] => {
            let device = percent_decode(device);
            access
                .check(auth.as_deref(), Want::Device(&device))
                .map_err(|d| (d, Some(GateError::UnknownDevice(device.clone()))))
        }
        ["v1", "blobs", hash, ..] => {
            let owners = blob_owners(&s, hash).await;
            // A device's client certificate grants its own blobs (and, like any valid
            // token, the unreferenced answer).
            if let Some(me) = cert_device(&s, &peer_of(&req)) {
                if owners.as_ref().is_none_or(|o| o.iter().any(|d| d == me)) {
                    return next.run(req).await;
                }
            }
            match owners {
                // Unreferenced (or not a hash): the handler answers; a valid token is still
                // required, so a stranger learns nothing.
                None => access
                    .check(auth.as_deref(), Want::AnyToken)
                    .map_err(|d| (d, None)),
                Some(devices) => access
                    .check(auth.as_deref(), Want::AnyOf(&devices))
                    .map_err(|d| {
                        let like_unreferenced = GateError::Blob {
                            code: "blob_not_referenced",
                            message: format!(
                                "no stored record references blob {hash}: push its record first"
                            ),
                        };
                        (d, Some(like_unreferenced))
                    }),
            }
        }
        _ => return next.run(req).await,
    };
    match verdict {
        Ok(name) => {
            tracing::debug!(token = %name, %path, "read granted");
            next.run(req).await
        }
        Err((Denied::NotGranted(_), Some(hide))) => AppError(hide).into_response(),
        Err((d @ Denied::NotGranted(_), None)) => {
            envelope(StatusCode::FORBIDDEN, d.code(), d.message())
        }
        Err((d, _)) => {
            let mut r = envelope(StatusCode::UNAUTHORIZED, d.code(), d.message());
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"edgesentry\""),
            );
            r
        }
    }
}

/// The devices whose stored records reference blob `hash` (its reference object), `None` when
/// none does or `hash` is not one.
async fn blob_owners(s: &AppState, hash: &str) -> Option<Vec<String>> {
    let h = parse_hash(hash).ok()?;
    let r = s
        .gate
        .store()
        .get(&crate::layout::blobref(&h))
        .await
        .ok()??;
    let v: serde_json::Value = serde_json::from_slice(&r).ok()?;
    Some(vec![v["device_id"].as_str()?.to_owned()])
}

/// `%XX` escapes of a path segment decoded (device ids are printable ASCII).
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let Ok(x) = u8::from_str_radix(&s[i + 1..i + 3], 16) {
                out.push(x);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

async fn unknown_route(uri: axum::http::Uri) -> Response {
    envelope(
        StatusCode::NOT_FOUND,
        "no_such_route",
        format!(
            "no route {}; see docs/api.md",
            truncated(uri.path(), MAX_ECHO_CHARS)
        ),
    )
}

fn envelope(status: StatusCode, code: &str, message: String) -> Response {
    (
        status,
        Json(serde_json::json!({"error": {"code": code, "message": message}})),
    )
        .into_response()
}

/// Rewrites the plain-text rejections of axum's extractors (body too large, bad query or path,
/// wrong method, body not UTF-8) into the JSON error envelope, so every error a client sees
/// has a stable code.
async fn json_errors(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let resp = next.run(req).await;
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let code = match status {
        StatusCode::PAYLOAD_TOO_LARGE => "body_too_large",
        StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
        StatusCode::NOT_FOUND => "no_such_route",
        StatusCode::REQUEST_TIMEOUT => "request_timeout",
        s if s.is_server_error() => "internal",
        _ => "bad_request",
    };
    let (parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 4096)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_owned())
        .unwrap_or_default();
    let message = if text.is_empty() {
        status.canonical_reason().unwrap_or("error").to_owned()
    } else {
        // axum's rejections quote the input they could not parse.
        truncated(&text, MAX_MESSAGE_CHARS)
    };
    let mut out = envelope(status, code, message);
    for name in [header::ALLOW, header::RETRY_AFTER] {
        if let Some(v) = parts.headers.get(&name) {
            out.headers_mut().insert(name, v.clone());
        }
    }
    out
}

async fn count_requests(
    State(s): State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().clone();
    let resp = next.run(req).await;
    s.gate.metrics.inc(&format!(
        "eds_http_requests_total{{method=\"{method}\",route=\"{route}\",status=\"{}\"}}",
        resp.status().as_u16()
    ));
    resp
}

async fn submit_records(
    State(s): State<AppState>,
    Path(device): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> ApiResult<Response> {
    // A batch ahead of its device's head waits here, in the request: if the client goes away
    // meanwhile (a cut link), the batch is dropped instead of stored behind its back.
    s.gate.wait_for_turn(&device, &body).await?;
    let outcome = detached(&s, move |g| async move {
        g.submit_in_turn(&device, &body).await
    })
    .await?;
    if crate::ack::wants_compact(&headers) {
        return Ok(compact(crate::ack::records_ack(&outcome)));
    }
    Ok(Json(outcome).into_response())
}

/// A compact acknowledgement (docs/formats.md §3.1): `Content-Type` and `Content-Length` are
/// its only headers besides the `Date` hyper adds to every answer.
fn compact(body: Vec<u8>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(crate::ack::ACK_MEDIA_TYPE),
        )],
        body,
    )
        .into_response()
}

#[derive(Debug, Deserialize)]
struct RangeQuery {
    #[serde(default)]
    from: u64,
    to: Option<u64>,
}

async fn get_records(
    State(s): State<AppState>,
    Path(device): Path<String>,
    Query(q): Query<RangeQuery>,
) -> ApiResult<Response> {
    let bytes = detached(&s, move |g| async move {
        g.records_stream(&device, q.from, q.to).await
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, RECORDS_MEDIA_TYPE)], bytes).into_response())
}

async fn head(State(s): State<AppState>, Path(device): Path<String>) -> ApiResult<Response> {
    let d = device.clone();
    match detached(&s, move |g| async move { g.head(&d).await }).await? {
        Some(h) => Ok(Json(h).into_response()),
        None => Err(GateError::NotFound {
            code: "no_records",
            message: format!("no records stored for {device:?}"),
        }
        .into()),
    }
}

async fn post_checkpoint(
    State(s): State<AppState>,
    Path(device): Path<String>,
    body: String,
) -> ApiResult<Response> {
    let receipt = detached(
        &s,
        move |g| async move { g.countersign(&device, &body).await },
    )
    .await?;
    Ok(Json(receipt).into_response())
}

async fn get_checkpoint(
    State(s): State<AppState>,
    Path(device): Path<String>,
) -> ApiResult<Response> {
    match s.gate.latest_checkpoint(&device, None).await? {
        Some((_, text)) => {
            Ok(([(header::CONTENT_TYPE, "text/plain; charset=utf-8")], text).into_response())
        }
        None => Err(GateError::NotFound {
            code: "no_checkpoint",
            message: format!("no countersigned checkpoint for {device:?} yet"),
        }
        .into()),
    }
}

async fn post_flag_frame(
    State(s): State<AppState>,
    Path(device): Path<String>,
    body: Bytes,
) -> ApiResult<Response> {
    let outcome = detached(&s, move |g| async move {
        g.submit_flag_frame(&device, &body).await
    })
    .await?;
    Ok((StatusCode::ACCEPTED, Json(outcome)).into_response())
}

async fn post_beacons(State(s): State<AppState>, body: Bytes) -> ApiResult<Response> {
    let outcome = detached(&s, move |g| async move { g.submit_beacons(&body).await }).await?;
    Ok(Json(outcome).into_response())
}

#[derive(Debug, Deserialize)]
struct BeaconsQuery {
    #[serde(default)]
    from: u64,
    limit: Option<usize>,
}

async fn list_beacons(
    State(s): State<AppState>,
    Path(device): Path<String>,
    Query(q): Query<BeaconsQuery>,
) -> ApiResult<Response> {
    let limit = q.limit.unwrap_or(crate::frames::MAX_BEACONS_LISTED);
    Ok(Json(s.gate.list_beacons(&device, q.from, limit).await?).into_response())
}

#[derive(Debug, Deserialize)]
struct ProofQuery {
    sequence: u64,
    size: Option<u64>,
}

async fn proof(
    State(s): State<AppState>,
    Path(device): Path<String>,
    Query(q): Query<ProofQuery>,
) -> ApiResult<Response> {
    let proof = detached(&s, move |g| async move {
        g.inclusion_proof(&device, q.sequence, q.size).await
    })
    .await?;
    Ok(Json(proof).into_response())
}

#[derive(Debug, Deserialize)]
struct BundleQuery {
    to: Option<u64>,
}

async fn bundle(
    State(s): State<AppState>,
    Path(device): Path<String>,
    Query(q): Query<BundleQuery>,
) -> ApiResult<Response> {
    let d = device.clone();
    let tar = detached(&s, move |g| async move { g.export_bundle(&d, q.to).await }).await?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{device}-bundle.tar\""),
            ),
        ],
        tar,
    )
        .into_response())
}

async fn blob_status(State(s): State<AppState>, Path(hash): Path<String>) -> ApiResult<Response> {
    Ok(Json(s.gate.blob_status(&parse_hash(&hash)?).await?).into_response())
}

/// Smallest part of a cut chunk worth keeping.
const MIN_SALVAGE_BYTES: usize = 512;

async fn put_chunk(
    State(s): State<AppState>,
    Path((hash, offset)): Path<(String, u64)>,
    peer: Option<axum::Extension<axum::extract::ConnectInfo<crate::conn::Peer>>>,
    headers: HeaderMap,
    body: axum::body::Body,
) -> ApiResult<Response> {
    let hash = parse_hash(&hash)?;
    let limit = s.limits.max_chunk_bytes;
    let trusted = cert_device(&s, &peer.map(|e| e.0)).is_some();
    // Detached, so that the body is read to its end (or its cut) whatever the client does.
    let status = detached(&s, move |g| async move {
        receive_chunk(&g, &hash, offset, body, limit, trusted).await
    })
    .await?;
    if crate::ack::wants_compact(&headers) {
        return Ok(compact(crate::ack::chunk_ack(&status)));
    }
    Ok(Json(status).into_response())
}

/// Reads a chunk body of at most `limit` bytes and stores it. When a radio link drops in the
/// middle of a chunk, the bytes that did arrive are kept as a (shorter) chunk, so the client's
/// retry, after it asked `GET /v1/blobs/{hash}`, sends only the rest; they are checked with the
/// whole blob like any chunk.
async fn receive_chunk(
    g: &Gate,
    hash: &eds_proto::record::Hash,
    offset: u64,
    body: axum::body::Body,
    limit: usize,
    trusted: bool,
) -> Result<crate::blobs::BlobStatus, GateError> {
    use futures::StreamExt;
    let mut stream = body.into_data_stream();
    let mut buf: Vec<u8> = Vec::new();
    while let Some(frame) = stream.next().await {
        match frame {
            Ok(b) if buf.len() + b.len() > limit => {
                return Err(GateError::Blob {
                    code: "body_too_large",
                    message: format!("the chunk is above this server's limit of {limit} bytes"),
                })
            }
            Ok(b) => buf.extend_from_slice(&b),
            Err(e) => {
                let got = buf.len();
                if got >= MIN_SALVAGE_BYTES {
                    match g
                        .put_chunk_from(hash, offset, Bytes::from(buf), trusted)
                        .await
                    {
                        Ok(_) => g
                            .metrics
                            .add("eds_blob_chunk_salvaged_bytes_total", got as u64),
                        Err(e) => tracing::debug!(error = %e, "a cut chunk could not be kept"),
                    }
                }
                return Err(GateError::Blob {
                    code: "chunk_cut",
                    message: format!("the chunk body ended early after {got} bytes: {e}"),
                });
            }
        }
    }
    g.put_chunk_from(hash, offset, Bytes::from(buf), trusted)
        .await
}

/// Largest body of a join request (a list of chunks).
const MAX_JOIN_BODY: usize = 1 << 20;

async fn join_blob(
    State(s): State<AppState>,
    Path(hash): Path<String>,
    body: Bytes,
) -> ApiResult<Response> {
    let hash = parse_hash(&hash)?;
    let req: crate::blobs::JoinRequest =
        serde_json::from_slice(&body).map_err(|e| GateError::Blob {
            code: "malformed",
            message: format!("the join request is not {{\"chunks\": [...]}}: {e}"),
        })?;
    let status = detached(&s, move |g| async move { g.join_chunks(&hash, &req).await }).await?;
    Ok(Json(status).into_response())
}

async fn blob_content(State(s): State<AppState>, Path(hash): Path<String>) -> ApiResult<Response> {
    let bytes = s.gate.blob_content(&parse_hash(&hash)?).await?;
    Ok(([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response())
}

async fn healthz(State(s): State<AppState>) -> Response {
    Json(serde_json::json!({
        "status": "ok",
        "uptime_s": s.started.elapsed().as_secs(),
        "version": env!("CARGO_PKG_VERSION"),
        "store": s.gate.store().backend(),
    }))
    .into_response()
}

async fn readyz(State(s): State<AppState>) -> Response {
    let not_ready = |code: &str, message: String| {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            [(header::RETRY_AFTER, "1")],
            Json(serde_json::json!({"error": {"code": code, "message": message}})),
        )
            .into_response()
    };
    if let Err(e) = s.gate.store().list("records/", None, 1).await {
        tracing::warn!(error = %e, "store not ready");
        return not_ready(
            "storage_unavailable",
            "the object store does not answer".into(),
        );
    }
    if let Some(outbox) = &s.gate.outbox {
        for sink in outbox.sinks() {
            let checked = tokio::time::timeout(std::time::Duration::from_secs(3), sink.check())
                .await
                .unwrap_or_else(|_| {
                    Err(crate::flags::SinkError::Timeout(
                        std::time::Duration::from_secs(3),
                    ))
                });
            if let Err(e) = checked {
                tracing::warn!(sink = sink.name(), error = %e, "flag sink not ready");
                return not_ready(
                    "sink_unavailable",
                    format!("flag sink {}: {e}", sink.name()),
                );
            }
        }
    }
    Json(serde_json::json!({"status": "ready"})).into_response()
}

async fn metrics(State(s): State<AppState>) -> Response {
    let mut text = s.gate.metrics.render();
    if let Some(outbox) = &s.gate.outbox {
        outbox.metrics().render_prometheus(&mut text);
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}
