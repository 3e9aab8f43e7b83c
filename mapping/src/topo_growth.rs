//! Online growth of the topological graph from the robot's poses and the
//! occupancy it has seen (DESIGN.md section 5).
//!
//! Places sit on a square lattice (0.8 m by default): a lattice point becomes
//! a place when the robot comes within `reach_radius` of it, at the robot's
//! position then (the lattice point is its *anchor*). A new place is joined
//! to each of its eight lattice neighbours that is already a node and in
//! free line of sight, so a node has at most one edge per 45-degree view
//! (one per lattice direction). A neighbour that is not a node yet becomes a
//! placeholder when its lattice point is known free and in free line of
//! sight: reachable, unexplored, next to known free space. When the robot
//! reaches a placeholder it becomes a place with the same id.
//!
//! Pure: the occupancy comes in as any [`OccupancyMap`] (the rolling grid,
//! or a [`GridPatch`] of it shipped over the wire); no I/O, no clocks.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use crate::polar::{CellState, OccupancyMap};
use crate::raycast::GridRay;

/// Default lattice spacing (m).
pub const LATTICE_SPACING: f64 = 0.8;

/// A lattice point, in lattice steps from the origin.
pub type LatticePoint = (i64, i64);

/// The eight lattice directions, counter-clockwise from +x (one per view).
pub const DIRECTIONS: [(i64, i64); 8] = [
    (1, 0),
    (1, 1),
    (0, 1),
    (-1, 1),
    (-1, 0),
    (-1, -1),
    (0, -1),
    (1, -1),
];

/// Parameters of graph growth.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GrowthConfig {
    /// Lattice spacing (m).
    pub spacing: f64,
    /// A lattice point is reached when the robot is this close (m).
    pub reach_radius: f64,
    /// A line of sight is free when no cell along it is occupied and at
    /// least this fraction of them is known free.
    pub min_free_fraction: f64,
}

impl Default for GrowthConfig {
    fn default() -> Self {
        GrowthConfig {
            spacing: LATTICE_SPACING,
            reach_radius: 0.4,
            min_free_fraction: 0.6,
        }
    }
}

/// Why growth refused a configuration or a place.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GrowthError {
    /// A configuration field is out of range.
    #[error("invalid growth configuration: {0}")]
    Config(String),
    /// The position is not finite or not near the lattice point.
    #[error("position ({0}, {1}) is not within reach of lattice point {2:?}")]
    OutOfReach(f64, f64, LatticePoint),
    /// The lattice point is already a place.
    #[error("lattice point {0:?} is already a place")]
    AlreadyPlace(LatticePoint),
    /// The robot's position reads occupied in the map.
    #[error("position ({0}, {1}) is occupied in the map")]
    Occupied(f64, f64),
}

/// What a node of the grown graph is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GrownKind {
    /// A place the robot has reached.
    Place,
    /// A reachable, unexplored lattice point next to known free space.
    Placeholder,
}

/// A node of the grown graph.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrownNode {
    /// Id, from 1, never reused.
    pub id: u64,
    /// Place or placeholder.
    pub kind: GrownKind,
    /// Its lattice point.
    pub anchor: LatticePoint,
    /// Position (m): where the robot was for a place, the lattice point for a placeholder.
    pub x: f64,
    /// Position (m), y.
    pub y: f64,
}

/// What one [`TopoGrowth::add_place`] changed.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GrowthDelta {
    /// The place added or promoted.
    pub place: u64,
    /// Whether it was a placeholder before.
    pub promoted: bool,
    /// Placeholders added.
    pub placeholders: Vec<u64>,
    /// Edges added, `(a, b)` with `a < b`.
    pub edges: Vec<(u64, u64)>,
}

/// The growing graph.
#[derive(Clone, Debug)]
pub struct TopoGrowth {
    config: GrowthConfig,
    nodes: BTreeMap<u64, GrownNode>,
    by_anchor: HashMap<LatticePoint, u64>,
    edges: BTreeSet<(u64, u64)>,
    next_id: u64,
}

impl TopoGrowth {
    /// An empty graph.
    pub fn new(config: GrowthConfig) -> Result<Self, GrowthError> {
        let bad = |m: &str| Err(GrowthError::Config(m.into()));
        if !(config.spacing.is_finite() && config.spacing > 0.0) {
            return bad("spacing must be positive");
        }
        if !(config.reach_radius > 0.0 && config.reach_radius <= config.spacing / 2.0) {
            return bad("reach_radius must be in (0, spacing / 2]");
        }
        if !(0.0..=1.0).contains(&config.min_free_fraction) {
            return bad("min_free_fraction must be in [0, 1]");
        }
        Ok(TopoGrowth {
            config,
            nodes: BTreeMap::new(),
            by_anchor: HashMap::new(),
            edges: BTreeSet::new(),
            next_id: 1,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GrowthConfig {
        &self.config
    }

    /// The nearest lattice point to (x, y).
    pub fn nearest(&self, x: f64, y: f64) -> LatticePoint {
        let s = self.config.spacing;
        ((x / s).round() as i64, (y / s).round() as i64)
    }

    /// The position (m) of lattice point `p`.
    pub fn position(&self, p: LatticePoint) -> (f64, f64) {
        let s = self.config.spacing;
        (p.0 as f64 * s, p.1 as f64 * s)
    }

    /// The lattice point the robot at (x, y) reaches, if it is not a place yet.
    pub fn reached(&self, x: f64, y: f64) -> Option<LatticePoint> {
        if !(x.is_finite() && y.is_finite()) || x.abs() > 1e9 || y.abs() > 1e9 {
            return None;
        }
        let p = self.nearest(x, y);
        let (px, py) = self.position(p);
        let near = (x - px).hypot(y - py) <= self.config.reach_radius;
        let is_place = self
            .by_anchor
            .get(&p)
            .is_some_and(|id| self.nodes[id].kind == GrownKind::Place);
        (near && !is_place).then_some(p)
    }

    /// Makes lattice point `p` a place at the robot's position (x, y),
    /// reading free space from `map`: joins it to neighbour nodes in free
    /// line of sight and adds placeholders at free neighbour points.
    pub fn add_place<M: OccupancyMap + ?Sized>(
        &mut self,
        p: LatticePoint,
        x: f64,
        y: f64,
        map: &M,
    ) -> Result<GrowthDelta, GrowthError> {
        let (px, py) = self.position(p);
        if !(x.is_finite() && y.is_finite()) || (x - px).hypot(y - py) > self.config.reach_radius {
            return Err(GrowthError::OutOfReach(x, y, p));
        }
        if state_at(map, x, y) == CellState::Occupied {
            return Err(GrowthError::Occupied(x, y));
        }
        let mut delta = GrowthDelta::default();
        let id = match self.by_anchor.get(&p).copied() {
            Some(id) if self.nodes[&id].kind == GrownKind::Place => {
                return Err(GrowthError::AlreadyPlace(p));
            }
            Some(id) => {
                delta.promoted = true;
                id
            }
            None => self.fresh_id(),
        };
        self.insert(GrownNode {
            id,
            kind: GrownKind::Place,
            anchor: p,
            x,
            y,
        });
        delta.place = id;
        for (dx, dy) in DIRECTIONS {
            let q = (p.0 + dx, p.1 + dy);
            match self.by_anchor.get(&q).copied() {
                Some(other) => {
                    let n = self.nodes[&other];
                    if self.line_of_sight(map, (x, y), (n.x, n.y)) && self.add_edge(id, other) {
                        delta.edges.push(ordered(id, other));
                    }
                }
                None => {
                    let (qx, qy) = self.position(q);
                    if state_at(map, qx, qy) == CellState::Free
                        && self.line_of_sight(map, (x, y), (qx, qy))
                    {
                        let ph = self.fresh_id();
                        self.insert(GrownNode {
                            id: ph,
                            kind: GrownKind::Placeholder,
                            anchor: q,
                            x: qx,
                            y: qy,
                        });
                        self.add_edge(id, ph);
                        delta.placeholders.push(ph);
                        delta.edges.push(ordered(id, ph));
                    }
                }
            }
        }
        Ok(delta)
    }

    /// The nodes by id.
    pub fn nodes(&self) -> &BTreeMap<u64, GrownNode> {
        &self.nodes
    }

    /// Node `id`.
    pub fn node(&self, id: u64) -> Option<&GrownNode> {
        self.nodes.get(&id)
    }

    /// The edges, `(a, b)` with `a < b`, ascending.
    pub fn edges(&self) -> &BTreeSet<(u64, u64)> {
        &self.edges
    }

    /// Whether the segment from `a` to `b` is free: no occupied cell on it
    /// and at least `min_free_fraction` of its cells known free.
    pub fn line_of_sight<M: OccupancyMap + ?Sized>(
        &self,
        map: &M,
        a: (f64, f64),
        b: (f64, f64),
    ) -> bool {
        let (gx, gy) = map.world_to_grid(a.0, a.1);
        let (hx, hy) = map.world_to_grid(b.0, b.1);
        let (dx, dy) = (hx - gx, hy - gy);
        let len = dx.hypot(dy);
        if !len.is_finite() || len > 1e6 {
            return false;
        }
        if len == 0.0 {
            return state_at(map, a.0, a.1) != CellState::Occupied;
        }
        let (mut cells, mut free) = (0usize, 0usize);
        for c in GridRay::new(gx, gy, dx / len, dy / len, len) {
            cells += 1;
            match map.state(c.i, c.j) {
                CellState::Occupied => return false,
                CellState::Free => free += 1,
                CellState::Unknown => {}
            }
        }
        cells > 0 && free as f64 >= self.config.min_free_fraction * cells as f64
    }

    fn fresh_id(&mut self) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    fn insert(&mut self, n: GrownNode) {
        self.by_anchor.insert(n.anchor, n.id);
        self.nodes.insert(n.id, n);
    }

    fn add_edge(&mut self, a: u64, b: u64) -> bool {
        a != b && self.edges.insert(ordered(a, b))
    }
}

fn ordered(a: u64, b: u64) -> (u64, u64) {
    (a.min(b), a.max(b))
}

fn state_at<M: OccupancyMap + ?Sized>(map: &M, x: f64, y: f64) -> CellState {
    let (gx, gy) = map.world_to_grid(x, y);
    if !(gx.is_finite() && gy.is_finite()) || gx.abs() > 1e15 || gy.abs() > 1e15 {
        return CellState::Unknown;
    }
    map.state(gx.floor() as i64, gy.floor() as i64)
}

/// A square, axis-aligned patch of an occupancy map: what the topo-mapper
/// receives around a new place.
#[derive(Clone, Debug, PartialEq)]
pub struct GridPatch {
    origin_x: f64,
    origin_y: f64,
    resolution: f64,
    side: usize,
    cells: Vec<CellState>,
}

impl GridPatch {
    /// Cells a side of the patch covering `± half_extent` at `resolution`
    /// (what [`GridPatch::from_map`] makes, up to its cap of 4096).
    pub fn side_for(half_extent: f64, resolution: f64) -> usize {
        (2.0 * half_extent.max(0.0) / resolution).ceil() as usize
    }

    /// The patch of `map` covering `(cx, cy) ± half_extent` at the map's
    /// resolution (the map must be axis-aligned: yaw 0).
    pub fn from_map<M: OccupancyMap + ?Sized>(map: &M, cx: f64, cy: f64, half_extent: f64) -> Self {
        let res = map.resolution();
        let side = Self::side_for(half_extent, res).min(4096);
        let (gx, gy) = map.world_to_grid(cx - half_extent, cy - half_extent);
        let (i0, j0) = (gx.floor() as i64, gy.floor() as i64);
        // The patch's corner is the corner of map cell (i0, j0).
        let origin_x = cx - half_extent - (gx - i0 as f64) * res;
        let origin_y = cy - half_extent - (gy - j0 as f64) * res;
        let mut cells = Vec::with_capacity(side * side);
        for j in 0..side as i64 {
            for i in 0..side as i64 {
                // Saturating: a centre far outside any map reads unknown, never overflows.
                cells.push(map.state(i0.saturating_add(i), j0.saturating_add(j)));
            }
        }
        GridPatch {
            origin_x,
            origin_y,
            resolution: res,
            side,
            cells,
        }
    }

    /// A patch from its parts; `None` unless there are `side * side` cells
    /// and the resolution is positive and finite.
    pub fn from_cells(
        origin_x: f64,
        origin_y: f64,
        resolution: f64,
        side: usize,
        cells: Vec<CellState>,
    ) -> Option<Self> {
        let ok = origin_x.is_finite()
            && origin_y.is_finite()
            && resolution.is_finite()
            && resolution > 0.0
            && side.checked_mul(side) == Some(cells.len());
        ok.then_some(GridPatch {
            origin_x,
            origin_y,
            resolution,
            side,
            cells,
        })
    }

    /// Lower-left corner (m).
    pub fn origin(&self) -> (f64, f64) {
        (self.origin_x, self.origin_y)
    }

    /// Cells per side.
    pub fn side(&self) -> usize {
        self.side
    }

    /// The cells, index `j * side + i`.
    pub fn cells(&self) -> &[CellState] {
        &self.cells
    }
}

impl OccupancyMap for GridPatch {
    fn resolution(&self) -> f64 {
        self.resolution
    }

    fn world_to_grid(&self, x: f64, y: f64) -> (f64, f64) {
        (
            (x - self.origin_x) / self.resolution,
            (y - self.origin_y) / self.resolution,
        )
    }

    fn state(&self, i: i64, j: i64) -> CellState {
        let n = self.side as i64;
        if i < 0 || j < 0 || i >= n || j >= n {
            return CellState::Unknown;
        }
        self.cells[(j * n + i) as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 0.1 m map, free inside the box `[-2, 6] x [-2, 2]`, walls on its
    /// border, with an inner wall at x = 2.0 for y > -0.2 (a door below).
    struct Room;

    impl OccupancyMap for Room {
        fn resolution(&self) -> f64 {
            0.1
        }
        fn world_to_grid(&self, x: f64, y: f64) -> (f64, f64) {
            (x / 0.1, y / 0.1)
        }
        fn state(&self, i: i64, j: i64) -> CellState {
            let (x, y) = ((i as f64 + 0.5) * 0.1, (j as f64 + 0.5) * 0.1);
            if !(-2.0..6.0).contains(&x) || !(-2.0..2.0).contains(&y) {
                CellState::Unknown
            } else if !(-1.9..=5.9).contains(&x)
                || !(-1.9..=1.9).contains(&y)
                || (i == 20 && y > -0.2)
            {
                CellState::Occupied
            } else {
                CellState::Free
            }
        }
    }

    fn grow() -> TopoGrowth {
        TopoGrowth::new(GrowthConfig::default()).unwrap()
    }

    #[test]
    fn the_first_place_gets_a_placeholder_per_free_view() {
        let mut g = grow();
        assert_eq!(g.reached(0.1, -0.1), Some((0, 0)));
        assert_eq!(
            g.reached(0.4, 0.4),
            None,
            "too far from every lattice point"
        );
        let d = g.add_place((0, 0), 0.1, -0.1, &Room).unwrap();
        assert_eq!(d.place, 1);
        assert!(!d.promoted);
        assert_eq!(d.placeholders.len(), 8);
        assert_eq!(d.edges.len(), 8);
        assert_eq!(g.node(1).unwrap().kind, GrownKind::Place);
        assert_eq!(g.reached(0.0, 0.0), None, "already a place");
    }

    #[test]
    fn reaching_a_placeholder_promotes_it_and_links_its_views() {
        let mut g = grow();
        g.add_place((0, 0), 0.0, 0.0, &Room).unwrap();
        let east = g.by_anchor[&(1, 0)];
        let d = g.add_place((1, 0), 0.8, 0.05, &Room).unwrap();
        assert!(d.promoted);
        assert_eq!(d.place, east);
        // Its other neighbours towards the wall at x = 2 are still free (x = 1.6).
        for (a, b) in g.edges() {
            assert!(a < b);
        }
        // At most one edge per view: every edge joins lattice neighbours.
        for &(a, b) in g.edges() {
            let (na, nb) = (g.node(a).unwrap().anchor, g.node(b).unwrap().anchor);
            assert!((na.0 - nb.0).abs() <= 1 && (na.1 - nb.1).abs() <= 1 && na != nb);
        }
        let deg = g
            .edges()
            .iter()
            .filter(|e| e.0 == east || e.1 == east)
            .count();
        assert!(deg <= 8);
    }

    #[test]
    fn walls_block_edges_and_placeholders() {
        let mut g = grow();
        // (2, 1) is at x = 1.6; its east neighbours (3, *) at x = 2.4 lie behind the wall at 2.0.
        g.add_place((2, 1), 1.6, 0.8, &Room).unwrap();
        for n in g.nodes().values() {
            assert!(
                n.anchor.0 <= 2,
                "placeholder behind the wall at {:?}",
                n.anchor
            );
        }
        // Below the door's top (y < -0.2) the way east is open.
        let d = g.add_place((2, -1), 1.6, -0.8, &Room).unwrap();
        assert!(
            d.placeholders
                .iter()
                .any(|id| g.node(*id).unwrap().anchor == (3, -1))
        );
        assert!(!g.line_of_sight(&Room, (1.6, 0.8), (2.4, 0.8)));
        assert!(g.line_of_sight(&Room, (1.6, -0.8), (2.4, -0.8)));
    }

    #[test]
    fn bad_places_are_errors() {
        let mut g = grow();
        assert!(matches!(
            g.add_place((0, 0), 0.5, 0.0, &Room),
            Err(GrowthError::OutOfReach(..))
        ));
        assert!(matches!(
            g.add_place((5, 0), 4.0, f64::NAN, &Room),
            Err(GrowthError::OutOfReach(..))
        ));
        assert!(matches!(
            g.add_place((0, 2), 0.0, 1.95, &Room),
            Err(GrowthError::Occupied(..))
        ));
        g.add_place((0, 0), 0.0, 0.0, &Room).unwrap();
        assert!(matches!(
            g.add_place((0, 0), 0.0, 0.0, &Room),
            Err(GrowthError::AlreadyPlace(_))
        ));
        assert_eq!(g.reached(f64::INFINITY, 0.0), None);
        assert!(
            TopoGrowth::new(GrowthConfig {
                reach_radius: 0.5,
                ..GrowthConfig::default()
            })
            .is_err()
        );
    }

    #[test]
    fn a_patch_reads_like_its_map() {
        let p = GridPatch::from_map(&Room, 1.63, -0.41, 1.5);
        assert_eq!(p.side(), 30);
        for &(x, y) in &[
            (1.0, 0.0),
            (2.05, 0.5),
            (2.05, -1.0),
            (0.5, -1.85),
            (2.9, 0.9),
        ] {
            assert_eq!(state_at(&p, x, y), state_at(&Room, x, y), "at ({x}, {y})");
        }
        assert_eq!(
            state_at(&p, 5.0, 0.0),
            CellState::Unknown,
            "outside the patch"
        );
        let g = grow();
        assert_eq!(
            g.line_of_sight(&p, (1.6, 0.8), (2.4, 0.8)),
            g.line_of_sight(&Room, (1.6, 0.8), (2.4, 0.8))
        );
        let back = GridPatch::from_cells(
            p.origin().0,
            p.origin().1,
            0.1,
            p.side(),
            p.cells().to_vec(),
        );
        assert_eq!(back.as_ref(), Some(&p));
        assert!(GridPatch::from_cells(0.0, 0.0, 0.1, 3, vec![CellState::Free; 8]).is_none());
    }

    #[test]
    fn a_patch_far_outside_the_map_is_unknown_not_a_panic() {
        for (x, y) in [(1e300, 0.0), (0.0, -1e300), (9.2e17, 9.2e17)] {
            let p = GridPatch::from_map(&Room, x, y, 0.5);
            assert!(
                p.cells().iter().all(|&c| c == CellState::Unknown),
                "({x}, {y})"
            );
        }
    }
}
