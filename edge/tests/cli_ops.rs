//! `eds` as an operator meets it: output into a closed pipe (`eds ledger head | head -1`) and
//! two processes on one ledger.

use std::path::Path;
use std::process::{Command, Output, Stdio};

fn eds(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_eds"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("run eds")
}

/// A ledger `db` in `d` with three records, signed with key `k`.
fn ledger(d: &Path) {
    assert!(eds(&["keygen", "--out", "k"], d).status.success());
    let o = eds(
        &[
            "ledger",
            "stress",
            "--db",
            "db",
            "--key",
            "k",
            "--device-id",
            "dev-p",
            "--max-records",
            "3",
        ],
        d,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn output_into_a_closed_pipe_exits_quietly_with_the_commands_own_status() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ledger(d);
    for (args, code) in [
        (&["ledger", "head", "--db", "db"][..], 0),
        (&["ledger", "show", "--db", "db", "--seq", "1"][..], 0),
        (&["ledger", "verify", "--db", "db"][..], 0),
        (&["keygen", "--out", "k2"][..], 0),
        (
            &[
                "ledger",
                "stress",
                "--db",
                "db",
                "--key",
                "k",
                "--device-id",
                "dev-p",
                "--max-records",
                "50",
            ][..],
            0,
        ),
    ] {
        // A pipe whose reader is gone before eds writes a byte: every write is EPIPE.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = Command::new(env!("CARGO_BIN_EXE_eds"))
            .args(args)
            .current_dir(d)
            .stdout(writer)
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(stderr.trim().is_empty(), "{args:?}: quiet, got {stderr:?}");
        assert_eq!(o.status.code(), Some(code), "{args:?}: {stderr}");
    }
    // The ledger is whole (stress stopped cleanly when nobody read its acks).
    let o = eds(&["ledger", "verify", "--db", "db"], d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn a_second_process_on_an_open_ledger_names_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ledger(d);
    // This test process holds the ledger open, as a running `eds sync --watch` would.
    let held = eds_edge::ledger::Ledger::open(d.join("db")).unwrap();
    let o = eds(&["ledger", "head", "--db", "db"], d);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("is in use by another process")
            && stderr.contains(&format!("pid {}", std::process::id())),
        "{stderr}"
    );
    assert!(!stderr.contains("could not acquire lock"), "{stderr}");
    drop(held);
    // Once it is released, the next command runs.
    let o = eds(&["ledger", "head", "--db", "db"], d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn in_use_error_without_a_pid_file_says_another_eds_process() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ledger(d);
    let held = eds_edge::ledger::Ledger::open(d.join("db")).unwrap();
    std::fs::remove_file(d.join("db").join(eds_edge::ledger::PID_FILE)).unwrap();
    let o = eds(&["ledger", "head", "--db", "db"], d);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("(another eds process)"), "{stderr}");
    drop(held);
}
