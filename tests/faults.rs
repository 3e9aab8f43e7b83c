//! Faults: a service killed a third of the way through a replay and started
//! again two thirds of the way through, while the robot goes on. The
//! template worker (the only one of its family), the place-worker and the
//! aggregator must leave a final map equal to an undisturbed run's (the
//! same deltas, every node's semantics within 1e-9); the topo-mapper,
//! restarted from its graph log, must lose no place and number its deltas
//! on without a gap, and the map must be whole and equal to the offline
//! model on its graph. Recovery times are printed (not asserted: tests
//! check behaviour, not speed).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use toponet_e2e::{
    Collected, Collector, Pipeline, PipelineConfig, Replayer, Route, close, health, offline,
    settle, test_models, test_pipeline,
};
use toponet_mapping::{LaserConfig, LaserSimulator};
use toponet_model::topo::TopoNet;
use toponet_proto::{GraphDelta, GraphSnapshot, Name, NodeKind, PlaceLikelihoods};
use toponet_runtime::wire::{fetch_history, fetch_likelihoods, fetch_snapshot, wait_for_queryable};

const DECOMPOSITIONS: usize = 8;
/// Places of the floor-4 sequence replayed.
const PLACES: usize = 36;

struct Models {
    place: PathBuf,
    topo: PathBuf,
    templates: Vec<String>,
    net: TopoNet,
}

struct Outcome {
    deltas: Vec<GraphDelta>,
    graph: GraphSnapshot,
    likelihoods: Vec<PlaceLikelihoods>,
    collected: Collected,
    /// The mapper's graph when the service was killed.
    at_kill: Option<GraphSnapshot>,
    /// How long the service was down, and how long it took to catch up.
    down: Option<Duration>,
    recovery: Option<Duration>,
    /// New graphs of the mapper the place-worker and the aggregator saw
    /// (`graph_restarts`; none, whatever was restarted).
    graph_restarts: u64,
}

/// Polls until service `name`, restarted at `since`, has caught up with
/// `graph` (the mapper's graph when it went down, or when it came back):
/// the topo-mapper serves all of it again, the place-worker has every
/// place's likelihoods, the aggregator has published every node anew, a
/// template worker's family has let an update through.
async fn caught_up(
    hub: zenoh::Session,
    robot: Name,
    collector: Collector,
    name: String,
    graph: GraphSnapshot,
    since: Instant,
) -> Option<Duration> {
    let give_up = since + Duration::from_secs(60);
    while Instant::now() < give_up {
        let done = match name.as_str() {
            "topo-mapper" => fetch_snapshot(&hub, &robot).await.is_ok_and(|s| {
                graph
                    .nodes
                    .iter()
                    .all(|n| s.nodes.iter().any(|m| m.id == n.id))
            }),
            "place-worker" => {
                let l = fetch_likelihoods(&hub, &robot).await;
                graph
                    .nodes
                    .iter()
                    .filter(|n| n.kind == NodeKind::Place)
                    .all(|n| l.iter().any(|l| l.place == n.id))
            }
            "aggregator" => {
                // Every node it came back to has a value published since
                // the restart, a place with its local likelihoods. Kinds are
                // not compared with `graph`: the robot moves on, and a
                // placeholder of the restart graph may be a place by now.
                let c = collector.snapshot();
                graph.nodes.iter().all(|n| {
                    c.updated.get(&n.id).is_some_and(|t| *t > since)
                        && c.nodes
                            .get(&n.id)
                            .is_some_and(|s| s.kind != NodeKind::Place || s.local.is_some())
                })
            }
            _ => collector.snapshot().updated.values().any(|t| *t > since),
        };
        if done {
            return Some(since.elapsed());
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    None
}

async fn replay(tag: &str, models: &Models, fault: Option<&str>) -> anyhow::Result<Outcome> {
    let dir = std::env::temp_dir().join(format!("toponet-faults-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut pipeline = Pipeline::start(PipelineConfig {
        graph_log: Some(dir.join("graph.log")),
        calibration: Default::default(),
        ..test_pipeline(
            models.place.clone(),
            models.topo.clone(),
            models.templates.clone(),
            1,
            DECOMPOSITIONS,
        )
    })
    .await?;
    let robot = pipeline.robot.clone();
    let hub = pipeline.hub.clone();
    let (collector, _sub) = Collector::start(&hub, &robot).await?;

    let route = Route::first_of_floor(4)?;
    let end = route.visit(PLACES);
    let mut laser = LaserSimulator::new(LaserConfig::default())?;
    let mut replayer = Replayer::new(&hub, &robot).await?;
    let (mut at_kill, mut killed, mut monitor, mut down) = (None, None, None, None);
    for i in 0..end {
        if let Some(name) = fault {
            if i == end / 3 {
                at_kill = Some(
                    fetch_snapshot(&hub, &robot)
                        .await
                        .map_err(anyhow::Error::msg)?,
                );
                pipeline.kill(name).await?;
                killed = Some(Instant::now());
            }
            if i == 2 * end / 3 {
                // What it has to catch up with: the graph it left (the
                // mapper's own) or the one it comes back to.
                let graph = match name {
                    "topo-mapper" => at_kill.clone().expect("killed"),
                    _ => fetch_snapshot(&hub, &robot)
                        .await
                        .map_err(anyhow::Error::msg)?,
                };
                let since = Instant::now();
                down = killed.map(|k: Instant| since - k);
                pipeline.start_service(name).await?;
                monitor = Some(tokio::spawn(caught_up(
                    hub.clone(),
                    robot.clone(),
                    collector.clone(),
                    name.to_string(),
                    graph,
                    since,
                )));
            }
        }
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await?;
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let recovery = match monitor {
        Some(m) => m.await?,
        None => None,
    };

    // Wait for the whole map, equal to the offline model on its graph.
    let give_up = Instant::now() + Duration::from_secs(90);
    loop {
        let (graph, collected) = settle(
            &hub,
            &robot,
            &collector,
            Duration::from_millis(500),
            Duration::from_secs(90),
        )
        .await?;
        let deltas = fetch_history(&hub, &robot, 1)
            .await
            .map_err(anyhow::Error::msg)?;
        let likelihoods = fetch_likelihoods(&hub, &robot).await;
        let expected = offline(&models.net, &deltas, &likelihoods, DECOMPOSITIONS);
        let settled = expected.len() == graph.nodes.len()
            && expected
                .iter()
                .all(|e| collected.nodes.get(&e.id).is_some_and(|n| close(n, e)));
        if settled {
            let h = health(&hub, &robot).await;
            let graph_restarts = ["place-worker", "aggregator"]
                .iter()
                .filter_map(|s| h.get(*s)?.counters.get("graph_restarts").copied())
                .sum();
            pipeline.stop().await?;
            let _ = std::fs::remove_dir_all(&dir);
            return Ok(Outcome {
                deltas,
                graph,
                likelihoods,
                collected,
                at_kill,
                down,
                recovery,
                graph_restarts,
            });
        }
        anyhow::ensure!(
            Instant::now() < give_up,
            "{tag}: the map is whole but does not equal the offline model on its graph"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Deltas as grown, whatever graph they were grown in: every run's mapper
/// begins its own graph (a fresh graph log), with its own epoch.
fn grown(deltas: &[GraphDelta]) -> Vec<GraphDelta> {
    deltas
        .iter()
        .map(|d| {
            let mut d = d.clone();
            d.graph_epoch = 1;
            d
        })
        .collect()
}

fn same_map(what: &str, got: &Outcome, reference: &Outcome) {
    assert_eq!(
        grown(&got.deltas),
        grown(&reference.deltas),
        "{what}: the graph differs from the undisturbed run's"
    );
    let ids = |o: &Outcome| o.collected.nodes.keys().copied().collect::<Vec<_>>();
    assert_eq!(ids(got), ids(reference), "{what}: other nodes published");
    for (id, r) in &reference.collected.nodes {
        let g = &got.collected.nodes[id];
        assert!(close(g, r), "{what}: node {id} differs: {g:?} vs {r:?}");
    }
    let sorted = |o: &Outcome| {
        let mut l: Vec<(u64, Vec<u64>)> = o
            .likelihoods
            .iter()
            .map(|l| {
                (
                    l.place,
                    l.log_likelihoods.iter().map(|v| v.to_bits()).collect(),
                )
            })
            .collect();
        l.sort();
        l
    };
    assert_eq!(sorted(got), sorted(reference), "{what}: other likelihoods");
}

#[tokio::test(flavor = "multi_thread")]
async fn killed_services_come_back_and_the_map_is_whole() {
    toponet_runtime::cli::init_tracing_or("warn");
    let (dir, place, topo, net) = test_models("faults-models").unwrap();
    let templates = net.template_names();
    let models = Models {
        place,
        topo,
        templates: templates.clone(),
        net,
    };

    let reference = replay("undisturbed", &models, None).await.unwrap();
    assert!(reference.graph.nodes.len() > PLACES, "a short graph");
    assert_eq!(reference.graph_restarts, 0);
    let mut table: BTreeMap<String, (Option<Duration>, Option<Duration>, usize)> = BTreeMap::new();

    let worker = format!("worker-{}-w0", templates[0]);
    for name in [worker.as_str(), "place-worker", "aggregator"] {
        let got = replay(name, &models, Some(name)).await.unwrap();
        same_map(name, &got, &reference);
        assert_eq!(got.graph_restarts, 0, "{name}: a new graph counted");
        assert!(got.recovery.is_some(), "{name} never caught up");
        table.insert(name.into(), (got.down, got.recovery, got.graph.nodes.len()));
    }

    // The mapper: the robot moves on while it is down, so the graph is not
    // the undisturbed one, but nothing it had is lost or renumbered.
    let got = replay("topo-mapper", &models, Some("topo-mapper"))
        .await
        .unwrap();
    let before = got.at_kill.as_ref().expect("a graph at the kill");
    assert!(before.nodes.len() > 10, "killed too early to mean anything");
    for n in &before.nodes {
        let after = got
            .graph
            .nodes
            .iter()
            .find(|m| m.id == n.id)
            .unwrap_or_else(|| panic!("node {} lost in the mapper's restart", n.id));
        assert_eq!((after.x, after.y), (n.x, n.y), "node {} moved", n.id);
        if n.kind == NodeKind::Place {
            assert_eq!(after.kind, NodeKind::Place, "place {} demoted", n.id);
            assert_eq!(after.polar, n.polar, "place {} got another grid", n.id);
            assert_eq!(after.views, n.views, "place {} got other views", n.id);
        }
    }
    for (k, d) in got.deltas.iter().enumerate() {
        assert_eq!(d.seq, k as u64 + 1, "delta numbering after the restart");
        assert_eq!(
            d.graph_epoch, before.graph_epoch,
            "delta {}: a mapper restored from its log stays in its graph",
            d.seq
        );
    }
    assert_eq!(got.graph.graph_epoch, before.graph_epoch);
    assert_eq!(got.graph_restarts, 0, "the consumers saw a new graph");
    assert_eq!(
        grown(&got.deltas[..before.seq as usize]),
        grown(&reference.deltas[..before.seq as usize]),
        "the deltas before the kill are the undisturbed run's"
    );
    assert!(
        got.graph.seq > before.seq,
        "the mapper grew nothing after its restart"
    );
    assert!(got.recovery.is_some(), "the mapper never caught up");
    table.insert(
        "topo-mapper".into(),
        (got.down, got.recovery, got.graph.nodes.len()),
    );

    eprintln!("service killed at 1/3, restarted at 2/3 of a {PLACES}-place replay:");
    for (name, (down, recovery, nodes)) in &table {
        eprintln!(
            "  {name:<28} down {:>5.2} s   caught up {:>6.1} ms after restart   {nodes} nodes",
            down.map_or(f64::NAN, |d| d.as_secs_f64()),
            recovery.map_or(f64::NAN, |r| r.as_secs_f64() * 1e3),
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A topo-mapper restored from its log answers for its graph while the
/// scan-integrator is still down: it grows nothing until the integrator is
/// back, but a consumer starting meanwhile gets the whole graph and its
/// history at once instead of waiting out every fetch.
#[tokio::test(flavor = "multi_thread")]
async fn a_restored_mapper_serves_its_graph_before_the_integrator_is_up() {
    toponet_runtime::cli::init_tracing_or("warn");
    let (dir, place, topo, net) = test_models("faults-restore").unwrap();
    let log_dir = dir.join("log");
    let mut pipeline = Pipeline::start(PipelineConfig {
        graph_log: Some(log_dir.join("graph.log")),
        ..test_pipeline(place, topo, net.template_names(), 1, DECOMPOSITIONS)
    })
    .await
    .unwrap();
    let (hub, robot) = (pipeline.hub.clone(), pipeline.robot.clone());
    let route = Route::first_of_floor(4).unwrap();
    let mut laser = LaserSimulator::new(LaserConfig::default()).unwrap();
    let mut replayer = Replayer::new(&hub, &robot).await.unwrap();
    for i in 0..route.visit(8) {
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // Whatever the mapper has grown by now, once it has stopped growing.
    let mut before = fetch_snapshot(&hub, &robot).await.unwrap();
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let now = fetch_snapshot(&hub, &robot).await.unwrap();
        if now.seq == before.seq {
            break;
        }
        before = now;
    }
    assert!(before.nodes.len() > 4, "too little grown to mean anything");

    pipeline.kill("scan-integrator").await.unwrap();
    pipeline.kill("topo-mapper").await.unwrap();
    pipeline.start_service("topo-mapper").await.unwrap();
    // Declared once the graph is restored from the log.
    let snapshot_key = toponet_proto::keys::graph_snapshot(&robot);
    let declared = wait_for_queryable(&hub, &snapshot_key, std::future::pending());
    tokio::time::timeout(Duration::from_secs(60), declared)
        .await
        .expect("the restarted mapper declares its snapshot queryable")
        .unwrap();
    let restored = fetch_snapshot(&hub, &robot)
        .await
        .expect("the restored mapper answers without an integrator");
    assert_eq!(
        toponet_proto::encode(&restored),
        toponet_proto::encode(&before),
        "the restored graph is the one it had"
    );
    let history = fetch_history(&hub, &robot, 1).await.unwrap();
    assert_eq!(history.len() as u64, before.seq, "the whole history");

    // And it grows on once the integrator is back.
    pipeline.start_service("scan-integrator").await.unwrap();
    let end = route.visit(12);
    let give_up = Instant::now() + Duration::from_secs(60);
    let mut i = route.visit(8);
    loop {
        if i < end {
            replayer
                .publish(&route.map, &mut laser, &route.trajectory, i)
                .await
                .unwrap();
            i += 1;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
        if i == end {
            let now = fetch_snapshot(&hub, &robot).await.unwrap();
            if now.seq > before.seq {
                break;
            }
            assert!(Instant::now() < give_up, "nothing grown after the restart");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    pipeline.stop().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
