//! `[tls]`: HTTPS on `eds-cloud serve` (rustls, ring provider), the certificate and key reloaded
//! on SIGHUP or when their files change, and optional client certificates (mutual TLS).
//!
//! Client certificates are *requested* when `client_ca` is set, never demanded at the TLS
//! layer: the handshake checks only that the client holds the certificate's key, and the
//! certificate's validity (chain to `client_ca`, validity period, CRLs) is judged right after the
//! handshake by the same webpki verifier. A connection thus carries a [`ClientIdentity`], and
//! the HTTP layer refuses with a JSON error that names what was wrong — `client_cert_invalid`
//! (expired, unknown issuer, revoked, …), `client_cert_required`, `device_cert_mismatch` —
//! before any work (api.rs `bind_client`), instead of a bare TLS alert that tells the client
//! nothing. A device's registry entry pins its certificates by SHA-256 (`client_cert_sha256`).

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::{Duration, SystemTime};

use rustls::client::danger::HandshakeSignatureValid;
use rustls::pki_types::{CertificateDer, CertificateRevocationListDer, UnixTime};
use rustls::server::danger::{ClientCertVerified, ClientCertVerifier};
use rustls::server::WebPkiClientVerifier;
use rustls::{DigitallySignedStruct, DistinguishedName, ServerConfig, SignatureScheme};
use serde::Deserialize;

use eds_shared::tls::{cert_sha256, load_certs, load_key, load_roots, provider};

/// `[tls]` of the configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM file of the server certificate chain.
    pub cert: PathBuf,
    /// PEM file of its private key.
    pub key: PathBuf,
    /// PEM file of the CA(s) that issue client certificates; requests client certificates.
    #[serde(default)]
    pub client_ca: Option<PathBuf>,
    /// PEM files of certificate revocation lists of `client_ca`.
    #[serde(default)]
    pub client_crls: Vec<PathBuf>,
    /// Refuse every request (health probes aside) that comes without a valid client
    /// certificate (`client_cert_required`). Off by default: regulators read with tokens.
    #[serde(default)]
    pub require_client_cert: bool,
    /// Longest a TLS handshake may take before the connection is dropped.
    #[serde(default = "default_handshake_secs")]
    pub handshake_timeout_secs: u64,
    /// How often the files are checked for a change (0: only on SIGHUP).
    #[serde(default = "default_reload_secs")]
    pub reload_check_secs: u64,
}

fn default_handshake_secs() -> u64 {
    10
}
fn default_reload_secs() -> u64 {
    5
}

impl TlsConfig {
    /// Checks the values that the files cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.handshake_timeout_secs == 0 {
            return Err("[tls] handshake_timeout_secs must be >= 1".into());
        }
        if self.require_client_cert && self.client_ca.is_none() {
            return Err("[tls] require_client_cert needs client_ca".into());
        }
        if !self.client_crls.is_empty() && self.client_ca.is_none() {
            return Err("[tls] client_crls need client_ca".into());
        }
        Ok(())
    }

    fn files(&self) -> Vec<&Path> {
        let mut f = vec![self.cert.as_path(), self.key.as_path()];
        f.extend(self.client_ca.as_deref());
        f.extend(self.client_crls.iter().map(PathBuf::as_path));
        f
    }
}

/// Who the client of a connection is, as its TLS handshake showed.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum ClientIdentity {
    /// No client certificate (plain HTTP, or none presented).
    #[default]
    None,
    /// A valid client certificate (chains to `client_ca`, in its validity period, not
    /// revoked), by the SHA-256 of its DER encoding.
    Cert([u8; 32]),
    /// A certificate was presented and refused; why.
    Invalid(String),
}

/// The server side, reloadable: each new connection takes the configuration current at its
/// accept; open connections keep theirs.
#[derive(Debug)]
pub struct Tls {
    config: TlsConfig,
    current: RwLock<Built>,
}

#[derive(Debug, Clone)]
struct Built {
    server: Arc<ServerConfig>,
    verifier: Option<Arc<dyn ClientCertVerifier>>,
    stamp: Vec<Option<(SystemTime, u64)>>,
}

impl Tls {
    /// Loads the files; the error names the file and what is wrong.
    pub fn load(config: &TlsConfig) -> Result<Arc<Tls>, String> {
        config.validate()?;
        let built = build(config)?;
        Ok(Arc::new(Tls {
            config: config.clone(),
            current: RwLock::new(built),
        }))
    }

    /// The handshake timeout.
    pub fn handshake_timeout(&self) -> Duration {
        Duration::from_secs(self.config.handshake_timeout_secs)
    }

    /// An acceptor with the current configuration, and the verifier to judge the client's
    /// certificate with after the handshake.
    pub fn acceptor(
        &self,
    ) -> (
        tokio_rustls::TlsAcceptor,
        Option<Arc<dyn ClientCertVerifier>>,
    ) {
        let b = self.current.read().unwrap_or_else(|p| p.into_inner());
        (
            tokio_rustls::TlsAcceptor::from(b.server.clone()),
            b.verifier.clone(),
        )
    }

    /// Reloads the files when `force` or when one of them changed since the last load. A
    /// failed reload keeps the configuration in use. `Ok(true)` when a new one took effect.
    pub fn reload(&self, force: bool) -> Result<bool, String> {
        let stamp = stamps(&self.config);
        {
            let b = self.current.read().unwrap_or_else(|p| p.into_inner());
            if !force && b.stamp == stamp {
                return Ok(false);
            }
        }
        let built = build(&self.config)?;
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = built;
        Ok(true)
    }

    /// Reloads on SIGHUP and, every `reload_check_secs`, when a file changed; logs each
    /// outcome and counts it in `eds_tls_reloads_total{result}`.
    pub fn spawn_reloader(self: &Arc<Self>, metrics: Arc<crate::metrics::Metrics>) {
        let tls = self.clone();
        tokio::spawn(async move {
            #[cfg(unix)]
            let mut hup =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
            let every = Duration::from_secs(tls.config.reload_check_secs.max(1));
            let poll = tls.config.reload_check_secs > 0;
            loop {
                #[cfg(unix)]
                let hangup = async {
                    match hup.as_mut() {
                        Some(h) => {
                            h.recv().await;
                        }
                        None => std::future::pending::<()>().await,
                    }
                };
                #[cfg(not(unix))]
                let hangup = std::future::pending::<()>();
                let force = tokio::select! {
                    () = hangup => true,
                    () = tokio::time::sleep(every), if poll => false,
                };
                let t = tls.clone();
                let outcome = tokio::task::spawn_blocking(move || t.reload(force))
                    .await
                    .unwrap_or_else(|e| Err(e.to_string()));
                match outcome {
                    Ok(false) => {}
                    Ok(true) => {
                        metrics.inc("eds_tls_reloads_total{result=\"ok\"}");
                        tracing::info!(cert = %tls.config.cert.display(), "TLS configuration reloaded");
                    }
                    Err(e) => {
                        metrics.inc("eds_tls_reloads_total{result=\"error\"}");
                        tracing::error!(error = %e, "TLS reload failed; the previous certificate stays in use");
                    }
                }
            }
        });
    }
}

/// What the connection's client certificate is worth, judged by `verifier`.
pub fn identify(
    verifier: Option<&Arc<dyn ClientCertVerifier>>,
    peer: Option<&[CertificateDer<'static>]>,
) -> ClientIdentity {
    let (Some(v), Some([end_entity, intermediates @ ..])) = (verifier, peer) else {
        return ClientIdentity::None;
    };
    match v.verify_client_cert(end_entity, intermediates, UnixTime::now()) {
        Ok(_) => ClientIdentity::Cert(cert_sha256(end_entity)),
        Err(e) => ClientIdentity::Invalid(describe(&e)),
    }
}

fn describe(e: &rustls::Error) -> String {
    use rustls::CertificateError as C;
    match e {
        rustls::Error::InvalidCertificate(c) => match c {
            C::Expired | C::ExpiredContext { .. } => "it has expired".into(),
            C::NotValidYet | C::NotValidYetContext { .. } => "it is not valid yet".into(),
            C::UnknownIssuer => "it is not issued by the configured client_ca".into(),
            C::Revoked => "it is revoked (client_crls)".into(),
            C::BadEncoding => "it is not a well-formed certificate".into(),
            other => format!("{other:?}"),
        },
        other => other.to_string(),
    }
}

fn stamps(config: &TlsConfig) -> Vec<Option<(SystemTime, u64)>> {
    config
        .files()
        .iter()
        .map(|p| {
            std::fs::metadata(p)
                .ok()
                .and_then(|m| Some((m.modified().ok()?, m.len())))
        })
        .collect()
}

fn build(c: &TlsConfig) -> Result<Built, String> {
    let stamp = stamps(c);
    let certs = load_certs(&c.cert).map_err(|e| format!("[tls] cert {e}"))?;
    let key = load_key(&c.key).map_err(|e| format!("[tls] key {e}"))?;
    let builder = ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?;
    let (builder, verifier) = match &c.client_ca {
        Some(ca) => {
            let roots = Arc::new(load_roots(ca).map_err(|e| format!("[tls] client_ca {e}"))?);
            let mut crls = Vec::new();
            for p in &c.client_crls {
                let bytes = std::fs::read(p)
                    .map_err(|e| format!("[tls] client_crls {}: {e}", p.display()))?;
                use rustls::pki_types::pem::PemObject as _;
                for crl in CertificateRevocationListDer::pem_slice_iter(&bytes) {
                    crls.push(crl.map_err(|e| {
                        format!("[tls] client_crls {}: not a PEM CRL: {e}", p.display())
                    })?);
                }
            }
            let inner = WebPkiClientVerifier::builder_with_provider(roots, provider())
                .with_crls(crls)
                .allow_unauthenticated()
                .build()
                .map_err(|e| format!("[tls] client_ca {}: {e}", ca.display()))?;
            let lenient: Arc<dyn ClientCertVerifier> = Arc::new(PossessionOnly(inner.clone()));
            (builder.with_client_cert_verifier(lenient), Some(inner))
        }
        None => (builder.with_no_client_auth(), None),
    };
    let mut server = builder.with_single_cert(certs, key).map_err(|e| {
        format!(
            "[tls] cert {} and key {}: {e}",
            c.cert.display(),
            c.key.display()
        )
    })?;
    server.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Built {
        server: Arc::new(server),
        verifier,
        stamp,
    })
}

/// Requests a client certificate and checks the handshake signature (the client holds the
/// certificate's key), accepting any certificate: [`identify`] judges it after the handshake.
#[derive(Debug)]
struct PossessionOnly(Arc<dyn ClientCertVerifier>);

impl ClientCertVerifier for PossessionOnly {
    fn offer_client_auth(&self) -> bool {
        true
    }

    fn client_auth_mandatory(&self) -> bool {
        false
    }

    fn root_hint_subjects(&self) -> &[DistinguishedName] {
        self.0.root_hint_subjects()
    }

    fn verify_client_cert(
        &self,
        _end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _now: UnixTime,
    ) -> Result<ClientCertVerified, rustls::Error> {
        Ok(ClientCertVerified::assertion())
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        self.0.verify_tls12_signature(message, cert, dss)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        self.0.verify_tls13_signature(message, cert, dss)
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.0.supported_verify_schemes()
    }
}
