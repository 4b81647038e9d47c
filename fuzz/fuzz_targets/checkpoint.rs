//! Checkpoint body parser: total on any input; parsed bodies serialize back to the same text.
#![no_main]
use eds_proto::checkpoint::Checkpoint;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(cp) = Checkpoint::parse_bytes(data) {
        assert_eq!(cp.to_body().as_bytes(), data);
    }
});
