//! Pictures: a small RGB canvas with a built-in 5x7 bitmap font, polar grids
//! drawn as disks, and heat-map tables. Self-contained (no system fonts), so
//! the same PNGs come out on any machine.

use std::path::Path;

use anyhow::Context;
use image::{Rgb, RgbImage};
use toponet_mapping::polar::{CellState, NUM_ANGLES, NUM_RINGS, PolarGrid, RING_EDGES};

/// An RGB canvas.
pub struct Canvas {
    pub img: RgbImage,
}

pub const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
pub const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
pub const GREY: Rgb<u8> = Rgb([170, 170, 170]);

/// Distinct colours for classes (Tableau-like palette).
pub const PALETTE: [Rgb<u8>; 10] = [
    Rgb([31, 119, 180]),
    Rgb([255, 127, 14]),
    Rgb([44, 160, 44]),
    Rgb([214, 39, 40]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
    Rgb([227, 119, 194]),
    Rgb([127, 127, 127]),
    Rgb([188, 189, 34]),
    Rgb([23, 190, 207]),
];

impl Canvas {
    pub fn new(w: u32, h: u32) -> Self {
        Canvas {
            img: RgbImage::from_pixel(w.max(1), h.max(1), WHITE),
        }
    }

    pub fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    pub fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb<u8>) {
        for j in y..y + h {
            for i in x..x + w {
                self.put(i, j, c);
            }
        }
    }

    pub fn disk(&mut self, cx: i64, cy: i64, r: i64, c: Rgb<u8>) {
        for j in -r..=r {
            for i in -r..=r {
                if i * i + j * j <= r * r {
                    self.put(cx + i, cy + j, c);
                }
            }
        }
    }

    pub fn ring(&mut self, cx: i64, cy: i64, r: i64, c: Rgb<u8>) {
        for j in -r - 1..=r + 1 {
            for i in -r - 1..=r + 1 {
                let d = ((i * i + j * j) as f64).sqrt();
                if (d - r as f64).abs() < 0.8 {
                    self.put(cx + i, cy + j, c);
                }
            }
        }
    }

    /// Text in the built-in font, `scale` pixels per font dot.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb<u8>) {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch.to_ascii_uppercase());
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (1 << (4 - col)) != 0 {
                        self.rect(cx + col * scale, y + row as i64 * scale, scale, scale, c);
                    }
                }
            }
            cx += 6 * scale;
        }
    }

    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        self.img
            .save(path)
            .with_context(|| format!("writing {}", path.display()))
    }
}

/// Width in pixels of `s` in the built-in font.
pub fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 6 * scale
}

/// Draws a polar grid as a disk of radius `r` pixels centred at (cx, cy):
/// occupied black, free white, unknown grey; north up, angle 0 east.
pub fn polar_disk(cv: &mut Canvas, g: &PolarGrid, cx: i64, cy: i64, r: i64) {
    let outer = RING_EDGES[NUM_RINGS];
    let cells = g.cells();
    for j in -r..=r {
        for i in -r..=r {
            let d = ((i * i + j * j) as f64).sqrt() / r as f64 * outer;
            if d > outer {
                continue;
            }
            if d < RING_EDGES[0] {
                cv.put(cx + i, cy + j, Rgb([230, 60, 60]));
                continue;
            }
            let ring = RING_EDGES
                .windows(2)
                .position(|w| d >= w[0] && d < w[1])
                .unwrap_or(NUM_RINGS - 1);
            let ang = (-(j as f64))
                .atan2(i as f64)
                .rem_euclid(std::f64::consts::TAU);
            let a =
                ((ang / std::f64::consts::TAU * NUM_ANGLES as f64) as usize).min(NUM_ANGLES - 1);
            let c = match cells[a * NUM_RINGS + ring] {
                CellState::Occupied => BLACK,
                CellState::Free => WHITE,
                CellState::Unknown => GREY,
            };
            cv.put(cx + i, cy + j, c);
        }
    }
    cv.ring(cx, cy, r, Rgb([90, 90, 90]));
}

/// A heat-map table: `rows x cols` counts with labels, darker = larger share of the row.
pub fn confusion_png(
    path: &Path,
    title: &str,
    labels: &[&str],
    counts: &[Vec<usize>],
) -> anyhow::Result<()> {
    let n = labels.len() as i64;
    let cell = 44i64;
    let left = 70i64;
    let top = 60i64;
    let mut cv = Canvas::new((left + n * cell + 20) as u32, (top + n * cell + 40) as u32);
    cv.text(10, 10, title, 2, BLACK);
    cv.text(left, top - 18, "PREDICTED", 1, BLACK);
    for (t, row) in counts.iter().enumerate() {
        let total: usize = row.iter().sum();
        cv.text(8, top + t as i64 * cell + cell / 2 - 4, labels[t], 1, BLACK);
        for (p, &c) in row.iter().enumerate() {
            let share = if total > 0 {
                c as f64 / total as f64
            } else {
                0.0
            };
            let v = (255.0 * (1.0 - share)) as u8;
            let colour = Rgb([v, v, 255]);
            let (x, y) = (left + p as i64 * cell, top + t as i64 * cell);
            cv.rect(x + 1, y + 1, cell - 2, cell - 2, colour);
            let s = c.to_string();
            let ink = if share > 0.5 { WHITE } else { BLACK };
            cv.text(
                x + (cell - text_width(&s, 1)) / 2,
                y + cell / 2 - 4,
                &s,
                1,
                ink,
            );
        }
    }
    for (p, l) in labels.iter().enumerate() {
        cv.text(left + p as i64 * cell + 4, top + n * cell + 8, l, 1, BLACK);
    }
    cv.save(path)
}

/// 5x7 glyphs, one `u8` per row, bit 4 = leftmost column.
fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [30, 17, 17, 17, 17, 17, 30],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '/' => [0, 1, 2, 4, 8, 16, 0],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        '+' => [0, 4, 4, 31, 4, 4, 0],
        '>' => [8, 4, 2, 1, 2, 4, 8],
        '<' => [2, 4, 8, 16, 8, 4, 2],
        '#' => [10, 10, 31, 10, 31, 10, 10],
        ' ' => [0; 7],
        _ => [31, 17, 17, 17, 17, 17, 31],
    }
}
