//! Fuzz target for the PLY reader: any bytes must give a cloud or an error, never a panic,
//! a hang or an allocation out of proportion to the input.
//!
//! Run from the repository root (nightly): `cargo +nightly fuzz run ply_reader`.
//! Seed corpus: `mkdir -p fuzz/corpus/ply_reader && cp tests/fixtures/*.ply fuzz/corpus/ply_reader/`.

#![no_main]

use std::path::Path;

use aegis::data::{parse_ply, ReadOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for drop_invalid in [false, true] {
        let opts = ReadOptions { drop_invalid };
        if let Ok(ply) = parse_ply(data, Path::new("fuzz.ply"), &opts) {
            // A successful read upholds the cloud's invariants.
            let n = ply.cloud.len();
            assert!(n > 0);
            assert!(ply.cloud.colors.as_ref().is_none_or(|c| c.len() == n));
            assert!(ply.cloud.labels.as_ref().is_none_or(|l| l.len() == n));
            assert!(ply.cloud.points.iter().flatten().all(|c| c.is_finite()));
        }
    }
});
