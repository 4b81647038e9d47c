//! Wiring: builds the store, registry, cloud key, outbox and gate from a [`Config`] and serves
//! the API until shutdown.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use ed25519_dalek::SigningKey;

use crate::api::{app, AppState};
use crate::config::{Config, StoreConfig};
use crate::flags::{check_sinks, sinks_from_config, Outbox};
use crate::gate::Gate;
use crate::metrics::Metrics;
use crate::registry::Registry;
use crate::store::{local::LocalStore, s3::S3Store, ObjectStore};

/// Everything a running service holds.
#[derive(Debug)]
pub struct Service {
    /// The router's state.
    pub state: AppState,
    /// The flag outbox: always there, so flags are queued even while no sink is configured;
    /// its publisher runs only when one is.
    pub outbox: Arc<Outbox>,
}

/// Opens the configured store.
pub async fn open_store(config: &StoreConfig) -> anyhow::Result<Arc<dyn ObjectStore>> {
    open_store_metered(config, Arc::new(Metrics::default())).await
}

/// Opens the configured store, counting what it finds (tampered object versions) in `metrics`.
pub async fn open_store_metered(
    config: &StoreConfig,
    metrics: Arc<Metrics>,
) -> anyhow::Result<Arc<dyn ObjectStore>> {
    Ok(match config {
        StoreConfig::Local { dir } => Arc::new(
            LocalStore::open(dir)
                .with_context(|| format!("opening local store {}", dir.display()))?,
        ),
        StoreConfig::S3(s3) => Arc::new(
            S3Store::connect(s3)
                .await
                .with_context(|| format!("connecting to S3 bucket {}", s3.bucket))?
                .with_metrics(metrics),
        ),
    })
}

/// Loads the cloud's signing key, creating it (0600) on first start.
pub fn load_or_create_key(path: &std::path::Path) -> anyhow::Result<SigningKey> {
    if !path.exists() {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let key = eds_shared::keys::generate();
        eds_shared::keys::write_secret_key(path, &key)?;
        tracing::info!(path = %path.display(), "created the cloud signing key");
    }
    Ok(eds_shared::keys::read_secret_key(path)?)
}

/// Builds the service from its configuration.
pub async fn build(config: &Config) -> anyhow::Result<Service> {
    let metrics = Arc::new(Metrics::default());
    let store = open_store_metered(&config.store, metrics.clone()).await?;
    let mut registry =
        Registry::from_devices(&config.devices).context("device registry in the config")?;
    if let Some(key) = &config.registry_object {
        let text = store
            .get(key)
            .await?
            .with_context(|| format!("registry object {key:?} not found in the store"))?;
        registry
            .add_toml(&String::from_utf8_lossy(&text))
            .with_context(|| format!("registry object {key:?}"))?;
    }
    if registry.is_empty() {
        tracing::warn!("no device is registered: every submission will be refused");
    }
    anyhow::ensure!(
        eds_proto::note::is_valid_key_name(&config.cloud_name),
        "cloud_name {:?} is not a valid signed-note key name (no spaces, no '+')",
        config.cloud_name
    );
    let cloud_key = load_or_create_key(&config.cloud_key)?;
    let sinks = sinks_from_config(&config.flags)
        .await
        .map_err(anyhow::Error::msg)?;
    check_sinks(&sinks)
        .await
        .context("flag sink misconfigured (see [flags] in the configuration)")?;
    if sinks.is_empty() {
        tracing::warn!(
            "no flag sink configured: flags are kept in the outbox until a replica with a sink runs"
        );
    }
    // Always an outbox, so a flag stored while no sink is configured is queued, not dropped.
    let outbox = Arc::new(Outbox::new(store.clone(), sinks));
    let previous_keys = config
        .cloud_previous_keys
        .iter()
        .map(|k| eds_shared::keys::parse_public_key(k))
        .collect::<Result<Vec<_>, _>>()
        .context("cloud_previous_keys")?;
    let gate = Arc::new(
        Gate::new(
            store,
            registry,
            cloud_key,
            config.cloud_name.clone(),
            Some(outbox.clone()),
            metrics,
        )
        .with_max_blob_bytes(config.limits.max_blob_bytes)
        .with_out_of_order_hold(Duration::from_millis(config.limits.out_of_order_hold_ms))
        .with_beacon_quota(config.limits.beacons_per_device_per_hour)
        .with_upload_caps(
            config.limits.max_pending_uploads,
            config.limits.max_pending_upload_bytes,
        )
        .with_cloud_previous_keys(previous_keys),
    );
    config.rate.check().map_err(anyhow::Error::msg)?;
    let access = match &config.access {
        Some(a) => {
            let acc = crate::access::Access::load(&a.file).map_err(anyhow::Error::msg)?;
            let (tokens, fleets) = acc.counts();
            tracing::info!(file = %a.file.display(), tokens, fleets, "scoped read access");
            Some(Arc::new(acc))
        }
        None => {
            tracing::warn!(
                "no [access]: every read route is open to whoever reaches the port — loopback development only (docs/api.md § Access)"
            );
            None
        }
    };
    Ok(Service {
        state: AppState {
            gate,
            limits: config.limits,
            started: Instant::now(),
            access,
            rate: Some(Arc::new(crate::rate::Limiter::new(&config.rate))),
            request_timeout: Duration::from_secs(config.rate.request_timeout_secs),
            require_client_cert: config.tls.as_ref().is_some_and(|t| t.require_client_cert),
        },
        outbox,
    })
}

/// Serves until Ctrl-C or SIGTERM: HTTPS with `[tls]`; plain HTTP otherwise, on a loopback
/// address only unless `allow_plain_http`.
pub async fn serve(config: Config) -> anyhow::Result<()> {
    let tls = match &config.tls {
        Some(t) => Some(crate::tls::Tls::load(t).map_err(anyhow::Error::msg)?),
        None if config.listen.ip().is_loopback() => {
            tracing::warn!(
                listen = %config.listen,
                "serving plain HTTP: loopback development only; configure [tls] (cert, key) \
                 to serve devices and regulators"
            );
            None
        }
        None if config.allow_plain_http => {
            tracing::warn!(
                listen = %config.listen,
                "serving plain HTTP on a non-loopback address (allow_plain_http): only behind \
                 a proxy that terminates TLS"
            );
            None
        }
        None => anyhow::bail!(
            "listen = {}: plain HTTP is served on a loopback address only; configure [tls] \
             (cert, key), or set allow_plain_http = true behind a proxy that terminates TLS",
            config.listen
        ),
    };
    let service = build(&config).await?;
    if !service.outbox.sinks().is_empty() {
        service
            .outbox
            .clone()
            .spawn(Duration::from_secs(config.flags.retry_interval_secs.max(1)));
    }
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("binding {}", config.listen))?;
    let addr = listener.local_addr()?;
    let metrics = service.state.gate.metrics.clone();
    if let Some(t) = &tls {
        t.spawn_reloader(metrics.clone());
    }
    let scheme = if tls.is_some() { "https" } else { "http" };
    tracing::info!(%addr, scheme, store = service.state.gate.store().backend(), "eds-cloud listening");
    {
        // Not println!: a closed stdout must not stop the service.
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), "listening on {scheme}://{addr}");
    }
    let options = crate::listen::ServeOptions {
        tls,
        max_connections: config.limits.max_connections,
        header_timeout: Duration::from_secs(config.limits.header_timeout_secs.max(1)),
        max_header_bytes: config.limits.max_header_bytes,
    };
    crate::listen::serve(listener, app(service.state), options, metrics, shutdown()).await?;
    Ok(())
}

async fn shutdown() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
