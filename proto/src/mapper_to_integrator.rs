//! The topo-mapper asks the scan-integrator for what is seen from a lattice
//! point: its polar grid and a patch of the occupancy grid around it
//! (internal, query on [`crate::keys::polar`]).

use serde::{Deserialize, Serialize};

use crate::codec::{Internal, MessageKind, finite};
use crate::robot_to_toponet::MAX_COORDINATE;

/// Cells of a polar grid (56 angles x 21 rings).
pub const POLAR_CELLS: usize = 56 * 21;

/// Largest side (cells) of an occupancy patch.
pub const MAX_PATCH_SIDE: u32 = 1024;

/// Query payload: the point to look from (within [`MAX_COORDINATE`] of
/// the origin, like a pose).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PolarRequest {
    /// x (m) of the point.
    pub x: f64,
    /// y (m) of the point.
    pub y: f64,
    /// Half side (m) of the occupancy patch wanted around it (0: none).
    pub patch_half_extent: f64,
    /// Answer once a scan stamped at least this (s) is integrated, or on
    /// the integrator's deadline, whichever comes first.
    pub min_stamp: f64,
}

impl PolarRequest {
    /// A request.
    pub fn new(x: f64, y: f64, patch_half_extent: f64, min_stamp: f64) -> Self {
        PolarRequest {
            x,
            y,
            patch_half_extent,
            min_stamp,
        }
    }
}

impl Internal for PolarRequest {
    const KIND: MessageKind = MessageKind::PolarRequest;
    fn validate(&self) -> Result<(), String> {
        finite(
            "x, y, patch_half_extent, min_stamp",
            &[self.x, self.y, self.patch_half_extent, self.min_stamp],
        )?;
        if self.x.abs() > MAX_COORDINATE || self.y.abs() > MAX_COORDINATE {
            return Err(format!("x and y must be within {MAX_COORDINATE} m"));
        }
        if !(0.0..=10.0).contains(&self.patch_half_extent) {
            return Err("patch_half_extent must be within 0..=10 m".into());
        }
        Ok(())
    }
}

/// A square patch of an occupancy grid, axis-aligned with the map frame.
/// Cell `(i, j)` (index `j * side + i`) covers
/// `[origin_x + i * resolution, ...+resolution) x [origin_y + j * resolution, ...)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct OccupancyPatch {
    /// x (m) of the patch's lower-left corner.
    pub origin_x: f64,
    /// y (m) of the patch's lower-left corner.
    pub origin_y: f64,
    /// Cell size (m).
    pub resolution: f64,
    /// Cells per side.
    pub side: u32,
    /// `side * side` cell states: 0 occupied, 1 free, 2 unknown.
    pub cells: Vec<u8>,
}

impl OccupancyPatch {
    /// A patch.
    pub fn new(origin_x: f64, origin_y: f64, resolution: f64, side: u32, cells: Vec<u8>) -> Self {
        OccupancyPatch {
            origin_x,
            origin_y,
            resolution,
            side,
            cells,
        }
    }

    fn validate(&self) -> Result<(), String> {
        finite(
            "patch origin and resolution",
            &[self.origin_x, self.origin_y, self.resolution],
        )?;
        if self.resolution.is_nan() || self.resolution <= 0.0 {
            return Err("patch resolution must be positive".into());
        }
        if self.side > MAX_PATCH_SIDE {
            return Err(format!("patch side {} exceeds {MAX_PATCH_SIDE}", self.side));
        }
        let want = self.side as usize * self.side as usize;
        if self.cells.len() != want {
            return Err(format!(
                "patch of side {} needs {want} cells, got {}",
                self.side,
                self.cells.len()
            ));
        }
        cell_states("patch", &self.cells)
    }
}

/// Query reply: the polar grid seen from the requested point and the patch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PolarReply {
    /// The requested point, x (m).
    pub x: f64,
    /// The requested point, y (m).
    pub y: f64,
    /// Stamp (s) of the latest scan integrated.
    pub stamp: f64,
    /// [`POLAR_CELLS`] cell states, index `angle * 21 + ring`: 0 occupied, 1 free, 2 unknown.
    pub polar: Vec<u8>,
    /// The occupancy patch around the point.
    pub patch: OccupancyPatch,
}

impl PolarReply {
    /// A reply.
    pub fn new(x: f64, y: f64, stamp: f64, polar: Vec<u8>, patch: OccupancyPatch) -> Self {
        PolarReply {
            x,
            y,
            stamp,
            polar,
            patch,
        }
    }
}

impl Internal for PolarReply {
    const KIND: MessageKind = MessageKind::PolarReply;
    fn validate(&self) -> Result<(), String> {
        finite("x, y, stamp", &[self.x, self.y, self.stamp])?;
        polar_cells(&self.polar)?;
        self.patch.validate()
    }
}

/// `Err` unless `cells` is a polar grid's worth of valid cell states.
pub(crate) fn polar_cells(cells: &[u8]) -> Result<(), String> {
    if cells.len() != POLAR_CELLS {
        return Err(format!(
            "a polar grid has {POLAR_CELLS} cells, got {}",
            cells.len()
        ));
    }
    cell_states("polar grid", cells)
}

fn cell_states(what: &str, cells: &[u8]) -> Result<(), String> {
    match cells.iter().find(|&&c| c > 2) {
        Some(c) => Err(format!("{what} cell state {c} is not 0, 1 or 2")),
        None => Ok(()),
    }
}
