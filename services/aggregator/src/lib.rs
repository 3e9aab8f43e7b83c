//! The aggregator service: keeps N decompositions of a robot's growing
//! graph, sends the parts whose results are not cached to the live
//! template workers of each family, combines part results into exact
//! posteriors, MPE labels and the map likelihood, and publishes them as
//! JSON under `semantic/<robot>/...`, with a queryable answering
//! `semantic/<robot>/**` from the latest state.
//!
//! It follows one graph of the topo-mapper (`toponet_proto::mapper_to_services`,
//! "Which graph"). When the mapper begins a new one, everything of the old
//! graph goes (map state, cached parts, waiting likelihoods), every key it
//! published for it is deleted (`semantic/<robot>/...`: subscribers see a
//! delete, the queryable stops serving it), and the new graph is caught up
//! with as after a gap (`graph_restarts`).
//!
//! Deltas that ask for the mapper's snapshot (numbered ahead, or of another
//! graph) get it within a budget (`toponet_runtime::wire::SnapshotBudget`);
//! past it they are counted (`snapshot_deferred`) and one resync settles
//! them when the budget allows. The delta and likelihood subscriptions are
//! [`toponet_runtime::Inbox`]es, so an evaluation waiting on its workers
//! never holds up the session that brings their tokens and replies.
//!
//! # Layout
//!
//! - [`state`]: the map state, free of Zenoh: graph, decompositions,
//!   part cache by content, and the step to public semantics.
//! - [`dispatch`]: sharding part batches over live workers, with re-sends.
//! - [`Config`] and [`run`]: the service loop.

#![deny(missing_docs)]

pub mod dispatch;
pub mod state;

use std::collections::{BTreeMap, BTreeSet};
use std::future::Future;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use toponet_mapping::ClassSetup;
use toponet_model::decompose::DEFAULT_DECOMPOSITIONS;
use toponet_model::instantiate::Pooling;
use toponet_model::topo::TopoNet;
use toponet_proto::{
    Follow, GraphDelta, GraphSnapshot, Name, NodeKind, PlaceLikelihoods, Public, follow, keys,
};
use toponet_runtime::inbox::Bounds;
use toponet_runtime::watch::{MapperWatch, on_mapper};
use toponet_runtime::wire::{SnapshotBudget, read_binary};
use toponet_runtime::{Health, Inbox, RuntimeError, SessionConfig};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::Query;

use crate::dispatch::Dispatcher;
use crate::state::{MapState, Step};

/// The service's name in health keys.
pub const SERVICE: &str = "aggregator";

/// What the delta and likelihood subscriptions hold while the aggregator is
/// busy (an evaluation waiting on its workers, a catch-up): samples past
/// this are dropped, oldest first, and counted (`deltas_dropped`,
/// `likelihoods_dropped`); the gap repair and the likelihood repair make
/// them good ([`toponet_runtime::inbox`]).
pub const INBOX: Bounds = Bounds::new(4096, 256 << 20);

/// What the `semantic/<robot>/**` queryable holds while the aggregator is
/// busy; past it the oldest query is answered with nothing
/// (`queries_dropped`).
pub const QUERY_INBOX: Bounds = Bounds::new(1024, 16 << 20);

/// Most samples taken in one pass before the aggregator plans, publishes
/// and answers queries again: a steady stream of samples does not keep it
/// from the rest of its work.
pub const DRAIN_BATCH: usize = 256;

/// Settings of the aggregator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Robot name.
    pub robot: String,
    /// Zenoh session (used by the binary).
    pub session: SessionConfig,
    /// The trained TopoNet file (read for its templates and classes only).
    pub model: PathBuf,
    /// Number of decompositions N.
    pub decompositions: usize,
    /// Seed of the decompositions.
    pub seed: u64,
    /// Timeout (ms) of one part batch on one worker before re-sending it.
    pub batch_timeout_ms: u64,
    /// Most parts per shard sent to one worker.
    pub max_parts_per_shard: usize,
    /// Novelty threshold on the per-place log-likelihood ratio
    /// (`structure_per_place` of the novelty message), if any.
    pub novelty_threshold: Option<f64>,
    /// Multiplies every place's likelihoods before inference (the place-value
    /// scale `toponet eval` calibrates on held-out floors; 1 = as trained).
    pub place_value_scale: f64,
    /// Mixes the marginals over decompositions by `P(x | d)^T` (1 = exact).
    pub decomposition_temperature: f64,
    /// How the decompositions' marginals are combined under those weights
    /// (`"linear"`: their mixture, exact at temperature 1; `"log-linear"`:
    /// their weighted geometric mean).
    pub decomposition_pooling: Pooling,
    /// Rounds of context propagation between the parts with log-linear
    /// pooling (1: none; what `toponet eval` calibrated). Each round past
    /// the first sends every part to the workers once more.
    pub context_rounds: usize,
    /// Share of the previous round's context messages each round keeps.
    pub context_damping: f64,
    /// A place still without likelihoods this long (ms) after it joined
    /// the graph is asked of the place-worker's queryable, which serves
    /// every place it evaluated: its one published sample was lost (a
    /// link or the router down). 0: never.
    pub likelihood_repair_ms: u64,
    /// Health report period (ms).
    pub health_interval_ms: u64,
}

toponet_runtime::service_config!(Config);

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: "r1".into(),
            session: SessionConfig::default(),
            model: PathBuf::from("toponet.model"),
            decompositions: DEFAULT_DECOMPOSITIONS,
            seed: 0,
            batch_timeout_ms: 10_000,
            max_parts_per_shard: 4096,
            novelty_threshold: None,
            place_value_scale: 1.0,
            decomposition_temperature: 1.0,
            decomposition_pooling: Pooling::Linear,
            context_rounds: 1,
            context_damping: 0.5,
            likelihood_repair_ms: 2000,
            health_interval_ms: 1000,
        }
    }
}

/// The latest public values, by key, as JSON.
#[derive(Debug, Default)]
struct Published {
    values: BTreeMap<String, Vec<u8>>,
}

impl Published {
    /// Answers a `semantic/<robot>/**` query (counted as `queries`) with
    /// every value published under its key expression.
    async fn answer(&self, q: Query, health: &Health) {
        health.incr("queries");
        for (key, json) in &self.values {
            let hit = zenoh::key_expr::KeyExpr::try_from(key.as_str())
                .is_ok_and(|k| k.intersects(q.key_expr()));
            if hit {
                let _ = q
                    .reply(key.clone(), json.clone())
                    .encoding(Encoding::APPLICATION_JSON)
                    .await;
            }
        }
        // Dropping the query sends the final reply.
    }
}

/// Runs the aggregator on `session` until `shutdown` resolves.
pub async fn run(
    session: zenoh::Session,
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    let robot = toponet_runtime::config_name(config.robot.clone())?;
    let most = toponet_proto::aggregator_to_template_worker::MAX_PARTS;
    if !(1..=most).contains(&config.max_parts_per_shard) {
        return Err(RuntimeError::Config(format!(
            "max_parts_per_shard {} is outside 1..={most} (the most parts a worker accepts in one batch)",
            config.max_parts_per_shard
        )));
    }
    let model = TopoNet::load(&config.model).map_err(|e| {
        RuntimeError::Config(format!("TopoNet model {}: {e}", config.model.display()))
    })?;
    let setup = ClassSetup::from_count(model.num_classes())
        .map_err(|e| RuntimeError::Config(e.to_string()))?;
    let mut state = MapState::new(setup, model.templates(), config.decompositions, config.seed)
        .with_calibration(
            config.place_value_scale,
            config.decomposition_temperature,
            config.decomposition_pooling,
        )
        .and_then(|s| s.with_propagation(config.context_rounds, config.context_damping))
        .map_err(RuntimeError::Config)?;
    drop(model);
    let (health, health_task) =
        toponet_runtime::HealthTask::start(&session, &robot, SERVICE, config.health_interval_ms)?;
    let dispatcher = Dispatcher::start(
        session.clone(),
        health.clone(),
        Duration::from_millis(config.batch_timeout_ms),
        config.max_parts_per_shard,
    )
    .await?;
    let deltas = Inbox::subscribe(
        &session,
        &keys::graph_delta(&robot),
        INBOX,
        &health,
        "deltas_dropped",
    )
    .await?;
    let likelihoods = Inbox::subscribe(
        &session,
        &keys::likelihood_all(&robot),
        INBOX,
        &health,
        "likelihoods_dropped",
    )
    .await?;
    let queryable = Inbox::queryable(
        &session,
        &keys::semantic_all(&robot),
        QUERY_INBOX,
        &health,
        "queries_dropped",
    )
    .await?;
    let mut mapper = MapperWatch::start(&session, &robot).await?;
    // A restarted aggregator replays the mapper's history: the same deltas
    // in the same order give the same decompositions as an undisturbed run.
    if catch_up(&session, &robot, &mut state, &health).await {
        tracing::info!(%robot, seq = state.seq(), nodes = state.nodes().len(), "caught up with the mapper");
    }
    tracing::info!(%robot, "aggregator up");
    let mut published = Published::default();
    let mut last: BTreeMap<u64, toponet_proto::NodeSemantics> = BTreeMap::new();
    tokio::pin!(shutdown);
    let mut dirty = state.seq() > 0;
    let repair_after = Duration::from_millis(config.likelihood_repair_ms);
    let mut repair_tick = tokio::time::interval(repair_after.max(Duration::from_millis(1)));
    repair_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut owed = BTreeMap::new();
    let mut snapshots = SnapshotBudget::new(std::time::Instant::now());
    // The graph whose values are published.
    let mut shown = state.graph_epoch();
    'outer: loop {
        // Take one message (or wait, unless there is work already: a
        // catch-up at start, an evaluation to retry), then whatever else is
        // already queued.
        if !dirty {
            let resync_due = snapshots.resync_due();
            tokio::select! {
                m = mapper.changed() => on_mapper(m, &mut snapshots, &health),
                s = deltas.recv() => {
                    dirty |= on_delta(&session, &robot, &mut state, &health, &mut snapshots, s.payload()).await;
                }
                s = likelihoods.recv() => {
                    dirty |= on_likelihood(&mut state, &health, s.key_expr().as_str(), s.payload());
                }
                q = queryable.recv() => {
                    published.answer(q, &health).await;
                }
                _ = repair_tick.tick(), if !repair_after.is_zero() => {
                    dirty |= repair_likelihoods(&session, &robot, &mut state, &health, &mut owed, repair_after).await;
                }
                () = tokio::time::sleep_until(resync_due.unwrap_or_else(tokio::time::Instant::now)), if resync_due.is_some() => {
                    dirty |= resync(&session, &robot, &mut state, &health, &mut snapshots).await;
                }
                () = &mut shutdown => break,
            }
        }
        for _ in 0..DRAIN_BATCH {
            if let Some(s) = deltas.try_recv() {
                dirty |= on_delta(
                    &session,
                    &robot,
                    &mut state,
                    &health,
                    &mut snapshots,
                    s.payload(),
                )
                .await;
            } else if let Some(s) = likelihoods.try_recv() {
                dirty |= on_likelihood(&mut state, &health, s.key_expr().as_str(), s.payload());
            } else {
                break;
            }
        }
        if deltas.take_dropped() > 0 {
            // What the dropped deltas carried comes with a resync.
            snapshots.owe();
        }
        if snapshots
            .resync_due()
            .is_some_and(|t| t <= tokio::time::Instant::now())
        {
            dirty |= resync(&session, &robot, &mut state, &health, &mut snapshots).await;
        }
        if state.graph_epoch() != shown {
            // Another graph: nothing published of the old one stays.
            for key in std::mem::take(&mut published.values).into_keys() {
                if let Err(e) = session.delete(key.clone()).await {
                    tracing::warn!("delete {key} failed: {e}");
                }
            }
            last.clear();
            owed.clear();
            shown = state.graph_epoch();
        }
        if !dirty {
            continue;
        }
        dirty = false;
        let mut plan = match state.plan() {
            Ok(Some(p)) => p,
            Ok(None) => continue,
            Err(e) => {
                tracing::error!("planning failed: {e}");
                continue;
            }
        };
        // One round per pass (more with context propagation); no delta is
        // applied between the rounds of one update.
        let inference = loop {
            // Evaluate the uncached parts while still answering queries.
            let requests = plan.requests.clone();
            let evaluation = async {
                let mut out = Vec::with_capacity(requests.len());
                for r in &requests {
                    out.push(dispatcher.evaluate(r).await?);
                }
                Ok::<_, RuntimeError>(out)
            };
            tokio::pin!(evaluation);
            let results = loop {
                tokio::select! {
                    r = &mut evaluation => break r,
                    q = queryable.recv() => {
                        published.answer(q, &health).await;
                    }
                    () = &mut shutdown => break 'outer,
                }
            };
            let results = match results {
                Ok(r) => r,
                Err(e) => {
                    health.incr("evaluations_failed");
                    tracing::error!("evaluation failed: {e}; retrying in 1 s");
                    break Err(true);
                }
            };
            let asked: usize = plan.requests.iter().map(|r| r.len()).sum();
            health.add("parts_evaluated", asked as u64);
            match state.complete(plan, &results) {
                Ok(Step::Done(i)) => break Ok(i),
                Ok(Step::Next(next)) => plan = *next,
                Err(e) => {
                    health.incr("aggregations_failed");
                    tracing::error!("aggregation failed: {e}");
                    break Err(false);
                }
            }
        };
        // `Err(true)`: the workers failed, try again; `Err(false)`: the
        // results did not fit, wait for the next change.
        let inference = match inference {
            Ok(i) => i,
            Err(retry) => {
                if retry {
                    dirty = true;
                    let again = tokio::time::sleep(Duration::from_secs(1));
                    tokio::pin!(again);
                    loop {
                        tokio::select! {
                            () = &mut again => break,
                            q = queryable.recv() => {
                                published.answer(q, &health).await;
                            }
                            // The repair tick would otherwise never fire while
                            // updates keep failing.
                            _ = repair_tick.tick(), if !repair_after.is_zero() => {
                                repair_likelihoods(&session, &robot, &mut state, &health, &mut owed, repair_after).await;
                            }
                            () = &mut shutdown => break 'outer,
                        }
                    }
                }
                continue;
            }
        };
        health.incr("updates");
        let stats = state.cache_stats();
        health.add(
            "cache_hits",
            stats.hits.saturating_sub(health.counter("cache_hits")),
        );
        // Publish the nodes whose semantics changed, then novelty and graph,
        // each only if it passes its own validation (what every reader's
        // decoder checks): a message that does not is counted and skipped
        // (a node's stays due, so it goes out once it is whole).
        for n in state.semantics(&inference) {
            if last.get(&n.id) == Some(&n) {
                continue;
            }
            let key = match n.kind {
                NodeKind::Place => keys::semantic_place(&robot, n.id),
                _ => keys::semantic_placeholder(&robot, n.id),
            };
            let Some(json) = publishable(&health, &key, &n) else {
                continue;
            };
            let other = match n.kind {
                NodeKind::Place => keys::semantic_placeholder(&robot, n.id),
                _ => keys::semantic_place(&robot, n.id),
            };
            if published.values.remove(&other).is_some() {
                let _ = session.delete(other).await;
            }
            put(&session, &mut published, key, json).await;
            last.insert(n.id, n);
        }
        let novelty = state.novelty(&inference, config.novelty_threshold);
        let key = keys::semantic_novelty(&robot);
        if let Some(json) = publishable(&health, &key, &novelty) {
            put(&session, &mut published, key, json).await;
        }
        let key = keys::semantic_graph(&robot);
        if let Some(json) = publishable(&health, &key, &state.graph_view()) {
            put(&session, &mut published, key, json).await;
        }
    }
    health_task.stop().await;
    Ok(())
}

/// What deltas deferred by the snapshot budget (or dropped by the inbox)
/// wanted, once the budget allows: the mapper's snapshot says whether it
/// began a new graph (start over from it) or is ahead of the state (replay
/// the history, as after a gap; failing that, start again from the
/// snapshot); `true` if the state changed. The snapshot comes first, so a
/// mapper that is down costs one fetch's wait, and the resync is tried
/// again later.
async fn resync(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    snapshots: &mut SnapshotBudget,
) -> bool {
    if !snapshots.begin_resync(health) {
        return false;
    }
    let s = match toponet_runtime::wire::fetch_snapshot(session, robot).await {
        Ok(s) => s,
        Err(e) => {
            health.incr("snapshot_failed");
            tracing::warn!("resync: snapshot failed: {e}; trying again later");
            snapshots.resync_failed();
            return false;
        }
    };
    snapshots.resync_done();
    if follow(state.graph_epoch(), s.graph_epoch) == Follow::Other {
        return begin_new_graph(session, robot, state, health, s).await;
    }
    if s.seq <= state.seq() {
        return false;
    }
    let changed = catch_up(session, robot, state, health).await;
    if state.seq() >= s.seq {
        health.incr("delta_gaps");
        return true;
    }
    reset_to(session, robot, state, health, &s, true).await || changed
}

/// Starts again from the mapper's snapshot `s` of the graph followed, with
/// the likelihoods the place-worker serves (counted as a gap where `gap`);
/// `true` if the state changed, else the snapshot is counted as invalid.
async fn reset_to(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    s: &GraphSnapshot,
    gap: bool,
) -> bool {
    match state.reset(s) {
        Ok(()) => {
            if gap {
                health.incr("delta_gaps");
            }
            absorb_served_likelihoods(session, robot, state, health, None).await;
            true
        }
        Err(e) => {
            health.reject("snapshot_invalid", e);
            false
        }
    }
}

/// `message` as JSON if it passes its own validation, else `None`, counted
/// as `publish_invalid` and logged with the `key` it was for: the
/// aggregator never publishes what its readers' `decode_json` refuses (a
/// `null` where the aggregation gave a non-finite number, posteriors that
/// do not sum to 1).
fn publishable<M: Public>(health: &Health, key: &str, message: &M) -> Option<Vec<u8>> {
    match message.validate() {
        Ok(()) => Some(toponet_proto::encode_json(message)),
        Err(e) => {
            health.incr("publish_invalid");
            tracing::error!("not publishing {key}: {e}");
            None
        }
    }
}

async fn put(session: &zenoh::Session, published: &mut Published, key: String, json: Vec<u8>) {
    if let Err(e) = session
        .put(key.clone(), json.clone())
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
    {
        tracing::warn!("put {key} failed: {e}");
    }
    published.values.insert(key, json);
}

async fn on_delta(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    snapshots: &mut SnapshotBudget,
    payload: &zenoh::bytes::ZBytes,
) -> bool {
    let delta = match read_binary::<GraphDelta>(payload) {
        Ok(d) => d,
        Err(e) => {
            health.reject("delta_decode", e);
            return false;
        }
    };
    health.incr("deltas");
    match follow(state.graph_epoch(), delta.graph_epoch) {
        Follow::Same | Follow::First => {}
        Follow::Other => {
            if !snapshots.allow(health, &delta) {
                return false;
            }
            return on_other_graph(session, robot, state, health, &delta).await;
        }
    }
    if delta.seq <= state.seq() {
        health.incr("deltas_duplicate");
        return false;
    }
    if Some(delta.seq) == state.seq().checked_add(1) && delta.removed.is_empty() {
        // The next delta applies to the graph as it is, or it is not the
        // mapper's (whose next delta is still to come): a reset here would
        // only throw the decompositions away.
        return match state.apply_delta(&delta) {
            Ok(()) => true,
            Err(e) => {
                health.reject("delta_invalid", format!("delta {}: {e}", delta.seq));
                false
            }
        };
    }
    // A gap: replay the deltas missed, so the decompositions grow as they
    // would have; failing that, or for a removal, start again from a
    // snapshot, if the mapper's graph has this delta at all.
    let gap = delta.seq > state.seq().saturating_add(1);
    if snapshots.defers(health, &delta) {
        // The resync owed reads the snapshot and replays the history.
        return false;
    }
    if gap && delta.removed.is_empty() {
        let before = state.seq();
        catch_up(session, robot, state, health).await;
        if state.seq() >= delta.seq {
            health.incr("delta_gaps");
            return true;
        }
        if state.seq() > before {
            tracing::warn!(
                "history reached {} only, short of delta {}",
                state.seq(),
                delta.seq
            );
        }
    }
    if !snapshots.allow(health, &delta) {
        return false;
    }
    match toponet_runtime::wire::fetch_snapshot(session, robot).await {
        Ok(s) if follow(state.graph_epoch(), s.graph_epoch) == Follow::Other => {
            // The mapper began a new graph since this delta.
            begin_new_graph(session, robot, state, health, s).await
        }
        Ok(s) if s.seq < delta.seq => {
            health.reject(
                "delta_seq_ahead",
                format!(
                    "delta {} is ahead of the mapper's graph at {}",
                    delta.seq, s.seq
                ),
            );
            false
        }
        Ok(s) => reset_to(session, robot, state, health, &s, gap).await,
        Err(e) => {
            // The delta is dropped (the next one after a gap tries again).
            health.incr("snapshot_failed");
            tracing::warn!("delta {} dropped: snapshot failed: {e}", delta.seq);
            false
        }
    }
}

/// A delta of another graph than the one followed: the mapper's snapshot
/// says whether the mapper began a new graph (then start over from it) or
/// the delta is a late one of an old graph (dropped, counted as
/// `deltas_other_graph`, as it is when the snapshot fails); `true` if the
/// state changed.
async fn on_other_graph(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    delta: &GraphDelta,
) -> bool {
    let followed = state.graph_epoch();
    match toponet_runtime::wire::new_graph_of(session, robot, health, followed, delta).await {
        Some(s) => begin_new_graph(session, robot, state, health, s).await,
        None => false,
    }
}

/// The mapper began a new graph, whose snapshot is `s`: logged, counted
/// (`graph_restarts`), everything of the old graph dropped, and the new one
/// caught up with as after a gap: its history replayed from delta 1 (the
/// decompositions an undisturbed run grows), else the snapshot.
async fn begin_new_graph(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    s: GraphSnapshot,
) -> bool {
    tracing::warn!(
        "the topo-mapper began a new graph ({:016x}, at delta {}; was {:016x} at {}): \
         dropping the old graph's map and published values, starting over from the new one",
        s.graph_epoch,
        s.seq,
        state.graph_epoch(),
        state.seq()
    );
    health.incr("graph_restarts");
    state.begin_graph(s.graph_epoch);
    catch_up(session, robot, state, health).await;
    if state.seq() < s.seq {
        reset_to(session, robot, state, health, &s, false).await;
    }
    true
}

/// Applies the mapper's deltas after the last one applied, then every
/// place's likelihoods the place-worker serves; `true` if anything changed.
/// The history stops at a delta of another graph than the one followed
/// (the mapper began a new graph since: the next delta tells).
async fn catch_up(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
) -> bool {
    let history =
        match toponet_runtime::wire::fetch_history(session, robot, state.seq().saturating_add(1))
            .await
        {
            Ok(h) => h,
            Err(e) => {
                health.reject("history_invalid", e);
                return false;
            }
        };
    let mut applied = 0u64;
    for d in &history {
        if follow(state.graph_epoch(), d.graph_epoch) == Follow::Other {
            tracing::debug!(
                "history of graph {:016x}, not {:016x}: stopped",
                d.graph_epoch,
                state.graph_epoch()
            );
            break;
        }
        if let Err(e) = state.apply_delta(d) {
            health.reject("history_invalid", format!("delta {}: {e}", d.seq));
            break;
        }
        applied += 1;
    }
    health.add("history_replayed", applied);
    if applied == 0 {
        return false;
    }
    absorb_served_likelihoods(session, robot, state, health, None).await;
    true
}

/// Takes the likelihoods the place-worker serves (of the places in `only`,
/// or of every place), each checked and counted as a live sample is;
/// returns how many changed the state.
async fn absorb_served_likelihoods(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    only: Option<&BTreeSet<u64>>,
) -> u64 {
    let mut changed = 0;
    for s in toponet_runtime::wire::fetch_likelihood_samples(session, robot).await {
        let key = s.key_expr().as_str();
        let wanted =
            only.is_none_or(|o| keys::parse_likelihood(key).is_some_and(|p| o.contains(&p)));
        if wanted && on_likelihood(state, health, key, s.payload()) {
            changed += 1;
        }
    }
    changed
}

/// Asks the place-worker again for the likelihoods of the places that
/// have waited for them `after` or longer (`owed`: since when each place
/// without them has been seen waiting), and takes those of such places;
/// `true` if any arrived.
async fn repair_likelihoods(
    session: &zenoh::Session,
    robot: &Name,
    state: &mut MapState,
    health: &Health,
    owed: &mut BTreeMap<u64, std::time::Instant>,
    after: Duration,
) -> bool {
    let now = std::time::Instant::now();
    let waiting: BTreeSet<u64> = state
        .nodes()
        .iter()
        .filter(|n| n.kind == NodeKind::Place && n.likelihoods.is_none())
        .map(|n| n.id)
        .collect();
    owed.retain(|id, _| waiting.contains(id));
    for &id in &waiting {
        owed.entry(id).or_insert(now);
    }
    let overdue: BTreeSet<u64> = owed
        .iter()
        .filter(|&(_, since)| now.duration_since(*since) >= after)
        .map(|(&id, _)| id)
        .collect();
    if overdue.is_empty() {
        return false;
    }
    health.incr("likelihood_repairs");
    let repaired = absorb_served_likelihoods(session, robot, state, health, Some(&overdue)).await;
    if repaired > 0 {
        health.add("likelihoods_repaired", repaired);
        tracing::warn!(
            "likelihoods of {repaired} places missed by the subscription taken from the place-worker's queryable"
        );
    }
    repaired > 0
}

fn on_likelihood(
    state: &mut MapState,
    health: &Health,
    key: &str,
    payload: &zenoh::bytes::ZBytes,
) -> bool {
    let l = match read_binary::<PlaceLikelihoods>(payload) {
        Ok(l) => l,
        Err(e) => {
            health.reject("likelihood_decode", e);
            return false;
        }
    };
    // The key names the place.
    if keys::parse_likelihood(key) != Some(l.place) {
        health.reject(
            "likelihood_key",
            format!("likelihoods of place {} on {key}", l.place),
        );
        return false;
    }
    if l.graph_epoch != state.graph_epoch() {
        // Of an old graph (or before any is followed): another place with
        // the same id, if any.
        health.incr("likelihoods_other_graph");
        tracing::debug!(
            "dropped likelihoods of place {} of graph {:016x}, following {:016x}",
            l.place,
            l.graph_epoch,
            state.graph_epoch()
        );
        return false;
    }
    match state.set_likelihoods(l.place, l.log_likelihoods, l.stamp) {
        Ok(true) => {
            health.incr("likelihoods");
            true
        }
        Ok(false) => {
            // Not a place (yet): kept until a delta makes it one.
            health.incr("likelihoods_deferred");
            let evicted = state.take_evicted();
            if evicted > 0 {
                health.add("likelihoods_pending_evicted", evicted);
            }
            false
        }
        Err(e) => {
            health.reject("likelihood_invalid", e);
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use toponet_model::template_spn::evaluate_parts;
    use toponet_proto::{GraphView, NodeRecord, NodeSemantics, Novelty, decode_json, encode};
    use toponet_runtime::SessionConfig;

    use super::*;
    use crate::state::tests::tiny_model;

    /// A path of `places` places, each with a placeholder beside it.
    fn path(places: u64) -> GraphDelta {
        let mut nodes = Vec::new();
        let mut edges = Vec::new();
        for i in 0..places {
            let (p, ph) = (2 * i + 1, 2 * i + 2);
            let x = i as f64 * 0.8;
            nodes.push(NodeRecord::new(
                p,
                NodeKind::Place,
                x,
                0.0,
                1.0,
                Some(vec![2; 1176]),
            ));
            nodes.push(NodeRecord::new(
                ph,
                NodeKind::Placeholder,
                x,
                0.8,
                1.0,
                None,
            ));
            edges.push((p, ph));
            if i > 0 {
                edges.push((p - 2, p));
            }
        }
        GraphDelta::new(crate::state::tests::GRAPH, 1, 1.0, nodes, Vec::new(), edges)
    }

    /// What validates is published as its JSON, which its readers decode;
    /// what does not is withheld and counted.
    #[test]
    fn only_messages_that_validate_are_published() {
        let health = Health::new(SERVICE, "test");
        let good = Novelty::new(2.0, -12.0, -14.0, 3, None);
        let json = publishable(&health, "semantic/r1/novelty", &good).unwrap();
        assert_eq!(decode_json::<Novelty>(&json).unwrap(), good);
        assert_eq!(health.counter("publish_invalid"), 0);
        let bad = Novelty::new(2.0, f64::NEG_INFINITY, -14.0, 3, None);
        assert_eq!(publishable(&health, "semantic/r1/novelty", &bad), None);
        assert_eq!(health.counter("publish_invalid"), 1);
    }

    /// Part results whose values no template SPN gives (every part of
    /// probability 0, say, where the place values rule that out) are
    /// refused by `check_answers` before they reach the state; should such
    /// an aggregation still come about, the map it makes (log P(x) = -inf,
    /// posteriors all 0, that JSON writes as `null`s and zeros its readers
    /// refuse) is not published: each message is counted as
    /// `publish_invalid` instead. The graph, which does not depend on the
    /// results, still goes out.
    #[test]
    fn an_aggregation_of_impossible_results_is_not_published() {
        let setup = ClassSetup::Six;
        let model = tiny_model(6, 3);
        let mut state = MapState::new(setup, model.templates(), 4, 1);
        state.apply_delta(&path(4)).unwrap();
        for (i, id) in [1, 3, 5, 7].into_iter().enumerate() {
            let lv = (0..6).map(|k| -1.0 - ((k + i) % 6) as f64).collect();
            state.set_likelihoods(id, lv, 1.0).unwrap();
        }
        let plan = state.plan().unwrap().unwrap();
        let mut results = Vec::new();
        for (k, b) in plan.requests.iter().enumerate() {
            let real = evaluate_parts(model.spn(b.template).unwrap(), b).unwrap();
            let mut wire = toponet_proto::PartResults::new(
                k as u64,
                b.num_classes,
                b.template.size() as u32,
                real.log_value.clone(),
                real.log_clamped.clone(),
                real.mpe_log_value.clone(),
                real.mpe_assignment.clone(),
            );
            let asked = toponet_proto::PartBatch::new(
                k as u64,
                Name::new(b.template.name()).unwrap(),
                b.num_classes,
                b.template.size() as u32,
                b.log_values.clone(),
            );
            assert_eq!(wire.check_answers(&asked), Ok(()));
            wire.log_value.fill(f64::NEG_INFINITY);
            wire.log_clamped.fill(f64::NEG_INFINITY);
            wire.mpe_log_value.fill(f64::NEG_INFINITY);
            // Soft values a few nats apart: such results are impossible.
            assert!(matches!(
                wire.check_answers(&asked),
                Err(toponet_proto::ResultsError::Impossible { .. })
            ));
            results.push(toponet_model::template_spn::PartResults {
                log_value: wire.log_value,
                log_clamped: wire.log_clamped,
                mpe_log_value: wire.mpe_log_value,
                mpe_assignment: wire.mpe_assignment,
            });
        }
        let inference = state.complete(plan, &results).unwrap().done().unwrap();
        assert_eq!(inference.log_likelihood, f64::NEG_INFINITY);
        let health = Health::new(SERVICE, "test");
        let nodes = state.semantics(&inference);
        assert_eq!(nodes.len(), 8);
        for n in &nodes {
            assert_eq!(publishable::<NodeSemantics>(&health, "node", n), None);
        }
        let novelty = state.novelty(&inference, None);
        assert_eq!(publishable(&health, "novelty", &novelty), None);
        assert_eq!(health.counter("publish_invalid"), 9);
        let graph = publishable(&health, "graph", &state.graph_view()).unwrap();
        assert_eq!(decode_json::<GraphView>(&graph).unwrap().nodes.len(), 8);
        assert_eq!(health.counter("publish_invalid"), 9);
    }

    /// A delta after a gap that neither the history nor a snapshot can
    /// fill (no topo-mapper answers) is dropped, logged and counted as
    /// `snapshot_failed`, and the state does not move. A real Zenoh
    /// session (no endpoints) carries the queries, which nobody answers.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_delta_whose_snapshot_fails_is_counted() {
        let session = toponet_runtime::open_session(&SessionConfig::default())
            .await
            .unwrap();
        let robot = Name::new("r1").unwrap();
        let model = tiny_model(6, 3);
        let mut state = MapState::new(ClassSetup::Six, model.templates(), 4, 1);
        let health = Health::new(SERVICE, "test");
        let mut ahead = path(2);
        ahead.seq = 5;
        let payload = zenoh::bytes::ZBytes::from(encode(&ahead));
        let applied = tokio::time::timeout(
            Duration::from_secs(30),
            on_delta(
                &session,
                &robot,
                &mut state,
                &health,
                &mut SnapshotBudget::new(std::time::Instant::now()),
                &payload,
            ),
        )
        .await
        .unwrap();
        assert!(!applied);
        assert_eq!(state.seq(), 0);
        assert_eq!(health.counter("snapshot_failed"), 1);
        assert_eq!(health.counter("delta_gaps"), 0);
        session.close().await.unwrap();
    }
}
