//! Record decoder: total on any input; whatever decodes re-encodes to the same bytes.
#![no_main]
use eds_proto::Record;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok((rec, body_len)) = Record::decode(data) {
        assert_eq!(body_len + 64, data.len());
        assert_eq!(rec.encode().expect("decoded records re-encode"), data);
    }
});
