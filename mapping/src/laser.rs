//! A seeded 2D laser range finder simulator casting beams into an
//! occupancy map.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::occupancy::{LaserScan, Pose2};
use crate::polar::{CellState, OccupancyMap};
use crate::raycast::GridRay;

/// Parameters of a simulated laser.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LaserConfig {
    /// Field of view (degrees), centred on the heading; 360 for a full turn.
    pub fov_deg: f64,
    /// Angle between beams (degrees).
    pub resolution_deg: f64,
    /// Maximum range (m); beyond it nothing is returned (`+inf`).
    pub max_range: f64,
    /// Standard deviation (m) of the Gaussian noise added to each range.
    pub range_noise_std: f64,
    /// Probability that a beam returns nothing (NaN).
    pub dropout_prob: f64,
    /// Seed of the noise and dropouts.
    pub seed: u64,
}

impl Default for LaserConfig {
    fn default() -> Self {
        LaserConfig {
            fov_deg: 360.0,
            resolution_deg: 0.5,
            max_range: 10.0,
            range_noise_std: 0.01,
            dropout_prob: 0.0,
            seed: 0,
        }
    }
}

/// An invalid laser configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid laser configuration: {0}")]
pub struct LaserConfigError(pub String);

/// A simulated laser: beams stop at the first occupied pixel of the map.
///
/// Unknown pixels do not stop beams (nothing known to reflect them), and a
/// beam leaving the map returns nothing. Ranges are distances to where the
/// beam enters the occupied pixel, plus noise, clamped at 0; a beam with no
/// hit within `max_range` reads `+inf`, a dropped beam NaN, matching the
/// conventions [`crate::RollingGrid::integrate`] reads.
#[derive(Clone, Debug)]
pub struct LaserSimulator {
    config: LaserConfig,
    beams: usize,
    angle_min: f64,
    angle_increment: f64,
    rng: ChaCha8Rng,
}

impl LaserSimulator {
    /// A simulator; its random stream starts from `config.seed`.
    pub fn new(config: LaserConfig) -> Result<Self, LaserConfigError> {
        let bad = |m: &str| Err(LaserConfigError(m.to_string()));
        if !(config.fov_deg > 0.0 && config.fov_deg <= 360.0) {
            return bad("fov_deg must be in (0, 360]");
        }
        if !(config.resolution_deg > 0.0 && config.resolution_deg <= config.fov_deg) {
            return bad("resolution_deg must be in (0, fov_deg]");
        }
        if config.fov_deg / config.resolution_deg > 100_000.0 {
            return bad("more than 100000 beams");
        }
        if !(config.max_range > 0.0 && config.max_range.is_finite()) {
            return bad("max_range must be positive and finite");
        }
        if !(config.range_noise_std >= 0.0 && config.range_noise_std.is_finite()) {
            return bad("range_noise_std must be >= 0");
        }
        if !(0.0..=1.0).contains(&config.dropout_prob) {
            return bad("dropout_prob must be in [0, 1]");
        }
        let full_turn = (config.fov_deg - 360.0).abs() < 1e-9;
        let (beams, angle_min, angle_increment) = if full_turn {
            let n = (360.0 / config.resolution_deg).round().max(1.0) as usize;
            (n, -std::f64::consts::PI, std::f64::consts::TAU / n as f64)
        } else {
            let n = (config.fov_deg / config.resolution_deg).floor() as usize + 1;
            let inc = config.resolution_deg.to_radians();
            (n, -((n - 1) as f64) * inc / 2.0, inc)
        };
        Ok(LaserSimulator {
            config,
            beams,
            angle_min,
            angle_increment,
            rng: ChaCha8Rng::seed_from_u64(config.seed),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &LaserConfig {
        &self.config
    }

    /// Beams per scan.
    pub fn beams(&self) -> usize {
        self.beams
    }

    /// A scan of `map` from `pose` at time `stamp`.
    pub fn scan<M: OccupancyMap + ?Sized>(
        &mut self,
        map: &M,
        pose: Pose2,
        stamp: f64,
    ) -> LaserScan {
        let mut ranges = Vec::with_capacity(self.beams);
        for b in 0..self.beams {
            let bearing = pose.theta + self.angle_min + b as f64 * self.angle_increment;
            let exact = ray_range(map, pose.x, pose.y, bearing, self.config.max_range);
            let dropped = self.config.dropout_prob > 0.0
                && self.rng.random::<f64>() < self.config.dropout_prob;
            let noise = if self.config.range_noise_std > 0.0 {
                self.config.range_noise_std * standard_normal(&mut self.rng)
            } else {
                0.0
            };
            let r = match exact {
                _ if dropped => f32::NAN,
                Some(d) => (d + noise).max(0.0) as f32,
                None => f32::INFINITY,
            };
            ranges.push(r);
        }
        LaserScan {
            angle_min: self.angle_min,
            angle_increment: self.angle_increment,
            ranges,
            range_max: self.config.max_range as f32,
            stamp,
        }
    }
}

/// The exact distance (m) from map point (x, y) along map-frame `bearing`
/// to the first occupied cell of `map`, if one lies within `max_range`.
/// A start inside an occupied cell reads 0.
pub fn ray_range<M: OccupancyMap + ?Sized>(
    map: &M,
    x: f64,
    y: f64,
    bearing: f64,
    max_range: f64,
) -> Option<f64> {
    let res = map.resolution();
    let (gx, gy) = map.world_to_grid(x, y);
    let (sin, cos) = (bearing - map.yaw()).sin_cos();
    GridRay::new(gx, gy, cos, sin, max_range / res)
        .find(|c| map.state(c.i, c.j) == CellState::Occupied)
        .map(|c| c.t_enter * res)
}

/// One standard normal draw (Box–Muller).
pub(crate) fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cold::FloorMap;

    /// 4 m × 4 m room at 0.02 m, walls on the border pixels, origin at its corner.
    fn room() -> FloorMap {
        let n = 200;
        let cells: Vec<CellState> = (0..n * n)
            .map(|k| {
                let (i, j) = (k % n, k / n);
                if i == 0 || j == 0 || i == n - 1 || j == n - 1 {
                    CellState::Occupied
                } else {
                    CellState::Free
                }
            })
            .collect();
        FloorMap::from_cells(n, n, 0.02, [0.0, 0.0, 0.0], &cells).unwrap()
    }

    #[test]
    fn ranges_reach_the_walls() {
        let map = room();
        let config = LaserConfig {
            range_noise_std: 0.0,
            ..LaserConfig::default()
        };
        let mut laser = LaserSimulator::new(config).unwrap();
        assert_eq!(laser.beams(), 720);
        let scan = laser.scan(&map, Pose2::new(1.0, 2.0, 0.0), 0.0);
        // Beam 360 points along the heading (+x): wall pixel starts at x = 3.98.
        assert!(
            (scan.ranges[360] - 2.98).abs() < 1e-4,
            "{}",
            scan.ranges[360]
        );
        // Beam 0 points backwards (-x): wall pixel ends at x = 0.02.
        assert!((scan.ranges[0] - 0.98).abs() < 1e-4, "{}", scan.ranges[0]);
        // Turned by 90 degrees, beam 360 points along +y.
        let scan = laser.scan(&map, Pose2::new(1.0, 2.0, std::f64::consts::FRAC_PI_2), 0.0);
        assert!((scan.ranges[360] - 1.98).abs() < 1e-4);
        let short = LaserSimulator::new(LaserConfig {
            max_range: 1.0,
            ..config
        })
        .unwrap()
        .scan(&map, Pose2::new(1.0, 2.0, 0.0), 0.0);
        assert!(short.ranges[360].is_infinite());
    }

    #[test]
    fn noise_and_dropouts_are_seeded() {
        let map = room();
        let config = LaserConfig {
            fov_deg: 270.0,
            dropout_prob: 0.2,
            seed: 7,
            ..LaserConfig::default()
        };
        let pose = Pose2::new(2.0, 2.0, 0.3);
        let a = LaserSimulator::new(config).unwrap().scan(&map, pose, 1.0);
        let b = LaserSimulator::new(config).unwrap().scan(&map, pose, 1.0);
        assert_eq!(a.ranges.len(), 541);
        assert_eq!(format!("{:?}", a.ranges), format!("{:?}", b.ranges));
        let dropped = a.ranges.iter().filter(|r| r.is_nan()).count();
        assert!((60..160).contains(&dropped), "{dropped}");
        let c = LaserSimulator::new(LaserConfig { seed: 8, ..config })
            .unwrap()
            .scan(&map, pose, 1.0);
        assert_ne!(format!("{:?}", a.ranges), format!("{:?}", c.ranges));
    }

    #[test]
    fn bad_configs_are_errors() {
        for config in [
            LaserConfig {
                fov_deg: 0.0,
                ..LaserConfig::default()
            },
            LaserConfig {
                resolution_deg: -1.0,
                ..LaserConfig::default()
            },
            LaserConfig {
                max_range: f64::INFINITY,
                ..LaserConfig::default()
            },
            LaserConfig {
                dropout_prob: 1.5,
                ..LaserConfig::default()
            },
            LaserConfig {
                range_noise_std: f64::NAN,
                ..LaserConfig::default()
            },
        ] {
            assert!(LaserSimulator::new(config).is_err());
        }
    }
}
