//! EdgeSentry formats: the signed ledger record, record streams, signed notes and checkpoints,
//! and the compact uplink frames (VDES flag frame, AIS beacon).
//!
//! This crate defines bytes and nothing else: canonical, deterministic encodings and bounded,
//! total decoders (every length is checked before it is used, trailing bytes are rejected, no
//! input makes a decoder panic). It does no I/O and no cryptography; hashing and signatures live
//! in `eds-shared`. The byte-exact specification is `docs/formats.md`.
#![forbid(unsafe_code)]

pub mod checkpoint;
mod codec;
mod error;
pub mod frames;
pub mod note;
pub mod record;
pub mod stream;

pub use error::DecodeError;
pub use record::{
    BlobDescriptor, DeviceId, KeyId, KeyRotation, Record, RecordBody, RecordKind, ReferenceModel,
    HASH_LEN, KEY_ID_LEN, SIGNATURE_LEN,
};
