//! A topo-mapper that begins a new graph. Without a graph log (the default
//! of `deploy/run-local.sh`, the demo, `toponet load`) a restarted mapper
//! numbers its deltas and node ids from 1 again, so only the graph's epoch
//! tells the new graph's delta 1 and node 1 from the old ones. Here the
//! real mapper is restarted mid-route while every other service runs on:
//! the aggregator must then answer `semantic/<robot>/**` with the new
//! graph's nodes only (the old ones deleted, not only unserved), with the
//! new graph's likelihoods, equal to the offline model on the new graph;
//! the place-worker must serve the new graph's values only; both count the
//! restart once; and the old graph's deltas and likelihoods, sent again
//! late, are dropped and counted. The consumers learn of the new graph
//! from the mapper's liveliness token, before any delta of it: while the
//! robot stands still after the restart, the published map is already the
//! new, empty graph's.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use toponet_e2e::{Collector, Replayer, Route, close, offline};
use toponet_e2e::{health_count, put, start_test_pipeline};
use toponet_mapping::{LaserConfig, LaserSimulator};
use toponet_proto::{
    GraphSnapshot, GraphView, Name, NodeKind, NodeSemantics, decode_json, encode, keys,
};
use toponet_runtime::wire::{fetch_history, fetch_likelihoods, fetch_snapshot};
use zenoh::query::ConsolidationMode;

const DECOMPOSITIONS: usize = 4;
/// Places of the floor-4 route visited before the mapper restarts, and after.
const PLACES_BEFORE: usize = 8;
const PLACES_AFTER: usize = 3;
/// Give-up limit of every wait (not a measurement).
const GIVE_UP: Duration = Duration::from_secs(90);

/// What the aggregator's queryable answers under `semantic/<robot>/**`:
/// node values by id (with the kind their key names), and the graph.
async fn answers(
    hub: &zenoh::Session,
    robot: &Name,
) -> (BTreeMap<u64, (NodeKind, NodeSemantics)>, Option<GraphView>) {
    let replies = hub
        .get(keys::semantic_all(robot))
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(5))
        .await
        .expect("get");
    let (mut nodes, mut graph) = (BTreeMap::new(), None);
    while let Ok(r) = replies.recv_async().await {
        let Ok(s) = r.into_result() else { continue };
        let key = s.key_expr().as_str().to_string();
        let bytes = s.payload().to_bytes();
        let Some((kind, _)) = keys::parse_semantic_node(&key) else {
            if key.ends_with("/graph") {
                graph = decode_json::<GraphView>(&bytes).ok();
            }
            continue;
        };
        let n = decode_json::<NodeSemantics>(&bytes).expect("a node's semantics");
        nodes.insert(n.id, (kind, n));
    }
    (nodes, graph)
}

/// Why the published map is not (yet) exactly graph `b` of the mapper, or
/// `None` if it is: the queryable's node values, its graph, the
/// subscriber's view and the place-worker's values, checked against `b`
/// and the offline model on `b`'s deltas and likelihoods.
async fn not_yet_b(
    hub: &zenoh::Session,
    robot: &Name,
    topo: &toponet_model::topo::TopoNet,
    collector: &Collector,
    b: &GraphSnapshot,
) -> Option<String> {
    let want: BTreeSet<u64> = b.nodes.iter().map(|n| n.id).collect();
    let (got, graph) = answers(hub, robot).await;
    let ids: BTreeSet<u64> = got.keys().copied().collect();
    if ids != want {
        return Some(format!(
            "the aggregator answers nodes {ids:?}, graph B has {want:?}"
        ));
    }
    for n in &b.nodes {
        let (kind, s) = &got[&n.id];
        if (*kind, s.kind, s.x, s.y) != (n.kind, n.kind, n.x, n.y) {
            return Some(format!("node {}: answered {s:?}, graph B has {n:?}", n.id));
        }
        if n.kind == NodeKind::Place && s.local.is_none() {
            return Some(format!("place {} has no likelihoods yet", n.id));
        }
    }
    let graph_ids: Option<BTreeSet<u64>> = graph.map(|g| g.nodes.iter().map(|n| n.id).collect());
    if graph_ids.as_ref() != Some(&want) {
        return Some(format!("semantic/<r>/graph has {graph_ids:?}"));
    }
    let seen: BTreeSet<u64> = collector.snapshot().nodes.keys().copied().collect();
    if seen != want {
        return Some(format!("a subscriber holds nodes {seen:?}"));
    }
    let likelihoods = fetch_likelihoods(hub, robot).await;
    let served: BTreeSet<u64> = likelihoods.iter().map(|l| l.place).collect();
    let places: BTreeSet<u64> = b
        .nodes
        .iter()
        .filter(|n| n.kind == NodeKind::Place)
        .map(|n| n.id)
        .collect();
    if served != places || likelihoods.iter().any(|l| l.graph_epoch != b.graph_epoch) {
        return Some(format!(
            "the place-worker serves places {served:?} of graphs {:x?}",
            likelihoods
                .iter()
                .map(|l| l.graph_epoch)
                .collect::<BTreeSet<_>>()
        ));
    }
    let deltas = match fetch_history(hub, robot, 1).await {
        Ok(d) if d.len() as u64 >= b.seq => d[..b.seq as usize].to_vec(),
        other => return Some(format!("history: {other:?}")),
    };
    let expected = offline(topo, &deltas, &likelihoods, DECOMPOSITIONS);
    expected
        .iter()
        .find(|e| !close(&got[&e.id].1, e))
        .map(|e| format!("node {} differs from the offline model on graph B", e.id))
}

#[tokio::test(flavor = "multi_thread")]
async fn a_new_graph_of_the_mapper_replaces_the_old_one_everywhere() {
    toponet_runtime::cli::init_tracing_or("warn");
    let (dir, topo, mut pipeline) = start_test_pipeline("graph-restart", DECOMPOSITIONS)
        .await
        .unwrap();
    let (hub, robot) = (pipeline.hub.clone(), pipeline.robot.clone());
    let (collector, _sub) = Collector::start(&hub, &robot).await.unwrap();
    let route = Route::first_of_floor(4).unwrap();
    let (mid, end) = (
        route.visit(PLACES_BEFORE),
        route.visit(PLACES_BEFORE + PLACES_AFTER),
    );
    let mut laser = LaserSimulator::new(LaserConfig::default()).unwrap();
    let mut replayer = Replayer::new(&hub, &robot).await.unwrap();

    // 1. Graph A: the first stretch, settled.
    for i in 0..mid {
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let (a, _) = pipeline
        .settle(&collector, Duration::from_millis(500), GIVE_UP)
        .await
        .unwrap();
    let a_deltas = fetch_history(&hub, &robot, 1).await.unwrap();
    let a_likelihoods = fetch_likelihoods(&hub, &robot).await;
    assert!(!a_likelihoods.is_empty());
    for svc in ["place-worker", "aggregator"] {
        assert_eq!(
            health_count(&hub, &robot, svc, "graph_restarts").await,
            0,
            "{svc}"
        );
    }

    // 2. The mapper restarts without a graph log: graph B, numbered from 1,
    // while the robot drives on.
    pipeline.kill("topo-mapper").await.unwrap();
    pipeline.start_service("topo-mapper").await.unwrap();
    let restarted = Instant::now();
    // The robot stands still: no delta comes, and the consumers still
    // move to graph B (empty) when they see the mapper come back.
    let give_up = Instant::now() + GIVE_UP;
    loop {
        let (got, graph) = answers(&hub, &robot).await;
        let served = fetch_likelihoods(&hub, &robot).await;
        let restarts = (
            health_count(&hub, &robot, "place-worker", "graph_restarts").await,
            health_count(&hub, &robot, "aggregator", "graph_restarts").await,
        );
        let empty = graph.is_none_or(|g| g.nodes.is_empty());
        if got.is_empty() && empty && served.is_empty() && restarts == (1, 1) {
            eprintln!(
                "consumers on the restarted mapper's new graph {:.0} ms after its start, no delta sent",
                restarted.elapsed().as_secs_f64() * 1e3
            );
            break;
        }
        assert!(
            Instant::now() < give_up,
            "with no delta of graph B, the consumers still show graph A: {} nodes answered, \
             {} likelihoods served, graph restarts (place-worker, aggregator) {restarts:?}",
            got.len(),
            served.len()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    for svc in ["place-worker", "aggregator"] {
        assert!(
            health_count(&hub, &robot, svc, "mapper_up").await >= 1,
            "{svc}"
        );
    }
    for i in mid..end {
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let give_up = Instant::now() + GIVE_UP;
    let b = loop {
        let b = fetch_snapshot(&hub, &robot).await;
        let why = match &b {
            Ok(b) if b.graph_epoch == a.graph_epoch => "the mapper still has graph A".to_string(),
            Ok(b) if b.nodes.is_empty() => "graph B is empty".to_string(),
            Ok(b) => match not_yet_b(&hub, &robot, &topo, &collector, b).await {
                None => break b.clone(),
                Some(why) => why,
            },
            Err(e) => format!("snapshot: {e}"),
        };
        assert!(
            Instant::now() < give_up,
            "the published map is not graph B's: {why}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    // The test means something: B reuses A's ids and numbers, and A had
    // nodes B does not have.
    let ids = |g: &GraphSnapshot| g.nodes.iter().map(|n| n.id).collect::<BTreeSet<u64>>();
    assert!(
        ids(&b).is_subset(&ids(&a)),
        "{:?} vs {:?}",
        ids(&b),
        ids(&a)
    );
    assert!(ids(&b).len() < ids(&a).len());
    assert!(b.seq <= a.seq, "B is numbered from 1 again");
    assert_ne!(b.graph_epoch, a.graph_epoch);
    for svc in ["place-worker", "aggregator"] {
        assert_eq!(
            health_count(&hub, &robot, svc, "graph_restarts").await,
            1,
            "{svc}: one new graph, counted once"
        );
    }

    // 3. A's deltas and likelihoods again, late: dropped and counted, and
    // the map stays B's.
    let (pw, ag) = (
        health_count(&hub, &robot, "place-worker", "deltas_other_graph").await,
        health_count(&hub, &robot, "aggregator", "deltas_other_graph").await,
    );
    let lik = health_count(&hub, &robot, "aggregator", "likelihoods_other_graph").await;
    for d in [&a_deltas[0], a_deltas.last().unwrap()] {
        put(&hub, &keys::graph_delta(&robot), encode(d), false).await;
    }
    let l = &a_likelihoods[0];
    put(&hub, &keys::likelihood(&robot, l.place), encode(l), false).await;
    let give_up = Instant::now() + GIVE_UP;
    loop {
        let now = (
            health_count(&hub, &robot, "place-worker", "deltas_other_graph").await,
            health_count(&hub, &robot, "aggregator", "deltas_other_graph").await,
            health_count(&hub, &robot, "aggregator", "likelihoods_other_graph").await,
        );
        if now == (pw + 2, ag + 2, lik + 1) {
            break;
        }
        assert!(
            Instant::now() < give_up,
            "late deltas and likelihoods of graph A counted {now:?}, expected {:?}",
            (pw + 2, ag + 2, lik + 1)
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    if let Some(why) = not_yet_b(&hub, &robot, &topo, &collector, &b).await {
        panic!("after graph A's late messages: {why}");
    }
    for svc in ["place-worker", "aggregator"] {
        assert_eq!(
            health_count(&hub, &robot, svc, "graph_restarts").await,
            1,
            "{svc}"
        );
    }
    pipeline.stop().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
