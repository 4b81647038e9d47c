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
        let mut loader = aws_config::defaults(BehaviorVersion::latest())
            .region(Region::new(cfg.region.clone()))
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
        let out = match self
            .client
            .get_object()
            .bucket(&self.bucket)
            .key(key)
            .send()
            .await
        {
            Ok(out) => out,
            Err(e) if e.as_service_error().is_some_and(|s| s.is_no_such_key()) => return Ok(None),
            Err(e) => return Err(s3_error("GetObject", &self.what(key), &e)),
        };
        let body = out.body.collect().await.map_err(|e| {
            StoreError::Backend(format!(
                "S3 GetObject {}: reading the body: {}",
                self.what(key),
                DisplayErrorContext(&e)
            ))
        })?;
        Ok(Some(body.into_bytes()))
    }

    async fn exists(&self, key: &str) -> Result<bool, StoreError> {
        validate_key(key)?;
        match self
            .client
            .head_object()
            .bucket(&self.bucket)
            .key(key)
            .send()
            .await
        {
            Ok(_) => Ok(true),
            Err(e) if e.as_service_error().is_some_and(|s| s.is_not_found()) => Ok(false),
            Err(e) => Err(s3_error("HeadObject", &self.what(key), &e)),
        }
    }

    async fn list(
        &self,
        prefix: &str,
        start_after: Option<&str>,
        limit: usize,
    ) -> Result<Vec<String>, StoreError> {
        let mut out = Vec::new();
        let mut token: Option<String> = None;
        while out.len() < limit {
            let page = (limit - out.len()).min(LIST_PAGE);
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
    fn checksum_is_base64_sha256() {
        // SHA-256("abc"), RFC 6234 test vector.
        assert_eq!(
            sha256_base64(b"abc"),
            "ungWv48Bz+pBQUDeXa4iI7ADYaOWF3qctBD/YfIAFa0="
        );
    }
}
