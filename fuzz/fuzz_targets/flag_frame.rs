//! Flag frame decoder and verifier: total on any input; whatever decodes re-encodes to the same
//! bytes, and verification never panics.
#![no_main]
use eds_proto::frames::{FlagFrame, MAX_FLAG_FRAME_BYTES};
use eds_shared::frames::verify_flag_frame;
use eds_shared::keys::{KeyStatus, TrustedKeys};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok((frame, signature)) = FlagFrame::decode(data) {
        assert!(data.len() <= MAX_FLAG_FRAME_BYTES);
        assert_eq!(frame.encoded_len(), data.len());
        assert_eq!(
            frame.encode(&signature).expect("decoded frames re-encode"),
            data
        );
    }
    let mut trust = TrustedKeys::new();
    trust.insert(
        ed25519_dalek::SigningKey::from_bytes(&[1; 32]).verifying_key(),
        KeyStatus::Active,
    );
    let _ = verify_flag_frame(data, &trust);
});
