//! End to end: every service on loopback Zenoh sessions, a short COLD
//! sequence replayed as a robot, and the published semantic map checked
//! against the offline model on the same graph and likelihoods.

use std::time::{Duration, Instant};

use toponet_e2e::score::{
    Calibration, offline_graph, online_values_graph, score_offline, score_online,
};
use toponet_e2e::{
    Collector, Pipeline, Replayer, Route, close, latencies_ms, offline, offline_with, quantile,
    start_test_pipeline, test_models, test_pipeline_with,
};
use toponet_mapping::{ClassSetup, Dataset, LaserConfig, LaserSimulator, ViewRing};
use toponet_model::PlaceModel;
use toponet_model::graph::NodeKind as GraphNodeKind;
use toponet_model::instantiate::Pooling;
use toponet_model::topo::TopoNet;
use toponet_proto::{GraphDelta, NodeKind, PlaceLikelihoods, keys};
use toponet_runtime::wire::fetch_likelihoods;
use toponet_runtime::wire::read_binary;

const DECOMPOSITIONS: usize = 8;
/// Places of the floor-4 sequence replayed: enough that over 34 of the
/// online places fall in a room of the 6-class setup, so one place is
/// under 3 points of accuracy.
const PLACES: usize = 50;

struct Run {
    graph: toponet_proto::GraphSnapshot,
    deltas: Vec<GraphDelta>,
    likelihoods: Vec<PlaceLikelihoods>,
    collected: toponet_e2e::Collected,
    latencies: Vec<f64>,
    calibration: Calibration,
}

struct Models {
    place: PlaceModel,
    topo: TopoNet,
}

async fn replay(
    tag: &str,
    workers: usize,
    kill_half_way: bool,
    calibration: Calibration,
) -> anyhow::Result<(Run, Models)> {
    toponet_runtime::cli::init_tracing();
    let (_, place_model, topo_model, topo) = test_models(tag)?;
    let place = PlaceModel::load(&place_model)?;
    let templates = topo.template_names();
    let mut pipeline = Pipeline::start(test_pipeline_with(
        place_model,
        topo_model,
        templates.clone(),
        workers,
        DECOMPOSITIONS,
        calibration,
    ))
    .await?;
    let robot = pipeline.robot.clone();
    let hub = pipeline.hub.clone();
    let deltas = hub
        .declare_subscriber(keys::graph_delta(&robot))
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (collector, _sub) = Collector::start(&hub, &robot).await?;

    let route = Route::first_of_floor(4)?;
    let (map, trajectory) = (&route.map, &route.trajectory);
    let end = route.visit(PLACES);
    let mut laser = LaserSimulator::new(LaserConfig::default())?;
    let mut replayer = Replayer::new(&hub, &robot).await?;
    for i in 0..end {
        if kill_half_way && i == end / 2 {
            for t in &templates {
                pipeline.kill(&format!("worker-{t}-w0")).await?;
            }
        }
        replayer.publish(map, &mut laser, trajectory, i).await?;
        // Pace the robot (10x real time) so the pipeline sees a stream, not a burst.
        tokio::time::sleep(Duration::from_millis(10)).await;
    }

    // Wait until the mapper's graph is whole in the published map.
    let give_up = Instant::now() + Duration::from_secs(60);
    let mut recorded: Vec<GraphDelta> = Vec::new();
    loop {
        while let Ok(Some(s)) = deltas.try_recv() {
            recorded.push(read_binary::<GraphDelta>(s.payload())?);
        }
        let likelihoods = fetch_likelihoods(&hub, &robot).await;
        let c = collector.snapshot();
        let nodes: std::collections::BTreeSet<u64> = recorded
            .iter()
            .flat_map(|d| d.nodes.iter().map(|n| n.id))
            .collect();
        let places: Vec<u64> = recorded
            .iter()
            .flat_map(|d| {
                d.nodes
                    .iter()
                    .filter(|n| n.kind == NodeKind::Place)
                    .map(|n| n.id)
            })
            .collect();
        let complete = !nodes.is_empty()
            && nodes.iter().all(|id| c.nodes.contains_key(id))
            && places.iter().all(|id| {
                c.nodes[id].local.is_some() && likelihoods.iter().any(|l| l.place == *id)
            });
        if complete {
            let expected =
                offline_with(&topo, &recorded, &likelihoods, DECOMPOSITIONS, &calibration);
            let settled = expected
                .iter()
                .all(|e| c.nodes.get(&e.id).is_some_and(|n| close(n, e)));
            if settled {
                let latencies = latencies_ms(&c, &replayer.sent);
                let graph = toponet_runtime::wire::fetch_snapshot(&hub, &robot)
                    .await
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                pipeline.stop().await?;
                return Ok((
                    Run {
                        graph,
                        deltas: recorded,
                        likelihoods,
                        collected: c,
                        latencies,
                        calibration,
                    },
                    Models { place, topo },
                ));
            }
        }
        anyhow::ensure!(
            Instant::now() < give_up,
            "the published map did not settle: {} nodes seen",
            c.nodes.len()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn check(run: &Run, models: &Models, what: &str) {
    let expected = offline_with(
        &models.topo,
        &run.deltas,
        &run.likelihoods,
        DECOMPOSITIONS,
        &run.calibration,
    );
    assert!(
        expected.len() >= PLACES,
        "{what}: only {} nodes",
        expected.len()
    );
    for e in &expected {
        let got = run
            .collected
            .nodes
            .get(&e.id)
            .unwrap_or_else(|| panic!("{what}: node {} missing", e.id));
        assert!(
            close(got, e),
            "{what}: node {} differs: {got:?} vs {e:?}",
            e.id
        );
    }
    let l = &run.latencies;
    eprintln!(
        "{what}: {} nodes, {} places; scan -> semantic latency p50 {:.1} ms, p99 {:.1} ms over {} places",
        expected.len(),
        run.likelihoods.len(),
        quantile(l, 0.5),
        quantile(l, 0.99),
        l.len()
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn published_posteriors_equal_the_offline_model() {
    let (run, models) = replay("one", 1, false, Calibration::default())
        .await
        .unwrap();
    check(&run, &models, "one worker per family");

    // Online accuracy against the room outlines, beside the offline model
    // on the same graph with grids raytraced in the floor map.
    let data = Dataset::open_default().unwrap();
    let (map, rooms) = (data.floor_map(4).unwrap(), data.rooms(4).unwrap());
    let online = score_online(&run.graph, &run.collected, ClassSetup::Six, &rooms);
    let g = offline_graph(&run.graph, &models.place, &map, &rooms, ViewRing::DEFAULT).unwrap();
    let offline = score_offline(&g, &models.topo, DECOMPOSITIONS, 0, Default::default()).unwrap();
    eprintln!("online {online:?}\noffline {offline:?}");
    assert!(online.scored_places > 34, "{online:?}");

    // The published local values read back as place values: each place's
    // equal its likelihoods as the place-worker sent them, up to one
    // constant per place, so the local answers are the online ones.
    let gv = online_values_graph(&run.graph, &run.collected, ClassSetup::Six, &rooms).unwrap();
    let mut checked = 0;
    for n in gv.nodes().iter().filter(|n| n.kind == GraphNodeKind::Place) {
        let got = n.log_values.as_ref().unwrap();
        let sent = run
            .likelihoods
            .iter()
            .filter(|l| l.place as i64 == n.id)
            .max_by_key(|l| l.graph_seq)
            .unwrap_or_else(|| panic!("place {} was never evaluated", n.id));
        // Classes the published distribution does not round to 0.
        let live: Vec<usize> = (0..got.len()).filter(|&c| got[c] > -600.0).collect();
        let shift = got[live[0]] - sent.log_likelihoods[live[0]];
        for &c in &live {
            let d = got[c] - sent.log_likelihoods[c] - shift;
            assert!(d.abs() < 1e-6, "place {} class {c}: off by {d}", n.id);
        }
        checked += 1;
    }
    assert_eq!(checked, online.num_places);
    let with_values =
        score_offline(&gv, &models.topo, DECOMPOSITIONS, 0, Default::default()).unwrap();
    assert_eq!(
        (with_values.local, with_values.scored_places),
        (online.local, online.scored_places)
    );
    for (what, on, off) in [
        ("local", online.local, offline.local),
        ("TopoNet places", online.places, offline.places),
    ] {
        let (on, off) = (on.unwrap(), off.unwrap());
        assert!(
            (on - off).abs() <= 0.03,
            "{what}: online {:.1}% vs offline {:.1}%",
            100.0 * on,
            100.0 * off
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_worker_killed_half_way_changes_nothing() {
    // Calibrated knobs with context propagation: every update takes three
    // rounds of part evaluations through the workers, one killed meanwhile.
    let knobs = Calibration {
        place_value_scale: 0.5,
        decomposition_temperature: 0.0,
        decomposition_pooling: Pooling::LogLinear,
        context_rounds: 3,
        context_damping: 0.5,
    };
    let (run, models) = replay("kill", 2, true, knobs).await.unwrap();
    check(
        &run,
        &models,
        "two workers per family, one killed, three rounds",
    );
}

/// Two robots at once on one set of template workers: each its own
/// services and sequence, both replayed together; each map whole and equal
/// to the offline model on its own graph (no key of one robot reaches the
/// other's services).
#[tokio::test(flavor = "multi_thread")]
async fn two_robots_share_the_template_workers() {
    toponet_runtime::cli::init_tracing();
    let (_, topo, mut pipeline) = start_test_pipeline("robots", DECOMPOSITIONS).await.unwrap();
    let r2 = pipeline.add_robot("r2").await.unwrap();
    let robots = [pipeline.robot.clone(), r2];
    let hub = pipeline.hub.clone();
    let mut plans = Vec::new();
    let mut collectors = Vec::new();
    for (robot, floor) in robots.iter().zip([4u8, 5]) {
        let mut route = Route::first_of_floor(floor).unwrap();
        let end = route.visit(20);
        route.trajectory.samples.truncate(end);
        collectors.push(Collector::start(&hub, robot).await.unwrap());
        let replayer = Replayer::new(&hub, robot).await.unwrap();
        plans.push((route.map, route.trajectory, replayer));
    }
    let mut laser = LaserSimulator::new(LaserConfig::default()).unwrap();
    let longest = plans.iter().map(|(_, t, _)| t.samples.len()).max().unwrap();
    for i in 0..longest {
        for (map, t, replayer) in &mut plans {
            if i < t.samples.len() {
                replayer.publish(map, &mut laser, t, i).await.unwrap();
            }
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    for (robot, (collector, _sub)) in robots.iter().zip(&collectors) {
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            let (graph, c) = toponet_e2e::settle(
                &hub,
                robot,
                collector,
                Duration::from_millis(500),
                Duration::from_secs(60),
            )
            .await
            .unwrap();
            let deltas = toponet_runtime::wire::fetch_history(&hub, robot, 1)
                .await
                .unwrap();
            let likelihoods = fetch_likelihoods(&hub, robot).await;
            assert_eq!(toponet_e2e::missing_nodes(&graph, &c), 0, "{robot}");
            let expected = offline(&topo, &deltas, &likelihoods, DECOMPOSITIONS);
            if expected.len() == graph.nodes.len()
                && expected
                    .iter()
                    .all(|e| c.nodes.get(&e.id).is_some_and(|n| close(n, e)))
            {
                eprintln!(
                    "{robot}: {} nodes, equal to the offline model",
                    graph.nodes.len()
                );
                assert!(graph.nodes.len() > 20, "{robot}: a short graph");
                break;
            }
            assert!(Instant::now() < give_up, "{robot}: the map does not settle");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    pipeline.stop().await.unwrap();
}
