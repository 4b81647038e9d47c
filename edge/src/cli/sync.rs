//! `eds sync`: the link-aware uplink (edge/src/uplink), `eds sync status`, `eds sync
//! profiles`.
//!
//! Exit codes of `eds sync`: 0 synced (everything, or everything the current link carries —
//! the summary says what is held); 1 the cloud refused something retrying cannot fix
//! (`equivocation`, a verification failure); 2 could not run (ledger, config, gave up on a
//! link that stayed down).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use eds_edge::uplink::engine::{AckMode, Engine, LedgerAccess, SyncEvent, SyncOptions};
use eds_edge::uplink::link_state::LinkSource;
use eds_edge::uplink::profile::Profiles;
use eds_edge::uplink::status::SyncState;
use serde_json::json;

use super::{EXIT_ERROR, EXIT_INVALID};

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SyncArgs {
    #[command(subcommand)]
    command: Option<SyncCommand>,
    #[command(flatten)]
    run: SyncRunArgs,
}

#[derive(Debug, Subcommand)]
enum SyncCommand {
    /// What the last sync left: link, cloud head, pending bytes per class, last error (offline).
    Status {
        /// Ledger directory.
        #[arg(long)]
        db: PathBuf,
        /// Print the state as JSON.
        #[arg(long)]
        json: bool,
    },
    /// The link profiles (built in, with the overrides of `--profiles`).
    Profiles {
        /// TOML file overriding or adding profiles.
        #[arg(long)]
        profiles: Option<PathBuf>,
        /// Print them as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, Args)]
struct SyncRunArgs {
    /// A TOML file with any of `url`, `db`, `key`, `link` / `link_file` / `link_url`,
    /// `workers`, `batch_records` and `[profiles.NAME]` tables; flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Ledger directory.
    #[arg(long)]
    db: Option<PathBuf>,
    /// Base URL of the ingest service, e.g. http://127.0.0.1:8080.
    #[arg(long)]
    url: Option<String>,
    /// The link: a profile name (`ethernet`, `vdes-ter`, `ais`, …) or `down`.
    #[arg(long, conflicts_with_all = ["link_file", "link_url"])]
    link: Option<String>,
    /// A file naming the current link, re-read while running (the vessel's router writes it).
    #[arg(long, conflicts_with = "link_url")]
    link_file: Option<PathBuf>,
    /// An HTTP endpoint answering the current link, re-read while running.
    #[arg(long)]
    link_url: Option<String>,
    /// TOML file overriding or adding link profiles.
    #[arg(long)]
    profiles: Option<PathBuf>,
    /// The device's secret key file: signs compact flag frames sent ahead of the chain.
    #[arg(long)]
    key: Option<PathBuf>,
    /// A file holding a bearer token for the ingest's read routes (its scoped access).
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: super::push::TlsArgs,
    /// The cloud's public key (hex; repeatable): receipts countersigned by another key are
    /// refused and not stored.
    #[arg(long = "cloud-pubkey")]
    cloud_pubkeys: Vec<String>,
    /// Keep running: follow new records and link changes until interrupted.
    #[arg(long, conflicts_with = "once")]
    watch: bool,
    /// One pass, then exit (the default).
    #[arg(long)]
    once: bool,
    /// Requests in flight at least (default 2; more when the link's round trip needs them; one
    /// is kept for alerts).
    #[arg(long, value_parser = clap::value_parser!(u32).range(2..=64))]
    workers: Option<u32>,
    /// Records per batch at most (default 500; batches are also cut to the link).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    batch_records: Option<u32>,
    /// Without --watch: give up after the link was down (or nothing moved) this many seconds.
    #[arg(long, default_value_t = 600)]
    give_up_after_s: u64,
    /// Seconds between progress lines.
    #[arg(long, default_value_t = 1.0)]
    progress_s: f64,
    /// Print one JSON object at the end (the report, or the error) instead of progress lines.
    #[arg(long)]
    json: bool,
    /// How the cloud acknowledges record batches and chunks: `auto` (compact binary on links
    /// under 1 MB/s, JSON on faster ones), `json` (readable, for debugging) or `compact`.
    #[arg(long, value_enum)]
    acks: Option<Acks>,
}

/// `--acks` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
enum Acks {
    Auto,
    Json,
    Compact,
}

pub fn run(a: SyncArgs) -> Result<ExitCode> {
    match a.command {
        Some(SyncCommand::Status { db, json }) => status(&db, json),
        Some(SyncCommand::Profiles { profiles, json }) => list_profiles(profiles, json),
        None => sync(a.run),
    }
}

fn load_profiles(path: Option<&PathBuf>) -> Result<Profiles> {
    match path {
        None => Ok(Profiles::builtin()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading profiles {}", p.display()))?;
            Profiles::from_toml(&text).with_context(|| format!("profiles {}", p.display()))
        }
    }
}

/// `eds sync --config FILE`.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct SyncFile {
    pub(super) url: Option<String>,
    pub(super) db: Option<PathBuf>,
    pub(super) key: Option<PathBuf>,
    pub(super) link: Option<String>,
    pub(super) link_file: Option<PathBuf>,
    pub(super) link_url: Option<String>,
    pub(super) token_file: Option<PathBuf>,
    pub(super) ca_file: Option<PathBuf>,
    pub(super) client_cert: Option<PathBuf>,
    pub(super) client_key: Option<PathBuf>,
    workers: Option<u32>,
    batch_records: Option<u32>,
    acks: Option<Acks>,
    #[serde(default)]
    cloud_pubkeys: Vec<String>,
    #[serde(default)]
    profiles: std::collections::BTreeMap<String, toml::Table>,
}

fn sync(a: SyncRunArgs) -> Result<ExitCode> {
    let mut file: SyncFile = match &a.config {
        None => SyncFile::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading the sync config {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("sync config {}", p.display()))?
        }
    };
    let db =
        a.db.clone()
            .or(file.db.take())
            .context("--db (or `db` in --config) is required")?;
    // Flags override the file; a link given on the command line replaces the config's,
    // whichever form each uses.
    if let Some(u) = a.url.clone() {
        file.url = Some(u);
    }
    if (&a.link, &a.link_file, &a.link_url) != (&None, &None, &None) {
        (file.link, file.link_file, file.link_url) =
            (a.link.clone(), a.link_file.clone(), a.link_url.clone());
    }
    if a.key.is_some() {
        file.key = a.key.clone();
    }
    if a.token_file.is_some() {
        file.token_file = a.token_file.clone();
    }
    for (flag, value) in [
        (&a.tls.ca_file, &mut file.ca_file),
        (&a.tls.client_cert, &mut file.client_cert),
        (&a.tls.client_key, &mut file.client_key),
    ] {
        if flag.is_some() {
            value.clone_from(flag);
        }
    }
    file.cloud_pubkeys.extend(a.cloud_pubkeys.iter().cloned());
    file.workers = a.workers.or(file.workers);
    file.batch_records = a.batch_records.or(file.batch_records);
    file.acks = a.acks.or(file.acks);
    let what = a
        .config
        .as_ref()
        .map(|p| format!("the sync config {}", p.display()))
        .unwrap_or_else(|| "the command line".into());
    let mut options = sync_options(file, a.profiles.as_ref(), &what)?;
    options.watch = a.watch;
    options.give_up_after = Duration::from_secs(a.give_up_after_s);
    options.progress_every = Duration::from_secs_f64(a.progress_s.max(0.05));
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    options.stop = Some(stop);
    let engine = Engine::new(LedgerAccess::Path(db), options)?;
    let human = !a.json;
    let mut on_event = |e: &SyncEvent| {
        if human {
            print_event(e);
        }
    };
    match engine.run(&mut on_event) {
        Ok(report) => {
            if a.json {
                let mut v = serde_json::to_value(&report)?;
                v["ok"] = true.into();
                outln!("{v}");
            } else {
                let (sent, acked, failed) = report.totals();
                outln!(
                    "sync {}: cloud holds {} of {} records; {} bytes acknowledged, {} sent, {} lost in cut requests; {} retries",
                    if report.complete { "complete" } else { "done for this link" },
                    report.cloud_records,
                    report.ledger_records,
                    acked,
                    sent,
                    failed,
                    report.failures
                );
                if let Some(h) = &report.held {
                    outln!("held: {h}");
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            let code = if e.is_refusal() {
                EXIT_INVALID
            } else {
                EXIT_ERROR
            };
            if a.json {
                outln!(
                    "{}",
                    json!({"ok": false, "error": {"code": e.code(), "message": e.to_string()}})
                );
            }
            eprintln!("eds sync: [{}] {e}", e.code());
            Ok(ExitCode::from(code))
        }
    }
}

/// The uplink's options from an `eds sync --config` table (also `[sync]` of mission.toml);
/// `what` names where it came from in errors.
pub(super) fn sync_options(
    file: SyncFile,
    profiles: Option<&PathBuf>,
    what: &str,
) -> Result<SyncOptions> {
    let url = file
        .url
        .with_context(|| format!("{what}: `url` (--url) is required"))?;
    let link = match (file.link, file.link_file, file.link_url) {
        (Some(n), _, _) => LinkSource::Fixed(n),
        (_, Some(f), _) => LinkSource::File(f),
        (_, _, Some(u)) => LinkSource::Endpoint(u),
        _ => LinkSource::Fixed("ethernet".into()),
    };
    let mut options = SyncOptions::new(url, link);
    options.profiles = load_profiles(profiles)?;
    if !file.profiles.is_empty() {
        options
            .profiles
            .apply_tables(file.profiles)
            .with_context(|| format!("profiles in {what}"))?;
    }
    if let Some(k) = file.key.as_ref() {
        options.key = Some(eds_shared::keys::read_secret_key(k)?);
    }
    if let Some(t) = file.token_file.as_ref() {
        options.token = Some(
            eds_edge::push::client::read_token_file(t)
                .map_err(|e| anyhow::anyhow!("{what}: token_file {e}"))?,
        );
    }
    options.tls = eds_edge::push::client::tls_config(&eds_shared::tls::ClientTls {
        ca_file: file.ca_file,
        client_cert: file.client_cert,
        client_key: file.client_key,
    })
    .map_err(|e| anyhow::anyhow!("{what}: TLS (ca_file, client_cert, client_key): {e}"))?;
    options.trusted_cloud_keys = super::push::parse_cloud_keys(&file.cloud_pubkeys)?;
    options.workers = file.workers.unwrap_or(2).clamp(2, 64) as usize;
    options.max_batch_records = file.batch_records.unwrap_or(500).max(1) as usize;
    options.acks = match file.acks.unwrap_or(Acks::Auto) {
        Acks::Auto => AckMode::Auto,
        Acks::Json => AckMode::Json,
        Acks::Compact => AckMode::Compact,
    };
    Ok(options)
}

pub(super) fn print_event(e: &SyncEvent) {
    match e {
        SyncEvent::Link(r) => outln!("link: {}", r.describe()),
        SyncEvent::Start {
            cloud_records,
            ledger_records,
        } => outln!("cloud holds {cloud_records} records; ledger holds {ledger_records}"),
        SyncEvent::Progress(p) => outln!("{}", p.human()),
        SyncEvent::FlagFrame { sequence, status } => {
            outln!("flag frame of record {sequence}: {status}")
        }
        SyncEvent::Retry { what, error } => eprintln!("retrying {what}: {error}"),
        SyncEvent::Receipt(r) => outln!(
            "receipt: tree size {}, countersigned by {} ({})",
            r.size,
            r.cloud_name,
            r.cloud_public_key
        ),
        _ => {}
    }
}

fn status(db: &std::path::Path, as_json: bool) -> Result<ExitCode> {
    let state = SyncState::load(db).map_err(anyhow::Error::msg)?;
    if as_json {
        outln!("{}", serde_json::to_string_pretty(&state)?);
        return Ok(ExitCode::SUCCESS);
    }
    if state.updated_ms == 0 {
        outln!("never synced");
        return Ok(ExitCode::SUCCESS);
    }
    let age_s = eds_edge::uplink::status::now_ms().saturating_sub(state.updated_ms) / 1000;
    outln!(
        "device {} → {} (last update {age_s} s ago, link {})",
        state.device_id,
        state.url,
        state.link
    );
    outln!(
        "records: ledger {}, cloud {}, receipt covers {}",
        state.ledger_records,
        state.cloud_records,
        state.receipt_size
    );
    for (name, c) in &state.classes {
        outln!(
            "  {name:<15} {:>12} bytes acknowledged, {:>12} pending in {} item(s){}",
            c.acked_bytes,
            c.pending_bytes,
            c.pending_items,
            if c.carried || c.pending_bytes == 0 {
                String::new()
            } else {
                " — held: the link does not carry it".into()
            }
        );
    }
    for (day, links) in state.bytes_by_day.iter().rev().take(1) {
        for (link, n) in links {
            outln!("sent today ({day}) over {link}: {n} bytes");
        }
    }
    if let Some(w) = &state.waiting {
        outln!("waiting: {w}");
    }
    if let Some(e) = &state.last_error {
        outln!("last error: {e}");
    }
    outln!(
        "{}",
        if state.complete {
            "complete"
        } else {
            "not complete"
        }
    );
    Ok(ExitCode::SUCCESS)
}

fn list_profiles(path: Option<PathBuf>, as_json: bool) -> Result<ExitCode> {
    let profiles = load_profiles(path.as_ref())?;
    if as_json {
        let all: Vec<_> = profiles.iter().collect();
        outln!("{}", serde_json::to_string_pretty(&all)?);
        return Ok(ExitCode::SUCCESS);
    }
    outln!(
        "{:<18} {:>12} {:>6} {:>6} {:>8} {:>9} {:>9} {:>12} {:>8}  classes",
        "profile",
        "rate bps",
        "eff",
        "share",
        "lat ms",
        "chunk",
        "max msg",
        "budget/day",
        "$/MB"
    );
    for p in profiles.iter() {
        let classes: Vec<_> = p.classes.iter().map(|c| c.as_str()).collect();
        outln!(
            "{:<18} {:>12} {:>6.2} {:>6.3} {:>8} {:>9} {:>9} {:>12} {:>8.2}  {}{}",
            p.name,
            p.rate_bps,
            p.effective_factor,
            p.channel_share,
            p.latency_ms,
            p.chunk_bytes,
            p.max_message_bytes,
            p.daily_budget_bytes
                .map_or("—".to_owned(), |b| b.to_string()),
            p.cost_per_mb,
            classes.join(","),
            p.passes.as_ref().map_or(String::new(), |s| format!(
                " (passes: {} s every {} s)",
                s.duration_s, s.period_s
            ))
        );
    }
    Ok(ExitCode::SUCCESS)
}
