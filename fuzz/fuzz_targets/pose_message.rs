//! Fuzzes `toponet_proto::decode_json::<PoseMessage>` (JSON): no panic, and a decoded
//! message round-trips (see `toponet_fuzz`).
#![no_main]

use libfuzzer_sys::fuzz_target;
use toponet_proto::PoseMessage;

fuzz_target!(|data: &[u8]| {
    toponet_fuzz::check_public::<PoseMessage>(data);
});
