//! Online replays recorded by `toponet demo`, read back as the held-out
//! maps of an online-style calibration (`--calibrate-on DIR`).
//!
//! `toponet eval` calibrates the aggregator's knobs on the COLD maps of
//! held-out training floors, with place values from grids raytraced in the
//! floor map. The online map is another graph (the topo-mapper's lattice)
//! with other values (grids integrated from scans); knobs chosen on
//! replays of it gained with six classes on floor 7 and were level with
//! ten (ARCHITECTURE.md, "Knobs can be chosen on online replays").
//! A recording holds, for each calibration fold (held-out floor `F`, the
//! other training floors `I`), what
//! `toponet demo --split I-F --sequence all --json DIR/F.json
//! --dump DIR/F/dump --graph DIR/F/graph` writes: every sequence of `F`
//! replayed through services running the fold's own models.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::Deserialize;
use toponet_embedded::Collected;
use toponet_embedded::score::online_values_graph;
use toponet_mapping::{ClassSetup, RoomOutlines};
use toponet_model::graph::SemanticGraph;
use toponet_proto::{GraphSnapshot, NodeKind, NodeRecord, NodeSemantics};

/// The `--json` of a recorded `toponet demo --sequence all`, as far as a
/// calibration reads it.
#[derive(Deserialize)]
struct Summary {
    classes: usize,
    split: String,
}

/// A node of a `--graph` file.
#[derive(Deserialize)]
struct GraphNode {
    id: u64,
    kind: String,
    x: f64,
    y: f64,
}

/// A `--graph` file.
#[derive(Deserialize)]
struct GraphFile {
    nodes: Vec<GraphNode>,
    edges: Vec<(u64, u64)>,
}

fn read<T: for<'de> Deserialize<'de>>(p: &Path, what: &str) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(p).with_context(|| {
        format!(
            "reading {} ({what} of the recorded online replays)",
            p.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("{}: not {what}", p.display()))
}

/// Checks that `dir` holds the recording of the fold that holds out floor
/// `held` and trains on `inner`, with `classes` classes.
pub(crate) fn check_fold(dir: &Path, held: u8, inner: &[u8], classes: usize) -> anyhow::Result<()> {
    let p = dir.join(format!("{held}.json"));
    let s: Summary = read(&p, "the --json of a `toponet demo --sequence all`")?;
    let want = crate::eval_cmd::fold_split(inner, held);
    if s.split != want || s.classes != classes {
        bail!(
            "{}: a replay of split {} with {} classes, but this calibration fold needs split {want} \
             with {classes} classes (record it with `toponet demo --split {want} --classes {classes} \
             --sequence all --json {} --dump {} --graph {}`)",
            p.display(),
            s.split,
            s.classes,
            p.display(),
            dir.join(format!("{held}/dump")).display(),
            dir.join(format!("{held}/graph")).display(),
        );
    }
    Ok(())
}

/// The files of one recorded sequence.
fn files(dir: &Path, held: u8, sequence: &str) -> (PathBuf, PathBuf) {
    (
        dir.join(format!("{held}/dump/{sequence}.json")),
        dir.join(format!("{held}/graph/{sequence}.json")),
    )
}

/// The semantic graph of one recorded sequence of floor `held`: its
/// online graph, the place values its services published, and ground truth
/// from the floor's room outlines.
pub(crate) fn recorded_graph(
    dir: &Path,
    held: u8,
    sequence: &str,
    setup: ClassSetup,
    rooms: &RoomOutlines,
) -> anyhow::Result<SemanticGraph> {
    let (dump, graph) = files(dir, held, sequence);
    let nodes: Vec<NodeSemantics> = read(&dump, "a --dump of the published semantics")?;
    let g: GraphFile = read(&graph, "a --graph of the online topological graph")?;
    let mut records = Vec::with_capacity(g.nodes.len());
    for n in &g.nodes {
        let kind = match n.kind.as_str() {
            "place" => NodeKind::Place,
            "placeholder" => NodeKind::Placeholder,
            k => bail!(
                "{}: node {} has kind '{k}' (place or placeholder)",
                graph.display(),
                n.id
            ),
        };
        records.push(NodeRecord::new(n.id, kind, n.x, n.y, 0.0, None));
    }
    // A graph read from a file, never sent: it names no mapper's graph (epoch 0).
    let snapshot = GraphSnapshot::new(0, 0, 0.0, records, g.edges);
    let collected = Collected {
        nodes: nodes.into_iter().map(|n| (n.id, n)).collect(),
        ..Collected::default()
    };
    online_values_graph(&snapshot, &collected, setup, rooms)
        .with_context(|| format!("{} with {}", graph.display(), dump.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_mapping::Dataset;
    use toponet_model::graph::{Adjacency, NodeKind as GraphKind};

    fn write(p: &Path, text: &str) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    }

    #[test]
    fn a_recording_reads_back_as_its_graph_and_values() {
        let dir = std::env::temp_dir().join(format!("toponet-recorded-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let data = Dataset::open_default().unwrap();
        let rooms = data.rooms(6).unwrap();
        // Two places and a placeholder on floor 6, at the first three
        // nodes of one of its COLD maps (so each lies in a room).
        let seq = data.sequence("floor6_cloudy_a1").unwrap();
        let at: Vec<(f64, f64)> = seq
            .topo
            .nodes()
            .iter()
            .take(3)
            .map(|n| (n.x, n.y))
            .collect();
        let local = |p: f64| {
            let others = (1.0 - p) / 5.0;
            let c = ["AT", "BA", "CR", "DW", "OFFICE", "PT"];
            let v: Vec<String> = c
                .iter()
                .map(|k| format!("\"{k}\": {}", if *k == "CR" { p } else { others }))
                .collect();
            format!("{{{}}}", v.join(", "))
        };
        let node = |id: u64, kind: &str, (x, y): (f64, f64), l: Option<String>| {
            format!(
                "{{\"id\": {id}, \"kind\": \"{kind}\", \"x\": {x}, \"y\": {y}, \"stamp\": 1.0, \
                 \"mpe\": \"CR\", \"posterior\": {}, \"local\": {}}}",
                local(0.5),
                l.unwrap_or_else(|| "null".into())
            )
        };
        write(
            &dir.join("6/dump/floor6_cloudy_a1.json"),
            &format!(
                "[{}, {}, {}]",
                node(1, "place", at[0], Some(local(0.9))),
                node(2, "place", at[1], Some(local(0.0))),
                node(3, "placeholder", at[2], None)
            ),
        );
        let graph = format!(
            "{{\"nodes\": [{{\"id\": 1, \"kind\": \"place\", \"x\": {}, \"y\": {}}}, \
             {{\"id\": 2, \"kind\": \"place\", \"x\": {}, \"y\": {}}}, \
             {{\"id\": 3, \"kind\": \"placeholder\", \"x\": {}, \"y\": {}}}], \
             \"edges\": [[1, 2], [2, 3]]}}",
            at[0].0, at[0].1, at[1].0, at[1].1, at[2].0, at[2].1
        );
        write(&dir.join("6/graph/floor6_cloudy_a1.json"), &graph);
        let g = recorded_graph(&dir, 6, "floor6_cloudy_a1", ClassSetup::Six, &rooms).unwrap();
        let n = g.nodes();
        assert_eq!(n.len(), 3);
        assert_eq!(
            n.iter().map(|n| (n.id, n.kind)).collect::<Vec<_>>(),
            [
                (1, GraphKind::Place),
                (2, GraphKind::Place),
                (3, GraphKind::Placeholder)
            ]
        );
        let cr = ClassSetup::Six.index_of_name("CR").unwrap();
        let v = n[0].log_values.as_ref().unwrap();
        assert!((v[cr] - 0.9f64.ln()).abs() < 1e-12);
        assert!((v[0] - 0.02f64.ln()).abs() < 1e-12);
        // A probability of 0 enters as the smallest positive one.
        let v = n[1].log_values.as_ref().unwrap();
        assert_eq!(v[cr], f64::MIN_POSITIVE.ln());
        assert!(n[2].log_values.is_none());
        assert_eq!(g.neighbours(1).len(), 2);
        for (i, node) in n.iter().enumerate() {
            let (x, y) = at[i];
            assert_eq!(
                node.class.map(|c| c as usize),
                toponet_embedded::score::truth_at(&rooms, ClassSetup::Six, x, y)
            );
        }

        // The fold's summary must name its split and classes.
        let summary = dir.join("6.json");
        write(&summary, "{\"classes\": 6, \"split\": \"45-6\"}");
        check_fold(&dir, 6, &[4, 5], 6).unwrap();
        let e = check_fold(&dir, 6, &[4, 5], 10).unwrap_err().to_string();
        assert!(e.contains("needs split 45-6 with 10 classes"), "{e}");
        write(&summary, "{\"classes\": 6, \"split\": \"456-7\"}");
        let e = check_fold(&dir, 6, &[4, 5], 6).unwrap_err().to_string();
        assert!(e.contains("a replay of split 456-7"), "{e}");
        // A sequence missing from the recording names its file.
        let e = recorded_graph(&dir, 6, "floor6_night_b", ClassSetup::Six, &rooms)
            .unwrap_err()
            .to_string();
        assert!(e.contains("6/dump/floor6_night_b.json"), "{e}");
        // A place without published values is an error, not a guess.
        write(
            &dir.join("6/dump/floor6_cloudy_a1.json"),
            &format!("[{}]", node(1, "place", at[0], Some(local(0.9)))),
        );
        let e = format!(
            "{:#}",
            recorded_graph(&dir, 6, "floor6_cloudy_a1", ClassSetup::Six, &rooms).unwrap_err()
        );
        assert!(e.contains("place 2 has no published local values"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
