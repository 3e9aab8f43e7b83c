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

use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use toponet_mapping::topo_growth::{GridPatch, GrownKind, GrowthConfig, TopoGrowth};
use toponet_mapping::{CellState, PoseGate, PoseGateConfig, PoseVerdict, ViewRing};
use toponet_proto::{
    GraphDelta, GraphSnapshot, NodeKind, NodeRecord, PolarReply, PolarRequest, PoseMessage, keys,
};
use toponet_runtime::wire::{read_binary, read_json, wait_for_queryable};
use toponet_runtime::{RuntimeError, SessionConfig};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;

/// The service's name in health keys.
pub const SERVICE: &str = "topo-mapper";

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
    /// graph lives in memory only and a restart begins a new one).
    pub graph_log: Option<PathBuf>,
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
        }
    }
}

/// Growth state and what has been published of it.
struct Mapper {
    growth: TopoGrowth,
    /// Per place: its polar grid and its extra views.
    seen: BTreeMap<u64, (Vec<u8>, Vec<Vec<u8>>)>,
    stamps: BTreeMap<u64, f64>,
    seq: u64,
    stamp: f64,
    /// Every delta published, `history[k]` numbered `k + 1`.
    history: Vec<GraphDelta>,
}

impl Mapper {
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
    /// refused it: then nothing changed).
    fn place(&mut self, r: &log::Record) -> Result<&GraphDelta, String> {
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
        self.stamp = r.stamp;
        let mut nodes = vec![self.record(d.place)];
        nodes.extend(d.placeholders.iter().map(|&id| self.record(id)));
        self.history.push(GraphDelta::new(
            self.seq,
            r.stamp,
            nodes,
            Vec::new(),
            d.edges,
        ));
        Ok(self.history.last().expect("just pushed"))
    }

    /// Deltas numbered `from` and later.
    fn history_from(&self, from: u64) -> &[GraphDelta] {
        let k = (from.max(1) - 1).min(self.history.len() as u64) as usize;
        &self.history[k..]
    }

    fn snapshot(&self) -> GraphSnapshot {
        let nodes = self
            .growth
            .nodes()
            .keys()
            .map(|&id| self.record(id))
            .collect();
        let edges = self.growth.edges().iter().copied().collect();
        GraphSnapshot::new(self.seq, self.stamp, nodes, edges)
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
    let mut mapper = Mapper {
        growth,
        seen: BTreeMap::new(),
        stamps: BTreeMap::new(),
        seq: 0,
        stamp: 0.0,
        history: Vec::new(),
    };
    let mut graph_log = match &config.graph_log {
        None => None,
        Some(path) => {
            let (log, records) = log::GraphLog::open(path, robot.as_str(), config.growth)
                .map_err(|e| RuntimeError::Config(e.to_string()))?;
            for (k, r) in records.iter().enumerate() {
                mapper.place(r).map_err(|e| {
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
                    "graph restored from its log"
                );
            }
            Some(log)
        }
    };
    let (health, health_task) =
        toponet_runtime::HealthTask::start(&session, &robot, SERVICE, config.health_interval_ms)?;
    let poses = session
        .declare_subscriber(keys::robot_pose(&robot))
        .await
        .map_err(RuntimeError::zenoh)?;
    let snapshot_key = keys::graph_snapshot(&robot);
    let snapshots = session
        .declare_queryable(snapshot_key.clone())
        .await
        .map_err(RuntimeError::zenoh)?;
    let history_key = keys::graph_history(&robot);
    let histories = session
        .declare_queryable(history_key.clone())
        .await
        .map_err(RuntimeError::zenoh)?;
    let deltas = session
        .declare_publisher(keys::graph_delta(&robot))
        .encoding(Encoding::APPLICATION_OCTET_STREAM)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(RuntimeError::zenoh)?;
    let polar_key = keys::polar(&robot);
    let mut gate = PoseGate::new(config.pose_gate);
    tokio::pin!(shutdown);
    tracing::info!(%robot, "topo-mapper up; waiting for the scan-integrator");
    tokio::select! {
        r = wait_for_queryable(&session, &polar_key, std::future::pending()) => { r?; }
        () = &mut shutdown => return Ok(()),
    }
    loop {
        tokio::select! {
            s = poses.recv_async() => {
                let Ok(s) = s else { break };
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
                let request = PolarRequest::new(pose.x, pose.y, config.patch_half_extent, pose.stamp)
                    .with_views(config.place_views.count as u32, config.place_views.radius);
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
                match mapper.place(&record) {
                    Ok(delta) => {
                        health.incr("places");
                        health.add("placeholders", delta.nodes.len() as u64 - 1);
                        let bytes = toponet_proto::encode(delta);
                        // On disk before anyone hears of it.
                        if let Some(log) = &mut graph_log
                            && let Err(e) = log.append(&record)
                        {
                            tracing::error!("{e}: place {} will not survive a restart", mapper.seq);
                            health.incr("graph_log_failures");
                        }
                        if let Err(e) = deltas.put(bytes).await {
                            tracing::warn!("delta put failed: {e}");
                        }
                    }
                    Err(e) => {
                        health.incr("places_refused");
                        tracing::debug!("lattice point {p:?} refused: {e}");
                    }
                }
            }
            q = snapshots.recv_async() => {
                let Ok(q) = q else { break };
                health.incr("snapshot_queries");
                let bytes = toponet_proto::encode(&mapper.snapshot());
                if let Err(e) = q
                    .reply(snapshot_key.clone(), bytes)
                    .encoding(Encoding::APPLICATION_OCTET_STREAM)
                    .await
                {
                    tracing::warn!("snapshot reply failed: {e}");
                }
            }
            q = histories.recv_async() => {
                let Ok(q) = q else { break };
                health.incr("history_queries");
                let from = match history_start(q.parameters().as_str()) {
                    Ok(f) => f,
                    Err(e) => {
                        health.reject("history_query", &e);
                        let _ = q.reply_err(e).await;
                        continue;
                    }
                };
                for d in mapper.history_from(from) {
                    if let Err(e) = q
                        .reply(history_key.clone(), toponet_proto::encode(d))
                        .encoding(Encoding::APPLICATION_OCTET_STREAM)
                        .await
                    {
                        tracing::warn!("history reply failed: {e}");
                        break;
                    }
                }
            }
            () = &mut shutdown => break,
        }
    }
    health_task.stop().await;
    Ok(())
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
                Ok(r) if (r.x, r.y) == (request.x, request.y) => return Ok(r),
                Ok(r) => {
                    last = format!(
                        "a reply for ({}, {}), asked ({}, {})",
                        r.x, r.y, request.x, request.y
                    )
                }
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
