//! EdgeSentry crypto and verification, used alike by the edge agent, the cloud ingest and the
//! regulator's verifier (`eds-verify`, in `src/bin/`).
//!
//! - [`keys`]: Ed25519 key files, key ids, trusted-key sets.
//! - [`sign`]: signing records and computing record / blob hashes.
//! - [`chain`]: chain verification with one error kind per failure.
//! - [`merkle`]: the RFC 6962 Merkle tree over record hashes, inclusion and consistency proofs.
//! - [`note_sig`]: C2SP signed notes and tlog checkpoints.
//! - [`bundle`]: the evidence bundle directory (write and verify).
//! - [`frames`]: the uplink frames: device tags, signed flag frames, beacons from records.
#![forbid(unsafe_code)]

pub mod bundle;
pub mod chain;
pub mod eddsa;
pub mod frames;
pub mod keys;
pub mod merkle;
pub mod note_sig;
pub mod sign;
pub mod tls;

pub use eds_proto as proto;
