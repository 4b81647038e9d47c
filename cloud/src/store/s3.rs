//! The S3 backend: evidence under Object Lock COMPLIANCE retention.
//!
//! - [`S3Store::connect`] refuses a bucket whose Object Lock configuration is not `Enabled`:
//!   evidence never goes to a bucket where its versions could be deleted.
//! - Every PUT is conditional (`If-None-Match: *`), so the first writer of a key wins and a
//!   second replica gets [`PutOutcome::Exists`] (412 Precondition Failed). A 409
//!   ConditionalRequestConflict (a racing conditional write on AWS) is resolved by re-reading
//!   (HEAD): `Exists` when the object is then there, another attempt otherwise. A PUT that the
//!   SDK retried after a lost response may report `Exists` for an object it wrote itself; the
//!   caller re-reads and compares in any case.
//! - Every PUT carries the SHA-256 of the body (`x-amz-checksum-sha256` with
//!   `x-amz-sdk-checksum-algorithm: SHA256`, which S3 also requires on a PUT with Object Lock
//!   headers), computed here, so the server can reject a body damaged in transit. Some
//!   S3-compatible servers do not check it (moto does not), so the checksum protects on AWS
//!   and tests can only check that the right value is sent.
//! - Evidence is written with `x-amz-object-lock-mode: COMPLIANCE` and a retain-until date of
//!   now + `retention_days`. State objects carry no lock headers (a bucket default retention
//!   still applies to them). Retention is never changed after the write: this backend has no
//!   call to PutObjectRetention.
//! - `delete_state` refuses evidence keys; on a versioned bucket (Object Lock implies
//!   versioning) deleting a state object adds a delete marker.
//! - Evidence is read by its FIRST version. Object Lock keeps a locked version from being
//!   removed, but a plain PUT (no `If-None-Match`, which the bucket policy of infra/terraform
//!   denies) still adds a newer, current version over it, and a DELETE adds a delete marker.
//!   Listing an evidence prefix therefore uses ListObjectVersions (the same number of requests
//!   as ListObjectsV2 when nothing was tampered with): a key with more than one entry is
//!   *pinned* to its oldest version, which every later `get` reads by version id, and each
//!   extra version or delete marker is reported once (`eds_tampered_object_versions_total`, a
//!   warning naming the key). A `get` of an evidence key that was not pinned by a listing
//!   checks what the current version says of itself: one without COMPLIANCE lock (or a delete
//!   marker) makes the store look up the key's versions and read the oldest. The stored chain
//!   is thereby rebuilt from the locked originals after a restart; a forged version written
//!   *with* a lock (a bucket default retention applies to any PUT) is only caught by the
//!   listing, which is what a restart and every catch-up of a device use.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use async_trait::async_trait;
use aws_sdk_s3::config::http::HttpResponse;
use aws_sdk_s3::config::{BehaviorVersion, Credentials, Region};
use aws_sdk_s3::error::{DisplayErrorContext, ProvideErrorMetadata, SdkError};
use aws_sdk_s3::primitives::ByteStream;
use aws_sdk_s3::types::{
    BucketLocationConstraint, ChecksumAlgorithm, CreateBucketConfiguration, ObjectLockEnabled,
    ObjectLockMode,
};
use aws_sdk_s3::Client;
use aws_smithy_types::timeout::TimeoutConfig;
use aws_smithy_types::DateTime;
use base64::Engine as _;
use bytes::Bytes;
use sha2::{Digest, Sha256};

use super::{is_evidence_key, validate_key, ObjectClass, ObjectStore, PutOutcome, StoreError};
use crate::config::S3Config;
use crate::metrics::Metrics;

/// Counter of object versions found over an evidence key's first (locked) version.
pub const TAMPERED_VERSIONS_METRIC: &str = "eds_tampered_object_versions_total";

/// Attempts of a conditional PUT that keeps meeting 409 ConditionalRequestConflict while the
/// object still is not there.
const CONFLICT_ATTEMPTS: u32 = 5;

/// Largest page of ListObjectsV2.
const LIST_PAGE: usize = 1000;

/// An S3 bucket with Object Lock enabled.
#[derive(Debug, Clone)]
pub struct S3Store {
    client: Client,
    bucket: String,
    retention_days: u32,
    /// Evidence keys with more than one version (or a delete marker), and the id of their
    /// first version: what `get` reads for them.
    pinned: Arc<Mutex<HashMap<String, String>>>,
    /// Where tampering is counted (besides the log).
    metrics: Option<Arc<Metrics>>,
    /// Page size of listings (1000, the S3 maximum; smaller in tests).
    list_page: usize,
}

/// What a version listing saw of one key.
#[derive(Debug, Default)]
struct KeyVersions {
    /// Id of the oldest version (S3 lists a key's versions newest first); `None` when the key
    /// only has delete markers.
    oldest: Option<String>,
    /// Versions and delete markers.
    entries: u64,
}

/// A failed S3 call as a [`StoreError::Backend`] naming the operation, the object, the S3 error
/// code, HTTP status and message.
fn s3_error<E>(op: &str, what: &str, e: &SdkError<E, HttpResponse>) -> StoreError
where
    E: ProvideErrorMetadata + std::error::Error + 'static,
{
    let status = status_of(e)
        .map(|s| format!(" (HTTP {s})"))
        .unwrap_or_default();
    let code = e.code().unwrap_or("no error code");
    let message = e.message().unwrap_or("no message");
    // The service error alone: the SdkError's context would repeat the whole raw response.
    let context = match e.as_service_error() {
        Some(service) => DisplayErrorContext(service).to_string(),
        None => DisplayErrorContext(e).to_string(),
    };
    StoreError::Backend(format!(
        "S3 {op} {what}: {code}{status}: {message}; {context}"
    ))
}

/// The HTTP status of the response to a failed call, when there was a response.
fn status_of<E>(e: &SdkError<E, HttpResponse>) -> Option<u16> {
    e.raw_response().map(|r| r.status().as_u16())
}

/// Why an AWS client pointed at `endpoint` (an S3- or SQS-compatible server such as moto)
/// would find no credentials, or `None` when some source of credentials is configured. The
/// default provider chain ends with the instance metadata service, which off EC2 only fails
/// after several seconds of timeouts; this check lets `eds-cloud` say so at once. `env` reads
/// an environment variable, `home` is the home directory (for `~/.aws/`).
pub fn missing_credentials(
    endpoint: &str,
    env: impl Fn(&str) -> Option<String>,
    home: Option<&std::path::Path>,
) -> Option<String> {
    let set = |k: &str| env(k).is_some_and(|v| !v.is_empty());
    let static_keys = set("AWS_ACCESS_KEY_ID") && set("AWS_SECRET_ACCESS_KEY");
    let other_source = [
        "AWS_PROFILE",
        "AWS_WEB_IDENTITY_TOKEN_FILE",
        "AWS_CONTAINER_CREDENTIALS_RELATIVE_URI",
        "AWS_CONTAINER_CREDENTIALS_FULL_URI",
        "AWS_SHARED_CREDENTIALS_FILE",
        "AWS_CONFIG_FILE",
    ]
    .iter()
    .any(|k| set(k));
    let files = home
        .is_some_and(|h| h.join(".aws/credentials").is_file() || h.join(".aws/config").is_file());
    if static_keys || other_source || files {
        return None;
    }
    Some(format!(
        "endpoint {endpoint} is configured but no AWS credentials are: set AWS_ACCESS_KEY_ID and \
         AWS_SECRET_ACCESS_KEY (any non-empty values for a local moto server), a profile or a \
         role; otherwise the AWS SDK falls through to the EC2 instance metadata service and \
         only fails after its timeouts"
    ))
}

/// [`missing_credentials`] over the process environment.
pub fn missing_credentials_here(endpoint: &str) -> Option<String> {
    let home = std::env::var_os("HOME").map(std::path::PathBuf::from);
    missing_credentials(endpoint, |k| std::env::var(k).ok(), home.as_deref())
}

/// Base64 of the SHA-256 of `body`, the value of `x-amz-checksum-sha256`.
pub fn sha256_base64(body: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(Sha256::digest(body))
}

impl S3Store {
    /// Connects to the bucket of `cfg` and checks that its Object Lock configuration is
    /// `Enabled`; refuses to return a store otherwise. With `cfg.create_bucket`, first creates
    /// the bucket with Object Lock enabled when it does not exist (idempotent; a bucket that
    /// already exists is left as it is, and still checked).
    ///
    /// Credentials: `AWS_ACCESS_KEY_ID` / `AWS_SECRET_ACCESS_KEY` (and `AWS_SESSION_TOKEN`) from
    /// the environment as static credentials when both are set, otherwise the default AWS
    /// provider chain (profile, web identity, container, instance metadata).
    pub async fn connect(cfg: &S3Config) -> Result<Self, StoreError> {
        if cfg.bucket.is_empty() {
            return Err(StoreError::Backend("S3 bucket name is empty".into()));
        }
        if cfg.retention_days == 0 {
            return Err(StoreError::Backend(
                "S3 retention_days must be at least 1: Object Lock needs a retain-until date in \
                 the future"
                    .into(),
            ));
        }
        if let Some(why) = cfg.endpoint.as_deref().and_then(missing_credentials_here) {
            return Err(StoreError::Backend(format!("S3 {why}")));
        }
        let mut loader = aws_config::defaults(BehaviorVersion::latest())
            .region(Region::new(cfg.region.clone()))
            .http_client(crate::aws_http::https_client())
            .timeout_config(
                // Bounded: a request that never completes would hold a device's state (and
                // with it every request of that device) forever.
                TimeoutConfig::builder()
                    .connect_timeout(Duration::from_secs(5))
                    .operation_attempt_timeout(Duration::from_secs(30))
                    .operation_timeout(Duration::from_secs(90))
                    .build(),
            );
        if let (Ok(id), Ok(secret)) = (
            std::env::var("AWS_ACCESS_KEY_ID"),
            std::env::var("AWS_SECRET_ACCESS_KEY"),
        ) {
            if !id.is_empty() && !secret.is_empty() {
                let token = std::env::var("AWS_SESSION_TOKEN")
                    .ok()
                    .filter(|t| !t.is_empty());
                loader = loader.credentials_provider(Credentials::new(
                    id,
                    secret,
                    token,
                    None,
                    "eds-cloud-environment",
                ));
            }
        }
        if let Some(endpoint) = &cfg.endpoint {
            loader = loader.endpoint_url(endpoint);
        }
        let shared = loader.load().await;
        let conf = aws_sdk_s3::config::Builder::from(&shared)
            .force_path_style(cfg.force_path_style)
            .build();
        let store = S3Store {
            client: Client::from_conf(conf),
            bucket: cfg.bucket.clone(),
            retention_days: cfg.retention_days,
            pinned: Arc::default(),
            metrics: None,
            list_page: LIST_PAGE,
        };
        if cfg.create_bucket {
            store.create_bucket_if_missing(&cfg.region).await?;
        }
        store.check_object_lock().await?;
        tracing::info!(
            bucket = %store.bucket,
            retention_days = store.retention_days,
            "S3 store ready, Object Lock enabled"
        );
        Ok(store)
    }

    /// Counts tampered versions in `metrics` (`eds_tampered_object_versions_total`).
    pub fn with_metrics(mut self, metrics: Arc<Metrics>) -> Self {
        self.metrics = Some(metrics);
        self
    }

    /// Lists in pages of `n` keys (at most 1000); for tests of the pagination.
    #[doc(hidden)]
    pub fn with_list_page(mut self, n: usize) -> Self {
        self.list_page = n.clamp(1, LIST_PAGE);
        self
    }

    /// Evidence keys found with more than one version, each with the id of the first (locked)
    /// version that this store reads for it.
    pub fn pinned_keys(&self) -> Vec<(String, String)> {
        let mut v: Vec<_> = self
            .pinned
            .lock()
            .expect("pinned lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        v.sort();
        v
    }

    /// The bucket name.
    pub fn bucket(&self) -> &str {
        &self.bucket
    }

    /// COMPLIANCE retention of evidence, in days.
    pub fn retention_days(&self) -> u32 {
        self.retention_days
    }

    async fn create_bucket_if_missing(&self, region: &str) -> Result<(), StoreError> {
        let what = format!("bucket {}", self.bucket);
        match self.client.head_bucket().bucket(&self.bucket).send().await {
            Ok(_) => return Ok(()),
            Err(e) if e.as_service_error().is_some_and(|s| s.is_not_found()) => {}
            Err(e) if status_of(&e) == Some(404) => {}
            Err(e) => return Err(s3_error("HeadBucket", &what, &e)),
        }
        let mut req = self
            .client
            .create_bucket()
            .bucket(&self.bucket)
            .object_lock_enabled_for_bucket(true);
        if region != "us-east-1" {
            req = req.create_bucket_configuration(
                CreateBucketConfiguration::builder()
                    .location_constraint(BucketLocationConstraint::from(region))
                    .build(),
            );
        }
        match req.send().await {
            Ok(_) => {
                tracing::info!(bucket = %self.bucket, "created S3 bucket with Object Lock enabled");
                Ok(())
            }
            // Another replica created it between our HEAD and CREATE.
            Err(e)
                if e.as_service_error()
                    .is_some_and(|s| s.is_bucket_already_owned_by_you()) =>
            {
                Ok(())
            }
            Err(e) => Err(s3_error("CreateBucket", &what, &e)),
        }
    }

    async fn check_object_lock(&self) -> Result<(), StoreError> {
        let refuse = |why: String| {
            StoreError::Backend(format!(
                "refusing S3 bucket {}: {why}; evidence is only stored in a bucket created with \
                 Object Lock enabled (see infra/terraform, or create_bucket = true for a new bucket)",
                self.bucket
            ))
        };
        let out = match self
            .client
            .get_object_lock_configuration()
            .bucket(&self.bucket)
            .send()
            .await
        {
            Ok(out) => out,
            Err(e) if e.code() == Some("ObjectLockConfigurationNotFoundError") => {
                return Err(refuse("it has no Object Lock configuration".into()));
            }
            Err(e) => {
                return Err(s3_error(
                    "GetObjectLockConfiguration",
                    &format!("bucket {}", self.bucket),
                    &e,
                ))
            }
        };
        match out
            .object_lock_configuration()
            .and_then(|c| c.object_lock_enabled())
        {
            Some(ObjectLockEnabled::Enabled) => Ok(()),
            other => Err(refuse(format!(
                "its Object Lock configuration is {:?}, not Enabled",
                other.map(|s| s.as_str())
            ))),
        }
    }

    /// Retain-until date for evidence written now, whole seconds.
    fn retain_until(&self) -> DateTime {
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default()
            .as_secs();
        DateTime::from_secs((now + u64::from(self.retention_days) * 86_400) as i64)
    }

    fn what(&self, key: &str) -> String {
        format!("{}/{key}", self.bucket)
    }

    fn pinned_version(&self, key: &str) -> Option<String> {
        self.pinned.lock().expect("pinned lock").get(key).cloned()
    }

    /// Records what a version listing showed of an evidence key: with more than one entry the
    /// key is pinned to its first version and the extra entries are reported (once per key and
    /// process). Returns the version to read, `None` for the current one.
    fn note_versions(&self, key: &str, seen: &KeyVersions) -> Option<String> {
        if seen.entries <= 1 {
            return None;
        }
        let oldest = seen.oldest.clone()?;
        let newly = self
            .pinned
            .lock()
            .expect("pinned lock")
            .insert(key.to_owned(), oldest.clone())
            .is_none();
        if newly {
            let extra = seen.entries - 1;
            tracing::warn!(
                bucket = %self.bucket,
                key,
                extra_versions = extra,
                original_version = %oldest,
                "TAMPERING: evidence object has versions over its first (locked) version; \
                 reading the first one. The bucket policy should deny PutObject without \
                 If-None-Match (infra/terraform)"
            );
            if let Some(m) = &self.metrics {
                m.add(TAMPERED_VERSIONS_METRIC, extra);
            }
        }
        Some(oldest)
    }

    /// Lists versions and delete markers under `prefix`, after `start_after`, until `limit` keys
    /// with a version are complete (a key is complete once a later key shows up or the listing
    /// ends: a key's versions can straddle two pages).
    async fn list_versions(
        &self,
        prefix: &str,
        start_after: Option<&str>,
        limit: usize,
    ) -> Result<Vec<(String, KeyVersions)>, StoreError> {
        let mut seen: BTreeMap<String, KeyVersions> = BTreeMap::new();
        let mut key_marker = start_after.map(str::to_owned);
        let mut version_marker: Option<String> = None;
        loop {
            let complete = seen
                .values()
                .rev()
                .skip(1)
                .filter(|k| k.oldest.is_some())
                .count();
            if complete >= limit {
                break;
            }
            // Once `limit` keys are in, only the last one's remaining versions are missing.
            let with_version = seen.values().filter(|k| k.oldest.is_some()).count();
            let page = if with_version >= limit {
                8
            } else {
                self.list_page
            };
            let resp = self
                .client
                .list_object_versions()
                .bucket(&self.bucket)
                .prefix(prefix)
                .max_keys(page as i32)
                .set_key_marker(key_marker.clone())
                .set_version_id_marker(version_marker.clone())
                .send()
                .await
                .map_err(|e| {
                    s3_error(
                        "ListObjectVersions",
                        &format!("{}/{prefix}*", self.bucket),
                        &e,
                    )
                })?;
            // Keys up to `start_after` are not asked for (moto, unlike S3, lists the key-marker
            // key itself when no version-id marker is given).
            let wanted = |k: &str| start_after.is_none_or(|a| k > a);
            for v in resp.versions() {
                let Some(k) = v.key().filter(|k| wanted(k)) else {
                    continue;
                };
                let e = seen.entry(k.to_owned()).or_default();
                e.entries += 1;
                // Newest first: the last one seen is the oldest.
                if let Some(id) = v.version_id() {
                    e.oldest = Some(id.to_owned());
                }
            }
            for d in resp.delete_markers() {
                let Some(k) = d.key().filter(|k| wanted(k)) else {
                    continue;
                };
                seen.entry(k.to_owned()).or_default().entries += 1;
            }
            if resp.is_truncated() != Some(true) {
                break;
            }
            key_marker = resp.next_key_marker().map(str::to_owned);
            version_marker = resp.next_version_id_marker().map(str::to_owned);
            if key_marker.is_none() {
                break;
            }
        }
        Ok(seen
            .into_iter()
            .filter(|(_, v)| v.oldest.is_some())
            .take(limit)
            .collect())
    }

    /// The versions of exactly `key`.
    async fn versions_of(&self, key: &str) -> Result<KeyVersions, StoreError> {
        Ok(self
            .list_versions(key, None, usize::MAX)
            .await?
            .into_iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
            .unwrap_or_default())
    }

    /// Reads one version (the current one for `None`), `None` when absent; also whether the
    /// answer looks forged for an evidence key (no COMPLIANCE lock, or a delete marker).
    async fn get_version(
        &self,
        key: &str,
        version: Option<&str>,
    ) -> Result<(Option<Bytes>, bool), StoreError> {
        let out = match self
            .client
            .get_object()
            .bucket(&self.bucket)
            .key(key)
            .set_version_id(version.map(str::to_owned))
            .send()
            .await
        {
            Ok(out) => out,
            Err(e) if e.as_service_error().is_some_and(|s| s.is_no_such_key()) => {
                let delete_marker = e
                    .raw_response()
                    .and_then(|r| r.headers().get("x-amz-delete-marker"))
                    .is_some_and(|v| v == "true");
                return Ok((None, delete_marker));
            }
            Err(e) => return Err(s3_error("GetObject", &self.what(key), &e)),
        };
        let unlocked = out.object_lock_mode() != Some(&ObjectLockMode::Compliance);
        let body = out.body.collect().await.map_err(|e| {
            StoreError::Backend(format!(
                "S3 GetObject {}: reading the body: {}",
                self.what(key),
                DisplayErrorContext(&e)
            ))
        })?;
        Ok((Some(body.into_bytes()), unlocked))
    }
}

#[async_trait]
impl ObjectStore for S3Store {
    async fn put_if_absent(
        &self,
        key: &str,
        body: Bytes,
        class: ObjectClass,
    ) -> Result<PutOutcome, StoreError> {
        validate_key(key)?;
        let checksum = sha256_base64(&body);
        let mut attempt = 0;
        loop {
            attempt += 1;
            let mut req = self
                .client
                .put_object()
                .bucket(&self.bucket)
                .key(key)
                .if_none_match("*")
                // With the algorithm header too: S3 requires an integrity header on any PUT
                // with Object Lock retention. The value is ours, so the SDK adds no other.
                .checksum_algorithm(ChecksumAlgorithm::Sha256)
                .checksum_sha256(checksum.clone())
                .content_type("application/octet-stream")
                .body(ByteStream::from(body.clone()));
            if class == ObjectClass::Evidence {
                req = req
                    .object_lock_mode(ObjectLockMode::Compliance)
                    .object_lock_retain_until_date(self.retain_until());
            }
            let e = match req.send().await {
                Ok(_) => return Ok(PutOutcome::Created),
                Err(e) => e,
            };
            let status = status_of(&e);
            if status == Some(412) || e.code() == Some("PreconditionFailed") {
                return Ok(PutOutcome::Exists);
            }
            if status == Some(409) || e.code() == Some("ConditionalRequestConflict") {
                // A conditional write raced with ours. Only what a read shows now counts.
                if self.exists(key).await? {
                    return Ok(PutOutcome::Exists);
                }
                if attempt < CONFLICT_ATTEMPTS {
                    tracing::debug!(key, attempt, "S3 conditional write conflict, retrying");
                    tokio::time::sleep(Duration::from_millis(50 << attempt)).await;
                    continue;
                }
            }
            return Err(s3_error("PutObject", &self.what(key), &e));
        }
    }

    async fn get(&self, key: &str) -> Result<Option<Bytes>, StoreError> {
        validate_key(key)?;
        if let Some(v) = self.pinned_version(key) {
            return Ok(self.get_version(key, Some(&v)).await?.0);
        }
        let (body, suspicious) = self.get_version(key, None).await?;
        if !(suspicious && is_evidence_key(key)) {
            return Ok(body);
        }
        // Not what this store writes as evidence: is there an older, locked version?
        let seen = self.versions_of(key).await?;
        match self.note_versions(key, &seen) {
            Some(v) => Ok(self.get_version(key, Some(&v)).await?.0),
            None => Ok(body),
        }
    }

    async fn exists(&self, key: &str) -> Result<bool, StoreError> {
        validate_key(key)?;
        if self.pinned_version(key).is_some() {
            return Ok(true);
        }
        match self
            .client
            .head_object()
            .bucket(&self.bucket)
            .key(key)
            .send()
            .await
        {
            Ok(_) => Ok(true),
            Err(e) if e.as_service_error().is_some_and(|s| s.is_not_found()) => {
                let delete_marker = e
                    .raw_response()
                    .and_then(|r| r.headers().get("x-amz-delete-marker"))
                    .is_some_and(|v| v == "true");
                if delete_marker && is_evidence_key(key) {
                    // Evidence is never deleted: a delete marker hides a locked original.
                    let seen = self.versions_of(key).await?;
                    return Ok(self.note_versions(key, &seen).is_some());
                }
                Ok(false)
            }
            Err(e) => Err(s3_error("HeadObject", &self.what(key), &e)),
        }
    }

    async fn list(
        &self,
        prefix: &str,
        start_after: Option<&str>,
        limit: usize,
    ) -> Result<Vec<String>, StoreError> {
        if limit == 0 {
            return Ok(Vec::new());
        }
        if is_evidence_key(prefix) {
            let keys = self.list_versions(prefix, start_after, limit).await?;
            return Ok(keys
                .into_iter()
                .map(|(key, seen)| {
                    if is_evidence_key(&key) {
                        self.note_versions(&key, &seen);
                    }
                    key
                })
                .collect());
        }
        let mut out = Vec::new();
        let mut token: Option<String> = None;
        while out.len() < limit {
            let page = (limit - out.len()).min(self.list_page);
            let mut req = self
                .client
                .list_objects_v2()
                .bucket(&self.bucket)
                .prefix(prefix)
                .max_keys(page as i32);
            req = match &token {
                Some(t) => req.continuation_token(t),
                None => req.set_start_after(start_after.map(str::to_owned)),
            };
            let resp = req.send().await.map_err(|e| {
                s3_error("ListObjectsV2", &format!("{}/{prefix}*", self.bucket), &e)
            })?;
            out.extend(
                resp.contents()
                    .iter()
                    .filter_map(|o| o.key())
                    .map(str::to_owned),
            );
            match resp.next_continuation_token() {
                Some(t) if resp.is_truncated() == Some(true) => token = Some(t.to_owned()),
                _ => break,
            }
        }
        out.truncate(limit);
        Ok(out)
    }

    async fn delete_state(&self, key: &str) -> Result<(), StoreError> {
        validate_key(key)?;
        if is_evidence_key(key) {
            return Err(StoreError::Immutable(key.to_owned()));
        }
        self.client
            .delete_object()
            .bucket(&self.bucket)
            .key(key)
            .send()
            .await
            .map_err(|e| s3_error("DeleteObject", &self.what(key), &e))?;
        Ok(())
    }

    fn backend(&self) -> &'static str {
        "s3"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endpoint_without_credentials_is_named() {
        let none = |_: &str| None;
        let why = missing_credentials("http://127.0.0.1:5055", none, None).unwrap();
        assert!(why.contains("http://127.0.0.1:5055") && why.contains("AWS_ACCESS_KEY_ID"));
        let keys = |k: &str| {
            matches!(k, "AWS_ACCESS_KEY_ID" | "AWS_SECRET_ACCESS_KEY").then(|| "x".to_owned())
        };
        assert_eq!(missing_credentials("http://e", keys, None), None);
        let only_id = |k: &str| (k == "AWS_ACCESS_KEY_ID").then(|| "x".to_owned());
        assert!(missing_credentials("http://e", only_id, None).is_some());
        let profile = |k: &str| (k == "AWS_PROFILE").then(|| "dev".to_owned());
        assert_eq!(missing_credentials("http://e", profile, None), None);
        let home = tempfile::tempdir().unwrap();
        assert!(missing_credentials("http://e", none, Some(home.path())).is_some());
        std::fs::create_dir(home.path().join(".aws")).unwrap();
        std::fs::write(home.path().join(".aws/credentials"), "[default]\n").unwrap();
        assert_eq!(
            missing_credentials("http://e", none, Some(home.path())),
            None
        );
    }

    #[test]
    fn checksum_is_base64_sha256() {
        // SHA-256("abc"), RFC 6234 test vector.
        assert_eq!(
            sha256_base64(b"abc"),
            "ungWv48Bz+pBQUDeXa4iI7ADYaOWF3qctBD/YfIAFa0="
        );
    }
}
