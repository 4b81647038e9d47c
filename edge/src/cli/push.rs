//! `eds push`: upload the ledger to the cloud ingest (records, blobs, checkpoint) and keep the
//! cloud's receipt. Resumable and idempotent: run it again after any failure.
//!
//! Exit codes: 0 pushed; 1 the cloud refused (a 4xx answer, e.g. `unknown_device`,
//! `equivocation`); 2 could not run (no answer, 5xx after retries, a local problem).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;
use eds_edge::ledger::Ledger;
use eds_edge::push::client::{Client, ClientOptions};
use eds_edge::push::{self, Progress, PushError, PushOptions, PushSummary};
use serde_json::json;

use super::{EXIT_ERROR, EXIT_INVALID};

#[derive(Debug, Args)]
pub struct PushArgs {
    /// Ledger directory.
    #[arg(long)]
    db: PathBuf,
    /// Base URL of the ingest service, e.g. http://127.0.0.1:8080.
    #[arg(long)]
    url: String,
    /// Records per batch.
    #[arg(long, default_value_t = push::DEFAULT_BATCH_RECORDS as u32, value_parser = clap::value_parser!(u32).range(1..))]
    batch_records: u32,
    /// Bytes per blob chunk.
    #[arg(long, default_value_t = push::DEFAULT_CHUNK_BYTES as u64, value_parser = clap::value_parser!(u64).range(1..))]
    chunk_bytes: u64,
    /// The cloud's public key (hex; repeatable): a receipt countersigned by any other key is
    /// refused and not stored.
    #[arg(long = "cloud-pubkey")]
    cloud_pubkeys: Vec<String>,
    /// A file holding a bearer token for the ingest's read routes (its scoped access).
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: TlsArgs,
    /// Print one JSON object (the summary, or the error) instead of progress lines.
    #[arg(long)]
    json: bool,
}

/// TLS to the ingest: `--ca-file`, `--client-cert`, `--client-key` (of `eds push` and
/// `eds sync`).
#[derive(Debug, Default, clap::Args)]
pub struct TlsArgs {
    /// PEM file of the CA certificate(s) to trust for an https:// URL instead of the public
    /// web roots (the ingest's own CA).
    #[arg(long)]
    pub ca_file: Option<PathBuf>,
    /// PEM file of the device's client certificate (mutual TLS; needs --client-key).
    #[arg(long, requires = "client_key")]
    pub client_cert: Option<PathBuf>,
    /// PEM file of the client certificate's private key.
    #[arg(long, requires = "client_cert")]
    pub client_key: Option<PathBuf>,
}

impl TlsArgs {
    /// The settings these flags give.
    pub fn settings(&self) -> eds_shared::tls::ClientTls {
        eds_shared::tls::ClientTls {
            ca_file: self.ca_file.clone(),
            client_cert: self.client_cert.clone(),
            client_key: self.client_key.clone(),
        }
    }
}

pub fn run(a: PushArgs) -> Result<ExitCode> {
    let bearer = match &a.token_file {
        Some(p) => Some(
            eds_edge::push::client::read_token_file(p)
                .map_err(|e| anyhow::anyhow!("--token-file {e}"))?,
        ),
        None => None,
    };
    let tls = eds_edge::push::client::tls_config(&a.tls.settings())
        .map_err(|e| anyhow::anyhow!("TLS (--ca-file, --client-cert, --client-key): {e}"))?;
    let client = Client::new(
        &a.url,
        ClientOptions {
            bearer,
            tls,
            ..ClientOptions::default()
        },
    )?;
    let ledger = Ledger::open_existing(&a.db)?;
    if ledger.is_empty()? {
        if a.json {
            outln!(
                "{}",
                json!({"ok": true, "ledger_records": 0, "nothing_to_push": true})
            );
        } else {
            outln!("nothing to push: the ledger is empty");
        }
        return Ok(ExitCode::SUCCESS);
    }
    let options = PushOptions {
        batch_records: a.batch_records as usize,
        chunk_bytes: usize::try_from(a.chunk_bytes).unwrap_or(usize::MAX),
        trusted_cloud_keys: parse_cloud_keys(&a.cloud_pubkeys)?,
    };
    let mut summary = PushSummary::default();
    let human = !a.json;
    let mut report = |p: &Progress| {
        if human {
            print_progress(p);
        }
    };
    let result = push::push(&ledger, &client, &options, &mut summary, &mut report);
    match result {
        Ok(()) => {
            if a.json {
                let mut v = serde_json::to_value(&summary)?;
                v["ok"] = true.into();
                outln!("{v}");
            } else {
                print_totals(&summary);
            }
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => Ok(ExitCode::from(fail(&e, &summary, a.json)?)),
    }
}

fn print_progress(p: &Progress) {
    match p {
        Progress::Start {
            cloud_records,
            start,
            ledger_records,
        } => {
            let cloud = cloud_records.map_or("no records".to_owned(), |n| format!("{n} records"));
            outln!(
                "cloud holds {cloud}; ledger holds {ledger_records}; sending from sequence {start}"
            );
        }
        Progress::Batch {
            first,
            records,
            stored,
            duplicates,
        } => outln!(
            "records {first}..{}: {stored} stored, {duplicates} duplicate",
            first + records
        ),
        Progress::Blob { hash, length, sent } => {
            if *sent == 0 {
                outln!("blob {}: {length} bytes, already stored", hex::encode(hash));
            } else {
                outln!(
                    "blob {}: {length} bytes, sent {sent} bytes",
                    hex::encode(hash)
                );
            }
        }
        Progress::Receipt(r) => outln!(
            "receipt: tree size {}, {} bytes, countersigned by {}",
            r.size,
            r.bytes,
            r.cloud_name
        ),
        _ => {}
    }
}

fn print_totals(s: &PushSummary) {
    outln!(
        "pushed {}: {} records sent ({} stored, {} duplicate) in {} batches; {} blobs checked, {} uploaded, {} blob bytes sent",
        s.device_id,
        s.records_sent,
        s.records_stored,
        s.records_duplicate,
        s.batches,
        s.blobs_checked,
        s.blobs_uploaded,
        s.blob_bytes_sent
    );
}

/// Reports a failed push; returns the exit code.
fn fail(e: &PushError, summary: &PushSummary, as_json: bool) -> Result<u8> {
    let refusal = e.refusal();
    let code = if refusal.is_some() {
        EXIT_INVALID
    } else {
        EXIT_ERROR
    };
    if as_json {
        let mut err = json!({"code": e.code(), "message": e.to_string()});
        if let Some(r) = refusal {
            err["status"] = r.status.into();
            if let Some(i) = r.index {
                err["index"] = i.into();
            }
            if let Some(s) = r.sequence {
                err["sequence"] = s.into();
            }
        }
        let mut v = serde_json::to_value(summary)?;
        v["ok"] = false.into();
        v["error"] = err;
        outln!("{v}");
    }
    let what = if refusal.is_some() {
        "refused"
    } else {
        "could not push"
    };
    eprintln!("eds push: {what} [{}]: {e}", e.code());
    if summary.records_sent > 0 || summary.blob_bytes_sent > 0 {
        eprintln!(
            "eds push: before that: {} records sent ({} stored, {} duplicate), {} blob bytes sent; run it again to resume",
            summary.records_sent,
            summary.records_stored,
            summary.records_duplicate,
            summary.blob_bytes_sent
        );
    }
    Ok(code)
}

/// Parses `--cloud-pubkey` values.
pub fn parse_cloud_keys(hex_keys: &[String]) -> Result<Vec<ed25519_dalek::VerifyingKey>> {
    hex_keys
        .iter()
        .map(|k| {
            eds_shared::keys::parse_public_key(k)
                .map_err(|e| anyhow::anyhow!("--cloud-pubkey {k:?}: {e}"))
        })
        .collect()
}
