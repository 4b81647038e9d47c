//! Signed-note parser: total on any input; parsed notes serialize back to the same text.
#![no_main]
use eds_proto::note::SignedNote;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(note) = SignedNote::parse_bytes(data) {
        assert_eq!(note.to_text().as_bytes(), data);
    }
});
