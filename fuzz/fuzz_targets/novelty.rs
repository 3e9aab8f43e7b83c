//! Fuzzes `toponet_proto::decode_json::<Novelty>` (JSON): no panic, and a decoded
//! message round-trips (see `toponet_fuzz`).
#![no_main]

use libfuzzer_sys::fuzz_target;
use toponet_proto::Novelty;

fuzz_target!(|data: &[u8]| {
    toponet_fuzz::check_public::<Novelty>(data);
});
