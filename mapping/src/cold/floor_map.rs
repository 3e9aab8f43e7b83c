//! Occupancy floor maps in the ROS map_server format (YAML metadata plus a
//! grey image), stored as one [`CellState`] byte per pixel.

use std::path::{Path, PathBuf};

use super::{ColdError, read_text};
use crate::polar::{CellState, OccupancyMap};

/// The fields of a map_server YAML file.
#[derive(Debug, Clone, PartialEq)]
pub struct MapMetadata {
    /// The `image:` entry, as written.
    pub image: String,
    /// Metres per pixel.
    pub resolution: f64,
    /// Map-frame pose `[x, y, yaw]` of the lower-left pixel's lower-left corner.
    pub origin: [f64; 3],
    /// Whether white means occupied (`negate: 1`).
    pub negate: bool,
    /// Occupancy probability above which a pixel is occupied.
    pub occupied_thresh: f64,
    /// Occupancy probability below which a pixel is free.
    pub free_thresh: f64,
}

impl MapMetadata {
    /// Parses map_server YAML text (flat `key: value` lines); `path` names
    /// the file in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ColdError> {
        let mut image = None;
        let mut resolution = None;
        let mut origin = None;
        let mut negate = None;
        let mut occupied = None;
        let mut free = None;
        for (k, raw) in text.lines().enumerate() {
            let line_no = k + 1;
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                return Err(ColdError::parse(path, line_no, "expected `key: value`"));
            };
            let key = key.trim();
            let value = value.trim();
            let number = |v: &str| -> Result<f64, ColdError> {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| {
                        ColdError::parse(path, line_no, format!("{key}: {v:?} is not a number"))
                    })
            };
            let slot_taken = match key {
                "image" => {
                    let v = value.trim_matches(|c| c == '"' || c == '\'').to_string();
                    if v.is_empty() {
                        return Err(ColdError::parse(path, line_no, "image: empty file name"));
                    }
                    image.replace(v).is_some()
                }
                "resolution" => {
                    let r = number(value)?;
                    if r <= 0.0 {
                        return Err(ColdError::parse(path, line_no, "resolution must be > 0"));
                    }
                    resolution.replace(r).is_some()
                }
                "origin" => {
                    let inner = value
                        .strip_prefix('[')
                        .and_then(|v| v.strip_suffix(']'))
                        .ok_or_else(|| {
                            ColdError::parse(path, line_no, "origin: expected [x, y, yaw]")
                        })?;
                    let parts: Vec<&str> = inner.split(',').map(str::trim).collect();
                    if parts.len() != 3 {
                        return Err(ColdError::parse(
                            path,
                            line_no,
                            format!("origin: expected 3 values, found {}", parts.len()),
                        ));
                    }
                    let o = [number(parts[0])?, number(parts[1])?, number(parts[2])?];
                    origin.replace(o).is_some()
                }
                "negate" => {
                    let n = match value {
                        "0" | "false" => false,
                        "1" | "true" => true,
                        _ => {
                            return Err(ColdError::parse(
                                path,
                                line_no,
                                format!("negate: {value:?} is not 0 or 1"),
                            ));
                        }
                    };
                    negate.replace(n).is_some()
                }
                "occupied_thresh" => occupied.replace(number(value)?).is_some(),
                "free_thresh" => free.replace(number(value)?).is_some(),
                // `mode` and other map_server keys do not change how COLD maps read.
                _ => false,
            };
            if slot_taken {
                return Err(ColdError::parse(
                    path,
                    line_no,
                    format!("duplicate key {key}"),
                ));
            }
        }
        let missing = |field: &str| ColdError::invalid(path, format!("missing field `{field}`"));
        let meta = MapMetadata {
            image: image.ok_or_else(|| missing("image"))?,
            resolution: resolution.ok_or_else(|| missing("resolution"))?,
            origin: origin.ok_or_else(|| missing("origin"))?,
            negate: negate.unwrap_or(false),
            occupied_thresh: occupied.unwrap_or(0.65),
            free_thresh: free.unwrap_or(0.196),
        };
        if !(0.0..=1.0).contains(&meta.free_thresh)
            || !(0.0..=1.0).contains(&meta.occupied_thresh)
            || meta.free_thresh > meta.occupied_thresh
        {
            return Err(ColdError::invalid(
                path,
                "thresholds must satisfy 0 <= free_thresh <= occupied_thresh <= 1",
            ));
        }
        Ok(meta)
    }

    /// The state of a grey value under these thresholds.
    ///
    /// With `negate: 0` the three values of COLD maps are fixed (0
    /// occupied, 254 free, 205 unknown); any other value, or any value with
    /// `negate: 1`, goes through map_server's rule: p = (255 - v) / 255
    /// (p = v / 255 when negated), occupied if p > occupied_thresh, free if
    /// p < free_thresh, unknown otherwise.
    pub fn classify(&self, v: u8) -> CellState {
        if !self.negate {
            match v {
                0 => return CellState::Occupied,
                254 => return CellState::Free,
                205 => return CellState::Unknown,
                _ => {}
            }
        }
        let p = if self.negate {
            f64::from(v) / 255.0
        } else {
            (255.0 - f64::from(v)) / 255.0
        };
        if p > self.occupied_thresh {
            CellState::Occupied
        } else if p < self.free_thresh {
            CellState::Free
        } else {
            CellState::Unknown
        }
    }
}

/// An occupancy floor map: a grid of occupied, free and unknown pixels in
/// the map frame.
///
/// Pixel (i, j) is column i and row j counted from the bottom: its centre is
/// the map point `origin + R(yaw) * ((i + 0.5) * res, (j + 0.5) * res)`. For an
/// image H pixels high, image row r is grid row j = H - 1 - r (the ROS
/// map_server convention of the data README).
#[derive(Debug, Clone)]
pub struct FloorMap {
    width: usize,
    height: usize,
    resolution: f64,
    origin: [f64; 3],
    cos_yaw: f64,
    sin_yaw: f64,
    /// `CellState as u8`, row-major from the bottom row: index `j * width + i`.
    cells: Vec<u8>,
}

impl FloorMap {
    /// Loads a map_server YAML file and the image it names. The image is
    /// looked up beside the YAML file; when the named file is missing,
    /// `map.png` beside it is tried (the COLD YAML files name `map.pgm` but
    /// ship `map.png`). PNG (any colour type, converted to grey) and binary
    /// PGM (P5, 8 bit) images are read.
    pub fn load(yaml_path: impl AsRef<Path>) -> Result<Self, ColdError> {
        let yaml_path = yaml_path.as_ref();
        let meta = MapMetadata::parse(&read_text(yaml_path)?, yaml_path)?;
        let image_path = image_path_of(yaml_path, &meta)?;
        let (width, height, grey) = read_grey_image(&image_path)?;
        let mut cells = vec![CellState::Unknown as u8; width * height];
        for r in 0..height {
            let j = height - 1 - r;
            let src = &grey[r * width..(r + 1) * width];
            let dst = &mut cells[j * width..(j + 1) * width];
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = meta.classify(v) as u8;
            }
        }
        Ok(Self::from_raw(
            width,
            height,
            meta.resolution,
            meta.origin,
            cells,
        ))
    }

    /// A map from cells given in code: `cells[j * width + i]` is pixel
    /// (i, j), row j counted from the bottom (y grows with j); `origin` is
    /// `[x, y, yaw]` of the corner of pixel (0, 0).
    ///
    /// Returns `None` when `cells.len() != width * height` or the
    /// resolution is not a positive finite number.
    pub fn from_cells(
        width: usize,
        height: usize,
        resolution: f64,
        origin: [f64; 3],
        cells: &[CellState],
    ) -> Option<Self> {
        if cells.len() != width.checked_mul(height)?
            || !(resolution.is_finite() && resolution > 0.0)
            || origin.iter().any(|v| !v.is_finite())
        {
            return None;
        }
        let cells = cells.iter().map(|&c| c as u8).collect();
        Some(Self::from_raw(width, height, resolution, origin, cells))
    }

    fn from_raw(
        width: usize,
        height: usize,
        resolution: f64,
        origin: [f64; 3],
        cells: Vec<u8>,
    ) -> Self {
        let (sin_yaw, cos_yaw) = origin[2].sin_cos();
        FloorMap {
            width,
            height,
            resolution,
            origin,
            cos_yaw,
            sin_yaw,
            cells,
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Metres per pixel.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// `[x, y, yaw]` of the corner of pixel (0, 0) in the map frame.
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }

    /// The pixel (i, j) containing map point (x, y), `None` outside the map.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let (gx, gy) = self.world_to_grid(x, y);
        if !(gx >= 0.0 && gy >= 0.0) {
            return None;
        }
        let (i, j) = (gx.floor() as usize, gy.floor() as usize);
        (i < self.width && j < self.height).then_some((i, j))
    }

    /// The map point at the centre of pixel (i, j).
    pub fn cell_center(&self, i: usize, j: usize) -> (f64, f64) {
        let gx = (i as f64 + 0.5) * self.resolution;
        let gy = (j as f64 + 0.5) * self.resolution;
        (
            self.origin[0] + self.cos_yaw * gx - self.sin_yaw * gy,
            self.origin[1] + self.sin_yaw * gx + self.cos_yaw * gy,
        )
    }

    /// The state of pixel (i, j); unknown outside the map.
    pub fn cell(&self, i: usize, j: usize) -> CellState {
        if i < self.width && j < self.height {
            CellState::from_u8(self.cells[j * self.width + i])
        } else {
            CellState::Unknown
        }
    }

    /// The state at map point (x, y); unknown outside the map.
    pub fn state_at(&self, x: f64, y: f64) -> CellState {
        match self.cell_at(x, y) {
            Some((i, j)) => self.cell(i, j),
            None => CellState::Unknown,
        }
    }

    /// Whether map point (x, y) lies on a free pixel.
    pub fn is_free(&self, x: f64, y: f64) -> bool {
        self.state_at(x, y) == CellState::Free
    }

    /// Whether map point (x, y) lies on an occupied pixel.
    pub fn is_occupied(&self, x: f64, y: f64) -> bool {
        self.state_at(x, y) == CellState::Occupied
    }

    /// Whether map point (x, y) lies on an unknown pixel or off the map.
    pub fn is_unknown(&self, x: f64, y: f64) -> bool {
        self.state_at(x, y) == CellState::Unknown
    }

    /// The raw cells, `CellState as u8`, index `j * width + i`.
    pub fn cells(&self) -> &[u8] {
        &self.cells
    }
}

impl OccupancyMap for FloorMap {
    fn resolution(&self) -> f64 {
        self.resolution
    }

    fn yaw(&self) -> f64 {
        self.origin[2]
    }

    fn world_to_grid(&self, x: f64, y: f64) -> (f64, f64) {
        let dx = x - self.origin[0];
        let dy = y - self.origin[1];
        (
            (self.cos_yaw * dx + self.sin_yaw * dy) / self.resolution,
            (-self.sin_yaw * dx + self.cos_yaw * dy) / self.resolution,
        )
    }

    #[inline]
    fn state(&self, i: i64, j: i64) -> CellState {
        if i >= 0 && j >= 0 && (i as usize) < self.width && (j as usize) < self.height {
            CellState::from_u8(self.cells[j as usize * self.width + i as usize])
        } else {
            CellState::Unknown
        }
    }
}

/// The image a map_server YAML file names, looked up beside it, or
/// `map.png` beside it when the named file is missing.
fn image_path_of(yaml_path: &Path, meta: &MapMetadata) -> Result<PathBuf, ColdError> {
    let dir = yaml_path.parent().unwrap_or(Path::new("."));
    let named = dir.join(&meta.image);
    if named.is_file() {
        return Ok(named);
    }
    let fallback = dir.join("map.png");
    if !fallback.is_file() {
        return Err(ColdError::invalid(
            yaml_path,
            format!(
                "image {} not found, nor {}",
                named.display(),
                fallback.display()
            ),
        ));
    }
    Ok(fallback)
}

/// Checks a floor map's files without decoding its pixels: the YAML
/// parses, its image exists, and the image's header reads (PNG) or its
/// header reads and its pixel data is complete (PGM). Returns the image's
/// (width, height). A PNG whose compressed pixel data is damaged passes
/// here and fails in [`FloorMap::load`].
pub(crate) fn check_floor_map_files(yaml_path: &Path) -> Result<(usize, usize), ColdError> {
    let meta = MapMetadata::parse(&read_text(yaml_path)?, yaml_path)?;
    let path = image_path_of(yaml_path, &meta)?;
    let bytes = std::fs::read(&path).map_err(|e| ColdError::io(&path, e))?;
    if bytes.starts_with(b"P5") {
        let (w, h, _) = pgm_header(&bytes, &path)?;
        return Ok((w, h));
    }
    let (w, h) = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| ColdError::io(&path, e))?
        .into_dimensions()
        .map_err(|e| ColdError::invalid(&path, format!("cannot decode image: {e}")))?;
    if w == 0 || h == 0 {
        return Err(ColdError::invalid(&path, "image is empty"));
    }
    Ok((w as usize, h as usize))
}

/// Reads an 8-bit grey image (PNG of any colour type, or binary PGM) as
/// (width, height, row-major bytes with row 0 at the top).
fn read_grey_image(path: &Path) -> Result<(usize, usize, Vec<u8>), ColdError> {
    let bytes = std::fs::read(path).map_err(|e| ColdError::io(path, e))?;
    if bytes.starts_with(b"P5") {
        let (w, h, pos) = pgm_header(&bytes, path)?;
        return Ok((w, h, bytes[pos..pos + w * h].to_vec()));
    }
    let img = image::load_from_memory(&bytes)
        .map_err(|e| ColdError::invalid(path, format!("cannot decode image: {e}")))?;
    let grey = img.into_luma8();
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    if w == 0 || h == 0 {
        return Err(ColdError::invalid(path, "image is empty"));
    }
    Ok((w, h, grey.into_raw()))
}

/// The header of a binary PGM (P5) with maxval 255: (width, height, offset
/// of the pixel data), checking that the file holds all `width * height`
/// pixel bytes.
fn pgm_header(bytes: &[u8], path: &Path) -> Result<(usize, usize, usize), ColdError> {
    let mut pos = 2;
    let mut fields = [0usize; 3];
    for field in &mut fields {
        loop {
            while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
                pos += 1;
            }
            if pos < bytes.len() && bytes[pos] == b'#' {
                while pos < bytes.len() && bytes[pos] != b'\n' {
                    pos += 1;
                }
            } else {
                break;
            }
        }
        let start = pos;
        while pos < bytes.len() && bytes[pos].is_ascii_digit() {
            pos += 1;
        }
        *field = std::str::from_utf8(&bytes[start..pos])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| ColdError::invalid(path, "malformed PGM header"))?;
    }
    let [w, h, maxval] = fields;
    if maxval != 255 || w == 0 || h == 0 {
        return Err(ColdError::invalid(
            path,
            "only 8-bit, non-empty PGM images are supported",
        ));
    }
    pos += 1; // the single whitespace byte after maxval
    let end = w.checked_mul(h).and_then(|n| n.checked_add(pos));
    if end.is_none_or(|end| end > bytes.len()) {
        return Err(ColdError::invalid(path, "PGM pixel data is truncated"));
    }
    Ok((w, h, pos))
}

/// The YAML path of a floor directory.
pub(crate) fn yaml_of(floor_dir: &Path) -> PathBuf {
    floor_dir.join("map.yaml")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cold::test_dir;

    const YAML: &str = "image: map.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";

    fn write_png(path: &Path, w: u32, h: u32, pixels: &[u8]) {
        let img = image::GrayImage::from_raw(w, h, pixels.to_vec()).unwrap();
        img.save(path).unwrap();
    }

    #[test]
    fn loads_png_beside_yaml_with_pixel_to_world_convention() {
        let dir = test_dir::fresh("floormap");
        std::fs::write(dir.join("map.yaml"), YAML).unwrap();
        // 3 wide, 2 high; top row: occupied, free, unknown; bottom: 100 (p=0.61 unknown), 250 (free), 30 (occupied)
        write_png(&dir.join("map.png"), 3, 2, &[0, 254, 205, 100, 250, 30]);
        let map = FloorMap::load(dir.join("map.yaml")).unwrap();
        assert_eq!((map.width(), map.height()), (3, 2));
        // top image row r=0 is grid row j=1: y = 2 + (2-1-0+0.5)*0.5 = 2.75
        assert!(map.is_occupied(-1.0 + 0.25, 2.75));
        assert!(map.is_free(-1.0 + 0.75, 2.75));
        assert!(map.is_unknown(-1.0 + 1.25, 2.75));
        assert!(map.is_unknown(-1.0 + 0.25, 2.25));
        assert!(map.is_free(-1.0 + 0.75, 2.25));
        assert!(map.is_occupied(-1.0 + 1.25, 2.25));
        assert!(map.is_unknown(-5.0, 0.0));
        assert_eq!(map.cell_at(-0.9, 2.1), Some((0, 0)));
        assert_eq!(map.cell_center(2, 1), (0.25, 2.75));
        assert_eq!(map.cell_at(0.6, 2.1), None);
    }

    #[test]
    fn negate_flips_the_threshold_rule() {
        let meta =
            MapMetadata::parse(&YAML.replace("negate: 0", "negate: 1"), Path::new("m")).unwrap();
        assert_eq!(meta.classify(255), CellState::Occupied);
        assert_eq!(meta.classify(0), CellState::Free);
        assert_eq!(meta.classify(100), CellState::Unknown);
    }

    #[test]
    fn malformed_yaml_names_file_and_line() {
        let dir = test_dir::fresh("badyaml");
        let path = dir.join("map.yaml");
        for (text, line) in [
            ("image: map.png\nresolution: abc\norigin: [0, 0, 0]\n", 2),
            ("image: map.png\nresolution: 0.1\norigin: [0, 0]\n", 3),
            ("image: map.png\n\nnot a pair\n", 3),
            ("image: map.png\nresolution: 0.1\nresolution: 0.2\n", 3),
            ("image: map.png\nresolution: -1\n", 2),
            ("image: map.png\nnegate: 2\n", 2),
        ] {
            std::fs::write(&path, text).unwrap();
            let err = FloorMap::load(&path).unwrap_err();
            assert_eq!(err.line(), Some(line), "{text:?}: {err}");
            assert_eq!(err.path(), path);
            assert!(err.to_string().contains("map.yaml:"), "{err}");
        }
        std::fs::write(&path, "image: map.png\nresolution: 0.1\n").unwrap();
        let err = FloorMap::load(&path).unwrap_err();
        assert!(err.to_string().contains("origin"), "{err}");
    }

    #[test]
    fn missing_or_broken_image_is_an_error() {
        let dir = test_dir::fresh("badimage");
        let path = dir.join("map.yaml");
        std::fs::write(&path, YAML).unwrap();
        assert!(
            FloorMap::load(&path)
                .unwrap_err()
                .to_string()
                .contains("not found")
        );
        std::fs::write(dir.join("map.png"), b"not a png").unwrap();
        let err = FloorMap::load(&path).unwrap_err();
        assert!(err.to_string().contains("map.png"), "{err}");
        std::fs::write(dir.join("map.pgm"), b"P5\n2 2\n255\n\x00").unwrap();
        let err = FloorMap::load(&path).unwrap_err();
        assert!(err.to_string().contains("truncated"), "{err}");
    }

    #[test]
    fn checking_map_files_reads_the_yaml_and_the_image_header() {
        let dir = test_dir::fresh("checkmap");
        let path = dir.join("map.yaml");
        std::fs::write(&path, YAML).unwrap();
        let err = check_floor_map_files(&path).unwrap_err();
        assert!(err.to_string().contains("not found"), "{err}");
        write_png(&dir.join("map.png"), 3, 2, &[0, 254, 205, 100, 250, 30]);
        assert_eq!(check_floor_map_files(&path).unwrap(), (3, 2));
        std::fs::write(dir.join("map.pgm"), b"not an image").unwrap();
        let err = check_floor_map_files(&path).unwrap_err();
        assert!(
            err.to_string().contains("map.pgm: cannot decode image"),
            "{err}"
        );
        std::fs::write(dir.join("map.pgm"), b"P5\n2 2\n255\n\x00").unwrap();
        let err = check_floor_map_files(&path).unwrap_err();
        assert!(err.to_string().contains("truncated"), "{err}");
        std::fs::write(dir.join("map.pgm"), b"P5\n2 1\n255\n\x00\xfe").unwrap();
        assert_eq!(check_floor_map_files(&path).unwrap(), (2, 1));
        std::fs::write(&path, YAML.replace("resolution: 0.5", "resolution: x")).unwrap();
        let err = check_floor_map_files(&path).unwrap_err();
        assert_eq!(err.line(), Some(2), "{err}");
    }

    #[test]
    fn reads_named_pgm() {
        let dir = test_dir::fresh("pgm");
        let path = dir.join("map.yaml");
        std::fs::write(&path, YAML).unwrap();
        std::fs::write(dir.join("map.pgm"), b"P5\n# c\n2 1\n255\n\x00\xfe").unwrap();
        let map = FloorMap::load(&path).unwrap();
        assert_eq!(map.cell(0, 0), CellState::Occupied);
        assert_eq!(map.cell(1, 0), CellState::Free);
    }

    #[test]
    fn from_cells_checks_sizes() {
        assert!(FloorMap::from_cells(2, 2, 0.1, [0.0; 3], &[CellState::Free; 3]).is_none());
        assert!(FloorMap::from_cells(2, 2, 0.0, [0.0; 3], &[CellState::Free; 4]).is_none());
        let m = FloorMap::from_cells(2, 1, 0.1, [0.0; 3], &[CellState::Free, CellState::Occupied])
            .unwrap();
        assert!(m.is_occupied(0.15, 0.05));
    }
}
