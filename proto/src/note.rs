//! Signed notes (C2SP signed-note). Owned by the merkle/note work.
