//! SQS sink (`aws-sdk-sqs`): one message per flag on a FIFO queue, `MessageGroupId` = device
//! id (per-device order), `MessageDeduplicationId` = record hash (a re-sent flag within the
//! five-minute window is dropped by SQS), body = the event JSON, message attribute
//! `record_hash`.

use std::time::Duration;

use async_trait::async_trait;
use aws_sdk_sqs::config::http::HttpResponse;
use aws_sdk_sqs::config::timeout::TimeoutConfig;
use aws_sdk_sqs::config::{BehaviorVersion, Region};
use aws_sdk_sqs::error::{DisplayErrorContext, ProvideErrorMetadata, SdkError};
use aws_sdk_sqs::types::{MessageAttributeValue, QueueAttributeName};

use super::{FlagEvent, FlagSink, SinkError};
use crate::config::SqsConfig;

/// Bound on one `SendMessage` call, retries included.
pub const OPERATION_TIMEOUT: Duration = Duration::from_secs(10);

/// Sends flag events to an SQS FIFO queue.
#[derive(Debug, Clone)]
pub struct SqsSink {
    client: aws_sdk_sqs::Client,
    queue_url: String,
    /// The endpoint override, when configured (checked for credentials at start).
    endpoint: Option<String>,
}

impl SqsSink {
    /// A sink for `config.queue_url`, credentials from the default AWS chain (environment,
    /// profile, instance role), `config.endpoint` for SQS-compatible servers.
    pub async fn new(config: &SqsConfig) -> SqsSink {
        let shared = aws_config::defaults(BehaviorVersion::latest())
            .region(Region::new(config.region.clone()))
            .http_client(crate::aws_http::https_client())
            .load()
            .await;
        let mut builder = aws_sdk_sqs::config::Builder::from(&shared).timeout_config(
            TimeoutConfig::builder()
                .operation_timeout(OPERATION_TIMEOUT)
                .build(),
        );
        if let Some(endpoint) = &config.endpoint {
            builder = builder.endpoint_url(endpoint);
        }
        let mut sink = SqsSink::from_client(
            aws_sdk_sqs::Client::from_conf(builder.build()),
            config.queue_url.clone(),
        );
        sink.endpoint = config.endpoint.clone();
        sink
    }

    /// A sink over a client configured by the caller.
    pub fn from_client(client: aws_sdk_sqs::Client, queue_url: impl Into<String>) -> SqsSink {
        SqsSink {
            client,
            queue_url: queue_url.into(),
            endpoint: None,
        }
    }

    /// The queue URL.
    pub fn queue_url(&self) -> &str {
        &self.queue_url
    }

    /// The SQS client.
    pub fn client(&self) -> &aws_sdk_sqs::Client {
        &self.client
    }
}

fn classify<E>(err: SdkError<E, HttpResponse>) -> SinkError
where
    E: ProvideErrorMetadata + std::error::Error + 'static,
{
    let text = DisplayErrorContext(&err).to_string();
    match &err {
        SdkError::ServiceError(service) => {
            let code = service.err().code().unwrap_or_default();
            let status = service.raw().status().as_u16();
            let transient = status >= 500
                || status == 429
                || code.contains("Throttl")
                || code == "ServiceUnavailable"
                || code == "InternalError";
            if transient {
                SinkError::Transport(text)
            } else {
                SinkError::Rejected(text)
            }
        }
        // Timeouts, dispatch failures (connection refused, DNS), unparseable responses and
        // construction failures (credentials not yet available) may all clear up.
        _ => SinkError::Transport(text),
    }
}

/// Whether an SQS error says that the queue does not exist.
fn is_no_such_queue<E: ProvideErrorMetadata>(e: &E) -> bool {
    matches!(
        e.code(),
        Some("AWS.SimpleQueueService.NonExistentQueue" | "QueueDoesNotExist" | "NonExistentQueue")
    )
}

#[async_trait]
impl FlagSink for SqsSink {
    fn name(&self) -> &'static str {
        "sqs"
    }

    /// GetQueueAttributes: the queue must exist and be FIFO (`FifoQueue = true`). Content-based
    /// deduplication may be on or off: every message carries its own deduplication id (the
    /// record hash), which takes precedence.
    async fn check(&self) -> Result<(), SinkError> {
        let url = &self.queue_url;
        if let Some(why) = self
            .endpoint
            .as_deref()
            .and_then(crate::store::s3::missing_credentials_here)
        {
            return Err(SinkError::Rejected(format!("SQS queue {url}: {why}")));
        }
        let out = match self
            .client
            .get_queue_attributes()
            .queue_url(url)
            .attribute_names(QueueAttributeName::FifoQueue)
            .send()
            .await
        {
            Ok(out) => out,
            Err(e) => {
                let no_queue = e
                    .as_service_error()
                    .is_some_and(|s| s.is_queue_does_not_exist() || is_no_such_queue(s))
                    || is_no_such_queue(&e);
                if no_queue {
                    return Err(SinkError::Rejected(format!(
                        "SQS queue {url} does not exist (create it as a FIFO queue, see \
                         infra/terraform)"
                    )));
                }
                return Err(match classify(e) {
                    SinkError::Rejected(t) => SinkError::Rejected(format!(
                        "SQS queue {url} refused GetQueueAttributes: {t}"
                    )),
                    SinkError::Transport(t) => {
                        SinkError::Transport(format!("SQS queue {url} does not answer: {t}"))
                    }
                    other => other,
                });
            }
        };
        let fifo = out
            .attributes()
            .and_then(|a| a.get(&QueueAttributeName::FifoQueue))
            .map(String::as_str);
        if fifo != Some("true") {
            return Err(SinkError::Rejected(format!(
                "SQS queue {url} is not a FIFO queue (FifoQueue = {}): flags need per-device \
                 order and deduplication by record hash; use a queue whose name ends in .fifo",
                fifo.unwrap_or("absent")
            )));
        }
        Ok(())
    }

    async fn publish(&self, e: &FlagEvent) -> Result<(), SinkError> {
        let body = String::from_utf8(e.to_json()).expect("serde_json writes UTF-8");
        let attribute = MessageAttributeValue::builder()
            .data_type("String")
            .string_value(&e.record_hash)
            .build()
            .map_err(|err| SinkError::Rejected(err.to_string()))?;
        self.client
            .send_message()
            .queue_url(&self.queue_url)
            .message_body(body)
            .message_group_id(&e.device_id)
            .message_deduplication_id(&e.record_hash)
            .message_attributes("record_hash", attribute)
            .send()
            .await
            .map_err(classify)?;
        Ok(())
    }
}
