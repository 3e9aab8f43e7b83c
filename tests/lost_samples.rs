//! Samples lost in transit. A value is published once (the place-worker's
//! likelihoods of a place) or again only when it changes (the aggregator's
//! semantics of a node), so one that goes out while its subscriber cannot
//! hear it (a link or the router down) would be missing for good. The
//! aggregator asks the place-worker's queryable for the likelihoods of
//! places that waited too long, and a client that missed values asks the
//! aggregator's queryable (`Collector::refresh`). Here the losses are made
//! for real: the aggregator is down while the place-worker publishes, and
//! the second client subscribes after every value went out.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use toponet_e2e::{Collector, health, start_test_pipeline};
use toponet_proto::{GraphDelta, Health, Name, NodeKind, NodeRecord, POLAR_CELLS, encode, keys};
use toponet_runtime::wire::fetch_likelihoods;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

const GIVE_UP: Duration = Duration::from_secs(60);

async fn put_delta(hub: &zenoh::Session, robot: &Name, delta: &GraphDelta) {
    hub.put(keys::graph_delta(robot), encode(delta))
        .encoding(Encoding::APPLICATION_OCTET_STREAM)
        .congestion_control(CongestionControl::Block)
        .await
        .expect("put");
}

#[tokio::test(flavor = "multi_thread")]
async fn lost_likelihoods_and_values_are_asked_for_again() {
    toponet_runtime::cli::init_tracing();
    let (dir, topo, mut pipeline) = start_test_pipeline("lost", 4).await.unwrap();
    let (hub, robot) = (pipeline.hub.clone(), pipeline.robot.clone());
    // The test is the mapper: no robot, no history to catch up from.
    for s in ["scan-integrator", "topo-mapper", "aggregator"] {
        pipeline.kill(s).await.unwrap();
    }

    // 1. Place 1 reaches the place-worker, whose likelihoods go out to no
    // aggregator.
    let grid: Vec<u8> = (0..POLAR_CELLS).map(|k| (k % 3) as u8).collect();
    let delta = GraphDelta::new(
        0x5eed,
        1,
        10.0,
        vec![NodeRecord::new(
            1,
            NodeKind::Place,
            0.0,
            0.0,
            10.0,
            Some(grid),
        )],
        Vec::new(),
        Vec::new(),
    );
    let since = Instant::now();
    let served = loop {
        put_delta(&hub, &robot, &delta).await;
        let l = fetch_likelihoods(&hub, &robot).await;
        if let Some(l) = l.into_iter().find(|l| l.place == 1) {
            break l;
        }
        assert!(
            since.elapsed() < GIVE_UP,
            "the place-worker never served place 1"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(served.log_likelihoods.len(), topo.num_classes());

    // 2. The aggregator comes back and hears the delta (the place-worker
    // takes it for a duplicate and publishes nothing): it owes place 1's
    // likelihoods, asks for them, and publishes the place complete.
    pipeline.start_service("aggregator").await.unwrap();
    let (collector, _sub) = Collector::start(&hub, &robot).await.unwrap();
    let since = Instant::now();
    let complete = loop {
        if collector.snapshot().nodes.is_empty() {
            put_delta(&hub, &robot, &delta).await;
        }
        if let Some(n) = collector.snapshot().nodes.get(&1)
            && n.local.is_some()
        {
            break n.clone();
        }
        assert!(
            since.elapsed() < GIVE_UP,
            "place 1 never got its likelihoods: {:?}",
            collector.snapshot().nodes
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    // The local distribution is the served likelihoods' softmax.
    let mut local: Vec<f64> = complete.local.as_ref().unwrap().values().copied().collect();
    let top = served
        .log_likelihoods
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    let z: f64 = served.log_likelihoods.iter().map(|v| (v - top).exp()).sum();
    let mut want: Vec<f64> = served
        .log_likelihoods
        .iter()
        .map(|v| (v - top).exp() / z)
        .collect();
    local.sort_by(f64::total_cmp);
    want.sort_by(f64::total_cmp);
    assert_eq!(local.len(), want.len());
    for (a, b) in local.iter().zip(&want) {
        assert!(
            (a - b).abs() < 1e-9,
            "local {local:?}, served softmax {want:?}"
        );
    }
    let since = Instant::now();
    let repaired = |h: &BTreeMap<String, Health>| {
        h.get("aggregator")
            .and_then(|a| a.counters.get("likelihoods_repaired").copied())
    };
    while repaired(&health(&hub, &robot).await) != Some(1) {
        assert!(since.elapsed() < GIVE_UP, "the repair was not counted");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // 3. A client that subscribed after every value went out asks the
    // aggregator's queryable, takes what it lacks, and nothing twice.
    let (late, _late_sub) = Collector::start(&hub, &robot).await.unwrap();
    assert!(late.snapshot().nodes.is_empty());
    assert_eq!(late.refresh(&hub, &robot).await.unwrap(), 1);
    assert_eq!(late.snapshot().nodes.get(&1), Some(&complete));
    assert_eq!(late.refresh(&hub, &robot).await.unwrap(), 0);
    assert_eq!(late.snapshot().refreshed, 1);
    pipeline.stop().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
