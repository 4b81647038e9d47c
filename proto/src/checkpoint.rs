//! Checkpoints (C2SP tlog-checkpoint). Owned by the merkle/note work.
