//! The compact uplink frames, for links too narrow for whole records (docs/formats.md §12):
//!
//! - [`FlagFrame`] (VDES): one structural-change flag, Ed25519-signed by the device key, at
//!   most [`MAX_FLAG_FRAME_BYTES`] bytes. It names the full flag record by its hash; the record
//!   follows later over a wider link.
//! - [`Beacon`] (AIS message 8): [`BEACON_LEN`] bytes, **unsigned** (a 64-byte signature does
//!   not fit a 3-slot message next to any content). It names a record by the low 32 bits of
//!   its sequence and the first 8 bytes of its hash; the signed record authenticates it later.
//!
//! Both are pure byte formats like the record: canonical encodings and bounded, total decoders
//! with the codes `truncated`, `trailing_bytes` and `malformed` of [`crate::DecodeError`].
//! Hashing (the device tag) and signatures live in `eds-shared::frames`.
//!
//! Do not add fields, reorder them or change a limit without bumping the frame's version.

mod beacon;
mod flag;

pub use beacon::{
    Beacon, BeaconAlert, DeviceTag, BEACON_LEN, BEACON_TYPE_VERSION, DEVICE_TAG_CONTEXT,
    DEVICE_TAG_LEN, HEAD_HASH_PREFIX_LEN, MAX_BEACON_DEVIATION_MM, UNKNOWN_BEACON_DEVIATION,
};
pub use flag::{
    FlagFrame, FrameLocation, FLAG_FRAME_MAGIC, FLAG_FRAME_SIGNING_CONTEXT, FLAG_FRAME_VERSION,
    MAX_CLASS_LEN, MAX_FLAG_FRAME_BYTES, MAX_LAT_E7, MAX_LON_E7, MIN_FLAG_FRAME_BYTES,
    UNKNOWN_ALTITUDE, UNKNOWN_DEVIATION,
};
