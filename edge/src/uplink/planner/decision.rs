//! The planner's answers: decisions, why nothing can go, and the outcomes of reports.

use std::fmt;
use std::time::Duration;

use super::{Class, ItemId};

/// What to do next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    /// Send bytes `offset..offset + len` of item `id` now. The planner counts them as in
    /// flight (and against the budget) until [`ack`](super::Planner::ack), [`fail`](super::Planner::fail) or
    /// [`requeue`](super::Planner::requeue).
    Send {
        /// The item.
        id: ItemId,
        /// Its class.
        class: Class,
        /// First byte.
        offset: u64,
        /// Bytes (at least 1).
        len: u64,
    },
    /// Nothing may go before this much time has passed (the shaper, or a retry backoff); ask
    /// again then, or sooner if something changes.
    Wait(Duration),
    /// Every item is complete.
    Idle,
    /// Work is left but none can go until something changes; the reason says what.
    Blocked {
        /// Why.
        reason: BlockReason,
    },
}

/// Why nothing can be sent. When several hold, the first of this list is reported.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum BlockReason {
    /// Everything that could go is in flight (or the in-flight window is full): waiting for
    /// acknowledgements.
    AwaitingAcks {
        /// Bytes in flight.
        in_flight_bytes: u64,
    },
    /// The link's daily budget is spent; only alerts go until 00:00 UTC.
    BudgetExhausted {
        /// The link's daily budget.
        budget_bytes: u64,
        /// Time until the budget resets.
        resets_in: Duration,
    },
    /// What is left is of classes this link does not carry.
    ClassNotCarried {
        /// Those classes, in priority order.
        classes: Vec<Class>,
    },
    /// Alerts larger than the link's largest message.
    TooLarge {
        /// The items.
        ids: Vec<ItemId>,
        /// The link's largest message.
        max_message_bytes: usize,
    },
    /// Items whose retries the policy gave up on (a link change or an acknowledgement revives
    /// them; [`remove`](super::Planner::remove) drops them).
    GaveUp {
        /// The items.
        ids: Vec<ItemId>,
    },
    /// Items waiting for their `after` item, which cannot go either.
    Dependency {
        /// The waiting items.
        ids: Vec<ItemId>,
    },
}

impl fmt::Display for BlockReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BlockReason::AwaitingAcks { in_flight_bytes } => {
                write!(f, "waiting for acknowledgements of {in_flight_bytes} bytes")
            }
            BlockReason::BudgetExhausted {
                budget_bytes,
                resets_in,
            } => write!(
                f,
                "daily budget of {budget_bytes} bytes spent; resets in {} s",
                resets_in.as_secs()
            ),
            BlockReason::ClassNotCarried { classes } => {
                let names: Vec<_> = classes.iter().map(|c| c.as_str()).collect();
                write!(f, "the link does not carry {}", names.join(", "))
            }
            BlockReason::TooLarge {
                ids,
                max_message_bytes,
            } => write!(
                f,
                "{} alert(s) larger than the link's {max_message_bytes}-byte messages",
                ids.len()
            ),
            BlockReason::GaveUp { ids } => write!(f, "gave up retrying {} item(s)", ids.len()),
            BlockReason::Dependency { ids } => {
                write!(f, "{} item(s) waiting for their record batch", ids.len())
            }
        }
    }
}

/// What an acknowledgement changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AckOutcome {
    /// Bytes acknowledged for the first time.
    pub new_bytes: u64,
    /// Whether the item is now complete.
    pub complete: bool,
}

/// What a failure led to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailOutcome {
    /// The item is held for this long, then retried.
    Retry {
        /// The backoff.
        after: Duration,
    },
    /// The retry policy gave up on the item.
    GaveUp,
    /// The item was complete already; nothing changed.
    AlreadyComplete,
}

/// A call the planner refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum PlannerError {
    /// No item of that id.
    #[error("no uplink item {0}")]
    UnknownItem(ItemId),
    /// An item of that id is already planned.
    #[error("uplink item {0} is already planned")]
    DuplicateItem(ItemId),
    /// An item of no bytes.
    #[error("uplink item {0} has no bytes")]
    EmptyItem(ItemId),
    /// A range outside the item.
    #[error("range {offset}+{len} is outside uplink item {id} ({total_bytes} bytes)")]
    OutOfRange {
        /// The item.
        id: ItemId,
        /// Range start.
        offset: u64,
        /// Range length.
        len: u64,
        /// The item's length.
        total_bytes: u64,
    },
}

impl PlannerError {
    /// A stable code: `unknown_item`, `duplicate_item`, `empty_item` or `out_of_range`.
    pub fn code(&self) -> &'static str {
        match self {
            PlannerError::UnknownItem(_) => "unknown_item",
            PlannerError::DuplicateItem(_) => "duplicate_item",
            PlannerError::EmptyItem(_) => "empty_item",
            PlannerError::OutOfRange { .. } => "out_of_range",
        }
    }
}
