//! Mapping for TopoNet: the robot-side geometry under the semantic map.
//!
//! This crate turns floor maps and laser scans into the place observations
//! the model reads (polar occupancy grids, DESIGN.md section 5), loads the
//! COLD-Stockholm topological maps and ground truth, and simulates a robot
//! (trajectories and laser scans) so the whole pipeline can run without
//! one. It knows nothing of Zenoh or tokio; all randomness is seeded
//! (`rand_chacha`), and bad input is an error value, never a panic.
//!
//! # Layout
//!
//! - [`classes`]: the six- and ten-class setups and the one table mapping
//!   room codes (`1PO`, `CR`, ...) to class indices.
//! - [`cold`]: loaders for COLD-format directories: floor maps, room
//!   outlines, topological maps (largest connected component) and the dataset.
//! - [`polar`]: the 56 × 21 polar occupancy grid, its index convention, and
//!   its extraction from any occupancy map by raytracing.
//! - [`occupancy`]: poses, laser scans and the rolling log-odds grid that
//!   follows the robot and yields polar grids like the floor map does.
//! - [`laser`]: a seeded laser range finder simulator casting beams into a floor map.
//! - [`trajectory`]: walks a sequence's places in time order along
//!   clearance-aware A* paths, sampled at a laser-like rate, with optional odometry noise.
//! - [`replay`]: replays a trajectory with simulated scans into a rolling
//!   grid and scores its polar grids against the floor map's.
//! - [`topo_growth`]: the online topological graph: places on the 0.8 m
//!   lattice as the robot reaches them, edges in free line of sight, placeholders.
//! - [`pose_gate`]: which poses of a robot's stream to believe (stamps in
//!   order, no jumps faster than the robot can drive).
//! - `raycast` (private): the exact grid traversal the others share.
//!
//! # Example
//!
//! ```no_run
//! use toponet_mapping::{ClassSetup, Dataset, PolarGrid};
//!
//! let data = Dataset::open_default()?;
//! let seq = data.sequence("floor4_cloudy_a1").unwrap();
//! let map = data.floor_map(seq.floor)?;
//! for (_, node) in seq.topo.places() {
//!     let grid = PolarGrid::from_floor_map(&map, node.x, node.y);
//!     let class = ClassSetup::Six.class_of_code(&node.class_code);
//!     println!("{} {:?} {} occupied", node.id, class, grid.count(toponet_mapping::CellState::Occupied));
//! }
//! # Ok::<(), toponet_mapping::ColdError>(())
//! ```

#![deny(missing_docs)]

pub mod classes;
pub mod cold;
pub mod laser;
pub mod occupancy;
pub mod polar;
pub mod pose_gate;
mod raycast;
pub mod replay;
pub mod topo_growth;
pub mod trajectory;

pub use classes::ClassSetup;
pub use cold::{
    ColdError, Dataset, FloorMap, Room, RoomOutlines, Sequence, TopoMap, TopoNode, default_data_dir,
};
pub use laser::{LaserConfig, LaserSimulator};
pub use occupancy::{LaserScan, Pose2, RollingGrid, RollingGridConfig};
pub use polar::{Agreement, CellState, OccupancyMap, PolarExtractor, PolarGrid, ViewRing};
pub use pose_gate::{PoseGate, PoseGateConfig, PoseRejection, PoseVerdict};
pub use replay::{ReplayConfig, ReplayReport, replay_agreement};
pub use trajectory::{
    PathPlanner, Trajectory, TrajectoryConfig, TrajectorySample, plan_trajectory,
    plan_trajectory_on,
};
