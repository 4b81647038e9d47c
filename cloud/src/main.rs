//! `eds-cloud`: the EdgeSentry ingest service.
//!
//! ```text
//! eds-cloud serve --config FILE
//! ```
//!
//! Exit status: 0 after a clean shutdown, 2 when it cannot start (bad config, store or key).

/// `println!` that ignores a closed stdout (`eds-cloud bench ingest | head -1`) instead of
/// panicking.
macro_rules! println {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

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
    /// Benchmarks (results in docs/benchmarks.md).
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Make a bearer token for read access: prints the token once (give it to its holder)
    /// and, on stderr, the `[[tokens]]` entry for the access file (its SHA-256 only).
    Token {
        /// Who holds it (shown in logs and refusals).
        #[arg(long)]
        name: String,
        /// `device:<id>:read`, `fleet:<name>:read` or `admin`; repeatable.
        #[arg(long = "scope", required = true)]
        scopes: Vec<String>,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Records/s accepted end to end over HTTP, beside the raw write rate of the same store.
    Ingest {
        /// Records to ingest.
        #[arg(long, default_value_t = 5000)]
        records: usize,
        /// Records per batch.
        #[arg(long, default_value_t = 500)]
        batch: usize,
        /// Bytes of a blob attached to every record (0 = none).
        #[arg(long, default_value_t = 0)]
        blob_bytes: usize,
        /// S3 endpoint (moto, MinIO) to use instead of a local WORM directory.
        #[arg(long)]
        s3_endpoint: Option<String>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colours on a terminal only: a log file keeps plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    if let Command::Token { name, scopes } = &cli.command {
        return match eds_cloud::access::new_token(name, scopes) {
            Ok((token, entry)) => {
                println!("{token}");
                eprintln!("# add to the access file ([access] file):\n{entry}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("eds-cloud token: {e}");
                ExitCode::from(2)
            }
        };
    }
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
            Command::Token { .. } => unreachable!("handled above"),
            Command::Bench {
                what:
                    BenchCommand::Ingest {
                        records,
                        batch,
                        blob_bytes,
                        s3_endpoint,
                        json,
                    },
            } => {
                let tmp = tempfile::tempdir()?;
                let store = match &s3_endpoint {
                    Some(e) => {
                        // A local S3 server takes any credentials; never fall through to the
                        // instance-metadata lookup of the default chain.
                        for (k, v) in [("AWS_ACCESS_KEY_ID", "bench"), ("AWS_SECRET_ACCESS_KEY", "bench")] {
                            if std::env::var_os(k).is_none() {
                                std::env::set_var(k, v);
                            }
                        }
                        eds_cloud::config::StoreConfig::S3(eds_cloud::bench::s3_bench_config(e))
                    }
                    None => eds_cloud::config::StoreConfig::Local {
                        dir: tmp.path().join("store"),
                    },
                };
                let r = eds_cloud::bench::run(&eds_cloud::bench::IngestBench {
                    records,
                    batch: batch.max(1),
                    blob_bytes,
                    store,
                })
                .await?;
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    println!(
                        "ingest {} store, {} records, {} B blob each: {:.0} records/s end to end; raw store writes {:.0} records/s; ratio {:.2}",
                        r.store, r.records, r.blob_bytes, r.ingest_records_per_s, r.raw_store_records_per_s, r.ratio
                    );
                }
                Ok(())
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
