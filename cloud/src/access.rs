//! Scoped read access (docs/api.md § Access): who may read which chains.
//!
//! Writes stay authenticated by the records' signatures. Reads — records, head, checkpoint,
//! proofs, bundles, beacons, blob status and content — need a bearer token whose scopes grant
//! the device: `device:<id>:read`, `fleet:<name>:read` (the fleets are listed in the same
//! file), or `admin` (everything, and `/metrics`). A device the token does not grant is
//! answered exactly as an unregistered one (404 `unknown_device`), so device ids do not leak;
//! a blob only the ungranted devices reference answers as an unreferenced one (409
//! `blob_not_referenced`). A connection authenticated by a device's pinned client certificate
//! reads that device's chain and blobs without a token (api.rs `authorize`).
//!
//! The access file (TOML, `[access] file`) holds only SHA-256 hashes of the tokens, never a
//! token in clear (`eds-cloud token` makes one and prints its entry). It is re-read when its
//! modification time or size changes (checked at most once a second), so a token is revoked —
//! `revoked = true`, or its entry deleted — without a restart. A file that does not parse
//! after a change keeps the previous grants and is logged; at start it is an error.
//!
//! Without `[access]`, reads are open: loopback development only, and the server says so at
//! start.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::RwLock;
use std::time::{Duration, Instant, SystemTime};

use serde::Deserialize;
use sha2::{Digest, Sha256};

/// How often the file's metadata is looked at, at most.
const RECHECK: Duration = Duration::from_secs(1);

/// The access file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessFile {
    /// Fleet name → device ids.
    #[serde(default)]
    pub fleets: BTreeMap<String, Vec<String>>,
    /// Tokens.
    #[serde(default)]
    pub tokens: Vec<TokenEntry>,
}

/// One token.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenEntry {
    /// Who holds it (logs, errors).
    pub name: String,
    /// SHA-256 of the token, 64 hex digits.
    pub sha256: String,
    /// `device:<id>:read`, `fleet:<name>:read`, `admin`.
    pub scopes: Vec<String>,
    /// A revoked token is refused (`token_revoked`).
    #[serde(default)]
    pub revoked: bool,
}

/// A parsed scope.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Scope {
    /// Every device, and the metrics.
    Admin,
    /// One device's chain.
    Device(String),
    /// The devices of a fleet.
    Fleet(String),
}

impl Scope {
    /// Parses one scope; the error names it.
    pub fn parse(s: &str) -> Result<Scope, String> {
        if s == "admin" {
            return Ok(Scope::Admin);
        }
        let parts: Vec<&str> = s.split(':').collect();
        match parts.as_slice() {
            ["device", id, "read"] if !id.is_empty() => Ok(Scope::Device((*id).to_owned())),
            ["fleet", f, "read"] if !f.is_empty() => Ok(Scope::Fleet((*f).to_owned())),
            _ => Err(format!(
                "scope {s:?}: expected \"device:<id>:read\", \"fleet:<name>:read\" or \"admin\""
            )),
        }
    }
}

/// A token's grants.
#[derive(Debug, Clone)]
struct Grant {
    name: String,
    scopes: Vec<Scope>,
    revoked: bool,
}

/// The grants, indexed by token hash.
#[derive(Debug, Clone, Default)]
struct Grants {
    by_hash: HashMap<[u8; 32], Grant>,
    fleets: BTreeMap<String, Vec<String>>,
}

impl Grants {
    fn parse(text: &str, at: &str) -> Result<Grants, String> {
        let f: AccessFile = toml::from_str(text).map_err(|e| format!("{at}: {e}"))?;
        let mut g = Grants {
            fleets: f.fleets,
            ..Grants::default()
        };
        for (i, t) in f.tokens.iter().enumerate() {
            let at = format!("{at}: tokens[{i}] ({:?})", t.name);
            let mut h = [0u8; 32];
            hex::decode_to_slice(&t.sha256, &mut h)
                .map_err(|e| format!("{at}: sha256: {e} (64 hex digits of SHA-256(token))"))?;
            let scopes = t
                .scopes
                .iter()
                .map(|s| Scope::parse(s).map_err(|e| format!("{at}: {e}")))
                .collect::<Result<Vec<_>, _>>()?;
            for s in &scopes {
                if let Scope::Fleet(name) = s {
                    if !g.fleets.contains_key(name) {
                        return Err(format!("{at}: fleet {name:?} is not in [fleets]"));
                    }
                }
            }
            if g.by_hash
                .insert(
                    h,
                    Grant {
                        name: t.name.clone(),
                        scopes,
                        revoked: t.revoked,
                    },
                )
                .is_some()
            {
                return Err(format!("{at}: the same token hash appears twice"));
            }
        }
        Ok(g)
    }
}

/// Why a request was not let through.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Denied {
    /// No `Authorization: Bearer` header (401 `token_required`).
    NoToken,
    /// The header is not a bearer token (401 `token_invalid`).
    Malformed,
    /// No such token (401 `token_invalid`).
    Unknown,
    /// Revoked (401 `token_revoked`), with its name.
    Revoked(String),
    /// A valid token that does not grant what was asked (the caller answers 404 for a device,
    /// 403 `forbidden` for the metrics).
    NotGranted(String),
}

impl Denied {
    /// Stable code.
    pub fn code(&self) -> &'static str {
        match self {
            Denied::NoToken => "token_required",
            Denied::Malformed | Denied::Unknown => "token_invalid",
            Denied::Revoked(_) => "token_revoked",
            Denied::NotGranted(_) => "forbidden",
        }
    }

    /// A message for the client (never the token).
    pub fn message(&self) -> String {
        match self {
            Denied::NoToken => {
                "this route needs a bearer token: Authorization: Bearer <token>".into()
            }
            Denied::Malformed => "the Authorization header is not \"Bearer <token>\"".into(),
            Denied::Unknown => "the bearer token is not known to this service".into(),
            Denied::Revoked(n) => format!("the bearer token {n:?} was revoked"),
            Denied::NotGranted(n) => format!("the bearer token {n:?} does not grant this"),
        }
    }
}

/// What a request wants to read.
#[derive(Debug, Clone, Copy)]
pub enum Want<'a> {
    /// A device's chain, blobs or beacons.
    Device(&'a str),
    /// Any of these devices (a blob referenced by their records).
    AnyOf(&'a [String]),
    /// The metrics.
    Admin,
    /// Nothing in particular: any valid, unrevoked token.
    AnyToken,
}

/// The access file, re-read when it changes.
#[derive(Debug)]
pub struct Access {
    path: PathBuf,
    state: RwLock<Loaded>,
}

#[derive(Debug)]
struct Loaded {
    grants: Grants,
    stamp: Option<(SystemTime, u64)>,
    checked: Instant,
}

fn stamp(path: &Path) -> Option<(SystemTime, u64)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.modified().ok()?, m.len()))
}

/// SHA-256 of a token.
pub fn token_hash(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl Access {
    /// Reads the access file; an error names the file and the entry.
    pub fn load(path: &Path) -> Result<Access, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let grants = Grants::parse(&text, &path.display().to_string())?;
        Ok(Access {
            path: path.to_owned(),
            state: RwLock::new(Loaded {
                grants,
                stamp: stamp(path),
                checked: Instant::now(),
            }),
        })
    }

    /// Tokens and fleets loaded (for the start message).
    pub fn counts(&self) -> (usize, usize) {
        let s = self.state.read().unwrap_or_else(|e| e.into_inner());
        (s.grants.by_hash.len(), s.grants.fleets.len())
    }

    fn refresh(&self) {
        {
            let s = self.state.read().unwrap_or_else(|e| e.into_inner());
            if s.checked.elapsed() < RECHECK {
                return;
            }
        }
        let mut s = self.state.write().unwrap_or_else(|e| e.into_inner());
        s.checked = Instant::now();
        let now = stamp(&self.path);
        if now == s.stamp {
            return;
        }
        match std::fs::read_to_string(&self.path)
            .map_err(|e| format!("{}: {e}", self.path.display()))
            .and_then(|t| Grants::parse(&t, &self.path.display().to_string()))
        {
            Ok(g) => {
                tracing::info!(
                    file = %self.path.display(),
                    tokens = g.by_hash.len(),
                    "access file reloaded"
                );
                s.grants = g;
                s.stamp = now;
            }
            Err(e) => {
                // Keep the previous grants; say why once per change.
                tracing::error!(error = %e, "access file not reloaded; the previous grants stay");
                s.stamp = now;
            }
        }
    }

    /// Whether the `Authorization` header value grants `want`.
    pub fn check(&self, authorization: Option<&str>, want: Want<'_>) -> Result<String, Denied> {
        self.refresh();
        let value = authorization.ok_or(Denied::NoToken)?;
        let token = value
            .strip_prefix("Bearer ")
            .or_else(|| value.strip_prefix("bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .ok_or(Denied::Malformed)?;
        let s = self.state.read().unwrap_or_else(|e| e.into_inner());
        let g = s
            .grants
            .by_hash
            .get(&token_hash(token))
            .ok_or(Denied::Unknown)?;
        if g.revoked {
            return Err(Denied::Revoked(g.name.clone()));
        }
        let grants_device = |d: &str| {
            g.scopes.iter().any(|sc| match sc {
                Scope::Admin => true,
                Scope::Device(id) => id == d,
                Scope::Fleet(f) => s
                    .grants
                    .fleets
                    .get(f)
                    .is_some_and(|ds| ds.iter().any(|x| x == d)),
            })
        };
        let ok = match want {
            Want::Admin => g.scopes.contains(&Scope::Admin),
            Want::Device(d) => grants_device(d),
            Want::AnyOf(ds) => ds.iter().any(|d| grants_device(d)),
            Want::AnyToken => true,
        };
        if ok {
            Ok(g.name.clone())
        } else {
            Err(Denied::NotGranted(g.name.clone()))
        }
    }
}

/// A new random token (`eds_` + 64 hex digits) and its access-file entry.
pub fn new_token(name: &str, scopes: &[String]) -> Result<(String, String), String> {
    for s in scopes {
        Scope::parse(s)?;
    }
    let mut b = [0u8; 32];
    rand_core::RngCore::fill_bytes(&mut rand_core::OsRng, &mut b);
    let token = format!("eds_{}", hex::encode(b));
    let entry = format!(
        "[[tokens]]\nname = {name:?}\nsha256 = \"{}\"\nscopes = [{}]\n",
        hex::encode(token_hash(&token)),
        scopes
            .iter()
            .map(|s| format!("{s:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok((token, entry))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(dir: &Path, body: &str) -> PathBuf {
        let p = dir.join("access.toml");
        std::fs::write(&p, body).unwrap();
        p
    }

    #[test]
    fn scopes_grant_their_devices_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let (reg, e1) = new_token("regulator", &["fleet:harbour:read".into()]).unwrap();
        let (dev, e2) = new_token("robot-7", &["device:robot-7:read".into()]).unwrap();
        let (adm, e3) = new_token("ops", &["admin".into()]).unwrap();
        let p = file(
            dir.path(),
            &format!("[fleets]\nharbour = [\"robot-7\", \"robot-8\"]\n\n{e1}\n{e2}\n{e3}"),
        );
        let a = Access::load(&p).unwrap();
        let h = |t: &str| format!("Bearer {t}");
        assert!(a.check(Some(&h(&reg)), Want::Device("robot-8")).is_ok());
        assert_eq!(
            a.check(Some(&h(&reg)), Want::Device("robot-9")),
            Err(Denied::NotGranted("regulator".into()))
        );
        assert!(a.check(Some(&h(&dev)), Want::Device("robot-7")).is_ok());
        assert!(a.check(Some(&h(&dev)), Want::Device("robot-8")).is_err());
        assert!(a.check(Some(&h(&dev)), Want::Admin).is_err());
        assert!(a.check(Some(&h(&adm)), Want::Admin).is_ok());
        assert!(a
            .check(Some(&h(&dev)), Want::AnyOf(&["x".into(), "robot-7".into()]))
            .is_ok());
        assert_eq!(a.check(None, Want::Admin), Err(Denied::NoToken));
        assert_eq!(
            a.check(Some("Basic abc"), Want::Admin),
            Err(Denied::Malformed)
        );
        assert_eq!(
            a.check(Some("Bearer nope"), Want::Admin),
            Err(Denied::Unknown)
        );
        assert!(
            !std::fs::read_to_string(&p).unwrap().contains(&reg),
            "no token in clear"
        );
    }

    #[test]
    fn a_token_is_revoked_without_a_restart_and_a_bad_file_keeps_the_grants() {
        let dir = tempfile::tempdir().unwrap();
        let (t, e) = new_token("contractor", &["device:d1:read".into()]).unwrap();
        let p = file(dir.path(), &e);
        let a = Access::load(&p).unwrap();
        let h = format!("Bearer {t}");
        assert!(a.check(Some(&h), Want::Device("d1")).is_ok());
        std::fs::write(&p, format!("{e}revoked = true\n")).unwrap();
        std::thread::sleep(RECHECK + Duration::from_millis(50));
        assert_eq!(
            a.check(Some(&h), Want::Device("d1")),
            Err(Denied::Revoked("contractor".into()))
        );
        std::fs::write(&p, "not toml [").unwrap();
        std::thread::sleep(RECHECK + Duration::from_millis(50));
        assert_eq!(
            a.check(Some(&h), Want::Device("d1")),
            Err(Denied::Revoked("contractor".into())),
            "the previous grants stay"
        );
    }

    #[test]
    fn bad_access_files_name_the_entry() {
        let dir = tempfile::tempdir().unwrap();
        for (body, want) in [
            ("[[tokens]]\nname = \"a\"\nsha256 = \"zz\"\nscopes = []\n", "sha256"),
            (
                "[[tokens]]\nname = \"a\"\nsha256 = \"00000000000000000000000000000000000000000000000000000000000000aa\"\nscopes = [\"device:x:write\"]\n",
                "device:x:write",
            ),
            (
                "[[tokens]]\nname = \"a\"\nsha256 = \"00000000000000000000000000000000000000000000000000000000000000aa\"\nscopes = [\"fleet:nope:read\"]\n",
                "fleet \"nope\" is not in [fleets]",
            ),
            ("token = 1\n", "unknown field"),
        ] {
            let p = file(dir.path(), body);
            let e = Access::load(&p).unwrap_err();
            assert!(e.contains("access.toml") && e.contains(want), "{want}: {e}");
        }
    }
}
