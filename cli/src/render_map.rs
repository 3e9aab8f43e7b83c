//! Pictures of semantic maps over floor maps (like the paper's Fig. 6) and
//! ROC curves (like its Fig. 7), on the self-contained [`Canvas`].

use std::path::Path;

use image::Rgb;
use toponet_mapping::{CellState, FloorMap};

use crate::render::{self, BLACK, Canvas, GREY, PALETTE, WHITE};

/// A straight line of width 1.
pub fn line(cv: &mut Canvas, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb<u8>) {
    let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
    for k in 0..=n {
        let x = x0 + (x1 - x0) * k / n;
        let y = y0 + (y1 - y0) * k / n;
        cv.put(x, y, c);
    }
}

/// One node to draw: map position, placeholder or not, class to colour by.
pub struct DrawNode {
    pub x: f64,
    pub y: f64,
    pub placeholder: bool,
    pub class: Option<usize>,
}

/// Panels of the same map side by side, each titled, with a class legend:
/// nodes as filled disks (places) or rings (placeholders) coloured by class,
/// edges grey, the floor map underneath.
pub fn semantic_map_png(
    path: &Path,
    title: &str,
    map: &FloorMap,
    edges: &[(usize, usize)],
    panels: &[(&str, Vec<DrawNode>)],
    class_names: &[&str],
) -> anyhow::Result<()> {
    let first = panels.first().into_iter().flat_map(|p| &p.1);
    let Some((view, mut cv)) = View::canvas(first.map(|n| (n.x, n.y)), panels.len(), title) else {
        return Ok(());
    };
    let (top, gap, h) = (TOP, GAP, view.h);
    for (p, (name, nodes)) in panels.iter().enumerate() {
        let ox = view.panel_x(p);
        cv.text(ox, top - 14, name, 1, BLACK);
        view.floor(&mut cv, map, ox, top);
        for &(a, b) in edges {
            let (pa, pb) = (
                view.px(nodes[a].x, nodes[a].y),
                view.px(nodes[b].x, nodes[b].y),
            );
            line(&mut cv, ox + pa.0, top + pa.1, ox + pb.0, top + pb.1, GREY);
        }
        for n in nodes {
            let (px, py) = view.px(n.x, n.y);
            let c = n.class.map_or(BLACK, |k| PALETTE[k % PALETTE.len()]);
            if n.placeholder {
                cv.ring(ox + px, top + py, 4, c);
                cv.ring(ox + px, top + py, 3, c);
            } else {
                cv.disk(ox + px, top + py, 4, c);
            }
        }
    }
    let mut lx = gap;
    let ly = top + h + 8;
    for (k, name) in class_names.iter().enumerate() {
        cv.disk(lx + 4, ly + 3, 4, PALETTE[k % PALETTE.len()]);
        cv.text(lx + 12, ly, name, 1, BLACK);
        lx += 20 + render::text_width(name, 1);
    }
    cv.disk(lx + 4, ly + 3, 4, BLACK);
    cv.text(lx + 12, ly, "NO CLASS", 1, BLACK);
    lx += 20 + render::text_width("NO CLASS", 1);
    cv.ring(lx + 4, ly + 3, 4, BLACK);
    cv.text(lx + 12, ly, "PLACEHOLDER", 1, BLACK);
    cv.save(path)
}

/// The part of a floor map a panel shows: its top-left corner in the map
/// frame (`x0`, `y1`), pixels per metre and size in pixels.
struct View {
    x0: f64,
    y1: f64,
    ppm: f64,
    w: i64,
    h: i64,
}

/// Pixels above the panels (title and panel names), below them (legend)
/// and around each.
const TOP: i64 = 40;
const LEGEND: i64 = 24;
const GAP: i64 = 10;

impl View {
    /// The view around `points` (2 m margin, 14 pixels per metre) and a
    /// canvas for `np` panels of it side by side, with the title drawn;
    /// `None` without points.
    fn canvas(
        points: impl Iterator<Item = (f64, f64)>,
        np: usize,
        title: &str,
    ) -> Option<(View, Canvas)> {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        let mut any = false;
        for (x, y) in points {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            any = true;
        }
        if !any {
            return None;
        }
        let margin = 2.0;
        let (x0, x1, y0, y1) = (x0 - margin, x1 + margin, y0 - margin, y1 + margin);
        let ppm = 14.0;
        let (w, h) = (
            ((x1 - x0) * ppm).ceil() as i64,
            ((y1 - y0) * ppm).ceil() as i64,
        );
        let np = np as i64;
        let mut cv = Canvas::new(
            (np * w + (np + 1) * GAP) as u32,
            (TOP + h + LEGEND + GAP) as u32,
        );
        cv.text(GAP, 8, title, 1, BLACK);
        Some((View { x0, y1, ppm, w, h }, cv))
    }

    /// The left edge of panel `p`.
    fn panel_x(&self, p: usize) -> i64 {
        GAP + p as i64 * (self.w + GAP)
    }

    /// The panel pixel of map point (x, y).
    fn px(&self, x: f64, y: f64) -> (i64, i64) {
        (
            ((x - self.x0) * self.ppm) as i64,
            ((self.y1 - y) * self.ppm) as i64,
        )
    }

    /// Draws the floor map under a panel whose corner is at (ox, oy).
    fn floor(&self, cv: &mut Canvas, map: &FloorMap, ox: i64, oy: i64) {
        let occupied = Rgb([90, 90, 90]);
        let unknown = Rgb([215, 215, 215]);
        for j in 0..self.h {
            for i in 0..self.w {
                let x = self.x0 + (i as f64 + 0.5) / self.ppm;
                let y = self.y1 - (j as f64 + 0.5) / self.ppm;
                let c = match map.state_at(x, y) {
                    CellState::Occupied => occupied,
                    CellState::Free => WHITE,
                    CellState::Unknown => unknown,
                };
                cv.put(ox + i, oy + j, c);
            }
        }
    }
}

/// One spot to draw: its position, its places and how many of them one
/// method answered wrong.
pub struct SpotMark {
    pub x: f64,
    pub y: f64,
    pub places: usize,
    pub wrong: usize,
}

/// Where each method goes wrong on one floor: a panel per method over the
/// floor map, every spot a small green dot where all its places are right
/// and a red disk growing with its wrong answers where some are wrong.
pub fn spots_png(
    path: &Path,
    title: &str,
    map: &FloorMap,
    panels: &[(&str, Vec<SpotMark>)],
) -> anyhow::Result<()> {
    let first = panels.first().into_iter().flat_map(|p| &p.1);
    let Some((view, mut cv)) = View::canvas(first.map(|n| (n.x, n.y)), panels.len(), title) else {
        return Ok(());
    };
    let (top, gap, h) = (TOP, GAP, view.h);
    let (green, red) = (Rgb([40, 160, 60]), Rgb([215, 40, 40]));
    for (p, (name, spots)) in panels.iter().enumerate() {
        let ox = view.panel_x(p);
        let wrong: usize = spots.iter().map(|s| s.wrong).sum();
        cv.text(ox, top - 14, &format!("{name}  {wrong} WRONG"), 1, BLACK);
        view.floor(&mut cv, map, ox, top);
        for s in spots.iter().filter(|s| s.wrong == 0) {
            let (px, py) = view.px(s.x, s.y);
            cv.disk(ox + px, top + py, 2, green);
        }
        for s in spots.iter().filter(|s| s.wrong > 0) {
            let (px, py) = view.px(s.x, s.y);
            cv.disk(ox + px, top + py, 3 + s.wrong.min(8) as i64, red);
            if s.wrong < s.places {
                // Right at some of its places: a green centre.
                cv.disk(ox + px, top + py, 2, green);
            }
        }
    }
    let ly = top + h + 8;
    cv.disk(gap + 4, ly + 3, 2, green);
    cv.text(gap + 12, ly, "ALL RIGHT", 1, BLACK);
    let lx = gap + 24 + render::text_width("ALL RIGHT", 1);
    cv.disk(lx + 4, ly + 3, 6, red);
    cv.text(
        lx + 14,
        ly,
        "WRONG: SIZE BY WRONG ANSWERS, GREEN CENTRE IF RIGHT AT SOME",
        1,
        BLACK,
    );
    cv.save(path)
}

/// One ROC curve: method name, (FPR, TPR) points, AUC.
pub type RocCurve<'a> = (&'a str, &'a [(f64, f64)], f64);

/// ROC curves, one per named method, in a unit square with the diagonal.
pub fn roc_png(path: &Path, title: &str, curves: &[RocCurve<'_>]) -> anyhow::Result<()> {
    let size = 360i64;
    let (left, top) = (50i64, 40i64);
    let mut cv = Canvas::new(
        (left + size + 20) as u32,
        (top + size + 40 + 14 * curves.len() as i64) as u32,
    );
    cv.text(left, 10, title, 2, BLACK);
    let px = |x: f64, y: f64| -> (i64, i64) {
        (
            left + (x * size as f64) as i64,
            top + size - (y * size as f64) as i64,
        )
    };
    for k in 0..=size {
        cv.put(left + k, top + size, BLACK);
        cv.put(left, top + k, BLACK);
        cv.put(left + k, top + size - k, GREY);
    }
    cv.text(left + size / 2 - 20, top + size + 6, "FPR", 1, BLACK);
    cv.text(8, top + size / 2, "TPR", 1, BLACK);
    for (ci, (name, pts, auc)) in curves.iter().enumerate() {
        let c = PALETTE[ci % PALETTE.len()];
        for w in pts.windows(2) {
            let (a, b) = (px(w[0].0, w[0].1), px(w[1].0, w[1].1));
            line(&mut cv, a.0, a.1, b.0, b.1, c);
            line(&mut cv, a.0, a.1 + 1, b.0, b.1 + 1, c);
        }
        let y = top + size + 22 + 14 * ci as i64;
        cv.rect(left, y, 10, 7, c);
        cv.text(left + 16, y, &format!("{name} AUC {auc:.3}"), 1, BLACK);
    }
    cv.save(path)
}
