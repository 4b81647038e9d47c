//! `eds-cloud`: the EdgeSentry ingest service.
//!
//! ```text
//! eds-cloud serve --config FILE
//! ```
//!
//! Exit status: 0 after a clean shutdown, 2 when it cannot start (bad config, store or key).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "eds-cloud", version, about = "EdgeSentry cloud ingest service")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the ingest API.
    Serve {
        /// TOML configuration (docs/api.md § Configuration).
        #[arg(long)]
        config: PathBuf,
        /// Override the listen address of the config (e.g. 127.0.0.1:0 for any free port).
        #[arg(long)]
        listen: Option<std::net::SocketAddr>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let rt = match tokio::runtime::Runtime::new() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("eds-cloud: cannot start the runtime: {e}");
            return ExitCode::from(2);
        }
    };
    let result = rt.block_on(async {
        match cli.command {
            Command::Serve { config, listen } => {
                let mut c = eds_cloud::config::Config::load(&config)?;
                if let Some(l) = listen {
                    c.listen = l;
                }
                eds_cloud::server::serve(c).await
            }
        }
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("eds-cloud: {e:#}");
            ExitCode::from(2)
        }
    }
}
