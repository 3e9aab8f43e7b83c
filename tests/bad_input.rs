//! Issue 6, end to end: every key a service subscribes to or answers gets
//! garbage while the real pipeline runs on loopback Zenoh sessions. Each
//! piece must be rejected with its reason counted in the service's health
//! message, every service must keep running, and the map the robot then
//! finishes must be whole, hold no trace of the garbage, and equal the
//! offline model on the same graph and likelihoods.
//!
//! The run: a first stretch of a COLD sequence is replayed and settles;
//! with the pipeline quiet, the test's own session sends the garbage (so
//! sequence numbers and stamps are known) and checks the health counters
//! exactly; then the robot goes on, and the finished map is checked.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toponet_e2e::{
    Collected, Collector, Replayer, Route, close, health, offline, put, start_test_pipeline,
};
use toponet_mapping::{LaserConfig, LaserSimulator};
use toponet_model::template::Template;
use toponet_model::template_spn::{self, PartOutputs, evaluate_parts};
use toponet_model::topo::TopoNet;
use toponet_proto::{
    GraphDelta, GraphSnapshot, GraphView, Health, MessageKind, Name, NodeKind, NodeRecord,
    NodeSemantics, Novelty, POLAR_CELLS, PROTOCOL_VERSION, PartBatch, PartResults,
    PlaceLikelihoods, PolarReply, PolarRequest, PoseMessage, ScanMessage, decode, decode_json,
    encode, encode_json, keys,
};
use toponet_runtime::wire::fetch_likelihoods;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;
use zenoh::sample::SampleKind;

const DECOMPOSITIONS: usize = 8;
/// COLD places the robot visits before the garbage, and in all.
const PLACES_BEFORE: usize = 6;
const PLACES: usize = 15;
/// Size of the oversized messages.
const OVERSIZED: usize = 8 << 20;
/// Give-up limit of every wait (not a measurement).
const GIVE_UP: Duration = Duration::from_secs(90);

const SI: &str = "scan-integrator";
const TM: &str = "topo-mapper";
const PW: &str = "place-worker";
const AG: &str = "aggregator";

fn worker_service(t: Template) -> String {
    format!("template-worker-{}-w0", t.name())
}

/// What the test sent and what each service must have counted for it.
#[derive(Default)]
struct Ledger {
    /// Health service -> rejection reason -> count.
    rejected: BTreeMap<String, BTreeMap<String, u64>>,
    /// Health service -> work counter -> at least this increase.
    counters: BTreeMap<String, BTreeMap<String, u64>>,
    /// Payloads put on the delta key (not deltas of the topo-mapper).
    delta_payloads: HashSet<Vec<u8>>,
    /// Per key: the garbage cases sent, for the report.
    cases: BTreeMap<String, Vec<String>>,
    /// Everything that went wrong.
    problems: Vec<String>,
}

impl Ledger {
    fn reject(&mut self, services: &[&str], reason: &str) {
        for s in services {
            *self
                .rejected
                .entry(s.to_string())
                .or_default()
                .entry(reason.into())
                .or_default() += 1;
        }
    }

    fn count(&mut self, services: &[&str], counter: &str) {
        for s in services {
            *self
                .counters
                .entry(s.to_string())
                .or_default()
                .entry(counter.into())
                .or_default() += 1;
        }
    }

    fn case(&mut self, key: &str, what: &str) {
        self.cases.entry(key.into()).or_default().push(what.into());
    }

    fn problem(&mut self, p: impl Into<String>) {
        let p = p.into();
        eprintln!("PROBLEM: {p}");
        self.problems.push(p);
    }
}

fn random_bytes(rng: &mut ChaCha8Rng, n: usize) -> Vec<u8> {
    let mut v = vec![0u8; n];
    rng.fill_bytes(&mut v);
    v
}

fn truncated(v: &[u8]) -> Vec<u8> {
    v[..v.len() / 2].to_vec()
}

fn wrong_version(v: &[u8]) -> Vec<u8> {
    let mut w = v.to_vec();
    w[0] = PROTOCOL_VERSION.wrapping_add(1);
    w
}

fn wrong_kind(v: &[u8], kind: MessageKind) -> Vec<u8> {
    let mut w = v.to_vec();
    w[1] = kind as u8;
    w
}

fn with_trailing(v: &[u8], n: usize) -> Vec<u8> {
    let mut w = v.to_vec();
    w.resize(v.len() + n, 0);
    w
}

/// Random bytes that do not start with a valid frame header.
fn random_frame(rng: &mut ChaCha8Rng, n: usize) -> Vec<u8> {
    let mut v = random_bytes(rng, n);
    v[0] = PROTOCOL_VERSION.wrapping_add(7);
    v
}

/// A query's replies: `Ok(payload)` or `Err(error payload)`.
async fn get(
    hub: &zenoh::Session,
    key: &str,
    payload: Option<Vec<u8>>,
) -> Vec<Result<Vec<u8>, String>> {
    let mut g = hub
        .get(key)
        .consolidation(ConsolidationMode::None)
        .congestion_control(CongestionControl::Block)
        .timeout(Duration::from_secs(10));
    if let Some(p) = payload {
        g = g.payload(p).encoding(Encoding::APPLICATION_OCTET_STREAM);
    }
    let replies = g.await.expect("get");
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        out.push(match r.result() {
            Ok(s) => Ok(s.payload().to_bytes().to_vec()),
            Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
        });
    }
    out
}

/// `now - before` of the non-zero entries of a count map.
fn diff(
    now: &BTreeMap<String, u64>,
    before: Option<&BTreeMap<String, u64>>,
) -> BTreeMap<String, u64> {
    now.iter()
        .filter_map(|(k, &v)| {
            let b = before.and_then(|m| m.get(k)).copied().unwrap_or(0);
            (v > b).then(|| (k.clone(), v - b))
        })
        .collect()
}

/// Public messages under `semantic/<robot>/**` that do not decode as their type.
#[derive(Clone, Default)]
struct PublicCheck {
    bad: Arc<Mutex<Vec<String>>>,
}

impl PublicCheck {
    async fn start(
        session: &zenoh::Session,
        robot: &Name,
    ) -> (Self, zenoh::pubsub::Subscriber<()>) {
        let c = PublicCheck::default();
        let bad = Arc::clone(&c.bad);
        let sub = session
            .declare_subscriber(keys::semantic_all(robot))
            .callback(move |s| {
                if s.kind() == SampleKind::Delete {
                    return;
                }
                let key = s.key_expr().as_str().to_string();
                let bytes = s.payload().to_bytes();
                let ok = if let Some((kind, id)) = keys::parse_semantic_node(&key) {
                    decode_json::<NodeSemantics>(&bytes).is_ok_and(|n| {
                        n.kind == kind
                            && n.id == id
                            && (n.kind == NodeKind::Place || n.local.is_none())
                    })
                } else if key.ends_with("/novelty") {
                    decode_json::<Novelty>(&bytes).is_ok_and(|n| n.log_likelihood.is_finite())
                } else if key.ends_with("/graph") {
                    decode_json::<GraphView>(&bytes).is_ok()
                } else if key.contains("/health/") {
                    decode_json::<Health>(&bytes).is_ok()
                } else {
                    false
                };
                if !ok {
                    bad.lock()
                        .unwrap()
                        .push(format!("{key}: {}", String::from_utf8_lossy(&bytes)));
                }
            })
            .await
            .expect("subscriber");
        (c, sub)
    }
}

/// The topo-mapper's deltas as recorded on the test's session, without
/// the ones the test put there itself.
struct DeltaRecorder {
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    deltas: BTreeMap<u64, GraphDelta>,
}

impl DeltaRecorder {
    fn drain(&mut self, ledger: &Ledger) {
        while let Ok(Some(s)) = self.sub.try_recv() {
            let bytes = s.payload().to_bytes().to_vec();
            if ledger.delta_payloads.contains(&bytes) {
                continue;
            }
            match decode::<GraphDelta>(&bytes) {
                Ok(d) => {
                    self.deltas.entry(d.seq).or_insert(d);
                }
                Err(e) => panic!("the topo-mapper published a bad delta: {e}"),
            }
        }
    }

    fn list(&self) -> Vec<GraphDelta> {
        self.deltas.values().cloned().collect()
    }
}

struct Settled {
    graph: GraphSnapshot,
    deltas: Vec<GraphDelta>,
    likelihoods: Vec<PlaceLikelihoods>,
    collected: Collected,
    expected: Vec<NodeSemantics>,
}

/// Waits until the published map holds every node of the topo-mapper's
/// graph, every place with its likelihoods, and equals the offline model
/// on the recorded deltas and likelihoods.
async fn settle(
    hub: &zenoh::Session,
    robot: &Name,
    topo: &TopoNet,
    collector: &Collector,
    recorder: &mut DeltaRecorder,
    ledger: &Ledger,
) -> anyhow::Result<Settled> {
    let give_up = Instant::now() + GIVE_UP;
    loop {
        let graph = toponet_runtime::wire::fetch_snapshot(hub, robot)
            .await
            .map_err(|e| anyhow::anyhow!("snapshot: {e}"))?;
        recorder.drain(ledger);
        let likelihoods = fetch_likelihoods(hub, robot).await;
        let c = collector.snapshot();
        let all_deltas = (1..=graph.seq).all(|s| recorder.deltas.contains_key(&s));
        let complete = !graph.nodes.is_empty()
            && all_deltas
            && graph.nodes.iter().all(|n| {
                c.nodes.get(&n.id).is_some_and(|s| {
                    s.kind == n.kind
                        && (n.kind != NodeKind::Place
                            || (s.local.is_some() && likelihoods.iter().any(|l| l.place == n.id)))
                })
            });
        if complete {
            let deltas: Vec<GraphDelta> = recorder
                .list()
                .into_iter()
                .filter(|d| d.seq <= graph.seq)
                .collect();
            let expected = offline(topo, &deltas, &likelihoods, DECOMPOSITIONS);
            let equal = expected
                .iter()
                .all(|e| c.nodes.get(&e.id).is_some_and(|n| close(n, e)));
            if equal {
                return Ok(Settled {
                    graph,
                    deltas,
                    likelihoods,
                    collected: c,
                    expected,
                });
            }
        }
        anyhow::ensure!(
            Instant::now() < give_up,
            "the published map did not settle: {} of {} graph nodes published, deltas {}..={} recorded: {}",
            graph
                .nodes
                .iter()
                .filter(|n| c.nodes.contains_key(&n.id))
                .count(),
            graph.nodes.len(),
            1,
            graph.seq,
            all_deltas
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits until every service's health shows at least the rejections the
/// ledger expects since `before`, then records any difference as a problem.
async fn check_health(
    hub: &zenoh::Session,
    robot: &Name,
    before: &BTreeMap<String, Health>,
    ledger: &mut Ledger,
) -> BTreeMap<String, Health> {
    let give_up = Instant::now() + Duration::from_secs(30);
    loop {
        let now = health(hub, robot).await;
        let reached = ledger.rejected.iter().all(|(svc, want)| {
            now.get(svc).is_some_and(|h| {
                let got = diff(&h.rejected, before.get(svc).map(|b| &b.rejected));
                want.iter()
                    .all(|(r, &n)| got.get(r).copied().unwrap_or(0) >= n)
            })
        }) && ledger.counters.iter().all(|(svc, want)| {
            now.get(svc).is_some_and(|h| {
                let got = diff(&h.counters, before.get(svc).map(|b| &b.counters));
                want.iter()
                    .all(|(r, &n)| got.get(r).copied().unwrap_or(0) >= n)
            })
        });
        if reached || Instant::now() >= give_up {
            let services: BTreeSet<&String> = ledger.rejected.keys().chain(before.keys()).collect();
            let mut problems = Vec::new();
            for svc in services {
                let Some(h) = now.get(svc) else {
                    problems.push(format!("{svc}: no health report any more"));
                    continue;
                };
                let got = diff(&h.rejected, before.get(svc).map(|b| &b.rejected));
                let want = ledger.rejected.get(svc).cloned().unwrap_or_default();
                if got != want {
                    problems.push(format!("{svc}: rejected {got:?}, expected {want:?}"));
                }
                if let Some(want) = ledger.counters.get(svc) {
                    let got = diff(&h.counters, before.get(svc).map(|b| &b.counters));
                    for (c, &n) in want {
                        if got.get(c).copied().unwrap_or(0) < n {
                            problems.push(format!(
                                "{svc}: counter {c} rose by {:?}, expected at least {n}",
                                got.get(c)
                            ));
                        }
                    }
                }
            }
            for p in problems {
                ledger.problem(p);
            }
            return now;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Sends a query that must be refused with an error reply.
async fn expect_refused(
    hub: &zenoh::Session,
    key: &str,
    payload: Option<Vec<u8>>,
    what: &str,
    ledger: &mut Ledger,
) {
    let replies = get(hub, key, payload).await;
    ledger.case(key, what);
    match replies.as_slice() {
        [Err(_)] => {}
        other => ledger.problem(format!(
            "{key} {what}: expected one error reply, got {:?}",
            other
                .iter()
                .map(|r| r.as_ref().map(|b| b.len()))
                .collect::<Vec<_>>()
        )),
    }
}

#[allow(clippy::too_many_lines)]
#[tokio::test(flavor = "multi_thread")]
async fn garbage_on_every_key_is_rejected_and_the_map_stays_correct() {
    toponet_runtime::cli::init_tracing();
    let (_, topo, pipeline) = start_test_pipeline("bad-input", DECOMPOSITIONS)
        .await
        .unwrap();
    let templates: Vec<Template> = topo.templates().to_vec();
    let robot = pipeline.robot.clone();
    let hub = pipeline.hub.clone();
    let mut ledger = Ledger::default();
    let mut recorder = DeltaRecorder {
        sub: hub
            .declare_subscriber(keys::graph_delta(&robot))
            .await
            .unwrap(),
        deltas: BTreeMap::new(),
    };
    let (collector, _sub) = Collector::start(&hub, &robot).await.unwrap();
    let (public, _public_sub) = PublicCheck::start(&hub, &robot).await;

    let route = Route::first_of_floor(4).unwrap();
    let (map, trajectory) = (&route.map, &route.trajectory);
    let (mid, end) = (route.visit(PLACES_BEFORE), route.visit(PLACES));
    let mut laser = LaserSimulator::new(LaserConfig::default()).unwrap();
    let mut replayer = Replayer::new(&hub, &robot).await.unwrap();

    // 1. The robot's first stretch, settled.
    for i in 0..mid {
        replayer
            .publish(map, &mut laser, trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let first = settle(&hub, &robot, &topo, &collector, &mut recorder, &ledger)
        .await
        .unwrap();
    let s = first.graph.seq;
    let last = trajectory.samples[mid - 1];
    let (t, x, y) = (last.stamp, last.pose_true.x, last.pose_true.y);
    let before = health(&hub, &robot).await;
    for svc in [SI, TM, PW, AG] {
        assert!(before.contains_key(svc), "no health from {svc}: {before:?}");
    }
    let places: Vec<u64> = first
        .graph
        .nodes
        .iter()
        .filter(|n| n.kind == NodeKind::Place)
        .map(|n| n.id)
        .collect();
    let placeholder = first
        .graph
        .nodes
        .iter()
        .find(|n| n.kind == NodeKind::Placeholder)
        .map(|n| n.id)
        .expect("a placeholder after the first stretch");
    let max_id = first.graph.nodes.iter().map(|n| n.id).max().unwrap();
    eprintln!(
        "first stretch: {} nodes, delta {s}, last stamp {t:.2} at ({x:.2}, {y:.2})",
        first.graph.nodes.len()
    );

    // 2. Garbage on every key, the pipeline otherwise quiet.
    let mut rng = ChaCha8Rng::seed_from_u64(0x6bad);

    // robot/<r>/pose: both the scan-integrator and the topo-mapper read it.
    let key = keys::robot_pose(&robot);
    let pose_json = |stamp: f64, px: f64, py: f64| {
        encode_json(&PoseMessage::new(stamp, px, py, last.pose_true.theta))
    };
    let good = pose_json(t + 0.05, x, y);
    let mut oversized = String::from_utf8(good.clone()).unwrap();
    oversized.pop();
    oversized.push_str(&format!(",\"pad\":\"{}\"}}", "x".repeat(OVERSIZED)));
    let decode_garbage: Vec<(&str, Vec<u8>)> = vec![
        ("random bytes", random_bytes(&mut rng, 64)),
        ("empty", Vec::new()),
        ("truncated", truncated(&good)),
        ("oversized (8 MiB, unknown field)", oversized.into_bytes()),
        ("an array of three numbers", b"[1, 2, 3]".to_vec()),
        ("a JSON string", b"\"pose\"".to_vec()),
        (
            "a string stamp",
            br#"{"stamp":"now","x":0,"y":0,"theta":0}"#.to_vec(),
        ),
        (
            "a null x",
            format!(r#"{{"stamp":{t},"x":null,"y":{y},"theta":0}}"#).into_bytes(),
        ),
        (
            "x = 1e400 (infinite)",
            format!(r#"{{"stamp":{t},"x":1e400,"y":{y},"theta":0}}"#).into_bytes(),
        ),
        (
            "y = -1e400 (infinite)",
            format!(r#"{{"stamp":{t},"x":{x},"y":-1e400,"theta":0}}"#).into_bytes(),
        ),
        (
            "x = 2e6 (beyond 1e6 m)",
            format!(r#"{{"stamp":{t},"x":2e6,"y":{y},"theta":0}}"#).into_bytes(),
        ),
        (
            "a missing field",
            format!(r#"{{"stamp":{t},"x":{x},"y":{y}}}"#).into_bytes(),
        ),
        ("trailing garbage", [good.clone(), b"}}".to_vec()].concat()),
    ];
    for (what, bytes) in decode_garbage {
        put(&hub, &key, bytes, true).await;
        ledger.reject(&[SI, TM], "pose_decode");
        ledger.case(&key, what);
    }
    for (what, reason, bytes) in [
        (
            "a 1 km jump",
            "pose_jump",
            pose_json(t + 0.05, x + 1000.0, y),
        ),
        (
            "the jump goes on",
            "pose_jump",
            pose_json(t + 0.06, x + 1000.0, y),
        ),
        (
            "a 5 m jump in 0.05 s",
            "pose_jump",
            pose_json(t + 0.05, x, y + 5.0),
        ),
        (
            "a stamp 5 s back",
            "pose_out_of_order",
            pose_json(t - 5.0, x, y),
        ),
        (
            "the last stamp again",
            "pose_out_of_order",
            pose_json(t, x, y),
        ),
        (
            "a stamp 1e6 s ahead",
            "pose_stamp_gap",
            pose_json(t + 1e6, x, y),
        ),
    ] {
        put(&hub, &key, bytes, true).await;
        ledger.reject(&[SI, TM], reason);
        ledger.case(&key, what);
    }

    // robot/<r>/scan: the scan-integrator.
    let key = keys::robot_scan(&robot);
    let n = 360usize;
    let inc = std::f64::consts::TAU / n as f64;
    let scan =
        |stamp: f64| ScanMessage::new(stamp, -std::f64::consts::PI, inc, 10.0, vec![Some(2.0); n]);
    let good = encode_json(&scan(t));
    let scan_text = |stamp: f64,
                     angle_min: &str,
                     increment: &str,
                     range_max: &str,
                     ranges: &str| {
        format!(
            r#"{{"stamp":{stamp},"angle_min":{angle_min},"angle_increment":{increment},"range_max":{range_max},"ranges":{ranges}}}"#
        )
        .into_bytes()
    };
    let ranges = |r: &str| format!("[{}]", vec![r; n].join(","));
    let twos = ranges("2.0");
    let huge = ScanMessage::new(t, -3.0, 1e-6, 10.0, vec![Some(1.0); OVERSIZED / 4]);
    let decode_garbage: Vec<(&str, Vec<u8>)> = vec![
        ("random bytes", random_bytes(&mut rng, 256)),
        ("empty", Vec::new()),
        ("truncated", truncated(&good)),
        ("oversized (8 MiB of beams)", encode_json(&huge)),
        (
            "oversized (8 MiB of random bytes)",
            random_bytes(&mut rng, OVERSIZED),
        ),
        (
            "a string range",
            scan_text(t, "-3.14", &inc.to_string(), "10", r#"[1.0,"far",2.0]"#),
        ),
        (
            "a range of 1e400 (infinite)",
            scan_text(t, "-3.14", &inc.to_string(), "10", "[1.0,1e400,2.0]"),
        ),
        (
            "range_max 1e39 (beyond f32: infinite)",
            scan_text(t, "-3.14", &inc.to_string(), "1e39", &twos),
        ),
        (
            "a negative range_max",
            scan_text(t, "-3.14", &inc.to_string(), "-10", &twos),
        ),
        (
            "no ranges",
            scan_text(t, "-3.14", &inc.to_string(), "10", "[]"),
        ),
        (
            "a null stamp",
            scan_text(0.0, "-3.14", &inc.to_string(), "10", &twos)
                .pipe_replace("\"stamp\":0", "\"stamp\":null"),
        ),
        (
            "angle_min 1e400 (infinite)",
            scan_text(t, "1e400", &inc.to_string(), "10", &twos),
        ),
        (
            "360 beams 0.1 rad apart (5.7 turns)",
            scan_text(t, "-3.14", "0.1", "10", &twos),
        ),
        (
            "360 beams 0 rad apart",
            scan_text(t, "-3.14", "0", "10", &twos),
        ),
        (
            "angle_min 1e300",
            scan_text(t, "1e300", &inc.to_string(), "10", &twos),
        ),
    ];
    for (what, bytes) in decode_garbage {
        put(&hub, &key, bytes, true).await;
        ledger.reject(&[SI], "scan_decode");
        ledger.case(&key, what);
    }
    for (what, reason, m) in [
        ("the last scan's stamp again", "scan_out_of_order", scan(t)),
        ("a stamp 3 s back", "scan_out_of_order", scan(t - 3.0)),
        ("a stamp 1e6 s ahead", "scan_stamp_ahead", scan(t + 1e6)),
    ] {
        put(&hub, &key, encode_json(&m), true).await;
        ledger.reject(&[SI], reason);
        ledger.case(&key, what);
    }

    // toponet/<r>/graph/delta: the place-worker and the aggregator.
    let key = keys::graph_delta(&robot);
    let genuine = encode(first.deltas.last().expect("a delta"));
    let grid = || Some(vec![1u8; POLAR_CELLS]);
    let place =
        |id: u64, polar: Option<Vec<u8>>| NodeRecord::new(id, NodeKind::Place, x, y, t, polar);
    // The mapper's graph (its deltas are numbered and its ids unique only in it).
    let g = first.graph.graph_epoch;
    let delta = |seq: u64, nodes: Vec<NodeRecord>, edges: Vec<(u64, u64)>| {
        encode(&GraphDelta::new(g, seq, t, nodes, Vec::new(), edges))
    };
    let (a, b) = (places[0], places[1]);
    let decode_garbage: Vec<(&str, Vec<u8>)> = vec![
        ("random bytes", random_frame(&mut rng, 300)),
        ("empty", Vec::new()),
        ("one byte", vec![PROTOCOL_VERSION]),
        ("truncated", truncated(&genuine)),
        ("a wrong protocol version", wrong_version(&genuine)),
        (
            "a wrong message kind",
            wrong_kind(&genuine, MessageKind::PlaceLikelihoods),
        ),
        (
            "oversized (8 MiB trailing)",
            with_trailing(&genuine, OVERSIZED),
        ),
        (
            "a polar grid of 1000 cells",
            delta(s + 1, vec![place(max_id + 1, Some(vec![1; 1000]))], vec![]),
        ),
        (
            "a polar grid of 1177 cells",
            delta(
                s + 1,
                vec![place(max_id + 1, Some(vec![1; POLAR_CELLS + 1]))],
                vec![],
            ),
        ),
        (
            "a polar cell state 9",
            delta(
                s + 1,
                vec![place(max_id + 1, Some(vec![9; POLAR_CELLS]))],
                vec![],
            ),
        ),
        (
            "a place without a grid",
            delta(s + 1, vec![place(max_id + 1, None)], vec![]),
        ),
        (
            "a placeholder with a grid",
            delta(
                s + 1,
                vec![NodeRecord::new(
                    max_id + 1,
                    NodeKind::Placeholder,
                    x,
                    y,
                    t,
                    grid(),
                )],
                vec![],
            ),
        ),
        (
            "a NaN node position",
            delta(
                s + 1,
                vec![NodeRecord::new(
                    max_id + 1,
                    NodeKind::Place,
                    f64::NAN,
                    y,
                    t,
                    grid(),
                )],
                vec![],
            ),
        ),
        (
            "an infinite stamp",
            encode(&GraphDelta::new(
                g,
                s + 1,
                f64::INFINITY,
                vec![],
                vec![],
                vec![(a, b)],
            )),
        ),
        (
            "an edge (b, a)",
            delta(s + 1, vec![], vec![(b.max(a), b.min(a))]),
        ),
        ("an edge (a, a)", delta(s + 1, vec![], vec![(a, a)])),
        (
            "an edge listed twice",
            delta(
                s + 1,
                vec![],
                vec![(a.min(b), a.max(b)), (a.min(b), a.max(b))],
            ),
        ),
        (
            "a node listed twice",
            delta(
                s + 1,
                vec![place(max_id + 1, grid()), place(max_id + 1, grid())],
                vec![],
            ),
        ),
        ("seq 0", delta(0, vec![], vec![])),
        (
            "graph epoch 0",
            encode(&GraphDelta::new(0, s + 1, t, vec![], vec![], vec![])),
        ),
    ];
    for (what, bytes) in decode_garbage {
        ledger.delta_payloads.insert(bytes.clone());
        put(&hub, &key, bytes, false).await;
        ledger.reject(&[PW, AG], "delta_decode");
        ledger.case(&key, what);
    }
    for (what, reason, bytes) in [
        (
            "the next seq, a new place with an edge to a missing node",
            Some("delta_invalid"),
            delta(
                s + 1,
                vec![place(max_id + 100, grid())],
                vec![(max_id + 100, max_id + 200)],
            ),
        ),
        (
            "the next seq, an edge between a known and a missing node",
            Some("delta_invalid"),
            delta(s + 1, vec![], vec![(a, max_id + 300)]),
        ),
        (
            "a seq 1000 ahead of the mapper's graph",
            Some("delta_seq_ahead"),
            delta(s + 1000, vec![place(max_id + 400, grid())], vec![]),
        ),
        (
            "a stale seq with a bogus place",
            None,
            delta(s, vec![place(max_id + 500, grid())], vec![]),
        ),
    ] {
        ledger.delta_payloads.insert(bytes.clone());
        put(&hub, &key, bytes, false).await;
        match reason {
            Some(r) => ledger.reject(&[PW, AG], r),
            None => ledger.count(&[PW, AG], "deltas_duplicate"),
        }
        ledger.case(&key, what);
    }
    // A delta of a graph the mapper is not growing (a late one of an old
    // graph): the mapper's snapshot says so; dropped and counted, and it
    // moves nobody onto that graph.
    for (what, bytes) in [
        (
            "the next seq of another graph, reusing an id",
            encode(&GraphDelta::new(
                g ^ 1,
                s + 1,
                t,
                vec![place(a, grid())],
                vec![],
                vec![],
            )),
        ),
        (
            "delta 1 of another graph",
            encode(&GraphDelta::new(
                g.wrapping_add(7).max(1),
                1,
                t,
                vec![place(1, grid())],
                vec![],
                vec![],
            )),
        ),
    ] {
        ledger.delta_payloads.insert(bytes.clone());
        put(&hub, &key, bytes, false).await;
        ledger.count(&[PW, AG], "deltas_other_graph");
        ledger.case(&key, what);
    }

    // toponet/<r>/likelihood/<place>: the aggregator.
    let c = topo.num_classes();
    let genuine_l = first
        .likelihoods
        .iter()
        .find(|l| l.place == a)
        .expect("likelihoods of a place")
        .clone();
    let genuine = encode(&genuine_l);
    let lik = |place: u64, values: Vec<f64>| encode(&PlaceLikelihoods::new(place, g, s, t, values));
    let mut nan = genuine_l.log_likelihoods.clone();
    nan[1] = f64::NAN;
    let mut plus_inf = genuine_l.log_likelihoods.clone();
    plus_inf[0] = f64::INFINITY;
    let decode_garbage: Vec<(&str, u64, Vec<u8>)> = vec![
        ("random bytes", a, random_frame(&mut rng, 100)),
        ("empty", a, Vec::new()),
        ("truncated", a, truncated(&genuine)),
        ("a wrong protocol version", a, wrong_version(&genuine)),
        (
            "a wrong message kind",
            a,
            wrong_kind(&genuine, MessageKind::GraphDelta),
        ),
        (
            "oversized (8 MiB trailing)",
            a,
            with_trailing(&genuine, OVERSIZED),
        ),
        (
            "oversized (1 Mi classes)",
            a,
            lik(a, vec![-1.0; OVERSIZED / 8]),
        ),
        ("one class", a, lik(a, vec![-1.0])),
        ("65 classes", a, lik(a, vec![-1.0; 65])),
        ("a NaN value", a, lik(a, nan)),
        ("a +inf value", a, lik(a, plus_inf)),
        ("every value -inf", a, lik(a, vec![f64::NEG_INFINITY; c])),
        ("values of 1e300", a, lik(a, vec![1e300; c])),
        ("values of -1e300", a, lik(a, vec![-1e300; c])),
        (
            "graph epoch 0",
            a,
            encode(&PlaceLikelihoods::new(a, 0, s, t, vec![-1.0; c])),
        ),
        (
            "a NaN stamp",
            a,
            encode(&PlaceLikelihoods::new(a, g, s, f64::NAN, vec![-1.0; c])),
        ),
    ];
    for (what, id, bytes) in decode_garbage {
        put(&hub, &keys::likelihood(&robot, id), bytes, false).await;
        ledger.reject(&[AG], "likelihood_decode");
        ledger.case("toponet/<r>/likelihood/<place>", what);
    }
    for (what, reason, k, bytes) in [
        (
            "5 classes for the model's 6",
            "likelihood_invalid",
            keys::likelihood(&robot, a),
            lik(a, vec![-1.0; c - 1]),
        ),
        (
            "7 classes for the model's 6",
            "likelihood_invalid",
            keys::likelihood(&robot, a),
            lik(a, vec![-1.0; c + 1]),
        ),
        (
            "place a's values on place b's key",
            "likelihood_key",
            keys::likelihood(&robot, b),
            lik(a, vec![-1.0; c]),
        ),
        (
            "a key that is no node id",
            "likelihood_key",
            format!("toponet/{robot}/likelihood/first"),
            lik(a, vec![-1.0; c]),
        ),
    ] {
        put(&hub, &k, bytes, false).await;
        ledger.reject(&[AG], reason);
        ledger.case("toponet/<r>/likelihood/<place>", what);
    }
    for (what, id) in [
        (
            "values for a placeholder (kept until it is a place)",
            placeholder,
        ),
        (
            "values for a node the graph does not have (kept until it does)",
            max_id + 10_000,
        ),
    ] {
        let mut v = vec![-50.0; c];
        v[0] = -0.5;
        put(&hub, &keys::likelihood(&robot, id), lik(id, v), false).await;
        ledger.count(&[AG], "likelihoods_deferred");
        ledger.case("toponet/<r>/likelihood/<place>", what);
    }
    {
        // A place of another graph with the same id as place a.
        let mut v = vec![-50.0; c];
        v[1] = -0.5;
        let other = encode(&PlaceLikelihoods::new(a, g ^ 1, s, t, v));
        put(&hub, &keys::likelihood(&robot, a), other, false).await;
        ledger.count(&[AG], "likelihoods_other_graph");
        ledger.case(
            "toponet/<r>/likelihood/<place>",
            "values of place a of another graph",
        );
    }

    // toponet/<r>/polar: the scan-integrator's queryable.
    let key = keys::polar(&robot);
    let genuine = encode(&PolarRequest::new(x, y, 1.0, t));
    let bad_polar: Vec<(&str, Option<Vec<u8>>)> = vec![
        ("no payload", None),
        ("random bytes", Some(random_frame(&mut rng, 40))),
        ("truncated", Some(truncated(&genuine))),
        ("a wrong protocol version", Some(wrong_version(&genuine))),
        (
            "a wrong message kind",
            Some(wrong_kind(&genuine, MessageKind::PolarReply)),
        ),
        (
            "oversized (8 MiB trailing)",
            Some(with_trailing(&genuine, OVERSIZED)),
        ),
        (
            "a NaN x",
            Some(encode(&PolarRequest::new(f64::NAN, y, 1.0, t))),
        ),
        (
            "x = 1e300",
            Some(encode(&PolarRequest::new(1e300, y, 1.0, t))),
        ),
        (
            "y = -1e18",
            Some(encode(&PolarRequest::new(x, -1e18, 1.0, t))),
        ),
        (
            "a patch of 50 m",
            Some(encode(&PolarRequest::new(x, y, 50.0, t))),
        ),
        (
            "a negative patch",
            Some(encode(&PolarRequest::new(x, y, -1.0, t))),
        ),
        (
            "an infinite min_stamp",
            Some(encode(&PolarRequest::new(x, y, 1.0, f64::INFINITY))),
        ),
    ];
    for (what, payload) in bad_polar {
        let reason = if payload.is_none() {
            "polar_request_empty"
        } else {
            "polar_request_decode"
        };
        expect_refused(&hub, &key, payload, what, &mut ledger).await;
        ledger.reject(&[SI], reason);
    }

    // toponet/eval/<template>/<worker>: each family's worker.
    let mut spn_rng = ChaCha8Rng::seed_from_u64(11);
    for &tpl in &templates {
        let svc = worker_service(tpl);
        let family = Name::new(tpl.name()).unwrap();
        let key = keys::eval(&family, &Name::new("w0").unwrap());
        let n = tpl.size() as u32;
        let per = tpl.size() * c;
        let values = |parts: usize, rng: &mut ChaCha8Rng| -> Vec<f64> {
            (0..parts * per)
                .map(|_| rng.random_range(-8.0..-0.5))
                .collect()
        };
        let batch = |values: Vec<f64>| PartBatch::new(7, family.clone(), c as u32, n, values);
        let genuine = encode(&batch(values(3, &mut spn_rng)));
        let with = |f: &dyn Fn(&mut PartBatch)| {
            let mut b = batch(vec![-1.0; 2 * per]);
            f(&mut b);
            encode(&b)
        };
        let other = Template::ALL
            .into_iter()
            .find(|o| o.size() == tpl.size() && *o != tpl);
        let mut refused: Vec<(String, &str, Option<Vec<u8>>)> = vec![
            ("no payload".into(), "batch_empty", None),
            (
                "random bytes".into(),
                "batch_decode",
                Some(random_frame(&mut rng, 500)),
            ),
            (
                "truncated".into(),
                "batch_decode",
                Some(truncated(&genuine)),
            ),
            (
                "a wrong protocol version".into(),
                "batch_decode",
                Some(wrong_version(&genuine)),
            ),
            (
                "a wrong message kind".into(),
                "batch_decode",
                Some(wrong_kind(&genuine, MessageKind::PartResults)),
            ),
            (
                "oversized (8 MiB trailing)".into(),
                "batch_decode",
                Some(with_trailing(&genuine, OVERSIZED)),
            ),
            (
                "values not a whole number of parts".into(),
                "batch_decode",
                Some(with(&|b| b.log_values.push(-1.0))),
            ),
            (
                "a NaN value".into(),
                "batch_decode",
                Some(with(&|b| b.log_values[0] = f64::NAN)),
            ),
            (
                "a +inf value".into(),
                "batch_decode",
                Some(with(&|b| b.log_values[0] = f64::INFINITY)),
            ),
            (
                "values of 1e300".into(),
                "batch_decode",
                Some(with(&|b| b.log_values.fill(1e300))),
            ),
            (
                "clamps of the wrong length".into(),
                "batch_decode",
                Some(with(&|b| b.clamps = vec![0; 3])),
            ),
            (
                "a clamp out of range".into(),
                "batch_decode",
                Some(with(&|b| b.clamps = vec![c as u32; 2 * tpl.size()])),
            ),
            (
                "one class".into(),
                "batch_decode",
                Some(with(&|b| b.classes = 1)),
            ),
            (
                "0 nodes per part".into(),
                "batch_decode",
                Some(with(&|b| b.nodes_per_part = 0)),
            ),
            (
                "17 nodes per part".into(),
                "batch_decode",
                Some(with(&|b| {
                    b.nodes_per_part = 17;
                    b.log_values = vec![-1.0; 17 * c]
                })),
            ),
            (
                "a template name that is no key segment".into(),
                "batch_decode",
                Some(genuine_with_name(&genuine, tpl.name(), "a/b")),
            ),
            (
                "an unknown template".into(),
                "batch_invalid",
                Some(with(&|b| b.template = Name::new("bogus").unwrap())),
            ),
            (
                "one node too many per part".into(),
                "batch_invalid",
                Some(with(&|b| {
                    b.nodes_per_part = n + 1;
                    b.log_values = vec![-1.0; 2 * (tpl.size() + 1) * c]
                })),
            ),
            (
                "5 classes for the model's 6".into(),
                "batch_invalid",
                Some(with(&|b| {
                    b.classes = c as u32 - 1;
                    b.log_values = vec![-1.0; 2 * tpl.size() * (c - 1)]
                })),
            ),
        ];
        if let Some(o) = other {
            refused.push((
                format!("the {o} template's parts"),
                "batch_invalid",
                Some(with(&|b| b.template = Name::new(o.name()).unwrap())),
            ));
        }
        for (what, reason, payload) in refused {
            expect_refused(&hub, &key, payload, &what, &mut ledger).await;
            ledger.reject(&[&svc], reason);
        }
        // Valid but extreme: answered, with results that decode.
        for (what, b) in [
            ("no parts", batch(Vec::new())),
            (
                "a slot whose values are all -inf",
                batch({
                    let mut v = values(2, &mut spn_rng);
                    v[..c].fill(f64::NEG_INFINITY);
                    v
                }),
            ),
        ] {
            let replies = get(&hub, &key, Some(encode(&b))).await;
            ledger.case(&key, what);
            match replies.as_slice() {
                [Ok(r)] => match decode::<PartResults>(r) {
                    Ok(r) if r.log_value.len() == b.len() => {}
                    other => ledger.problem(format!("{key} {what}: results {other:?}")),
                },
                other => ledger.problem(format!("{key} {what}: replies {other:?}")),
            }
        }
    }

    // Queryables that take no payload answer as usual whatever it holds.
    for (key, what) in [
        (keys::graph_snapshot(&robot), "snapshot"),
        (keys::likelihood_all(&robot), "likelihoods"),
        (keys::semantic_all(&robot), "semantic map"),
        (
            keys::semantic_health(&robot, &Name::new(AG).unwrap()),
            "health",
        ),
    ] {
        let replies = get(&hub, &key, Some(random_bytes(&mut rng, 1000))).await;
        ledger.case(&key, "a query with 1000 random bytes of payload");
        let decoded = !replies.is_empty()
            && replies.iter().all(|r| match r {
                Ok(b) => match what {
                    "snapshot" => decode::<GraphSnapshot>(b).is_ok_and(|g| g.seq == s),
                    "likelihoods" => decode::<PlaceLikelihoods>(b).is_ok(),
                    _ => serde_json_ok(b),
                },
                Err(_) => false,
            });
        if !decoded {
            ledger.problem(format!(
                "{key}: a query with a garbage payload got {replies:?}"
            ));
        }
    }

    // The mapper's history: bad parameters get an error reply and a count;
    // a start past the end gets no deltas; `from=1` gets all of them, in order.
    for params in ["from=abc", "from=-1", "till=3", "from=1;x"] {
        let key = format!("{}?{params}", keys::graph_history(&robot));
        let replies = get(&hub, &key, None).await;
        ledger.case(
            &keys::graph_history(&robot),
            &format!("parameters {params:?}"),
        );
        ledger.reject(&[TM], "history_query");
        if !matches!(replies.as_slice(), [Err(_)]) {
            ledger.problem(format!("{key}: got {replies:?}"));
        }
    }
    let key = format!("{}?from={}", keys::graph_history(&robot), s + 1);
    ledger.case(&keys::graph_history(&robot), "a start past the last delta");
    let replies = get(&hub, &key, None).await;
    if !replies.is_empty() {
        ledger.problem(format!("{key}: got {} replies", replies.len()));
    }
    match toponet_runtime::wire::fetch_history(&hub, &robot, 1).await {
        Ok(h) if h.len() as u64 == s => {}
        other => ledger.problem(format!("the whole history: {other:?}")),
    }

    // Worker tokens: one that names no worker is refused; a worker that
    // has a token but no queryable only costs re-sends.
    let _bad_token = hub
        .liveliness()
        .declare_token("toponet/workers/no-worker-segment")
        .await
        .unwrap();
    ledger.reject(&[AG], "worker_token");
    ledger.case("toponet/workers/**", "a token without a worker segment");
    let ghost_family = Name::new(templates[0].name()).unwrap();
    let _ghost = hub
        .liveliness()
        .declare_token(keys::worker_token(
            &ghost_family,
            &Name::new("a-ghost").unwrap(),
        ))
        .await
        .unwrap();
    ledger.case("toponet/workers/**", "a worker token without a queryable");

    // Every rejection counted under its reason, nothing else rejected.
    let after = check_health(&hub, &robot, &before, &mut ledger).await;

    // 3. Everyone is still alive: health goes on and queryables answer right.
    tokio::time::sleep(Duration::from_millis(100)).await;
    let later = health(&hub, &robot).await;
    for (svc, h) in &after {
        if !later.get(svc).is_some_and(|l| l.uptime_s > h.uptime_s) {
            ledger.problem(format!("{svc}: health stopped after the garbage"));
        }
    }
    match get(
        &hub,
        &keys::polar(&robot),
        Some(encode(&PolarRequest::new(x, y, 1.0, t))),
    )
    .await
    .as_slice()
    {
        [Ok(r)] if decode::<PolarReply>(r).is_ok() => {}
        other => ledger.problem(format!("a valid polar query got {other:?}")),
    }
    for &tpl in &templates {
        let family = Name::new(tpl.name()).unwrap();
        let key = keys::eval(&family, &Name::new("w0").unwrap());
        let values: Vec<f64> = (0..4 * tpl.size() * c)
            .map(|_| spn_rng.random_range(-8.0..-0.5))
            .collect();
        let b = PartBatch::new(9, family, c as u32, tpl.size() as u32, values.clone());
        let local = evaluate_parts(
            topo.spn(tpl).unwrap(),
            &template_spn::PartBatch {
                template: tpl,
                num_classes: c as u32,
                log_values: values,
                clamps: Vec::new(),
                outputs: PartOutputs::ALL,
            },
        )
        .unwrap();
        match get(&hub, &key, Some(encode(&b))).await.as_slice() {
            [Ok(r)] => match decode::<PartResults>(r) {
                Ok(r)
                    if r.batch == 9
                        && r.log_value.len() == 4
                        && r.log_value
                            .iter()
                            .zip(&local.log_value)
                            .all(|(a, b)| (a - b).abs() < 1e-9)
                        && r.mpe_assignment == local.mpe_assignment => {}
                other => ledger.problem(format!("{key}: a valid batch got {other:?}")),
            },
            other => ledger.problem(format!("{key}: a valid batch got {other:?}")),
        }
    }

    // 4. The robot goes on; the finished map is whole and right.
    for i in mid..end {
        replayer
            .publish(map, &mut laser, trajectory, i)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    match settle(&hub, &robot, &topo, &collector, &mut recorder, &ledger).await {
        Ok(done) => {
            let graph_ids: BTreeSet<u64> = done.graph.nodes.iter().map(|n| n.id).collect();
            let published: BTreeSet<u64> = done.collected.nodes.keys().copied().collect();
            if graph_ids != published {
                ledger.problem(format!(
                    "published nodes {:?} are not the graph's {:?}",
                    published.difference(&graph_ids).collect::<Vec<_>>(),
                    graph_ids.difference(&published).collect::<Vec<_>>()
                ));
            }
            if done.graph.nodes.len() <= first.graph.nodes.len() {
                ledger.problem("the graph did not grow after the garbage");
            }
            for e in &done.expected {
                if !done.collected.nodes.get(&e.id).is_some_and(|n| close(n, e)) {
                    ledger.problem(format!("node {} differs from the offline model", e.id));
                }
            }
            // No node away from where the robot went (a jump would make one).
            for n in &done.graph.nodes {
                let near = trajectory.samples[..end]
                    .iter()
                    .any(|s| (s.pose_true.x - n.x).hypot(s.pose_true.y - n.y) < 1.5);
                if !near {
                    ledger.problem(format!(
                        "node {} at ({:.1}, {:.1}) is off the trajectory",
                        n.id, n.x, n.y
                    ));
                }
            }
            // The aggregator's graph is the topo-mapper's.
            match get(&hub, &keys::semantic_graph(&robot), None)
                .await
                .as_slice()
            {
                [Ok(b)] => match decode_json::<GraphView>(b) {
                    Ok(v) => {
                        let nodes: BTreeSet<u64> = v.nodes.iter().map(|n| n.id).collect();
                        let mut edges = done.graph.edges.clone();
                        edges.sort_unstable();
                        if nodes != graph_ids || v.edges != edges {
                            ledger.problem("the published graph is not the topo-mapper's");
                        }
                    }
                    Err(e) => ledger.problem(format!("published graph: {e}")),
                },
                other => ledger.problem(format!("published graph: {other:?}")),
            }
            let placeholders_with_local = done
                .collected
                .nodes
                .values()
                .filter(|n| n.kind == NodeKind::Placeholder && n.local.is_some())
                .count();
            if placeholders_with_local > 0 {
                ledger.problem(format!(
                    "{placeholders_with_local} placeholders have local values"
                ));
            }
            eprintln!(
                "finished map: {} nodes, {} places, {} deltas",
                done.graph.nodes.len(),
                done.likelihoods.len(),
                done.deltas.len()
            );
        }
        Err(e) => ledger.problem(format!("after the garbage: {e}")),
    }
    let bad_public = public.bad.lock().unwrap().clone();
    if !bad_public.is_empty() {
        ledger.problem(format!(
            "public messages that do not decode: {bad_public:?}"
        ));
    }
    let final_health = health(&hub, &robot).await;
    if let Some(h) = final_health.get(AG)
        && h.counters.get("shards_resent").copied().unwrap_or(0) == 0
    {
        ledger.problem("the aggregator never re-sent a shard meant for the ghost worker");
    }

    // Every service ends cleanly: none panicked or returned an error.
    match tokio::time::timeout(Duration::from_secs(60), pipeline.stop()).await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => ledger.problem(format!("a service failed: {e:#}")),
        Err(_) => ledger.problem("the services did not stop"),
    }
    for (key, cases) in &ledger.cases {
        eprintln!("{key}: {} cases: {}", cases.len(), cases.join("; "));
    }
    assert!(
        ledger.problems.is_empty(),
        "{} problems:\n{}",
        ledger.problems.len(),
        ledger.problems.join("\n")
    );
}

fn serde_json_ok(b: &[u8]) -> bool {
    decode_json::<NodeSemantics>(b).is_ok()
        || decode_json::<Novelty>(b).is_ok()
        || decode_json::<GraphView>(b).is_ok()
        || decode_json::<Health>(b).is_ok()
}

/// `frame` (a part batch of template `name`) with the name replaced by
/// `new`, a string that is no valid name (postcard: varint length, bytes).
fn genuine_with_name(frame: &[u8], name: &str, new: &str) -> Vec<u8> {
    let mut old = vec![name.len() as u8];
    old.extend_from_slice(name.as_bytes());
    let at = frame
        .windows(old.len())
        .position(|w| w == old.as_slice())
        .expect("the name in the frame");
    let mut out = frame[..at].to_vec();
    out.push(new.len() as u8);
    out.extend_from_slice(new.as_bytes());
    out.extend_from_slice(&frame[at + old.len()..]);
    out
}

trait PipeReplace {
    fn pipe_replace(self, from: &str, to: &str) -> Vec<u8>;
}

impl PipeReplace for Vec<u8> {
    fn pipe_replace(self, from: &str, to: &str) -> Vec<u8> {
        String::from_utf8(self)
            .expect("JSON text")
            .replacen(from, to, 1)
            .into_bytes()
    }
}
