//! Standard output that a closed pipe cannot crash: `eds ledger head | head -1` must not
//! panic when `head` exits after its first line (`println!` panics on `EPIPE`; the SIGPIPE
//! default that C tools rely on is not set by Rust programs).
//!
//! [`line`] (through the `outln!` macro) writes one line; the first failed write marks stdout
//! closed and every later write is skipped, so the command runs to its end and exits with its
//! own code: a verification that fails still exits 1 when nobody reads its output. A broken
//! pipe is silent; any other write error is reported once on stderr.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

static CLOSED: AtomicBool = AtomicBool::new(false);

/// Whether a write to stdout has failed (the reader is gone).
pub fn closed() -> bool {
    CLOSED.load(Ordering::Relaxed)
}

fn failed(e: &std::io::Error) {
    if !CLOSED.swap(true, Ordering::Relaxed) && e.kind() != std::io::ErrorKind::BrokenPipe {
        eprintln!("eds: cannot write to stdout: {e}");
    }
}

/// Writes `args` and a newline to stdout, unless stdout is closed.
pub fn line(args: std::fmt::Arguments<'_>) {
    if closed() {
        return;
    }
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|()| out.write_all(b"\n")) {
        failed(&e);
    }
}

/// Writes `bytes` to `out` (a locked stdout) and flushes; `false` once stdout is closed.
pub fn write_all(out: &mut impl Write, bytes: &[u8]) -> bool {
    if closed() {
        return false;
    }
    match out.write_all(bytes).and_then(|()| out.flush()) {
        Ok(()) => true,
        Err(e) => {
            failed(&e);
            false
        }
    }
}
