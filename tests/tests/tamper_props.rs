//! Property: any single-byte change to any record (records.bin) or blob of a valid bundle is
//! detected by the verifier.

use std::path::Path;

use eds_shared::bundle::verify_bundle;
use eds_shared::keys::{KeyStatus, TrustedKeys};
use eds_tests::vectors::{
    checkpoint, drafts, schedule, sign_chain, write_bundle, DEVICE, K1_SEED, K2_SEED,
};
use proptest::prelude::*;

fn trust() -> TrustedKeys {
    let mut t = TrustedKeys::new();
    t.insert(
        ed25519_dalek::SigningKey::from_bytes(&K1_SEED).verifying_key(),
        KeyStatus::Active,
    );
    t
}

fn valid_bundle(dir: &Path) -> Vec<std::path::PathBuf> {
    let d = drafts(DEVICE);
    let chain = sign_chain(&d, &schedule);
    let cp = checkpoint(
        DEVICE,
        &chain,
        chain.len(),
        &ed25519_dalek::SigningKey::from_bytes(&K2_SEED),
    );
    let raw: Vec<Vec<u8>> = chain.iter().map(|r| r.bytes.clone()).collect();
    write_bundle(dir, &raw, &d, Some(&cp));
    let mut targets = vec![dir.join("records.bin")];
    for e in std::fs::read_dir(dir.join("blobs")).unwrap() {
        targets.push(e.unwrap().path());
    }
    targets.sort();
    targets
}

#[test]
fn the_untouched_bundle_is_valid() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("b");
    valid_bundle(&dir);
    let r = verify_bundle(&dir, &trust()).unwrap();
    assert!(r.valid, "{:?}", r.failure);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]
    #[test]
    fn any_single_byte_change_is_detected(file in any::<prop::sample::Index>(), pos in any::<prop::sample::Index>(), delta in 1u8..=255) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("b");
        let targets = valid_bundle(&dir);
        let target = file.get(&targets);
        let mut bytes = std::fs::read(target).unwrap();
        let i = pos.index(bytes.len());
        bytes[i] = bytes[i].wrapping_add(delta);
        std::fs::write(target, &bytes).unwrap();
        let r = verify_bundle(&dir, &trust()).unwrap();
        prop_assert!(!r.valid, "change of byte {} of {} went undetected", i, target.display());
    }
}
