//! Support for the end-to-end tests: the embedded pipeline (re-exported
//! from `toponet-embedded`), small models trained from a seed, and the
//! offline model the published map is compared with.

#![deny(missing_docs)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use toponet_aggregator::state::MapState;
pub use toponet_embedded::*;
use toponet_mapping::{
    ClassSetup, Dataset, FloorMap, PolarGrid, Trajectory, TrajectoryConfig, plan_trajectory,
};
use toponet_model::template_spn::evaluate_parts;
use toponet_model::topo::TopoNet;
use toponet_proto::{GraphDelta, Health, Name, NodeSemantics, PlaceLikelihoods, decode_json};
use zenoh::query::ConsolidationMode;

/// Publishes `payload` on `key` as a service would: reliable, blocking on
/// congestion, JSON or binary as `json` says.
pub async fn put(hub: &zenoh::Session, key: &str, payload: Vec<u8>, json: bool) {
    let encoding = if json {
        zenoh::bytes::Encoding::APPLICATION_JSON
    } else {
        zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM
    };
    hub.put(key, payload)
        .encoding(encoding)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .expect("put");
}

/// Every service's health report, by the last segment of its key.
pub async fn health(hub: &zenoh::Session, robot: &Name) -> BTreeMap<String, Health> {
    let replies = hub
        .get(format!("semantic/{robot}/health/*"))
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(5))
        .await
        .expect("health get");
    let mut out = BTreeMap::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result()
            && let Some(name) = s.key_expr().as_str().rsplit('/').next()
            && let Ok(h) = decode_json::<Health>(&s.payload().to_bytes())
        {
            out.insert(name.to_string(), h);
        }
    }
    out
}

/// A counter of `service`'s health report (its counters, then its
/// rejections), 0 if it has none or does not answer.
pub async fn health_count(hub: &zenoh::Session, robot: &Name, service: &str, name: &str) -> u64 {
    health(hub, robot).await.get(service).map_or(0, |h| {
        h.counters
            .get(name)
            .or_else(|| h.rejected.get(name))
            .copied()
            .unwrap_or(0)
    })
}

/// Whether two nodes' semantics agree: kind, MPE label, and every
/// posterior probability within 1e-9.
pub fn close(a: &NodeSemantics, b: &NodeSemantics) -> bool {
    a.kind == b.kind
        && a.mpe == b.mpe
        && a.posterior.len() == b.posterior.len()
        && a.posterior
            .iter()
            .zip(&b.posterior)
            .all(|((ka, va), (kb, vb))| ka == kb && (va - vb).abs() < 1e-9)
}

/// The offline model on the same graph (the same deltas, so the same
/// `decompositions` decompositions with the aggregator's default seed 0)
/// and the same likelihoods, evaluated in this process.
pub fn offline(
    topo: &TopoNet,
    deltas: &[GraphDelta],
    likelihoods: &[PlaceLikelihoods],
    decompositions: usize,
) -> Vec<NodeSemantics> {
    offline_with(
        topo,
        deltas,
        likelihoods,
        decompositions,
        &score::Calibration::default(),
    )
}

/// [`offline`] under the aggregator's test-time knobs `calibration`.
pub fn offline_with(
    topo: &TopoNet,
    deltas: &[GraphDelta],
    likelihoods: &[PlaceLikelihoods],
    decompositions: usize,
    calibration: &score::Calibration,
) -> Vec<NodeSemantics> {
    let setup = ClassSetup::from_count(topo.num_classes()).expect("a known class setup");
    let mut state = MapState::new(setup, topo.templates(), decompositions, 0)
        .with_calibration(
            calibration.place_value_scale,
            calibration.decomposition_temperature,
            calibration.decomposition_pooling,
        )
        .and_then(|s| s.with_propagation(calibration.context_rounds, calibration.context_damping))
        .expect("valid knobs");
    let mut sorted = deltas.to_vec();
    sorted.sort_by_key(|d| d.seq);
    for d in &sorted {
        state.apply_delta(d).expect("recorded deltas apply");
    }
    for l in likelihoods {
        state
            .set_likelihoods(l.place, l.log_likelihoods.clone(), l.stamp)
            .expect("likelihoods fit");
    }
    let mut plan = state.plan().expect("plan").expect("a graph");
    let inference = loop {
        let results: Vec<_> = plan
            .requests
            .iter()
            .map(|b| evaluate_parts(topo.spn(b.template).expect("an SPN"), b).expect("evaluation"))
            .collect();
        match state.complete(plan, &results).expect("aggregation") {
            toponet_aggregator::state::Step::Done(i) => break i,
            toponet_aggregator::state::Step::Next(next) => plan = *next,
        }
    };
    state.semantics(&inference)
}

/// The end-to-end tests' models of `tag` ([`test_models`]) and the
/// pipeline on them ([`test_pipeline`]: one worker per template family,
/// `decompositions` decompositions), started: (the models' directory, the
/// TopoNet, the pipeline).
pub async fn start_test_pipeline(
    tag: &str,
    decompositions: usize,
) -> anyhow::Result<(PathBuf, TopoNet, Pipeline)> {
    let (dir, place_model, topo_model, topo) = test_models(tag)?;
    let pipeline = Pipeline::start(test_pipeline(
        place_model,
        topo_model,
        topo.template_names(),
        1,
        decompositions,
    ))
    .await?;
    Ok((dir, topo, pipeline))
}

/// The end-to-end tests' models: [`tiny_models`] of floors 5 and 6 (seed
/// 7) in a temporary directory named by `tag` and the process, and the
/// TopoNet read back from its file: (directory, place model file, TopoNet
/// file, TopoNet).
pub fn test_models(tag: &str) -> anyhow::Result<(PathBuf, PathBuf, PathBuf, TopoNet)> {
    let dir = std::env::temp_dir().join(format!("toponet-e2e-{tag}-{}", std::process::id()));
    let (place, topo) = tiny_models(&dir, &[5, 6], 7)?;
    let net = TopoNet::load(&topo)?;
    Ok((dir, place, topo, net))
}

/// Small models trained from `seed` on a few places of `floors`, written
/// to `dir`: a place model and a TopoNet. For CI: seconds, not hours.
pub fn tiny_models(dir: &Path, floors: &[u8], seed: u64) -> anyhow::Result<(PathBuf, PathBuf)> {
    use toponet_model::graph::SemanticGraph;
    use toponet_model::template_spn::TemplateTrainConfig;
    use toponet_model::topo::{TopoNet, TopoNetConfig};
    use toponet_model::{PlaceModel, PlaceModelConfig, TrainConfig};
    use toponet_spn::generate::Dense;
    use toponet_spn::learn::{AdamConfig, EmConfig};

    std::fs::create_dir_all(dir)?;
    let setup = ClassSetup::Six;
    let data = toponet_mapping::Dataset::open_default()?;
    let mut grids = Vec::new();
    let mut labels = Vec::new();
    let mut graphs = Vec::new();
    for &f in floors {
        let map = data.floor_map(f)?;
        let Some(seq) = data.sequences_of_floor(f).next() else {
            continue;
        };
        let mut values = Vec::new();
        for n in seq.topo.nodes() {
            let class = setup.class_of_code(&n.class_code);
            if !n.placeholder
                && let Some(c) = class
            {
                grids.push(PolarGrid::from_floor_map(&map, n.x, n.y));
                labels.push(c);
            }
            values.push(None);
        }
        graphs.push((seq.topo.clone(), values, f));
    }
    let cfg = PlaceModelConfig {
        view: Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 2,
            input_mixtures: 2,
        },
        view_outputs: 2,
        top: Dense {
            decompositions: 1,
            subsets: 2,
            mixtures: 2,
            input_mixtures: 2,
        },
        seed,
        ..PlaceModelConfig::default()
    };
    let mut place = PlaceModel::new(setup, cfg)?;
    let train = TrainConfig {
        adam: AdamConfig {
            learning_rate: 0.05,
            epochs: 3,
            batch_size: 32,
            seed,
            ..AdamConfig::default()
        },
        augment_rotations: false,
        ..TrainConfig::default()
    };
    let refs: Vec<&PolarGrid> = grids.iter().collect();
    place.train(&refs, &labels, &train, &mut |_| {})?;
    // Template SPNs on the same maps, with the place model's values.
    let mut sgs = Vec::new();
    for (topo, mut values, f) in graphs {
        let map = data.floor_map(f)?;
        let places: Vec<usize> = (0..topo.nodes().len())
            .filter(|&i| !topo.nodes()[i].placeholder)
            .collect();
        // Each place seen from its view ring too, as the online pipeline
        // sees it (the topo-mapper's default ring).
        let grids: Vec<Vec<PolarGrid>> = places
            .iter()
            .map(|&i| {
                toponet_mapping::ViewRing::DEFAULT.grids(&map, topo.nodes()[i].x, topo.nodes()[i].y)
            })
            .collect();
        let refs: Vec<Vec<&PolarGrid>> = grids.iter().map(|v| v.iter().collect()).collect();
        for (&i, lv) in places.iter().zip(place.log_likelihoods_of_views(&refs)?) {
            values[i] = Some(lv);
        }
        sgs.push(SemanticGraph::from_topo(&topo, setup, &values)?);
    }
    let tcfg = TopoNetConfig {
        train_decompositions: 2,
        train: TemplateTrainConfig {
            em: EmConfig {
                iterations: 5,
                prior: 0.5,
            },
            seed,
        },
        ..TopoNetConfig::default()
    };
    let topo = TopoNet::train(&sgs, &tcfg)?;
    let (pp, tp) = (dir.join("place.model"), dir.join("toponet.model"));
    place.save(&pp)?;
    topo.save(&tp)?;
    Ok((pp, tp))
}

/// A floor's first sequence as the tests drive it: the floor map and the
/// trajectory through the sequence's places.
pub struct Route {
    /// The floor map the laser is simulated in.
    pub map: FloorMap,
    /// The robot's path.
    pub trajectory: Trajectory,
}

impl Route {
    /// The first sequence of `floor` in the vendored data.
    pub fn first_of_floor(floor: u8) -> anyhow::Result<Route> {
        let data = Dataset::open_default()?;
        let seq = data
            .sequences_of_floor(floor)
            .next()
            .ok_or_else(|| anyhow::anyhow!("no sequence of floor {floor}"))?;
        let map = data.floor_map(floor)?;
        let trajectory = plan_trajectory(&map, &seq.topo, &TrajectoryConfig::default())?;
        Ok(Route { map, trajectory })
    }

    /// The sample at which place visit `k` (from 0) happens; the sample
    /// count if there are fewer visits.
    pub fn visit(&self, k: usize) -> usize {
        let samples = &self.trajectory.samples;
        samples
            .iter()
            .enumerate()
            .filter(|(_, s)| s.visited_node.is_some())
            .nth(k)
            .map_or(samples.len(), |(i, _)| i)
    }
}

/// The pipeline the end-to-end tests start: robot `r1` on a free loopback
/// port, every service on its own session, no graph log.
pub fn test_pipeline(
    place_model: PathBuf,
    topo_model: PathBuf,
    templates: Vec<String>,
    workers_per_family: usize,
    decompositions: usize,
) -> PipelineConfig {
    test_pipeline_with(
        place_model,
        topo_model,
        templates,
        workers_per_family,
        decompositions,
        Default::default(),
    )
}

/// [`test_pipeline`] with the aggregator's test-time knobs `calibration`.
pub fn test_pipeline_with(
    place_model: PathBuf,
    topo_model: PathBuf,
    templates: Vec<String>,
    workers_per_family: usize,
    decompositions: usize,
    calibration: score::Calibration,
) -> PipelineConfig {
    PipelineConfig {
        robot: "r1".into(),
        listen: format!("tcp/127.0.0.1:{}", free_port()),
        place_model,
        topo_model,
        templates,
        workers_per_family,
        decompositions,
        decomposition_seed: 0,
        separate_sessions: true,
        graph_log: None,
        calibration,
        place_views: toponet_mapping::ViewRing::DEFAULT,
    }
}
