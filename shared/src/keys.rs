//! Ed25519 keys: secret key files (mode 0600), public keys in hex, key ids, trusted-key files.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use ed25519_dalek::{SigningKey, VerifyingKey};
use eds_proto::KeyId;

/// Domain prefix of the key id hash.
pub const KEY_ID_CONTEXT: &[u8] = b"edgesentry/key-id/v1\x00";
/// First line of a secret key file.
pub const SECRET_KEY_HEADER: &str = "EDGESENTRY ED25519 SECRET KEY V1";

/// Problems with key material.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum KeyError {
    /// Reading or writing a key file failed.
    #[error("{path}: {source}")]
    Io {
        /// File involved.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A key file or key string is not in the expected format.
    #[error("{what}: {reason}")]
    Format {
        /// File or argument involved.
        what: String,
        /// What is wrong.
        reason: String,
    },
}

/// `BLAKE3(KEY_ID_CONTEXT || public key)[..16]`.
pub fn key_id(key: &VerifyingKey) -> KeyId {
    let mut h = blake3::Hasher::new();
    h.update(KEY_ID_CONTEXT);
    h.update(key.as_bytes());
    let mut id = [0u8; 16];
    id.copy_from_slice(&h.finalize().as_bytes()[..16]);
    id
}

/// Generates a key from the operating system's random source.
pub fn generate() -> SigningKey {
    SigningKey::generate(&mut rand_core::OsRng)
}

/// Writes a secret key to a new file with mode 0600 (fails if the file exists) and its public
/// key in hex to `<path>.pub`.
pub fn write_secret_key(path: &Path, key: &SigningKey) -> Result<(), KeyError> {
    let io = |source| KeyError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let mut f = opts.open(path).map_err(io)?;
    let text = format!("{SECRET_KEY_HEADER}\n{}\n", hex::encode(key.to_bytes()));
    f.write_all(text.as_bytes()).map_err(io)?;
    f.sync_all().map_err(io)?;
    let pub_path = path.with_extension(match path.extension() {
        Some(e) => format!("{}.pub", e.to_string_lossy()),
        None => "pub".into(),
    });
    std::fs::write(
        &pub_path,
        format!("{}\n", hex::encode(key.verifying_key().as_bytes())),
    )
    .map_err(|source| KeyError::Io {
        path: pub_path.display().to_string(),
        source,
    })?;
    Ok(())
}

/// Reads a secret key file written by [`write_secret_key`]. Refuses a file that others can read.
pub fn read_secret_key(path: &Path) -> Result<SigningKey, KeyError> {
    let what = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| KeyError::Io {
        path: what.clone(),
        source,
    })?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(path)
            .map_err(|source| KeyError::Io {
                path: what.clone(),
                source,
            })?
            .permissions()
            .mode();
        if mode & 0o077 != 0 {
            return Err(KeyError::Format {
                what,
                reason: format!("permissions {:o} are too open; chmod 600 it", mode & 0o777),
            });
        }
    }
    let mut lines = text.lines();
    if lines.next() != Some(SECRET_KEY_HEADER) {
        return Err(KeyError::Format {
            what,
            reason: format!("first line is not {SECRET_KEY_HEADER:?}"),
        });
    }
    let seed = parse_hex32(lines.next().unwrap_or(""), &what)?;
    if lines.any(|l| !l.trim().is_empty()) {
        return Err(KeyError::Format {
            what,
            reason: "unexpected lines after the key".into(),
        });
    }
    Ok(SigningKey::from_bytes(&seed))
}

fn parse_hex32(s: &str, what: &str) -> Result<[u8; 32], KeyError> {
    let mut out = [0u8; 32];
    hex::decode_to_slice(s.trim(), &mut out).map_err(|e| KeyError::Format {
        what: what.to_owned(),
        reason: format!("expected 64 hex digits: {e}"),
    })?;
    Ok(out)
}

/// Parses a public key given as 64 hex digits.
pub fn parse_public_key(s: &str) -> Result<VerifyingKey, KeyError> {
    let bytes = parse_hex32(s, "public key")?;
    public_key_from_bytes(&bytes).map_err(|reason| KeyError::Format {
        what: "public key".into(),
        reason,
    })
}

/// An Ed25519 public key that EdgeSentry accepts (docs/formats.md §2): a canonical point
/// encoding (RFC 8032 §5.1.3: y < p, and not x = 0 with the sign bit set) that is neither of
/// small order nor of mixed order (it lies in the prime-order subgroup).
pub fn public_key_from_bytes(bytes: &[u8; 32]) -> Result<VerifyingKey, String> {
    crate::eddsa::CheckedKey::from_bytes(bytes).map_err(|e| e.to_string())?;
    VerifyingKey::from_bytes(bytes).map_err(|e| format!("not an Ed25519 point: {e}"))
}

/// Status of a trusted key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyStatus {
    /// May sign.
    Active,
    /// Must not sign anything: every record signed with it is rejected.
    Revoked,
}

/// Keys the verifier trusts, given out of band (command line or trusted-keys file). Never taken
/// from the bundle being verified.
#[derive(Debug, Clone, Default)]
pub struct TrustedKeys {
    keys: BTreeMap<KeyId, (VerifyingKey, KeyStatus)>,
}

impl TrustedKeys {
    /// An empty set (which trusts nothing: verification fails closed).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a key.
    /// Adds a key. A key listed twice is revoked if either listing revokes it: a revocation
    /// cannot be undone by listing the key again.
    pub fn insert(&mut self, key: VerifyingKey, status: KeyStatus) {
        let entry = self.keys.entry(key_id(&key)).or_insert((key, status));
        if status == KeyStatus::Revoked {
            entry.1 = KeyStatus::Revoked;
        }
    }

    /// Looks a key up by id.
    pub fn get(&self, id: &KeyId) -> Option<(VerifyingKey, KeyStatus)> {
        self.keys.get(id).copied()
    }

    /// Number of keys.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// True when no key is trusted.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// All keys.
    pub fn iter(&self) -> impl Iterator<Item = (&KeyId, &(VerifyingKey, KeyStatus))> {
        self.keys.iter()
    }

    /// Parses a trusted-keys file: one key per line, `<64 hex digits> [active|revoked]`; blank
    /// lines and lines starting with `#` are ignored.
    pub fn parse(text: &str, what: &str) -> Result<Self, KeyError> {
        let mut set = TrustedKeys::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let err = |reason: String| KeyError::Format {
                what: format!("{what} line {}", n + 1),
                reason,
            };
            let mut parts = line.split_whitespace();
            let key =
                parse_public_key(parts.next().unwrap_or("")).map_err(|e| err(e.to_string()))?;
            let status = match parts.next() {
                None | Some("active") => KeyStatus::Active,
                Some("revoked") => KeyStatus::Revoked,
                Some(other) => return Err(err(format!("unknown status {other:?}"))),
            };
            if let Some(extra) = parts.next() {
                return Err(err(format!("unexpected {extra:?}")));
            }
            set.insert(key, status);
        }
        Ok(set)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_file_round_trip_is_0600_and_refuses_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("device.key");
        let key = generate();
        write_secret_key(&path, &key).unwrap();
        assert_eq!(read_secret_key(&path).unwrap().to_bytes(), key.to_bytes());
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        assert!(write_secret_key(&path, &key).is_err());
        let pubhex = std::fs::read_to_string(dir.path().join("device.key.pub")).unwrap();
        assert_eq!(parse_public_key(&pubhex).unwrap(), key.verifying_key());
    }

    #[test]
    fn trusted_keys_file_parses_status_and_rejects_junk() {
        let k = generate().verifying_key();
        let text = format!("# comment\n{} revoked\n", hex::encode(k.as_bytes()));
        let set = TrustedKeys::parse(&text, "t").unwrap();
        assert_eq!(set.get(&key_id(&k)).unwrap().1, KeyStatus::Revoked);
        let e = TrustedKeys::parse("zz\n", "t").unwrap_err().to_string();
        assert!(e.contains("t line 1"), "{e}");
    }
}
