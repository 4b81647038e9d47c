//! Trusted-keys file parser: total on any input.
#![no_main]
use eds_shared::keys::TrustedKeys;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = TrustedKeys::parse(text, "fuzz");
    }
});
