//! Fuzzes `toponet_proto::decode::<PolarRequest>` (binary frame): no panic, and a decoded
//! message round-trips (see `toponet_fuzz`).
#![no_main]

use libfuzzer_sys::fuzz_target;
use toponet_proto::PolarRequest;

fuzz_target!(|data: &[u8]| {
    toponet_fuzz::check_internal::<PolarRequest>(data);
});
