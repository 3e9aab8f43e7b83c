//! Writes the seed corpus `fuzz/seeds/<target>/`: a few valid messages of
//! each type (internal ones as whole frames and as bare bodies, public
//! ones as the documented examples and their compact re-encoding).
//!
//! `cargo +nightly run --manifest-path fuzz/Cargo.toml --example gen_seeds`

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use toponet_proto::*;

fn dir(target: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds").join(target);
    fs::create_dir_all(&d).unwrap();
    d
}

fn internal<M: Internal>(target: &str, messages: &[M]) {
    let d = dir(target);
    for (i, m) in messages.iter().enumerate() {
        let frame = encode(m);
        decode::<M>(&frame).expect("seed must decode");
        fs::write(d.join(format!("frame-{i}")), &frame).unwrap();
        fs::write(d.join(format!("body-{i}")), &frame[2..]).unwrap();
    }
}

fn public<M: Public>(target: &str, example: Option<&str>, messages: &[M]) {
    let d = dir(target);
    if let Some(name) = example {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../proto/src/examples")
            .join(name);
        let text = fs::read(&path).unwrap();
        let m = decode_json::<M>(&text).expect("documented example must decode");
        fs::write(d.join("example.json"), &text).unwrap();
        fs::write(d.join("example-compact.json"), encode_json(&m)).unwrap();
    }
    for (i, m) in messages.iter().enumerate() {
        let bytes = encode_json(m);
        decode_json::<M>(&bytes).expect("seed must decode");
        fs::write(d.join(format!("m-{i}.json")), bytes).unwrap();
    }
}

fn polar(k: usize) -> Vec<u8> {
    (0..POLAR_CELLS).map(|i| ((i / (k + 1)) % 3) as u8).collect()
}

fn dist(pairs: &[(&str, f64)]) -> ClassDistribution {
    pairs.iter().map(|&(k, v)| (k.to_string(), v)).collect()
}

fn main() {
    internal(
        "polar_request",
        &[
            PolarRequest::new(0.0, 0.0, 0.0, 0.0),
            PolarRequest::new(1.6, -0.8, 2.5, 1205846275.6),
            PolarRequest::new(-1e6, 1e6, 10.0, -1.0),
            PolarRequest::new(0.8, 0.8, 2.0, 12.5).with_views(8, 0.2),
        ],
    );
    internal(
        "polar_reply",
        &[
            PolarReply::new(
                0.8,
                1.6,
                3.0,
                polar(0),
                OccupancyPatch::new(-1.0, 0.0, 0.5, 2, vec![0, 1, 2, 1]),
            ),
            PolarReply::new(
                0.0,
                0.0,
                0.0,
                polar(5),
                OccupancyPatch::new(0.0, 0.0, 0.05, 0, vec![]),
            ),
            PolarReply::new(
                0.8,
                0.8,
                12.5,
                polar(1),
                OccupancyPatch::new(0.0, 0.0, 0.5, 1, vec![1]),
            )
            .with_views(vec![polar(2), polar(3)]),
        ],
    );
    let nodes = vec![
        NodeRecord::new(1, NodeKind::Place, 0.0, 0.8, 10.5, Some(polar(0)))
            .with_views(vec![polar(4)]),
        NodeRecord::new(2, NodeKind::Placeholder, 0.8, 0.8, 10.5, None),
        NodeRecord::new(3, NodeKind::Placeholder, 0.8, 1.6, 10.5, None),
    ];
    internal(
        "graph_delta",
        &[
            GraphDelta::new(0x5eed, 3, 10.5, nodes.clone(), vec![7], vec![(1, 2), (2, 3)]),
            GraphDelta::new(1, 1, 0.0, vec![], vec![], vec![]),
            GraphDelta::new(u64::MAX, 9, 11.0, nodes[1..].to_vec(), vec![4, 5], vec![(2, 3), (1, 9)]),
        ],
    );
    internal(
        "graph_snapshot",
        &[
            GraphSnapshot::new(0x5eed, 3, 10.5, nodes.clone(), vec![(1, 2), (1, 3), (2, 3)]),
            GraphSnapshot::new(1, 0, 0.0, vec![], vec![]),
            GraphSnapshot::new(u64::MAX, 8, 2.0, nodes[1..].to_vec(), vec![(2, 3)]),
        ],
    );
    internal(
        "place_likelihoods",
        &[
            PlaceLikelihoods::new(17, 0x5eed, 4, 12.5, vec![-3.0, -1.5]),
            PlaceLikelihoods::new(1, u64::MAX, 1, 0.0, vec![f64::NEG_INFINITY, -1e9, 0.0, -250.5, 1e9]),
        ],
    );
    let name = Name::new("pair").unwrap();
    let mut clamped = PartBatch::new(
        10,
        Name::new("triple_a-1").unwrap(),
        3,
        1,
        vec![-1.0, -2.0, -3.0, 0.0, 0.0, 0.0],
    );
    clamped.clamps = vec![2, u32::MAX];
    clamped.want_mpe = false;
    internal(
        "part_batch",
        &[
            PartBatch::new(9, name.clone(), 2, 2, vec![-1.0, -2.0, 0.0, f64::NEG_INFINITY]),
            PartBatch::new(1, name, 2, 1, vec![]),
            clamped,
        ],
    );
    internal(
        "part_results",
        &[
            PartResults::new(
                9,
                2,
                2,
                vec![-1.0],
                vec![-1.5, -2.0, -1.2, -3.0],
                vec![-1.7],
                vec![0, 1],
            ),
            PartResults::new(1, 2, 1, vec![], vec![], vec![], vec![]),
            PartResults::new(
                4,
                3,
                1,
                vec![-2.0, f64::NEG_INFINITY],
                vec![],
                vec![-2.5, f64::NEG_INFINITY],
                vec![2, 0],
            ),
        ],
    );

    public(
        "scan_message",
        Some("scan.json"),
        &[
            ScanMessage::new(1.0, 0.0, 0.0, 5.0, vec![Some(1.0)]),
            ScanMessage::new(
                2.5,
                -1.5,
                0.01,
                30.0,
                vec![Some(0.5), None, Some(30.0), Some(-1.0), Some(12.25)],
            ),
        ],
    );
    public(
        "pose_message",
        Some("pose.json"),
        &[PoseMessage::new(0.0, 0.0, 0.0, 0.0), PoseMessage::new(3.5, -1e6, 1e6, -3.1)],
    );
    public(
        "node_semantics",
        Some("node_semantics.json"),
        &[NodeSemantics::new(
            4,
            NodeKind::Placeholder,
            0.8,
            0.0,
            dist(&[("CR", 0.5), ("OFFICE", 0.5)]),
            "OFFICE".into(),
            None,
            2.0,
        )],
    );
    public(
        "novelty",
        Some("novelty.json"),
        &[
            Novelty::new(1.0, 0.0, 0.0, 0, None),
            Novelty::new(2.0, -120.0, -100.0, 3, Some(-10.0)),
        ],
    );
    public(
        "graph_view",
        Some("graph.json"),
        &[
            GraphView::default(),
            GraphView::new(
                1.0,
                vec![
                    GraphNode::new(5, NodeKind::Place, 0.0, 0.0),
                    GraphNode::new(6, NodeKind::Placeholder, 0.8, 0.0),
                    GraphNode::new(9, NodeKind::Placeholder, 0.0, 0.8),
                ],
                vec![(5, 6), (5, 9)],
            ),
        ],
    );
    let counters: BTreeMap<String, u64> = [("a".to_string(), u64::MAX)].into();
    public(
        "health",
        Some("health.json"),
        &[Health::new(
            "aggregator".into(),
            "w-3".into(),
            0.0,
            0.0,
            counters,
            BTreeMap::new(),
        )],
    );
    println!("seeds written to {}", dir("").display());
}
