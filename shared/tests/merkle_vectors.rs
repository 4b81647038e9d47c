//! Merkle proofs against the transparency-dev/merkle JSON vectors (beside the repository, in
//! `shared/data/merkle-vectors/`, or `$EDS_SHARED_DATA/merkle-vectors/`), plus property and
//! mutation tests of the proof generators and of `Frontier`.

use std::path::{Path, PathBuf};

use base64::engine::general_purpose::STANDARD;
use base64::Engine as _;
use eds_shared::merkle::{
    consistency_proof, inclusion_proof, leaf_hash, root, root_from_inclusion_proof,
    verify_consistency, verify_inclusion, Frontier, Hash, MerkleError,
};
use proptest::prelude::*;
use serde_json::Value;

const MIN_VECTORS: usize = 150;

fn vectors_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("EDS_SHARED_DATA") {
        let dir = PathBuf::from(dir);
        let nested = dir.join("merkle-vectors");
        return if nested.is_dir() { nested } else { dir };
    }
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../shared/data/merkle-vectors"
    ))
}

fn json_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("read {}: {e}", dir.display()));
    for entry in entries {
        let path = entry.expect("dir entry").path();
        if path.is_dir() {
            json_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "json") {
            out.push(path);
        }
    }
}

/// A vector hash: `Some` only if it is valid base64 of exactly 32 bytes.
fn hash(v: &Value) -> Option<Hash> {
    let raw = STANDARD.decode(v.as_str()?).ok()?;
    Hash::try_from(raw.as_slice()).ok()
}

fn raw(v: &Value) -> Option<Vec<u8>> {
    STANDARD.decode(v.as_str()?).ok()
}

/// The proof list (`null` is empty); `None` if any element is not a 32-byte hash.
fn proof(v: &Value) -> Option<Vec<Hash>> {
    match v {
        Value::Null => Some(Vec::new()),
        Value::Array(items) => items.iter().map(hash).collect(),
        _ => None,
    }
}

fn num(v: &Value, key: &str, file: &Path) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{}: {key} is not a u64", file.display()))
}

enum Outcome {
    /// Our verifier's verdict (`true` = rejected), all hashes being 32 bytes.
    Verified(Result<(), MerkleError>),
    /// Rejected before verification because some hash is not 32 bytes of base64.
    BadHash,
}

fn run_inclusion(v: &Value, file: &Path) -> Outcome {
    let (Some(root), Some(leaf), Some(proof)) =
        (hash(&v["root"]), hash(&v["leafHash"]), proof(&v["proof"]))
    else {
        return Outcome::BadHash;
    };
    let index = num(v, "leafIdx", file);
    let size = num(v, "treeSize", file);
    Outcome::Verified(verify_inclusion(index, size, &leaf, &proof, &root))
}

fn run_consistency(v: &Value, file: &Path) -> Outcome {
    let (Some(root1), Some(root2), Some(proof)) =
        (hash(&v["root1"]), hash(&v["root2"]), proof(&v["proof"]))
    else {
        return Outcome::BadHash;
    };
    let size1 = num(v, "size1", file);
    let size2 = num(v, "size2", file);
    Outcome::Verified(verify_consistency(size1, size2, &root1, &root2, &proof))
}

/// The one acceptance the Go reference grants to hashes that are not 32 bytes: equal sizes
/// (non-zero), empty proof and byte-identical opaque "roots". Our API takes `[u8; 32]`, so it
/// is stricter there by construction.
fn is_opaque_equal_roots_case(v: &Value) -> bool {
    let empty_proof = match &v["proof"] {
        Value::Null => true,
        Value::Array(a) => a.is_empty(),
        _ => false,
    };
    v["size1"].as_u64().is_some_and(|s| s > 0)
        && v["size1"] == v["size2"]
        && empty_proof
        && raw(&v["root1"]).is_some()
        && raw(&v["root1"]) == raw(&v["root2"])
}

#[test]
fn transparency_dev_vectors() {
    let dir = vectors_dir();
    assert!(
        dir.is_dir(),
        "Merkle vector folder {} is missing (set EDS_SHARED_DATA to the shared data dir)",
        dir.display()
    );
    let mut files = Vec::new();
    json_files(&dir, &mut files);
    files.sort();
    let (mut inclusion, mut consistency, mut stricter) = (0usize, 0usize, Vec::new());
    let mut failures = Vec::new();
    for file in &files {
        let rel = file.strip_prefix(&dir).unwrap_or(file);
        let text = std::fs::read_to_string(file).expect("read vector");
        let v: Value = serde_json::from_str(&text)
            .unwrap_or_else(|e| panic!("{}: bad JSON: {e}", rel.display()));
        let want_err = v["wantErr"]
            .as_bool()
            .unwrap_or_else(|| panic!("{}: wantErr missing", rel.display()));
        let kind = rel.components().next().and_then(|c| c.as_os_str().to_str());
        let outcome = match kind {
            Some("inclusion") => {
                inclusion += 1;
                run_inclusion(&v, file)
            }
            Some("consistency") => {
                consistency += 1;
                run_consistency(&v, file)
            }
            _ => panic!("{}: neither inclusion nor consistency", rel.display()),
        };
        match outcome {
            Outcome::Verified(res) if res.is_err() != want_err => failures.push(format!(
                "{}: wantErr={want_err}, got {res:?} ({})",
                rel.display(),
                v["desc"]
            )),
            Outcome::Verified(_) => {}
            Outcome::BadHash if want_err => {}
            Outcome::BadHash if kind == Some("consistency") && is_opaque_equal_roots_case(&v) => {
                stricter.push(rel.display().to_string());
            }
            Outcome::BadHash => failures.push(format!(
                "{}: wantErr=false but a hash is not 32 bytes of base64",
                rel.display()
            )),
        }
    }
    let total = inclusion + consistency;
    println!(
        "merkle vectors: {total} files ({inclusion} inclusion, {consistency} consistency), \
         {} rejected as non-32-byte hashes where the Go reference compares opaque bytes: {stricter:?}",
        stricter.len()
    );
    assert!(
        failures.is_empty(),
        "vector mismatches:\n{}",
        failures.join("\n")
    );
    assert!(
        total >= MIN_VECTORS,
        "only {total} vector files found in {}, need {MIN_VECTORS}",
        dir.display()
    );
    assert!(
        inclusion > 0 && consistency > 0,
        "both kinds of vectors are required"
    );
}

/// The vectors' reference tree (RFC 6962 test data): our generator must reproduce the
/// happy-path proofs exactly.
#[test]
fn generator_matches_happy_path_vectors() {
    let data: [&[u8]; 8] = [
        b"",
        b"\x00",
        b"\x10",
        b"\x20\x21",
        b"\x30\x31",
        b"\x40\x41\x42\x43",
        b"\x50\x51\x52\x53\x54\x55\x56\x57",
        b"\x60\x61\x62\x63\x64\x65\x66\x67\x68\x69\x6a\x6b\x6c\x6d\x6e\x6f",
    ];
    let leaves: Vec<Hash> = data.iter().map(|d| leaf_hash(d)).collect();
    let dir = vectors_dir();
    assert!(
        dir.is_dir(),
        "Merkle vector folder {} is missing",
        dir.display()
    );
    let mut checked = 0;
    for kind in ["inclusion", "consistency"] {
        let mut files = Vec::new();
        json_files(&dir.join(kind), &mut files);
        for file in files.iter().filter(|f| f.ends_with("happy-path.json")) {
            let v: Value =
                serde_json::from_str(&std::fs::read_to_string(file).expect("read")).expect("json");
            let want = proof(&v["proof"]).expect("happy path hashes are valid");
            let got = if kind == "inclusion" {
                let size = num(&v, "treeSize", file) as usize;
                inclusion_proof(&leaves[..size], num(&v, "leafIdx", file)).expect("in range")
            } else {
                let size2 = num(&v, "size2", file) as usize;
                consistency_proof(&leaves[..size2], num(&v, "size1", file)).expect("valid")
            };
            assert_eq!(got, want, "{}", file.display());
            checked += 1;
        }
    }
    assert!(checked >= 8, "only {checked} happy-path vectors checked");
}

fn test_leaves(n: usize, salt: u8) -> Vec<Hash> {
    (0..n)
        .map(|i| leaf_hash(&[salt, (i >> 8) as u8, i as u8]))
        .collect()
}

fn flip(mut h: Hash, bit: usize) -> Hash {
    h[(bit / 8) % 32] ^= 1 << (bit % 8);
    h
}

#[test]
fn all_inclusion_proofs_up_to_64_verify_and_mutations_fail() {
    let leaves = test_leaves(64, 1);
    for n in 1..=64usize {
        let tree = &leaves[..n];
        let r = root(tree);
        let size = n as u64;
        for i in 0..size {
            let p = inclusion_proof(tree, i).expect("in range");
            let leaf = &tree[i as usize];
            assert_eq!(verify_inclusion(i, size, leaf, &p, &r), Ok(()), "({i},{n})");
            assert_eq!(root_from_inclusion_proof(i, size, leaf, &p), Ok(r));
            for j in 0..p.len() {
                let mut bad = p.clone();
                bad[j] = flip(bad[j], 7 * j + 3);
                assert!(verify_inclusion(i, size, leaf, &bad, &r).is_err());
            }
            assert!(verify_inclusion(i.wrapping_sub(1), size, leaf, &p, &r).is_err());
            assert!(verify_inclusion(i + 1, size, leaf, &p, &r).is_err());
            assert!(verify_inclusion(i, size / 2, leaf, &p, &r).is_err());
            assert!(verify_inclusion(i, size * 2, leaf, &p, &r).is_err());
            assert!(verify_inclusion(i, size, &flip(*leaf, 0), &p, &r).is_err());
            assert!(verify_inclusion(i, size, leaf, &p, &flip(r, 255)).is_err());
            let mut longer = p.clone();
            longer.push(r);
            assert!(verify_inclusion(i, size, leaf, &longer, &r).is_err());
            if !p.is_empty() {
                assert!(verify_inclusion(i, size, leaf, &p[..p.len() - 1], &r).is_err());
            }
        }
        assert!(inclusion_proof(tree, size).is_err());
    }
}

#[test]
fn all_consistency_proofs_up_to_64_verify_and_mutations_fail() {
    let leaves = test_leaves(64, 2);
    for n in 1..=64usize {
        let r2 = root(&leaves[..n]);
        let size2 = n as u64;
        for m in 1..=size2 {
            let r1 = root(&leaves[..m as usize]);
            let p = consistency_proof(&leaves[..n], m).expect("valid sizes");
            assert_eq!(
                verify_consistency(m, size2, &r1, &r2, &p),
                Ok(()),
                "({m},{n})"
            );
            if m == size2 {
                assert!(p.is_empty());
                continue;
            }
            for j in 0..p.len() {
                let mut bad = p.clone();
                bad[j] = flip(bad[j], 5 * j + 4);
                assert!(
                    verify_consistency(m, size2, &r1, &r2, &bad).is_err(),
                    "({m},{n}) bit {j}"
                );
            }
            assert!(verify_consistency(m - 1, size2, &r1, &r2, &p).is_err());
            assert!(verify_consistency(m + 1, size2, &r1, &r2, &p).is_err());
            assert!(verify_consistency(m ^ 2, size2, &r1, &r2, &p).is_err());
            assert!(verify_consistency(m, size2 / 2, &r1, &r2, &p).is_err());
            assert!(verify_consistency(m, size2 * 2, &r1, &r2, &p).is_err());
            assert!(verify_consistency(m, size2, &r2, &r1, &p).is_err());
            assert!(verify_consistency(m, size2, &flip(r1, 1), &r2, &p).is_err());
            assert!(verify_consistency(m, size2, &r1, &flip(r2, 2), &p).is_err());
            assert!(verify_consistency(m, size2, &r1, &r2, &[]).is_err());
            assert!(verify_consistency(m, size2, &r1, &r2, &p[..p.len() - 1]).is_err());
            let mut longer = p.clone();
            longer.push(r1);
            assert!(verify_consistency(m, size2, &r1, &r2, &longer).is_err());
        }
        assert!(consistency_proof(&leaves[..n], 0).is_err());
        assert!(consistency_proof(&leaves[..n], size2 + 1).is_err());
    }
}

#[test]
fn frontier_matches_root_for_every_prefix_and_persists() {
    let leaves = test_leaves(300, 3);
    let mut f = Frontier::new();
    assert_eq!(f.root(), root(&[]));
    for (i, l) in leaves.iter().enumerate() {
        f.push(*l).expect("push");
        assert_eq!(f.size(), i as u64 + 1);
        assert_eq!(f.root(), root(&leaves[..=i]), "prefix {}", i + 1);
        let bytes = f.to_bytes();
        assert_eq!(Frontier::from_bytes(&bytes).as_ref(), Ok(&f));
        assert!(Frontier::from_bytes(&bytes[..bytes.len() - 1]).is_err());
        let mut extra = bytes.clone();
        extra.extend_from_slice(&[0u8; 32]);
        assert!(Frontier::from_bytes(&extra).is_err());
    }
    assert!(Frontier::from_bytes(&[]).is_err());
    assert!(Frontier::from_bytes(&[2, 0, 0, 0, 0, 0, 0, 0, 0]).is_err());
    assert_eq!(
        Frontier::from_bytes(&[1, 0, 0, 0, 0, 0, 0, 0, 0]),
        Ok(Frontier::new())
    );
}

proptest! {
    #[test]
    fn random_trees_prove_and_verify(
        seeds in proptest::collection::vec(any::<[u8; 32]>(), 1..64),
        pick in any::<u64>(),
        pick2 in any::<u64>(),
    ) {
        let leaves: Vec<Hash> = seeds.iter().map(|s| leaf_hash(s)).collect();
        let n = leaves.len() as u64;
        let r = root(&leaves);
        prop_assert_eq!(Frontier::from_leaves(&leaves).map(|f| f.root()), Ok(r));
        let i = pick % n;
        let p = inclusion_proof(&leaves, i).expect("in range");
        prop_assert_eq!(verify_inclusion(i, n, &leaves[i as usize], &p, &r), Ok(()));
        let m = 1 + pick2 % n;
        let r1 = root(&leaves[..m as usize]);
        let c = consistency_proof(&leaves, m).expect("valid");
        prop_assert_eq!(verify_consistency(m, n, &r1, &r, &c), Ok(()));
        if !c.is_empty() {
            let mut bad = c.clone();
            let k = (pick as usize) % bad.len();
            bad[k] = flip(bad[k], (pick2 % 256) as usize);
            prop_assert!(verify_consistency(m, n, &r1, &r, &bad).is_err());
        }
    }

    #[test]
    fn verifiers_never_panic(
        index in any::<u64>(),
        size in any::<u64>(),
        size1 in any::<u64>(),
        hashes in proptest::collection::vec(any::<[u8; 32]>(), 0..70),
        bytes in proptest::collection::vec(any::<u8>(), 0..2100),
    ) {
        let h = [7u8; 32];
        let _ = verify_inclusion(index, size, &h, &hashes, &h);
        let _ = verify_inclusion(index % size.max(1), size, &h, &hashes, &h);
        let _ = verify_consistency(size1, size, &h, &h, &hashes);
        let _ = verify_consistency(size1 % size.max(1), size, &h, &h, &hashes);
        let _ = Frontier::from_bytes(&bytes);
    }
}
