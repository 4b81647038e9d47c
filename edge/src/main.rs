//! `eds`: the EdgeSentry edge agent's command line.
//!
//! Exit codes: 0 success; 1 verification failed (`eds ledger verify` found an invalid chain or
//! an inconsistent store); 2 usage error, I/O error or anything else that stopped the command
//! from running. Errors are printed to stderr with their full cause chain.

mod cli;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("eds: error: {e:#}");
            ExitCode::from(cli::EXIT_ERROR)
        }
    }
}
