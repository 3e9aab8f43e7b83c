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

/// What a pair template with the joint `P(y0, y1)` below gives for
/// [`batch`]'s part (slot 1's class 1 has probability 0): exactly, so
/// every bound of `check_answers` holds.
fn results() -> PartResults {
    let p = [[0.5, 0.1], [0.3, 0.1]];
    // Slot 1 can only be class 0: S = sum over y0 of P(y0, 0) P(x0 | y0).
    let x0 = [-1.0f64, -2.0];
    let terms = [p[0][0] * x0[0].exp(), p[1][0] * x0[1].exp()];
    let log_s = (terms[0] + terms[1]).ln();
    PartResults::new(
        9,
        2,
        2,
        vec![log_s],
        vec![terms[0].ln(), terms[1].ln(), log_s, f64::NEG_INFINITY],
        vec![terms[0].ln()],
        vec![0, 0],
    )
}

fn impossible(r: &PartResults, b: &PartBatch) -> String {
    match r.check_answers(b) {
        Err(e @ ResultsError::Impossible { .. }) => e.to_string(),
        other => panic!("{r:?} should be impossible for {b:?}, got {other:?}"),
    }
}

#[test]
fn results_answer_only_the_batch_they_were_asked() {
    let (b, r) = (batch(), results());
    assert_eq!(r.check_answers(&b), Ok(()));
    let unanswered = |r: &PartResults, b: &PartBatch| match r.check_answers(b) {
        Err(e @ ResultsError::Unanswered(_)) => e.to_string(),
        other => panic!("{r:?} should not answer {b:?}, got {other:?}"),
    };
    let mut other = r.clone();
    other.batch = 10;
    assert!(unanswered(&other, &b).contains("batch 10"));
    // A valid message from a worker with another class setup.
    let three = PartResults::new(9, 3, 2, vec![-1.0], vec![-1.0; 6], vec![], vec![]);
    assert!(decode::<PartResults>(&encode(&three)).is_ok());
    assert!(unanswered(&three, &b).contains("3 classes"));
    let mut short = r.clone();
    short.log_value.push(-2.0);
    unanswered(&short, &b);
    let mut no_clamped = r.clone();
    no_clamped.log_clamped.clear();
    assert!(unanswered(&no_clamped, &b).contains("clamped"));
    let mut no_mpe = r.clone();
    no_mpe.mpe_log_value.clear();
    no_mpe.mpe_assignment.clear();
    assert!(unanswered(&no_mpe, &b).contains("MPE"));
    // What was not asked for need not come.
    let mut lean = b.clone();
    lean.want_clamped = false;
    lean.want_mpe = false;
    no_mpe.log_clamped.clear();
    assert_eq!(no_mpe.check_answers(&lean), Ok(()));
}

/// Results of the right shape whose values no template SPN gives for the
/// batch's place values are refused, each with the bound it breaks; the
/// aggregator would otherwise cache them and publish what they make.
#[test]
fn results_no_template_spn_gives_are_impossible() {
    let (b, r) = (batch(), results());
    let with = |f: &dyn Fn(&mut PartResults)| {
        let mut r = r.clone();
        f(&mut r);
        r
    };
    // NaN and +inf are no log-probabilities, wherever they are.
    for bad in [f64::NAN, f64::INFINITY] {
        assert!(impossible(&with(&|r| r.log_value[0] = bad), &b).contains("NaN or +inf"));
        assert!(impossible(&with(&|r| r.log_clamped[1] = bad), &b).contains("NaN or +inf"));
        assert!(impossible(&with(&|r| r.mpe_log_value[0] = bad), &b).contains("NaN or +inf"));
    }
    // log S above the largest the place values allow (-1 + 0), by a huge
    // amount or just past the tolerance; at the bound itself it is taken.
    let e = impossible(&with(&|r| r.log_value[0] = 1e308), &b);
    assert!(
        e.contains("part 0 of batch 9") && e.contains("above -1"),
        "{e}"
    );
    let past = -1.0 + 2.0 * RESULT_ABS_TOLERANCE;
    impossible(&with(&|r| r.log_value[0] = past), &b);
    // A clamped value above the unclamped total, beyond the tolerance.
    let e = impossible(&with(&|r| r.log_clamped[0] = r.log_value[0] + 0.01), &b);
    assert!(e.contains("more than log S"), "{e}");
    // A class with no probability in its slot stays impossible clamped.
    let e = impossible(&with(&|r| r.log_clamped[3] = -5.0), &b);
    assert!(e.contains("slot 1 clamped to class 1"), "{e}");
    // An MPE above what its own assignment's place values allow.
    let e = impossible(&with(&|r| r.mpe_log_value[0] = -0.5), &b);
    assert!(e.contains("MPE value -0.5 is above -1"), "{e}");
    let e = impossible(&with(&|r| r.mpe_assignment[1] = 1), &b);
    assert!(e.contains("own assignment"), "{e}");
    // Rounding is not refused.
    let nudged = with(&|r| {
        r.log_value[0] += 1e-9;
        r.log_clamped[0] -= 1e-9;
    });
    assert_eq!(nudged.check_answers(&b), Ok(()));
    // All of it passes `validate`: only `check_answers` can know.
    for r in [
        with(&|r| r.log_value[0] = 1e308),
        with(&|r| r.mpe_log_value[0] = -0.5),
    ] {
        assert!(decode::<PartResults>(&encode(&r)).is_ok());
    }
}

/// Where every place value is finite and close enough to the others,
/// `log S` and the clamped values are bounded from below too: `-inf`, or
/// a clamped row that adds up to less than `log S`, is refused there and
/// only there.
#[test]
fn results_are_bounded_below_within_the_exact_spread() {
    // Two placeholders (every value 0): S = sum_y P(y) = 1 for any weights.
    let b = PartBatch::new(4, Name::new("pair").unwrap(), 2, 2, vec![0.0; 4]);
    let q = [0.7f64, 0.3];
    let ok = PartResults::new(
        4,
        2,
        2,
        vec![0.0],
        vec![q[0].ln(), q[1].ln(), q[0].ln(), q[1].ln()],
        vec![(q[0] * q[0]).ln()],
        vec![0, 0],
    );
    assert_eq!(ok.check_answers(&b), Ok(()));
    let mut gone = ok.clone();
    gone.log_value[0] = f64::NEG_INFINITY;
    gone.log_clamped.fill(f64::NEG_INFINITY);
    gone.mpe_log_value[0] = f64::NEG_INFINITY;
    assert!(impossible(&gone, &b).contains("below 0"));
    let mut thin = ok.clone();
    thin.log_clamped[2] -= 1.0;
    assert!(impossible(&thin, &b).contains("less than log S"));
    // An MPE above log S (uniform weights, each slot's class 1 e^-1 as
    // likely as its class 0: log S = ln 1/4 + 2 ln(1 + 1/e)).
    let soft = PartBatch::new(
        6,
        Name::new("pair").unwrap(),
        2,
        2,
        vec![0.0, -1.0, 0.0, -1.0],
    );
    let (a, z) = (0.25f64.ln(), (1.0 + (-1.0f64).exp()).ln());
    let mut over = PartResults::new(
        6,
        2,
        2,
        vec![a + 2.0 * z],
        vec![a + z, a - 1.0 + z, a + z, a - 1.0 + z],
        vec![a],
        vec![0, 0],
    );
    assert_eq!(over.check_answers(&soft), Ok(()));
    over.mpe_log_value[0] = -0.5;
    let e = impossible(&over, &soft);
    assert!(e.contains("above log S"), "{e}");
    // Past the spread (one class 1000 nats below the other), the engine
    // may drop channels: a probability of 0 can be the true answer of a
    // template with weights of 0, and is taken.
    let far = PartBatch::new(
        5,
        Name::new("pair").unwrap(),
        2,
        2,
        vec![0.0, -1000.0, 0.0, 0.0],
    );
    const { assert!(1000.0 > RESULT_EXACT_SPREAD) };
    let mut zero = gone.clone();
    zero.batch = 5;
    assert_eq!(zero.check_answers(&far), Ok(()));
    // A clamp leaves out the other classes' share of the mixture, which
    // the values do not tell (0 with weights of 0): no bound from below,
    // even where the values allowed are all 0.
    let mut clamped = b.clone();
    clamped.clamps = vec![0, u32::MAX];
    let mut zero = gone.clone();
    zero.batch = 4;
    zero.log_clamped = vec![f64::NEG_INFINITY; 4];
    assert_eq!(zero.check_answers(&clamped), Ok(()));
    assert!(impossible(&zero, &b).contains("below 0"));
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

/// A public message with a non-finite number fails its own validation:
/// JSON has no NaN or infinity (`serde_json` writes `null`), so its
/// readers would refuse it or read another value. A publisher that validates first (the
/// aggregator does) never sends such a message; what validates decodes.
#[test]
fn public_messages_with_non_finite_numbers_do_not_validate() {
    fn refused<M: Public + PartialEq + std::fmt::Debug>(m: &M) {
        assert!(m.validate().is_err(), "{m:?} validates");
        // Refused, or read back as another message (a `null` threshold
        // is none at all).
        let back = decode_json::<M>(&encode_json(m));
        assert!(
            back.as_ref().ok() != Some(m),
            "{m:?} reads back as {back:?}"
        );
    }
    fn taken<M: Public + PartialEq + std::fmt::Debug>(m: &M) {
        assert_eq!(m.validate(), Ok(()));
        assert_eq!(&decode_json::<M>(&encode_json(m)).unwrap(), m);
    }
    let novelty = Novelty::new(3.0, -120.0, -130.0, 10, Some(-0.5));
    taken(&novelty);
    for bad in [f64::NEG_INFINITY, f64::INFINITY, f64::NAN] {
        // The map's log P(x) of results that were all -inf, say.
        refused(&Novelty::new(3.0, bad, -130.0, 10, Some(-0.5)));
        refused(&Novelty::new(3.0, -120.0, bad, 10, None));
        refused(&Novelty::new(3.0, -120.0, -130.0, 10, Some(bad)));
        let mut graph = GraphView::new(
            1.0,
            vec![
                GraphNode::new(1, NodeKind::Place, 0.0, 0.0),
                GraphNode::new(2, NodeKind::Placeholder, 0.8, 0.0),
            ],
            vec![(1, 2)],
        );
        taken(&graph);
        graph.nodes[1].y = bad;
        refused(&graph);
        let node = |p: f64| {
            NodeSemantics::new(
                1,
                NodeKind::Place,
                0.0,
                0.0,
                [("CR".to_string(), p), ("DW".to_string(), 1.0 - p)].into(),
                "CR".into(),
                Some([("CR".to_string(), 0.5), ("DW".to_string(), 0.5)].into()),
                2.0,
            )
        };
        taken(&node(0.25));
        refused(&node(bad));
    }
    // Marginals of an aggregation that had nothing to weigh: all zero.
    let mut zero = NodeSemantics::new(
        1,
        NodeKind::Placeholder,
        0.0,
        0.0,
        [("CR".to_string(), 0.0), ("DW".to_string(), 0.0)].into(),
        "CR".into(),
        None,
        2.0,
    );
    refused(&zero);
    zero.posterior.insert("DW".into(), 1.0);
    taken(&zero);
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

#[test]
fn part_checks_of_mismatched_sizes_are_errors_not_panics() {
    use toponet_proto::aggregator_to_template_worker::check_part;
    let lv = [0.0; 4];
    assert_eq!(check_part(&lv, &[], 2, 0.0, &[], None), Ok(()));
    assert!(check_part(&lv, &[], 3, 0.0, &[], None).is_err());
    assert!(check_part(&lv, &[0], 2, 0.0, &[], None).is_err());
    assert!(check_part(&lv, &[], 2, 0.0, &[0.0; 6], None).is_err());
    assert!(check_part(&lv, &[], 2, -1.0, &[], Some((-1.0, &[0]))).is_err());
}
