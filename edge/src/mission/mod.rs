//! Robot missions.
//!
//! - [`run`]: the real mission (`eds mission run`): sweeps from a [`source`] (a directory the
//!   sensor driver renames sweep files into, or a framed stream on a local socket), each
//!   inspected against the design prepared once (registration, deviation, perception),
//!   recorded as a signed `sweep` record; anomalies over the flag rule ([`track`]) appended as
//!   `flag` records at once; the route merged ([`merge`]) into a signed mission report at the
//!   end. Crash-safe and resumable: everything is rebuilt from the ledger ([`resume`]).
//! - [`synthetic`]: a pseudo-random mission for volume (`eds mission synthetic`), used by the
//!   uplink tests and benchmark where thousands of records matter, not their content.

pub mod merge;
pub mod resume;
pub mod run;
pub mod source;
pub mod stream;
pub mod synthetic;
pub mod track;

pub use synthetic::{record, MissionSpec, MissionSummary};
