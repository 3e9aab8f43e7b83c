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

/// Most extra views of one place (grids seen from points around it).
pub const MAX_VIEWS: u32 = 64;

/// Largest radius (m) of the circle the extra views are seen from.
pub const MAX_VIEW_RADIUS: f64 = 2.0;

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
    /// Extra views wanted: grids also seen from this many points evenly
    /// spaced on a circle of `view_radius` around the point (the first on
    /// +x), each only where the point sees it through free space; at most
    /// [`MAX_VIEWS`] (0: none).
    pub view_count: u32,
    /// Radius (m) of that circle, within 0..=[`MAX_VIEW_RADIUS`].
    pub view_radius: f64,
}

impl PolarRequest {
    /// A request without extra views.
    pub fn new(x: f64, y: f64, patch_half_extent: f64, min_stamp: f64) -> Self {
        PolarRequest {
            x,
            y,
            patch_half_extent,
            min_stamp,
            view_count: 0,
            view_radius: 0.0,
        }
    }

    /// The request with `count` extra views on a circle of `radius` m.
    pub fn with_views(mut self, count: u32, radius: f64) -> Self {
        self.view_count = count;
        self.view_radius = radius;
        self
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
        if self.view_count > MAX_VIEWS {
            return Err(format!(
                "view_count {} exceeds {MAX_VIEWS}",
                self.view_count
            ));
        }
        finite("view_radius", &[self.view_radius])?;
        if !(0.0..=MAX_VIEW_RADIUS).contains(&self.view_radius) {
            return Err(format!(
                "view_radius must be within 0..={MAX_VIEW_RADIUS} m"
            ));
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
    /// The extra views asked for that could be seen, each [`POLAR_CELLS`]
    /// cell states like `polar`, in angular order of their points.
    pub views: Vec<Vec<u8>>,
}

impl PolarReply {
    /// A reply without extra views.
    pub fn new(x: f64, y: f64, stamp: f64, polar: Vec<u8>, patch: OccupancyPatch) -> Self {
        PolarReply {
            x,
            y,
            stamp,
            polar,
            patch,
            views: Vec::new(),
        }
    }

    /// The reply with these extra views.
    pub fn with_views(mut self, views: Vec<Vec<u8>>) -> Self {
        self.views = views;
        self
    }
}

/// `Err` unless `views` are at most [`MAX_VIEWS`] polar grids.
pub(crate) fn view_cells(views: &[Vec<u8>]) -> Result<(), String> {
    if views.len() > MAX_VIEWS as usize {
        return Err(format!("{} views exceed {MAX_VIEWS}", views.len()));
    }
    for (k, v) in views.iter().enumerate() {
        polar_cells(v).map_err(|e| format!("view {k}: {e}"))?;
    }
    Ok(())
}

impl Internal for PolarReply {
    const KIND: MessageKind = MessageKind::PolarReply;
    fn validate(&self) -> Result<(), String> {
        finite("x, y, stamp", &[self.x, self.y, self.stamp])?;
        polar_cells(&self.polar)?;
        view_cells(&self.views)?;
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
