//! Round trips and strict decoding of every message.

use proptest::prelude::*;
use toponet_proto::*;

fn polar() -> Vec<u8> {
    (0..POLAR_CELLS).map(|i| (i % 3) as u8).collect()
}

fn delta() -> GraphDelta {
    GraphDelta::new(
        0x5eed,
        3,
        10.5,
        vec![
            NodeRecord::new(1, NodeKind::Place, 0.0, 0.8, 10.5, Some(polar())),
            NodeRecord::new(2, NodeKind::Placeholder, 0.8, 0.8, 10.5, None),
        ],
        vec![7],
        vec![(1, 2)],
    )
}

fn batch() -> PartBatch {
    PartBatch::new(
        9,
        Name::new("pair").unwrap(),
        2,
        2,
        vec![-1.0, -2.0, 0.0, f64::NEG_INFINITY],
    )
}

fn results() -> PartResults {
    PartResults::new(
        9,
        2,
        2,
        vec![-1.0],
        vec![-1.5, -2.0, -1.2, -3.0],
        vec![-1.7],
        vec![0, 1],
    )
}

#[test]
fn results_answer_only_the_batch_they_were_asked() {
    let (b, r) = (batch(), results());
    assert_eq!(r.check_answers(&b), Ok(()));
    let mut other = r.clone();
    other.batch = 10;
    assert!(other.check_answers(&b).unwrap_err().contains("batch 10"));
    // A valid message from a worker with another class setup.
    let three = PartResults::new(9, 3, 2, vec![-1.0], vec![-1.0; 6], vec![], vec![]);
    assert!(decode::<PartResults>(&encode(&three)).is_ok());
    assert!(three.check_answers(&b).unwrap_err().contains("3 classes"));
    let mut short = r.clone();
    short.log_value.push(-2.0);
    assert!(short.check_answers(&b).is_err());
    let mut no_clamped = r.clone();
    no_clamped.log_clamped.clear();
    assert!(
        no_clamped
            .check_answers(&b)
            .unwrap_err()
            .contains("clamped")
    );
    let mut no_mpe = r.clone();
    no_mpe.mpe_log_value.clear();
    no_mpe.mpe_assignment.clear();
    assert!(no_mpe.check_answers(&b).unwrap_err().contains("MPE"));
    // What was not asked for need not come.
    let mut lean = b.clone();
    lean.want_clamped = false;
    lean.want_mpe = false;
    no_mpe.log_clamped.clear();
    assert_eq!(no_mpe.check_answers(&lean), Ok(()));
}

fn reply() -> PolarReply {
    PolarReply::new(
        0.8,
        1.6,
        3.0,
        polar(),
        OccupancyPatch::new(-1.0, 0.0, 0.5, 2, vec![0, 1, 2, 1]),
    )
}

fn round_trip<M: Internal + PartialEq + std::fmt::Debug>(m: &M) {
    let bytes = encode(m);
    assert_eq!(&decode::<M>(&bytes).unwrap(), m);
    // Strictness: every frame shape that is not exactly the message fails.
    let mut longer = bytes.clone();
    longer.push(0);
    assert_eq!(decode::<M>(&longer), Err(DecodeError::Trailing(1)));
    for cut in 0..bytes.len() {
        assert!(decode::<M>(&bytes[..cut]).is_err(), "cut at {cut}");
    }
    let mut version = bytes.clone();
    version[0] = PROTOCOL_VERSION + 1;
    assert!(matches!(
        decode::<M>(&version),
        Err(DecodeError::Version { .. })
    ));
    let mut kind = bytes.clone();
    kind[1] ^= 0x40;
    assert!(matches!(decode::<M>(&kind), Err(DecodeError::Kind { .. })));
}

#[test]
fn every_internal_message_round_trips_strictly() {
    round_trip(&PolarRequest::new(1.0, -2.0, 2.5, 7.0));
    round_trip(&PolarRequest::new(1.0, -2.0, 2.5, 7.0).with_views(8, 0.2));
    round_trip(&reply());
    round_trip(&reply().with_views(vec![polar(), polar()]));
    round_trip(&delta());
    let mut with_views = delta();
    with_views.nodes[0] = with_views.nodes[0].clone().with_views(vec![polar()]);
    round_trip(&with_views);
    round_trip(&GraphSnapshot::new(
        0x5eed,
        3,
        1.0,
        delta().nodes,
        vec![(1, 2)],
    ));
    round_trip(&PlaceLikelihoods::new(
        1,
        0x5eed,
        3,
        2.0,
        vec![-1.0, -2.0, f64::NEG_INFINITY],
    ));
    round_trip(&batch());
    round_trip(&results());
}

#[test]
fn a_frame_of_one_kind_is_not_another() {
    let bytes = encode(&PartBatch::new(1, Name::new("pair").unwrap(), 2, 1, vec![]));
    assert!(decode::<PartBatch>(&bytes).unwrap().is_empty());
    assert!(matches!(
        decode::<PartResults>(&bytes),
        Err(DecodeError::Kind { .. })
    ));
}

#[test]
fn wrong_sizes_are_errors() {
    let mut r = reply();
    r.polar.pop();
    assert!(matches!(
        decode::<PolarReply>(&encode(&r)),
        Err(DecodeError::Invalid(_))
    ));
    let mut r = reply();
    r.polar[5] = 3;
    assert!(matches!(
        decode::<PolarReply>(&encode(&r)),
        Err(DecodeError::Invalid(_))
    ));
    let mut r = reply();
    r.patch.side = 3;
    assert!(matches!(
        decode::<PolarReply>(&encode(&r)),
        Err(DecodeError::Invalid(_))
    ));
    let mut b = batch();
    b.log_values.push(0.0);
    assert!(matches!(
        decode::<PartBatch>(&encode(&b)),
        Err(DecodeError::Invalid(_))
    ));
    let mut b = batch();
    b.log_values[0] = f64::NAN;
    assert!(matches!(
        decode::<PartBatch>(&encode(&b)),
        Err(DecodeError::Invalid(_))
    ));
    let mut r = results();
    r.mpe_assignment[1] = 2;
    assert!(matches!(
        decode::<PartResults>(&encode(&r)),
        Err(DecodeError::Invalid(_))
    ));
    let mut r = results();
    r.log_clamped.pop();
    assert!(matches!(
        decode::<PartResults>(&encode(&r)),
        Err(DecodeError::Invalid(_))
    ));
    let mut b = batch();
    b.clamps = vec![0];
    assert!(matches!(
        decode::<PartBatch>(&encode(&b)),
        Err(DecodeError::Invalid(_))
    ));
    let mut d = delta();
    d.nodes[1].polar = Some(polar());
    assert!(matches!(
        decode::<GraphDelta>(&encode(&d)),
        Err(DecodeError::Invalid(_))
    ));
    let mut d = delta();
    d.edges = vec![(2, 1)];
    assert!(matches!(
        decode::<GraphDelta>(&encode(&d)),
        Err(DecodeError::Invalid(_))
    ));
    let s = GraphSnapshot::new(0x5eed, 3, 1.0, delta().nodes, vec![(1, 5)]);
    assert!(matches!(
        decode::<GraphSnapshot>(&encode(&s)),
        Err(DecodeError::Invalid(_))
    ));
    let l = PlaceLikelihoods::new(1, 0x5eed, 3, 2.0, vec![-1.0, f64::INFINITY]);
    assert!(matches!(
        decode::<PlaceLikelihoods>(&encode(&l)),
        Err(DecodeError::Invalid(_))
    ));
}

#[test]
fn documented_json_examples_decode() {
    let scan: ScanMessage = decode_json(include_bytes!("../src/examples/scan.json")).unwrap();
    assert_eq!(scan.ranges[2], None);
    decode_json::<PoseMessage>(include_bytes!("../src/examples/pose.json")).unwrap();
    let node: NodeSemantics =
        decode_json(include_bytes!("../src/examples/node_semantics.json")).unwrap();
    assert_eq!(
        (node.id, node.kind, node.mpe.as_str()),
        (17, NodeKind::Place, "CR")
    );
    let n: Novelty = decode_json(include_bytes!("../src/examples/novelty.json")).unwrap();
    assert_eq!(n.novel, Some(false));
    let g: GraphView = decode_json(include_bytes!("../src/examples/graph.json")).unwrap();
    assert_eq!(g.edges, vec![(1, 2)]);
    decode_json::<Health>(include_bytes!("../src/examples/health.json")).unwrap();
}

#[test]
fn public_json_is_validated() {
    assert!(decode_json::<PoseMessage>(br#"{"stamp": 1, "x": 0, "y": 0, "theta": 0} x"#).is_err());
    assert!(decode_json::<PoseMessage>(br#"{"stamp": 1, "x": 0, "y": 0}"#).is_err());
    assert!(
        decode_json::<PoseMessage>(br#"{"stamp": 1, "x": 1e300, "y": 0, "theta": 0}"#).is_err()
    );
    let bad =
        br#"{"stamp": 0, "angle_min": 0, "angle_increment": 0.1, "range_max": 0, "ranges": [1.0]}"#;
    assert!(decode_json::<ScanMessage>(bad).is_err());
    let empty =
        br#"{"stamp": 0, "angle_min": 0, "angle_increment": 0.1, "range_max": 5, "ranges": []}"#;
    assert!(decode_json::<ScanMessage>(empty).is_err());
    let node = NodeSemantics::new(
        1,
        NodeKind::Placeholder,
        0.0,
        0.0,
        [("CR".to_string(), 0.4), ("DW".to_string(), 0.4)].into(),
        "CR".into(),
        None,
        0.0,
    );
    assert!(
        decode_json::<NodeSemantics>(&encode_json(&node)).is_err(),
        "posterior sums to 0.8"
    );
    let mut node = node;
    node.posterior = [("CR".into(), 1.0)].into();
    let text = String::from_utf8(encode_json(&node)).unwrap();
    assert!(
        text.contains(r#""kind":"placeholder""#) && text.contains(r#""local":null"#),
        "{text}"
    );
}

#[test]
fn scans_whose_beams_do_not_fit_their_angles_are_errors() {
    let scan = |angle_min: f64, increment: f64, beams: usize| {
        let m = ScanMessage::new(1.0, angle_min, increment, 10.0, vec![Some(2.0); beams]);
        decode_json::<ScanMessage>(&encode_json(&m))
    };
    let tau = std::f64::consts::TAU;
    assert!(scan(-std::f64::consts::PI, tau / 360.0, 360).is_ok());
    assert!(
        scan(-std::f64::consts::PI, tau / 359.0, 360).is_ok(),
        "both ends"
    );
    assert!(scan(0.0, 0.0, 1).is_ok(), "one beam needs no increment");
    assert!(scan(-std::f64::consts::PI, 0.1, 360).is_err(), "5.7 turns");
    assert!(
        scan(-std::f64::consts::PI, -0.1, 360).is_err(),
        "5.7 turns back"
    );
    assert!(
        scan(-std::f64::consts::PI, 0.0, 360).is_err(),
        "all beams one way"
    );
    assert!(
        scan(1e300, tau / 360.0, 360).is_err(),
        "angle_min beyond a turn"
    );
    assert!(
        scan(-7.0, tau / 360.0, 360).is_err(),
        "angle_min beyond a turn"
    );
}

#[test]
fn oversized_json_is_refused_before_parsing() {
    let pose = br#"{"stamp": 1, "x": 0, "y": 0, "theta": 0}"#;
    assert!(decode_json::<PoseMessage>(pose).is_ok());
    let mut padded = pose[..pose.len() - 1].to_vec();
    padded.extend_from_slice(br#", "pad": ""#);
    padded.extend(std::iter::repeat_n(b'x', MAX_POSE_BYTES));
    padded.extend_from_slice(br#""}"#);
    assert!(matches!(
        decode_json::<PoseMessage>(&padded),
        Err(DecodeError::Oversized { .. })
    ));
    let beams = ScanMessage::new(1.0, -3.0, 1e-6, 10.0, vec![Some(1.5); MAX_BEAMS]);
    assert!(decode_json::<ScanMessage>(&encode_json(&beams)).is_ok());
    let too_many = vec![b' '; MAX_SCAN_BYTES + 1];
    assert!(matches!(
        decode_json::<ScanMessage>(&too_many),
        Err(DecodeError::Oversized { .. })
    ));
}

#[test]
fn values_no_place_or_point_can_have_are_errors() {
    for (x, y) in [(1e300, 0.0), (0.0, -1e7), (MAX_COORDINATE * 1.5, 0.0)] {
        let r = PolarRequest::new(x, y, 1.0, 0.0);
        assert!(
            matches!(
                decode::<PolarRequest>(&encode(&r)),
                Err(DecodeError::Invalid(_))
            ),
            "({x}, {y})"
        );
    }
    assert!(decode::<PolarRequest>(&encode(&PolarRequest::new(-9e5, 9e5, 10.0, 0.0))).is_ok());
    let l = |v: Vec<f64>| {
        decode::<PlaceLikelihoods>(&encode(&PlaceLikelihoods::new(1, 0x5eed, 3, 2.0, v)))
    };
    assert!(l(vec![-1.0, f64::NEG_INFINITY]).is_ok());
    assert!(
        l(vec![f64::NEG_INFINITY; 2]).is_err(),
        "no class explains it"
    );
    assert!(l(vec![-1.0, 1e300]).is_err());
    assert!(l(vec![-1.0, -1e300]).is_err());
    assert!(l(vec![-1.0, -MAX_LOG_MAGNITUDE]).is_ok());
    let mut b = batch();
    b.log_values[1] = 2.0 * MAX_LOG_MAGNITUDE;
    assert!(matches!(
        decode::<PartBatch>(&encode(&b)),
        Err(DecodeError::Invalid(_))
    ));
}

#[test]
fn a_delta_names_the_edges_it_cannot_attach() {
    let d = delta();
    assert_eq!(
        d.missing_endpoint(|_| false),
        None,
        "both ends in the delta"
    );
    let mut d = delta();
    d.edges = vec![(1, 2), (2, 9)];
    assert_eq!(d.missing_endpoint(|_| false), Some((2, 9)));
    assert_eq!(d.missing_endpoint(|id| id == 9), None);
}

fn any_frame() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        proptest::collection::vec(any::<u8>(), 0..64),
        // Well-formed headers with random bodies reach the body decoder.
        (1u8..=7, proptest::collection::vec(any::<u8>(), 0..256)).prop_map(|(k, mut b)| {
            b.splice(0..0, [PROTOCOL_VERSION, k]);
            b
        }),
        // Valid frames with bytes flipped.
        (any::<usize>(), any::<u8>()).prop_map(|(i, x)| {
            let mut b = encode(&delta());
            let n = b.len();
            b[i % n] ^= x | 1;
            b
        }),
    ]
}

fn decodes_consistently<M: Internal + PartialEq + std::fmt::Debug>(bytes: &[u8]) {
    if let Ok(m) = decode::<M>(bytes) {
        assert_eq!(decode::<M>(&encode(&m)).as_ref(), Ok(&m));
    }
}

proptest! {
    #[test]
    fn random_bytes_never_panic(bytes in any_frame()) {
        decodes_consistently::<PolarRequest>(&bytes);
        decodes_consistently::<PolarReply>(&bytes);
        decodes_consistently::<GraphDelta>(&bytes);
        decodes_consistently::<GraphSnapshot>(&bytes);
        decodes_consistently::<PlaceLikelihoods>(&bytes);
        decodes_consistently::<PartBatch>(&bytes);
        decodes_consistently::<PartResults>(&bytes);
        let _ = decode_json::<ScanMessage>(&bytes);
        let _ = decode_json::<NodeSemantics>(&bytes);
    }
}

/// Inputs the fuzzer found (fuzz/found/): public JSON must re-encode to
/// the message it decoded to.
#[test]
fn json_numbers_round_trip_exactly() {
    let novelty = br#"{"stamp":2.0,"log_likelihood":-120.0,"places":3,"per_place":-40.0,"threshold":-10.1777777777777777777,"novel":true}"#;
    let pose = br#"{"stamp":1205846,"x":21.62,"y":-0.75,"theta":666666665565555555555555555555555555555555555555555555555555555555555550.571}"#;
    let n = decode_json::<Novelty>(novelty).unwrap();
    assert_eq!(decode_json::<Novelty>(&encode_json(&n)).unwrap(), n);
    let p = decode_json::<PoseMessage>(pose).unwrap();
    assert_eq!(decode_json::<PoseMessage>(&encode_json(&p)).unwrap(), p);
    // A range too large for an f32 is an error, not an infinite beam.
    let scan = br#"{"stamp":1,"angle_min":0,"angle_increment":0,"range_max":5,"ranges":[1e39]}"#;
    assert!(decode_json::<ScanMessage>(scan).is_err());
}

/// Extra views: bounded in number and radius, each a whole polar grid,
/// never on a placeholder.
#[test]
fn views_out_of_bounds_are_refused() {
    let req = |n: u32, r: f64| {
        decode::<PolarRequest>(&encode(
            &PolarRequest::new(0.0, 0.0, 1.0, 0.0).with_views(n, r),
        ))
    };
    assert!(req(MAX_VIEWS, MAX_VIEW_RADIUS).is_ok());
    assert!(req(MAX_VIEWS + 1, 0.2).is_err());
    assert!(req(8, MAX_VIEW_RADIUS + 0.1).is_err());
    assert!(req(8, -0.1).is_err());
    assert!(req(8, f64::NAN).is_err());
    let rep = |v: Vec<Vec<u8>>| decode::<PolarReply>(&encode(&reply().with_views(v)));
    assert!(rep(vec![polar(); MAX_VIEWS as usize]).is_ok());
    assert!(rep(vec![polar(); MAX_VIEWS as usize + 1]).is_err());
    assert!(rep(vec![polar(), vec![1; 10]]).is_err());
    assert!(rep(vec![vec![7; POLAR_CELLS]]).is_err());
    let node = |kind, polar: Option<Vec<u8>>, views| {
        let mut d = delta();
        d.nodes[0] = NodeRecord::new(1, kind, 0.0, 0.8, 10.5, polar).with_views(views);
        decode::<GraphDelta>(&encode(&d))
    };
    assert!(node(NodeKind::Place, Some(polar()), vec![polar()]).is_ok());
    assert!(node(NodeKind::Place, Some(polar()), vec![vec![0; 3]]).is_err());
    assert!(node(NodeKind::Placeholder, None, vec![polar()]).is_err());
}
