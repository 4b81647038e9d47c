//! EdgeSentry edge agent: the signed, hash-chained inspection ledger on sled, and (in the `eds`
//! binary) the command line over it.
//!
//! - [`ledger`]: the local store. Records are acknowledged only once durable; a torn tail is
//!   detected on open; the whole chain can be re-verified or exported as an evidence bundle.
//! - [`push`]: uploading the ledger to the cloud ingest (`eds push`) and its HTTP client.
#![forbid(unsafe_code)]

pub mod ledger;
pub mod mission;
pub mod push;
pub mod uplink;
