//! The whole TopoNet in one process, for end-to-end tests and the demo:
//! every service started on loopback Zenoh sessions (peer mode, multicast
//! scouting off, explicit endpoints), a robot replayed into it, and the
//! public output collected.
//!
//! # Layout
//!
//! - [`Pipeline`]: starts, waits for, kills and stops the services.
//! - [`Replayer`]: publishes a trajectory's poses and simulated scans.
//! - [`Collector`]: follows `semantic/<robot>/**` and times each place.
//! - [`score`]: the published map against ground truth, beside the
//!   offline model on the same graph.

#![deny(missing_docs)]

pub mod score;

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use toponet_mapping::{FloorMap, LaserSimulator, Trajectory};
use toponet_proto::{
    GraphSnapshot, Name, NodeKind, NodeSemantics, Novelty, PoseMessage, ScanMessage, keys,
};
use toponet_runtime::wire::{fetch_snapshot, wait_for_queryable, wait_for_subscribers};
use toponet_runtime::{SessionConfig, open_session, shutdown_of};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

/// How to start a pipeline.
#[derive(Clone, Debug)]
pub struct PipelineConfig {
    /// Robot name.
    pub robot: String,
    /// Endpoint the hub session listens on.
    pub listen: String,
    /// Place model file.
    pub place_model: PathBuf,
    /// TopoNet model file.
    pub topo_model: PathBuf,
    /// Template families to run workers for.
    pub templates: Vec<String>,
    /// Workers per family.
    pub workers_per_family: usize,
    /// Decompositions in the aggregator.
    pub decompositions: usize,
    /// The seed of the aggregator's decompositions (`toponet demo
    /// --toponet-seed`; the aggregator's own default is 0).
    pub decomposition_seed: u64,
    /// Give every service its own session connected to the hub (else all share the hub's).
    pub separate_sessions: bool,
    /// The topo-mapper's graph log (none: in memory only).
    pub graph_log: Option<PathBuf>,
    /// The aggregator's place-value scale and decomposition temperature.
    pub calibration: score::Calibration,
    /// The points around each new place it is also seen from (the
    /// topo-mapper's `place_views`).
    pub place_views: toponet_mapping::ViewRing,
}

struct Service {
    name: String,
    stop: watch::Sender<bool>,
    task: JoinHandle<Result<(), toponet_runtime::RuntimeError>>,
    session: zenoh::Session,
}

/// Every service of one robot, running in this process.
pub struct Pipeline {
    /// The hub session (listening on the configured endpoint).
    pub hub: zenoh::Session,
    /// The robot.
    pub robot: Name,
    config: PipelineConfig,
    services: Vec<Service>,
}

/// A free TCP port on 127.0.0.1 (bound and released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

impl Pipeline {
    /// Starts every service and waits until each is reachable.
    pub async fn start(config: PipelineConfig) -> anyhow::Result<Self> {
        let robot = Name::new(config.robot.clone())?;
        let hub = open_session(&SessionConfig {
            listen: vec![config.listen.clone()],
            ..SessionConfig::default()
        })
        .await?;
        let mut p = Pipeline {
            hub,
            robot,
            config: config.clone(),
            services: Vec::new(),
        };
        for name in ["scan-integrator", "topo-mapper", "place-worker"] {
            p.start_service(name).await?;
        }
        for t in &config.templates {
            for k in 0..config.workers_per_family {
                p.start_worker(t, k).await?;
            }
        }
        p.start_service("aggregator").await?;
        p.wait_ready().await?;
        Ok(p)
    }

    /// Starts service `name` (again, after [`Pipeline::kill`]): one of
    /// `scan-integrator`, `topo-mapper`, `place-worker`, `aggregator`, or a
    /// template worker `worker-<template>-w<k>`. A robot's service other
    /// than the first robot's is named `<service>@<robot>`.
    pub async fn start_service(&mut self, name: &str) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.services.iter().all(|s| s.name != name),
            "{name} is running already"
        );
        let (service, r) = match name.split_once('@') {
            Some((service, robot)) => (service, Name::new(robot)?.as_str().to_string()),
            None => (name, self.config.robot.clone()),
        };
        let graph_log = self.config.graph_log.as_ref().map(|p| {
            if r == self.config.robot {
                p.clone()
            } else {
                let file = p.file_name().map(|f| f.to_string_lossy().into_owned());
                p.with_file_name(format!("{r}-{}", file.unwrap_or_default()))
            }
        });
        const ROBOT_SERVICES: [&str; 4] = [
            "scan-integrator",
            "topo-mapper",
            "place-worker",
            "aggregator",
        ];
        if !ROBOT_SERVICES.contains(&service) {
            // A template worker opens its own session.
            let worker = service
                .strip_prefix("worker-")
                .and_then(|w| w.rsplit_once("-w"))
                .and_then(|(t, k)| Some((t.to_string(), k.parse::<usize>().ok()?)));
            let Some((template, k)) = worker else {
                anyhow::bail!("no service {name}");
            };
            return self.start_worker(&template, k).await;
        }
        let s = self.session().await?;
        match service {
            "scan-integrator" => self.spawn(name, s.clone(), |stop| {
                toponet_scan_integrator::run(
                    s,
                    toponet_scan_integrator::Config {
                        robot: r,
                        ..Default::default()
                    },
                    stop,
                )
            }),
            "topo-mapper" => {
                let cfg = toponet_topo_mapper::Config {
                    robot: r,
                    graph_log,
                    place_views: self.config.place_views,
                    ..Default::default()
                };
                self.spawn(name, s.clone(), |stop| {
                    toponet_topo_mapper::run(s, cfg, stop)
                })
            }
            "place-worker" => {
                let cfg = toponet_place_worker::Config {
                    robot: r,
                    model: self.config.place_model.clone(),
                    ..Default::default()
                };
                self.spawn(name, s.clone(), |stop| {
                    toponet_place_worker::run(s, cfg, stop)
                })
            }
            "aggregator" => {
                let cfg = toponet_aggregator::Config {
                    robot: r,
                    model: self.config.topo_model.clone(),
                    decompositions: self.config.decompositions,
                    seed: self.config.decomposition_seed,
                    place_value_scale: self.config.calibration.place_value_scale,
                    decomposition_temperature: self.config.calibration.decomposition_temperature,
                    decomposition_pooling: self.config.calibration.decomposition_pooling,
                    context_rounds: self.config.calibration.context_rounds,
                    context_damping: self.config.calibration.context_damping,
                    ..Default::default()
                };
                self.spawn(name, s.clone(), |stop| {
                    toponet_aggregator::run(s, cfg, stop)
                })
            }
            _ => unreachable!("template workers are started above"),
        }
        Ok(())
    }

    /// Starts the per-robot services of another robot (scan-integrator,
    /// topo-mapper, place-worker, aggregator, named `<service>@<robot>`),
    /// sharing this pipeline's template workers, and waits until they answer.
    pub async fn add_robot(&mut self, robot: &str) -> anyhow::Result<Name> {
        let name = Name::new(robot)?;
        for service in [
            "scan-integrator",
            "topo-mapper",
            "place-worker",
            "aggregator",
        ] {
            self.start_service(&format!("{service}@{robot}")).await?;
        }
        wait_for_services(&self.hub, &name, &self.config.templates, 1).await?;
        Ok(name)
    }

    async fn session(&self) -> anyhow::Result<zenoh::Session> {
        if self.config.separate_sessions {
            // Peers do not route for each other: each listens on its own
            // loopback port, and gossip through the hub meshes them.
            Ok(open_session(&SessionConfig {
                listen: vec![format!("tcp/127.0.0.1:{}", free_port())],
                connect: vec![self.config.listen.clone()],
                ..SessionConfig::default()
            })
            .await?)
        } else {
            Ok(self.hub.clone())
        }
    }

    fn spawn<F, Fut>(&mut self, name: &str, session: zenoh::Session, f: F)
    where
        F: FnOnce(std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send>>) -> Fut,
        Fut: std::future::Future<Output = Result<(), toponet_runtime::RuntimeError>>
            + Send
            + 'static,
    {
        let (tx, rx) = watch::channel(false);
        let task = tokio::spawn(f(Box::pin(shutdown_of(rx))));
        self.services.push(Service {
            name: name.into(),
            stop: tx,
            task,
            session,
        });
    }

    /// Starts worker `k` of family `template` (named `w<k>`).
    pub async fn start_worker(&mut self, template: &str, k: usize) -> anyhow::Result<()> {
        let s = self.session().await?;
        let cfg = toponet_template_worker::Config {
            robot: self.config.robot.clone(),
            template: template.into(),
            worker_id: Some(format!("w{k}")),
            model: self.config.topo_model.clone(),
            ..Default::default()
        };
        self.spawn(&format!("worker-{template}-w{k}"), s.clone(), |stop| {
            toponet_template_worker::run(s, cfg, stop)
        });
        Ok(())
    }

    async fn wait_ready(&self) -> anyhow::Result<()> {
        wait_for_services(
            &self.hub,
            &self.robot,
            &self.config.templates,
            self.config.workers_per_family,
        )
        .await
    }

    /// Stops the service `name` (its session too, if it has its own).
    pub async fn kill(&mut self, name: &str) -> anyhow::Result<()> {
        let i = self
            .services
            .iter()
            .position(|s| s.name == name)
            .with_context(|| format!("no service {name}"))?;
        let s = self.services.remove(i);
        let _ = s.stop.send(true);
        s.task.await??;
        if self.config.separate_sessions {
            s.session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        Ok(())
    }

    /// [`settle`] on the hub session.
    pub async fn settle(
        &self,
        collector: &Collector,
        quiet: Duration,
        timeout: Duration,
    ) -> anyhow::Result<(GraphSnapshot, Collected)> {
        settle(&self.hub, &self.robot, collector, quiet, timeout).await
    }

    /// Stops everything.
    pub async fn stop(mut self) -> anyhow::Result<()> {
        let names: Vec<String> = self.services.iter().map(|s| s.name.clone()).collect();
        for n in names {
            self.kill(&n).await?;
        }
        self.hub.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    }
}

/// Publishes a trajectory as a robot would: for each sample its pose, then
/// a simulated scan, both on the robot's input keys.
pub struct Replayer {
    pose: zenoh::pubsub::Publisher<'static>,
    scan: zenoh::pubsub::Publisher<'static>,
    /// When each stamp's scan was published.
    pub sent: HashMap<u64, Instant>,
}

impl Replayer {
    /// Declares the publishers and waits for subscribers on both.
    pub async fn new(session: &zenoh::Session, robot: &Name) -> anyhow::Result<Self> {
        let declare = |key: String| {
            session
                .declare_publisher(key)
                .encoding(Encoding::APPLICATION_JSON)
                .congestion_control(CongestionControl::Block)
        };
        let pose = declare(keys::robot_pose(robot))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let scan = declare(keys::robot_scan(robot))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        wait_for_subscribers(&pose, std::future::pending()).await?;
        wait_for_subscribers(&scan, std::future::pending()).await?;
        Ok(Replayer {
            pose,
            scan,
            sent: HashMap::new(),
        })
    }

    /// Publishes sample `i` of `trajectory` with a scan simulated in `map`.
    pub async fn publish(
        &mut self,
        map: &FloorMap,
        laser: &mut LaserSimulator,
        trajectory: &Trajectory,
        i: usize,
    ) -> anyhow::Result<()> {
        let s = &trajectory.samples[i];
        let p = s.pose_true;
        let scan = laser.scan(map, p, s.stamp);
        let pose = PoseMessage::new(s.stamp, p.x, p.y, p.theta);
        let ranges = scan
            .ranges
            .iter()
            .map(|&r| (!r.is_nan()).then_some(r.min(scan.range_max)))
            .collect();
        let msg = ScanMessage::new(
            s.stamp,
            scan.angle_min,
            scan.angle_increment,
            scan.range_max,
            ranges,
        );
        self.pose
            .put(toponet_proto::encode_json(&pose))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        self.scan
            .put(toponet_proto::encode_json(&msg))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        self.sent.insert(s.stamp.to_bits(), Instant::now());
        Ok(())
    }
}

/// Follows `semantic/<robot>/**`: the latest value of every node, and when
/// each place first arrived with its local likelihoods. A deleted key's
/// value is forgotten (the aggregator deletes what it published of a graph
/// the topo-mapper no longer grows).
#[derive(Clone, Default)]
pub struct Collector {
    inner: Arc<Mutex<Collected>>,
}

/// What a [`Collector`] holds.
#[derive(Clone, Debug, Default)]
pub struct Collected {
    /// Latest semantics per node id.
    pub nodes: BTreeMap<u64, NodeSemantics>,
    /// First arrival of each place with local likelihoods: (stamp, instant).
    pub first_complete: BTreeMap<u64, (f64, Instant)>,
    /// When each node's latest value arrived.
    pub updated: BTreeMap<u64, Instant>,
    /// Latest novelty message.
    pub novelty: Option<Novelty>,
    /// Samples received.
    pub samples: u64,
    /// Node values the subscription missed, taken from the aggregator's
    /// queryable instead ([`Collector::refresh`]).
    pub refreshed: u64,
}

impl Collected {
    /// Takes one sample of `semantic/<robot>/**`; with `only_missing`, a
    /// node's value only if the node has none with its local likelihoods
    /// yet (and never the novelty). Returns whether a node's value was taken.
    fn take(&mut self, novelty_key: &str, s: &zenoh::sample::Sample, only_missing: bool) -> bool {
        let key = s.key_expr().as_str();
        if s.kind() == zenoh::sample::SampleKind::Delete {
            if !only_missing {
                self.samples += 1;
                self.forget(novelty_key, key);
            }
            return false;
        }
        if key == novelty_key {
            if let Ok(n) = toponet_proto::decode_json::<Novelty>(&s.payload().to_bytes())
                && !only_missing
            {
                self.novelty = Some(n);
            }
            return false;
        }
        if keys::parse_semantic_node(key).is_none() {
            return false;
        }
        let Ok(n) = toponet_proto::decode_json::<NodeSemantics>(&s.payload().to_bytes()) else {
            self.samples += 1;
            return false;
        };
        let complete = |v: &NodeSemantics| v.kind != NodeKind::Place || v.local.is_some();
        if only_missing
            && self
                .nodes
                .get(&n.id)
                .is_some_and(|m| m.kind == n.kind && complete(m))
        {
            return false;
        }
        self.samples += 1;
        if n.local.is_some() && !self.first_complete.contains_key(&n.id) {
            self.first_complete.insert(n.id, (n.stamp, Instant::now()));
        }
        self.updated.insert(n.id, Instant::now());
        self.nodes.insert(n.id, n);
        true
    }
}

impl Collected {
    /// Forgets the value under `key`, which the aggregator deleted: a
    /// node of a graph the topo-mapper no longer grows, or the other kind's
    /// key of a node that changed kind (kept if the value held is of the
    /// kind the key does not name).
    fn forget(&mut self, novelty_key: &str, key: &str) {
        if key == novelty_key {
            self.novelty = None;
            return;
        }
        let Some((kind, id)) = keys::parse_semantic_node(key) else {
            return;
        };
        if self.nodes.get(&id).is_some_and(|n| n.kind == kind) {
            self.nodes.remove(&id);
            self.updated.remove(&id);
            self.first_complete.remove(&id);
        }
    }
}

impl Collector {
    /// Subscribes on `session`; the subscription lives as long as the returned handle.
    pub async fn start(
        session: &zenoh::Session,
        robot: &Name,
    ) -> anyhow::Result<(Self, zenoh::pubsub::Subscriber<()>)> {
        let c = Collector::default();
        let inner = Arc::clone(&c.inner);
        let novelty_key = keys::semantic_novelty(robot);
        let sub = session
            .declare_subscriber(keys::semantic_all(robot))
            .callback(move |s| {
                let mut g = inner.lock().unwrap_or_else(|e| e.into_inner());
                g.take(&novelty_key, &s, false);
            })
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok((c, sub))
    }

    /// Asks the aggregator's queryable for the latest values and takes
    /// those of nodes still without a complete one: a value published
    /// while a link or the router was down never reaches the subscriber,
    /// and the aggregator publishes a node again only when it changes.
    /// Returns how many nodes it completed.
    pub async fn refresh(&self, session: &zenoh::Session, robot: &Name) -> anyhow::Result<usize> {
        let replies = session
            .get(keys::semantic_all(robot))
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(5))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let novelty_key = keys::semantic_novelty(robot);
        let mut taken = 0;
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.into_result() {
                let mut g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
                if g.take(&novelty_key, &s, true) {
                    g.refreshed += 1;
                    taken += 1;
                }
            }
        }
        Ok(taken)
    }

    /// A copy of what has been collected.
    pub fn snapshot(&self) -> Collected {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// How long [`settle`] waits, with nodes missing and nothing arriving,
/// before asking the aggregator's queryable for what the subscription missed.
const STUCK_REFRESH: Duration = Duration::from_secs(2);

/// Waits until the published map is whole and quiet: every node of the
/// topo-mapper's graph has a published value of its kind, every place
/// with its local likelihoods, and no new value arrived for `quiet`.
/// While nodes are missing and nothing arrives for 2 s, the aggregator's
/// queryable is asked for them ([`Collector::refresh`]).
/// Returns the graph and what was collected; an error after `timeout`
/// says how far the map got.
pub async fn settle(
    session: &zenoh::Session,
    robot: &Name,
    collector: &Collector,
    quiet: Duration,
    timeout: Duration,
) -> anyhow::Result<(GraphSnapshot, Collected)> {
    let give_up = Instant::now() + timeout;
    let mut last: Option<(u64, Instant)> = None;
    // Since when the collected values have not changed while some node
    // still lacks its value.
    let mut stuck: Option<(u64, Instant)> = None;
    loop {
        // The mapper can be out of reach for a moment (its link or the
        // router restarting): ask again until the timeout.
        let graph = match fetch_snapshot(session, robot).await {
            Ok(g) => g,
            Err(e) => {
                anyhow::ensure!(
                    Instant::now() < give_up,
                    "the published map did not settle in {:.0} s: reading the graph snapshot: {e}",
                    timeout.as_secs_f64()
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let mut c = collector.snapshot();
        let mut missing = missing_nodes(&graph, &c);
        if missing == 0 {
            stuck = None;
        } else {
            match stuck {
                Some((n, since)) if n == c.samples => {
                    if since.elapsed() >= STUCK_REFRESH {
                        // A failed query is retried after the next wait.
                        let _ = collector.refresh(session, robot).await;
                        c = collector.snapshot();
                        missing = missing_nodes(&graph, &c);
                        stuck = None;
                    }
                }
                _ => stuck = Some((c.samples, Instant::now())),
            }
        }
        if missing == 0 && !graph.nodes.is_empty() {
            match last {
                Some((n, since)) if n == c.samples => {
                    if since.elapsed() >= quiet {
                        return Ok((graph, c));
                    }
                }
                _ => last = Some((c.samples, Instant::now())),
            }
        } else {
            last = None;
        }
        anyhow::ensure!(
            Instant::now() < give_up,
            "the published map did not settle in {:.0} s: {missing} of {} graph nodes without a complete value",
            timeout.as_secs_f64(),
            graph.nodes.len()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits until a robot's services answer on `session`: the
/// scan-integrator's, topo-mapper's, place-worker's and aggregator's
/// queryables, and `per_family` live workers of each template family.
pub async fn wait_for_services(
    session: &zenoh::Session,
    robot: &Name,
    families: &[String],
    per_family: usize,
) -> anyhow::Result<()> {
    let never = std::future::pending::<()>;
    for key in [
        keys::polar(robot),
        keys::graph_snapshot(robot),
        keys::likelihood_all(robot),
        keys::semantic_all(robot),
    ] {
        wait_for_queryable(session, &key, never()).await?;
    }
    let tokens = session
        .liveliness()
        .declare_subscriber(keys::worker_tokens())
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut seen: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    while !families
        .iter()
        .all(|f| seen.get(f).is_some_and(|w| w.len() >= per_family))
    {
        let s = tokens
            .recv_async()
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Some((family, worker)) = keys::parse_worker_token(s.key_expr().as_str()) {
            seen.entry(family.as_str().to_string())
                .or_default()
                .insert(worker.as_str().to_string());
        }
    }
    Ok(())
}

/// Nodes of `graph` without a published value of their kind (places
/// also need their local likelihoods).
pub fn missing_nodes(graph: &GraphSnapshot, collected: &Collected) -> usize {
    graph
        .nodes
        .iter()
        .filter(|n| {
            !collected.nodes.get(&n.id).is_some_and(|s| {
                s.kind == n.kind && (n.kind != NodeKind::Place || s.local.is_some())
            })
        })
        .count()
}

/// Latencies (ms) from a place's scan being published to its first
/// complete semantic value arriving.
pub fn latencies_ms(collected: &Collected, sent: &HashMap<u64, Instant>) -> Vec<f64> {
    let mut v: Vec<f64> = collected
        .first_complete
        .values()
        .filter_map(|(stamp, at)| {
            sent.get(&stamp.to_bits())
                .map(|t| at.duration_since(*t).as_secs_f64() * 1e3)
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v
}

/// The `q`-quantile of sorted values (NaN if empty).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}
