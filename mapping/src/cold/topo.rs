//! Topological maps of COLD sequences (`nodes.dat` + `rooms.dat`):
//! places and placeholders with poses, classes and undirected lattice
//! edges, pruned to their largest connected component.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use super::{ColdError, check_room_code, read_text, room_id_class};

/// Fields per `nodes.dat` line.
const NODE_FIELDS: usize = 34;

/// One node of a topological map.
#[derive(Debug, Clone, PartialEq)]
pub struct TopoNode {
    /// Node id from the file (unique within the sequence, otherwise arbitrary).
    pub id: i64,
    /// Exploration frontier without a local observation.
    pub placeholder: bool,
    /// Place pose x (m, map frame of the floor).
    pub x: f64,
    /// Place pose y (m).
    pub y: f64,
    /// Anchor x: the node's point on the 0.8 m place lattice.
    pub anchor_x: f64,
    /// Anchor y.
    pub anchor_y: f64,
    /// Ground-truth room class code (`CR`, `1PO`, ...), see
    /// [`crate::ClassSetup::class_of_code`].
    pub class_code: String,
    /// Ground-truth room id `floor-CLASS-n` from `rooms.dat`, when listed.
    pub room_id: Option<String>,
    /// Time (s) of the robot's visit.
    pub timestamp: f64,
    /// The neighbour id listed for each 45-degree view 0..7 (as written in
    /// `nodes.dat`, before the graph is made undirected).
    pub listed_neighbours: [Option<i64>; 8],
}

/// What loading a topological map measured.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TopoMapStats {
    /// Nodes in `nodes.dat`.
    pub nodes_in_file: usize,
    /// Placeholders in `nodes.dat`.
    pub placeholders_in_file: usize,
    /// Undirected edges among all nodes of the file.
    pub edges_in_file: usize,
    /// Edge ends listed in the file.
    pub listed_ends: usize,
    /// Edge ends whose reverse is not listed.
    pub one_sided_ends: usize,
    /// Ids of nodes dropped because they lie outside the largest connected component.
    pub dropped_ids: Vec<i64>,
    /// Nodes whose `rooms.dat` class disagrees with field 8 of `nodes.dat`
    /// (zero in the vendored data; `rooms.dat` wins).
    pub class_disagreements: usize,
    /// Nodes absent from `rooms.dat` (their class comes from field 8).
    pub missing_room_entries: usize,
}

/// An undirected topological graph: the largest connected component of a
/// sequence's `nodes.dat`.
///
/// Nodes keep their file order; they are addressed by index, with
/// [`TopoMap::index_of`] translating file ids.
#[derive(Debug, Clone)]
pub struct TopoMap {
    nodes: Vec<TopoNode>,
    index: HashMap<i64, usize>,
    adjacency: Vec<Vec<usize>>,
    edges: Vec<(usize, usize)>,
    stats: TopoMapStats,
}

impl TopoMap {
    /// Loads `nodes.dat` and `rooms.dat`.
    pub fn load(
        nodes_path: impl AsRef<Path>,
        rooms_path: impl AsRef<Path>,
    ) -> Result<Self, ColdError> {
        let (nodes_path, rooms_path) = (nodes_path.as_ref(), rooms_path.as_ref());
        Self::parse(
            &read_text(nodes_path)?,
            nodes_path,
            &read_text(rooms_path)?,
            rooms_path,
        )
    }

    /// Parses the two files' text; the paths name them in errors.
    ///
    /// Field 8 of `nodes.dat` holds the same class code as the middle token
    /// of the node's `rooms.dat` room id (true of all 4,899 vendored nodes);
    /// the `rooms.dat` code is used, field 8 only for nodes it does not list.
    /// Both must be codes of the data README (`EV`, `UN` and the like are
    /// valid and mark a node of unknown class); `rooms.dat` must list at
    /// least one node.
    pub fn parse(
        nodes_text: &str,
        nodes_path: &Path,
        rooms_text: &str,
        rooms_path: &Path,
    ) -> Result<Self, ColdError> {
        let mut nodes = Vec::new();
        let mut index = HashMap::new();
        let mut lines = Vec::new();
        for (k, line) in nodes_text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let node = parse_node(line, nodes_path, k + 1)?;
            if index.insert(node.id, nodes.len()).is_some() {
                return Err(ColdError::parse(
                    nodes_path,
                    k + 1,
                    format!("duplicate node id {}", node.id),
                ));
            }
            nodes.push(node);
            lines.push(k + 1);
        }
        if nodes.is_empty() {
            return Err(ColdError::invalid(nodes_path, "no nodes"));
        }

        let mut stats = TopoMapStats {
            nodes_in_file: nodes.len(),
            placeholders_in_file: nodes.iter().filter(|n| n.placeholder).count(),
            ..TopoMapStats::default()
        };

        let mut listed = BTreeSet::new();
        for (i, node) in nodes.iter().enumerate() {
            for nb in node.listed_neighbours.iter().flatten() {
                let &j = index.get(nb).ok_or_else(|| {
                    ColdError::parse(
                        nodes_path,
                        lines[i],
                        format!("neighbour {nb} is not a node"),
                    )
                })?;
                if j == i {
                    return Err(ColdError::parse(
                        nodes_path,
                        lines[i],
                        format!("node {} lists itself as neighbour", node.id),
                    ));
                }
                listed.insert((i, j));
            }
        }

        let mut seen_rooms = vec![false; nodes.len()];
        for (k, line) in rooms_text.lines().enumerate() {
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.is_empty() {
                continue;
            }
            let fail = |m: String| ColdError::parse(rooms_path, k + 1, m);
            let [id, room] = fields.as_slice() else {
                return Err(fail(format!(
                    "expected `<node id> <room id>`, found {} fields",
                    fields.len()
                )));
            };
            let id: i64 = id
                .parse()
                .map_err(|_| fail(format!("node id {id:?} is not an integer")))?;
            let &i = index
                .get(&id)
                .ok_or_else(|| fail(format!("node {id} is not in nodes.dat")))?;
            if seen_rooms[i] {
                return Err(fail(format!("node {id} listed twice")));
            }
            seen_rooms[i] = true;
            let class = room_id_class(room)
                .ok_or_else(|| fail(format!("room id {room:?} is not floor-CLASS-n")))?;
            check_room_code(class).map_err(|m| fail(format!("room id {room:?}: {m}")))?;
            if class != nodes[i].class_code {
                stats.class_disagreements += 1;
                nodes[i].class_code = class.to_string();
            }
            nodes[i].room_id = Some(room.to_string());
        }
        if !seen_rooms.contains(&true) {
            return Err(ColdError::invalid(rooms_path, "no rooms"));
        }
        stats.missing_room_entries = seen_rooms.iter().filter(|s| !**s).count();

        stats.listed_ends = listed.len();
        stats.one_sided_ends = listed
            .iter()
            .filter(|(i, j)| !listed.contains(&(*j, *i)))
            .count();
        let undirected: BTreeSet<(usize, usize)> =
            listed.iter().map(|&(i, j)| (i.min(j), i.max(j))).collect();
        stats.edges_in_file = undirected.len();

        // Largest connected component; ties go to the one holding the earliest node.
        let mut adjacency = vec![Vec::new(); nodes.len()];
        for &(i, j) in &undirected {
            adjacency[i].push(j);
            adjacency[j].push(i);
        }
        let mut component = vec![usize::MAX; nodes.len()];
        let mut best = (0usize, 0usize);
        let mut count = 0;
        for start in 0..nodes.len() {
            if component[start] != usize::MAX {
                continue;
            }
            let mut stack = vec![start];
            component[start] = count;
            let mut size = 0;
            while let Some(u) = stack.pop() {
                size += 1;
                for &v in &adjacency[u] {
                    if component[v] == usize::MAX {
                        component[v] = count;
                        stack.push(v);
                    }
                }
            }
            if size > best.1 {
                best = (count, size);
            }
            count += 1;
        }
        let keep: Vec<bool> = component.iter().map(|&c| c == best.0).collect();
        let mut new_index = vec![usize::MAX; nodes.len()];
        let mut kept = Vec::with_capacity(best.1);
        for (i, node) in nodes.into_iter().enumerate() {
            if keep[i] {
                new_index[i] = kept.len();
                kept.push(node);
            } else {
                stats.dropped_ids.push(node.id);
            }
        }
        let edges: Vec<(usize, usize)> = undirected
            .iter()
            .filter(|(i, _)| keep[*i])
            .map(|&(i, j)| (new_index[i], new_index[j]))
            .collect();
        Ok(Self::assemble(kept, edges, stats))
    }

    fn assemble(nodes: Vec<TopoNode>, edges: Vec<(usize, usize)>, stats: TopoMapStats) -> Self {
        let index = nodes.iter().enumerate().map(|(k, n)| (n.id, k)).collect();
        let mut adjacency = vec![Vec::new(); nodes.len()];
        for &(i, j) in &edges {
            adjacency[i].push(j);
            adjacency[j].push(i);
        }
        for a in &mut adjacency {
            a.sort_unstable();
        }
        TopoMap {
            nodes,
            index,
            adjacency,
            edges,
            stats,
        }
    }

    /// The nodes, in file order.
    pub fn nodes(&self) -> &[TopoNode] {
        &self.nodes
    }

    /// Node `idx`.
    pub fn node(&self, idx: usize) -> Option<&TopoNode> {
        self.nodes.get(idx)
    }

    /// The index of the node with file id `id`.
    pub fn index_of(&self, id: i64) -> Option<usize> {
        self.index.get(&id).copied()
    }

    /// Number of nodes (places and placeholders).
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the map has no nodes (never true for a loaded map).
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Indices of the neighbours of node `idx`, ascending; empty past the end.
    pub fn neighbours(&self, idx: usize) -> &[usize] {
        self.adjacency.get(idx).map_or(&[], Vec::as_slice)
    }

    /// Undirected edges `(i, j)` with `i < j`, each once.
    pub fn edges(&self) -> &[(usize, usize)] {
        &self.edges
    }

    /// Places (nodes that are not placeholders) with their indices.
    pub fn places(&self) -> impl Iterator<Item = (usize, &TopoNode)> {
        self.nodes
            .iter()
            .enumerate()
            .filter(|(_, n)| !n.placeholder)
    }

    /// Placeholders with their indices.
    pub fn placeholders(&self) -> impl Iterator<Item = (usize, &TopoNode)> {
        self.nodes.iter().enumerate().filter(|(_, n)| n.placeholder)
    }

    /// Mean node degree.
    pub fn mean_degree(&self) -> f64 {
        2.0 * self.edges.len() as f64 / self.nodes.len().max(1) as f64
    }

    /// Largest node degree.
    pub fn max_degree(&self) -> usize {
        self.adjacency.iter().map(Vec::len).max().unwrap_or(0)
    }

    /// What loading measured, including the nodes pruned with the smaller components.
    pub fn stats(&self) -> &TopoMapStats {
        &self.stats
    }
}

fn parse_node(line: &str, path: &Path, line_no: usize) -> Result<TopoNode, ColdError> {
    let fail = |m: String| ColdError::parse(path, line_no, m);
    let f: Vec<&str> = line.split_whitespace().collect();
    if f.len() != NODE_FIELDS {
        return Err(fail(format!(
            "expected {NODE_FIELDS} fields, found {}",
            f.len()
        )));
    }
    let int = |k: usize| -> Result<i64, ColdError> {
        f[k].parse()
            .map_err(|_| fail(format!("field {k}: {:?} is not an integer", f[k])))
    };
    let real = |k: usize| -> Result<f64, ColdError> {
        f[k].parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| fail(format!("field {k}: {:?} is not a finite number", f[k])))
    };
    let placeholder = match f[1] {
        "0" => false,
        "1" => true,
        other => {
            return Err(fail(format!(
                "field 1: placeholder flag {other:?} is not 0 or 1"
            )));
        }
    };
    for k in 4..6 {
        real(k)?;
    }
    let code = f[8];
    check_room_code(code).map_err(|m| fail(format!("field 8: {m}")))?;
    let mut listed_neighbours = [None; 8];
    let mut views_seen = [false; 8];
    for t in 0..8 {
        let base = 10 + 3 * t;
        let nb = int(base)?;
        real(base + 1)?;
        let view = int(base + 2)?;
        let v = usize::try_from(view)
            .ok()
            .filter(|v| *v < 8)
            .ok_or_else(|| fail(format!("field {}: view {view} is not in 0 to 7", base + 2)))?;
        if views_seen[v] {
            return Err(fail(format!("field {}: view {v} listed twice", base + 2)));
        }
        views_seen[v] = true;
        match nb {
            -1 => {}
            nb if nb >= 0 => listed_neighbours[v] = Some(nb),
            nb => return Err(fail(format!("field {base}: neighbour id {nb} is negative"))),
        }
    }
    Ok(TopoNode {
        id: int(0)?,
        placeholder,
        x: real(2)?,
        y: real(3)?,
        anchor_x: real(6)?,
        anchor_y: real(7)?,
        class_code: code.to_string(),
        room_id: None,
        timestamp: real(9)?,
        listed_neighbours,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cold::test_dir;

    /// A node line: id, placeholder, pose, class and `(neighbour, view)` pairs.
    fn line(id: i64, ph: u8, x: f64, code: &str, t: f64, nbs: &[(i64, usize)]) -> String {
        let mut s = format!("{id} {ph} {x} 0.5 {x} 0.5 {x} 0.5 {code} {t}");
        for v in 0..8 {
            let nb = nbs.iter().find(|(_, w)| *w == v).map_or(-1, |(n, _)| *n);
            s += &format!(" {nb} 0.5 {v}");
        }
        s
    }

    fn parse(nodes: &str, rooms: &str) -> Result<TopoMap, ColdError> {
        TopoMap::parse(nodes, Path::new("nodes.dat"), rooms, Path::new("rooms.dat"))
    }

    #[test]
    fn undirected_deduplicated_largest_component() {
        let nodes = [
            line(10, 0, 0.0, "CR", 1.0, &[(20, 0)]),
            line(20, 0, 0.8, "CR", 2.0, &[(10, 4), (30, 0)]),
            line(30, 1, 1.6, "DW", 3.0, &[]), // lists nothing: edge 20-30 is one-sided
            line(40, 0, 9.0, "KT", 4.0, &[(50, 0)]),
            line(50, 0, 9.8, "KT", 5.0, &[(40, 4)]),
        ]
        .join("\n");
        let rooms = "10 4-CR-1\n20 4-CR-1\n30 4-DW-2\n40 4-KT-1\n";
        let map = parse(&nodes, rooms).unwrap();
        assert_eq!(map.len(), 3);
        assert_eq!(map.stats().dropped_ids, vec![40, 50]);
        assert_eq!(map.stats().listed_ends, 5);
        assert_eq!(map.stats().one_sided_ends, 1);
        assert_eq!(map.stats().edges_in_file, 3);
        assert_eq!(map.stats().missing_room_entries, 1);
        assert_eq!(map.edges(), &[(0, 1), (1, 2)]);
        let i30 = map.index_of(30).unwrap();
        assert_eq!(map.neighbours(i30), &[map.index_of(20).unwrap()]);
        assert!(map.node(i30).unwrap().placeholder);
        assert_eq!(map.node(i30).unwrap().room_id.as_deref(), Some("4-DW-2"));
        assert_eq!(map.places().count(), 2);
        assert!((map.mean_degree() - 4.0 / 3.0).abs() < 1e-12);
        assert_eq!(map.node(0).unwrap().listed_neighbours[0], Some(20));
    }

    #[test]
    fn rooms_dat_class_wins_over_field_8() {
        let nodes = line(1, 0, 0.0, "CR", 1.0, &[]);
        let map = parse(&nodes, "1 4-DW-1\n").unwrap();
        assert_eq!(map.nodes()[0].class_code, "DW");
        assert_eq!(map.stats().class_disagreements, 1);
    }

    #[test]
    fn malformed_topomaps_name_file_and_line() {
        let good = line(1, 0, 0.0, "CR", 1.0, &[]);
        let short = "1 0 0.0 0.5".to_string();
        let bad_flag = good.replacen("1 0 ", "1 2 ", 1);
        let bad_num = good.replacen(" 0.5 ", " x ", 1);
        let dangling = line(2, 0, 0.0, "CR", 1.0, &[(99, 3)]);
        let dup_view = line(2, 0, 0.0, "CR", 1.0, &[]).replacen(" 0.5 1", " 0.5 0", 1);
        let cases: Vec<(String, &str, &str, usize)> = vec![
            (format!("{good}\n{short}"), "", "nodes.dat", 2),
            (format!("\n{bad_flag}"), "", "nodes.dat", 2),
            (bad_num.clone(), "", "nodes.dat", 1),
            (format!("{good}\n{dangling}"), "", "nodes.dat", 2),
            (format!("{good}\n{good}"), "", "nodes.dat", 2),
            (dup_view.clone(), "", "nodes.dat", 1),
            (good.clone(), "1 4-CR-1\n7 4-CR-1\n", "rooms.dat", 2),
            (good.clone(), "1 CR\n", "rooms.dat", 1),
            (good.clone(), "\n1 4-CR-1 extra\n", "rooms.dat", 2),
            (good.clone(), "1 4-CR-1\n1 4-CR-1\n", "rooms.dat", 2),
        ];
        let dir = test_dir::fresh("topo");
        for (nodes, rooms, file, line) in cases {
            std::fs::write(dir.join("nodes.dat"), &nodes).unwrap();
            std::fs::write(dir.join("rooms.dat"), rooms).unwrap();
            let err = TopoMap::load(dir.join("nodes.dat"), dir.join("rooms.dat")).unwrap_err();
            assert_eq!(err.line(), Some(line), "{nodes} / {rooms}: {err}");
            assert!(err.path().ends_with(file), "{err}");
        }
        std::fs::write(dir.join("nodes.dat"), "\n\n").unwrap();
        assert!(TopoMap::load(dir.join("nodes.dat"), dir.join("rooms.dat")).is_err());
    }

    /// Writes the two files to a fresh directory and loads them.
    fn load(nodes: &str, rooms: &str) -> Result<TopoMap, ColdError> {
        let dir = test_dir::fresh("topo");
        std::fs::write(dir.join("nodes.dat"), nodes).unwrap();
        std::fs::write(dir.join("rooms.dat"), rooms).unwrap();
        TopoMap::load(dir.join("nodes.dat"), dir.join("rooms.dat"))
    }

    #[test]
    fn room_ids_with_codes_cold_does_not_define_are_errors() {
        let nodes = [
            line(1, 0, 0.0, "CR", 1.0, &[(2, 0)]),
            line(2, 0, 0.8, "CR", 2.0, &[(3, 0)]),
            line(3, 0, 1.6, "CR", 3.0, &[]),
        ]
        .join("\n");
        for room in ["7-XYZ-1", "7-cr-1", "7-OFFICE-1"] {
            let rooms = format!("1 7-CR-1\n\n3 {room}\n");
            let err = load(&nodes, &rooms).unwrap_err();
            assert_eq!(err.line(), Some(3), "{room}: {err}");
            assert!(err.path().ends_with("rooms.dat"), "{err}");
            let code = room.split('-').nth(1).unwrap();
            let msg = err.to_string();
            assert!(msg.contains("rooms.dat:3: "), "{msg}");
            assert!(msg.contains(&format!("class code {code:?}")), "{msg}");
            assert!(msg.contains("known: DW, CR, 1PO"), "{msg}");
        }
        // Known codes outside a class setup stay valid: unknown class.
        let rooms = "1 7-EV-1\n2 7-UN-1\n3 7-KT-1\n";
        let map = load(&nodes, rooms).unwrap();
        for node in map.nodes() {
            assert_eq!(crate::ClassSetup::Six.class_of_code(&node.class_code), None);
        }
        assert_eq!(map.nodes()[2].class_code, "KT");
    }

    #[test]
    fn field_8_with_a_code_cold_does_not_define_is_an_error() {
        let good = line(1, 0, 0.0, "CR", 1.0, &[]);
        let bad = line(2, 0, 0.0, "XYZ", 1.0, &[]);
        let err = load(&format!("{good}\n{bad}"), "1 4-CR-1\n").unwrap_err();
        assert_eq!(err.line(), Some(2), "{err}");
        assert!(err.path().ends_with("nodes.dat"), "{err}");
        assert!(
            err.to_string().contains("field 8: class code \"XYZ\""),
            "{err}"
        );
        let unknown = line(2, 0, 0.0, "UN", 1.0, &[]);
        assert!(load(&format!("{good}\n{unknown}"), "1 4-CR-1\n").is_ok());
    }

    #[test]
    fn empty_rooms_dat_is_an_error_like_empty_nodes_dat() {
        let good = line(1, 0, 0.0, "CR", 1.0, &[]);
        for rooms in ["", "\n  \n"] {
            let err = load(&good, rooms).unwrap_err();
            assert_eq!(err.line(), None, "{err}");
            assert!(err.path().ends_with("rooms.dat"), "{err}");
            assert!(err.to_string().ends_with("rooms.dat: no rooms"), "{err}");
        }
        let err = load("\n", "1 4-CR-1\n").unwrap_err();
        assert!(err.to_string().ends_with("nodes.dat: no nodes"), "{err}");
    }

    #[test]
    fn a_view_listed_twice_names_file_line_and_field() {
        let good = line(1, 0, 0.0, "CR", 1.0, &[]);
        // The second triple (fields 13..15) repeats view 0.
        let dup = line(2, 0, 0.0, "CR", 1.0, &[]).replacen(" 0.5 1", " 0.5 0", 1);
        let err = load(&format!("{good}\n{dup}"), "1 4-CR-1\n").unwrap_err();
        assert_eq!(err.line(), Some(2), "{err}");
        assert!(err.path().ends_with("nodes.dat"), "{err}");
        assert!(
            err.to_string()
                .ends_with("nodes.dat:2: field 15: view 0 listed twice"),
            "{err}"
        );
    }

    #[test]
    fn a_view_out_of_range_says_0_to_7() {
        for view in ["8", "9", "-1"] {
            let bad = line(1, 0, 0.0, "CR", 1.0, &[]).replacen(
                " -1 0.5 0 ",
                &format!(" -1 0.5 {view} "),
                1,
            );
            let err = load(&bad, "1 4-CR-1\n").unwrap_err();
            assert_eq!(err.line(), Some(1), "{err}");
            assert!(
                err.to_string()
                    .ends_with(&format!("field 12: view {view} is not in 0 to 7")),
                "{err}"
            );
        }
    }
}
