//! The place-worker service: evaluates the local place model on each new
//! place's polar grid and publishes its per-class log-likelihoods on
//! `toponet/<robot>/likelihood/<place>` (the "local only" answer, and the
//! place values of the TopoNet). A queryable on `toponet/<robot>/likelihood/*`
//! serves every value computed, for late joiners.
//!
//! It follows the topo-mapper's deltas; on a gap in their numbering it
//! reads a snapshot and evaluates whatever places it has not seen. A delta
//! that cannot be the mapper's next one is counted and dropped without
//! moving the numbering on, so the real one is still taken when it comes:
//! one whose edges name nodes the graph does not have, or one numbered
//! ahead of the mapper's own graph (its snapshot says so).
//!
//! Every likelihood names the graph its place belongs to (`graph_epoch`).
//! A delta of another graph than the one followed makes the worker ask the
//! mapper's snapshot: of another graph too, the mapper began a new one
//! (logged, counted as `graph_restarts`): every value of the old graph is
//! dropped, no longer served, and the new graph's places are evaluated;
//! of the graph followed, the delta was a late one of an old graph, and is
//! dropped (`deltas_other_graph`), as it is when the snapshot fails
//! (`toponet_proto::mapper_to_services`, "Which graph").
//!
//! Those snapshots are fetched within a budget
//! (`toponet_runtime::wire::SnapshotBudget`: four at once, then one a
//! second), since a 20-byte delta from anyone on the key can ask for one;
//! a delta past it is counted (`snapshot_deferred`) and one resync, once the
//! budget allows, evaluates whatever the mapper's snapshot then holds.
//!
//! # Layout
//!
//! - [`Config`]: what a deployment sets (TOML or flags).
//! - [`run`]: the service loop.

#![deny(missing_docs)]

use std::collections::{BTreeMap, BTreeSet};
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use toponet_mapping::PolarGrid;
use toponet_model::PlaceModel;
use toponet_proto::{
    Follow, GraphDelta, GraphSnapshot, NodeKind, NodeRecord, PlaceLikelihoods, follow, keys,
};
use toponet_runtime::inbox::Bounds;
use toponet_runtime::watch::{MapperWatch, on_mapper};
use toponet_runtime::wire::{SnapshotBudget, read_binary};
use toponet_runtime::{Inbox, RuntimeError, SessionConfig};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

/// The service's name in health keys.
pub const SERVICE: &str = "place-worker";

/// Settings of the place-worker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Robot name.
    pub robot: String,
    /// Zenoh session (used by the binary).
    pub session: SessionConfig,
    /// The trained place model file (`toponet place train`).
    pub model: PathBuf,
    /// Health report period (ms).
    pub health_interval_ms: u64,
}

toponet_runtime::service_config!(Config);

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: "r1".into(),
            session: SessionConfig::default(),
            model: PathBuf::from("place.model"),
            health_interval_ms: 1000,
        }
    }
}

/// Runs the place-worker on `session` until `shutdown` resolves.
pub async fn run(
    session: zenoh::Session,
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    let robot = toponet_runtime::config_name(config.robot.clone())?;
    let model = PlaceModel::load(&config.model).map_err(|e| {
        RuntimeError::Config(format!("place model {}: {e}", config.model.display()))
    })?;
    let model = Arc::new(model);
    let (health, health_task) =
        toponet_runtime::HealthTask::start(&session, &robot, SERVICE, config.health_interval_ms)?;
    // Held while the worker evaluates or fetches; see `toponet_runtime::inbox`.
    let deltas = Inbox::subscribe(
        &session,
        &keys::graph_delta(&robot),
        Bounds::new(4096, 256 << 20),
        &health,
        "deltas_dropped",
    )
    .await?;
    let served = Inbox::queryable(
        &session,
        &keys::likelihood_all(&robot),
        Bounds::new(1024, 16 << 20),
        &health,
        "likelihood_queries_dropped",
    )
    .await?;
    tracing::info!(%robot, classes = model.setup().num_classes(), "place-worker up");
    let mut done = Done::new();
    // The graph followed (its epoch, 0 before any), how far, and every
    // node of it so far, which a delta's edges must attach to.
    let mut graph = Followed::default();
    // Watched before the first fetch, so a mapper that comes up after it
    // is not missed.
    let mut mapper = MapperWatch::start(&session, &robot).await?;
    // A restarted worker evaluates the places the graph already has (a
    // fresh one finds no mapper or an empty graph: nothing to do).
    let start = toponet_runtime::wire::fetch_snapshot(&session, &robot).await;
    if let Err(e) = &start {
        tracing::info!(%robot, "no graph to catch up with at start ({e}); following the deltas");
    }
    if let Ok(s) = start
        && s.seq > 0
    {
        tracing::info!(%robot, seq = s.seq, nodes = s.nodes.len(), "catching up with the mapper's graph");
        graph.start(&s, &mut done);
        evaluate(
            &session,
            &robot,
            &model,
            &health,
            &mut done,
            s.nodes,
            graph.epoch,
            s.seq,
        )
        .await;
    }
    tokio::pin!(shutdown);
    // Snapshots fetched on a delta's word (`SnapshotBudget`).
    let mut snapshots = SnapshotBudget::new(std::time::Instant::now());
    loop {
        if deltas.take_dropped() > 0 {
            // What the dropped deltas carried comes with a resync.
            snapshots.owe();
        }
        let resync_due = snapshots.resync_due();
        tokio::select! {
            m = mapper.changed() => on_mapper(m, &mut snapshots, &health),
            () = tokio::time::sleep_until(resync_due.unwrap_or_else(tokio::time::Instant::now)), if resync_due.is_some() => {
                if !snapshots.begin_resync(&health) {
                    continue;
                }
                // What the deferred deltas wanted: the snapshot says it.
                let snapshot = toponet_runtime::wire::fetch_snapshot(&session, &robot).await;
                if snapshot.is_ok() {
                    snapshots.resync_done();
                }
                match snapshot {
                    Ok(s) if follow(graph.epoch, s.graph_epoch) != Follow::Same => {
                        graph.restart(&s, &health, &mut done);
                        evaluate(&session, &robot, &model, &health, &mut done, s.nodes, graph.epoch, s.seq).await;
                    }
                    Ok(s) if s.seq > graph.seq => {
                        health.incr("delta_gaps");
                        graph.seq = s.seq;
                        graph.known.extend(s.nodes.iter().map(|n| n.id));
                        evaluate(&session, &robot, &model, &health, &mut done, s.nodes, graph.epoch, s.seq).await;
                    }
                    Ok(_) => {}
                    Err(e) => {
                        health.incr("snapshot_failed");
                        tracing::warn!("resync: snapshot failed: {e}; trying again later");
                        snapshots.resync_failed();
                    }
                }
            }
            s = deltas.recv() => {
                let delta = match read_binary::<GraphDelta>(s.payload()) {
                    Ok(d) => d,
                    Err(e) => {
                        health.reject("delta_decode", e);
                        continue;
                    }
                };
                match follow(graph.epoch, delta.graph_epoch) {
                    Follow::Same => {}
                    Follow::First => graph.epoch = delta.graph_epoch,
                    Follow::Other => {
                        // A new graph, or a late delta of an old one: the
                        // mapper's snapshot says which.
                        if !snapshots.allow(&health, &delta) {
                            continue;
                        }
                        if let Some(s) = toponet_runtime::wire::new_graph_of(&session, &robot, &health, graph.epoch, &delta).await {
                            graph.restart(&s, &health, &mut done);
                            evaluate(&session, &robot, &model, &health, &mut done, s.nodes, graph.epoch, s.seq).await;
                        }
                        continue;
                    }
                }
                let (seq, known) = (graph.seq, &graph.known);
                // The nodes to evaluate, as of which delta, and whether the
                // worker has then seen the graph up to that delta.
                let (nodes, at, caught_up) = if Some(delta.seq) == seq.checked_add(1) {
                    if let Some((a, b)) = delta.missing_endpoint(|id| known.contains(&id)) {
                        // Not the mapper's next delta, which is still to come.
                        health.reject(
                            "delta_invalid",
                            format!(
                                "delta {}: edge ({a}, {b}) names a node the graph does not have",
                                delta.seq
                            ),
                        );
                        continue;
                    }
                    (delta.nodes, delta.seq, true)
                } else if delta.seq <= seq {
                    health.incr("deltas_duplicate");
                    continue;
                } else if !snapshots.allow(&health, &delta) {
                    // The resync owed evaluates what it brings.
                    continue;
                } else {
                    match toponet_runtime::wire::fetch_snapshot(&session, &robot).await {
                        Ok(s) if follow(graph.epoch, s.graph_epoch) == Follow::Other => {
                            // The mapper began a new graph since this delta.
                            graph.restart(&s, &health, &mut done);
                            (s.nodes, s.seq, true)
                        }
                        Ok(s) if s.seq < delta.seq => {
                            health.reject(
                                "delta_seq_ahead",
                                format!(
                                    "delta {} is ahead of the mapper's graph at {}",
                                    delta.seq, s.seq
                                ),
                            );
                            if s.seq <= seq {
                                continue;
                            }
                            health.incr("delta_gaps");
                            (s.nodes, s.seq, true)
                        }
                        Ok(s) => {
                            health.incr("delta_gaps");
                            (s.nodes, s.seq, true)
                        }
                        Err(e) => {
                            // Evaluate what the delta brings, but stay at
                            // `seq`: the places of the missed deltas are still
                            // owed, so the next delta asks for a snapshot again.
                            health.incr("delta_gaps");
                            tracing::warn!("snapshot after a gap failed: {e}; evaluating the delta alone");
                            (delta.nodes, delta.seq, false)
                        }
                    }
                };
                if caught_up {
                    graph.seq = at;
                }
                graph.known.extend(nodes.iter().map(|n| n.id));
                evaluate(&session, &robot, &model, &health, &mut done, nodes, graph.epoch, at).await;
            }
            q = served.recv() => {
                health.incr("likelihood_queries");
                for (id, (_, msg)) in &done {
                    let key = keys::likelihood(&robot, *id);
                    let ok = zenoh::key_expr::KeyExpr::try_from(key.as_str())
                        .is_ok_and(|k| k.intersects(q.key_expr()));
                    if ok {
                        let _ = q
                            .reply(key, toponet_proto::encode(msg))
                            .encoding(Encoding::APPLICATION_OCTET_STREAM)
                            .await;
                    }
                }
            }
            () = &mut shutdown => break,
        }
    }
    health_task.stop().await;
    Ok(())
}

/// Per place: the grids evaluated (its own, then its views) and the
/// message published.
type Done = BTreeMap<u64, (Vec<Vec<u8>>, PlaceLikelihoods)>;

/// The mapper's graph as the worker follows it.
#[derive(Debug, Default)]
struct Followed {
    /// Its epoch (0: none followed yet).
    epoch: u64,
    /// The last delta it has seen the graph up to.
    seq: u64,
    /// Every node of it so far.
    known: BTreeSet<u64>,
}

impl Followed {
    /// Follows the graph of snapshot `s` from scratch: nothing of another
    /// graph is kept (its places' values are neither reused nor served).
    fn start(&mut self, s: &GraphSnapshot, done: &mut Done) {
        if self.epoch != s.graph_epoch {
            done.clear();
        }
        *self = Followed {
            epoch: s.graph_epoch,
            seq: s.seq,
            known: s.nodes.iter().map(|n| n.id).collect(),
        };
    }

    /// [`Followed::start`] when the mapper began a new graph: logged and
    /// counted (`graph_restarts`), unless nothing of the old one was taken
    /// (its epoch came with a delta that led to this snapshot).
    fn restart(&mut self, s: &GraphSnapshot, health: &toponet_runtime::Health, done: &mut Done) {
        if self.seq == 0 && done.is_empty() {
            self.start(s, done);
            return;
        }
        tracing::warn!(
            "the topo-mapper began a new graph ({:016x}, at delta {}; was {:016x} at {}): \
             dropping the old graph's {} place values and evaluating the new one's places",
            s.graph_epoch,
            s.seq,
            self.epoch,
            self.seq,
            done.len()
        );
        health.incr("graph_restarts");
        self.start(s, done);
    }
}

/// A place's grids as the wire carries them: its own, then its views.
fn grids_of(n: &NodeRecord) -> impl Iterator<Item = &Vec<u8>> {
    n.polar.iter().chain(&n.views)
}

/// Evaluates the places among `nodes` whose grids are new and publishes
/// their likelihoods (the mean over each place's grids), as of delta `seq`
/// of graph `graph_epoch`.
#[allow(clippy::too_many_arguments)]
async fn evaluate(
    session: &zenoh::Session,
    robot: &toponet_proto::Name,
    model: &Arc<PlaceModel>,
    health: &toponet_runtime::Health,
    done: &mut Done,
    nodes: Vec<NodeRecord>,
    graph_epoch: u64,
    seq: u64,
) {
    let todo: Vec<NodeRecord> = nodes
        .into_iter()
        .filter(|n| n.kind == NodeKind::Place)
        .filter(|n| {
            done.get(&n.id)
                .is_none_or(|(d, _)| !d.iter().eq(grids_of(n)))
        })
        .collect();
    if todo.is_empty() {
        return;
    }
    let m = Arc::clone(model);
    let grids: Option<Vec<Vec<PolarGrid>>> = todo
        .iter()
        .map(|n| {
            grids_of(n)
                .map(|c| PolarGrid::from_u8_slice(c))
                .collect::<Option<Vec<_>>>()
                .filter(|v| !v.is_empty())
        })
        .collect();
    let Some(grids) = grids else {
        health.reject("polar_grid", "a place's grid has the wrong size");
        return;
    };
    let values = tokio::task::spawn_blocking(move || {
        let refs: Vec<Vec<&PolarGrid>> = grids.iter().map(|v| v.iter().collect()).collect();
        m.log_likelihoods_of_views(&refs)
    })
    .await;
    let values = match values {
        Ok(Ok(v)) => v,
        Ok(Err(e)) => {
            health.reject("place_model", e);
            return;
        }
        Err(e) => {
            health.reject("place_model_panic", e);
            return;
        }
    };
    for (n, lv) in todo.into_iter().zip(values) {
        let msg = PlaceLikelihoods::new(n.id, graph_epoch, seq, n.stamp, lv);
        let key = keys::likelihood(robot, n.id);
        if let Err(e) = session
            .put(key, toponet_proto::encode(&msg))
            .encoding(Encoding::APPLICATION_OCTET_STREAM)
            .congestion_control(CongestionControl::Block)
            .await
        {
            tracing::warn!("likelihood put failed: {e}");
        }
        health.incr("places_evaluated");
        let grids = grids_of(&n).cloned().collect();
        done.insert(n.id, (grids, msg));
    }
}
