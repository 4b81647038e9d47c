//! Record stream framing: total on any input; frames never overrun the input.
#![no_main]
use eds_proto::stream::frames;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(it) = frames(data) {
        for f in it {
            match f {
                Ok(frame) => assert!(frame.offset + 4 + frame.bytes.len() <= data.len()),
                Err(_) => break,
            }
        }
    }
});
