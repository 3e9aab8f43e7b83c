//! `toponet load`: many robots at once on one machine. Every robot has its
//! own scan-integrator, topo-mapper, place-worker and aggregator; the
//! template workers are shared, as they would be on a compute host. Each
//! robot replays its own COLD-Stockholm sequence (the floors taken in
//! turn) in real time (scans at
//! 10 Hz) for a fixed time; then the command waits for every map to settle
//! and reports whether any node went unanswered, the latency from a
//! place's scan to its first complete `semantic/**` value, how far the
//! replay fell behind its schedule, and the CPU the process used.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use toponet_embedded::{
    Collector, Pipeline, PipelineConfig, Replayer, latencies_ms, missing_nodes, quantile, settle,
};
use toponet_mapping::{LaserConfig, LaserSimulator, TrajectoryConfig, plan_trajectory};
use toponet_proto::{Name, NodeKind};

use crate::demo_cmd::{DemoModelArgs, Prepared, prepare};
use crate::place_cmd::write_json;

#[derive(Args, Debug)]
pub struct LoadArgs {
    #[command(flatten)]
    pub models: DemoModelArgs,
    /// Robots replaying at once (r1, r2, ...), each its own sequence
    /// (round-robin over every COLD-Stockholm sequence) and services.
    #[arg(long, default_value_t = 8)]
    pub robots: usize,
    /// Seconds of replay per robot, in real time.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Template workers per family, shared by every robot.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Endpoint the services' hub listens on.
    #[arg(long, default_value = "tcp/127.0.0.1:7461")]
    pub listen: String,
    /// Seconds to wait for the maps to settle after the replay.
    #[arg(long, default_value_t = 180)]
    pub settle_timeout: u64,
    /// Write every figure as JSON.
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
}

/// CPU seconds (user + system) this process has used so far, from
/// `/proc/self/stat` (Linux reports it in USER_HZ = 100 ticks per second).
fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name, which is in parentheses.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

struct RobotRun {
    robot: Name,
    sequence: String,
    scans: usize,
    places: usize,
    nodes: usize,
    missing: usize,
    latencies: Vec<f64>,
    max_lag_ms: f64,
}

pub fn load(a: &LoadArgs) -> anyhow::Result<()> {
    if a.robots == 0 || a.workers == 0 {
        bail!("--robots and --workers must be at least 1");
    }
    if !(a.seconds > 0.0 && a.seconds.is_finite()) {
        bail!("--seconds must be a positive number, got {}", a.seconds);
    }
    if let Some(p) = &a.json {
        // Tried before the models and the replay, not found unwritable after them.
        crate::check::output_file("--json", p)?;
    }
    crate::check::listenable("--listen", &a.listen)?;
    let t0 = Instant::now();
    let Prepared {
        data,
        place,
        toponet,
        cfg,
        ..
    } = prepare(&a.models)?;
    let rate = TrajectoryConfig::default().rate_hz;
    let samples = (a.seconds * rate).ceil() as usize;
    // Round-robin over the floors first, so robots map different buildings.
    let mut floors: Vec<u8> = data.sequences().iter().map(|s| s.floor).collect();
    floors.sort_unstable();
    floors.dedup();
    let by_floor: Vec<Vec<_>> = floors
        .iter()
        .map(|&f| data.sequences_of_floor(f).collect())
        .collect();
    let longest = by_floor.iter().map(Vec::len).max().unwrap_or(0);
    let sequences: Vec<_> = (0..longest)
        .flat_map(|k| by_floor.iter().filter_map(move |v| v.get(k).copied()))
        .collect();
    if sequences.is_empty() {
        bail!("the data has no sequences");
    }
    // One trajectory per robot, cut to the replay time.
    let mut plans = Vec::new();
    for k in 0..a.robots {
        let seq = sequences[k % sequences.len()];
        let map = data.floor_map(seq.floor)?;
        let mut t = plan_trajectory(&map, &seq.topo, &TrajectoryConfig::default())
            .with_context(|| format!("planning a trajectory through {}", seq.name))?;
        if t.samples.len() < samples {
            eprintln!(
                "warning: {} has only {:.0} s of walking; robot r{} stops early",
                seq.name,
                t.samples.len() as f64 / rate,
                k + 1
            );
        }
        t.samples.truncate(samples);
        plans.push((seq.name.clone(), Arc::new(map), Arc::new(t)));
    }

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let (runs, cpu, wall) = runtime.block_on(async {
        toponet_runtime::cli::init_tracing_or("warn");
        let templates = toponet.model.template_names();
        let mut pipeline = Pipeline::start(PipelineConfig {
            robot: "r1".into(),
            listen: a.listen.clone(),
            place_model: place.path.clone(),
            topo_model: toponet.path.clone(),
            templates: templates.clone(),
            workers_per_family: a.workers,
            decompositions: cfg.decompositions,
            decomposition_seed: a.models.toponet.seed,
            separate_sessions: false,
            graph_log: None,
            calibration: Default::default(),
            place_views: a.models.ring.ring(),
        })
        .await
        .with_context(|| format!("starting the services on {}", a.listen))?;
        let mut robots = vec![pipeline.robot.clone()];
        for k in 2..=a.robots {
            robots.push(pipeline.add_robot(&format!("r{k}")).await?);
        }
        eprintln!(
            "{} robots up on {} ({} template families x {} shared workers, {} decompositions)",
            a.robots,
            a.listen,
            templates.len(),
            a.workers,
            cfg.decompositions
        );
        let hub = pipeline.hub.clone();
        let mut collectors = Vec::new();
        let mut replayers = Vec::new();
        for r in &robots {
            collectors.push(Collector::start(&hub, r).await?);
            replayers.push(Replayer::new(&hub, r).await?);
        }

        let total: u64 = plans.iter().map(|(_, _, t)| t.samples.len() as u64).sum();
        let pb = ProgressBar::new(total);
        pb.set_style(
            ProgressStyle::with_template(
                "{prefix:>8} [{bar:30}] {percent:>3}% {elapsed_precise} {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        pb.set_prefix("replay");
        let cpu0 = cpu_seconds();
        let start = Instant::now();
        let mut tasks = Vec::new();
        for (k, mut replayer) in replayers.into_iter().enumerate() {
            let (_, map, trajectory) = plans[k].clone();
            let pb = pb.clone();
            let laser = LaserConfig {
                seed: k as u64 + 1,
                ..LaserConfig::default()
            };
            tasks.push(tokio::spawn(async move {
                let mut laser = LaserSimulator::new(laser)?;
                let stamp0 = trajectory.samples.first().map_or(0.0, |s| s.stamp);
                let mut max_lag = Duration::ZERO;
                for (i, s) in trajectory.samples.iter().enumerate() {
                    let due = start + Duration::from_secs_f64((s.stamp - stamp0).max(0.0));
                    tokio::time::sleep_until(due.into()).await;
                    max_lag = max_lag.max(Instant::now().saturating_duration_since(due));
                    replayer.publish(&map, &mut laser, &trajectory, i).await?;
                    pb.inc(1);
                }
                anyhow::Ok((replayer, max_lag))
            }));
        }
        let mut finished = Vec::new();
        for t in tasks {
            finished.push(t.await??);
        }
        pb.finish_and_clear();
        eprintln!(
            "replayed {total} scans from {} robots in {:.1} s; waiting for the maps to settle ...",
            a.robots,
            start.elapsed().as_secs_f64()
        );
        let mut runs = Vec::new();
        for (k, r) in robots.iter().enumerate() {
            let (collector, _) = &collectors[k];
            let (graph, collected) = settle(
                &hub,
                r,
                collector,
                Duration::from_millis(500),
                Duration::from_secs(a.settle_timeout),
            )
            .await
            .with_context(|| format!("robot {r}"))?;
            let (replayer, lag) = &finished[k];
            runs.push(RobotRun {
                robot: r.clone(),
                sequence: plans[k].0.clone(),
                scans: plans[k].2.samples.len(),
                places: graph
                    .nodes
                    .iter()
                    .filter(|n| n.kind == NodeKind::Place)
                    .count(),
                nodes: graph.nodes.len(),
                missing: missing_nodes(&graph, &collected),
                latencies: latencies_ms(&collected, &replayer.sent),
                max_lag_ms: lag.as_secs_f64() * 1e3,
            });
        }
        // CPU over the replay and the settling that follows it.
        let wall = start.elapsed().as_secs_f64();
        let cpu = cpu0.zip(cpu_seconds()).map(|(a, b)| b - a);
        drop(collectors);
        pipeline.stop().await?;
        anyhow::Ok((runs, cpu, wall))
    })?;

    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut all: Vec<f64> = runs.iter().flat_map(|r| r.latencies.clone()).collect();
    all.sort_by(f64::total_cmp);
    println!();
    println!(
        "TopoNet load: {} robots, {:.0} s each in real time ({} Hz scans), {} shared workers per family",
        a.robots, a.seconds, rate, a.workers
    );
    println!(
        "{:>6}  {:<22}  {:>6}  {:>6}  {:>6}  {:>8}  {:>9}  {:>9}  {:>9}",
        "robot", "sequence", "scans", "places", "nodes", "missing", "p50 ms", "p99 ms", "lag ms"
    );
    for r in &runs {
        println!(
            "{:>6}  {:<22}  {:>6}  {:>6}  {:>6}  {:>8}  {:>9.1}  {:>9.1}  {:>9.1}",
            r.robot.as_str(),
            r.sequence,
            r.scans,
            r.places,
            r.nodes,
            r.missing,
            quantile(&r.latencies, 0.5),
            quantile(&r.latencies, 0.99),
            r.max_lag_ms
        );
    }
    let missing: usize = runs.iter().map(|r| r.missing).sum();
    let nodes: usize = runs.iter().map(|r| r.nodes).sum();
    println!(
        "all: {nodes} nodes, {missing} unanswered; latency scan -> semantic/** p50 {:.1} ms, p99 {:.1} ms over {} places",
        quantile(&all, 0.5),
        quantile(&all, 0.99),
        all.len()
    );
    if let Some(c) = cpu {
        println!(
            "CPU: {:.1} s over {:.1} s of replay and settling = {:.2} cores ({:.0}% of this machine's {cores})",
            c,
            wall,
            c / wall,
            100.0 * c / wall / cores as f64
        );
    }
    println!("total time {:.1} s", t0.elapsed().as_secs_f64());
    if let Some(p) = &a.json {
        write_json(
            p,
            &json!({
                "robots": runs.iter().map(|r| json!({
                    "robot": r.robot.as_str(),
                    "sequence": r.sequence,
                    "scans": r.scans,
                    "places": r.places,
                    "nodes": r.nodes,
                    "missing": r.missing,
                    "latency_ms": {"p50": quantile(&r.latencies, 0.5), "p99": quantile(&r.latencies, 0.99), "count": r.latencies.len()},
                    "max_lag_ms": r.max_lag_ms,
                })).collect::<Vec<_>>(),
                "seconds": a.seconds,
                "workers_per_family": a.workers,
                "latency_ms": {"p50": quantile(&all, 0.5), "p99": quantile(&all, 0.99), "count": all.len()},
                "unanswered": missing,
                "cpu_seconds": cpu,
                "wall_seconds": wall,
                "cores": cores,
            }),
        )?;
    }
    if missing > 0 {
        bail!("{missing} of {nodes} nodes were never answered");
    }
    Ok(())
}
