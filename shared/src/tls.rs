//! TLS material from PEM files, for the clients of the ingest (`eds push`, `eds sync`, the
//! mission's uplink) and of the MQTT broker (the cloud's flag sink): a CA file to trust and an
//! optional client certificate + key (mutual TLS). rustls with the ring provider, the crypto the
//! workspace already builds. Every error names the file and what was wrong with it.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// Where a client's TLS material comes from.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// PEM file of the CA certificates to trust instead of the public web roots.
    pub ca_file: Option<PathBuf>,
    /// PEM file of the client certificate (chain), for mutual TLS.
    pub client_cert: Option<PathBuf>,
    /// PEM file of the client certificate's private key.
    pub client_key: Option<PathBuf>,
}

impl ClientTls {
    /// True when nothing is configured (the client's defaults apply).
    pub fn is_empty(&self) -> bool {
        self.ca_file.is_none() && self.client_cert.is_none() && self.client_key.is_none()
    }
}

/// The ring provider, so that no process-wide default has to be installed. (rustls 0.23.48
/// deprecates it for want of post-quantum key exchange, which only its aws-lc-rs provider, a C
/// build of minutes on 2 cores, has.)
#[allow(deprecated)]
pub fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The certificates of a PEM file (at least one).
pub fn load_certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let certs = CertificateDer::pem_slice_iter(&bytes)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("{}: not a PEM certificate file: {e}", path.display()))?;
    if certs.is_empty() {
        return Err(format!(
            "{}: no certificate in it (expected -----BEGIN CERTIFICATE-----)",
            path.display()
        ));
    }
    Ok(certs)
}

/// The private key of a PEM file (PKCS#8, PKCS#1 or SEC1).
pub fn load_key(path: &Path) -> Result<PrivateKeyDer<'static>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    PrivateKeyDer::from_pem_slice(&bytes).map_err(|e| {
        format!(
            "{}: no usable private key in it (expected a PEM PRIVATE KEY): {e}",
            path.display()
        )
    })
}

/// A root store of the certificates of a PEM file.
pub fn load_roots(path: &Path) -> Result<rustls::RootCertStore, String> {
    let mut roots = rustls::RootCertStore::empty();
    for c in load_certs(path)? {
        roots
            .add(c)
            .map_err(|e| format!("{}: not a usable CA certificate: {e}", path.display()))?;
    }
    Ok(roots)
}

/// SHA-256 of a certificate's DER encoding: how the ingest's registry pins a device's client
/// certificate (`client_cert_sha256`).
pub fn cert_sha256(cert: &[u8]) -> [u8; 32] {
    use sha2::Digest as _;
    sha2::Sha256::digest(cert).into()
}

/// A rustls client configuration: trusts `ca_file` (or, without it, `default_roots`), and
/// presents the client certificate when one is configured.
pub fn client_config(
    tls: &ClientTls,
    default_roots: impl FnOnce() -> rustls::RootCertStore,
) -> Result<Arc<rustls::ClientConfig>, String> {
    let roots = match &tls.ca_file {
        Some(p) => load_roots(p)?,
        None => default_roots(),
    };
    let builder = rustls::ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_root_certificates(roots);
    let config = match (&tls.client_cert, &tls.client_key) {
        (Some(cert), Some(key)) => builder
            .with_client_auth_cert(load_certs(cert)?, load_key(key)?)
            .map_err(|e| {
                format!(
                    "{} and {}: not usable as a client certificate and its key (a key of \
                     another certificate, or not an X.509 v3 certificate): {e}",
                    cert.display(),
                    key.display()
                )
            })?,
        (None, None) => builder.with_no_client_auth(),
        (Some(_), None) => return Err("a client certificate needs its key (client_key)".into()),
        (None, Some(_)) => {
            return Err("a client key needs its certificate (client_cert)".into());
        }
    };
    Ok(Arc::new(config))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.pem");
        assert!(load_certs(&missing).unwrap_err().contains("nope.pem"));
        let junk = dir.path().join("junk.pem");
        std::fs::write(&junk, "hello").unwrap();
        let e = load_certs(&junk).unwrap_err();
        assert!(
            e.contains("junk.pem") && e.contains("no certificate"),
            "{e}"
        );
        let e = load_key(&junk).unwrap_err();
        assert!(e.contains("junk.pem") && e.contains("private key"), "{e}");
        let half = ClientTls {
            client_cert: Some(junk.clone()),
            ..ClientTls::default()
        };
        let e = client_config(&half, rustls::RootCertStore::empty).unwrap_err();
        assert!(e.contains("needs its key"), "{e}");
    }
}
