//! Point-cloud readers (PLY, PCD, XYZ): total on any input — a header or body that does not
//! parse is an error with a position, never a panic, a hang or an allocation the input does
//! not justify. The first byte picks the format, the rest is the file.
#![no_main]
use eds_inspect::scan::{Format, ScanReader};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&pick, file)) = data.split_first() else {
        return;
    };
    let format = match pick % 3 {
        0 => Format::Ply,
        1 => Format::Pcd,
        _ => Format::Xyz,
    };
    let input = std::io::Cursor::new(file.to_vec());
    if let Ok(reader) = ScanReader::from_reader(input, format, "fuzz") {
        for point in reader.take(1 << 20) {
            if point.is_err() {
                break;
            }
        }
    }
});
