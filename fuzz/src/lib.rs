//! Shared checks of the fuzz targets: decode arbitrary bytes; a panic
//! anywhere (in the decoder or in an assertion here) is a bug.
//!
//! Invariant for every message that decodes:
//! - `validate()` passes on it;
//! - re-encoding it and decoding the result succeeds and gives an equal
//!   message (`PartialEq`), whose encoding is byte-equal to the first
//!   re-encoding (the encoding is canonical from there on).

use std::fmt::Debug;

use toponet_proto::{Internal, Public, decode, decode_json, encode, encode_json};

/// Fuzzes [`decode`] of internal message `M` (versioned postcard frames).
///
/// The input is tried as is, and also with a valid `[version, kind]`
/// header put in front, so the fuzzer spends its time on bodies.
pub fn check_internal<M: Internal + PartialEq + Debug>(data: &[u8]) {
    internal_round_trip::<M>(data);
    let mut framed = Vec::with_capacity(data.len() + 2);
    framed.push(toponet_proto::PROTOCOL_VERSION);
    framed.push(M::KIND as u8);
    framed.extend_from_slice(data);
    internal_round_trip::<M>(&framed);
}

fn internal_round_trip<M: Internal + PartialEq + Debug>(data: &[u8]) {
    let Ok(m) = decode::<M>(data) else { return };
    if let Err(e) = m.validate() {
        panic!("decoded message fails validate(): {e}: {m:?}");
    }
    let bytes = encode(&m);
    let m2 = match decode::<M>(&bytes) {
        Ok(m2) => m2,
        Err(e) => panic!("re-encoded message does not decode: {e}: {m:?}"),
    };
    assert_eq!(m, m2, "round trip changed the message");
    if let Err(e) = m2.validate() {
        panic!("round-tripped message fails validate(): {e}: {m2:?}");
    }
    assert_eq!(encode(&m2), bytes, "second encoding differs from the first");
}

/// Fuzzes [`decode_json`] of public message `M` (JSON).
pub fn check_public<M: Public + PartialEq + Debug>(data: &[u8]) {
    let Ok(m) = decode_json::<M>(data) else { return };
    if let Err(e) = m.validate() {
        panic!("decoded message fails validate(): {e}: {m:?}");
    }
    let bytes = encode_json(&m);
    let m2 = match decode_json::<M>(&bytes) {
        Ok(m2) => m2,
        Err(e) => panic!(
            "re-encoded message does not decode: {e}: {m:?}\nJSON: {}",
            String::from_utf8_lossy(&bytes)
        ),
    };
    assert_eq!(
        m,
        m2,
        "round trip changed the message; JSON: {}",
        String::from_utf8_lossy(&bytes)
    );
    if let Err(e) = m2.validate() {
        panic!("round-tripped message fails validate(): {e}: {m2:?}");
    }
    assert_eq!(
        encode_json(&m2),
        bytes,
        "second encoding differs from the first"
    );
}
