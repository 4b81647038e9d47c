//! The chain verifier over an arbitrary record stream: never panics, whatever the bytes.
#![no_main]
use eds_proto::stream::frames;
use eds_shared::chain::{ChainVerifier, NoBlobs};
use eds_shared::keys::{KeyStatus, TrustedKeys};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut trust = TrustedKeys::new();
    trust.insert(
        ed25519_dalek::SigningKey::from_bytes(&[1; 32]).verifying_key(),
        KeyStatus::Active,
    );
    let mut v = ChainVerifier::new(trust);
    if let Ok(it) = frames(data) {
        for f in it {
            let Ok(frame) = f else { break };
            if v.push(frame.bytes, &NoBlobs).is_err() {
                return;
            }
        }
        let _ = v.finish();
    }
});
