//! `toponet demo`: the whole system in one process on a real sequence.
//!
//! Trains (or loads from the cache) a place model and a TopoNet on three
//! floors, starts every service on a loopback Zenoh session, drives a
//! robot through a held-out COLD-Stockholm sequence (simulated laser scans
//! along its trajectory in the real floor map, published on the robot's
//! input keys), and scores the semantic map the services publish against
//! the ground-truth room outlines, beside the offline model on the same
//! sequence's COLD map.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use toponet_embedded::score::{
    Calibration, Scores, offline_graph, online_values_graph, score_offline, score_online, truth_at,
};
use toponet_embedded::{
    Collected, Collector, Pipeline, PipelineConfig, Replayer, free_port, latencies_ms, quantile,
    settle, wait_for_services,
};
use toponet_mapping::{
    ClassSetup, Dataset, LaserConfig, LaserSimulator, RoomOutlines, TrajectoryConfig,
    plan_trajectory,
};
use toponet_model::PlaceModel;
use toponet_model::metrics::MeanStd;
use toponet_model::mrf::BpConfig;
use toponet_model::topo::{TopoNet, TopoNetConfig};
use toponet_proto::Name;
use toponet_proto::{GraphSnapshot, NodeKind};
use toponet_runtime::{SessionConfig, open_session};

use crate::check;
use crate::eval_cmd::{
    self, CalibrationArgs, TopoNetArgs, cached_toponet, ms, msj, semantic_graph,
};
use crate::place_cmd::{
    CacheArgs, Cached, DataArgs, PlaceModelArgs, ViewRingArgs, cached_place_model, training_set,
    with_coarse_expert, write_json,
};
use crate::places::{Protocol, SequencePlaces, Split};
use crate::render_map::{self, DrawNode};
use crate::values::PlaceValues;

/// Which models the demo runs: data, class setup, split and training settings.
#[derive(Args, Debug)]
pub struct DemoModelArgs {
    #[command(flatten)]
    pub data: DataArgs,
    #[command(flatten)]
    pub model: PlaceModelArgs,
    #[command(flatten)]
    pub ring: ViewRingArgs,
    #[command(flatten)]
    pub toponet: TopoNetArgs,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Class setup: 6 or 10 classes.
    #[arg(long, default_value_t = 6)]
    pub classes: usize,
    /// Train on the floors before the dash (TRAIN-TEST); `demo` replays a
    /// sequence of the test floor.
    #[arg(long, default_value = "456-7")]
    pub split: String,
    /// Calibrate the aggregator's place-value scale, decomposition
    /// temperature, pooling and context rounds on held-out training floors,
    /// as `toponet eval` does (on their COLD maps, with values from
    /// floor-map grids). Off by default: the model then runs exactly as
    /// trained, or with --place-value-scale, --decomposition-temperature,
    /// --decomposition-pooling and --context-rounds. Measured over the
    /// eight sequences of floor 7 (`--sequence all`, split 456-7; TopoNet
    /// places / placeholders online): 6 classes 91.12% / 85.72% without,
    /// 90.80% / 91.65% with it (scale 0.2, log-linear, 16 rounds; latency
    /// p50 47 -> 174 ms); 10 classes 71.37% / 48.96% without, 72.47% /
    /// 58.38% with it. The online local model gets 91.84% and 70.04%. The
    /// fold models it trains cost about 80 s the first time. See
    /// --calibrate-on for knobs chosen on online replays.
    #[arg(long, conflicts_with_all = ["place_value_scale", "decomposition_temperature", "decomposition_pooling", "context_rounds"])]
    pub calibrate: bool,
    /// Calibrate as --calibrate does, but on recorded online replays of
    /// the held-out training floors instead of their COLD maps: for split
    /// 456-7, DIR holds what `toponet demo --split 45-6 --sequence all
    /// --json DIR/6.json --dump DIR/6/dump --graph DIR/6/graph` and the
    /// same for 46-5 write (`deploy/record-calibration.sh` runs both). The
    /// knobs are then chosen on the graphs the topo-mapper builds and the
    /// values scans give. Measured (`--sequence all`, the eight sequences
    /// of floor 7, 6 classes; places / placeholders online): default knobs
    /// 91.12% / 85.72%, --calibrate 90.80% / 91.65%, --calibrate-on
    /// 91.74% / 93.50% (the online local model: 91.84%); 10 classes
    /// 71.37% / 48.96%, 72.47% / 58.38% and 71.82% / 57.45% (local
    /// 70.04%).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["place_value_scale", "decomposition_temperature", "decomposition_pooling", "context_rounds"])]
    pub calibrate_on: Option<PathBuf>,
}

/// `toponet models`: train or load the demo's models and print their files.
#[derive(Args, Debug)]
pub struct ModelsArgs {
    #[command(flatten)]
    pub models: DemoModelArgs,
}

/// `toponet demo`: every service in one process, a real sequence replayed.
#[derive(Args, Debug)]
pub struct DemoArgs {
    #[command(flatten)]
    pub models: DemoModelArgs,
    /// The sequence to replay (default: the first of the test floor by
    /// name), or `all`: every sequence of the test floor in turn, each
    /// through fresh services, then the mean and standard deviation over
    /// them (one sequence scores 114 to 128 places, so a single replay
    /// moves by a place or two). With `all`, --dump names a directory
    /// (one `<sequence>.json` each) and --json holds every run and the
    /// means.
    #[arg(long, value_name = "NAME|all")]
    pub sequence: Option<String>,
    /// Robot name (the `<robot>` of every key).
    #[arg(long, default_value = "r1")]
    pub robot: String,
    /// Endpoint the demo's Zenoh session listens on (any Zenoh client connects here).
    #[arg(
        long,
        value_name = "ENDPOINT",
        default_value = "tcp/127.0.0.1:7447",
        conflicts_with = "connect"
    )]
    pub listen: String,
    /// Start no services: replay into services already running and
    /// reachable at ENDPOINT (e.g. started by deploy/run-local.sh, with the
    /// files `toponet models` prints).
    #[arg(long, value_name = "ENDPOINT", conflicts_with_all = ["workers", "separate_sessions", "linger"])]
    pub connect: Option<String>,
    /// Replay speed, in multiples of real time (the robot walks at 0.5 m/s).
    #[arg(long, default_value_t = 10.0)]
    pub speed: f64,
    /// Template workers per template family.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Give every service its own Zenoh session (each listening on a free
    /// loopback port) instead of sharing the demo's one session.
    #[arg(long)]
    pub separate_sessions: bool,
    /// Seconds to wait for the map to settle after the replay.
    #[arg(long, default_value_t = 120)]
    pub settle_timeout: u64,
    /// Directory for the semantic map picture.
    #[arg(long, value_name = "DIR", default_value = "out/demo")]
    pub out: PathBuf,
    /// Also write every figure as JSON (accuracies as fractions).
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Stay up after the replay, answering `semantic/**`, until Ctrl-C.
    #[arg(long)]
    pub linger: bool,
    /// Replay only up to the first N places of the sequence (a replay of
    /// no place never settles).
    #[arg(long, value_name = "N", value_parser = check::at_least_one, allow_negative_numbers = true)]
    pub max_places: Option<usize>,
    /// Write every node's published semantics (the JSON of
    /// `semantic/<robot>/places|placeholders/<id>`, sorted by id) to PATH.
    #[arg(long, value_name = "PATH")]
    pub dump: Option<PathBuf>,
    /// Write the final topological graph to PATH as JSON: `{"nodes":
    /// [{"id", "kind", "x", "y"}], "edges": [[a, b], ...]}`, with --dump
    /// everything needed to study the online map offline. With `--sequence
    /// all` PATH names a directory (one `<sequence>.json` each).
    #[arg(long, value_name = "PATH")]
    pub graph: Option<PathBuf>,
    /// With --connect: join as a Zenoh client (through a router) instead
    /// of as a peer of the services.
    #[arg(long, requires = "connect")]
    pub client: bool,
    /// With --connect: a Zenoh configuration file (json5) for this session
    /// (e.g. deploy/zenoh/client-tls.json5 with this host's certificate);
    /// --connect replaces its endpoints.
    #[arg(long, value_name = "FILE", requires = "connect")]
    pub zenoh_config: Option<PathBuf>,
}

fn pct(x: Option<f64>) -> String {
    x.map_or_else(|| "     -".into(), |v| format!("{:5.1}%", 100.0 * v))
}

/// The demo's data and models, trained on the split's training floors only
/// and cached by content.
pub(crate) struct Prepared {
    pub(crate) data: Dataset,
    pub(crate) setup: ClassSetup,
    pub(crate) split: Split,
    pub(crate) places: BTreeMap<String, SequencePlaces>,
    pub(crate) place: Cached<PlaceModel>,
    pub(crate) toponet: Cached<TopoNet>,
    pub(crate) cfg: TopoNetConfig,
    /// The aggregator's test-time knobs, calibrated on the training floors
    /// as `toponet eval` does with --calibrate, else as given on the command line.
    pub(crate) knobs: Calibration,
}

pub(crate) fn prepare(a: &DemoModelArgs) -> anyhow::Result<Prepared> {
    let setup = ClassSetup::from_count(a.classes).map_err(|e| anyhow::anyhow!("--classes: {e}"))?;
    // Every option is checked before minutes of grids and training.
    let cfg = a.toponet.config()?;
    a.cache.check()?;
    let calibrate = a.calibrate || a.calibrate_on.is_some();
    if calibrate {
        let train =
            eval_cmd::calibration_floors(&a.split, eval_cmd::CALIBRATION_FOLDS, "--calibrate")?;
        // A recording is checked before minutes of training.
        if let Some(dir) = &a.calibrate_on {
            if !dir.is_dir() {
                bail!(
                    "--calibrate-on {}: not a directory (deploy/record-calibration.sh records one)",
                    dir.display()
                );
            }
            for (held, inner) in eval_cmd::calibration_folds(&train, eval_cmd::CALIBRATION_FOLDS) {
                crate::recorded::check_fold(dir, held, &inner, a.classes)?;
            }
        }
    }
    let data: Dataset = a.data.open()?;
    let Protocol {
        mut splits,
        places: all,
        ..
    } = Protocol::load(
        &data,
        std::slice::from_ref(&a.split),
        &[a.classes],
        a.model.views(a.ring.ring()),
        &a.cache,
    )?;
    let split = splits.remove(0);
    let Split { name, train, .. } = &split;
    let nc = setup.num_classes();
    let (grids, labels) = training_set(&all, train, setup);
    if grids.is_empty() {
        bail!("split {name}: no labelled training places");
    }
    let what = format!("{nc}cls {name} place");
    let t = Instant::now();
    let place = cached_place_model(setup, &a.model, &a.cache, &grids, &labels, &what)?;
    let place = with_coarse_expert(place, &all, train, &a.model, &a.cache, &what)?;
    let train_graphs = eval_cmd::floor_graphs(&data, &all, train, &place.values(&a.cache), setup)?;
    // The services load the file: it must hold the coarse expert too.
    let place = place.into_file(&a.cache)?;
    report_model("place model", &place, t);
    let t = Instant::now();
    let toponet = cached_toponet(&train_graphs, &cfg, &a.cache)?;
    report_model("TopoNet", &toponet, t);
    drop(train_graphs);
    let cal = if !calibrate {
        eval_cmd::Calibration::fixed(&a.toponet)
    } else {
        let grids = CalibrationArgs::with_folds(eval_cmd::CALIBRATION_FOLDS);
        let t = Instant::now();
        let inputs = eval_cmd::CalibrationInputs {
            model: &a.model,
            cache: &a.cache,
            calibration: &grids,
            seed: a.toponet.seed,
            damping: a.toponet.context_damping,
            recorded: a.calibrate_on.as_deref(),
        };
        let bp = BpConfig {
            seed: a.toponet.seed,
            ..BpConfig::default()
        };
        let cal = eval_cmd::calibrate(&data, &all, setup, train, &inputs, &cfg, &bp)?;
        eprintln!(
            "calibrated on held-out training floors in {:.1} s: place-value scale {}, \
             decomposition temperature {}, pooling {}, context rounds {}",
            t.elapsed().as_secs_f64(),
            cal.toponet_scale,
            cal.temperature,
            cal.pooling,
            cal.rounds
        );
        cal
    };
    let knobs = Calibration {
        place_value_scale: cal.toponet_scale,
        decomposition_temperature: cal.temperature,
        decomposition_pooling: cal.pooling,
        context_rounds: cal.rounds,
        context_damping: a.toponet.context_damping,
    };
    Ok(Prepared {
        data,
        setup,
        split,
        places: all,
        place,
        toponet,
        cfg,
        knobs,
    })
}

/// Quotes a path for a POSIX shell.
fn shell_quote(p: &std::path::Path) -> String {
    format!("'{}'", p.display().to_string().replace('\'', "'\\''"))
}

pub fn models(a: &ModelsArgs) -> anyhow::Result<()> {
    let p = prepare(&a.models)?;
    let templates = p.toponet.model.template_names();
    println!("TOPONET_PLACE_MODEL={}", shell_quote(&p.place.path));
    println!("TOPONET_MODEL={}", shell_quote(&p.toponet.path));
    println!("TOPONET_TEMPLATES='{}'", templates.join(" "));
    println!("TOPONET_DECOMPOSITIONS={}", p.cfg.decompositions);
    println!("TOPONET_PLACE_VALUE_SCALE={}", p.knobs.place_value_scale);
    println!(
        "TOPONET_DECOMPOSITION_TEMPERATURE={}",
        p.knobs.decomposition_temperature
    );
    println!(
        "TOPONET_DECOMPOSITION_POOLING={}",
        p.knobs.decomposition_pooling
    );
    println!("TOPONET_CONTEXT_ROUNDS={}", p.knobs.context_rounds);
    println!("TOPONET_CONTEXT_DAMPING={}", p.knobs.context_damping);
    // The topo-mapper's view ring: its place values must be taken as the
    // place model's were evaluated.
    let ring = a.models.ring.ring();
    println!("TOPONET_PLACE_VIEWS={}", ring.count);
    println!("TOPONET_PLACE_VIEW_RADIUS={}", ring.radius);
    Ok(())
}

pub fn demo(a: &DemoArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    if !(a.speed > 0.0 && a.speed.is_finite()) {
        bail!("--speed must be a positive number, got {}", a.speed);
    }
    if a.workers == 0 {
        bail!("--workers must be at least 1");
    }
    // The network options, before any work.
    Name::new(a.robot.clone()).map_err(|e| anyhow::anyhow!("--robot: {e}"))?;
    match &a.connect {
        Some(endpoint) => check::endpoint("--connect", endpoint)?,
        None => check::listenable("--listen", &a.listen)?,
    }
    let every = a.sequence.as_deref() == Some("all");
    if every && a.connect.is_some() {
        // Running services keep one robot's graph: a second sequence
        // replayed into them would grow the first one's map.
        bail!(
            "--sequence all starts fresh services for every sequence, so it cannot use --connect"
        );
    }
    if every && a.linger {
        bail!("--sequence all cannot --linger (which sequence's map would stay up?)");
    }
    // Every output is tried now, not found unwritable after minutes of
    // training and replays. With `all`, --dump and --graph name directories.
    if let Some(p) = &a.json {
        check::output_file("--json", p)?;
    }
    check::output_dir("--out", &a.out)?;
    for (flag, p) in [("--dump", &a.dump), ("--graph", &a.graph)] {
        match (p, every) {
            (Some(d), true) => check::output_dir(flag, d)?,
            (Some(f), false) => check::output_file(flag, f)?,
            (None, _) => {}
        }
    }
    // The sequences, checked now: a mistyped --sequence fails before the
    // models are trained.
    let names = sequences_to_replay(a)?;
    let prep = prepare(&a.models)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let mut runs = Vec::with_capacity(names.len());
    for (k, name) in names.iter().enumerate() {
        if names.len() > 1 {
            eprintln!();
            eprintln!("sequence {} of {}: {name}", k + 1, names.len());
        }
        let out = |p: &Option<PathBuf>| match (p, every) {
            (Some(d), true) => Some(d.join(format!("{name}.json"))),
            (d, _) => d.clone(),
        };
        let (dump, graph) = (out(&a.dump), out(&a.graph));
        let run = run_sequence(a, &prep, name, &runtime, dump.as_deref(), graph.as_deref())?;
        print_run(&run, &prep);
        runs.push(run);
    }
    if runs.len() > 1 {
        print_summary(&runs, &prep);
    }
    println!("total time {:.1} s", t0.elapsed().as_secs_f64());
    if let Some(p) = &a.json {
        let v = if every {
            summary_json(&runs, &prep)
        } else {
            run_json(&runs[0], &prep)
        };
        write_json(p, &v)?;
    }
    Ok(())
}

/// The sequences of the test floor `--sequence` names (all of them for
/// `all`, the first by name by default), from the data directory alone.
fn sequences_to_replay(a: &DemoArgs) -> anyhow::Result<Vec<String>> {
    let (train, test) = crate::places::parse_split(&a.models.split)?;
    let data: Dataset = a.models.data.open()?;
    let floors: Vec<u8> = train.iter().copied().chain([test]).collect();
    crate::places::check_floors(&data, &floors)
        .with_context(|| format!("--split {}", a.models.split))?;
    let mut on_floor: Vec<&str> = data
        .sequences_of_floor(test)
        .map(|s| s.name.as_str())
        .collect();
    on_floor.sort_unstable();
    let names: Vec<String> = match a.sequence.as_deref() {
        Some("all") => on_floor.iter().map(|s| s.to_string()).collect(),
        Some(n) if !on_floor.contains(&n) => bail!(
            "no sequence '{n}' on test floor {test} of split {} (there are: {}, or all)",
            a.models.split,
            on_floor.join(", ")
        ),
        Some(n) => vec![n.to_string()],
        None => on_floor
            .first()
            .map(|s| vec![s.to_string()])
            .unwrap_or_default(),
    };
    if names.is_empty() {
        bail!("floor {test} has no sequence");
    }
    Ok(names)
}

/// What one replayed sequence measured.
struct SequenceRun {
    name: String,
    online: Scores,
    same_graph: Scores,
    /// The offline TopoNet (fresh decompositions) on the online graph with
    /// the place values the services published.
    online_values: Scores,
    offline: Scores,
    /// Scan-to-semantics latencies of its places, sorted, in ms.
    latencies: Vec<f64>,
    novelty: Option<toponet_proto::Novelty>,
    scans: usize,
    seconds: f64,
}

/// Replays one sequence of the test floor through fresh services (or the
/// ones at --connect) and scores the map they publish, beside the offline
/// models on the same graph and on the sequence's COLD map.
fn run_sequence(
    a: &DemoArgs,
    prep: &Prepared,
    seq_name: &str,
    runtime: &tokio::runtime::Runtime,
    dump: Option<&std::path::Path>,
    graph_out: Option<&std::path::Path>,
) -> anyhow::Result<SequenceRun> {
    let t0 = Instant::now();
    let Prepared {
        data,
        setup,
        places: all,
        place,
        toponet,
        cfg,
        knobs,
        ..
    } = prep;
    let (setup, knobs) = (*setup, *knobs);
    let sp = all
        .get(seq_name)
        .with_context(|| format!("no sequence {seq_name}"))?;
    let seq = data
        .sequence(seq_name)
        .with_context(|| format!("no sequence {seq_name}"))?;

    // The offline reference: the same models on the sequence's COLD map.
    let seed = a.models.toponet.seed ^ crate::eval_cmd::name_seed(seq_name);
    let g = semantic_graph(seq, sp, &PlaceValues::uncached(&place.model), setup)?;
    let offline = score_offline(&g, &toponet.model, cfg.decompositions, seed, knobs)?;

    let map = data.floor_map(seq.floor)?;
    let rooms = data.rooms(seq.floor)?;
    let mut trajectory = plan_trajectory(&map, &seq.topo, &TrajectoryConfig::default())?;
    if let Some(n) = a.max_places {
        // Stop at the sample where place n+1 would be reached.
        if let Some(end) = trajectory
            .samples
            .iter()
            .enumerate()
            .filter(|(_, s)| s.visited_node.is_some())
            .nth(n)
            .map(|(i, _)| i)
        {
            trajectory.samples.truncate(end);
        }
    }
    for w in &trajectory.warnings {
        eprintln!("trajectory: skipped place {}: {}", w.node, w.message);
    }
    let visits = trajectory.visits().count();
    let duration = trajectory.samples.len() as f64 / TrajectoryConfig::default().rate_hz;
    eprintln!(
        "replaying {seq_name} as robot '{}': {} places, {:.0} m, {:.0} s of walking, at {}x",
        a.robot,
        visits,
        trajectory.length(),
        duration,
        a.speed
    );

    let online = runtime.block_on(async {
        // The progress bar owns the terminal; services log warnings only
        // unless RUST_LOG says otherwise.
        toponet_runtime::cli::init_tracing_or("warn");
        let templates = toponet.model.template_names();
        let robot = Name::new(a.robot.clone())?;
        let (pipeline, hub) = match &a.connect {
            None => {
                let pipeline = Pipeline::start(PipelineConfig {
                    robot: a.robot.clone(),
                    listen: a.listen.clone(),
                    place_model: place.path.clone(),
                    topo_model: toponet.path.clone(),
                    templates: templates.clone(),
                    workers_per_family: a.workers,
                    decompositions: cfg.decompositions,
                    decomposition_seed: a.models.toponet.seed,
                    separate_sessions: a.separate_sessions,
                    graph_log: None,
                    calibration: knobs,
                    place_views: a.models.ring.ring(),
                })
                .await
                .with_context(|| {
                    format!("starting the services listening on {}", a.listen)
                })?;
                eprintln!(
                    "services up on {} ({} template families x {} workers, {} decompositions)",
                    a.listen,
                    templates.len(),
                    a.workers,
                    cfg.decompositions
                );
                let hub = pipeline.hub.clone();
                (Some(pipeline), hub)
            }
            Some(endpoint) => {
                // A peer of the running services listens too, so the others
                // can mesh with it (peers do not relay); a client goes
                // through the router it connects to.
                let hub = open_session(&if a.zenoh_config.is_some() {
                    SessionConfig {
                        connect: vec![endpoint.clone()],
                        zenoh_config: a.zenoh_config.clone(),
                        ..SessionConfig::default()
                    }
                } else if a.client {
                    SessionConfig {
                        mode: "client".into(),
                        connect: vec![endpoint.clone()],
                        ..SessionConfig::default()
                    }
                } else {
                    SessionConfig {
                        listen: vec![format!("tcp/127.0.0.1:{}", free_port())],
                        connect: vec![endpoint.clone()],
                        ..SessionConfig::default()
                    }
                })
                .await
                .with_context(|| format!("connecting to {endpoint}"))?;
                eprintln!("waiting for the services of robot '{robot}' at {endpoint} ...");
                tokio::time::timeout(
                    Duration::from_secs(60),
                    wait_for_services(&hub, &robot, &templates, 1),
                )
                .await
                .with_context(|| {
                    format!(
                        "no complete set of services for robot '{robot}' at {endpoint} within 60 s \
                         (scan-integrator, topo-mapper, place-worker, aggregator, and a worker of \
                         each of {templates:?})"
                    )
                })??;
                (None, hub)
            }
        };
        let (collector, _sub) = Collector::start(&hub, &robot).await?;
        let mut replayer = Replayer::new(&hub, &robot).await?;
        if a.connect.is_some() {
            // Across a router the publisher matches as soon as the first
            // subscriber's declaration arrives; give the others' (the
            // scan-integrator and the topo-mapper both follow poses) a
            // moment, so neither misses the robot's first messages.
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
        let mut laser = LaserSimulator::new(LaserConfig::default())?;
        // deploy/multi-host/netns-test.sh times its router restart from this line.
        eprintln!("services up; replaying {} scans ...", trajectory.samples.len());

        let pb = ProgressBar::new(trajectory.samples.len() as u64);
        pb.set_style(
            ProgressStyle::with_template(
                "{prefix:>8} [{bar:30}] {percent:>3}% {elapsed_precise} eta {eta} {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        pb.set_prefix("replay");
        let start = Instant::now();
        let stamp0 = trajectory.samples.first().map_or(0.0, |s| s.stamp);
        let mut visited = 0usize;
        for (i, s) in trajectory.samples.iter().enumerate() {
            let due = start + Duration::from_secs_f64((s.stamp - stamp0).max(0.0) / a.speed);
            tokio::time::sleep_until(due.into()).await;
            replayer.publish(&map, &mut laser, &trajectory, i).await?;
            visited += s.visited_node.is_some() as usize;
            if i % 10 == 0 {
                let c = collector.snapshot();
                pb.set_message(format!(
                    "places visited {visited}/{visits}, nodes answered {}",
                    c.nodes.len()
                ));
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
        eprintln!(
            "replayed {} scans in {:.1} s; waiting for the map to settle ...",
            trajectory.samples.len(),
            start.elapsed().as_secs_f64()
        );
        let (graph, collected) = settle(
                &hub,
                &robot,
                &collector,
                Duration::from_millis(500),
                Duration::from_secs(a.settle_timeout),
            )
            .await?;
        if collected.refreshed > 0 {
            eprintln!(
                "{} node values the subscription missed were read from the aggregator's queryable",
                collected.refreshed
            );
        }
        let latencies = latencies_ms(&collected, &replayer.sent);
        if a.linger {
            let r = &a.robot;
            println!();
            println!("lingering on {}: the semantic map answers queries until Ctrl-C, e.g.", a.listen);
            println!("  z_get -e {} -s 'semantic/{r}/**'", a.listen);
            println!(
                "  python3 -c \"import zenoh; c = zenoh.Config(); c.insert_json5('connect/endpoints', '[\\\"{}\\\"]'); s = zenoh.open(c); [print(r.ok.key_expr, r.ok.payload.to_string()) for r in s.get('semantic/{r}/**')]\"",
                a.listen
            );
            tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?;
            eprintln!("stopping");
        }
        match pipeline {
            Some(p) => p.stop().await?,
            None => hub.close().await.map_err(|e| anyhow::anyhow!("{e}"))?,
        }
        anyhow::Ok((graph, collected, latencies))
    })?;
    let (graph, collected, latencies) = online;

    // Score the online map against the room outlines, and the offline
    // model on the same graph (grids raytraced in the floor map).
    let scores = score_online(&graph, &collected, setup, &rooms);
    let same_graph = score_offline(
        &offline_graph(&graph, &place.model, &map, &rooms, a.models.ring.ring())?,
        &toponet.model,
        cfg.decompositions,
        seed,
        knobs,
    )?;
    let online_values = score_offline(
        &online_values_graph(&graph, &collected, setup, &rooms)?,
        &toponet.model,
        cfg.decompositions,
        seed,
        knobs,
    )?;

    if let Some(p) = dump {
        let nodes: Vec<serde_json::Value> = collected
            .nodes
            .values()
            .map(serde_json::to_value)
            .collect::<Result<_, _>>()?;
        write_json(p, &serde_json::Value::Array(nodes))?;
        println!("wrote {} ({} nodes)", p.display(), collected.nodes.len());
    }
    if let Some(p) = graph_out {
        let nodes: Vec<serde_json::Value> = graph
            .nodes
            .iter()
            .map(|n| json!({"id": n.id, "kind": n.kind.as_str(), "x": n.x, "y": n.y}))
            .collect();
        write_json(p, &json!({"nodes": nodes, "edges": graph.edges}))?;
        println!(
            "wrote {} ({} nodes, {} edges)",
            p.display(),
            graph.nodes.len(),
            graph.edges.len()
        );
    }
    let png = a
        .out
        .join(format!("demo-{}cls-{seq_name}.png", setup.num_classes()));
    draw(&png, seq_name, &map, &graph, &collected, setup, &rooms)?;
    println!("wrote {}", png.display());
    Ok(SequenceRun {
        name: seq_name.to_string(),
        online: scores,
        same_graph,
        online_values,
        offline,
        latencies,
        novelty: collected.novelty.clone(),
        scans: trajectory.samples.len(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The rows of one sequence: online; the offline TopoNet on the online
/// graph with the published place values, and with grids raytraced in the
/// floor map; offline on the sequence's COLD map.
fn rows(r: &SequenceRun) -> [(&'static str, &'static str, &Scores); 4] {
    [
        ("online (services, laser scans)", "online", &r.online),
        (
            "offline, same graph, online values",
            "offline_online_values",
            &r.online_values,
        ),
        (
            "offline, same graph, map grids",
            "offline_same_graph",
            &r.same_graph,
        ),
        (
            "offline, the sequence's COLD map",
            "offline_cold_map",
            &r.offline,
        ),
    ]
}

fn print_run(r: &SequenceRun, prep: &Prepared) {
    println!();
    println!(
        "TopoNet demo: {} ({} classes, models trained on floors {}), online vs offline",
        r.name,
        prep.setup.num_classes(),
        prep.split
            .train
            .iter()
            .map(|f| f.to_string())
            .collect::<String>()
    );
    println!(
        "{:>35}  {:>6}  {:>7}  {:>8}  {:>7}  {:>8}",
        "", "places", "local", "TopoNet", "holders", "TopoNet"
    );
    for (label, _, s) in rows(r) {
        println!(
            "{:>35}  {:>6}  {:>7}  {:>8}  {:>7}  {:>8}",
            label,
            s.num_places,
            pct(s.local),
            pct(s.places),
            s.num_placeholders,
            pct(s.placeholders)
        );
    }
    if let Some(n) = &r.novelty {
        println!(
            "novelty: log P(map) = {:.1} over {} places ({:.2} per place; {:+.3} per place \
             against independent places, the novelty score)",
            n.log_likelihood, n.places, n.per_place, n.structure_per_place
        );
    }
    println!(
        "latency scan -> semantic/**: p50 {:.1} ms, p99 {:.1} ms over {} places",
        quantile(&r.latencies, 0.5),
        quantile(&r.latencies, 0.99),
        r.latencies.len()
    );
}

/// Per row of [`rows`]: its label, its JSON key, and the mean and
/// standard deviation over the runs of local, TopoNet places and TopoNet
/// placeholders (NaN where no run has the figure).
fn row_means(runs: &[SequenceRun]) -> Vec<(&'static str, &'static str, [MeanStd; 3])> {
    (0..4)
        .map(|k| {
            let col = |f: fn(&Scores) -> Option<f64>| ms(runs.iter().map(|r| f(rows(r)[k].2)));
            let (label, key, _) = rows(&runs[0])[k];
            (
                label,
                key,
                [col(|s| s.local), col(|s| s.places), col(|s| s.placeholders)],
            )
        })
        .collect()
}

/// Every place's latency of every run, sorted.
fn pooled_latencies(runs: &[SequenceRun]) -> Vec<f64> {
    let mut l: Vec<f64> = runs
        .iter()
        .flat_map(|r| r.latencies.iter().copied())
        .collect();
    l.sort_by(f64::total_cmp);
    l
}

fn print_summary(runs: &[SequenceRun], prep: &Prepared) {
    let cell = |m: &MeanStd| {
        if m.mean.is_nan() {
            "-".to_string()
        } else {
            format!("{:.2} ± {:.2}%", 100.0 * m.mean, 100.0 * m.std)
        }
    };
    println!();
    println!(
        "TopoNet demo: {} sequences of floor {} ({} classes), mean ± std over sequences",
        runs.len(),
        prep.split.test,
        prep.setup.num_classes()
    );
    println!(
        "{:>35}  {:>16}  {:>16}  {:>16}",
        "", "local", "TopoNet places", "TopoNet holders"
    );
    for (label, _, [l, t, h]) in row_means(runs) {
        println!(
            "{:>35}  {:>16}  {:>16}  {:>16}",
            label,
            cell(&l),
            cell(&t),
            cell(&h)
        );
    }
    let l = pooled_latencies(runs);
    println!(
        "latency scan -> semantic/**: p50 {:.1} ms, p99 {:.1} ms over {} places",
        quantile(&l, 0.5),
        quantile(&l, 0.99),
        l.len()
    );
}

fn scores_json(s: &Scores) -> serde_json::Value {
    json!({
        "places": s.num_places,
        "placeholders": s.num_placeholders,
        "scored_places": s.scored_places,
        "scored_placeholders": s.scored_placeholders,
        "local": s.local,
        "toponet_places": s.places,
        "toponet_placeholders": s.placeholders,
    })
}

fn run_json(r: &SequenceRun, prep: &Prepared) -> serde_json::Value {
    json!({
        "sequence": r.name,
        "classes": prep.setup.num_classes(),
        "split": prep.split.name,
        "online": scores_json(&r.online),
        "offline_online_values": scores_json(&r.online_values),
        "offline_same_graph": scores_json(&r.same_graph),
        "offline_cold_map": scores_json(&r.offline),
        "latency_ms": {
            "p50": quantile(&r.latencies, 0.5),
            "p99": quantile(&r.latencies, 0.99),
            "count": r.latencies.len(),
        },
        "novelty": r.novelty.as_ref().map(|n| json!({
            "log_likelihood": n.log_likelihood,
            "places": n.places,
            "per_place": n.per_place,
            "structure_per_place": n.structure_per_place,
        })),
        "scans_published": r.scans,
        "seconds": r.seconds,
    })
}

/// `--sequence all --json`: every run as with one sequence, and per row the
/// mean and standard deviation over the sequences.
fn summary_json(runs: &[SequenceRun], prep: &Prepared) -> serde_json::Value {
    let mean: serde_json::Map<String, serde_json::Value> = row_means(runs)
        .into_iter()
        .map(|(_, key, [l, t, h])| {
            (
                key.to_string(),
                json!({"local": msj(l), "toponet_places": msj(t), "toponet_placeholders": msj(h)}),
            )
        })
        .collect();
    let l = pooled_latencies(runs);
    json!({
        "classes": prep.setup.num_classes(),
        "split": prep.split.name,
        "sequences": runs.iter().map(|r| run_json(r, prep)).collect::<Vec<_>>(),
        "mean": mean,
        "latency_ms": {
            "p50": quantile(&l, 0.5),
            "p99": quantile(&l, 0.99),
            "count": l.len(),
        },
    })
}

fn report_model<T>(what: &str, m: &Cached<T>, since: Instant) {
    eprintln!(
        "{what}: {} {} in {:.1} s",
        if m.hit {
            "read from"
        } else {
            "trained and cached at"
        },
        m.path.display(),
        since.elapsed().as_secs_f64()
    );
}

fn draw(
    png: &std::path::Path,
    seq_name: &str,
    map: &toponet_mapping::FloorMap,
    graph: &GraphSnapshot,
    collected: &Collected,
    setup: ClassSetup,
    rooms: &RoomOutlines,
) -> anyhow::Result<()> {
    let index: BTreeMap<u64, usize> = graph
        .nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.id, i))
        .collect();
    let edges: Vec<(usize, usize)> = graph
        .edges
        .iter()
        .filter_map(|(a, b)| Some((*index.get(a)?, *index.get(b)?)))
        .collect();
    let panel = |class: &dyn Fn(u64, f64, f64) -> Option<usize>| -> Vec<DrawNode> {
        graph
            .nodes
            .iter()
            .map(|n| DrawNode {
                x: n.x,
                y: n.y,
                placeholder: n.kind != NodeKind::Place,
                class: class(n.id, n.x, n.y),
            })
            .collect()
    };
    let mpe = |id: u64, _: f64, _: f64| {
        collected
            .nodes
            .get(&id)
            .and_then(|s| setup.index_of_name(&s.mpe))
    };
    let local = |id: u64, _: f64, _: f64| {
        collected
            .nodes
            .get(&id)
            .and_then(|s| s.local.as_ref())
            .and_then(|d| {
                d.iter()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .and_then(|(k, _)| setup.index_of_name(k))
            })
    };
    render_map::semantic_map_png(
        png,
        &format!("{seq_name} ONLINE, {} CLASSES", setup.num_classes()),
        map,
        &edges,
        &[
            (
                "GROUND TRUTH",
                panel(&|_, x, y| truth_at(rooms, setup, x, y)),
            ),
            ("LOCAL ONLY", panel(&local)),
            ("TOPONET MPE", panel(&mpe)),
        ],
        setup.classes(),
    )
}
