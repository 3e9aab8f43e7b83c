//! Ground-truth room outlines (`labels.json`): which room, and so which
//! class, any map point belongs to.

use std::collections::BTreeMap;
use std::path::Path;

use super::{ColdError, check_room_code, read_text, room_id_class};

/// Largest gap (m) tolerated between the end of one outline segment and
/// the start of the next; the COLD outlines leave gaps of up to 0.14 m.
const MAX_SEGMENT_GAP: f64 = 0.5;

/// One labelled room: its id, class code and outline polygon.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    /// Room id `F-CLASS-n`, e.g. `4-1PO-2`.
    pub id: String,
    /// The class code, the middle token of the id (`1PO`).
    pub class_code: String,
    /// Polygon vertices in the map frame, in outline order (not repeated at the end).
    pub polygon: Vec<(f64, f64)>,
    bbox: [f64; 4],
    area: f64,
}

impl Room {
    /// Builds a room from its id and polygon; `None` if the id is not
    /// `F-CLASS-n` or the polygon has fewer than three vertices.
    pub fn new(id: &str, polygon: Vec<(f64, f64)>) -> Option<Self> {
        let class_code = room_id_class(id)?.to_string();
        if polygon.len() < 3
            || polygon
                .iter()
                .any(|(x, y)| !x.is_finite() || !y.is_finite())
        {
            return None;
        }
        let mut bbox = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for &(x, y) in &polygon {
            bbox = [
                bbox[0].min(x),
                bbox[1].min(y),
                bbox[2].max(x),
                bbox[3].max(y),
            ];
        }
        let n = polygon.len();
        let twice_area: f64 = (0..n)
            .map(|k| {
                let (a, b) = (polygon[k], polygon[(k + 1) % n]);
                a.0 * b.1 - b.0 * a.1
            })
            .sum();
        Some(Room {
            id: id.to_string(),
            class_code,
            polygon,
            bbox,
            area: twice_area.abs() / 2.0,
        })
    }

    /// Whether map point (x, y) lies inside the outline (even-odd rule).
    pub fn contains(&self, x: f64, y: f64) -> bool {
        if x < self.bbox[0] || x > self.bbox[2] || y < self.bbox[1] || y > self.bbox[3] {
            return false;
        }
        let n = self.polygon.len();
        let mut inside = false;
        let mut j = n - 1;
        for i in 0..n {
            let (xi, yi) = self.polygon[i];
            let (xj, yj) = self.polygon[j];
            if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
                inside = !inside;
            }
            j = i;
        }
        inside
    }

    /// The polygon's area in m².
    pub fn area(&self) -> f64 {
        self.area
    }

    /// Distance (m) from map point (x, y) to the nearest point of the
    /// outline, inside or outside: how far a place is from where its label
    /// changes.
    pub fn distance_to_outline(&self, x: f64, y: f64) -> f64 {
        let n = self.polygon.len();
        (0..n)
            .map(|k| {
                let (a, b) = (self.polygon[k], self.polygon[(k + 1) % n]);
                let (dx, dy) = (b.0 - a.0, b.1 - a.1);
                let l2 = dx * dx + dy * dy;
                let u = if l2 > 0.0 {
                    (((x - a.0) * dx + (y - a.1) * dy) / l2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                (a.0 + u * dx - x).hypot(a.1 + u * dy - y)
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// All labelled rooms of one floor.
#[derive(Debug, Clone, Default)]
pub struct RoomOutlines {
    rooms: Vec<Room>,
}

#[derive(serde::Deserialize)]
struct RawLabels {
    rooms: BTreeMap<String, RawRoom>,
}

#[derive(serde::Deserialize)]
struct RawRoom {
    outline: Vec<Vec<Vec<f64>>>,
}

impl RoomOutlines {
    /// Loads `labels.json`.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ColdError> {
        let path = path.as_ref();
        Self::parse(&read_text(path)?, path)
    }

    /// Parses labels JSON text; `path` names the file in errors.
    ///
    /// Each outline is a list of segments `[[x0, y0, z], [x1, y1, z]]`; they
    /// are chained into a polygon by following, from the first segment,
    /// the unused segment whose start (or end, then it is reversed) lies
    /// nearest the current end point.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ColdError> {
        let raw: RawLabels = serde_json::from_str(text)
            .map_err(|e| ColdError::parse(path, e.line().max(1), e.to_string()))?;
        let mut rooms = Vec::with_capacity(raw.rooms.len());
        for (id, room) in raw.rooms {
            let line = line_of(text, &id);
            let fail = |m: String| ColdError::parse(path, line, format!("room {id}: {m}"));
            let Some(code) = room_id_class(&id) else {
                return Err(fail("id is not floor-CLASS-n".into()));
            };
            check_room_code(code).map_err(&fail)?;
            let mut segments = Vec::with_capacity(room.outline.len());
            for (k, seg) in room.outline.iter().enumerate() {
                let point = |p: &Vec<f64>| -> Option<(f64, f64)> {
                    (p.len() >= 2 && p[0].is_finite() && p[1].is_finite()).then(|| (p[0], p[1]))
                };
                match seg.as_slice() {
                    [a, b] => match (point(a), point(b)) {
                        (Some(a), Some(b)) => segments.push((a, b)),
                        _ => return Err(fail(format!("segment {k} has a malformed point"))),
                    },
                    _ => return Err(fail(format!("segment {k} does not have two points"))),
                }
            }
            let polygon = chain(segments).map_err(fail)?;
            rooms.push(Room::new(&id, polygon).ok_or_else(|| fail("degenerate outline".into()))?);
        }
        Ok(RoomOutlines { rooms })
    }

    /// Builds outlines from rooms made in code.
    pub fn from_rooms(rooms: Vec<Room>) -> Self {
        RoomOutlines { rooms }
    }

    /// The room containing map point (x, y): the ground truth for any
    /// point. Where outlines overlap, the smallest room wins.
    pub fn room_at(&self, x: f64, y: f64) -> Option<&Room> {
        self.rooms
            .iter()
            .filter(|r| r.contains(x, y))
            .min_by(|a, b| a.area.total_cmp(&b.area))
    }

    /// All rooms, ordered by id.
    pub fn rooms(&self) -> &[Room] {
        &self.rooms
    }

    /// The room with this id.
    pub fn get(&self, id: &str) -> Option<&Room> {
        self.rooms.iter().find(|r| r.id == id)
    }
}

type Segment = ((f64, f64), (f64, f64));

fn chain(mut segments: Vec<Segment>) -> Result<Vec<(f64, f64)>, String> {
    if segments.len() < 3 {
        return Err(format!("outline has {} segments, need 3", segments.len()));
    }
    let dist = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).hypot(a.1 - b.1);
    let first = segments.remove(0);
    let mut polygon = vec![first.0];
    let mut end = first.1;
    while !segments.is_empty() {
        let (k, reversed, gap) = segments
            .iter()
            .enumerate()
            .flat_map(|(k, s)| [(k, false, dist(s.0, end)), (k, true, dist(s.1, end))])
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .ok_or("no segment left")?;
        if gap > MAX_SEGMENT_GAP {
            return Err(format!("segments do not chain (gap of {gap:.3} m)"));
        }
        let s = segments.remove(k);
        let (a, b) = if reversed { (s.1, s.0) } else { (s.0, s.1) };
        polygon.push(a);
        end = b;
    }
    let closing = dist(end, polygon[0]);
    if closing > MAX_SEGMENT_GAP {
        return Err(format!("outline does not close (gap of {closing:.3} m)"));
    }
    Ok(polygon)
}

/// The 1-based line where `"id"` first appears, 1 if it does not.
fn line_of(text: &str, id: &str) -> usize {
    let needle = format!("\"{id}\"");
    text.find(&needle)
        .map(|at| text[..at].matches('\n').count() + 1)
        .unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cold::test_dir;

    const SQUARE: &str = r#"{"rooms": {
"4-1PO-1": {"outline": [[[0, 0, 0], [2, 0, 0]], [[2, 0, 0], [2, 2, 0]], [[0, 2.02, 0], [0, 0, 0]], [[2, 2, 0], [0, 2, 0]]]},
"4-CR-1": {"outline": [[[-5, -5, 0], [5, -5, 0]], [[5, -5, 0], [5, 5, 0]], [[5, 5, 0], [-5, 5, 0]], [[-5, 5, 0], [-5, -5, 0]]]}
}}"#;

    #[test]
    fn point_in_polygon_with_unordered_gappy_segments() {
        let rooms = RoomOutlines::parse(SQUARE, Path::new("labels.json")).unwrap();
        assert_eq!(rooms.rooms().len(), 2);
        assert_eq!(rooms.room_at(1.0, 1.0).unwrap().id, "4-1PO-1");
        assert_eq!(rooms.room_at(1.0, 1.0).unwrap().class_code, "1PO");
        assert_eq!(rooms.room_at(3.0, 1.0).unwrap().class_code, "CR");
        assert!(rooms.room_at(6.0, 1.0).is_none());
        assert!((rooms.get("4-1PO-1").unwrap().area() - 4.0).abs() < 0.05);
    }

    #[test]
    fn distance_to_outline_inside_outside_and_at_corners() {
        let r = Room::new(
            "4-1PO-1",
            vec![(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)],
        )
        .unwrap();
        assert!((r.distance_to_outline(1.0, 1.0) - 1.0).abs() < 1e-12);
        assert!((r.distance_to_outline(0.5, 1.2) - 0.5).abs() < 1e-12);
        // Outside, beside an edge and beyond a corner.
        assert!((r.distance_to_outline(1.0, -0.3) - 0.3).abs() < 1e-12);
        assert!((r.distance_to_outline(5.0, 6.0) - 5.0).abs() < 1e-12);
        assert_eq!(r.distance_to_outline(2.0, 1.0), 0.0);
    }

    #[test]
    fn malformed_labels_name_file_and_line() {
        let dir = test_dir::fresh("labels");
        let path = dir.join("labels.json");
        let cases = [
            ("{\"rooms\": {\n\"4-CR-1\": {\"outline\": [}}", 2),
            ("{\"rooms\": {\n\"4CR1\": {\"outline\": []}}}", 2),
            (
                "{\"rooms\": {\n\n\"4-CR-1\": {\"outline\": [[[0,0,0],[1,0,0]], [[1,0,0],[1,1,0]], [[0,0,0]]]}}}",
                3,
            ),
            (
                "{\"rooms\": {\n\"4-CR-1\": {\"outline\": [[[0,0,0],[1,0,0]], [[1,0,0],[1,1,0]], [[9,9,0],[9,8,0]]]}}}",
                2,
            ),
        ];
        for (text, line) in cases {
            std::fs::write(&path, text).unwrap();
            let err = RoomOutlines::load(&path).unwrap_err();
            assert_eq!(err.line(), Some(line), "{text}: {err}");
            assert!(err.to_string().contains("labels.json:"), "{err}");
        }
    }

    #[test]
    fn room_ids_with_codes_cold_does_not_define_are_errors() {
        let dir = test_dir::fresh("labels-code");
        let path = dir.join("labels.json");
        let room = |id: &str| {
            format!(
                "{{\"rooms\": {{\n\"{id}\": {{\"outline\": [[[0,0,0],[1,0,0]], [[1,0,0],[1,1,0]], [[1,1,0],[0,0,0]]]}}}}}}"
            )
        };
        for id in ["4-XYZ-1", "4-cr-1"] {
            std::fs::write(&path, room(id)).unwrap();
            let err = RoomOutlines::load(&path).unwrap_err();
            assert_eq!(err.line(), Some(2), "{err}");
            assert!(err.to_string().contains("labels.json:2: room"), "{err}");
            assert!(err.to_string().contains("known: DW, CR"), "{err}");
        }
        std::fs::write(&path, room("4-EV-1")).unwrap();
        assert_eq!(
            RoomOutlines::load(&path).unwrap().rooms()[0].class_code,
            "EV"
        );
    }
}
