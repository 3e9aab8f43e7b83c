//! Robot trajectories through a COLD sequence: its places in visiting
//! order along clearance-aware shortest paths on the floor map, sampled at
//! a laser-like rate, with optional odometry noise.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::cold::{FloorMap, TopoMap};
use crate::laser::standard_normal;
use crate::occupancy::Pose2;
use crate::polar::CellState;
use crate::raycast::GridRay;

/// Gaussian odometry noise, applied to each step's motion in the robot frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OdometryNoise {
    /// Translation noise std per metre travelled (along and across).
    pub trans_std_per_m: f64,
    /// Rotation noise std per radian turned.
    pub rot_std_per_rad: f64,
    /// Rotation noise std (rad) per metre travelled.
    pub rot_std_per_m: f64,
}

impl Default for OdometryNoise {
    fn default() -> Self {
        OdometryNoise {
            trans_std_per_m: 0.02,
            rot_std_per_rad: 0.02,
            rot_std_per_m: 0.01,
        }
    }
}

/// Parameters of trajectory generation.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryConfig {
    /// Walking speed (m/s).
    pub speed: f64,
    /// Samples per second.
    pub rate_hz: f64,
    /// Cell size (m) of the planning grid.
    pub planner_resolution: f64,
    /// Paths keep at least this clearance (m) from walls and unknown space
    /// (relaxed to half, then to zero, for places in tighter spots).
    pub hard_clearance: f64,
    /// Below this clearance (m) steps cost more, up to `1 + wall_cost` times.
    pub soft_clearance: f64,
    /// Extra cost factor of a step at the hard clearance.
    pub wall_cost: f64,
    /// Odometry noise; `None` keeps `pose_odom` equal to `pose_true`.
    pub odometry_noise: Option<OdometryNoise>,
    /// Seed of the odometry noise.
    pub seed: u64,
}

impl Default for TrajectoryConfig {
    fn default() -> Self {
        TrajectoryConfig {
            speed: 0.5,
            rate_hz: 10.0,
            planner_resolution: 0.1,
            hard_clearance: 0.2,
            soft_clearance: 0.6,
            wall_cost: 4.0,
            odometry_noise: None,
            seed: 0,
        }
    }
}

/// An invalid trajectory request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TrajectoryError {
    /// A configuration field is out of range.
    #[error("invalid trajectory configuration: {0}")]
    Config(String),
    /// No place of the sequence could be reached or started from.
    #[error("no place of the sequence is on traversable free space")]
    NoPlaces,
}

/// One sample of a trajectory.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectorySample {
    /// Time (s); the first sample carries the first place's timestamp.
    pub stamp: f64,
    /// Ground-truth pose.
    pub pose_true: Pose2,
    /// Pose as dead-reckoned odometry reports it.
    pub pose_odom: Pose2,
    /// The node id of the place reached at this sample, if any.
    pub visited_node: Option<i64>,
}

/// A place the trajectory skipped, and why.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryWarning {
    /// Node id of the skipped place.
    pub node: i64,
    /// Why it was skipped.
    pub message: String,
}

/// A robot's trajectory through a sequence's places.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Trajectory {
    /// Samples at the configured rate.
    pub samples: Vec<TrajectorySample>,
    /// Places skipped (off free space, or unreachable from the previous place).
    pub warnings: Vec<TrajectoryWarning>,
}

impl Trajectory {
    /// The samples at which a place was reached, in order.
    pub fn visits(&self) -> impl Iterator<Item = &TrajectorySample> {
        self.samples.iter().filter(|s| s.visited_node.is_some())
    }

    /// Length (m) of the true path.
    pub fn length(&self) -> f64 {
        self.samples
            .windows(2)
            .map(|w| {
                (w[1].pose_true.x - w[0].pose_true.x).hypot(w[1].pose_true.y - w[0].pose_true.y)
            })
            .sum()
    }
}

/// Visits the places (not placeholders) of `topo` in timestamp order,
/// walking shortest clearance-aware paths on `map` (see [`PathPlanner`]).
pub fn plan_trajectory(
    map: &FloorMap,
    topo: &TopoMap,
    config: &TrajectoryConfig,
) -> Result<Trajectory, TrajectoryError> {
    plan_trajectory_on(&PathPlanner::new(map, config)?, topo, config)
}

/// [`plan_trajectory`] on a planner already built for the floor map with
/// the same `config` (one planner serves every sequence of a floor).
pub fn plan_trajectory_on(
    planner: &PathPlanner,
    topo: &TopoMap,
    config: &TrajectoryConfig,
) -> Result<Trajectory, TrajectoryError> {
    let mut places: Vec<_> = topo.places().map(|(_, n)| n).collect();
    places.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp).then(a.id.cmp(&b.id)));

    let mut out = Trajectory::default();
    let mut odom = OdometryTrack::new(config);
    let dt = 1.0 / config.rate_hz;
    let step = config.speed * dt;
    let mut current: Option<(f64, f64, f64)> = None; // x, y, heading
    for node in places {
        if planner.cell_of(node.x, node.y).is_none() {
            out.warnings.push(TrajectoryWarning {
                node: node.id,
                message: format!(
                    "place ({:.2}, {:.2}) is not on traversable free space",
                    node.x, node.y
                ),
            });
            continue;
        }
        let Some((x0, y0, heading)) = current else {
            current = Some((node.x, node.y, 0.0));
            let pose = Pose2::new(node.x, node.y, 0.0);
            out.samples.push(TrajectorySample {
                stamp: node.timestamp,
                pose_true: pose,
                pose_odom: odom.start(pose),
                visited_node: Some(node.id),
            });
            continue;
        };
        let Some(path) = planner.plan((x0, y0), (node.x, node.y)) else {
            out.warnings.push(TrajectoryWarning {
                node: node.id,
                message: format!(
                    "no path from ({x0:.2}, {y0:.2}) to ({:.2}, {:.2})",
                    node.x, node.y
                ),
            });
            continue;
        };
        let mut heading = heading;
        let total: f64 = path.windows(2).map(|w| dist(w[0], w[1])).sum();
        let ticks = ((total / step).ceil() as usize).max(1);
        let t0 = out.samples.last().map_or(node.timestamp, |s| s.stamp);
        let (mut seg, mut seg_start) = (0usize, 0.0f64);
        for k in 1..=ticks {
            let s = (k as f64 * step).min(total);
            while seg + 2 < path.len() && seg_start + dist(path[seg], path[seg + 1]) < s {
                seg_start += dist(path[seg], path[seg + 1]);
                seg += 1;
            }
            let (a, b) = (path[seg], path[seg + 1]);
            let len = dist(a, b);
            if len > 1e-9 {
                heading = (b.1 - a.1).atan2(b.0 - a.0);
            }
            let u = if len > 1e-9 {
                ((s - seg_start) / len).clamp(0.0, 1.0)
            } else {
                1.0
            };
            let (x, y) = if k == ticks {
                (node.x, node.y)
            } else {
                (a.0 + u * (b.0 - a.0), a.1 + u * (b.1 - a.1))
            };
            let pose = Pose2::new(x, y, heading);
            out.samples.push(TrajectorySample {
                stamp: t0 + k as f64 * dt,
                pose_true: pose,
                pose_odom: odom.advance(pose),
                visited_node: (k == ticks).then_some(node.id),
            });
        }
        current = Some((node.x, node.y, heading));
    }
    if out.samples.is_empty() {
        return Err(TrajectoryError::NoPlaces);
    }
    Ok(out)
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Dead reckoning with optional noise.
struct OdometryTrack {
    noise: Option<OdometryNoise>,
    rng: ChaCha8Rng,
    last_true: Pose2,
    odom: Pose2,
}

impl OdometryTrack {
    fn new(config: &TrajectoryConfig) -> Self {
        OdometryTrack {
            noise: config.odometry_noise,
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            last_true: Pose2::default(),
            odom: Pose2::default(),
        }
    }

    fn start(&mut self, pose: Pose2) -> Pose2 {
        self.last_true = pose;
        self.odom = pose;
        pose
    }

    fn advance(&mut self, pose: Pose2) -> Pose2 {
        let Some(noise) = self.noise else {
            self.last_true = pose;
            self.odom = pose;
            return pose;
        };
        // The true motion in the previous robot frame.
        let (s, c) = self.last_true.theta.sin_cos();
        let (gx, gy) = (pose.x - self.last_true.x, pose.y - self.last_true.y);
        let (mut fx, mut fy) = (c * gx + s * gy, -s * gx + c * gy);
        let mut turn = wrap(pose.theta - self.last_true.theta);
        let d = fx.hypot(fy);
        fx += noise.trans_std_per_m * d * standard_normal(&mut self.rng);
        fy += noise.trans_std_per_m * d * standard_normal(&mut self.rng);
        turn += noise.rot_std_per_rad * turn.abs() * standard_normal(&mut self.rng)
            + noise.rot_std_per_m * d * standard_normal(&mut self.rng);
        let (s, c) = self.odom.theta.sin_cos();
        self.odom = Pose2::new(
            self.odom.x + c * fx - s * fy,
            self.odom.y + s * fx + c * fy,
            wrap(self.odom.theta + turn),
        );
        self.last_true = pose;
        self.odom
    }
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let w = a.rem_euclid(t);
    if w > std::f64::consts::PI { w - t } else { w }
}

/// Shortest paths on a coarse grid of the floor map.
///
/// A coarse cell is blocked if any of its pixels is occupied or fewer than
/// half are free; its clearance is its centre's chamfer distance to the
/// nearest blocked cell minus half a cell. A* (8-connected, octile
/// heuristic) forbids cells below the hard clearance, except within
/// 0.4 m of the start and goal so that places in tight spots can be left
/// and reached; if that fails the clearance is halved, then dropped.
/// Steps closer than the soft clearance cost more. The cell path is then
/// shortcut wherever a straight line keeps the same clearance.
pub struct PathPlanner {
    cols: usize,
    rows: usize,
    cell: f64,
    factor: usize,
    origin: [f64; 3],
    map_resolution: f64,
    blocked: Vec<bool>,
    clearance: Vec<f32>,
    hard: f64,
    soft: f64,
    wall_cost: f64,
}

const ESCAPE_RADIUS: f64 = 0.4;

#[derive(Clone, Copy, PartialEq)]
struct Open {
    f: f64,
    k: usize,
}

impl Eq for Open {}

impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        other.f.total_cmp(&self.f).then(other.k.cmp(&self.k))
    }
}

impl PathPlanner {
    /// Builds the coarse grid and its clearance map.
    pub fn new(map: &FloorMap, config: &TrajectoryConfig) -> Result<Self, TrajectoryError> {
        let bad = |m: &str| Err(TrajectoryError::Config(m.to_string()));
        if !(config.speed > 0.0 && config.speed.is_finite()) {
            return bad("speed must be positive");
        }
        if !(config.rate_hz > 0.0 && config.rate_hz <= 1000.0) {
            return bad("rate_hz must be in (0, 1000]");
        }
        if !(config.planner_resolution.is_finite() && config.planner_resolution > 0.0) {
            return bad("planner_resolution must be positive");
        }
        if !(config.hard_clearance >= 0.0
            && config.soft_clearance >= config.hard_clearance
            && config.soft_clearance.is_finite())
        {
            return bad("need 0 <= hard_clearance <= soft_clearance");
        }
        if !(config.wall_cost >= 0.0 && config.wall_cost.is_finite()) {
            return bad("wall_cost must be >= 0");
        }
        let res = map.resolution();
        let factor = ((config.planner_resolution / res).round() as usize).max(1);
        let cell = factor as f64 * res;
        let (cols, rows) = (map.width().div_ceil(factor), map.height().div_ceil(factor));
        let mut occupied = vec![false; cols * rows];
        let mut free = vec![0u32; cols * rows];
        for j in 0..map.height() {
            for i in 0..map.width() {
                let k = (j / factor) * cols + i / factor;
                match map.cell(i, j) {
                    CellState::Occupied => occupied[k] = true,
                    CellState::Free => free[k] += 1,
                    CellState::Unknown => {}
                }
            }
        }
        let pixels = (factor * factor) as u32;
        let blocked: Vec<bool> = (0..cols * rows)
            .map(|k| occupied[k] || 2 * free[k] < pixels)
            .collect();
        let clearance = chamfer(&blocked, cols, rows)
            .into_iter()
            .map(|d| ((d - 0.5) * cell as f32).max(0.0))
            .collect();
        Ok(PathPlanner {
            cols,
            rows,
            cell,
            factor,
            origin: map.origin(),
            map_resolution: res,
            blocked,
            clearance,
            hard: config.hard_clearance,
            soft: config.soft_clearance,
            wall_cost: config.wall_cost,
        })
    }

    fn grid(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.origin[2].sin_cos();
        let (dx, dy) = (x - self.origin[0], y - self.origin[1]);
        (
            (c * dx + s * dy) / self.cell,
            (-s * dx + c * dy) / self.cell,
        )
    }

    fn world(&self, k: usize) -> (f64, f64) {
        let (gx, gy) = (
            ((k % self.cols) as f64 + 0.5) * self.cell,
            ((k / self.cols) as f64 + 0.5) * self.cell,
        );
        let (s, c) = self.origin[2].sin_cos();
        (
            self.origin[0] + c * gx - s * gy,
            self.origin[1] + s * gx + c * gy,
        )
    }

    /// The coarse cell holding map point (x, y), if it is not blocked.
    fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        let (gx, gy) = self.grid(x, y);
        if !(gx >= 0.0 && gy >= 0.0 && gx < self.cols as f64 && gy < self.rows as f64) {
            return None;
        }
        let k = gy as usize * self.cols + gx as usize;
        (!self.blocked[k]).then_some(k)
    }

    /// Clearance (m) of map point (x, y) from walls and unknown space, at
    /// the planner's resolution; 0 off the map.
    pub fn clearance_at(&self, x: f64, y: f64) -> f64 {
        self.cell_of(x, y)
            .map_or(0.0, |k| f64::from(self.clearance[k]))
    }

    /// The coarse cell size (m), a whole number of map pixels.
    pub fn cell_size(&self) -> f64 {
        debug_assert!((self.cell - self.factor as f64 * self.map_resolution).abs() < 1e-12);
        self.cell
    }

    /// A path from `from` to `to` as map points (both ends included), or
    /// `None` when either end is blocked or no path exists.
    pub fn plan(&self, from: (f64, f64), to: (f64, f64)) -> Option<Vec<(f64, f64)>> {
        let start = self.cell_of(from.0, from.1)?;
        let goal = self.cell_of(to.0, to.1)?;
        for min_clearance in [self.hard, self.hard / 2.0, 0.0] {
            if let Some(cells) = self.astar(start, goal, from, to, min_clearance) {
                let allowed = |k: usize| self.allowed(k, from, to, min_clearance);
                let mut points = vec![from];
                let mut waypoints: Vec<(f64, f64)> = cells.iter().map(|&k| self.world(k)).collect();
                waypoints.push(to);
                // Greedy shortcutting: from the last kept point, jump to the farthest visible waypoint.
                let mut at = 0usize;
                let mut last = from;
                while at < waypoints.len() {
                    let mut next = at;
                    for cand in (at..waypoints.len()).rev() {
                        if self.line_ok(last, waypoints[cand], &allowed) {
                            next = cand;
                            break;
                        }
                    }
                    last = waypoints[next];
                    points.push(last);
                    at = next + 1;
                }
                return Some(points);
            }
        }
        None
    }

    fn allowed(&self, k: usize, from: (f64, f64), to: (f64, f64), min_clearance: f64) -> bool {
        if self.blocked[k] {
            return false;
        }
        if f64::from(self.clearance[k]) >= min_clearance {
            return true;
        }
        let p = self.world(k);
        dist(p, from) <= ESCAPE_RADIUS || dist(p, to) <= ESCAPE_RADIUS
    }

    fn line_ok(&self, a: (f64, f64), b: (f64, f64), allowed: &impl Fn(usize) -> bool) -> bool {
        let (ax, ay) = self.grid(a.0, a.1);
        let (bx, by) = self.grid(b.0, b.1);
        let len = (bx - ax).hypot(by - ay);
        if len < 1e-12 {
            return true;
        }
        GridRay::new(ax, ay, (bx - ax) / len, (by - ay) / len, len).all(|c| {
            c.i >= 0
                && c.j >= 0
                && (c.i as usize) < self.cols
                && (c.j as usize) < self.rows
                && allowed(c.j as usize * self.cols + c.i as usize)
        })
    }

    fn astar(
        &self,
        start: usize,
        goal: usize,
        from: (f64, f64),
        to: (f64, f64),
        min_clearance: f64,
    ) -> Option<Vec<usize>> {
        let n = self.cols * self.rows;
        let mut g = vec![f64::INFINITY; n];
        let mut came = vec![u32::MAX; n];
        let mut closed = vec![false; n];
        let (gc, gr) = ((goal % self.cols) as f64, (goal / self.cols) as f64);
        let h = |k: usize| {
            let dx = ((k % self.cols) as f64 - gc).abs();
            let dy = ((k / self.cols) as f64 - gr).abs();
            (dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy)) * self.cell
        };
        let mut heap = BinaryHeap::new();
        g[start] = 0.0;
        heap.push(Open {
            f: h(start),
            k: start,
        });
        while let Some(Open { k, .. }) = heap.pop() {
            if closed[k] {
                continue;
            }
            if k == goal {
                let mut cells = vec![k];
                let mut at = k;
                while came[at] != u32::MAX {
                    at = came[at] as usize;
                    cells.push(at);
                }
                cells.reverse();
                return Some(cells);
            }
            closed[k] = true;
            let (c, r) = ((k % self.cols) as i64, (k / self.cols) as i64);
            for (dc, dr) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (nc, nr) = (c + dc, r + dr);
                if nc < 0 || nr < 0 || nc >= self.cols as i64 || nr >= self.rows as i64 {
                    continue;
                }
                let m = nr as usize * self.cols + nc as usize;
                if closed[m] || !self.allowed(m, from, to, min_clearance) {
                    continue;
                }
                // No corner cutting past blocked cells.
                if dc != 0 && dr != 0 {
                    let side_a = r as usize * self.cols + nc as usize;
                    let side_b = nr as usize * self.cols + c as usize;
                    if self.blocked[side_a] || self.blocked[side_b] {
                        continue;
                    }
                }
                let length = if dc != 0 && dr != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                } * self.cell;
                let clear = f64::from(self.clearance[m]);
                let penalty = if self.soft > 0.0 {
                    ((self.soft - clear) / self.soft).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let cost = g[k] + length * (1.0 + self.wall_cost * penalty);
                if cost < g[m] {
                    g[m] = cost;
                    came[m] = k as u32;
                    heap.push(Open {
                        f: cost + h(m),
                        k: m,
                    });
                }
            }
        }
        None
    }
}

/// Two-pass chamfer distance (cells, weights 1 and √2) to the nearest blocked cell.
fn chamfer(blocked: &[bool], cols: usize, rows: usize) -> Vec<f32> {
    let big = f32::MAX / 4.0;
    let mut d: Vec<f32> = blocked.iter().map(|&b| if b { 0.0 } else { big }).collect();
    let diag = std::f32::consts::SQRT_2;
    for r in 0..rows {
        for c in 0..cols {
            let k = r * cols + c;
            let mut v = d[k];
            if c > 0 {
                v = v.min(d[k - 1] + 1.0);
            }
            if r > 0 {
                v = v.min(d[k - cols] + 1.0);
                if c > 0 {
                    v = v.min(d[k - cols - 1] + diag);
                }
                if c + 1 < cols {
                    v = v.min(d[k - cols + 1] + diag);
                }
            }
            d[k] = v;
        }
    }
    for r in (0..rows).rev() {
        for c in (0..cols).rev() {
            let k = r * cols + c;
            let mut v = d[k];
            if c + 1 < cols {
                v = v.min(d[k + 1] + 1.0);
            }
            if r + 1 < rows {
                v = v.min(d[k + cols] + 1.0);
                if c + 1 < cols {
                    v = v.min(d[k + cols + 1] + diag);
                }
                if c > 0 {
                    v = v.min(d[k + cols - 1] + diag);
                }
            }
            d[k] = v;
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// Two 4 m × 4 m rooms side by side joined by a 1 m door, 0.02 m pixels.
    fn two_rooms(door: bool) -> FloorMap {
        let (w, h) = (400usize, 200usize);
        let cells: Vec<CellState> = (0..w * h)
            .map(|k| {
                let (i, j) = (k % w, k / w);
                let border = i < 2 || j < 2 || i >= w - 2 || j >= h - 2;
                let wall = (199..201).contains(&i) && !(door && (75..125).contains(&j));
                if border || wall {
                    CellState::Occupied
                } else {
                    CellState::Free
                }
            })
            .collect();
        FloorMap::from_cells(w, h, 0.02, [0.0, 0.0, 0.0], &cells).unwrap()
    }

    fn topo(points: &[(f64, f64, f64)]) -> TopoMap {
        let nodes: Vec<String> = points
            .iter()
            .enumerate()
            .map(|(k, (x, y, t))| {
                let mut s = format!("{k} 0 {x} {y} {x} {y} {x} {y} CR {t}");
                for v in 0..8 {
                    let nb = if v == 0 && k + 1 < points.len() {
                        (k + 1) as i64
                    } else {
                        -1
                    };
                    s += &format!(" {nb} 0.8 {v}");
                }
                s
            })
            .collect();
        TopoMap::parse(
            &nodes.join("\n"),
            Path::new("n"),
            "0 4-CR-1\n",
            Path::new("r"),
        )
        .unwrap()
    }

    #[test]
    fn walks_through_the_door_at_walking_speed() {
        let map = two_rooms(true);
        // Visit order by timestamp: room A, room B, back near A.
        let topo = topo(&[(1.0, 3.0, 10.0), (7.0, 3.0, 20.0), (1.0, 1.0, 30.0)]);
        let config = TrajectoryConfig::default();
        let traj = plan_trajectory(&map, &topo, &config).unwrap();
        assert!(traj.warnings.is_empty(), "{:?}", traj.warnings);
        let visits: Vec<i64> = traj.visits().map(|s| s.visited_node.unwrap()).collect();
        assert_eq!(visits, [0, 1, 2]);
        assert_eq!(traj.samples[0].stamp, 10.0);
        for w in traj.samples.windows(2) {
            assert!((w[1].stamp - w[0].stamp - 0.1).abs() < 1e-9);
            let step = dist(
                (w[0].pose_true.x, w[0].pose_true.y),
                (w[1].pose_true.x, w[1].pose_true.y),
            );
            assert!(step <= 0.05 + 1e-9, "{step}");
        }
        // Every pose is on free space with clearance, and the wall is crossed in the door.
        let planner = PathPlanner::new(&map, &config).unwrap();
        for s in &traj.samples {
            assert!(map.is_free(s.pose_true.x, s.pose_true.y));
            if (s.pose_true.x - 4.0).abs() < 0.1 {
                assert!((1.6..2.4).contains(&s.pose_true.y), "{:?}", s.pose_true);
            }
            assert!(planner.clearance_at(s.pose_true.x, s.pose_true.y) >= 0.1);
            assert_eq!(s.pose_odom, s.pose_true);
        }
        let straight = 2.0 * 6.0f64.hypot(1.0) + 0.0;
        assert!(
            traj.length() > 6.0 && traj.length() < straight + 3.0,
            "{}",
            traj.length()
        );
    }

    #[test]
    fn unreachable_places_are_skipped_with_a_warning() {
        let map = two_rooms(false);
        let topo = topo(&[
            (1.0, 3.0, 1.0),
            (7.0, 3.0, 2.0),
            (2.0, 2.0, 3.0),
            (-5.0, 0.0, 4.0),
        ]);
        let traj = plan_trajectory(&map, &topo, &TrajectoryConfig::default()).unwrap();
        let visits: Vec<i64> = traj.visits().map(|s| s.visited_node.unwrap()).collect();
        assert_eq!(visits, [0, 2]);
        assert_eq!(
            traj.warnings.iter().map(|w| w.node).collect::<Vec<_>>(),
            [1, 3]
        );
    }

    #[test]
    fn odometry_noise_drifts_reproducibly() {
        let map = two_rooms(true);
        let topo = topo(&[(1.0, 3.0, 1.0), (7.0, 3.0, 2.0)]);
        let config = TrajectoryConfig {
            odometry_noise: Some(OdometryNoise::default()),
            seed: 3,
            ..TrajectoryConfig::default()
        };
        let a = plan_trajectory(&map, &topo, &config).unwrap();
        let b = plan_trajectory(&map, &topo, &config).unwrap();
        assert_eq!(a, b);
        let last = a.samples.last().unwrap();
        let drift = dist(
            (last.pose_true.x, last.pose_true.y),
            (last.pose_odom.x, last.pose_odom.y),
        );
        assert!(drift > 1e-4 && drift < 1.0, "{drift}");
        assert_eq!(a.samples[0].pose_odom, a.samples[0].pose_true);
    }

    #[test]
    fn bad_config_is_an_error() {
        let map = two_rooms(true);
        let topo = topo(&[(1.0, 3.0, 1.0)]);
        let config = TrajectoryConfig {
            speed: 0.0,
            ..TrajectoryConfig::default()
        };
        assert!(plan_trajectory(&map, &topo, &config).is_err());
        let off = self::topo(&[(-9.0, 3.0, 1.0)]);
        assert_eq!(
            plan_trajectory(&map, &off, &TrajectoryConfig::default()),
            Err(TrajectoryError::NoPlaces)
        );
    }
}
