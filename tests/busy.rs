//! Services that are busy, or made busy, keep working.
//!
//! - An aggregator waiting on its template workers (none live: a
//!   distributed deployment whose workers start late, or all restarting)
//!   keeps taking the samples that arrive meanwhile. Zenoh hands a
//!   subscriber's samples over through a 256-slot channel whose sender
//!   blocks when it is full, and with it everything the session receives on
//!   that link, the workers' liveliness tokens included: an aggregator that
//!   stopped taking samples during an evaluation would wait for workers it
//!   could no longer hear of.
//! - Deltas that ask for the mapper's snapshot (numbered ahead, or of
//!   another graph; 20 bytes from anyone on the key) cost the mapper a
//!   bounded number of snapshots, however many come, and the map stays
//!   right.

use std::time::{Duration, Instant};

use toponet_e2e::{Collector, Pipeline, Replayer, Route, close, health, offline};
use toponet_e2e::{health_count, put, start_test_pipeline};
use toponet_mapping::{LaserConfig, LaserSimulator};
use toponet_proto::{GraphDelta, Name, PlaceLikelihoods, encode, keys};
use toponet_runtime::wire::{SnapshotBudget, fetch_history, fetch_likelihoods};

const DECOMPOSITIONS: usize = 4;
/// Places of the floor-4 route visited first.
const PLACES: usize = 6;
/// Give-up limit of every wait (not a measurement).
const GIVE_UP: Duration = Duration::from_secs(90);

/// Waits until `f` holds, re-checked every 200 ms; panics with `what` and
/// `f`'s last reading after [`GIVE_UP`].
async fn wait_until<F, Fut>(what: &str, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<(), String>>,
{
    let give_up = Instant::now() + GIVE_UP;
    loop {
        match f().await {
            Ok(()) => return,
            Err(why) => assert!(Instant::now() < give_up, "{what}: {why}"),
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// What [`mapped`] starts: the pipeline, its TopoNet, a subscriber's view
/// of `semantic/<robot>/**` (with its subscription), and the models'
/// directory.
struct Mapped {
    pipeline: Pipeline,
    topo: toponet_model::topo::TopoNet,
    collector: Collector,
    _sub: zenoh::pubsub::Subscriber<()>,
    dir: std::path::PathBuf,
    /// The route, its laser and replayer, and the next sample to replay.
    route: Route,
    laser: LaserSimulator,
    replayer: Replayer,
    next: usize,
}

/// A pipeline that has mapped the first [`PLACES`] places of floor 4's
/// first sequence, settled.
async fn mapped(tag: &str) -> Mapped {
    toponet_runtime::cli::init_tracing_or("warn");
    let (dir, topo, pipeline) = start_test_pipeline(tag, DECOMPOSITIONS).await.unwrap();
    let (hub, robot) = (pipeline.hub.clone(), pipeline.robot.clone());
    let (collector, sub) = Collector::start(&hub, &robot).await.unwrap();
    let route = Route::first_of_floor(4).unwrap();
    let mut laser = LaserSimulator::new(LaserConfig::default()).unwrap();
    let mut replayer = Replayer::new(&hub, &robot).await.unwrap();
    let next = route.visit(PLACES);
    for i in 0..next {
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    pipeline
        .settle(&collector, Duration::from_millis(500), GIVE_UP)
        .await
        .unwrap();
    Mapped {
        pipeline,
        topo,
        collector,
        _sub: sub,
        dir,
        route,
        laser,
        replayer,
        next,
    }
}

/// Whether the aggregator's published map is the offline model's on the
/// mapper's deltas and the `likelihoods` given.
async fn published_is_offline(
    hub: &zenoh::Session,
    robot: &Name,
    topo: &toponet_model::topo::TopoNet,
    collector: &Collector,
    likelihoods: &[PlaceLikelihoods],
) -> Result<(), String> {
    let deltas = fetch_history(hub, robot, 1).await?;
    let expected = offline(topo, &deltas, likelihoods, DECOMPOSITIONS);
    let got = collector.snapshot();
    for e in &expected {
        match got.nodes.get(&e.id) {
            Some(n) if close(n, e) => {}
            other => return Err(format!("node {}: published {other:?}, offline {e:?}", e.id)),
        }
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread")]
async fn an_aggregator_waiting_for_workers_keeps_taking_samples() {
    let Mapped {
        mut pipeline,
        topo,
        collector,
        _sub,
        dir,
        route,
        mut laser,
        mut replayer,
        next,
    } = mapped("busy-workers").await;
    let (hub, robot) = (pipeline.hub.clone(), pipeline.robot.clone());
    let workers: Vec<String> = topo
        .template_names()
        .iter()
        .map(|t| format!("worker-{t}-w0"))
        .collect();
    for w in &workers {
        pipeline.kill(w).await.unwrap();
    }
    // New values for one place: its parts must be evaluated again, and no
    // worker is there to do it.
    let mut likelihoods = fetch_likelihoods(&hub, &robot).await;
    likelihoods.sort_by_key(|l| l.place);
    let mut changed = likelihoods[0].clone();
    changed.log_likelihoods[0] += 3.0;
    let taken = health_count(&hub, &robot, "aggregator", "likelihoods").await;
    put(
        &hub,
        &keys::likelihood(&robot, changed.place),
        encode(&changed),
        false,
    )
    .await;
    wait_until("the changed likelihoods taken", || async {
        let now = health_count(&hub, &robot, "aggregator", "likelihoods").await;
        if now > taken {
            Ok(())
        } else {
            Err(format!("likelihoods {now}"))
        }
    })
    .await;
    let updates = health_count(&hub, &robot, "aggregator", "updates").await;
    let rejected = health_count(&hub, &robot, "aggregator", "likelihood_decode").await;
    // It plans at once and waits for workers from then on.
    tokio::time::sleep(Duration::from_millis(500)).await;

    // Far more samples than a subscriber's channel holds, each put blocking
    // while the link is congested, as the services' own puts do:
    // likelihoods that do not decode, all of them to be counted ...
    const FLOOD: u64 = 2000;
    let flood = async {
        for k in 0..FLOOD {
            put(
                &hub,
                &keys::likelihood(&robot, changed.place),
                vec![0xde, 0xad, k as u8],
                false,
            )
            .await;
        }
    };
    tokio::time::timeout(GIVE_UP, flood)
        .await
        .expect("the aggregator stopped taking samples while it waited for workers");
    assert!(
        health(&hub, &robot).await.contains_key("aggregator"),
        "the aggregator no longer answers its health queries: its session is held up"
    );
    assert_eq!(
        health_count(&hub, &robot, "aggregator", "updates").await,
        updates,
        "no update without workers (the test means something)"
    );
    // ... then the robot drives on: new places, whose deltas wait in the
    // aggregator's inbox, and behind them more stale deltas than it holds,
    // which push the real ones out. Only a resync brings those back.
    let more = route.visit(PLACES + 2);
    let grown = toponet_runtime::wire::fetch_snapshot(&hub, &robot)
        .await
        .unwrap()
        .seq;
    for i in next..more {
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    wait_until("the mapper grown", || async {
        match toponet_runtime::wire::fetch_snapshot(&hub, &robot).await {
            Ok(g) if g.seq > grown => Ok(()),
            other => Err(format!("{:?}", other.map(|g| g.seq))),
        }
    })
    .await;
    let epoch = toponet_runtime::wire::fetch_snapshot(&hub, &robot)
        .await
        .unwrap()
        .graph_epoch;
    let stale = encode(&GraphDelta::new(epoch, 1, 1.0, vec![], vec![], vec![]));
    let flood = async {
        for _ in 0..toponet_aggregator::INBOX.samples + 500 {
            put(&hub, &keys::graph_delta(&robot), stale.clone(), false).await;
        }
    };
    tokio::time::timeout(GIVE_UP, flood)
        .await
        .expect("the aggregator stopped taking deltas while it waited for workers");

    for w in &workers {
        pipeline.start_service(w).await.unwrap();
    }
    wait_until("after the workers came back", || async {
        let now = (
            health_count(&hub, &robot, "aggregator", "updates").await,
            health_count(&hub, &robot, "aggregator", "likelihood_decode").await,
        );
        if now.0 > updates && now.1 == rejected + FLOOD {
            // The place-worker's values: the resync that brings the lost
            // deltas back takes every place's values from it again, so
            // the changed one sent by hand is gone too.
            let expected = fetch_likelihoods(&hub, &robot).await;
            return published_is_offline(&hub, &robot, &topo, &collector, &expected).await;
        }
        Err(format!(
            "updates {} (was {updates}), undecodable likelihoods {} (was {rejected}, {FLOOD} sent)",
            now.0, now.1
        ))
    })
    .await;
    assert_eq!(
        health_count(&hub, &robot, "aggregator", "likelihoods_dropped").await,
        0
    );
    assert!(health_count(&hub, &robot, "aggregator", "deltas_dropped").await > 0);
    assert!(health_count(&hub, &robot, "aggregator", "resyncs").await > 0);
    pipeline.stop().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

/// The consumers of the mapper's deltas.
const SVC: [&str; 2] = ["place-worker", "aggregator"];
/// What a flood delta is counted as: deferred, or refused on the
/// mapper's snapshot, or dropped because the snapshot failed.
const JUDGED: [&str; 4] = [
    "snapshot_deferred",
    "delta_seq_ahead",
    "deltas_other_graph",
    "snapshot_failed",
];

/// Per consumer ([`SVC`]), how many deltas it has counted as [`JUDGED`].
async fn judged(hub: &zenoh::Session, robot: &Name) -> Vec<u64> {
    let mut out = Vec::new();
    for svc in SVC {
        let mut n = 0;
        for c in JUDGED {
            n += health_count(hub, robot, svc, c).await;
        }
        out.push(n);
    }
    out
}

#[tokio::test(flavor = "multi_thread")]
async fn deltas_asking_for_snapshots_cost_the_mapper_few() {
    let Mapped {
        pipeline,
        topo,
        collector,
        _sub,
        dir,
        ..
    } = mapped("busy-snapshots").await;
    let (hub, robot) = (pipeline.hub.clone(), pipeline.robot.clone());
    let graph = toponet_runtime::wire::fetch_snapshot(&hub, &robot)
        .await
        .unwrap();
    let snapshots = health_count(&hub, &robot, "topo-mapper", "snapshot_queries").await;
    let before = judged(&hub, &robot).await;
    // Empty deltas numbered far ahead of the mapper's graph, and of another
    // graph, interleaved.
    const FLOOD: u64 = 300;
    let start = Instant::now();
    for k in 0..FLOOD {
        let d = if k % 2 == 0 {
            GraphDelta::new(
                graph.graph_epoch,
                graph.seq + 1000 + k,
                1.0,
                vec![],
                vec![],
                vec![],
            )
        } else {
            GraphDelta::new(graph.graph_epoch ^ 1, k + 1, 1.0, vec![], vec![], vec![])
        };
        put(&hub, &keys::graph_delta(&robot), encode(&d), false).await;
    }
    // Every flood delta judged by both consumers, each either refused on
    // the mapper's snapshot or deferred to a resync.
    wait_until("the flood judged", || async {
        let now = judged(&hub, &robot).await;
        let judged: Vec<u64> = now.iter().zip(&before).map(|(a, b)| a - b).collect();
        if judged.iter().all(|&j| j >= FLOOD) {
            Ok(())
        } else {
            Err(format!("judged {judged:?} of {FLOOD} ({SVC:?})"))
        }
    })
    .await;
    // Every owed resync done.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let elapsed = start.elapsed().as_secs_f64();
    let asked = health_count(&hub, &robot, "topo-mapper", "snapshot_queries").await - snapshots;
    // Each consumer: its burst, one a second since, and a resync; the bound
    // grows with the time taken, so a slow machine does not fail it.
    let per_consumer =
        SnapshotBudget::BURST as f64 + elapsed * SnapshotBudget::PER_SECOND as f64 + 1.0;
    eprintln!("{FLOOD} junk deltas: the mapper served {asked} snapshots in {elapsed:.1} s");
    assert!(
        (asked as f64) <= 2.0 * per_consumer,
        "{FLOOD} junk deltas made the mapper serve {asked} snapshots in {elapsed:.1} s"
    );
    for svc in SVC {
        assert!(
            health_count(&hub, &robot, svc, "snapshot_deferred").await > 0,
            "{svc}: the budget was met"
        );
        assert!(
            health_count(&hub, &robot, svc, "resyncs").await > 0,
            "{svc}: the resync owed ran"
        );
        assert_eq!(
            health_count(&hub, &robot, svc, "graph_restarts").await,
            0,
            "{svc}"
        );
    }
    // The map is still the mapper's, and still follows it.
    let likelihoods = fetch_likelihoods(&hub, &robot).await;
    published_is_offline(&hub, &robot, &topo, &collector, &likelihoods)
        .await
        .unwrap();
    pipeline.stop().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

/// A pose stream cannot grow the graph past the mapper's `max_places`:
/// poses that reach new lattice points past it are counted and grow
/// nothing, and the mapper goes on serving its graph.
#[tokio::test(flavor = "multi_thread")]
async fn the_mapper_grows_no_more_than_max_places() {
    toponet_runtime::cli::init_tracing_or("warn");
    const MAX: usize = 3;
    let session = toponet_runtime::open_session(&toponet_runtime::SessionConfig {
        listen: vec![format!("tcp/127.0.0.1:{}", toponet_e2e::free_port())],
        ..Default::default()
    })
    .await
    .unwrap();
    let robot = Name::new("r1").unwrap();
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let integrator = tokio::spawn(toponet_scan_integrator::run(
        session.clone(),
        toponet_scan_integrator::Config::default(),
        toponet_runtime::wire::shutdown_of(stopped.clone()),
    ));
    let mapper = tokio::spawn(toponet_topo_mapper::run(
        session.clone(),
        toponet_topo_mapper::Config {
            max_places: MAX,
            ..Default::default()
        },
        toponet_runtime::wire::shutdown_of(stopped),
    ));
    let route = Route::first_of_floor(4).unwrap();
    let mut laser = LaserSimulator::new(LaserConfig::default()).unwrap();
    let mut replayer = Replayer::new(&session, &robot).await.unwrap();
    for i in 0..route.visit(3 * MAX) {
        replayer
            .publish(&route.map, &mut laser, &route.trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    wait_until("the mapper stops at max_places", || async {
        let skipped = health_count(&session, &robot, "topo-mapper", "places_skipped_limit").await;
        let graph = toponet_runtime::wire::fetch_snapshot(&session, &robot).await?;
        let places = graph
            .nodes
            .iter()
            .filter(|n| n.kind == toponet_proto::NodeKind::Place)
            .count();
        match (places, skipped) {
            (MAX, 1..) => Ok(()),
            (p, _) if p > MAX => panic!("{p} places grown, at most {MAX} allowed"),
            _ => Err(format!("{places} places, {skipped} skipped")),
        }
    })
    .await;
    stop.send(true).unwrap();
    integrator.await.unwrap().unwrap();
    mapper.await.unwrap().unwrap();
    session.close().await.unwrap();
}
