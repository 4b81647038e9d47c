//! The device registry: device id → Ed25519 keys, each active or revoked. Loaded from the
//! config's `[[devices]]` and, optionally, a registry object in the store (same TOML shape).
//! Rotation needs no registry change: a rotation record signed by a registered key introduces
//! the next key (docs/formats.md §5).

use std::collections::BTreeMap;

use ed25519_dalek::VerifyingKey;
use eds_proto::DeviceId;
use eds_shared::keys::{parse_public_key, KeyStatus, TrustedKeys};
use serde::Deserialize;

use crate::config::DeviceConfig;

/// Registry problems (at start-up).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RegistryError {
    /// A device entry is invalid.
    #[error("device {device:?}: {reason}")]
    Invalid {
        /// Device id as written.
        device: String,
        /// What is wrong.
        reason: String,
    },
    /// The registry object does not parse.
    #[error("registry object: {0}")]
    Parse(String),
}

/// Devices and their keys.
#[derive(Debug, Clone, Default)]
pub struct Registry {
    devices: BTreeMap<String, Vec<(VerifyingKey, KeyStatus)>>,
    /// Pinned client certificates (SHA-256 of the DER) → their device.
    certs: BTreeMap<[u8; 32], String>,
    /// Devices with at least one pinned client certificate.
    pinned: std::collections::BTreeSet<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RegistryFile {
    #[serde(default)]
    devices: Vec<DeviceConfig>,
}

impl Registry {
    /// Builds a registry from device entries (later entries add keys to earlier ones).
    pub fn from_devices(devices: &[DeviceConfig]) -> Result<Self, RegistryError> {
        let mut r = Registry::default();
        r.add(devices)?;
        Ok(r)
    }

    /// Adds the devices of a registry object (TOML with `[[devices]]`).
    pub fn add_toml(&mut self, text: &str) -> Result<(), RegistryError> {
        let f: RegistryFile =
            toml::from_str(text).map_err(|e| RegistryError::Parse(e.to_string()))?;
        self.add(&f.devices)
    }

    fn add(&mut self, devices: &[DeviceConfig]) -> Result<(), RegistryError> {
        for d in devices {
            let bad = |reason: String| RegistryError::Invalid {
                device: d.id.clone(),
                reason,
            };
            DeviceId::new(d.id.clone()).map_err(|e| bad(e.to_string()))?;
            for h in &d.client_cert_sha256 {
                let fp: [u8; 32] = hex::decode(h.trim())
                    .ok()
                    .and_then(|b| b.try_into().ok())
                    .ok_or_else(|| {
                        bad(format!(
                            "client_cert_sha256 {h:?} is not 64 hex digits (the SHA-256 of \
                             the certificate's DER encoding)"
                        ))
                    })?;
                if let Some(other) = self.certs.get(&fp).filter(|o| **o != d.id) {
                    return Err(bad(format!(
                        "client_cert_sha256 {h} is already pinned to device {other:?}"
                    )));
                }
                self.certs.insert(fp, d.id.clone());
                self.pinned.insert(d.id.clone());
            }
            let entry = self.devices.entry(d.id.clone()).or_default();
            for k in &d.keys {
                let key = parse_public_key(&k.public_key).map_err(|e| bad(e.to_string()))?;
                let status = match k.status.as_str() {
                    "active" => KeyStatus::Active,
                    "revoked" => KeyStatus::Revoked,
                    other => {
                        return Err(bad(format!(
                            "key status {other:?} is not active or revoked"
                        )))
                    }
                };
                entry.retain(|(existing, _)| *existing != key);
                entry.push((key, status));
            }
        }
        Ok(())
    }

    /// Whether the device is registered.
    pub fn contains(&self, device: &str) -> bool {
        self.devices.contains_key(device)
    }

    /// Keys to replay stored records with: every registered key counts as active (stored
    /// records were verified when they arrived).
    pub fn replay_trust(&self, device: &str) -> Option<TrustedKeys> {
        let keys = self.devices.get(device)?;
        let mut t = TrustedKeys::new();
        for (k, _) in keys {
            t.insert(*k, KeyStatus::Active);
        }
        Some(t)
    }

    /// The device's revoked keys.
    pub fn revoked(&self, device: &str) -> Vec<VerifyingKey> {
        self.devices
            .get(device)
            .map(|ks| {
                ks.iter()
                    .filter(|(_, s)| *s == KeyStatus::Revoked)
                    .map(|(k, _)| *k)
                    .collect()
            })
            .unwrap_or_default()
    }

    /// The registered device ids, in byte order.
    pub fn devices(&self) -> impl Iterator<Item = &str> {
        self.devices.keys().map(String::as_str)
    }

    /// The device a pinned client certificate belongs to.
    pub fn device_of_cert(&self, sha256: &[u8; 32]) -> Option<&str> {
        self.certs.get(sha256).map(String::as_str)
    }

    /// Whether the device has pinned client certificates (its writes then need one).
    pub fn has_pinned_cert(&self, device: &str) -> bool {
        self.pinned.contains(device)
    }

    /// Number of devices.
    pub fn len(&self) -> usize {
        self.devices.len()
    }

    /// True when no device is registered.
    pub fn is_empty(&self) -> bool {
        self.devices.is_empty()
    }
}
