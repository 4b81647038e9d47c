//! `eds-cloud serve --config FILE`: the TOML configuration (docs/api.md § Configuration).
//!
//! Every field has a default except the device registry, so the smallest useful file is a
//! `[[devices]]` list; the store then is a local WORM directory and no broker or queue is used.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// The whole configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Address to listen on.
    #[serde(default = "default_listen")]
    pub listen: SocketAddr,
    /// Secret key file (`eds keygen` format) with which the cloud countersigns checkpoints.
    /// Created on first start when missing.
    #[serde(default = "default_cloud_key")]
    pub cloud_key: PathBuf,
    /// Signed-note key name of the cloud's countersignatures.
    #[serde(default = "default_cloud_name")]
    pub cloud_name: String,
    /// Public keys (hex) of other cloud keys whose countersignatures on stored checkpoints
    /// this replica serves: an earlier key after a rotation, or another replica's key.
    #[serde(default)]
    pub cloud_previous_keys: Vec<String>,
    /// Object store.
    #[serde(default)]
    pub store: StoreConfig,
    /// Request size limits.
    #[serde(default)]
    pub limits: Limits,
    /// Where device keys come from besides `[[devices]]`: a registry object in the store.
    #[serde(default)]
    pub registry_object: Option<String>,
    /// Devices and their keys.
    #[serde(default)]
    pub devices: Vec<DeviceConfig>,
    /// Flag fan-out.
    #[serde(default)]
    pub flags: FlagsConfig,
    /// Scoped read access; without it reads are open (loopback development only).
    #[serde(default)]
    pub access: Option<AccessConfig>,
    /// Abuse limits: request rates per client address and per device, request timeout.
    #[serde(default)]
    pub rate: crate::rate::RateConfig,
    /// HTTPS (and client certificates); without it the service speaks plain HTTP, which it
    /// accepts only on a loopback address unless `allow_plain_http`.
    #[serde(default)]
    pub tls: Option<crate::tls::TlsConfig>,
    /// Serve plain HTTP on a non-loopback address: only behind a proxy that terminates TLS.
    #[serde(default)]
    pub allow_plain_http: bool,
}

/// `[access]`: the access file (hashed bearer tokens and their scopes, fleets).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessConfig {
    /// The access file (docs/api.md § Access), re-read when it changes.
    pub file: PathBuf,
}

/// Which store to use.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum StoreConfig {
    /// A local WORM directory.
    Local {
        /// Root folder.
        #[serde(default = "default_store_dir")]
        dir: PathBuf,
    },
    /// S3 with Object Lock.
    S3(S3Config),
}

impl Default for StoreConfig {
    fn default() -> Self {
        StoreConfig::Local {
            dir: default_store_dir(),
        }
    }
}

/// S3 bucket settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct S3Config {
    /// Bucket (created with Object Lock enabled by infra/terraform, or by `create_bucket`).
    pub bucket: String,
    /// Endpoint URL for S3-compatible servers (moto, MinIO); AWS when absent.
    #[serde(default)]
    pub endpoint: Option<String>,
    /// Region.
    #[serde(default = "default_region")]
    pub region: String,
    /// Path-style addressing (needed by moto and MinIO).
    #[serde(default = "default_true")]
    pub force_path_style: bool,
    /// COMPLIANCE retention of evidence objects, in days.
    #[serde(default = "default_retention_days")]
    pub retention_days: u32,
    /// Create the bucket (with Object Lock) at start if it does not exist: for development.
    #[serde(default)]
    pub create_bucket: bool,
}

/// Request body limits, in bytes.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Largest record batch.
    #[serde(default = "default_batch_bytes")]
    pub max_batch_bytes: usize,
    /// Largest blob chunk.
    #[serde(default = "default_chunk_bytes")]
    pub max_chunk_bytes: usize,
    /// Largest blob.
    #[serde(default = "default_blob_bytes")]
    pub max_blob_bytes: u64,
    /// Longest wait, in milliseconds, of a record batch that starts beyond its device's next
    /// sequence for the batches before it (sent in flight beside it) before it is refused
    /// `sequence_gap`; 0 refuses at once. At most `gate::MAX_HELD_BATCHES` per device wait.
    #[serde(default = "default_hold_ms")]
    pub out_of_order_hold_ms: u64,
    /// Beacons no stored record authenticates yet, stored per device per hour at most (they
    /// are unauthenticated writes); the rest are answered `over_quota`.
    #[serde(default = "default_beacon_quota")]
    pub beacons_per_device_per_hour: u32,
    /// Connections open at once; one more is closed at accept.
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// Longest wait, in seconds, for a request's header section (slow clients are cut off).
    #[serde(default = "default_header_timeout")]
    pub header_timeout_secs: u64,
    /// Most bytes of a request's header section (request line included): what a connection
    /// buffers before its body, whose size the other limits bound.
    #[serde(default = "default_header_bytes")]
    pub max_header_bytes: usize,
    /// Blob upload sessions (blobs with chunks received but not yet joined) at once, all
    /// devices together; a chunk of a new blob beyond them is answered `over_quota`.
    #[serde(default = "default_pending_uploads")]
    pub max_pending_uploads: usize,
    /// Bytes of chunks of blobs not yet joined, all uploads together; a chunk beyond them is
    /// answered `over_quota`.
    #[serde(default = "default_pending_bytes")]
    pub max_pending_upload_bytes: u64,
}

fn default_max_connections() -> usize {
    1024
}
fn default_header_timeout() -> u64 {
    10
}
fn default_header_bytes() -> usize {
    // The 65 534-byte request target hyper can represent, and room for the headers.
    128 * 1024
}
fn default_pending_uploads() -> usize {
    256
}
fn default_pending_bytes() -> u64 {
    4 << 30
}

fn default_beacon_quota() -> u32 {
    // An AIS beacon every 11 s is ~330 an hour; room for a few times that.
    1200
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_batch_bytes: default_batch_bytes(),
            max_chunk_bytes: default_chunk_bytes(),
            max_blob_bytes: default_blob_bytes(),
            out_of_order_hold_ms: default_hold_ms(),
            beacons_per_device_per_hour: default_beacon_quota(),
            max_connections: default_max_connections(),
            header_timeout_secs: default_header_timeout(),
            max_header_bytes: default_header_bytes(),
            max_pending_uploads: default_pending_uploads(),
            max_pending_upload_bytes: default_pending_bytes(),
        }
    }
}

/// One device of the registry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceConfig {
    /// Device id.
    pub id: String,
    /// Its keys.
    pub keys: Vec<DeviceKey>,
    /// SHA-256 (hex) of the DER encoding of each client certificate the device may connect
    /// with (`[tls] client_ca`): when set, the device's writes are accepted only over a
    /// connection authenticated with one of them.
    #[serde(default)]
    pub client_cert_sha256: Vec<String>,
}

/// A device key.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceKey {
    /// Ed25519 public key, 64 hex digits.
    pub public_key: String,
    /// `active` (default) or `revoked`.
    #[serde(default = "default_status")]
    pub status: String,
}

/// Flag fan-out settings; a sink that is not configured is not used.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlagsConfig {
    /// MQTT broker.
    #[serde(default)]
    pub mqtt: Option<MqttConfig>,
    /// SQS queue.
    #[serde(default)]
    pub sqs: Option<SqsConfig>,
    /// Seconds between outbox scans (the retry period when a sink is down).
    #[serde(default = "default_retry_secs")]
    pub retry_interval_secs: u64,
}

/// MQTT broker.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MqttConfig {
    /// Host name or address.
    pub host: String,
    /// Port.
    #[serde(default = "default_mqtt_port")]
    pub port: u16,
    /// Client id.
    #[serde(default = "default_client_id")]
    pub client_id: String,
    /// PEM file of the CA that issued the broker's certificate: connects over TLS (MQTTS,
    /// usually port 8883) and verifies the broker against it.
    #[serde(default)]
    pub tls_ca: Option<PathBuf>,
    /// PEM file of a client certificate for the broker (with `tls_ca`; needs `client_key`).
    #[serde(default)]
    pub client_cert: Option<PathBuf>,
    /// PEM file of the client certificate's key.
    #[serde(default)]
    pub client_key: Option<PathBuf>,
    /// User name for the broker.
    #[serde(default)]
    pub username: Option<String>,
    /// A file holding the broker password on its first line (needs `username`; never the
    /// password itself in the config).
    #[serde(default)]
    pub password_file: Option<PathBuf>,
}

/// SQS queue.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SqsConfig {
    /// Queue URL (a FIFO queue: deduplicated by record hash).
    pub queue_url: String,
    /// Endpoint URL for SQS-compatible servers (moto).
    #[serde(default)]
    pub endpoint: Option<String>,
    /// Region.
    #[serde(default = "default_region")]
    pub region: String,
}

fn default_listen() -> SocketAddr {
    "127.0.0.1:8080".parse().expect("literal")
}
fn default_cloud_key() -> PathBuf {
    PathBuf::from("eds-cloud-data/cloud.key")
}
fn default_cloud_name() -> String {
    "edgesentry/cloud".into()
}
fn default_store_dir() -> PathBuf {
    PathBuf::from("eds-cloud-data/store")
}
fn default_region() -> String {
    "us-east-1".into()
}
fn default_true() -> bool {
    true
}
fn default_retention_days() -> u32 {
    3650
}
fn default_batch_bytes() -> usize {
    8 << 20
}
fn default_chunk_bytes() -> usize {
    4 << 20
}
fn default_blob_bytes() -> u64 {
    1 << 30
}
fn default_hold_ms() -> u64 {
    10_000
}
fn default_status() -> String {
    "active".into()
}
fn default_retry_secs() -> u64 {
    2
}
fn default_mqtt_port() -> u16 {
    1883
}
fn default_client_id() -> String {
    // Unique per process even where every replica runs as pid 1 (containers).
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("eds-cloud-{}-{nanos:08x}", std::process::id())
}

impl Config {
    /// Reads and parses a config file; errors name the file and the offending key.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// Parses config text.
    pub fn parse(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_deployment_parses_with_tls_and_access() {
        let c = Config::parse(include_str!("../../infra/eds-cloud.example.toml")).unwrap();
        let tls = c.tls.expect("[tls]");
        assert!(tls.client_ca.is_some() && tls.validate().is_ok());
        assert!(c.access.is_some());
        assert!(!c.allow_plain_http);
        assert_eq!(c.devices[0].client_cert_sha256.len(), 1);
        let mqtt = c.flags.mqtt.expect("[flags.mqtt]");
        assert!(mqtt.tls_ca.is_some() && mqtt.password_file.is_some());
    }

    #[test]
    fn minimal_config_uses_local_store_and_unknown_keys_are_refused() {
        let c = Config::parse("[[devices]]\nid = \"d\"\nkeys = []\n").unwrap();
        assert!(matches!(c.store, StoreConfig::Local { .. }));
        assert!(c.flags.mqtt.is_none());
        assert_eq!(c.limits.out_of_order_hold_ms, 10_000);
        let c = Config::parse("[limits]\nout_of_order_hold_ms = 0\n").unwrap();
        assert_eq!(c.limits.out_of_order_hold_ms, 0);
        let e = Config::parse("lisen = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("lisen"), "{e}");
        let c = Config::parse(
            "[store]\nkind = \"s3\"\nbucket = \"b\"\nendpoint = \"http://127.0.0.1:5000\"\n",
        )
        .unwrap();
        assert!(matches!(
            c.store,
            StoreConfig::S3(S3Config {
                retention_days: 3650,
                ..
            })
        ));
    }
}
