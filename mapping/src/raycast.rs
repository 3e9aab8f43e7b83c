//! Exact grid traversal of a segment (Amanatides–Woo DDA), shared by the
//! laser simulator, the rolling grid and the path shortcutter.

/// One cell a segment passes through, with the segment parameter (in the
/// segment's length units) where it enters and leaves the cell.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Crossing {
    pub i: i64,
    pub j: i64,
    pub t_enter: f64,
    pub t_exit: f64,
}

/// The cells crossed by the segment from grid point (x, y) in direction
/// (cos, sin), up to length `len` (grid units), in order.
pub(crate) struct GridRay {
    i: i64,
    j: i64,
    step_i: i64,
    step_j: i64,
    t_max_x: f64,
    t_max_y: f64,
    t_delta_x: f64,
    t_delta_y: f64,
    t: f64,
    len: f64,
    done: bool,
}

impl GridRay {
    pub(crate) fn new(x: f64, y: f64, cos: f64, sin: f64, len: f64) -> Self {
        let usable = x.is_finite()
            && y.is_finite()
            && cos.is_finite()
            && sin.is_finite()
            && len >= 0.0
            && len.is_finite()
            && x.abs() <= 1e15
            && y.abs() <= 1e15;
        let done = !usable;
        let (i, j) = if done {
            (0, 0)
        } else {
            (x.floor() as i64, y.floor() as i64)
        };
        let axis = |p: f64, cell: i64, d: f64| -> (i64, f64, f64) {
            if d > 0.0 {
                (1, (cell as f64 + 1.0 - p) / d, 1.0 / d)
            } else if d < 0.0 {
                (-1, (p - cell as f64) / -d, -1.0 / d)
            } else {
                (0, f64::INFINITY, f64::INFINITY)
            }
        };
        let (step_i, t_max_x, t_delta_x) = axis(x, i, cos);
        let (step_j, t_max_y, t_delta_y) = axis(y, j, sin);
        GridRay {
            i,
            j,
            step_i,
            step_j,
            t_max_x,
            t_max_y,
            t_delta_x,
            t_delta_y,
            t: 0.0,
            len,
            done,
        }
    }
}

impl Iterator for GridRay {
    type Item = Crossing;

    fn next(&mut self) -> Option<Crossing> {
        if self.done {
            return None;
        }
        let exit = self.t_max_x.min(self.t_max_y);
        let item = Crossing {
            i: self.i,
            j: self.j,
            t_enter: self.t,
            t_exit: exit.min(self.len),
        };
        if exit >= self.len {
            self.done = true;
        } else if self.t_max_x < self.t_max_y {
            self.i += self.step_i;
            self.t = self.t_max_x;
            self.t_max_x += self.t_delta_x;
        } else {
            self.j += self.step_j;
            self.t = self.t_max_y;
            self.t_max_y += self.t_delta_y;
        }
        Some(item)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traverses_cells_in_order_with_entry_distances() {
        let cells: Vec<_> = GridRay::new(0.5, 0.5, 1.0, 0.0, 3.0).collect();
        assert_eq!(
            cells.iter().map(|c| (c.i, c.j)).collect::<Vec<_>>(),
            [(0, 0), (1, 0), (2, 0), (3, 0)]
        );
        assert_eq!(cells[1].t_enter, 0.5);
        assert_eq!(cells[3].t_exit, 3.0);
        let (c, s) = (
            std::f64::consts::FRAC_PI_4.cos(),
            std::f64::consts::FRAC_PI_4.sin(),
        );
        let diag: Vec<_> = GridRay::new(0.5, 0.2, -c, -s, 2.0)
            .map(|c| (c.i, c.j))
            .collect();
        assert_eq!(diag[0], (0, 0));
        assert!(
            diag.windows(2)
                .all(|w| (w[0].0 - w[1].0).abs() + (w[0].1 - w[1].1).abs() == 1)
        );
        assert_eq!(GridRay::new(f64::NAN, 0.0, 1.0, 0.0, 1.0).count(), 0);
    }
}
