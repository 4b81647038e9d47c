//! The local WORM store: the embedded default, so `eds-cloud serve` runs with no server.
//!
//! Same key layout as S3, one file per key under the root. A write goes to a temporary file
//! that is synced and then hard-linked to its final name: linking fails if the name exists, so
//! the write is create-exclusive and a reader never sees a partial object. Evidence files are
//! made read-only (0444) and this store refuses to delete them.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use async_trait::async_trait;
use bytes::Bytes;

use super::{is_evidence_key, validate_key, ObjectClass, ObjectStore, PutOutcome, StoreError};

/// A WORM directory.
#[derive(Debug)]
pub struct LocalStore {
    root: PathBuf,
    tmp_counter: AtomicU64,
}

fn backend(path: &Path, e: std::io::Error) -> StoreError {
    StoreError::Backend(format!("{}: {e}", path.display()))
}

impl LocalStore {
    /// Opens (creating if needed) a store rooted at `root`.
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        std::fs::create_dir_all(root.join(".tmp")).map_err(|e| backend(root, e))?;
        Ok(LocalStore {
            root: root.to_path_buf(),
            tmp_counter: AtomicU64::new(0),
        })
    }

    fn path(&self, key: &str) -> Result<PathBuf, StoreError> {
        validate_key(key)?;
        Ok(self.root.join(key))
    }

    fn put_blocking(
        &self,
        key: &str,
        body: &[u8],
        class: ObjectClass,
    ) -> Result<PutOutcome, StoreError> {
        let path = self.path(key)?;
        if path.exists() {
            return Ok(PutOutcome::Exists);
        }
        let dir = path.parent().expect("keys have a parent");
        std::fs::create_dir_all(dir).map_err(|e| backend(dir, e))?;
        let n = self.tmp_counter.fetch_add(1, Ordering::Relaxed);
        let tmp = self
            .root
            .join(".tmp")
            .join(format!("{}-{n}", std::process::id()));
        let result = (|| {
            let mut f = std::fs::File::create(&tmp).map_err(|e| backend(&tmp, e))?;
            f.write_all(body).map_err(|e| backend(&tmp, e))?;
            f.sync_all().map_err(|e| backend(&tmp, e))?;
            if class == ObjectClass::Evidence {
                let mut perm = f.metadata().map_err(|e| backend(&tmp, e))?.permissions();
                perm.set_readonly(true);
                std::fs::set_permissions(&tmp, perm).map_err(|e| backend(&tmp, e))?;
            }
            match std::fs::hard_link(&tmp, &path) {
                Ok(()) => {
                    std::fs::File::open(dir)
                        .and_then(|d| d.sync_all())
                        .map_err(|e| backend(dir, e))?;
                    Ok(PutOutcome::Created)
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(PutOutcome::Exists),
                Err(e) => Err(backend(&path, e)),
            }
        })();
        let _ = std::fs::remove_file(&tmp);
        result
    }
}

#[async_trait]
impl ObjectStore for LocalStore {
    async fn put_if_absent(
        &self,
        key: &str,
        body: Bytes,
        class: ObjectClass,
    ) -> Result<PutOutcome, StoreError> {
        tokio::task::block_in_place(|| self.put_blocking(key, &body, class))
    }

    async fn get(&self, key: &str) -> Result<Option<Bytes>, StoreError> {
        let path = self.path(key)?;
        match tokio::fs::read(&path).await {
            Ok(b) => Ok(Some(Bytes::from(b))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(backend(&path, e)),
        }
    }

    async fn exists(&self, key: &str) -> Result<bool, StoreError> {
        Ok(self.path(key)?.exists())
    }

    async fn list(
        &self,
        prefix: &str,
        start_after: Option<&str>,
        limit: usize,
    ) -> Result<Vec<String>, StoreError> {
        // Prefixes of the layout end in '/': list that directory (and below).
        let (dir_key, name_prefix) = match prefix.rfind('/') {
            Some(i) => (&prefix[..i], &prefix[i + 1..]),
            None => ("", prefix),
        };
        let dir = if dir_key.is_empty() {
            self.root.clone()
        } else {
            self.path(dir_key)?
        };
        let mut out = Vec::new();
        let mut stack = vec![(dir, dir_key.to_owned())];
        while let Some((d, k)) = stack.pop() {
            let entries = match std::fs::read_dir(&d) {
                Ok(e) => e,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(backend(&d, e)),
            };
            for e in entries {
                let e = e.map_err(|e| backend(&d, e))?;
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with('.') {
                    continue;
                }
                let key = if k.is_empty() {
                    name
                } else {
                    format!("{k}/{name}")
                };
                if e.path().is_dir() {
                    stack.push((e.path(), key));
                } else {
                    out.push(key);
                }
            }
        }
        out.retain(|k| {
            k.starts_with(prefix)
                && k[dir_key.len()..]
                    .trim_start_matches('/')
                    .starts_with(name_prefix)
                && start_after.is_none_or(|s| k.as_str() > s)
        });
        out.sort();
        out.truncate(limit);
        Ok(out)
    }

    async fn delete_state(&self, key: &str) -> Result<(), StoreError> {
        let path = self.path(key)?;
        if is_evidence_key(key) {
            return Err(StoreError::Immutable(key.to_owned()));
        }
        match std::fs::remove_file(&path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(backend(&path, e)),
        }
    }

    fn backend(&self) -> &'static str {
        "local"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread")]
    async fn create_exclusive_read_only_and_listing() {
        let dir = tempfile::tempdir().unwrap();
        let s = LocalStore::open(dir.path()).unwrap();
        let k = "records/dev-1/00000000000000000001";
        assert_eq!(
            s.put_if_absent(k, Bytes::from_static(b"a"), ObjectClass::Evidence)
                .await
                .unwrap(),
            PutOutcome::Created
        );
        assert_eq!(
            s.put_if_absent(k, Bytes::from_static(b"b"), ObjectClass::Evidence)
                .await
                .unwrap(),
            PutOutcome::Exists
        );
        assert_eq!(s.get(k).await.unwrap().unwrap(), Bytes::from_static(b"a"));
        let meta = std::fs::metadata(dir.path().join(k)).unwrap();
        assert!(meta.permissions().readonly());
        assert!(matches!(
            s.delete_state(k).await,
            Err(StoreError::Immutable(_))
        ));
        s.put_if_absent(
            "records/dev-1/00000000000000000000",
            Bytes::new(),
            ObjectClass::Evidence,
        )
        .await
        .unwrap();
        s.put_if_absent(
            "records/dev-2/00000000000000000000",
            Bytes::new(),
            ObjectClass::Evidence,
        )
        .await
        .unwrap();
        let l = s.list("records/dev-1/", None, 10).await.unwrap();
        assert_eq!(
            l,
            vec![
                "records/dev-1/00000000000000000000".to_string(),
                k.to_string()
            ]
        );
        let l = s
            .list(
                "records/dev-1/",
                Some("records/dev-1/00000000000000000000"),
                10,
            )
            .await
            .unwrap();
        assert_eq!(l, vec![k.to_string()]);
        assert!(s.get("../etc/passwd").await.is_err());
        s.put_if_absent("outbox/ab", Bytes::new(), ObjectClass::State)
            .await
            .unwrap();
        s.delete_state("outbox/ab").await.unwrap();
        assert!(!s.exists("outbox/ab").await.unwrap());
    }
}
