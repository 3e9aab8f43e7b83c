//! Replays a trajectory with simulated scans into a rolling grid and
//! compares, at every visited place, the rolling grid's polar grid with the
//! floor map's: the check that robot-side observations match training ones.

use crate::cold::FloorMap;
use crate::laser::{LaserConfig, LaserConfigError, LaserSimulator};
use crate::occupancy::{OccupancyError, RollingGrid, RollingGridConfig};
use crate::polar::{Agreement, PolarGrid};
use crate::trajectory::Trajectory;

/// Parameters of a replay.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReplayConfig {
    /// The simulated laser.
    pub laser: LaserConfig,
    /// The rolling grid.
    pub grid: RollingGridConfig,
    /// Integrate scans at the odometry pose instead of the true pose.
    pub use_odometry: bool,
    /// Stop after this many visited places (`None`: the whole trajectory).
    pub max_places: Option<usize>,
}

/// Why a replay could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ReplayError {
    /// The laser configuration is invalid.
    #[error(transparent)]
    Laser(#[from] LaserConfigError),
    /// The grid configuration or a pose is invalid.
    #[error(transparent)]
    Grid(#[from] OccupancyError),
}

/// The comparison at one visited place.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaceAgreement {
    /// Node id of the place.
    pub node: i64,
    /// Time of the visit.
    pub stamp: f64,
    /// Agreement of the rolling-grid and floor-map polar grids on cells both observe.
    pub agreement: Agreement,
}

/// What a replay measured.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReplayReport {
    /// One entry per visited place, in visiting order.
    pub places: Vec<PlaceAgreement>,
    /// Scans simulated and integrated.
    pub scans: usize,
}

impl ReplayReport {
    /// Mean per-place agreement (1 with no places).
    pub fn mean(&self) -> f64 {
        if self.places.is_empty() {
            return 1.0;
        }
        self.places
            .iter()
            .map(|p| p.agreement.fraction())
            .sum::<f64>()
            / self.places.len() as f64
    }

    /// Lowest per-place agreement (1 with no places).
    pub fn min(&self) -> f64 {
        self.places
            .iter()
            .map(|p| p.agreement.fraction())
            .fold(1.0, f64::min)
    }

    /// Cells compared over all places.
    pub fn compared(&self) -> usize {
        self.places.iter().map(|p| p.agreement.compared).sum()
    }

    /// Agreement pooled over all compared cells.
    pub fn pooled(&self) -> f64 {
        let agreeing: usize = self.places.iter().map(|p| p.agreement.agreeing).sum();
        if self.compared() == 0 {
            1.0
        } else {
            agreeing as f64 / self.compared() as f64
        }
    }
}

/// Simulates a scan at every sample of `trajectory` (at the true pose),
/// integrates it into a rolling grid, and at every visited place compares
/// [`RollingGrid::polar_grid`] with [`PolarGrid::from_floor_map`] at the
/// place's true pose.
pub fn replay_agreement(
    map: &FloorMap,
    trajectory: &Trajectory,
    config: &ReplayConfig,
) -> Result<ReplayReport, ReplayError> {
    let mut laser = LaserSimulator::new(config.laser)?;
    let mut grid = RollingGrid::new(config.grid)?;
    let mut report = ReplayReport::default();
    for sample in &trajectory.samples {
        if config.max_places.is_some_and(|m| report.places.len() >= m) {
            break;
        }
        let scan = laser.scan(map, sample.pose_true, sample.stamp);
        let pose = if config.use_odometry {
            sample.pose_odom
        } else {
            sample.pose_true
        };
        grid.integrate(&scan, pose)?;
        report.scans += 1;
        if let Some(node) = sample.visited_node {
            let observed = grid.polar_grid(pose.x, pose.y);
            let truth = PolarGrid::from_floor_map(map, sample.pose_true.x, sample.pose_true.y);
            report.places.push(PlaceAgreement {
                node,
                stamp: sample.stamp,
                agreement: observed.agreement(&truth),
            });
        }
    }
    Ok(report)
}
