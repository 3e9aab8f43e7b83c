//! Which poses of a robot's stream to believe: stamps must move forward by
//! plausible steps and the robot cannot move faster than it can drive.
//!
//! Both the scan-integrator and the topo-mapper read the robot's poses; a
//! pose that jumps (a localisation glitch, a corrupted message) would
//! recentre the rolling grid far away and grow an isolated place there,
//! and a stamp far in the future would make every later pose look old.
//! [`PoseGate`] accepts a pose only if, against the last accepted one, its
//! stamp is newer by at most `max_stamp_step_s` and it moved at most
//! `jump_slack_m + max_speed_m_s * dt`. A robot that really was moved
//! (relocalised) shows up as a run of rejected poses that agree with each
//! other; after `relock_after` of them the gate follows the new run.
//!
//! Pure: stamps and positions in, a verdict out; no clocks.

/// Limits of a [`PoseGate`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseGateConfig {
    /// Fastest plausible motion (m/s).
    pub max_speed_m_s: f64,
    /// Distance (m) allowed on top of `max_speed_m_s * dt` (pose noise).
    pub jump_slack_m: f64,
    /// Largest forward step (s) between the stamps of consecutive poses.
    pub max_stamp_step_s: f64,
    /// Consecutive rejected poses, consistent among themselves, after which
    /// the gate follows them (the robot was relocalised); 0: never.
    pub relock_after: usize,
}

impl Default for PoseGateConfig {
    fn default() -> Self {
        PoseGateConfig {
            max_speed_m_s: 3.0,
            jump_slack_m: 0.5,
            max_stamp_step_s: 10.0,
            relock_after: 20,
        }
    }
}

/// Why a pose was not believed.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PoseRejection {
    /// Its stamp is not newer than the last accepted pose's.
    #[error("stamp {stamp} is not after the last pose's {last}")]
    OutOfOrder {
        /// The pose's stamp (s).
        stamp: f64,
        /// The last accepted pose's stamp (s).
        last: f64,
    },
    /// Its stamp is too far after the last accepted pose's.
    #[error("stamp {stamp} is more than {max} s after the last pose's {last}")]
    StampGap {
        /// The pose's stamp (s).
        stamp: f64,
        /// The last accepted pose's stamp (s).
        last: f64,
        /// The largest step allowed (s).
        max: f64,
    },
    /// It is farther from the last accepted pose than the robot can move.
    #[error("moved {distance:.2} m in {dt:.3} s (at most {allowed:.2} m)")]
    Jump {
        /// Distance (m) from the last accepted pose.
        distance: f64,
        /// Time (s) since it.
        dt: f64,
        /// The distance allowed (m).
        allowed: f64,
    },
}

impl PoseRejection {
    /// A short name for counters: `pose_out_of_order`, `pose_stamp_gap`, `pose_jump`.
    pub fn reason(&self) -> &'static str {
        match self {
            PoseRejection::OutOfOrder { .. } => "pose_out_of_order",
            PoseRejection::StampGap { .. } => "pose_stamp_gap",
            PoseRejection::Jump { .. } => "pose_jump",
        }
    }
}

/// What the gate made of a pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PoseVerdict {
    /// Consistent with the last accepted pose.
    Accepted,
    /// The last of `relock_after` consistent rejected poses: the gate now follows them.
    Relocked,
    /// Not believed.
    Rejected(PoseRejection),
}

/// A pose's stamp (s) and position (m), as the gate sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Fix {
    stamp: f64,
    x: f64,
    y: f64,
}

/// Follows one robot's pose stream (see the module doc).
#[derive(Clone, Debug)]
pub struct PoseGate {
    config: PoseGateConfig,
    last: Option<Fix>,
    /// The current run of rejected poses consistent among themselves.
    run: Option<(Fix, usize)>,
}

impl PoseGate {
    /// A gate that has seen no pose (the first finite one is accepted).
    pub fn new(config: PoseGateConfig) -> Self {
        PoseGate {
            config,
            last: None,
            run: None,
        }
    }

    /// The stamp of the last accepted pose.
    pub fn last_stamp(&self) -> Option<f64> {
        self.last.map(|f| f.stamp)
    }

    fn check(&self, from: Fix, to: Fix) -> Result<(), PoseRejection> {
        let c = &self.config;
        let dt = to.stamp - from.stamp;
        if dt.is_nan() || dt <= 0.0 {
            return Err(PoseRejection::OutOfOrder {
                stamp: to.stamp,
                last: from.stamp,
            });
        }
        if dt > c.max_stamp_step_s {
            return Err(PoseRejection::StampGap {
                stamp: to.stamp,
                last: from.stamp,
                max: c.max_stamp_step_s,
            });
        }
        let distance = (to.x - from.x).hypot(to.y - from.y);
        let allowed = c.jump_slack_m + c.max_speed_m_s * dt;
        if distance.is_nan() || distance > allowed {
            return Err(PoseRejection::Jump {
                distance,
                dt,
                allowed,
            });
        }
        Ok(())
    }

    /// Judges the pose at `(x, y)` stamped `stamp`, and remembers it if
    /// accepted. Non-finite values are always rejected (as a jump).
    pub fn admit(&mut self, stamp: f64, x: f64, y: f64) -> PoseVerdict {
        let fix = Fix { stamp, x, y };
        if !(stamp.is_finite() && x.is_finite() && y.is_finite()) {
            return PoseVerdict::Rejected(PoseRejection::Jump {
                distance: f64::NAN,
                dt: f64::NAN,
                allowed: 0.0,
            });
        }
        let Some(last) = self.last else {
            self.last = Some(fix);
            return PoseVerdict::Accepted;
        };
        match self.check(last, fix) {
            Ok(()) => {
                self.last = Some(fix);
                self.run = None;
                PoseVerdict::Accepted
            }
            Err(why) => {
                let count = match self.run {
                    Some((prev, n)) if self.check(prev, fix).is_ok() => n + 1,
                    _ => 1,
                };
                if self.config.relock_after > 0 && count >= self.config.relock_after {
                    self.last = Some(fix);
                    self.run = None;
                    PoseVerdict::Relocked
                } else {
                    self.run = Some((fix, count));
                    PoseVerdict::Rejected(why)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gate() -> PoseGate {
        PoseGate::new(PoseGateConfig::default())
    }

    #[test]
    fn a_steady_walk_passes_and_glitches_do_not() {
        let mut g = gate();
        for k in 0..50 {
            assert_eq!(
                g.admit(k as f64 * 0.1, k as f64 * 0.05, 0.0),
                PoseVerdict::Accepted
            );
        }
        let (t, x) = (4.9, 2.45);
        let reason = |v: PoseVerdict| match v {
            PoseVerdict::Rejected(r) => r.reason(),
            other => panic!("{other:?}"),
        };
        assert_eq!(reason(g.admit(t + 0.05, x + 1000.0, 0.0)), "pose_jump");
        assert_eq!(reason(g.admit(t, x, 0.0)), "pose_out_of_order");
        assert_eq!(reason(g.admit(t - 5.0, x, 0.0)), "pose_out_of_order");
        assert_eq!(reason(g.admit(t + 1e6, x, 0.0)), "pose_stamp_gap");
        assert_eq!(reason(g.admit(f64::NAN, x, 0.0)), "pose_jump");
        assert_eq!(reason(g.admit(t + 0.1, f64::INFINITY, 0.0)), "pose_jump");
        // The walk goes on from the last accepted pose.
        assert_eq!(g.admit(t + 0.1, x + 0.05, 0.0), PoseVerdict::Accepted);
        assert_eq!(g.last_stamp(), Some(t + 0.1));
        // A pause of a few seconds with a small move is fine.
        assert_eq!(g.admit(t + 5.0, x + 1.0, 0.0), PoseVerdict::Accepted);
    }

    #[test]
    fn a_relocalised_robot_is_followed_after_a_consistent_run() {
        let mut g = PoseGate::new(PoseGateConfig {
            relock_after: 5,
            ..PoseGateConfig::default()
        });
        assert_eq!(g.admit(0.0, 0.0, 0.0), PoseVerdict::Accepted);
        for k in 1..5 {
            assert!(matches!(
                g.admit(k as f64 * 0.1, 100.0, 0.0),
                PoseVerdict::Rejected(_)
            ));
        }
        assert_eq!(g.admit(0.5, 100.0, 0.0), PoseVerdict::Relocked);
        assert_eq!(g.admit(0.6, 100.05, 0.0), PoseVerdict::Accepted);
        // Scattered glitches never form a run.
        for k in 0..50 {
            let x = if k % 2 == 0 { -500.0 } else { 500.0 };
            assert!(matches!(
                g.admit(0.6 + (k + 1) as f64 * 0.01, x, 0.0),
                PoseVerdict::Rejected(_)
            ));
        }
    }
}
