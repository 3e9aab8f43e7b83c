//! What a robot sends in: laser scans and poses (public JSON, keys
//! [`crate::keys::robot_scan`] and [`crate::keys::robot_pose`]).

use serde::{Deserialize, Serialize};

use crate::codec::{Public, finite};

/// Most beams a scan may carry.
pub const MAX_BEAMS: usize = 16_384;

/// A planar laser scan in the robot frame, on `robot/<robot>/scan`.
///
/// A range `>= range_max` means no return within range (free up to
/// `range_max`); `null` (or a range `<= 0`) is an invalid beam, skipped.
///
/// Example (`proto/src/examples/scan.json`):
///
/// ```json
#[doc = include_str!("examples/scan.json")]
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct ScanMessage {
    /// Time of the scan (s), matched against pose stamps.
    pub stamp: f64,
    /// Bearing of the first beam (rad) relative to the robot heading.
    pub angle_min: f64,
    /// Bearing step between beams (rad).
    pub angle_increment: f64,
    /// Largest range the sensor reports (m).
    pub range_max: f32,
    /// One range per beam (m); `null` marks an invalid beam.
    pub ranges: Vec<Option<f32>>,
}

impl ScanMessage {
    /// A scan message.
    pub fn new(
        stamp: f64,
        angle_min: f64,
        angle_increment: f64,
        range_max: f32,
        ranges: Vec<Option<f32>>,
    ) -> Self {
        ScanMessage {
            stamp,
            angle_min,
            angle_increment,
            range_max,
            ranges,
        }
    }
}

impl Public for ScanMessage {
    fn validate(&self) -> Result<(), String> {
        finite(
            "stamp, angle_min, angle_increment",
            &[self.stamp, self.angle_min, self.angle_increment],
        )?;
        if !(self.range_max.is_finite() && self.range_max > 0.0) {
            return Err("range_max must be finite and positive".into());
        }
        if self.ranges.is_empty() || self.ranges.len() > MAX_BEAMS {
            return Err(format!(
                "a scan has 1..={MAX_BEAMS} beams, got {}",
                self.ranges.len()
            ));
        }
        if self.ranges.iter().flatten().any(|r| r.is_nan()) {
            return Err("ranges must be numbers or null".into());
        }
        Ok(())
    }
}

/// The robot's pose in the map frame, on `robot/<robot>/pose`.
///
/// Example (`proto/src/examples/pose.json`):
///
/// ```json
#[doc = include_str!("examples/pose.json")]
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PoseMessage {
    /// Time of the pose (s).
    pub stamp: f64,
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// Heading (rad), counter-clockwise from +x.
    pub theta: f64,
}

impl PoseMessage {
    /// A pose message.
    pub fn new(stamp: f64, x: f64, y: f64, theta: f64) -> Self {
        PoseMessage { stamp, x, y, theta }
    }
}

impl Public for PoseMessage {
    fn validate(&self) -> Result<(), String> {
        finite(
            "stamp, x, y, theta",
            &[self.stamp, self.x, self.y, self.theta],
        )?;
        if self.x.abs() > 1e6 || self.y.abs() > 1e6 {
            return Err("x and y must be within 1e6 m".into());
        }
        Ok(())
    }
}
