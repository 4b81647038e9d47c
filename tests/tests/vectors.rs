//! The golden vectors in `tests/vectors/`: they are exactly what the generator writes (so the
//! format did not drift), and `eds-verify`, run as a process, gives each case its expected exit
//! status, reason code, record index and sequence.
//!
//! Regenerate after a deliberate format change with `EDS_BLESS=1 cargo test -p eds-tests --test
//! vectors`, and say why in the commit.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use eds_tests::vectors::{read_expect, write_all};

fn committed() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/vectors"))
}

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn committed_vectors_equal_the_generator_output() {
    let tmp = tempfile::tempdir().unwrap();
    write_all(tmp.path());
    if std::env::var_os("EDS_BLESS").is_some() {
        let _ = std::fs::remove_dir_all(committed());
        write_all(&committed());
    }
    let want = files(&committed());
    let got = files(tmp.path());
    assert!(want.len() > 30, "tests/vectors is missing or incomplete");
    let want_names: Vec<_> = want.keys().collect();
    let got_names: Vec<_> = got.keys().collect();
    assert_eq!(want_names, got_names, "vector file sets differ");
    for (name, bytes) in &got {
        assert!(
            want[name] == *bytes,
            "{} differs from the committed vector",
            name.display()
        );
    }
}

#[test]
fn eds_verify_gives_every_case_its_expected_verdict() {
    let mut cases = 0;
    for entry in std::fs::read_dir(committed()).unwrap() {
        let dir = entry.unwrap().path();
        let e = read_expect(&dir);
        let mut args: Vec<String> = vec![dir.join("bundle").display().to_string(), "--json".into()];
        for k in &e.pubkeys {
            args.push("--pubkey".into());
            args.push(k.clone());
        }
        if e.trusted_keys_file {
            args.push("--trusted-keys".into());
            args.push(dir.join("trusted-keys.txt").display().to_string());
        }
        for c in &e.checkpoints {
            args.push("--checkpoint".into());
            args.push(dir.join(c).display().to_string());
        }
        for w in &e.witness_keys {
            args.push("--witness-key".into());
            args.push(w.clone());
        }
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = eds_tests::run("eds-verify", &argv);
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert_eq!(
            out.status.code(),
            Some(e.exit),
            "{name}: {stdout} {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_str(stdout.trim())
            .unwrap_or_else(|err| panic!("{name}: {err}: {stdout}"));
        assert_eq!(v["valid"], serde_json::json!(e.exit == 0), "{name}");
        let f = &v["failure"];
        assert_eq!(f["code"].as_str(), e.code.as_deref(), "{name}: {f}");
        if e.code.is_some() {
            assert_eq!(
                f["index"].as_u64(),
                e.index.map(|i| i as u64),
                "{name}: index {f}"
            );
            assert_eq!(f["sequence"].as_u64(), e.sequence, "{name}: sequence {f}");
        }
        // The human-readable form names the same reason.
        let human = eds_tests::run(
            "eds-verify",
            &argv[..1]
                .iter()
                .chain(&argv[2..])
                .copied()
                .collect::<Vec<_>>(),
        );
        let text = String::from_utf8_lossy(&human.stdout);
        assert_eq!(human.status.code(), Some(e.exit), "{name}");
        if let Some(code) = &e.code {
            assert!(text.contains(code.as_str()), "{name}: {text}");
        } else {
            assert!(text.starts_with("valid:"), "{name}: {text}");
        }
        cases += 1;
    }
    assert!(cases >= 28, "only {cases} cases");
}

#[test]
fn eds_verify_cannot_run_without_keys_or_bundle() {
    let valid = committed().join("valid/bundle");
    let v = valid.display().to_string();
    let out = eds_tests::run("eds-verify", &[&v]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no trusted keys"));
    let out = eds_tests::run(
        "eds-verify",
        &["/nonexistent/bundle", "--pubkey", &"00".repeat(32)],
    );
    assert_eq!(out.status.code(), Some(2));
    let out = eds_tests::run("eds-verify", &[&v, "--pubkey", "xyz"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--pubkey xyz"));
}
