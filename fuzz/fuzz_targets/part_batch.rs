//! Fuzzes `toponet_proto::decode::<PartBatch>` (binary frame): no panic, and a decoded
//! message round-trips (see `toponet_fuzz`).
#![no_main]

use libfuzzer_sys::fuzz_target;
use toponet_proto::PartBatch;

fuzz_target!(|data: &[u8]| {
    toponet_fuzz::check_internal::<PartBatch>(data);
});
