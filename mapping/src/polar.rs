//! Robot-centric polar occupancy grids (the place observation of DESIGN.md
//! section 5) and their extraction from any occupancy map by raytracing.
//!
//! # Convention
//!
//! A grid has [`NUM_ANGLES`] = 56 angular cells times [`NUM_RINGS`] = 21
//! rings; cell index = `angle * 21 + ring`. Angular cell `a` covers
//! map-frame bearings `[a, a + 1) * 2π / 56`, counter-clockwise from the
//! map's +x axis (grids are aligned with the map frame: the pose is
//! known, the heading is not used). Ring `r` covers distances
//! `[RING_EDGES[r], RING_EDGES[r + 1])`. View `v` (0..8, 45 degrees each)
//! is the contiguous index range `[v * 147, (v + 1) * 147)`.
//!
//! # Extraction
//!
//! The robot position is snapped to the centre of its map pixel (an error
//! of at most 0.71 pixel widths). From there, rays are cast at evenly
//! spaced bearings, dense enough that neighbouring rays are at most half a
//! pixel apart at [`OUTER_RADIUS`] (3,192 rays at 0.02 m), so every pixel of
//! the disc is crossed by at least one ray. Each ray walks the exact
//! sequence of pixels its line crosses (a 4-connected supercover, which
//! cannot slip through 8-connected diagonal walls; the walks are
//! precomputed). A pixel is *observed* when some ray reaches it: a ray
//! stops at the first pixel that is not free, after observing it, so
//! occupied pixels occlude, and so do unknown pixels (what the map cannot
//! confirm as free is not treated as see-through; off-map pixels are
//! unknown). The robot's own pixel is always see-through. Each observed
//! pixel is counted once, in the cell its centre falls in.
//!
//! A cell is occupied if more than 1% of the pixel centres inside it are
//! observed occupied, else free if more than 1% are observed free, else
//! unknown (the DGSM rule). Pixel counts per cell come from the same
//! precomputed geometry, cached per (resolution, map yaw).

use std::sync::{Arc, Mutex, OnceLock};

use crate::raycast::GridRay;

/// Angular cells over 360 degrees.
pub const NUM_ANGLES: usize = 56;
/// Radial rings.
pub const NUM_RINGS: usize = 21;
/// Cells of a grid (56 × 21 = 1176).
pub const NUM_CELLS: usize = NUM_ANGLES * NUM_RINGS;
/// 45-degree views of a grid.
pub const NUM_VIEWS: usize = 8;
/// Angular cells per view.
pub const ANGLES_PER_VIEW: usize = NUM_ANGLES / NUM_VIEWS;
/// Cells per view (7 × 21 = 147).
pub const CELLS_PER_VIEW: usize = ANGLES_PER_VIEW * NUM_RINGS;
/// Share of a cell's pixels that must be observed occupied (or free) to make it so.
pub const STATE_FRACTION: f64 = 0.01;
/// Inner radius of the first ring (m).
pub const INNER_RADIUS: f64 = 0.3;
/// Radial width of the first ring (m); each next ring is 1.15 times wider.
pub const FIRST_RING_WIDTH: f64 = 0.04;
/// Growth of ring widths from one ring to the next.
pub const RING_GROWTH: f64 = 1.15;
/// Ring boundaries (m): 0.3, 0.34, 0.386, ..., 5.052.
pub const RING_EDGES: [f64; NUM_RINGS + 1] = ring_edges();
/// Outer radius of the last ring (m), about 5.052.
pub const OUTER_RADIUS: f64 = RING_EDGES[NUM_RINGS];

const fn ring_edges() -> [f64; NUM_RINGS + 1] {
    let mut edges = [0.0; NUM_RINGS + 1];
    edges[0] = INNER_RADIUS;
    let mut width = FIRST_RING_WIDTH;
    let mut k = 1;
    while k <= NUM_RINGS {
        edges[k] = edges[k - 1] + width;
        width *= RING_GROWTH;
        k += 1;
    }
    edges
}

/// The state of a map pixel, a rolling-grid cell or a polar cell.
///
/// As bytes (`as u8`, [`CellState::from_u8`], [`PolarGrid::to_u8_vec`]):
/// 0 occupied, 1 free, 2 unknown.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum CellState {
    /// Something is there (0).
    Occupied = 0,
    /// Seen empty (1).
    Free = 1,
    /// Not observed (2).
    Unknown = 2,
}

impl CellState {
    /// The state of byte `v`: 0 occupied, 1 free, anything else unknown.
    #[inline]
    pub fn from_u8(v: u8) -> Self {
        match v {
            0 => CellState::Occupied,
            1 => CellState::Free,
            _ => CellState::Unknown,
        }
    }
}

/// Anything polar grids can be extracted from: a grid of [`CellState`]s
/// whose cell (i, j) covers grid coordinates `[i, i + 1) × [j, j + 1)`.
pub trait OccupancyMap {
    /// Metres per cell.
    fn resolution(&self) -> f64;

    /// Rotation (rad) of the grid's axes in the map frame.
    fn yaw(&self) -> f64 {
        0.0
    }

    /// Continuous grid coordinates (in cells) of map point (x, y).
    fn world_to_grid(&self, x: f64, y: f64) -> (f64, f64);

    /// The state of cell (i, j); unknown outside the grid.
    fn state(&self, i: i64, j: i64) -> CellState;
}

/// A map read `scale` times smaller: map point (x, y) of the view is map
/// point (x * scale, y * scale) of `map`, and a cell spans `resolution /
/// scale` of the view. Extracting a polar grid from it at (x / scale,
/// y / scale) gives the grid whose rings reach `scale` times as far from
/// (x, y), with the same 56 x 21 cells ([`PolarGrid::extract_scaled`]):
/// a wider look around a place for a model of the same shape. Every
/// pixel keeps its state, so visibility is the map's own.
#[derive(Debug, Clone, Copy)]
pub struct Scaled<'a, M: ?Sized> {
    map: &'a M,
    scale: f64,
}

impl<'a, M: OccupancyMap + ?Sized> Scaled<'a, M> {
    /// `None` unless `scale` is a positive finite number.
    pub fn new(map: &'a M, scale: f64) -> Option<Self> {
        (scale.is_finite() && scale > 0.0).then_some(Scaled { map, scale })
    }
}

impl<M: OccupancyMap + ?Sized> OccupancyMap for Scaled<'_, M> {
    fn resolution(&self) -> f64 {
        self.map.resolution() / self.scale
    }

    fn yaw(&self) -> f64 {
        self.map.yaw()
    }

    fn world_to_grid(&self, x: f64, y: f64) -> (f64, f64) {
        self.map.world_to_grid(x * self.scale, y * self.scale)
    }

    fn state(&self, i: i64, j: i64) -> CellState {
        self.map.state(i, j)
    }
}

/// A polar occupancy grid of [`NUM_CELLS`] cells, index `angle * 21 + ring`.
#[derive(Clone, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "Vec<CellState>", into = "Vec<CellState>")]
pub struct PolarGrid {
    cells: Vec<CellState>,
}

/// A cell list of the wrong length.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("a polar grid has {NUM_CELLS} cells, got {0}")]
pub struct WrongCellCount(pub usize);

impl TryFrom<Vec<CellState>> for PolarGrid {
    type Error = WrongCellCount;

    fn try_from(cells: Vec<CellState>) -> Result<Self, Self::Error> {
        if cells.len() == NUM_CELLS {
            Ok(PolarGrid { cells })
        } else {
            Err(WrongCellCount(cells.len()))
        }
    }
}

impl From<PolarGrid> for Vec<CellState> {
    fn from(grid: PolarGrid) -> Self {
        grid.cells
    }
}

/// How two grids agree on the cells both observe.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Agreement {
    /// Cells known (not unknown) in both grids.
    pub compared: usize,
    /// Compared cells with the same state.
    pub agreeing: usize,
}

impl Agreement {
    /// `agreeing / compared`; 1 when nothing is compared.
    pub fn fraction(&self) -> f64 {
        if self.compared == 0 {
            1.0
        } else {
            self.agreeing as f64 / self.compared as f64
        }
    }
}

impl PolarGrid {
    /// A grid with every cell unknown.
    pub fn unknown() -> Self {
        PolarGrid {
            cells: vec![CellState::Unknown; NUM_CELLS],
        }
    }

    /// The grid observed from map point (x, y) of a floor map.
    pub fn from_floor_map(map: &crate::cold::FloorMap, x: f64, y: f64) -> Self {
        Self::extract(map, x, y)
    }

    /// The grid observed from map point (x, y) of any occupancy map (see
    /// the module doc for the visibility and threshold rules).
    pub fn extract<M: OccupancyMap + ?Sized>(map: &M, x: f64, y: f64) -> Self {
        match PolarExtractor::shared(map.resolution(), map.yaw()) {
            Some(extractor) => extractor.extract(map, x, y),
            None => Self::unknown(),
        }
    }

    /// The grid observed from map point (x, y) with every ring `scale`
    /// times as far out (ring `r` covers `scale * RING_EDGES[r]` to `scale
    /// * RING_EDGES[r + 1]`; the rays are as dense in the map's pixels as
    /// at scale 1 over the farther disc). An unknown grid unless `scale`
    /// is a positive finite number. Scale 1 is [`PolarGrid::extract`].
    pub fn extract_scaled<M: OccupancyMap + ?Sized>(map: &M, x: f64, y: f64, scale: f64) -> Self {
        match Scaled::new(map, scale) {
            Some(view) => Self::extract(&view, x / scale, y / scale),
            None => Self::unknown(),
        }
    }

    /// The grid from bytes (0 occupied, 1 free, 2 unknown; any other value
    /// reads as unknown); `None` unless there are [`NUM_CELLS`] bytes.
    pub fn from_u8_slice(bytes: &[u8]) -> Option<Self> {
        (bytes.len() == NUM_CELLS).then(|| PolarGrid {
            cells: bytes.iter().map(|&b| CellState::from_u8(b)).collect(),
        })
    }

    /// The cells as bytes: 0 occupied, 1 free, 2 unknown.
    pub fn to_u8_vec(&self) -> Vec<u8> {
        self.cells.iter().map(|&c| c as u8).collect()
    }

    /// All cells, index `angle * 21 + ring`.
    pub fn cells(&self) -> &[CellState] {
        &self.cells
    }

    /// The index of cell (angle, ring).
    pub const fn index(angle: usize, ring: usize) -> usize {
        angle * NUM_RINGS + ring
    }

    /// Cell (angle, ring); `None` when either is out of range.
    pub fn get(&self, angle: usize, ring: usize) -> Option<CellState> {
        (angle < NUM_ANGLES && ring < NUM_RINGS).then(|| self.cells[Self::index(angle, ring)])
    }

    /// The 147 cells of view `v` (taken modulo 8): angular cells
    /// `7v .. 7v + 7`, bearings `[45v, 45(v + 1))` degrees.
    pub fn view(&self, v: usize) -> &[CellState] {
        let v = v % NUM_VIEWS;
        &self.cells[v * CELLS_PER_VIEW..(v + 1) * CELLS_PER_VIEW]
    }

    /// The grid turned counter-clockwise by `k` angular cells (negative:
    /// clockwise): what was at angle `a` is at angle `a + k` (mod 56).
    /// `rotate(7)` turns by one view.
    pub fn rotate(&self, k: i64) -> Self {
        let shift = k.rem_euclid(NUM_ANGLES as i64) as usize * NUM_RINGS;
        let mut cells = self.cells.clone();
        cells.rotate_right(shift);
        PolarGrid { cells }
    }

    /// How many cells are in `state`.
    pub fn count(&self, state: CellState) -> usize {
        self.cells.iter().filter(|&&c| c == state).count()
    }

    /// Agreement with `other` on the cells both observe.
    pub fn agreement(&self, other: &PolarGrid) -> Agreement {
        let mut a = Agreement::default();
        for (&p, &q) in self.cells.iter().zip(&other.cells) {
            if p != CellState::Unknown && q != CellState::Unknown {
                a.compared += 1;
                a.agreeing += usize::from(p == q);
            }
        }
        a
    }
}

/// Sentinel: the pixel lies in no polar cell (inside the inner radius or beyond the outer).
const NO_CELL: u16 = u16::MAX;

/// Largest gap (in pixels) between neighbouring rays at the outer radius.
const RAY_SPACING_PX: f64 = 0.5;

/// Precomputed rays and cell geometry for one pixel size and map yaw;
/// extracts polar grids from maps with those.
#[derive(Debug)]
pub struct PolarExtractor {
    resolution: f64,
    yaw: f64,
    /// Half the side of the pixel window around the robot's pixel.
    reach: i32,
    /// Concatenated ray steps: pixel offsets from the robot's pixel, in order along each ray.
    steps: Vec<(i16, i16)>,
    /// `ray_start[r]..ray_start[r + 1]` are ray r's steps.
    ray_start: Vec<u32>,
    /// Cell of each window pixel (index `(dy + reach) * side + dx + reach`), or `NO_CELL`.
    cell_of_pixel: Vec<u16>,
    /// Pixel centres inside each cell.
    pixel_count: Vec<u32>,
    /// Observed-pixel counts a cell must exceed to be occupied or free.
    min_count: Vec<f64>,
}

/// Pixel sizes polar extraction supports (m): below, the tables would be huge.
pub const SUPPORTED_RESOLUTIONS: std::ops::RangeInclusive<f64> = 0.005..=1.0;

impl PolarExtractor {
    /// Builds the tables for pixels of `resolution` metres on axes turned
    /// by `yaw` in the map frame; `None` outside [`SUPPORTED_RESOLUTIONS`]
    /// or for a non-finite yaw.
    pub fn new(resolution: f64, yaw: f64) -> Option<Self> {
        if !SUPPORTED_RESOLUTIONS.contains(&resolution) || !yaw.is_finite() {
            return None;
        }
        let outer_px = OUTER_RADIUS / resolution;
        let reach = outer_px.ceil() as i32 + 2;
        let side = (2 * reach + 1) as usize;
        let sector = std::f64::consts::TAU / NUM_ANGLES as f64;

        // Which cell each pixel centre falls in, and how many pixels each cell has.
        let mut cell_of_pixel = vec![NO_CELL; side * side];
        let mut pixel_count = vec![0u32; NUM_CELLS];
        for dy in -reach..=reach {
            for dx in -reach..=reach {
                let r = f64::from(dx).hypot(f64::from(dy)) * resolution;
                if (dx, dy) == (0, 0) || !(INNER_RADIUS..OUTER_RADIUS).contains(&r) {
                    continue;
                }
                let bearing =
                    (f64::from(dy).atan2(f64::from(dx)) + yaw).rem_euclid(std::f64::consts::TAU);
                let angle = ((bearing / sector) as usize).min(NUM_ANGLES - 1);
                let ring = RING_EDGES[1..]
                    .iter()
                    .position(|&e| r < e)
                    .unwrap_or(NUM_RINGS - 1);
                let c = PolarGrid::index(angle, ring);
                pixel_count[c] += 1;
                cell_of_pixel[(dy + reach) as usize * side + (dx + reach) as usize] = c as u16;
            }
        }

        // Rays from the robot's pixel centre, dense enough that neighbouring
        // rays are at most RAY_SPACING_PX apart at the outer radius.
        let per_sector =
            (std::f64::consts::TAU * outer_px / RAY_SPACING_PX / NUM_ANGLES as f64).ceil() as usize;
        let rays = per_sector.max(1) * NUM_ANGLES;
        let mut steps = Vec::new();
        let mut ray_start = Vec::with_capacity(rays + 1);
        let len = outer_px + 1.5;
        for r in 0..rays {
            ray_start.push(steps.len() as u32);
            let a = (r as f64 + 0.5) * std::f64::consts::TAU / rays as f64;
            for c in GridRay::new(0.5, 0.5, a.cos(), a.sin(), len).skip(1) {
                steps.push((c.i as i16, c.j as i16));
            }
        }
        ray_start.push(steps.len() as u32);
        Some(PolarExtractor {
            resolution,
            yaw,
            reach,
            steps,
            ray_start,
            cell_of_pixel,
            min_count: pixel_count
                .iter()
                .map(|&n| STATE_FRACTION * f64::from(n))
                .collect(),
            pixel_count,
        })
    }

    /// A shared extractor for this resolution and yaw, built on first use.
    pub fn shared(resolution: f64, yaw: f64) -> Option<Arc<PolarExtractor>> {
        static CACHE: OnceLock<Mutex<Vec<Arc<PolarExtractor>>>> = OnceLock::new();
        let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
        let mut cache = cache
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(e) = cache.iter().find(|e| {
            e.resolution.to_bits() == resolution.to_bits() && e.yaw.to_bits() == yaw.to_bits()
        }) {
            return Some(Arc::clone(e));
        }
        let e = Arc::new(PolarExtractor::new(resolution, yaw)?);
        cache.push(Arc::clone(&e));
        Some(e)
    }

    /// How many pixel centres lie inside cell `c` (`None` past the last cell).
    pub fn pixels_in_cell(&self, c: usize) -> Option<u32> {
        self.pixel_count.get(c).copied()
    }

    /// Rays cast per grid.
    pub fn rays(&self) -> usize {
        self.ray_start.len() - 1
    }

    /// The grid observed from map point (x, y). The map's resolution and
    /// yaw should be the extractor's; if not, the result is an unknown grid.
    pub fn extract<M: OccupancyMap + ?Sized>(&self, map: &M, x: f64, y: f64) -> PolarGrid {
        if map.resolution().to_bits() != self.resolution.to_bits()
            || map.yaw().to_bits() != self.yaw.to_bits()
        {
            return PolarGrid::unknown();
        }
        let (gx, gy) = map.world_to_grid(x, y);
        if !(gx.is_finite() && gy.is_finite()) || gx.abs() > 1e12 || gy.abs() > 1e12 {
            return PolarGrid::unknown();
        }
        let (occupied, free) = self.observed(map, gx.floor() as i64, gy.floor() as i64);
        let cells = (0..NUM_CELLS)
            .map(|c| {
                if f64::from(occupied[c]) > self.min_count[c] {
                    CellState::Occupied
                } else if f64::from(free[c]) > self.min_count[c] {
                    CellState::Free
                } else {
                    CellState::Unknown
                }
            })
            .collect();
        PolarGrid { cells }
    }

    /// Observed (occupied, free) pixel counts per cell from pixel (ci, cj).
    fn observed<M: OccupancyMap + ?Sized>(
        &self,
        map: &M,
        ci: i64,
        cj: i64,
    ) -> ([u32; NUM_CELLS], [u32; NUM_CELLS]) {
        let reach = self.reach;
        let side = (2 * reach + 1) as usize;
        let mut seen = vec![false; side * side];
        let mut occupied = [0u32; NUM_CELLS];
        let mut free = [0u32; NUM_CELLS];
        for r in 0..self.rays() {
            let ray = &self.steps[self.ray_start[r] as usize..self.ray_start[r + 1] as usize];
            for &(dx, dy) in ray {
                let state = map.state(ci + i64::from(dx), cj + i64::from(dy));
                let local =
                    (i32::from(dy) + reach) as usize * side + (i32::from(dx) + reach) as usize;
                if !seen[local] {
                    seen[local] = true;
                    let c = self.cell_of_pixel[local];
                    if c != NO_CELL {
                        match state {
                            CellState::Occupied => occupied[c as usize] += 1,
                            CellState::Free => free[c as usize] += 1,
                            CellState::Unknown => {}
                        }
                    }
                }
                if state != CellState::Free {
                    break;
                }
            }
        }
        (occupied, free)
    }
}

/// The points around a place that its grid is also seen from: `count`
/// points evenly spaced on a circle of `radius` metres (the first on the
/// map's +x axis), each kept only where the straight segment from the place
/// to it crosses free cells alone (so no view looks from behind a wall or
/// from unknown space). A robot at a place sees it from many nearby poses;
/// the place model's value for the place is the mean over its views (see
/// `PlaceModel::log_likelihoods_of_views` in `toponet-model`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ViewRing {
    /// Points on the circle (0: the place's own grid only).
    pub count: usize,
    /// Radius of the circle, metres.
    pub radius: f64,
}

impl ViewRing {
    /// No extra views: the place's own grid alone.
    pub const NONE: ViewRing = ViewRing {
        count: 0,
        radius: 0.0,
    };

    /// The default: eight points 0.2 m around the place.
    pub const DEFAULT: ViewRing = ViewRing {
        count: 8,
        radius: 0.2,
    };

    /// Most points a ring may have.
    pub const MAX_COUNT: usize = 64;

    /// Most radius (m) a ring may have.
    pub const MAX_RADIUS: f64 = 2.0;

    /// `Err` with the reason unless count and radius are within bounds.
    pub fn validate(&self) -> Result<(), String> {
        if self.count > Self::MAX_COUNT {
            return Err(format!(
                "a view ring has at most {} points, got {}",
                Self::MAX_COUNT,
                self.count
            ));
        }
        if !(self.radius.is_finite() && (0.0..=Self::MAX_RADIUS).contains(&self.radius)) {
            return Err(format!(
                "a view ring's radius must be within 0..={} m, got {}",
                Self::MAX_RADIUS,
                self.radius
            ));
        }
        Ok(())
    }

    /// The ring's points around (x, y) that are in line of sight of it
    /// through free cells of `map`, in angular order.
    pub fn points<M: OccupancyMap + ?Sized>(&self, map: &M, x: f64, y: f64) -> Vec<(f64, f64)> {
        if self.validate().is_err() || self.radius == 0.0 {
            return Vec::new();
        }
        let (gx, gy) = map.world_to_grid(x, y);
        if !(gx.is_finite() && gy.is_finite()) {
            return Vec::new();
        }
        let start = (gx.floor() as i64, gy.floor() as i64);
        let mut out = Vec::with_capacity(self.count);
        for k in 0..self.count {
            let a = std::f64::consts::TAU * k as f64 / self.count as f64;
            let (px, py) = (x + self.radius * a.cos(), y + self.radius * a.sin());
            let (hx, hy) = map.world_to_grid(px, py);
            // Samples a quarter cell apart: no cell the segment crosses
            // by more than that is skipped.
            let steps = (4.0 * (hx - gx).hypot(hy - gy)).ceil().max(1.0) as usize;
            let clear = (1..=steps).all(|i| {
                let t = i as f64 / steps as f64;
                let c = (
                    (gx + t * (hx - gx)).floor() as i64,
                    (gy + t * (hy - gy)).floor() as i64,
                );
                c == start || map.state(c.0, c.1) == CellState::Free
            });
            if clear {
                out.push((px, py));
            }
        }
        out
    }

    /// The grids seen from [`ViewRing::points`], without the place's own.
    pub fn views<M: OccupancyMap + ?Sized>(&self, map: &M, x: f64, y: f64) -> Vec<PolarGrid> {
        self.points(map, x, y)
            .into_iter()
            .map(|(px, py)| PolarGrid::extract(map, px, py))
            .collect()
    }

    /// The place's own grid followed by its [`ViewRing::views`] (never empty).
    pub fn grids<M: OccupancyMap + ?Sized>(&self, map: &M, x: f64, y: f64) -> Vec<PolarGrid> {
        let mut out = vec![PolarGrid::extract(map, x, y)];
        out.extend(self.views(map, x, y));
        out
    }
}

impl Default for ViewRing {
    fn default() -> Self {
        Self::DEFAULT
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cold::FloorMap;
    use std::f64::consts::TAU;

    #[test]
    fn ring_edges_match_design() {
        let listed = [
            (0.3, 3),
            (0.34, 3),
            (0.386, 3),
            (0.439, 3),
            (0.50, 2),
            (0.57, 2),
            (0.65, 2),
            (0.743, 3),
            (0.849, 3),
            (0.971, 3),
            (1.112, 3),
            (1.274, 3),
            (1.46, 2),
            (1.674, 3),
            (1.92, 2),
            (2.203, 3),
            (2.529, 3),
            (2.903, 3),
            (3.333, 3),
            (3.828, 3),
            (4.398, 3),
            (5.052, 3),
        ];
        for (k, (value, decimals)) in listed.iter().enumerate() {
            let tol = 0.5 * 10f64.powi(-decimals) + 1e-9;
            assert!(
                (RING_EDGES[k] - value).abs() <= tol,
                "edge {k}: {} vs {value}",
                RING_EDGES[k]
            );
        }
    }

    #[test]
    fn views_and_indices_are_contiguous() {
        let mut grid = PolarGrid::unknown();
        for a in 0..NUM_ANGLES {
            for r in 0..NUM_RINGS {
                if a / ANGLES_PER_VIEW == 3 {
                    grid.cells[PolarGrid::index(a, r)] = CellState::Free;
                }
            }
        }
        assert!(grid.view(3).iter().all(|&c| c == CellState::Free));
        assert_eq!(grid.count(CellState::Free), CELLS_PER_VIEW);
        assert_eq!(PolarGrid::index(1, 0), 21);
        assert_eq!(grid.get(21, 0), Some(CellState::Free));
        assert_eq!(grid.get(56, 0), None);
        assert_eq!(grid.get(0, 21), None);
        let turned = grid.rotate(7);
        assert!(turned.view(4).iter().all(|&c| c == CellState::Free));
        assert_eq!(turned.rotate(-7), grid);
        assert_eq!(grid.rotate(56), grid);
        let bytes = grid.to_u8_vec();
        assert_eq!(PolarGrid::from_u8_slice(&bytes), Some(grid.clone()));
        assert!(PolarGrid::from_u8_slice(&bytes[1..]).is_none());
        let json = serde_json::to_string(&grid).unwrap();
        assert_eq!(serde_json::from_str::<PolarGrid>(&json).unwrap(), grid);
        assert!(serde_json::from_str::<PolarGrid>("[\"Free\"]").is_err());
    }

    /// A map of `half` metres around the origin at 0.02 m, with `paint`
    /// deciding each pixel's state from its centre.
    fn synthetic(half: f64, paint: impl Fn(f64, f64) -> CellState) -> FloorMap {
        let res = 0.02;
        let n = (2.0 * half / res).round() as usize;
        let mut cells = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                let x = -half + (i as f64 + 0.5) * res;
                let y = -half + (j as f64 + 0.5) * res;
                cells.push(paint(x, y));
            }
        }
        FloorMap::from_cells(n, n, res, [-half, -half, 0.0], &cells).unwrap()
    }

    /// A square room centred on the origin: free inside `wall`, a wall
    /// 0.04 m thick at |x| or |y| in `[wall, wall + 0.04)`, unknown beyond.
    fn square_room(half: f64, wall: f64) -> FloorMap {
        synthetic(half, |x, y| {
            let m = x.abs().max(y.abs());
            if m < wall {
                CellState::Free
            } else if m < wall + 0.04 {
                CellState::Occupied
            } else {
                CellState::Unknown
            }
        })
    }

    fn ring_of(r: f64) -> usize {
        RING_EDGES[1..].iter().position(|&e| r < e).unwrap()
    }

    #[test]
    fn view_ring_keeps_the_points_in_line_of_sight() {
        // Free everywhere but a wall 0.04 m thick at x in [0.1, 0.14) and
        // an unknown patch at y > 0.12 (x < 0.1).
        let map = synthetic(3.0, |x, y| {
            if (0.1..0.14).contains(&x) {
                CellState::Occupied
            } else if y > 0.12 && x < 0.1 {
                CellState::Unknown
            } else {
                CellState::Free
            }
        });
        let ring = ViewRing {
            count: 4,
            radius: 0.2,
        };
        // From (0.01, 0.01): +x (behind the wall) and +y (unknown) are
        // cut; -x and -y are clear.
        let pts = ring.points(&map, 0.01, 0.01);
        assert_eq!(pts.len(), 2, "{pts:?}");
        assert!((pts[0].0 - (-0.19)).abs() < 1e-9 && (pts[0].1 - 0.01).abs() < 1e-9);
        assert!((pts[1].0 - 0.01).abs() < 1e-9 && (pts[1].1 - (-0.19)).abs() < 1e-9);
        let grids = ring.grids(&map, 0.01, 0.01);
        assert_eq!(grids.len(), 3);
        assert_eq!(grids[0], PolarGrid::from_floor_map(&map, 0.01, 0.01));
        assert_eq!(grids[1], PolarGrid::from_floor_map(&map, -0.19, 0.01));
        assert_eq!(grids[1..], ring.views(&map, 0.01, 0.01)[..]);
        // Moving the viewpoint changes what it sees.
        assert_ne!(grids[0], grids[1]);
        // Far from the wall and the patch, every point is kept.
        assert_eq!(ring.points(&map, -1.5, -1.5).len(), 4);
        // No ring, no extra views; out-of-bounds rings give none either.
        assert!(ViewRing::NONE.points(&map, -1.5, -1.5).is_empty());
        assert_eq!(ViewRing::NONE.grids(&map, -1.5, -1.5).len(), 1);
        let bad = ViewRing {
            count: 8,
            radius: f64::NAN,
        };
        assert!(bad.validate().is_err());
        assert!(bad.points(&map, -1.5, -1.5).is_empty());
        assert!(
            ViewRing {
                count: 1000,
                radius: 0.2
            }
            .validate()
            .is_err()
        );
        assert!(ViewRing::DEFAULT.validate().is_ok());
    }

    #[test]
    fn a_scaled_grid_reaches_as_many_times_as_far() {
        // A room 14 m across: walls at |x| or |y| in [7.0, 7.04), unknown beyond.
        let map = square_room(8.0, 7.0);
        let (x, y) = (1.01, 0.51);
        // At scale 1 every wall is beyond the last ring: all free.
        let near = PolarGrid::extract_scaled(&map, x, y, 1.0);
        assert_eq!(near, PolarGrid::from_floor_map(&map, x, y));
        assert_eq!(near.count(CellState::Free), NUM_CELLS);
        // At scale 2 the east wall, 6 m away, sits where 3 m sits at scale
        // 1 (ring 17, 2.903..3.333 m), the west one, 8 m away, where 4 m
        // does (ring 19, 3.828..4.398 m); nothing behind them is seen.
        let far = PolarGrid::extract_scaled(&map, x, y, 2.0);
        for (a, wall) in [(0, 6.0), (NUM_ANGLES / 2, 8.0)] {
            let mid = (a as f64 + 0.5) * TAU / NUM_ANGLES as f64;
            let r = ring_of((wall / mid.cos().abs()) / 2.0);
            assert_eq!(far.get(a, r), Some(CellState::Occupied), "a {a}");
            assert!(
                (0..r).all(|k| far.get(a, k) == Some(CellState::Free)),
                "a {a}"
            );
            assert!(
                (r + 2..NUM_RINGS).all(|k| far.get(a, k) == Some(CellState::Unknown)),
                "a {a}"
            );
        }
        assert_eq!((ring_of(3.0), ring_of(4.0)), (17, 19));
        // A scale that is no scale gives an unknown grid.
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert_eq!(
                PolarGrid::extract_scaled(&map, x, y, bad),
                PolarGrid::unknown()
            );
        }
    }

    #[test]
    fn square_room_walls_sit_in_the_right_rings() {
        // Walls 0.04 m thick at |x| or |y| in [2.0, 2.04); beyond: unknown.
        let map = square_room(6.0, 2.0);
        let grid = PolarGrid::from_floor_map(&map, 0.01, 0.01);
        for a in 0..NUM_ANGLES {
            let mid = (a as f64 + 0.5) * TAU / NUM_ANGLES as f64;
            let wall = 2.0 / mid.cos().abs().max(mid.sin().abs());
            // Rings wholly inside the room are free, rings wholly behind the wall unknown.
            for r in 0..NUM_RINGS {
                let state = grid.get(a, r).unwrap();
                if RING_EDGES[r + 1] < 1.99 {
                    assert_eq!(state, CellState::Free, "a {a} r {r}");
                }
                if RING_EDGES[r] > 2.04 * std::f64::consts::SQRT_2 + 0.05 {
                    assert_eq!(state, CellState::Unknown, "a {a} r {r}");
                }
            }
            assert_eq!(
                grid.get(a, ring_of(wall + 0.01)).unwrap(),
                CellState::Occupied,
                "a {a}: wall at {wall}"
            );
        }
        // Along the axes the wall ring (1.92..2.203) is occupied and nothing past it is seen.
        assert_eq!(grid.get(0, 14), Some(CellState::Occupied));
        assert_eq!(grid.get(0, 15), Some(CellState::Unknown));
        assert_eq!(grid.get(0, 13), Some(CellState::Free));
    }

    #[test]
    fn a_wall_hides_what_is_behind_it() {
        // Open free space with a wall segment at x in [1.0, 1.04), |y| < 0.3.
        let map = synthetic(6.0, |x, y| {
            if (1.0..1.04).contains(&x) && y.abs() < 0.3 {
                CellState::Occupied
            } else {
                CellState::Free
            }
        });
        let grid = PolarGrid::from_floor_map(&map, 0.01, 0.01);
        // Bearing 0 is angular cell 0 (and 55 just below it): the wall at 1.0 m
        // is ring 9 (0.971..1.112); everything further out is hidden.
        assert_eq!(grid.get(0, 9), Some(CellState::Occupied));
        for r in 11..NUM_RINGS {
            assert_eq!(grid.get(0, r), Some(CellState::Unknown), "ring {r}");
            assert_eq!(grid.get(55, r), Some(CellState::Unknown), "ring {r}");
        }
        for r in 0..9 {
            assert_eq!(grid.get(0, r), Some(CellState::Free), "ring {r}");
        }
        // The opposite direction is open all the way.
        for r in 0..NUM_RINGS {
            assert_eq!(grid.get(28, r), Some(CellState::Free));
        }
    }

    #[test]
    fn unknown_space_stops_sight_and_reads_unknown() {
        // Free for y < 1, unknown above, a free pocket beyond the unknown band.
        let map = synthetic(6.0, |_, y| {
            if !(1.0..=2.0).contains(&y) {
                CellState::Free
            } else {
                CellState::Unknown
            }
        });
        let grid = PolarGrid::from_floor_map(&map, 0.01, 0.01);
        let up = NUM_ANGLES / 4; // bearing 90 degrees
        for r in 0..NUM_RINGS {
            let expect = if RING_EDGES[r + 1] <= 1.0 {
                CellState::Free
            } else {
                CellState::Unknown
            };
            if RING_EDGES[r + 1] <= 1.0 || RING_EDGES[r] >= 1.0 {
                assert_eq!(grid.get(up, r), Some(expect), "ring {r}");
            }
        }
        let down = 3 * NUM_ANGLES / 4;
        assert!((0..NUM_RINGS).all(|r| grid.get(down, r) == Some(CellState::Free)));
    }

    #[test]
    fn diagonal_walls_do_not_leak() {
        // An 8-connected one-pixel diagonal wall x = y + 1 (in pixels).
        let map = synthetic(6.0, |x, y| {
            let (i, j) = ((x / 0.02).floor() as i64, (y / 0.02).floor() as i64);
            if i - j == 50 {
                CellState::Occupied
            } else {
                CellState::Free
            }
        });
        let grid = PolarGrid::from_floor_map(&map, 0.01, 0.01);
        // Beyond the wall (bearing about -45 degrees: angular cell 48..49), rings past 1.2 m are hidden.
        for r in ring_of(1.0)..NUM_RINGS {
            assert_eq!(grid.get(49, r), Some(CellState::Unknown), "ring {r}");
        }
    }

    #[test]
    fn off_map_and_degenerate_positions_read_unknown() {
        let map = synthetic(1.0, |_, _| CellState::Free);
        assert_eq!(
            PolarGrid::from_floor_map(&map, 100.0, 0.0),
            PolarGrid::unknown()
        );
        assert_eq!(
            PolarGrid::from_floor_map(&map, f64::NAN, 0.0),
            PolarGrid::unknown()
        );
        let grid = PolarGrid::from_floor_map(&map, 0.0, 0.0);
        assert_eq!(grid.get(0, 0), Some(CellState::Free));
        assert_eq!(grid.get(0, NUM_RINGS - 1), Some(CellState::Unknown));
    }

    #[test]
    fn every_cell_has_pixels_at_two_centimetres() {
        let e = PolarExtractor::new(0.02, 0.0).unwrap();
        assert!(e.min_count.iter().all(|&m| m > 0.0));
        assert_eq!(e.rays(), 3192);
        // In open space the rays observe every pixel of the disc.
        let map = synthetic(6.0, |_, _| CellState::Free);
        let (occupied, free) = e.observed(&map, 300, 300);
        assert_eq!(free.to_vec(), e.pixel_count);
        assert!(occupied.iter().all(|&n| n == 0));
        let total: u32 = e.pixel_count.iter().sum();
        assert!((198_000..202_000).contains(&total), "{total}");
        assert!(PolarExtractor::new(0.0001, 0.0).is_none());
    }
}
