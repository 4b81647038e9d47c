//! Beacon decoder: total on any input; a decoded beacon re-encodes to the same 26 bytes, and a
//! concatenated body decodes to one beacon per 26 bytes or fails.
#![no_main]
use eds_proto::frames::{Beacon, BEACON_LEN};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(b) = Beacon::decode(data) {
        assert_eq!(b.encode().as_slice(), data);
    }
    if let Ok(all) = Beacon::decode_concatenated(data) {
        assert_eq!(all.len() * BEACON_LEN, data.len());
    }
});
