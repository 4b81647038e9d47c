//! Flag fan-out: after a flag record is stored, its event goes to every configured sink (MQTT,
//! SQS) through a durable outbox in the object store, so a sink that is down only delays it.
//!
//! - [`FlagEvent`]: the JSON every sink carries.
//! - [`FlagSink`]: a destination; [`mqtt::MqttSink`] (QoS 1, acknowledged by the broker) and
//!   [`sqs::SqsSink`] (FIFO queue, deduplicated by record hash).
//! - [`outbox::Outbox`]: `outbox/{record_hash}` entries in the store, published to every sink
//!   and removed only once every sink has acknowledged (`delivered/{sink}/{record_hash}`).
//!
//! Delivery is at-least-once: a copy may be sent twice (a crash between the broker's ack and
//! the marker write, or two ingest replicas scanning the same outbox), never zero times. Every
//! copy carries `record_hash`, by which consumers (and SQS FIFO) deduplicate.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use eds_proto::frames::{FlagFrame, FrameLocation};
use serde::{Deserialize, Serialize};

use crate::config::FlagsConfig;

pub mod mqtt;
pub mod outbox;
pub mod sqs;

pub use mqtt::MqttSink;
pub use outbox::{DeliveryStats, Outbox, OutboxMetrics, SinkCounters};
pub use sqs::SqsSink;

/// The event published for a flag record (structural-change alert).
///
/// JSON: `{"device_id", "sequence", "timestamp_ms", "location", "deviation_mm", "class",
/// "record_hash"}`; `location`, `deviation_mm` and `class` are `null` when the record's payload
/// does not provide them. An event built from a flag frame (VDES) before its record was stored
/// also has `"provisional": true`; the field is absent otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlagEvent {
    /// Device that wrote the record.
    pub device_id: String,
    /// Sequence number of the record in the device chain.
    pub sequence: u64,
    /// Record timestamp, milliseconds since the Unix epoch (UTC).
    pub timestamp_ms: u64,
    /// Where the deviation is: any JSON the device wrote (e.g. `{"x_m","y_m","z_m"}` or
    /// `{"lat","lon"}`).
    #[serde(default)]
    pub location: Option<serde_json::Value>,
    /// Size of the deviation in millimetres.
    #[serde(default)]
    pub deviation_mm: Option<f64>,
    /// Classification of the deviation (e.g. `crack`, `displacement`).
    #[serde(default)]
    pub class: Option<String>,
    /// Lower-case hex BLAKE3 of the encoded record: the identity of the event.
    pub record_hash: String,
    /// True when the event was built from a signed flag frame whose record the cloud has not
    /// stored yet: what it says is the device's, but its place in the chain is not verified.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub provisional: bool,
}

impl FlagEvent {
    /// Builds the event of a stored flag record. The payload is by convention a JSON object
    /// with optional `location`, `deviation_mm` (number) and `class` (string); whatever is
    /// missing or malformed becomes `null`. Never fails: the record is already stored.
    pub fn from_record(record: &eds_proto::Record, record_hash: &[u8; 32]) -> FlagEvent {
        let body = &record.body;
        let payload = serde_json::from_slice::<serde_json::Value>(&body.payload).ok();
        let fields = payload.as_ref().and_then(|v| v.as_object());
        let location = fields
            .and_then(|o| o.get("location"))
            .filter(|v| !v.is_null())
            .cloned();
        let deviation_mm = fields
            .and_then(|o| o.get("deviation_mm"))
            .and_then(|v| v.as_f64())
            .filter(|v| v.is_finite());
        let class = fields
            .and_then(|o| o.get("class"))
            .and_then(|v| v.as_str())
            .map(str::to_owned);
        FlagEvent {
            device_id: body.device_id.as_str().to_owned(),
            sequence: body.sequence,
            timestamp_ms: body.timestamp_ms,
            location,
            deviation_mm,
            class,
            record_hash: hex::encode(record_hash),
            provisional: false,
        }
    }

    /// Builds the provisional event of a verified flag frame: the same JSON as the event of
    /// the flag record it summarises, with `location` as `{"x_m", "y_m", "z_m"}` (local) or
    /// `{"lat", "lon"}` plus `"alt_m"` when known (WGS84), and `"provisional": true`.
    pub fn from_frame(frame: &FlagFrame) -> FlagEvent {
        let location = match frame.location {
            FrameLocation::Unknown => None,
            FrameLocation::Local { x_mm, y_mm, z_mm } => Some(serde_json::json!({
                "x_m": f64::from(x_mm) / 1e3,
                "y_m": f64::from(y_mm) / 1e3,
                "z_m": f64::from(z_mm) / 1e3,
            })),
            FrameLocation::Wgs84 {
                lat_e7,
                lon_e7,
                alt_mm,
            } => {
                let mut l = serde_json::json!({
                    "lat": f64::from(lat_e7) / 1e7,
                    "lon": f64::from(lon_e7) / 1e7,
                });
                if let Some(alt) = alt_mm {
                    l["alt_m"] = (f64::from(alt) / 1e3).into();
                }
                Some(l)
            }
        };
        FlagEvent {
            device_id: frame.device_id.as_str().to_owned(),
            sequence: frame.sequence,
            timestamp_ms: frame.timestamp_ms,
            location,
            deviation_mm: frame.deviation_um.map(|um| f64::from(um) / 1e3),
            class: frame.class.clone(),
            record_hash: hex::encode(frame.record_hash),
            provisional: true,
        }
    }

    /// The JSON bytes every sink carries.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("a FlagEvent always serializes")
    }

    /// Parses an event from its JSON.
    pub fn from_json(bytes: &[u8]) -> Result<FlagEvent, serde_json::Error> {
        serde_json::from_slice(bytes)
    }

    /// `record_hash` as bytes, `None` unless it is 64 lower-case hex digits.
    pub fn record_hash_bytes(&self) -> Option<[u8; 32]> {
        if self.record_hash.len() != 64
            || !self
                .record_hash
                .bytes()
                .all(|c| c.is_ascii_digit() || (b'a'..=b'f').contains(&c))
        {
            return None;
        }
        let mut out = [0u8; 32];
        hex::decode_to_slice(&self.record_hash, &mut out).ok()?;
        Some(out)
    }
}

/// Why a sink did not take an event.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SinkError {
    /// The sink has no connection right now (broker down, reconnecting).
    #[error("not connected: {0}")]
    NotConnected(String),
    /// The acknowledgement did not come in time; the event may or may not have arrived.
    #[error("no acknowledgement within {0:?}")]
    Timeout(Duration),
    /// A network or service failure worth retrying (5xx, throttling, connection reset).
    #[error("transport: {0}")]
    Transport(String),
    /// The service refused the event and would refuse it again (bad parameters, no such
    /// queue, access denied).
    #[error("rejected: {0}")]
    Rejected(String),
}

impl SinkError {
    /// Whether trying again later can succeed. The outbox keeps the event either way; a
    /// retriable failure also makes it skip the sink for the rest of the pass.
    pub fn is_retriable(&self) -> bool {
        match self {
            SinkError::NotConnected(_) | SinkError::Timeout(_) | SinkError::Transport(_) => true,
            SinkError::Rejected(_) => false,
        }
    }

    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            SinkError::NotConnected(_) => "not_connected",
            SinkError::Timeout(_) => "timeout",
            SinkError::Transport(_) => "transport",
            SinkError::Rejected(_) => "rejected",
        }
    }
}

/// A destination of flag events.
#[async_trait]
pub trait FlagSink: Send + Sync + std::fmt::Debug {
    /// Short stable name, used in `delivered/{name}/...` markers and metrics (`mqtt`, `sqs`).
    fn name(&self) -> &'static str;

    /// Delivers one event; `Ok` only once the destination has acknowledged it.
    async fn publish(&self, e: &FlagEvent) -> Result<(), SinkError>;

    /// Checks that the destination exists and is usable (at start and on `/readyz`).
    /// [`SinkError::Rejected`] is a misconfiguration that retrying cannot fix (no such queue,
    /// not a FIFO queue, access denied): `eds-cloud serve` refuses to start. Any other error
    /// is an outage: the service starts (flags wait in the outbox) but `/readyz` reports not
    /// ready with the reason. The default checks nothing.
    async fn check(&self) -> Result<(), SinkError> {
        Ok(())
    }
}

/// Checks every sink at start: the first misconfigured one ([`SinkError::Rejected`]) is an
/// error naming it; outages are logged and left to `/readyz`.
pub async fn check_sinks(sinks: &[Arc<dyn FlagSink>]) -> Result<(), SinkError> {
    for sink in sinks {
        match sink.check().await {
            Ok(()) => {}
            Err(e @ SinkError::Rejected(_)) => return Err(e),
            Err(e) => tracing::warn!(
                sink = sink.name(),
                error = %e,
                "flag sink unavailable at start; flags wait in the outbox, /readyz reports not ready"
            ),
        }
    }
    Ok(())
}

/// The sinks that `config` enables (MQTT first: it is the live path), ready to hand to
/// [`Outbox::new`]. Must be called inside a Tokio runtime (the MQTT sink spawns its
/// connection task). The SQS sink takes credentials from the usual AWS chain.
/// The error names the `[flags.mqtt]` setting that is wrong (a TLS or password file).
pub async fn sinks_from_config(config: &FlagsConfig) -> Result<Vec<Arc<dyn FlagSink>>, String> {
    let mut sinks: Vec<Arc<dyn FlagSink>> = Vec::new();
    if let Some(m) = &config.mqtt {
        sinks.push(Arc::new(
            MqttSink::new(m).map_err(|e| format!("[flags.mqtt] {e}"))?,
        ));
    }
    if let Some(s) = &config.sqs {
        sinks.push(Arc::new(SqsSink::new(s).await));
    }
    Ok(sinks)
}
