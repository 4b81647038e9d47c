//! Command-line definitions (clap derive) and dispatch.

/// `println!` that cannot panic on a closed stdout ([`out::line`]).
macro_rules! outln {
    () => {
        $crate::cli::out::line(format_args!(""))
    };
    ($($arg:tt)*) => {
        $crate::cli::out::line(format_args!($($arg)*))
    };
}

pub(crate) mod out;

mod bench;
mod bench_mission;
mod inspect;
mod json;
mod ledger;
mod mission;
mod mission_sim;
mod perception;
mod push;
mod sync;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

/// Exit code: verification failed.
pub const EXIT_INVALID: u8 = 1;
/// Exit code: usage error, I/O error, could not run.
pub const EXIT_ERROR: u8 = 2;

/// EdgeSentry edge agent.
///
/// Exit codes: 0 ok, 1 verification failed, 2 usage or I/O error.
#[derive(Debug, Parser)]
#[command(name = "eds", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate an Ed25519 device key (secret key file with mode 0600, public key in FILE.pub).
    Keygen {
        /// Secret key file to create (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// The local signed ledger.
    #[command(subcommand)]
    Ledger(ledger::LedgerCommand),
    /// Benchmarks (DESIGN §9 targets, measured against the peer in the same run).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Upload the ledger to the cloud ingest and store its receipt (exit 1 refused, 2 could not run).
    Push(push::PushArgs),
    /// Link-aware uplink: flags first, then records, reports, heatmaps, bulk, shaped to the
    /// link (exit 1 refused, 2 could not run). `eds sync status` prints the last state.
    Sync(sync::SyncArgs),
    /// Robot missions: `eds mission run --config mission.toml` (live sweeps → inspection →
    /// signed records → automatic flags), `eds mission simulate`, `eds mission synthetic`.
    #[command(subcommand)]
    Mission(mission::MissionCommand),
    /// Scan-vs-BIM inspection: `eds inspect scan --config FILE`, `eds inspect simulate`.
    #[command(subcommand)]
    Inspect(inspect::InspectCommand),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Keygen { out } => keygen(&out),
        Command::Ledger(cmd) => ledger::run(cmd),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Push(a) => push::run(a),
        Command::Sync(a) => sync::run(a),
        Command::Mission(cmd) => mission::run(cmd),
        Command::Inspect(cmd) => inspect::run(cmd),
    }
}

fn keygen(out: &std::path::Path) -> Result<ExitCode> {
    let key = eds_shared::keys::generate();
    eds_shared::keys::write_secret_key(out, &key)?;
    let vk = key.verifying_key();
    outln!("public_key {}", hex::encode(vk.as_bytes()));
    outln!("key_id {}", hex::encode(eds_shared::keys::key_id(&vk)));
    Ok(ExitCode::SUCCESS)
}
