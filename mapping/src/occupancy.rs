//! A rolling log-odds occupancy grid centred on the robot, built from laser
//! scans and known poses, and the poses and scans it consumes.

use crate::polar::{CellState, OccupancyMap, PolarGrid, SUPPORTED_RESOLUTIONS};
use crate::raycast::GridRay;

/// A planar pose in the map frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// Heading (rad), counter-clockwise from the map's +x axis.
    pub theta: f64,
}

impl Pose2 {
    /// A pose.
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Pose2 { x, y, theta }
    }

    /// Whether all three components are finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

/// One planar laser scan, in the sensor frame (which is the robot frame).
///
/// Range conventions (ROS REP 117): a finite range in `(0, range_max)` is a
/// return; `+inf` or anything `>= range_max` means nothing within range
/// (the beam is free space up to `range_max`); NaN, `-inf` and ranges
/// `<= 0` are invalid measurements and are skipped.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LaserScan {
    /// Bearing of the first beam (rad) relative to the robot heading.
    pub angle_min: f64,
    /// Bearing step between consecutive beams (rad).
    pub angle_increment: f64,
    /// One range per beam (m).
    pub ranges: Vec<f32>,
    /// Largest range the sensor reports (m).
    pub range_max: f32,
    /// Time of the scan (s).
    pub stamp: f64,
}

/// Invalid rolling-grid configuration or input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum OccupancyError {
    /// A configuration field is out of range.
    #[error("invalid rolling grid configuration: {0}")]
    Config(String),
    /// The pose has a non-finite component.
    #[error("pose is not finite: {0:?}")]
    Pose(Pose2),
    /// The scan's angles or maximum range are not usable.
    #[error("invalid scan: {0}")]
    Scan(String),
}

/// Parameters of a [`RollingGrid`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RollingGridConfig {
    /// Cell size (m); 0.02 matches the floor maps and the polar grid's pixels.
    pub resolution: f64,
    /// Half the window's side (m). The default, 5.6 m, holds a whole polar
    /// grid (5.052 m) around every point of the default view ring (0.2 m,
    /// `ViewRing::DEFAULT`) of any place within `recentre_distance` of the
    /// centre: 0.3 + 0.2 + 5.052 = 5.552 m. At 5.4 m the outer corners of
    /// such views fell outside; replaying `floor4_cloudy_a1`, 121 of its 819
    /// place and view grids differed in 199 cells from those of a 5.6 m window.
    pub half_extent: f64,
    /// The window is moved (whole cells) once the robot is this far (m, per axis) from its centre.
    pub recentre_distance: f64,
    /// Log-odds added to a cell a beam ends in.
    pub log_odds_hit: f32,
    /// Log-odds added to a cell a beam passes through (negative).
    pub log_odds_miss: f32,
    /// Lower clamp of a cell's log-odds.
    pub log_odds_min: f32,
    /// Upper clamp of a cell's log-odds.
    pub log_odds_max: f32,
    /// A cell is occupied above this log-odds.
    pub occupied_above: f32,
    /// A cell is free below this log-odds (cells in between are unknown).
    pub free_below: f32,
}

impl Default for RollingGridConfig {
    fn default() -> Self {
        RollingGridConfig {
            resolution: 0.02,
            half_extent: 5.6,
            recentre_distance: 0.3,
            log_odds_hit: 0.85,
            log_odds_miss: -0.4,
            log_odds_min: -2.0,
            log_odds_max: 3.5,
            occupied_above: 0.5,
            free_below: -0.3,
        }
    }
}

impl RollingGridConfig {
    fn validate(&self) -> Result<(), OccupancyError> {
        let bad = |m: &str| Err(OccupancyError::Config(m.to_string()));
        if !SUPPORTED_RESOLUTIONS.contains(&self.resolution) {
            return bad("resolution must be within 0.005..=1 m");
        }
        if !(self.half_extent.is_finite() && self.half_extent >= self.resolution) {
            return bad("half_extent must be at least one cell");
        }
        if self.half_extent / self.resolution > 4096.0 {
            return bad("window is larger than 8192 cells per side");
        }
        if !(self.recentre_distance >= 0.0 && self.recentre_distance < self.half_extent) {
            return bad("recentre_distance must be in [0, half_extent)");
        }
        let finite = [
            self.log_odds_hit,
            self.log_odds_miss,
            self.log_odds_min,
            self.log_odds_max,
            self.occupied_above,
            self.free_below,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !finite
            || self.log_odds_hit <= 0.0
            || self.log_odds_miss >= 0.0
            || self.log_odds_min > self.free_below
            || self.free_below > 0.0
            || self.occupied_above < 0.0
            || self.occupied_above > self.log_odds_max
        {
            return bad(
                "need log_odds_hit > 0 > log_odds_miss and log_odds_min <= free_below <= 0 <= occupied_above <= log_odds_max",
            );
        }
        Ok(())
    }
}

/// Per-scan update of a cell: the strongest evidence of one scan wins.
const MARK_NONE: u8 = 0;
const MARK_MISS: u8 = 1;
const MARK_HIT: u8 = 2;

/// A square log-odds occupancy window that follows the robot.
///
/// Cells are aligned to multiples of the resolution in the map frame
/// (global cell (gi, gj) covers `[gi, gi + 1) * res × [gj, gj + 1) * res`),
/// so moving the window only shifts whole cells; what leaves the window is
/// forgotten. Within one scan each cell gets at most one update, a hit
/// winning over a miss, so grazing beams do not erase walls.
#[derive(Clone, Debug)]
pub struct RollingGrid {
    config: RollingGridConfig,
    side: usize,
    origin_i: i64,
    origin_j: i64,
    log_odds: Vec<f32>,
    marks: Vec<u8>,
    touched: Vec<u32>,
    centred: bool,
}

impl RollingGrid {
    /// An empty (all unknown) grid.
    pub fn new(config: RollingGridConfig) -> Result<Self, OccupancyError> {
        config.validate()?;
        let side = 2 * (config.half_extent / config.resolution).round() as usize;
        Ok(RollingGrid {
            config,
            side,
            origin_i: -(side as i64) / 2,
            origin_j: -(side as i64) / 2,
            log_odds: vec![0.0; side * side],
            marks: vec![MARK_NONE; side * side],
            touched: Vec::new(),
            centred: false,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RollingGridConfig {
        &self.config
    }

    /// Cells per side of the window.
    pub fn side(&self) -> usize {
        self.side
    }

    /// The map point at the window's centre.
    pub fn centre(&self) -> (f64, f64) {
        let half = (self.side / 2) as i64;
        (
            (self.origin_i + half) as f64 * self.config.resolution,
            (self.origin_j + half) as f64 * self.config.resolution,
        )
    }

    /// Forgets everything.
    pub fn clear(&mut self) {
        self.log_odds.fill(0.0);
    }

    /// Moves the window so (x, y) is within `recentre_distance` of its
    /// centre, keeping the cells that stay inside.
    pub fn recentre(&mut self, x: f64, y: f64) -> Result<(), OccupancyError> {
        if !(x.is_finite() && y.is_finite()) || x.abs() > 1e9 || y.abs() > 1e9 {
            return Err(OccupancyError::Pose(Pose2::new(x, y, 0.0)));
        }
        let res = self.config.resolution;
        let half = (self.side / 2) as i64;
        let want_i = (x / res).floor() as i64 - half;
        let want_j = (y / res).floor() as i64 - half;
        let limit = (self.config.recentre_distance / res).floor() as i64;
        if self.centred
            && (want_i - self.origin_i).abs() <= limit
            && (want_j - self.origin_j).abs() <= limit
        {
            return Ok(());
        }
        let (di, dj) = (want_i - self.origin_i, want_j - self.origin_j);
        let n = self.side as i64;
        let mut moved = vec![0.0f32; self.log_odds.len()];
        if di.abs() < n && dj.abs() < n {
            for j in 0..n {
                let src_j = j + dj;
                if !(0..n).contains(&src_j) {
                    continue;
                }
                let (lo, hi) = (0.max(-di), n.min(n - di));
                let dst = (j * n) as usize;
                let src = (src_j * n) as usize;
                moved[dst + lo as usize..dst + hi as usize].copy_from_slice(
                    &self.log_odds[src + (lo + di) as usize..src + (hi + di) as usize],
                );
            }
        }
        self.log_odds = moved;
        self.origin_i = want_i;
        self.origin_j = want_j;
        self.centred = true;
        Ok(())
    }

    /// Integrates one scan taken at `pose`: recentres on the pose, marks the
    /// cells each beam crosses as missed and the cell it ends in as hit,
    /// and returns how many beams were used (see [`LaserScan`] for the
    /// range conventions).
    pub fn integrate(&mut self, scan: &LaserScan, pose: Pose2) -> Result<usize, OccupancyError> {
        if !pose.is_finite() {
            return Err(OccupancyError::Pose(pose));
        }
        if !(scan.angle_min.is_finite()
            && scan.angle_increment.is_finite()
            && scan.range_max.is_finite()
            && scan.range_max > 0.0)
        {
            return Err(OccupancyError::Scan(
                "angle_min, angle_increment and range_max must be finite, range_max > 0".into(),
            ));
        }
        self.recentre(pose.x, pose.y)?;
        let res = self.config.resolution;
        let n = self.side as i64;
        let gx = pose.x / res - self.origin_i as f64;
        let gy = pose.y / res - self.origin_j as f64;
        let range_max = f64::from(scan.range_max);
        let mut used = 0;
        for (b, &r) in scan.ranges.iter().enumerate() {
            let r = f64::from(r);
            let (length, hit) = if r.is_nan() || r <= 0.0 {
                continue;
            } else if r >= range_max {
                (range_max, false)
            } else {
                (r, true)
            };
            used += 1;
            let bearing = pose.theta + scan.angle_min + b as f64 * scan.angle_increment;
            let (sin, cos) = bearing.sin_cos();
            let len = length / res;
            for c in GridRay::new(gx, gy, cos, sin, len) {
                if c.i < 0 || c.j < 0 || c.i >= n || c.j >= n {
                    // Only the start can be outside (it never is after recentring); once out, stay out.
                    if c.t_enter > 0.0 {
                        break;
                    }
                    continue;
                }
                let k = (c.j * n + c.i) as usize;
                let is_end = hit && c.t_exit >= len;
                let mark = if is_end { MARK_HIT } else { MARK_MISS };
                if self.marks[k] == MARK_NONE {
                    self.touched.push(k as u32);
                }
                self.marks[k] = self.marks[k].max(mark);
            }
        }
        let cfg = &self.config;
        for &k in &self.touched {
            let k = k as usize;
            let delta = if self.marks[k] == MARK_HIT {
                cfg.log_odds_hit
            } else {
                cfg.log_odds_miss
            };
            self.log_odds[k] = (self.log_odds[k] + delta).clamp(cfg.log_odds_min, cfg.log_odds_max);
            self.marks[k] = MARK_NONE;
        }
        self.touched.clear();
        Ok(used)
    }

    /// The log-odds at map point (x, y); 0 (unknown) outside the window.
    pub fn log_odds_at(&self, x: f64, y: f64) -> f32 {
        let (gx, gy) = self.world_to_grid(x, y);
        match self.local(gx.floor() as i64, gy.floor() as i64) {
            Some(k) => self.log_odds[k],
            None => 0.0,
        }
    }

    /// The state at map point (x, y); unknown outside the window.
    pub fn state_at(&self, x: f64, y: f64) -> CellState {
        let (gx, gy) = self.world_to_grid(x, y);
        self.state(gx.floor() as i64, gy.floor() as i64)
    }

    /// The polar grid observed from map point (x, y) on this grid, by the
    /// same raytrace-and-threshold rules as [`PolarGrid::from_floor_map`].
    /// Parts of the polar grid outside the window read unknown.
    pub fn polar_grid(&self, x: f64, y: f64) -> PolarGrid {
        PolarGrid::extract(self, x, y)
    }

    fn local(&self, i: i64, j: i64) -> Option<usize> {
        let n = self.side as i64;
        (i >= 0 && j >= 0 && i < n && j < n).then(|| (j * n + i) as usize)
    }

    fn classify(&self, l: f32) -> CellState {
        if l > self.config.occupied_above {
            CellState::Occupied
        } else if l < self.config.free_below {
            CellState::Free
        } else {
            CellState::Unknown
        }
    }
}

impl OccupancyMap for RollingGrid {
    fn resolution(&self) -> f64 {
        self.config.resolution
    }

    fn world_to_grid(&self, x: f64, y: f64) -> (f64, f64) {
        let res = self.config.resolution;
        (
            x / res - self.origin_i as f64,
            y / res - self.origin_j as f64,
        )
    }

    #[inline]
    fn state(&self, i: i64, j: i64) -> CellState {
        match self.local(i, j) {
            Some(k) => self.classify(self.log_odds[k]),
            None => CellState::Unknown,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(ranges: Vec<f32>) -> LaserScan {
        let n = ranges.len();
        LaserScan {
            angle_min: -std::f64::consts::PI,
            angle_increment: std::f64::consts::TAU / n as f64,
            ranges,
            range_max: 10.0,
            stamp: 0.0,
        }
    }

    #[test]
    fn beams_free_their_path_and_occupy_their_end() {
        let mut grid = RollingGrid::new(RollingGridConfig::default()).unwrap();
        // One beam along +x (bearing 0 is beam n/2) hitting at 2 m.
        let mut ranges = vec![f32::NAN; 720];
        ranges[360] = 2.0;
        let used = grid
            .integrate(&scan(ranges), Pose2::new(0.01, 0.01, 0.0))
            .unwrap();
        assert_eq!(used, 1);
        assert_eq!(grid.state_at(1.0, 0.01), CellState::Free);
        assert_eq!(grid.state_at(2.01, 0.01), CellState::Occupied);
        assert_eq!(grid.state_at(3.0, 0.01), CellState::Unknown);
        assert_eq!(grid.state_at(0.01, 1.0), CellState::Unknown);
    }

    #[test]
    fn no_return_is_free_to_range_max_and_window_forgets() {
        let mut grid = RollingGrid::new(RollingGridConfig::default()).unwrap();
        let mut ranges = vec![f32::NAN; 720];
        ranges[360] = f32::INFINITY;
        let mut s = scan(ranges);
        s.range_max = 4.0;
        grid.integrate(&s, Pose2::new(0.0, 0.0, 0.0)).unwrap();
        assert_eq!(grid.state_at(3.9, 0.01), CellState::Free);
        assert_eq!(grid.state_at(4.1, 0.01), CellState::Unknown);
        // Move 3 m along +y: the window shifts, the beam's cells stay known.
        grid.recentre(0.0, 3.0).unwrap();
        assert_eq!(grid.state_at(3.9, 0.01), CellState::Free);
        // Move far away and back: forgotten.
        grid.recentre(50.0, 0.0).unwrap();
        grid.recentre(0.0, 0.0).unwrap();
        assert_eq!(grid.state_at(3.9, 0.01), CellState::Unknown);
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut grid = RollingGrid::new(RollingGridConfig::default()).unwrap();
        assert!(
            grid.integrate(&scan(vec![1.0]), Pose2::new(f64::NAN, 0.0, 0.0))
                .is_err()
        );
        let mut s = scan(vec![1.0]);
        s.angle_increment = f64::INFINITY;
        assert!(grid.integrate(&s, Pose2::default()).is_err());
        let bad = RollingGridConfig {
            resolution: 0.0,
            ..RollingGridConfig::default()
        };
        assert!(RollingGrid::new(bad).is_err());
        let bad = RollingGridConfig {
            log_odds_miss: 0.5,
            ..RollingGridConfig::default()
        };
        assert!(RollingGrid::new(bad).is_err());
    }
}
