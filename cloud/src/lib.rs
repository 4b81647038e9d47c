//! EdgeSentry cloud ingest (`eds-cloud`): re-verifies every record, stores it WORM, fans flags
//! out, countersigns checkpoints. Map (docs/ARCHITECTURE.md has the invariants):
//!
//! - [`config`]: the TOML configuration.
//! - [`registry`]: device id → keys (active / revoked).
//! - [`gate`]: the verification gate and batch ingest (the heart).
//! - [`blobs`]: resumable, reference-checked blob uploads.
//! - [`frames`]: the uplink frames: signed VDES flag frames, unauthenticated AIS beacons.
//! - [`receipts`]: checkpoint countersigning (receipts) and inclusion proofs.
//! - [`export`]: record ranges and evidence bundles.
//! - [`api`]: the axum router ([`ack`]: its compact binary acknowledgements); [`server`]:
//!   wiring and `serve`; [`listen`]: the accept loop and its connection limits, [`tls`]: HTTPS,
//!   certificate reload and client identities; [`conn`]: the connection's peer and error
//!   envelope; [`access`]: scoped read tokens; [`rate`]: abuse limits.
//! - [`layout`]: object key layout; [`store`]: S3 Object Lock and local WORM backends.
//! - [`flags`]: durable outbox, MQTT and SQS sinks; [`metrics`]: Prometheus text.
//! - [`bench`]: `eds-cloud bench ingest`.
#![forbid(unsafe_code)]

pub mod access;
pub mod ack;
pub mod api;
pub mod aws_http;
pub mod bench;
pub mod blobs;
pub mod config;
pub mod conn;
pub mod export;
pub mod flags;
pub mod frames;
pub mod gate;
pub mod layout;
pub mod listen;
pub mod metrics;
pub mod rate;
pub mod receipts;
pub mod registry;
pub mod server;
pub mod store;
pub mod tls;
