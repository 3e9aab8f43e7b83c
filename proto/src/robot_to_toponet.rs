//! What a robot sends in: laser scans and poses (public JSON, keys
//! [`crate::keys::robot_scan`] and [`crate::keys::robot_pose`]).

use serde::{Deserialize, Serialize};

use crate::codec::{Public, finite};

/// Most beams a scan may carry.
pub const MAX_BEAMS: usize = 16_384;

/// Most bytes of a scan's JSON (16 384 beams of up to 60 characters each).
pub const MAX_SCAN_BYTES: usize = 1 << 20;

/// Most bytes of a pose's JSON.
pub const MAX_POSE_BYTES: usize = 4096;

/// Largest |x| or |y| (m) of a position in the map frame.
pub const MAX_COORDINATE: f64 = 1e6;

/// Tolerance (rad) on a scan's beams spanning one full turn.
const TURN_TOLERANCE: f64 = 1e-6;

/// A planar laser scan in the robot frame, on `robot/<robot>/scan`.
///
/// A range `>= range_max` means no return within range (free up to
/// `range_max`); `null` (or a range `<= 0`) is an invalid beam, skipped.
/// `angle_min` is within one turn either way, and the beams span at most
/// one turn: `|angle_increment| * (beams - 1) <= 2 pi`, with a non-zero
/// increment when there is more than one beam.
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
    const MAX_BYTES: usize = MAX_SCAN_BYTES;

    fn validate(&self) -> Result<(), String> {
        finite(
            "stamp, angle_min, angle_increment",
            &[self.stamp, self.angle_min, self.angle_increment],
        )?;
        let turn = std::f64::consts::TAU + TURN_TOLERANCE;
        if self.angle_min.abs() > turn {
            return Err(format!(
                "angle_min {} is more than a turn from the heading",
                self.angle_min
            ));
        }
        if !(self.range_max.is_finite() && self.range_max > 0.0) {
            return Err("range_max must be finite and positive".into());
        }
        if self.ranges.is_empty() || self.ranges.len() > MAX_BEAMS {
            return Err(format!(
                "a scan has 1..={MAX_BEAMS} beams, got {}",
                self.ranges.len()
            ));
        }
        if self.ranges.iter().flatten().any(|r| !r.is_finite()) {
            return Err("ranges must be finite numbers or null".into());
        }
        let gaps = (self.ranges.len() - 1) as f64;
        if gaps > 0.0 && self.angle_increment == 0.0 {
            return Err(format!(
                "{} beams with an angle_increment of 0",
                self.ranges.len()
            ));
        }
        if self.angle_increment.abs() * gaps > turn {
            return Err(format!(
                "{} beams {} rad apart span more than a turn",
                self.ranges.len(),
                self.angle_increment
            ));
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
    const MAX_BYTES: usize = MAX_POSE_BYTES;

    fn validate(&self) -> Result<(), String> {
        finite(
            "stamp, x, y, theta",
            &[self.stamp, self.x, self.y, self.theta],
        )?;
        if self.x.abs() > MAX_COORDINATE || self.y.abs() > MAX_COORDINATE {
            return Err(format!("x and y must be within {MAX_COORDINATE} m"));
        }
        Ok(())
    }
}
