//! Persisted Merkle frontier decoder: total on any input; decoded frontiers round-trip.
#![no_main]
use eds_shared::merkle::Frontier;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(f) = Frontier::from_bytes(data) {
        assert_eq!(f.to_bytes(), data);
        let _ = f.root();
    }
});
