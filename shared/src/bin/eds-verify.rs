//! `eds-verify`: the regulator's offline verifier of an EdgeSentry evidence bundle.
//!
//! ```text
//! eds-verify BUNDLE [--pubkey HEX]... [--trusted-keys FILE] [--checkpoint FILE]...
//!            [--witness-key [NAME=]HEX]... [--json]
//! ```
//!
//! Exit status: 0 valid, 1 invalid (first failure: record, sequence, reason code), 2 could not
//! run. Trust comes only from the keys given here, never from the bundle. Depends only on
//! `eds-proto` and `eds-shared`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use eds_shared::bundle::{verify_bundle_with, LaterCheckpoint, VerifyOptions};
use eds_shared::keys::{parse_public_key, KeyStatus, TrustedKeys};
use eds_shared::note_sig::NoteVerifier;

/// Key name of a `--witness-key` given without one (the cloud's default `cloud_name`).
const DEFAULT_WITNESS_NAME: &str = "edgesentry/cloud";

/// `println!` that ignores a closed stdout (`eds-verify bundle | head -1`) instead of
/// panicking: the exit status stays the verdict.
macro_rules! println {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// Verify an EdgeSentry evidence bundle offline.
#[derive(Debug, Parser)]
#[command(name = "eds-verify", version)]
struct Args {
    /// The bundle folder (as written by `eds ledger export`).
    bundle: PathBuf,
    /// A trusted device public key, 64 hex digits (repeatable).
    #[arg(long = "pubkey", value_name = "HEX")]
    pubkeys: Vec<String>,
    /// A trusted-keys file: one `<hex> [active|revoked]` per line, `#` comments.
    #[arg(long, value_name = "FILE")]
    trusted_keys: Option<PathBuf>,
    /// A later signed checkpoint of the device, or the cloud's receipt (the note, or the JSON
    /// answer of POST /v1/devices/{device}/checkpoints), obtained outside the bundle: the
    /// bundle must hold every record it covers, with the same history (repeatable).
    #[arg(long = "checkpoint", value_name = "FILE")]
    checkpoints: Vec<PathBuf>,
    /// A witness (cloud) key, `[NAME=]HEX` (name defaults to `edgesentry/cloud`): every
    /// --checkpoint must also carry a valid signature by one of these (repeatable).
    #[arg(long = "witness-key", value_name = "[NAME=]HEX")]
    witness_keys: Vec<String>,
    /// Print the verdict as one JSON object.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    let args = match Args::try_parse() {
        Ok(a) => a,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    match run(&args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            if args.json {
                println!(
                    "{}",
                    serde_json::json!({"valid": null, "error": format!("{e:#}")})
                );
            }
            eprintln!("eds-verify: could not run: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn witness(spec: &str) -> anyhow::Result<NoteVerifier> {
    let (name, hex) = match spec.rsplit_once('=') {
        Some((name, hex)) => (name, hex),
        None => (DEFAULT_WITNESS_NAME, spec),
    };
    let key = parse_public_key(hex)?;
    Ok(NoteVerifier::new(name, key)?)
}

fn run(args: &Args) -> anyhow::Result<bool> {
    let mut trust = TrustedKeys::new();
    for k in &args.pubkeys {
        trust.insert(
            parse_public_key(k).with_context(|| format!("--pubkey {k}"))?,
            KeyStatus::Active,
        );
    }
    if let Some(path) = &args.trusted_keys {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        for (id, (key, status)) in TrustedKeys::parse(&text, &path.display().to_string())?.iter() {
            let _ = id;
            trust.insert(*key, *status);
        }
    }
    let mut opts = VerifyOptions::default();
    for w in &args.witness_keys {
        opts.witnesses
            .push(witness(w).with_context(|| format!("--witness-key {w}"))?);
    }
    for path in &args.checkpoints {
        opts.later_checkpoints.push(LaterCheckpoint::read(path)?);
    }
    let report = verify_bundle_with(&args.bundle, &trust, &opts)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else if report.valid {
        let later = if report.later_checkpoint_sizes.is_empty() {
            String::new()
        } else {
            format!(
                ", consistent with the later checkpoint(s) of size {:?}",
                report.later_checkpoint_sizes
            )
        };
        println!(
            "valid: {} records from device {}, head sequence {} hash {}, merkle root {}, checkpoint size {}{later}",
            report.records_verified,
            report.device_id.as_deref().unwrap_or("?"),
            report.head_sequence.unwrap_or(0),
            report.head_hash.as_deref().unwrap_or(""),
            report.merkle_root.as_deref().unwrap_or(""),
            report.checkpoint_size.unwrap_or(0),
        );
    } else if let Some(f) = &report.failure {
        let at = match (f.index, f.sequence) {
            (Some(i), Some(s)) => format!(" at record #{i} (sequence {s})"),
            (Some(i), None) => format!(" at record #{i}"),
            _ => String::new(),
        };
        println!("invalid{at}: {}: {}", f.code, f.message);
    }
    Ok(report.valid)
}
