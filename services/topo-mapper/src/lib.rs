//! The topo-mapper service: grows the topological graph of a robot online
//! from its poses and the occupancy the scan-integrator has seen, and
//! publishes every change as a numbered [`GraphDelta`] on
//! `toponet/<robot>/graph/delta`, with a [`GraphSnapshot`] queryable on
//! `toponet/<robot>/graph/snapshot` for late joiners and gap repair.
//!
//! When a pose reaches a lattice point that is not a place yet, the mapper
//! asks the scan-integrator (`toponet/<robot>/polar`) for the polar grid
//! at the robot's position, stamped at least that pose, and a patch of the
//! grid around it; the pure growth step (`toponet_mapping::topo_growth`)
//! then decides the place, its edges and its placeholders.
//!
//! With a graph log (`graph_log`), every place's inputs are fsynced to an
//! append-only file before its delta goes out (`log`), and a restarted
//! mapper replays them: the same graph, ids and numbered deltas, so no place
//! is lost and the others need no reset. Every delta is kept and served on
//! `toponet/<robot>/graph/history` (`from=<seq>`), so a service that missed
//! some can replay them and grow exactly the state it would have had.
//!
//! # When the graph log fails
//!
//! A place whose record the log does not take (a full or failing disk) is
//! *held*: it stays in the growing graph (later places join it), but its
//! delta, and those of the places grown after it, are neither published nor
//! served, by the history or by the snapshot, which both stop at the last
//! released delta. The held records are appended again, oldest first, before
//! every new place and every second ([`LOG_RETRY`]); the deltas the log takes
//! are published in order, so consumers see no gap and no renumbering.
//! Publishing a delta whose place is not on disk would break the promise the
//! graph log makes: a mapper restarted then would give that place's id and
//! number to another, and consumers that applied the first could not follow.
//! Held deltas are not served either, for the same reason: a consumer that
//! read one from the history or a snapshot would be as far ahead of a
//! restarted mapper. A mapper that stops while holding loses the held places
//! (nobody heard of them; they are grown again if the robot comes back), as
//! it loses the places the robot passes while it is down. A failure burst is
//! logged and counted (`graph_log_failures`) once, and its end once;
//! `deltas_held` counts the deltas it held. At most [`MAX_HELD`] places
//! are held; past that no new place is grown (`places_skipped_log_backlog`)
//! until the log takes the held ones.
//!
//! # Which graph
//!
//! Every delta and snapshot carries the graph's epoch
//! ([`GraphDelta::graph_epoch`]), chosen when the mapper begins a graph
//! ([`new_graph_epoch`]): at every start without a graph log, and when it
//! creates its log; a mapper restarted from its log keeps the log's epoch.
//! A new graph numbers its deltas and node ids from 1 again, and the epoch
//! is how consumers tell it from the old one (`toponet_proto::mapper_to_services`,
//! "Which graph").
//!
//! Poses pass the same [`PoseGate`] as in the scan-integrator: one that
//! jumps, goes back in time or skips far ahead is counted and dropped, so
//! it can neither grow a place where the robot is not nor hold up growth.
//!
//! # Layout
//!
//! - [`Config`]: what a deployment sets (TOML or flags).
//! - [`run`]: the service loop.
//! - `Mapper` (private): growth state plus the polar grids of places, as messages.

#![deny(missing_docs)]

pub mod log;

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, SystemTime};

use serde::{Deserialize, Serialize};
use toponet_mapping::topo_growth::{GridPatch, GrownKind, GrowthConfig, TopoGrowth};
use toponet_mapping::{CellState, PoseGate, PoseGateConfig, PoseVerdict, ViewRing};
use toponet_proto::{
    GraphDelta, GraphSnapshot, NodeKind, NodeRecord, PolarReply, PolarRequest, PoseMessage, keys,
};
use toponet_runtime::inbox::Bounds;
use toponet_runtime::wire::{read_binary, read_json, wait_for_queryable};
use toponet_runtime::{Health, Inbox, RuntimeError, SessionConfig};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;

/// The service's name in health keys.
pub const SERVICE: &str = "topo-mapper";

/// How often held places are appended to a failing graph log again (besides
/// before every new place).
pub const LOG_RETRY: Duration = Duration::from_secs(1);

/// What the pose subscription holds while the mapper waits for a polar
/// reply (up to `query_timeout_ms`): past it the oldest poses go, counted as
/// `poses_dropped` ([`toponet_runtime::inbox`]); they are stale by then.
pub const POSE_INBOX: Bounds = Bounds::new(4096, 16 << 20);

/// Most places held while the graph log fails (their records, grids and
/// deltas: about 30 KB each); past that no new place is grown.
pub const MAX_HELD: usize = 1024;

/// A new graph's epoch: the wall clock's nanoseconds mixed with the process
/// id and a count of the epochs this process made, never 0. No random
/// generator is involved (nothing it computes depends on it but the name of
/// the graph): two mappers of one robot started in the same nanosecond on
/// hosts whose processes have the same id would collide, and nothing else
/// does in practice.
pub fn new_graph_epoch() -> u64 {
    static MADE: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let made = MADE.fetch_add(1, Ordering::Relaxed);
    let pid = u64::from(std::process::id());
    mix64(nanos ^ mix64((pid << 32) ^ made)).max(1)
}

/// The SplitMix64 finaliser: every input bit moves every output bit.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Settings of the topo-mapper.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Robot name.
    pub robot: String,
    /// Zenoh session (used by the binary).
    pub session: SessionConfig,
    /// Lattice and line-of-sight settings.
    pub growth: GrowthConfig,
    /// Half side (m) of the occupancy patch asked for around a new place.
    pub patch_half_extent: f64,
    /// Timeout (ms) of a polar query.
    pub query_timeout_ms: u64,
    /// The points around a new place that the scan-integrator also
    /// raytraces it from (the place value is the mean over these grids and
    /// the place's own; `toponet place eval --place-views` measures it).
    pub place_views: ViewRing,
    /// Which poses to believe (the scan-integrator's gate should be the same).
    pub pose_gate: PoseGateConfig,
    /// Health report period (ms).
    pub health_interval_ms: u64,
    /// Append-only log of the graph's growth, replayed at start (none: the
    /// graph lives in memory only and a restart begins a new one, with a
    /// new graph epoch).
    pub graph_log: Option<PathBuf>,
    /// Places grown at most: past it poses that reach a new lattice point
    /// are counted (`places_skipped_limit`) and grow nothing. A bound on
    /// what a pose stream can make the mapper (and every consumer of its
    /// graph) hold; 50,000 places at the default 0.8 m lattice cover about
    /// 32,000 m2 of free floor, far more than one floor of a building.
    pub max_places: usize,
}

toponet_runtime::service_config!(Config);

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: "r1".into(),
            session: SessionConfig::default(),
            growth: GrowthConfig::default(),
            patch_half_extent: 2.0,
            query_timeout_ms: 5000,
            place_views: ViewRing::DEFAULT,
            pose_gate: PoseGateConfig::default(),
            health_interval_ms: 1000,
            graph_log: None,
            max_places: 50_000,
        }
    }
}

/// Growth state and what has been published of it.
struct Mapper {
    growth: TopoGrowth,
    /// The graph's epoch, on every delta and snapshot.
    graph_epoch: u64,
    /// Per place: its polar grid and its extra views.
    seen: BTreeMap<u64, (Vec<u8>, Vec<Vec<u8>>)>,
    stamps: BTreeMap<u64, f64>,
    seq: u64,
    /// Every delta grown, `history[k]` numbered `k + 1`; those up to
    /// `released` are published and served.
    history: Vec<GraphDelta>,
    /// The graph log, if any.
    log: Option<log::GraphLog>,
    /// Deltas numbered up to this are on disk (or there is no log) and go out.
    released: u64,
    /// The inputs of deltas `released + 1 ..= seq`, oldest first: grown but
    /// not yet taken by the log (without a log: until the next release).
    held: VecDeque<log::Record>,
    /// Whether the log refused the last append (a failure burst, logged and
    /// counted once).
    log_failing: bool,
}

impl Mapper {
    fn new(growth: TopoGrowth, graph_epoch: u64) -> Self {
        Mapper {
            growth,
            graph_epoch,
            seen: BTreeMap::new(),
            stamps: BTreeMap::new(),
            seq: 0,
            history: Vec::new(),
            log: None,
            released: 0,
            held: VecDeque::new(),
            log_failing: false,
        }
    }

    fn record(&self, id: u64) -> NodeRecord {
        let n = self.growth.node(id).expect("a grown node");
        let (kind, polar, views) = match n.kind {
            GrownKind::Place => {
                let (polar, views) = self.seen[&id].clone();
                (NodeKind::Place, Some(polar), views)
            }
            GrownKind::Placeholder => (NodeKind::Placeholder, None, Vec::new()),
        };
        NodeRecord::new(id, kind, n.x, n.y, self.stamps[&id], polar).with_views(views)
    }

    /// Applies a polar reply for a reached lattice point (`Err` if growth
    /// refused it: then nothing changed). The delta is not released: see
    /// [`Mapper::add`] and [`Mapper::release`].
    fn grow(&mut self, r: &log::Record) -> Result<&GraphDelta, String> {
        let (p, reply) = (r.point, &r.reply);
        let cells = reply
            .patch
            .cells
            .iter()
            .map(|&c| CellState::from_u8(c))
            .collect();
        let patch = GridPatch::from_cells(
            reply.patch.origin_x,
            reply.patch.origin_y,
            reply.patch.resolution,
            reply.patch.side as usize,
            cells,
        )
        .ok_or("malformed patch")?;
        let d = self
            .growth
            .add_place(p, r.x, r.y, &patch)
            .map_err(|e| e.to_string())?;
        self.seen
            .insert(d.place, (reply.polar.clone(), reply.views.clone()));
        self.stamps.insert(d.place, r.stamp);
        for &ph in &d.placeholders {
            self.stamps.insert(ph, r.stamp);
        }
        self.seq += 1;
        let mut nodes = vec![self.record(d.place)];
        nodes.extend(d.placeholders.iter().map(|&id| self.record(id)));
        self.history.push(GraphDelta::new(
            self.graph_epoch,
            self.seq,
            r.stamp,
            nodes,
            Vec::new(),
            d.edges,
        ));
        Ok(self.history.last().expect("just pushed"))
    }

    /// Grows a place from a live reply; its record waits in `held`, and its
    /// delta goes out from [`Mapper::release`].
    fn add(&mut self, r: log::Record) -> Result<&GraphDelta, String> {
        self.grow(&r)?;
        self.held.push_back(r);
        debug_assert_eq!(self.released + self.held.len() as u64, self.seq);
        Ok(self.history.last().expect("just grown"))
    }

    /// Whether places wait for the graph log.
    fn holding(&self) -> bool {
        !self.held.is_empty()
    }

    /// Appends the held records to the graph log, oldest first, until one
    /// fails, and returns the deltas released by it, in order: the ones to
    /// publish now. A failure burst is logged and counted
    /// (`graph_log_failures`) once however many appends it refuses, its end
    /// logged once, and every delta released during it counted in
    /// `deltas_held`.
    fn release(&mut self, health: &Health) -> &[GraphDelta] {
        let from = self.released as usize;
        if let Some(log) = &mut self.log {
            while let Some(r) = self.held.front() {
                match log.append(r) {
                    Ok(()) => {
                        self.held.pop_front();
                        self.released += 1;
                        if self.log_failing {
                            // It waited behind a failed append.
                            health.incr("deltas_held");
                        }
                    }
                    Err(e) => {
                        if !self.log_failing {
                            self.log_failing = true;
                            health.incr("graph_log_failures");
                            tracing::error!(
                                "{e}: holding place deltas from {} on until the log takes \
                                 them (retried every {} ms; a restart before then loses them)",
                                self.released + 1,
                                LOG_RETRY.as_millis()
                            );
                        }
                        break;
                    }
                }
            }
            if self.log_failing && self.held.is_empty() {
                self.log_failing = false;
                tracing::warn!(
                    "graph log takes records again: publishing the held deltas up to {}",
                    self.released
                );
            }
        } else {
            self.held.clear();
            self.released = self.seq;
        }
        &self.history[from..self.released as usize]
    }

    /// Released deltas numbered `from` and later.
    fn history_from(&self, from: u64) -> &[GraphDelta] {
        let released = &self.history[..self.released as usize];
        let k = (from.max(1) - 1).min(released.len() as u64) as usize;
        &released[k..]
    }

    /// The graph as of the last released delta: the growth state itself
    /// while nothing is held, else the released deltas applied in order
    /// (held places are not in it).
    fn snapshot(&self) -> GraphSnapshot {
        if self.holding() {
            return self.released_snapshot();
        }
        let nodes = self
            .growth
            .nodes()
            .keys()
            .map(|&id| self.record(id))
            .collect();
        let edges = self.growth.edges().iter().copied().collect();
        let stamp = self.history.last().map_or(0.0, |d| d.stamp);
        GraphSnapshot::new(self.graph_epoch, self.seq, stamp, nodes, edges)
    }

    /// The released deltas applied in order. Growth never removes a node,
    /// so a later record of a node (a placeholder made a place) replaces
    /// the earlier one and edges only add up.
    fn released_snapshot(&self) -> GraphSnapshot {
        let released = &self.history[..self.released as usize];
        let mut nodes = BTreeMap::new();
        let mut edges = BTreeSet::new();
        for d in released {
            debug_assert!(d.removed.is_empty(), "growth removed a node");
            for n in &d.nodes {
                nodes.insert(n.id, n);
            }
            edges.extend(d.edges.iter().copied());
        }
        let stamp = released.last().map_or(0.0, |d| d.stamp);
        GraphSnapshot::new(
            self.graph_epoch,
            self.released,
            stamp,
            nodes.into_values().cloned().collect(),
            edges.into_iter().collect(),
        )
    }
}

/// Runs the topo-mapper on `session` until `shutdown` resolves.
pub async fn run(
    session: zenoh::Session,
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    let robot = toponet_runtime::config_name(config.robot.clone())?;
    let growth = TopoGrowth::new(config.growth).map_err(|e| RuntimeError::Config(e.to_string()))?;
    config
        .place_views
        .validate()
        .map_err(|e| RuntimeError::Config(format!("place_views: {e}")))?;
    // A history past what one fetch holds could no longer be replayed.
    if !(1..=toponet_runtime::wire::MAX_FETCH_REPLIES).contains(&config.max_places) {
        return Err(RuntimeError::Config(format!(
            "max_places must be 1 to {}",
            toponet_runtime::wire::MAX_FETCH_REPLIES
        )));
    }
    let mut mapper = Mapper::new(growth, new_graph_epoch());
    if let Some(path) = &config.graph_log {
        let (log, records) = log::GraphLog::open(path, robot.as_str(), config.growth)
            .map_err(|e| RuntimeError::Config(e.to_string()))?;
        // The log's graph goes on.
        mapper.graph_epoch = log.graph_epoch();
        for (k, r) in records.iter().enumerate() {
            mapper.grow(r).map_err(|e| {
                RuntimeError::Config(format!(
                    "graph log {}: record {} no longer grows a place ({e}); \
                     was it written by another version?",
                    path.display(),
                    k + 1
                ))
            })?;
        }
        if !records.is_empty() {
            tracing::info!(
                path = %path.display(),
                places = records.len(),
                nodes = mapper.growth.nodes().len(),
                graph_epoch = %format!("{:016x}", mapper.graph_epoch),
                "graph restored from its log"
            );
        }
        // On disk already: released.
        mapper.released = mapper.seq;
        mapper.log = Some(log);
    }
    let (health, health_task) =
        toponet_runtime::HealthTask::start(&session, &robot, SERVICE, config.health_interval_ms)?;
    let poses = Inbox::subscribe(
        &session,
        &keys::robot_pose(&robot),
        POSE_INBOX,
        &health,
        "poses_dropped",
    )
    .await?;
    let snapshot_key = keys::graph_snapshot(&robot);
    // Queries wait here while the mapper waits for a polar reply
    // (`toponet_runtime::inbox`), past the bound answered with nothing.
    let snapshots = Inbox::queryable(
        &session,
        &snapshot_key,
        Bounds::new(1024, 16 << 20),
        &health,
        "snapshot_queries_dropped",
    )
    .await?;
    let history_key = keys::graph_history(&robot);
    let histories = Inbox::queryable(
        &session,
        &history_key,
        Bounds::new(1024, 16 << 20),
        &health,
        "history_queries_dropped",
    )
    .await?;
    let deltas = session
        .declare_publisher(keys::graph_delta(&robot))
        .encoding(Encoding::APPLICATION_OCTET_STREAM)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(RuntimeError::zenoh)?;
    // Held while the graph is served (from here on): consumers that see it
    // come up ask for the snapshot at once (`toponet_runtime::watch`).
    let _token =
        toponet_runtime::watch::declare_mapper(&session, &robot, mapper.graph_epoch).await?;
    let polar_key = keys::polar(&robot);
    let mut gate = PoseGate::new(config.pose_gate);
    let mut retry = tokio::time::interval(LOG_RETRY);
    retry.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tokio::pin!(shutdown);
    tracing::info!(
        %robot,
        graph_epoch = %format!("{:016x}", mapper.graph_epoch),
        "topo-mapper up; waiting for the scan-integrator"
    );
    // The encoded snapshot, as of the released delta it was made at.
    let mut cached: Option<(u64, zenoh::bytes::ZBytes)> = None;
    let served = Served {
        snapshot_key: &snapshot_key,
        history_key: &history_key,
        health: &health,
    };
    // A graph restored from the log is served while the scan-integrator
    // is not up yet: no place is being grown, so what is answered is whole.
    let integrator = wait_for_queryable(&session, &polar_key, std::future::pending());
    tokio::pin!(integrator);
    loop {
        tokio::select! {
            r = &mut integrator => { r?; break; }
            q = snapshots.recv() => served.snapshot(q, &mapper, &mut cached).await,
            q = histories.recv() => served.history(q, &mapper).await,
            () = &mut shutdown => return Ok(()),
        }
    }
    loop {
        tokio::select! {
            s = poses.recv() => {
                let pose = match read_json::<PoseMessage>(s.payload()) {
                    Ok(p) => p,
                    Err(e) => {
                        health.reject("pose_decode", e);
                        continue;
                    }
                };
                match gate.admit(pose.stamp, pose.x, pose.y) {
                    PoseVerdict::Rejected(why) => {
                        health.reject(why.reason(), why);
                        continue;
                    }
                    PoseVerdict::Relocked => {
                        tracing::warn!(x = pose.x, y = pose.y, "relocalised: following the robot");
                        health.incr("relocalised");
                    }
                    PoseVerdict::Accepted => {}
                }
                health.incr("poses");
                let Some(p) = mapper.growth.reached(pose.x, pose.y) else { continue };
                if mapper.seen.len() >= config.max_places {
                    if health.counter("places_skipped_limit") == 0 {
                        tracing::warn!(
                            places = mapper.seen.len(),
                            "the graph has max_places places: it grows no more"
                        );
                    }
                    health.incr("places_skipped_limit");
                    continue;
                }
                if mapper.held.len() >= MAX_HELD {
                    // The log has refused the last MAX_HELD places (the
                    // failure was logged when it began); grow no more.
                    health.incr("places_skipped_log_backlog");
                    continue;
                }
                let request = PolarRequest::new(pose.x, pose.y, config.patch_half_extent, pose.stamp)
                    .with_views(config.place_views.count as u32, config.place_views.radius);
                // While the scan-integrator answers, poses wait in their
                // inbox (`POSE_INBOX`), and snapshot and history queries
                // wait too: what they are answered then includes this
                // place (a reader that saw the graph settle saw it whole).
                let reply = tokio::select! {
                    r = ask_polar(&session, &polar_key, &request, config.query_timeout_ms) => r,
                    () = &mut shutdown => break,
                };
                let reply = match reply {
                    Ok(r) => r,
                    Err(e) => {
                        health.reject("polar_reply", e);
                        continue;
                    }
                };
                let record = log::Record { point: p, x: pose.x, y: pose.y, stamp: pose.stamp, reply };
                let was_holding = mapper.holding();
                match mapper.add(record) {
                    Ok(delta) => {
                        health.incr("places");
                        health.add("placeholders", delta.nodes.len() as u64 - 1);
                    }
                    Err(e) => {
                        health.incr("places_refused");
                        tracing::debug!("lattice point {p:?} refused: {e}");
                        continue;
                    }
                }
                // On disk before anyone hears of it: the held places first,
                // then this one; whatever the log took goes out in order.
                publish(&deltas, mapper.release(&health)).await;
                if !was_holding && mapper.holding() {
                    // A failure burst begins: the first retry a whole
                    // period on, not at once (the tick idled meanwhile).
                    retry.reset();
                }
            }
            _ = retry.tick(), if mapper.holding() => {
                publish(&deltas, mapper.release(&health)).await;
            }
            q = snapshots.recv() => {
                served.snapshot(q, &mapper, &mut cached).await;
            }
            q = histories.recv() => {
                served.history(q, &mapper).await;
            }
            () = &mut shutdown => break,
        }
    }
    health_task.stop().await;
    Ok(())
}

/// The mapper's queryables: the snapshot and the history.
struct Served<'a> {
    snapshot_key: &'a str,
    history_key: &'a str,
    health: &'a Health,
}

impl Served<'_> {
    /// Answers a snapshot query. The snapshot is encoded once per released
    /// delta (`cached`), however many ask: anyone on the key can ask, and
    /// at 170 places one is about 1.8 MB.
    async fn snapshot(
        &self,
        q: zenoh::query::Query,
        mapper: &Mapper,
        cached: &mut Option<(u64, zenoh::bytes::ZBytes)>,
    ) {
        self.health.incr("snapshot_queries");
        let bytes = match cached {
            Some((at, bytes)) if *at == mapper.released => bytes.clone(),
            _ => {
                let bytes = zenoh::bytes::ZBytes::from(toponet_proto::encode(&mapper.snapshot()));
                *cached = Some((mapper.released, bytes.clone()));
                bytes
            }
        };
        if let Err(e) = q
            .reply(self.snapshot_key, bytes)
            .encoding(Encoding::APPLICATION_OCTET_STREAM)
            .await
        {
            tracing::warn!("snapshot reply failed: {e}");
        }
    }

    /// Answers a history query (`from=<seq>`), one reply per released delta.
    async fn history(&self, q: zenoh::query::Query, mapper: &Mapper) {
        self.health.incr("history_queries");
        let from = match history_start(q.parameters().as_str()) {
            Ok(f) => f,
            Err(e) => {
                self.health.reject("history_query", &e);
                let _ = q.reply_err(e).await;
                return;
            }
        };
        for d in mapper.history_from(from) {
            if let Err(e) = q
                .reply(self.history_key, toponet_proto::encode(d))
                .encoding(Encoding::APPLICATION_OCTET_STREAM)
                .await
            {
                tracing::warn!("history reply failed: {e}");
                break;
            }
        }
    }
}

/// Publishes released deltas, in order.
async fn publish(publisher: &zenoh::pubsub::Publisher<'_>, released: &[GraphDelta]) {
    for d in released {
        if let Err(e) = publisher.put(toponet_proto::encode(d)).await {
            tracing::warn!("delta put failed: {e}");
        }
    }
}

/// The first delta a history query asks for: `from=<seq>` (default 1).
fn history_start(parameters: &str) -> Result<u64, String> {
    let mut from = 1;
    for kv in parameters.split(';').filter(|kv| !kv.is_empty()) {
        match kv.split_once('=') {
            Some(("from", v)) => {
                from = v
                    .parse()
                    .map_err(|_| format!("from={v:?} is not a delta number"))?;
            }
            _ => return Err(format!("unknown parameter {kv:?}; only from=<seq>")),
        }
    }
    Ok(from)
}

async fn ask_polar(
    session: &zenoh::Session,
    key: &str,
    request: &PolarRequest,
    timeout_ms: u64,
) -> Result<PolarReply, String> {
    let replies = session
        .get(key.to_string())
        .payload(toponet_proto::encode(request))
        .encoding(Encoding::APPLICATION_OCTET_STREAM)
        .consolidation(ConsolidationMode::None)
        .congestion_control(CongestionControl::Block)
        .timeout(Duration::from_millis(timeout_ms))
        .await
        .map_err(|e| e.to_string())?;
    let mut last = "no reply".to_string();
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => match read_binary::<PolarReply>(sample.payload()) {
                // The integrator echoes the point it raytraced from; a reply
                // for another point (another integrator's, a stale one) is
                // not this place's grid.
                Ok(r) if (r.x, r.y) != (request.x, request.y) => {
                    last = format!(
                        "a reply for ({}, {}), asked ({}, {})",
                        r.x, r.y, request.x, request.y
                    )
                }
                // Fewer views than asked is normal (a point the place does
                // not see is left out), more is not an answer to this request.
                Ok(r) if r.views.len() > request.view_count as usize => {
                    last = format!(
                        "a reply with {} views, asked {}",
                        r.views.len(),
                        request.view_count
                    )
                }
                Ok(r) => return Ok(r),
                Err(e) => last = e.to_string(),
            },
            Err(e) => last = format!("error reply: {:?}", e.payload().to_bytes()),
        }
    }
    Err(last)
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_proto::OccupancyPatch;

    /// The inputs of a place at lattice point (k, 0), seen in free space.
    fn record(k: i64) -> log::Record {
        let (x, y) = (k as f64 * 0.8 + 0.05, -0.05);
        let side = 80; // 4 m at 0.05 m: every lattice neighbour is in it
        let patch = OccupancyPatch::new(x - 2.0, y - 2.0, 0.05, side, vec![1; 80 * 80]);
        let polar = vec![(k % 3) as u8; toponet_proto::POLAR_CELLS];
        log::Record {
            point: (k, 0),
            x,
            y,
            stamp: k as f64,
            reply: PolarReply::new(x, y, k as f64, polar, patch),
        }
    }

    fn temp(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("toponet-mapper-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir.join("graph.log")
    }

    fn mapper() -> Mapper {
        Mapper::new(TopoGrowth::new(GrowthConfig::default()).unwrap(), 0x5eed)
    }

    fn seqs(deltas: &[GraphDelta]) -> Vec<u64> {
        deltas.iter().map(|d| d.seq).collect()
    }

    #[test]
    fn without_a_log_every_delta_goes_out_at_once() {
        let health = Health::new(SERVICE, "test");
        let mut m = mapper();
        for k in 0..3 {
            m.add(record(k)).unwrap();
            assert_eq!(seqs(m.release(&health)), [k as u64 + 1]);
        }
        assert!(!m.holding());
        assert_eq!(seqs(m.history_from(2)), [2, 3]);
        assert_eq!(
            toponet_proto::encode(&m.snapshot()),
            toponet_proto::encode(&m.released_snapshot())
        );
    }

    #[test]
    fn a_place_the_log_refuses_is_held_then_published_in_order() {
        let path = temp("held");
        let g = GrowthConfig::default();
        let health = Health::new(SERVICE, "test");
        let mut m = mapper();
        let log = log::GraphLog::open(&path, "r1", g).unwrap().0;
        m.graph_epoch = log.graph_epoch();
        m.log = Some(log);
        let faults = |m: &mut Mapper, f: log::Faults| m.log.as_mut().unwrap().inject(f);

        m.add(record(0)).unwrap();
        assert_eq!(seqs(m.release(&health)), [1]);
        let snapshot = toponet_proto::encode(&m.snapshot());
        assert_eq!(snapshot, toponet_proto::encode(&m.released_snapshot()));
        let on_disk = std::fs::read(&path).unwrap();

        // The disk fills up: each append takes part of its record, then fails.
        faults(
            &mut m,
            log::Faults {
                torn_write: Some(100),
                ..Default::default()
            },
        );
        for k in 1..=3 {
            m.add(record(k)).unwrap();
            assert!(m.release(&health).is_empty(), "place {k} went out unlogged");
        }
        assert!(
            m.release(&health).is_empty(),
            "a retry while it still fails"
        );
        assert_eq!(m.seq, 4, "growth goes on");
        assert!(m.holding());
        // Neither the history nor the snapshot shows a held place.
        assert_eq!(seqs(m.history_from(1)), [1]);
        assert!(m.history_from(2).is_empty());
        assert_eq!(toponet_proto::encode(&m.snapshot()), snapshot);
        assert_eq!(std::fs::read(&path).unwrap(), on_disk, "no torn bytes");
        assert_eq!(
            health.counter("graph_log_failures"),
            1,
            "one burst, one count"
        );

        // Room again: the next retry writes the held places and they go out
        // in order, numbered on from the last one published.
        faults(&mut m, log::Faults::default());
        assert_eq!(seqs(m.release(&health)), [2, 3, 4]);
        assert!(!m.holding());
        assert_eq!(health.counter("deltas_held"), 3);
        assert_eq!(seqs(m.history_from(1)), [1, 2, 3, 4]);
        assert_eq!(
            toponet_proto::encode(&m.snapshot()),
            toponet_proto::encode(&m.released_snapshot())
        );

        // A second burst (the sync fails), ended by the next place's append.
        faults(
            &mut m,
            log::Faults {
                failed_sync: true,
                ..Default::default()
            },
        );
        m.add(record(4)).unwrap();
        assert!(m.release(&health).is_empty());
        assert_eq!(health.counter("graph_log_failures"), 2);
        faults(&mut m, log::Faults::default());
        m.add(record(5)).unwrap();
        assert_eq!(seqs(m.release(&health)), [5, 6]);
        assert_eq!(health.counter("deltas_held"), 5);

        // What went out is what a restarted mapper replays from the log,
        // in the same graph.
        drop(m.log.take());
        let (reopened, records) = log::GraphLog::open(&path, "r1", g).unwrap();
        assert_eq!(records, (0..=5).map(record).collect::<Vec<_>>());
        assert_eq!(reopened.graph_epoch(), m.graph_epoch);
        let mut again = mapper();
        again.graph_epoch = reopened.graph_epoch();
        for r in &records {
            again.grow(r).unwrap();
        }
        again.released = again.seq;
        let wire = |ds: &[GraphDelta]| ds.iter().map(toponet_proto::encode).collect::<Vec<_>>();
        assert_eq!(wire(again.history_from(1)), wire(m.history_from(1)));
        assert_eq!(
            toponet_proto::encode(&again.snapshot()),
            toponet_proto::encode(&m.snapshot())
        );
    }

    #[test]
    fn a_poisoned_log_holds_every_later_place() {
        let path = temp("poisoned");
        let health = Health::new(SERVICE, "test");
        let mut m = mapper();
        m.log = Some(
            log::GraphLog::open(&path, "r1", GrowthConfig::default())
                .unwrap()
                .0,
        );
        m.add(record(0)).unwrap();
        assert_eq!(seqs(m.release(&health)), [1]);
        m.log.as_mut().unwrap().inject(log::Faults {
            torn_write: Some(40),
            failed_undo: true,
            ..Default::default()
        });
        m.add(record(1)).unwrap();
        assert!(m.release(&health).is_empty());
        m.log.as_mut().unwrap().inject(log::Faults::default());
        m.add(record(2)).unwrap();
        assert!(m.release(&health).is_empty(), "nothing after torn bytes");
        assert_eq!(seqs(m.history_from(1)), [1]);
        assert_eq!(health.counter("graph_log_failures"), 1);
        // A restart cuts the torn tail: the published place, nothing else.
        drop(m.log.take());
        let (_, records) = log::GraphLog::open(&path, "r1", GrowthConfig::default()).unwrap();
        assert_eq!(records, vec![record(0)]);
    }

    #[test]
    fn every_delta_and_snapshot_names_the_mappers_graph() {
        let health = Health::new(SERVICE, "test");
        let epochs: Vec<u64> = (0..3).map(|_| new_graph_epoch()).collect();
        assert!(epochs.iter().all(|&e| e != 0));
        assert!(
            epochs[0] != epochs[1] && epochs[1] != epochs[2] && epochs[0] != epochs[2],
            "{epochs:x?}"
        );
        let growth = || TopoGrowth::new(GrowthConfig::default()).unwrap();
        let (mut a, mut b) = (
            Mapper::new(growth(), epochs[0]),
            Mapper::new(growth(), epochs[1]),
        );
        for k in 0..3 {
            a.add(record(k)).unwrap();
            a.release(&health);
        }
        b.add(record(0)).unwrap();
        b.release(&health);
        assert!(a.history_from(1).iter().all(|d| d.graph_epoch == epochs[0]));
        assert_eq!(a.snapshot().graph_epoch, epochs[0]);
        // A new graph numbers deltas and ids from 1 again: only the epoch
        // tells its first delta from the old graph's.
        let (old, new) = (&a.history_from(1)[0], &b.history_from(1)[0]);
        assert_eq!((old.seq, &old.nodes), (new.seq, &new.nodes));
        assert_ne!(old.graph_epoch, new.graph_epoch);
        assert_eq!(b.snapshot().graph_epoch, epochs[1]);
        // An empty graph's snapshot names it too, and is valid on the wire.
        let empty = Mapper::new(growth(), epochs[2]).snapshot();
        let back = toponet_proto::decode::<GraphSnapshot>(&toponet_proto::encode(&empty)).unwrap();
        assert_eq!((back.seq, back.graph_epoch), (0, epochs[2]));
    }

    /// A ring the config accepts is one the wire accepts: the bounds of
    /// `ViewRing` (mapping) and of `PolarRequest` (proto) agree.
    #[test]
    fn view_ring_bounds_are_the_wire_bounds() {
        assert_eq!(ViewRing::MAX_COUNT, toponet_proto::MAX_VIEWS as usize);
        assert_eq!(ViewRing::MAX_RADIUS, toponet_proto::MAX_VIEW_RADIUS);
        let widest = ViewRing {
            count: ViewRing::MAX_COUNT,
            radius: ViewRing::MAX_RADIUS,
        };
        assert!(widest.validate().is_ok());
        let request =
            PolarRequest::new(0.0, 0.0, 2.0, 0.0).with_views(widest.count as u32, widest.radius);
        let bytes = toponet_proto::encode(&request);
        assert!(toponet_proto::decode::<PolarRequest>(&bytes).is_ok());
    }
}
