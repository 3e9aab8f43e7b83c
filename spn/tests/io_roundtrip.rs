//! The network file: exact round trips, and every kind of corruption (flipped
//! byte, truncation, trailing bytes, wrong version or magic, random bytes,
//! random mutations with or without a repaired checksum) is an error, never
//! a panic.

mod common;

use common::*;
use proptest::prelude::*;
use toponet_spn::io::{self, fnv1a};
use toponet_spn::{Error, Network, NetworkBuilder};

fn sample_net() -> Network {
    hand_built_case(3, 5, 0.4, 2).net
}

/// Rewrites the checksum so that a mutation reaches the structure parser.
fn repair_checksum(bytes: &mut [u8]) {
    let n = bytes.len();
    if n < 28 {
        return;
    }
    let sum = fnv1a(&bytes[20..n - 8]);
    bytes[n - 8..].copy_from_slice(&sum.to_le_bytes());
}

#[test]
fn round_trip_is_exact() {
    for (seed, case) in [
        (0, dense_case(1, 6, 3, 2)),
        (1, rat_case(2, 7, 2, 3)),
        (2, hand_built_case(3, 6, 0.5, 2)),
    ] {
        let net = &case.net;
        let back = io::from_bytes(&io::to_bytes(net)).unwrap();
        assert_eq!(&back, net);
        let dir =
            std::env::temp_dir().join(format!("toponet-spn-io-{}-{seed}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("net.spn");
        io::save(net, &path).unwrap();
        let loaded = io::load(&path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(&loaded, net);
        let batch = random_evidence(&case, 50, 0.3, true, &mut rng(seed));
        assert_eq!(
            loaded.log_values(&batch.ev).unwrap(),
            net.log_values(&batch.ev).unwrap()
        );
        assert_eq!(
            back.log_values(&batch.ev).unwrap(),
            net.log_values(&batch.ev).unwrap()
        );
    }
}

#[test]
fn every_flipped_byte_is_an_error() {
    let bytes = io::to_bytes(&sample_net());
    for pos in 0..bytes.len() {
        for mask in [0x01u8, 0x80, 0xff] {
            let mut b = bytes.clone();
            b[pos] ^= mask;
            assert!(
                io::from_bytes(&b).is_err(),
                "flip {mask:#x} at {pos} of {}",
                bytes.len()
            );
        }
    }
}

#[test]
fn every_truncation_and_trailing_bytes_are_errors() {
    let bytes = io::to_bytes(&sample_net());
    for n in 0..bytes.len() {
        assert!(io::from_bytes(&bytes[..n]).is_err(), "truncated to {n}");
    }
    for extra in [&[0u8][..], &[1, 2, 3], &bytes[..]] {
        let mut b = bytes.clone();
        b.extend_from_slice(extra);
        assert!(matches!(io::from_bytes(&b), Err(Error::Corrupt(_))));
    }
}

#[test]
fn wrong_magic_and_version_are_errors() {
    let bytes = io::to_bytes(&sample_net());
    let mut b = bytes.clone();
    b[..8].copy_from_slice(b"TOPOSPN\x01");
    assert!(matches!(io::from_bytes(&b), Err(Error::Corrupt(m)) if m.contains("magic")));
    let mut b = bytes.clone();
    b[8..12].copy_from_slice(&(io::FORMAT_VERSION + 1).to_le_bytes());
    assert!(matches!(io::from_bytes(&b), Err(Error::Corrupt(m)) if m.contains("version")));
    assert!(io::load(std::path::Path::new("/nonexistent/toponet/net.spn")).is_err());
}

/// A soft-evidence leaf naming a variable that does not exist, in a file
/// with a valid checksum, used to panic in the builder (index out of range).
#[test]
fn soft_leaf_with_unknown_variable_is_an_error() {
    let mut b = NetworkBuilder::new();
    let y = b.soft_variable(2);
    let l = b.soft_evidence(y).unwrap();
    b.output(l, 0).unwrap();
    let mut bytes = io::to_bytes(&b.build().unwrap());
    // header 20 bytes; payload: nv (4), arity + soft (5), nb (4), tag (1), var.
    let var_at = 20 + 4 + 5 + 4 + 1;
    bytes[var_at..var_at + 4].copy_from_slice(&99u32.to_le_bytes());
    repair_checksum(&mut bytes);
    assert!(matches!(
        io::from_bytes(&bytes),
        Err(Error::Invalid { block: 0, .. })
    ));
}

/// Fields the structure ignores must still be canonical.
#[test]
fn non_canonical_fields_are_errors() {
    let mut b = NetworkBuilder::new();
    let x = b.variable(2);
    let y = b.variable(2);
    let lx = b.indicator(x).unwrap();
    let ly = b.indicator(y).unwrap();
    let p = b.product(&[lx, ly]).unwrap();
    b.output(p, 0).unwrap();
    let mut bytes = io::to_bytes(&b.build().unwrap());
    // Block 2 (the product): after nv, 2 variables, nb and two leaves of 13 bytes.
    let var_at = 20 + 4 + 2 * 5 + 4 + 2 * 13 + 1;
    bytes[var_at] = 1;
    repair_checksum(&mut bytes);
    assert!(matches!(io::from_bytes(&bytes), Err(Error::Corrupt(_))));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_are_errors(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        prop_assert!(io::from_bytes(&bytes).is_err());
    }

    /// Random byte changes, with the checksum repaired half of the time so
    /// that they reach the parser and the validity check: never a panic, and
    /// whatever is accepted reads back to the same bytes.
    #[test]
    fn random_mutations_never_panic(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
        repair in any::<bool>(),
    ) {
        let mut bytes = io::to_bytes(&sample_net());
        for (at, value) in &edits {
            let i = at.index(bytes.len());
            bytes[i] = *value;
        }
        if repair {
            repair_checksum(&mut bytes);
        }
        if let Ok(net) = io::from_bytes(&bytes) {
            prop_assert_eq!(io::to_bytes(&net), bytes);
        }
    }
}
