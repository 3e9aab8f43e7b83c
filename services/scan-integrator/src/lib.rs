//! The scan-integrator service: subscribes to a robot's laser scans and
//! poses, keeps the rolling occupancy grid around it, and answers
//! polar-grid queries (`toponet/<robot>/polar`) with the polar grid seen
//! from a point and a patch of the grid around it.
//!
//! A scan is paired with the pose of the nearest stamp within
//! `pose_tolerance_s`; a scan newer than every pose waits (bounded) for its
//! pose. Paired scans are integrated lazily, in stamp order: when a query
//! needs them, or once they are `integration_lag_s` older than the newest
//! paired scan. A query names a stamp, and is answered from the grid of
//! exactly the scans stamped up to it, once a scan at least that new has
//! been paired. So the grid the topo-mapper gets for a place is a function
//! of the scan and pose streams alone, not of how fast messages travel:
//! the same replay gives the same map in one process or across hosts.
//!
//! A query can also come after its stamp's scans were integrated together
//! with newer ones (the mapper fell behind: a busy machine, a slow link).
//! The integrator keeps a copy of the grid every `checkpoint_period_s` of
//! scan time and the scans integrated since, over `replay_window_s`; such a
//! query is answered from the newest copy before its stamp, brought up to
//! the stamp with the kept scans, which is the grid an on-time query would
//! have got (counted as `polar_replayed`). Only a query older than the
//! window gets the newer grid (counted as `polar_after_window`, logged).
//!
//! Poses pass a [`PoseGate`] first (stamps in order, no jump faster than
//! the robot drives), and scans must come in stamp order and not far
//! ahead of the newest pose; whatever fails is counted in the health
//! message under its reason and dropped.
//!
//! # Layout
//!
//! - [`Config`]: what a deployment sets (TOML or flags).
//! - [`run`]: the service loop.
//! - `Integrator` (private): the pure pairing of scans with poses.

#![deny(missing_docs)]

use std::collections::VecDeque;
use std::future::Future;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use toponet_mapping::topo_growth::GridPatch;
use toponet_mapping::{
    LaserScan, PolarGrid, Pose2, PoseGate, PoseGateConfig, PoseVerdict, RollingGrid,
    RollingGridConfig, ViewRing,
};
use toponet_proto::{OccupancyPatch, PolarReply, PolarRequest, PoseMessage, ScanMessage, keys};
use toponet_runtime::inbox::Bounds;
use toponet_runtime::wire::{read_binary, read_json};
use toponet_runtime::{Health, Inbox, RuntimeError, SessionConfig};
use zenoh::bytes::Encoding;
use zenoh::query::Query;

/// The service's name in health keys.
pub const SERVICE: &str = "scan-integrator";

/// Polar queries answered at most in one pass of the service's loop (a
/// topo-mapper asks one at a time; more come only from several askers).
const ANSWERS_PER_PASS: usize = 8;

/// Settings of the scan-integrator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Robot name.
    pub robot: String,
    /// Zenoh session (used by the binary).
    pub session: SessionConfig,
    /// The rolling grid.
    pub grid: RollingGridConfig,
    /// Largest |scan stamp - pose stamp| (s) for pairing.
    pub pose_tolerance_s: f64,
    /// Scans kept waiting for their pose.
    pub max_pending_scans: usize,
    /// Paired scans held for integration (the `integration_lag_s` behind
    /// the newest); a scan that would make more is dropped and counted
    /// (`scan_buffer_full`). 1024 by default: twice what the 5 s lag
    /// holds of a 100 Hz laser, 3 MB of 720-beam scans. Only a sender
    /// stamping scans far faster than any laser reaches it.
    pub max_ready_scans: usize,
    /// Integrated scans kept for late queries (`replay_window_s`); past it
    /// the oldest go, with the copies of the grid that would need them, so
    /// the window shortens (counted as `replay_window_trimmed`). 4096 by
    /// default: the 60 s window at up to 68 Hz, 12 MB of 720-beam scans.
    pub max_replay_scans: usize,
    /// Polar queries held waiting for their stamp; one more is refused
    /// with an error reply (`polar_queries_full`). 64 by default; a
    /// topo-mapper has one or two in flight.
    pub max_waiting_queries: usize,
    /// Longest a polar query waits for its stamp (ms) before being answered anyway.
    pub query_deadline_ms: u64,
    /// Paired scans wait this long (s, in scan time) behind the newest one
    /// before being integrated without a query asking for them, so that an
    /// on-time query is answered from the live grid. 5 s by default: about
    /// 50 scans held at 10 Hz.
    pub integration_lag_s: f64,
    /// A copy of the grid is kept every this many seconds of scan time
    /// (10 s by default); a late query replays at most this much.
    pub checkpoint_period_s: f64,
    /// How far back (s, in scan time, behind the newest integrated scan) a
    /// late query still gets exactly the grid of the scans up to its stamp.
    /// 60 s by default: six seconds of wall time at a replay's ten times
    /// speed, where the multi-host test's p99 place latency was 1.4 s, for
    /// about 13 MB: seven copies of the default 11.2 m grid at 2 cm (1.25 MB
    /// of log-odds each) and 600 scans of 720 ranges.
    /// With nothing but the 5 s lag to go on, that test once gave a place a
    /// grid that differed from the single-process run's.
    pub replay_window_s: f64,
    /// Which poses to believe (the topo-mapper's gate should be the same).
    pub pose_gate: PoseGateConfig,
    /// Health report period (ms).
    pub health_interval_ms: u64,
}

toponet_runtime::service_config!(Config);

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: "r1".into(),
            session: SessionConfig::default(),
            grid: RollingGridConfig::default(),
            pose_tolerance_s: 0.05,
            max_pending_scans: 64,
            max_ready_scans: 1024,
            max_replay_scans: 4096,
            max_waiting_queries: 64,
            query_deadline_ms: 1000,
            integration_lag_s: 5.0,
            checkpoint_period_s: 10.0,
            replay_window_s: 60.0,
            pose_gate: PoseGateConfig::default(),
            health_interval_ms: 1000,
        }
    }
}

/// Notices scans that never arrived: a step between consecutive scan
/// stamps over 1.5 times the usual period (a running mean of the steps
/// that were not gaps) is counted (`scan_gaps`) and logged with its stamps,
/// so an operator can tell a lossy link from a quiet laser.
#[derive(Debug, Default)]
struct GapWatch {
    last: Option<f64>,
    period: Option<f64>,
}

impl GapWatch {
    fn see(&mut self, stamp: f64, health: &toponet_runtime::Health) {
        let Some(last) = self.last.filter(|&l| stamp > l) else {
            self.last = Some(self.last.map_or(stamp, |l| l.max(stamp)));
            return;
        };
        let step = stamp - last;
        match self.period {
            Some(p) if step > 1.5 * p => {
                health.incr("scan_gaps");
                tracing::warn!(
                    "about {:.0} scans missing between stamps {last} and {stamp}",
                    step / p - 1.0
                );
            }
            Some(p) => self.period = Some(0.9 * p + 0.1 * step),
            None => self.period = Some(step),
        }
        self.last = Some(stamp);
    }
}

/// Pairs scans with poses and integrates them into the grid.
struct Integrator {
    grid: RollingGrid,
    poses: VecDeque<PoseMessage>,
    pending: VecDeque<ScanMessage>,
    /// Paired scans not integrated yet, in stamp order.
    ready: VecDeque<(LaserScan, Pose2)>,
    tolerance: f64,
    max_pending: usize,
    gate: PoseGate,
    /// Largest step (s) a scan's stamp may be ahead of the newest pose.
    max_ahead: f64,
    /// Waiting scans dropped to make room, not yet counted.
    evicted: u64,
    /// Largest count of paired scans held for integration.
    max_ready: usize,
    /// Largest count of integrated scans kept for replay.
    max_replay: usize,
    /// Scans dropped from the replay buffer at its count cap, not yet counted.
    replay_trimmed: u64,
    /// Restarts of the robot's clock seen (poses stamped before what was
    /// already integrated, followed by the gate), not yet counted.
    clock_resets: u64,
    /// Stamp of the newest scan integrated.
    integrated: f64,
    /// Copies of the grid, oldest first (the first may be the empty grid,
    /// stamped -inf), and the scans integrated after the oldest.
    checkpoints: VecDeque<Checkpoint>,
    replayable: VecDeque<(LaserScan, Pose2)>,
    checkpoint_period: f64,
    replay_window: f64,
}

/// The grid as it stood with the scans up to `stamp` integrated.
struct Checkpoint {
    stamp: f64,
    grid: RollingGrid,
}

/// Which grid a polar query was answered from.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Answered {
    /// The live grid, integrated exactly up to the query's stamp.
    Live,
    /// A checkpoint brought up to the query's stamp: the same grid.
    Replayed,
    /// The live grid, already past the stamp, the checkpoints too new.
    PastWindow,
}

/// What became of a scan.
#[derive(Debug, PartialEq)]
enum ScanFate {
    Paired,
    Integrated,
    Waiting,
    NoPose,
    /// Not newer than a scan already paired.
    OutOfOrder(String),
    /// Further ahead of the newest pose than any pose step may be.
    Ahead(String),
    /// Paired, but the buffer of scans held for integration is full.
    Full(String),
    Bad(String),
}

impl Integrator {
    fn new(cfg: &Config) -> Result<Self, RuntimeError> {
        if !(cfg.checkpoint_period_s.is_finite() && cfg.checkpoint_period_s > 0.0) {
            return Err(RuntimeError::Config(format!(
                "checkpoint_period_s must be a positive number of seconds, not {}",
                cfg.checkpoint_period_s
            )));
        }
        if !(cfg.replay_window_s.is_finite() && cfg.replay_window_s >= 0.0) {
            return Err(RuntimeError::Config(format!(
                "replay_window_s must be a non-negative number of seconds, not {}",
                cfg.replay_window_s
            )));
        }
        for (name, value) in [
            ("max_pending_scans", cfg.max_pending_scans),
            ("max_ready_scans", cfg.max_ready_scans),
            ("max_replay_scans", cfg.max_replay_scans),
            ("max_waiting_queries", cfg.max_waiting_queries),
        ] {
            if value == 0 {
                return Err(RuntimeError::Config(format!("{name} must be at least 1")));
            }
        }
        let grid = RollingGrid::new(cfg.grid).map_err(|e| RuntimeError::Config(e.to_string()))?;
        Ok(Integrator {
            checkpoints: VecDeque::from([Checkpoint {
                stamp: f64::NEG_INFINITY,
                grid: grid.clone(),
            }]),
            replayable: VecDeque::new(),
            checkpoint_period: cfg.checkpoint_period_s,
            replay_window: cfg.replay_window_s,
            grid,
            poses: VecDeque::new(),
            pending: VecDeque::new(),
            ready: VecDeque::new(),
            tolerance: cfg.pose_tolerance_s,
            max_pending: cfg.max_pending_scans,
            gate: PoseGate::new(cfg.pose_gate),
            max_ahead: cfg.pose_gate.max_stamp_step_s,
            evicted: 0,
            max_ready: cfg.max_ready_scans,
            max_replay: cfg.max_replay_scans,
            replay_trimmed: 0,
            clock_resets: 0,
            integrated: f64::NEG_INFINITY,
        })
    }

    /// Adds a pose if the gate believes it; returns the verdict and the
    /// fates of waiting scans it released.
    fn pose(&mut self, p: PoseMessage) -> (PoseVerdict, Vec<ScanFate>) {
        let previous = self.poses.back().map(|q| q.stamp);
        let verdict = self.gate.admit(p.stamp, p.x, p.y);
        let mut fates = Vec::new();
        match verdict {
            PoseVerdict::Rejected(_) => return (verdict, fates),
            // The robot was moved: the poses before mean nothing now.
            PoseVerdict::Relocked => {
                self.poses.clear();
                // The gate followed poses stamped before the last one, or
                // before scans already paired: the clock went back (a
                // reboot, a simulator or bag restarted). Without starting
                // the stamps over, every scan of the new clock would be out
                // of order until it passed the old one, and queries would
                // get the old grid.
                if previous.is_some_and(|t| p.stamp <= t) || p.stamp < self.newest() {
                    fates = self.restart_clock();
                }
            }
            PoseVerdict::Accepted => {}
        }
        // The gate admits stamps in order only: the history stays sorted.
        self.poses.push_back(p);
        while self.poses.len() > 256 {
            self.poses.pop_front();
        }
        let waiting: Vec<ScanMessage> = self.pending.drain(..).collect();
        for s in waiting {
            match self.scan(s) {
                ScanFate::Waiting => {}
                f => fates.push(f),
            }
        }
        (verdict, fates)
    }

    /// Starts the scan stamps over after the robot's clock went back: the
    /// scans paired under the old clock are integrated (they are real
    /// returns), and the grid as it then stands becomes the base every
    /// query of the new clock starts from. Scans still waiting for a pose
    /// are judged again against the new poses by the caller.
    fn restart_clock(&mut self) -> Vec<ScanFate> {
        let fates = self.flush(f64::INFINITY);
        self.integrated = f64::NEG_INFINITY;
        self.checkpoints = VecDeque::from([Checkpoint {
            stamp: f64::NEG_INFINITY,
            grid: self.grid.clone(),
        }]);
        self.replayable.clear();
        self.clock_resets += 1;
        fates
    }

    fn scan(&mut self, s: ScanMessage) -> ScanFate {
        let newest = self.newest();
        if s.stamp <= newest {
            return ScanFate::OutOfOrder(format!(
                "scan stamped {} after one stamped {newest}",
                s.stamp
            ));
        }
        if let Some(p) = self.poses.back()
            && s.stamp - p.stamp > self.max_ahead
        {
            return ScanFate::Ahead(format!(
                "scan stamped {} is more than {} s after the newest pose ({})",
                s.stamp, self.max_ahead, p.stamp
            ));
        }
        let nearest = self
            .poses
            .iter()
            .min_by(|a, b| {
                (a.stamp - s.stamp)
                    .abs()
                    .total_cmp(&(b.stamp - s.stamp).abs())
            })
            .copied();
        match nearest {
            Some(p)
                if (p.stamp - s.stamp).abs() <= self.tolerance
                    && self.ready.len() >= self.max_ready =>
            {
                ScanFate::Full(format!(
                    "{} paired scans wait for integration already; scan stamped {} dropped",
                    self.ready.len(),
                    s.stamp
                ))
            }
            Some(p) if (p.stamp - s.stamp).abs() <= self.tolerance => {
                let scan = LaserScan {
                    angle_min: s.angle_min,
                    angle_increment: s.angle_increment,
                    ranges: s.ranges.iter().map(|r| r.unwrap_or(f32::NAN)).collect(),
                    range_max: s.range_max,
                    stamp: s.stamp,
                };
                let at = self.ready.partition_point(|(r, _)| r.stamp <= s.stamp);
                self.ready.insert(at, (scan, Pose2::new(p.x, p.y, p.theta)));
                ScanFate::Paired
            }
            _ if self.poses.back().is_none_or(|p| p.stamp < s.stamp) => {
                if self.pending.len() >= self.max_pending {
                    self.pending.pop_front();
                    self.evicted += 1;
                }
                self.pending.push_back(s);
                ScanFate::Waiting
            }
            _ => ScanFate::NoPose,
        }
    }

    /// Stamp of the newest scan paired (integrated or not).
    fn newest(&self) -> f64 {
        self.ready
            .back()
            .map_or(self.integrated, |(s, _)| s.stamp.max(self.integrated))
    }

    /// Integrates the paired scans stamped up to `upto`, in stamp order.
    fn flush(&mut self, upto: f64) -> Vec<ScanFate> {
        let mut fates = Vec::new();
        while self.ready.front().is_some_and(|(s, _)| s.stamp <= upto) {
            let Some((scan, pose)) = self.ready.pop_front() else {
                break;
            };
            fates.push(match self.grid.integrate(&scan, pose) {
                Ok(_) => {
                    self.integrated = self.integrated.max(scan.stamp);
                    self.keep(scan, pose);
                    ScanFate::Integrated
                }
                Err(e) => ScanFate::Bad(e.to_string()),
            });
        }
        fates
    }

    /// Keeps a scan just integrated for replay, copies the grid when a
    /// period has passed since the last copy, and forgets what no query
    /// within the window can need: the copies before the newest one at
    /// least a window old, and the scans before the oldest copy kept.
    fn keep(&mut self, scan: LaserScan, pose: Pose2) {
        self.replayable.push_back((scan, pose));
        let last = self
            .checkpoints
            .back()
            .map_or(f64::NEG_INFINITY, |c| c.stamp);
        if self.integrated - last >= self.checkpoint_period {
            self.checkpoints.push_back(Checkpoint {
                stamp: self.integrated,
                grid: self.grid.clone(),
            });
        }
        let horizon = self.integrated - self.replay_window;
        while self.checkpoints.len() > 1 && self.checkpoints[1].stamp <= horizon {
            self.checkpoints.pop_front();
        }
        let oldest = self
            .checkpoints
            .front()
            .map_or(f64::NEG_INFINITY, |c| c.stamp);
        while self
            .replayable
            .front()
            .is_some_and(|(s, _)| s.stamp <= oldest)
        {
            self.replayable.pop_front();
        }
        // Past the count cap the window shortens: the oldest scan goes, and
        // with it every copy older than it, which could no longer be
        // brought up to a stamp after it.
        while self.replayable.len() > self.max_replay {
            let Some((gone, _)) = self.replayable.pop_front() else {
                break;
            };
            while self
                .checkpoints
                .front()
                .is_some_and(|c| c.stamp < gone.stamp)
            {
                self.checkpoints.pop_front();
            }
            self.replay_trimmed += 1;
        }
    }

    /// Whether `r` can be answered at this grid's resolution: its patch
    /// must fit the wire's [`MAX_PATCH_SIDE`] (a valid request at a fine
    /// resolution may not), or the mapper would refuse every reply.
    fn check(&self, r: &PolarRequest) -> Result<(), String> {
        let res = self.grid.config().resolution;
        let side = GridPatch::side_for(r.patch_half_extent, res);
        if side > toponet_proto::mapper_to_integrator::MAX_PATCH_SIDE as usize {
            return Err(format!(
                "a patch of half extent {} m at {res} m per cell is {side} cells a side, more than {}; ask for a smaller patch",
                r.patch_half_extent,
                toponet_proto::mapper_to_integrator::MAX_PATCH_SIDE
            ));
        }
        Ok(())
    }

    /// Answers `r` from the grid of the scans up to its stamp: the live
    /// grid when it has not passed the stamp (flush up to it first), else
    /// a checkpoint brought up to it, else (older than the replay window)
    /// the live grid anyway.
    fn answer(&self, r: &PolarRequest) -> (PolarReply, Answered) {
        if self.integrated <= r.min_stamp {
            return (reply_from(&self.grid, self.integrated, r), Answered::Live);
        }
        let Some(c) = self
            .checkpoints
            .iter()
            .rev()
            .find(|c| c.stamp <= r.min_stamp)
        else {
            return (
                reply_from(&self.grid, self.integrated, r),
                Answered::PastWindow,
            );
        };
        let mut grid = c.grid.clone();
        let mut stamp = c.stamp;
        let scans = self
            .replayable
            .iter()
            .skip_while(|(s, _)| s.stamp <= c.stamp)
            .take_while(|(s, _)| s.stamp <= r.min_stamp);
        for (scan, pose) in scans {
            // Each was integrated into the live grid without error; the
            // same state gives the same result.
            if grid.integrate(scan, *pose).is_ok() {
                stamp = scan.stamp;
            }
        }
        (reply_from(&grid, stamp, r), Answered::Replayed)
    }
}

/// The reply to `r` from `grid`, whose newest scan is stamped `integrated`.
fn reply_from(grid: &RollingGrid, integrated: f64, r: &PolarRequest) -> PolarReply {
    let polar = grid.polar_grid(r.x, r.y).to_u8_vec();
    let patch = GridPatch::from_map(grid, r.x, r.y, r.patch_half_extent);
    let (ox, oy) = patch.origin();
    let cells = patch.cells().iter().map(|&c| c as u8).collect();
    let stamp = if integrated.is_finite() {
        integrated
    } else {
        0.0
    };
    // The request was validated, so the ring is within bounds.
    let ring = ViewRing {
        count: r.view_count as usize,
        radius: r.view_radius,
    };
    let views = ring
        .views(grid, r.x, r.y)
        .iter()
        .map(PolarGrid::to_u8_vec)
        .collect();
    PolarReply::new(
        r.x,
        r.y,
        stamp,
        polar,
        OccupancyPatch::new(ox, oy, grid.config().resolution, patch.side() as u32, cells),
    )
    .with_views(views)
}

/// Runs the scan-integrator on `session` until `shutdown` resolves.
pub async fn run(
    session: zenoh::Session,
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    let robot = toponet_runtime::config_name(config.robot.clone())?;
    let mut integrator = Integrator::new(&config)?;
    let (health, health_task) =
        toponet_runtime::HealthTask::start(&session, &robot, SERVICE, config.health_interval_ms)?;
    // Held while a polar query is raytraced (`toponet_runtime::inbox`):
    // the oldest go past the bounds, counted as `scans_dropped` and
    // `poses_dropped`.
    let scans = Inbox::subscribe(
        &session,
        &keys::robot_scan(&robot),
        Bounds::new(1024, 64 << 20),
        &health,
        "scans_dropped",
    )
    .await?;
    let poses = Inbox::subscribe(
        &session,
        &keys::robot_pose(&robot),
        Bounds::new(4096, 16 << 20),
        &health,
        "poses_dropped",
    )
    .await?;
    let polar_key = keys::polar(&robot);
    // An inbox like the robot input's: queries sent faster than this loop
    // answers them (each answer raytraces, a replayed one re-integrates
    // scans) wait here, not in Zenoh's channel, whose full sender would
    // hold the session's receive path, scans and poses included.
    let queries = Inbox::queryable(
        &session,
        &polar_key,
        Bounds::new(256, 16 << 20),
        &health,
        "polar_queries_dropped",
    )
    .await?;
    tracing::info!(%robot, "scan-integrator up");
    let deadline = Duration::from_millis(config.query_deadline_ms);
    let lag = config.integration_lag_s;
    let mut waiting: Vec<(Query, PolarRequest, Instant)> = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    let mut gaps = GapWatch::default();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            s = poses.recv() => {
                match read_json::<PoseMessage>(s.payload()) {
                    Ok(p) => {
                        let (verdict, fates) = integrator.pose(p);
                        if std::mem::take(&mut integrator.clock_resets) > 0 {
                            health.incr("clock_reset");
                            gaps = GapWatch::default();
                            tracing::warn!(
                                stamp = p.stamp,
                                "the robot's clock went back: scan stamps start over from this pose, the grid is kept"
                            );
                        }
                        match verdict {
                            PoseVerdict::Rejected(why) => health.reject(why.reason(), why),
                            PoseVerdict::Relocked => {
                                tracing::warn!(x = p.x, y = p.y, "relocalised: following the robot");
                                health.incr("poses");
                                health.incr("relocalised");
                            }
                            PoseVerdict::Accepted => health.incr("poses"),
                        }
                        for f in fates {
                            note(&health, f);
                        }
                    }
                    Err(e) => health.reject("pose_decode", e),
                }
            }
            s = scans.recv() => {
                match read_json::<ScanMessage>(s.payload()) {
                    Ok(m) => {
                        health.incr("scans");
                        let stamp = m.stamp;
                        let f = integrator.scan(m);
                        // Only a scan taken in gives the watch a stamp: a
                        // refused one far ahead would silence it for good.
                        if matches!(f, ScanFate::Paired | ScanFate::Waiting) {
                            gaps.see(stamp, &health);
                        }
                        note(&health, f);
                        for _ in 0..std::mem::take(&mut integrator.evicted) {
                            health.reject("scan_pending_full", "a scan waited too long for its pose");
                        }
                    }
                    Err(e) => health.reject("scan_decode", e),
                }
            }
            q = queries.recv() => {
                let request = q.payload().map(read_binary::<PolarRequest>);
                match request {
                    Some(Ok(_)) if waiting.len() >= config.max_waiting_queries => {
                        let e = format!(
                            "{} polar queries wait for their stamps already; ask again later",
                            waiting.len()
                        );
                        health.reject("polar_queries_full", &e);
                        let _ = q.reply_err(e).await;
                    }
                    Some(Ok(r)) => match integrator.check(&r) {
                        Ok(()) => {
                            health.incr("polar_queries");
                            waiting.push((q, r, Instant::now()));
                        }
                        Err(e) => {
                            health.reject("polar_request_invalid", &e);
                            let _ = q.reply_err(e).await;
                        }
                    },
                    Some(Err(e)) => {
                        health.reject("polar_request_decode", &e);
                        let _ = q.reply_err(e.to_string()).await;
                    }
                    None => {
                        health.reject("polar_request_empty", "query without payload");
                        let _ = q.reply_err("a polar query needs a PolarRequest payload").await;
                    }
                }
            }
            _ = tick.tick() => {}
            () = &mut shutdown => break,
        }
        // Answer queries in stamp order, each from the grid of the scans
        // up to its stamp, once a scan that new is paired (or on its
        // deadline). A later query never jumps an earlier one, whose
        // answer would then include scans it must not see.
        // At most ANSWERS_PER_PASS a pass, so that scans and poses are
        // taken in between; the rest are answered on the next pass (the
        // tick comes round within 20 ms).
        waiting.sort_by(|a, b| a.1.min_stamp.total_cmp(&b.1.min_stamp));
        let mut answers = 0;
        while let Some((_, r, since)) = waiting.first() {
            let due = integrator.newest() >= r.min_stamp;
            if (!due && since.elapsed() < deadline) || answers == ANSWERS_PER_PASS {
                break;
            }
            answers += 1;
            let (q, r, _) = waiting.remove(0);
            if !due {
                health.incr("polar_answered_late");
            }
            for f in integrator.flush(r.min_stamp) {
                note(&health, f);
            }
            let (reply, answered) = integrator.answer(&r);
            match answered {
                Answered::Live => {}
                Answered::Replayed => health.incr("polar_replayed"),
                Answered::PastWindow => {
                    health.incr("polar_after_window");
                    tracing::warn!(
                        "a polar query for stamp {} came after the grid integrated {}, beyond the {} s replay window: answered from the newer grid",
                        r.min_stamp,
                        integrator.integrated,
                        integrator.replay_window
                    );
                }
            }
            let reply = toponet_proto::encode(&reply);
            if let Err(e) = q
                .reply(polar_key.clone(), reply)
                .encoding(Encoding::APPLICATION_OCTET_STREAM)
                .await
            {
                tracing::warn!("polar reply failed: {e}");
            }
        }
        // Integrate what no query can still ask for.
        if waiting.is_empty() {
            for f in integrator.flush(integrator.newest() - lag) {
                note(&health, f);
            }
        }
        let trimmed = std::mem::take(&mut integrator.replay_trimmed);
        if trimmed > 0 {
            health.add("replay_window_trimmed", trimmed);
        }
    }
    health_task.stop().await;
    Ok(())
}

fn note(health: &Health, fate: ScanFate) {
    match fate {
        ScanFate::Integrated => health.incr("scans_integrated"),
        ScanFate::Paired | ScanFate::Waiting => {}
        ScanFate::NoPose => health.reject("scan_without_pose", "no pose within tolerance"),
        ScanFate::OutOfOrder(e) => health.reject("scan_out_of_order", e),
        ScanFate::Ahead(e) => health.reject("scan_stamp_ahead", e),
        ScanFate::Full(e) => health.reject("scan_buffer_full", e),
        ScanFate::Bad(e) => health.reject("scan_invalid", e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_mapping::CellState;
    use toponet_mapping::polar::OccupancyMap;

    #[test]
    fn missing_scans_are_counted_once_per_gap() {
        let health = toponet_runtime::Health::new("scan-integrator", "test");
        let mut w = GapWatch::default();
        let stamps = (0..20).map(|k| 100.0 + 0.1 * k as f64);
        // Scans 8 and 9, then 15, never arrive; one stamp comes twice.
        for t in stamps.filter(|t| ![100.8, 100.9, 101.5].iter().any(|m| (t - m).abs() < 1e-9)) {
            w.see(t, &health);
            w.see(t, &health);
        }
        assert_eq!(health.counter("scan_gaps"), 2);
        assert!((w.period.unwrap() - 0.1).abs() < 1e-9);
    }

    fn scan(stamp: f64) -> ScanMessage {
        let n = 360;
        ScanMessage::new(
            stamp,
            -std::f64::consts::PI,
            std::f64::consts::TAU / n as f64,
            10.0,
            vec![Some(2.0); n],
        )
    }

    /// A robot driving along x, a scan and a pose every 0.1 s up to `end`
    /// tenths, each scan a ring of returns at 2 m (so every scan moves
    /// the grid); integrated up to `upto`.
    fn drive(cfg: &Config, end: u32, upto: f64) -> Integrator {
        let mut it = Integrator::new(cfg).unwrap();
        for k in 0..=end {
            let t = f64::from(k) / 10.0;
            it.pose(PoseMessage::new(t, 0.05 * f64::from(k), 0.0, 0.0));
            assert_eq!(it.scan(scan(t)), ScanFate::Paired);
        }
        it.flush(upto);
        it
    }

    #[test]
    fn a_late_query_gets_the_grid_an_on_time_one_gets() {
        let cfg = Config {
            checkpoint_period_s: 1.0,
            replay_window_s: 3.0,
            ..Config::default()
        };
        let ask = |stamp: f64| PolarRequest::new(1.0, 0.0, 1.5, stamp).with_views(4, 0.3);
        let late = drive(&cfg, 50, 5.0);
        assert_eq!(late.integrated, 5.0);
        // Copies at 2, 3, 4, 5 s (the one at 2 s covers the window's start)
        // and the scans after the oldest: nothing older is kept.
        let stamps: Vec<f64> = late.checkpoints.iter().map(|c| c.stamp).collect();
        assert_eq!(stamps, [2.0, 3.0, 4.0, 5.0]);
        assert_eq!(late.replayable.len(), 30);
        for stamp in [2.0, 2.05, 3.7, 4.9] {
            // On time: nothing past the stamp was integrated.
            let on_time = drive(&cfg, 50, stamp);
            let (want, answered) = on_time.answer(&ask(stamp));
            assert_eq!(answered, Answered::Live);
            let (got, answered) = late.answer(&ask(stamp));
            assert_eq!(answered, Answered::Replayed, "stamp {stamp}");
            assert_eq!(got, want, "stamp {stamp}");
            let live = reply_from(&late.grid, late.integrated, &ask(stamp));
            assert_ne!(got.polar, live.polar, "the newer scans change the grid");
        }
        // Older than the window: the live grid, and said so.
        let (got, answered) = late.answer(&ask(1.5));
        assert_eq!(answered, Answered::PastWindow);
        assert_eq!(got, reply_from(&late.grid, 5.0, &ask(1.5)));
        // A bad window or period is refused.
        for (period, window) in [(0.0, 60.0), (f64::NAN, 60.0), (10.0, -1.0)] {
            let bad = Config {
                checkpoint_period_s: period,
                replay_window_s: window,
                ..Config::default()
            };
            assert!(Integrator::new(&bad).is_err(), "{period} {window}");
        }
    }

    #[test]
    fn scans_pair_with_their_poses_and_wait_for_late_ones() {
        let mut it = Integrator::new(&Config::default()).unwrap();
        assert_eq!(it.scan(scan(1.0)), ScanFate::Waiting, "no pose yet");
        let (verdict, fates) = it.pose(PoseMessage::new(1.0, 0.0, 0.0, 0.0));
        assert_eq!(verdict, PoseVerdict::Accepted);
        assert_eq!(fates, vec![ScanFate::Paired]);
        assert_eq!(it.newest(), 1.0);
        assert_eq!(it.integrated, f64::NEG_INFINITY, "integrated lazily");
        it.pose(PoseMessage::new(2.0, 0.1, 0.0, 0.0));
        assert_eq!(
            it.scan(scan(1.5)),
            ScanFate::NoPose,
            "between poses, beyond tolerance"
        );
        assert_eq!(it.scan(scan(2.01)), ScanFate::Paired);
        assert_eq!(
            it.flush(1.0),
            vec![ScanFate::Integrated],
            "only the scan up to 1.0"
        );
        assert_eq!(it.integrated, 1.0);
        assert_eq!(it.flush(2.5), vec![ScanFate::Integrated]);
        assert!(
            matches!(it.scan(scan(2.0)), ScanFate::OutOfOrder(_)),
            "older than what is integrated"
        );
        let (reply, answered) = it.answer(&PolarRequest::new(0.0, 0.0, 1.0, 2.5));
        assert_eq!(answered, Answered::Live);
        assert_eq!(reply.polar.len(), toponet_proto::POLAR_CELLS);
        assert_eq!(reply.patch.side, 100);
        // A patch the wire cannot carry is refused, not answered.
        assert!(it.check(&PolarRequest::new(0.0, 0.0, 10.0, 2.0)).is_ok());
        let mut fine = Config::default();
        fine.grid.resolution = 0.005;
        let fine = Integrator::new(&fine).unwrap();
        assert!(fine.check(&PolarRequest::new(0.0, 0.0, 2.0, 2.0)).is_ok());
        let e = fine
            .check(&PolarRequest::new(0.0, 0.0, 3.0, 2.0))
            .unwrap_err();
        assert!(e.contains("1200 cells a side"), "{e}");
        // The ring of returns at 2 m: free inside, occupied on it.
        let p = GridPatch::from_map(&it.grid, 0.0, 0.0, 2.5);
        let at = |x: f64, y: f64| {
            let (gx, gy) = p.world_to_grid(x, y);
            p.state(gx.floor() as i64, gy.floor() as i64)
        };
        assert_eq!(at(1.0, 0.0), CellState::Free);
        let ring = p
            .cells()
            .iter()
            .enumerate()
            .filter(|&(k, &c)| {
                let (i, j) = ((k % p.side()) as f64, (k / p.side()) as f64);
                let (x, y) = (
                    p.origin().0 + (i + 0.5) * 0.02,
                    p.origin().1 + (j + 0.5) * 0.02,
                );
                c == CellState::Occupied && (1.9..2.2).contains(&x.hypot(y))
            })
            .count();
        assert!(ring > 200, "{ring} occupied cells on the ring");
        assert_eq!(at(0.0, 2.4), CellState::Unknown, "behind the ring");
        assert!(reply.views.is_empty(), "no views asked for");
        // Eight views 0.2 m around the centre: all in the free disc, each
        // the grid seen from its point of the circle.
        let (reply, _) = it.answer(&PolarRequest::new(0.0, 0.0, 1.0, 2.5).with_views(8, 0.2));
        assert_eq!(reply.views.len(), 8);
        assert_eq!(reply.views[0], it.grid.polar_grid(0.2, 0.0).to_u8_vec());
        assert_ne!(reply.views[0], reply.polar);
        // Views from 2.1 m out would look from behind the wall: none kept.
        let (far, _) = it.answer(&PolarRequest::new(0.0, 0.0, 1.0, 2.5).with_views(8, 2.0));
        assert!(
            far.views.len() < 8,
            "{} views through the wall",
            far.views.len()
        );
    }

    #[test]
    fn poses_that_jump_and_scans_out_of_order_are_refused() {
        let mut it = Integrator::new(&Config {
            max_pending_scans: 2,
            ..Config::default()
        })
        .unwrap();
        let rejected = |v: PoseVerdict| match v {
            PoseVerdict::Rejected(r) => r.reason(),
            other => panic!("{other:?}"),
        };
        assert_eq!(
            it.pose(PoseMessage::new(1.0, 0.0, 0.0, 0.0)).0,
            PoseVerdict::Accepted
        );
        assert_eq!(it.scan(scan(1.0)), ScanFate::Paired);
        assert_eq!(
            rejected(it.pose(PoseMessage::new(1.1, 1000.0, 0.0, 0.0)).0),
            "pose_jump"
        );
        assert_eq!(
            rejected(it.pose(PoseMessage::new(0.5, 0.0, 0.0, 0.0)).0),
            "pose_out_of_order"
        );
        assert_eq!(
            rejected(it.pose(PoseMessage::new(1e6, 0.0, 0.0, 0.0)).0),
            "pose_stamp_gap"
        );
        assert_eq!(it.poses.len(), 1, "no rejected pose is kept");
        assert!(
            matches!(it.scan(scan(1.0)), ScanFate::OutOfOrder(_)),
            "paired already"
        );
        assert!(matches!(it.scan(scan(0.2)), ScanFate::OutOfOrder(_)));
        assert!(matches!(it.scan(scan(1e6)), ScanFate::Ahead(_)));
        // A scan at the jump's stamp waits for a believable pose, not the jump.
        assert_eq!(it.scan(scan(1.1)), ScanFate::Waiting);
        assert_eq!(it.scan(scan(1.2)), ScanFate::Waiting);
        assert_eq!(it.scan(scan(1.3)), ScanFate::Waiting);
        assert_eq!(it.evicted, 1, "the oldest waiting scan made room");
        let (v, fates) = it.pose(PoseMessage::new(1.2, 0.05, 0.0, 0.0));
        assert_eq!(v, PoseVerdict::Accepted);
        assert_eq!(fates, vec![ScanFate::Paired]);
        assert_eq!(
            it.ready.back().map(|(s, p)| (s.stamp, p.x)),
            Some((1.2, 0.05))
        );
    }

    #[test]
    fn a_clock_that_goes_back_starts_the_stamps_over() {
        let mut it = drive(&Config::default(), 50, 5.0);
        assert_eq!(it.integrated, 5.0);
        let before = it.grid.polar_grid(2.5, 0.0).to_u8_vec();
        // The robot's clock restarts at 0.1 s where it stood (x = 2.5 m).
        let mut verdicts = Vec::new();
        for k in 1..=20 {
            let t = f64::from(k) / 10.0;
            let (v, _) = it.pose(PoseMessage::new(t, 2.5, 0.0, 0.0));
            verdicts.push(v);
        }
        assert!(
            verdicts[..19].iter().all(
                |v| matches!(v, PoseVerdict::Rejected(r) if r.reason() == "pose_out_of_order")
            ),
            "{verdicts:?}"
        );
        assert_eq!(verdicts[19], PoseVerdict::Relocked);
        assert_eq!(it.clock_resets, 1);
        assert_eq!(it.integrated, f64::NEG_INFINITY);
        // A query of the new clock gets the grid as it stood, not a copy
        // from the old clock's stamps; a scan of the new clock is taken in,
        // not refused as out of order until the clock passes 5 s.
        let (kept, answered) = it.answer(&PolarRequest::new(2.5, 0.0, 1.0, 0.5));
        assert_eq!(answered, Answered::Live);
        assert_eq!(kept.polar, before, "the grid is kept");
        assert_eq!(it.scan(scan(2.0)), ScanFate::Paired);
        it.flush(2.0);
        assert_eq!(it.integrated, 2.0);
        let (reply, answered) = it.answer(&PolarRequest::new(2.5, 0.0, 1.0, 2.0));
        assert_eq!(answered, Answered::Live);
        assert_eq!(reply.stamp, 2.0);
        // A relock forward in time (the robot carried away) keeps the stamps.
        let mut forward = drive(&Config::default(), 10, 1.0);
        for k in 1..=20 {
            let t = 1.0 + f64::from(k) / 10.0;
            forward.pose(PoseMessage::new(t, 50.0, 0.0, 0.0));
        }
        assert_eq!(forward.clock_resets, 0);
        assert_eq!(forward.integrated, 1.0);
    }

    #[test]
    fn the_buffers_are_bounded_by_count() {
        // A sender stamping scans a microsecond apart fills the held scans.
        let mut it = Integrator::new(&Config {
            max_ready_scans: 3,
            ..Config::default()
        })
        .unwrap();
        it.pose(PoseMessage::new(1.0, 0.0, 0.0, 0.0));
        for k in 0..3 {
            assert_eq!(it.scan(scan(1.0 + 1e-6 * f64::from(k))), ScanFate::Paired);
        }
        assert!(matches!(it.scan(scan(1.00001)), ScanFate::Full(_)));
        assert_eq!(it.ready.len(), 3);
        it.pose(PoseMessage::new(2.0, 0.01, 0.0, 0.0));
        assert_eq!(
            it.scan(scan(1.5)),
            ScanFate::NoPose,
            "no pose near it: not 'full'"
        );
        // Integrated scans kept for replay: at most the cap, and every copy
        // kept can still be brought up to any later stamp, exactly.
        let cfg = Config {
            checkpoint_period_s: 0.5,
            replay_window_s: 60.0,
            max_replay_scans: 12,
            ..Config::default()
        };
        let ask = |stamp: f64| PolarRequest::new(1.0, 0.0, 1.5, stamp);
        let late = drive(&cfg, 50, 5.0);
        assert!(late.replayable.len() <= 12, "{}", late.replayable.len());
        assert!(late.replay_trimmed > 0);
        for stamp in [4.0, 4.35, 4.9] {
            let (want, _) = drive(&cfg, 50, stamp).answer(&ask(stamp));
            let (got, answered) = late.answer(&ask(stamp));
            assert_eq!(answered, Answered::Replayed, "stamp {stamp}");
            assert_eq!(got, want, "stamp {stamp}");
        }
        // The window shrank to the copies kept (at 4, 4.5 and 5 s).
        assert_eq!(late.answer(&ask(3.9)).1, Answered::PastWindow);
        for zero in [
            Config {
                max_ready_scans: 0,
                ..Config::default()
            },
            Config {
                max_replay_scans: 0,
                ..Config::default()
            },
        ] {
            assert!(Integrator::new(&zero).is_err());
        }
    }
}
