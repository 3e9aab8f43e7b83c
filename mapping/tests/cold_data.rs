//! The vendored COLD-Stockholm data loads and has the shape its README describes.

use toponet_mapping::{ClassSetup, Dataset};

#[test]
fn all_32_sequences_load_with_the_documented_shape() {
    let data = Dataset::open_default().unwrap();
    assert_eq!(data.floors(), &[4, 5, 6, 7]);
    assert_eq!(data.sequences().len(), 32);
    let (mut nodes, mut edges, mut listed, mut one_sided, mut dropped) = (0, 0, 0, 0, 0);
    for floor in [4, 5, 6, 7] {
        assert_eq!(data.sequences_of_floor(floor).count(), 8);
        let map = data.floor_map(floor).unwrap();
        let rooms = data.rooms(floor).unwrap();
        for seq in data.sequences_of_floor(floor) {
            let topo = &seq.topo;
            let stats = topo.stats();
            assert!(
                (98..=191).contains(&stats.nodes_in_file),
                "{}: {} nodes",
                seq.name,
                stats.nodes_in_file
            );
            assert_eq!(stats.nodes_in_file, topo.len() + stats.dropped_ids.len());
            assert_eq!(stats.class_disagreements, 0, "{}", seq.name);
            assert_eq!(stats.missing_room_entries, 0, "{}", seq.name);
            let share = stats.placeholders_in_file as f64 / stats.nodes_in_file as f64;
            assert!(
                (0.1..0.35).contains(&share),
                "{}: placeholders {share}",
                seq.name
            );
            // README: 3.2 to 3.5; measured per sequence it spans 3.13 to 3.77
            // (floor 7 is denser), so the per-sequence bound is wider and the
            // pooled figure is checked against the README's range below.
            assert!(
                (3.0..3.9).contains(&topo.mean_degree()),
                "{}: {}",
                seq.name,
                topo.mean_degree()
            );
            assert!(topo.max_degree() <= 8);
            for node in topo.nodes() {
                assert!(
                    map.is_free(node.x, node.y),
                    "{}: node {} at ({}, {}) is not on a free pixel",
                    seq.name,
                    node.id,
                    node.x,
                    node.y
                );
                assert!(toponet_mapping::classes::is_room_code(&node.class_code));
            }
            // Most places lie inside the outline of a room of their own class.
            let places: Vec<_> = topo.places().map(|(_, n)| n).collect();
            let inside = places
                .iter()
                .filter(|n| {
                    rooms
                        .room_at(n.x, n.y)
                        .is_some_and(|r| r.class_code == n.class_code)
                })
                .count();
            assert!(
                inside as f64 >= 0.7 * places.len() as f64,
                "{}: {inside}/{}",
                seq.name,
                places.len()
            );
            nodes += stats.nodes_in_file;
            edges += stats.edges_in_file;
            listed += stats.listed_ends;
            one_sided += stats.one_sided_ends;
            dropped += stats.dropped_ids.len();
        }
    }
    // Figures quoted by the data README.
    assert_eq!(listed, 16_631);
    assert_eq!(one_sided, 391);
    let pooled = 2.0 * edges as f64 / nodes as f64;
    assert!((3.2..3.5).contains(&pooled), "pooled mean degree {pooled}");
    assert!(
        dropped < 20,
        "{dropped} nodes outside the largest components"
    );
    // Every class of both setups occurs in the data.
    for setup in ClassSetup::ALL {
        for c in 0..setup.num_classes() {
            let seen = data
                .sequences()
                .iter()
                .flat_map(|s| s.topo.nodes())
                .any(|n| setup.class_of_code(&n.class_code) == Some(c));
            assert!(
                seen,
                "{setup} class {} never occurs",
                setup.name(c).unwrap()
            );
        }
    }
}
