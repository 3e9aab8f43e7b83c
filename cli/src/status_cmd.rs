//! `toponet status`: which of a robot's services answer, for how long they
//! have been up, and which of their counters tell of trouble, from the
//! health reports every service serves under `semantic/<robot>/health/**`.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::bail;
use clap::Args;
use toponet_proto::{GraphView, Health, Name, NodeKind, Novelty, decode_json, keys};

use crate::get_cmd;

/// The services one robot needs besides its template workers.
pub const CORE: [&str; 4] = [
    "scan-integrator",
    "topo-mapper",
    "place-worker",
    "aggregator",
];
/// How template workers' health keys begin (`template-worker-<template>`).
const WORKER: &str = "template-worker-";

#[derive(Args, Debug)]
pub struct StatusArgs {
    /// The robot whose services to ask.
    #[arg(long, default_value = "r1")]
    pub robot: String,
    #[command(flatten)]
    pub client: get_cmd::ClientArgs,
    /// Seconds to wait for the services' replies at most.
    #[arg(long, default_value_t = 5)]
    pub timeout: u64,
    /// Every counter of every service, not only the trouble ones.
    #[arg(long)]
    pub all: bool,
    /// The template-worker families the model needs (as `toponet models`
    /// prints them in TOPONET_TEMPLATES, here comma-separated), each
    /// required to answer; without it any one family will do.
    #[arg(long, value_name = "LIST",
          value_parser = crate::check::comma_list(clap::builder::StringValueParser::new(), "templates"))]
    pub templates: Option<crate::check::List<String>>,
}

/// What the reports say as a whole: the exit status of `toponet status`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Every core service and at least one template worker answered: 0.
    Whole,
    /// Some answered, not all of those: 2.
    Missing,
}

/// Whether counter `name` counts something lost, refused or gone wrong
/// (the others count work done). Counters add up from the service's
/// start: one that is not zero says it happened, not that it still does.
pub fn is_trouble(name: &str) -> bool {
    const ENDS: [&str; 14] = [
        "_dropped",
        "_failed",
        "_failures",
        "_evicted",
        "_invalid",
        "_lost",
        "_late",
        "_refused",
        "_resent",
        "_gaps",
        "_down",
        "_reset",
        "_deferred",
        "_other_graph",
    ];
    ENDS.iter().any(|e| name.ends_with(e))
        || name.starts_with("places_skipped")
        || name.starts_with("polar_after")
}

/// `s` seconds as `4.2 s`, `3m12s`, `2h05m` or `3d04h`.
fn span(s: f64) -> String {
    let t = s.max(0.0) as u64;
    match t {
        _ if s < 60.0 => format!("{s:.1} s"),
        0..3600 => format!("{}m{:02}s", t / 60, t % 60),
        3600..86400 => format!("{}h{:02}m", t / 3600, t % 3600 / 60),
        _ => format!("{}d{:02}h", t / 86400, t % 86400 / 3600),
    }
}

fn listed<'a>(items: impl Iterator<Item = (&'a String, &'a u64)>) -> String {
    items
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The table of `toponet status` for `robot` from its services' health
/// reports (any order; several of one service are several instances), and
/// the map it serves, if it answered.
pub fn render(
    robot: &str,
    reports: &[Health],
    graph: Option<&GraphView>,
    novelty: Option<&Novelty>,
    all: bool,
    templates: Option<&[String]>,
) -> (String, Verdict) {
    use std::fmt::Write;
    let mut out = String::new();
    let mut sorted: Vec<&Health> = reports.iter().collect();
    // Core services in pipeline order, then the template workers.
    let rank = |h: &Health| {
        CORE.iter()
            .position(|c| *c == h.service)
            .unwrap_or(CORE.len())
    };
    sorted.sort_by(|a, b| {
        (rank(a), &a.service, &a.instance).cmp(&(rank(b), &b.service, &b.instance))
    });
    let width = sorted
        .iter()
        .map(|h| h.service.len())
        .max()
        .unwrap_or(0)
        .max(7);
    let _ = writeln!(
        out,
        "{:<width$}  {:<16}  {:>8}  what it has done",
        "service", "instance", "up"
    );
    let mut trouble = Vec::new();
    for h in &sorted {
        let instance: String = h.instance.chars().take(16).collect();
        let work = listed(
            h.counters
                .iter()
                .filter(|(k, v)| all || (!is_trouble(k) && **v > 0)),
        );
        let _ = writeln!(
            out,
            "{:<width$}  {instance:<16}  {:>8}  {}",
            h.service,
            span(h.uptime_s),
            if work.is_empty() { "-" } else { &work }
        );
        let bad = listed(h.counters.iter().filter(|(k, v)| is_trouble(k) && **v > 0));
        let refused = listed(h.rejected.iter().filter(|(_, v)| **v > 0));
        let mut what = Vec::new();
        if !bad.is_empty() {
            what.push(bad);
        }
        if !refused.is_empty() {
            what.push(format!("refused input: {refused}"));
        }
        if !what.is_empty() {
            trouble.push(format!("  {} {instance}: {}", h.service, what.join("; ")));
        }
    }
    let mut count: BTreeMap<&str, usize> = BTreeMap::new();
    for h in reports {
        *count.entry(h.service.as_str()).or_default() += 1;
    }
    for (service, n) in &count {
        if CORE.contains(service) && *n > 1 {
            trouble.push(format!(
                "  {n} instances of {service} answer for robot {robot}: one is expected \
                 (two robots under one name?)"
            ));
        }
    }
    if !trouble.is_empty() {
        let _ = writeln!(out, "\nsince they started:");
        for t in &trouble {
            let _ = writeln!(out, "{t}");
        }
    }
    let families: Vec<&str> = count
        .keys()
        .filter_map(|s| s.strip_prefix(WORKER))
        .collect();
    let missing: Vec<&str> = CORE
        .iter()
        .copied()
        .filter(|c| !count.contains_key(c))
        .collect();
    let _ = writeln!(out);
    if families.is_empty() {
        let _ = writeln!(out, "template workers: none answered");
    } else {
        let _ = writeln!(
            out,
            "template workers: {} ({} instances)",
            families.join(", "),
            count
                .iter()
                .filter(|(s, _)| s.starts_with(WORKER))
                .map(|(_, n)| n)
                .sum::<usize>()
        );
    }
    match graph {
        Some(g) => {
            let places = g.nodes.iter().filter(|n| n.kind == NodeKind::Place).count();
            let _ = write!(
                out,
                "map: {places} places, {} placeholders, {} edges",
                g.nodes.len() - places,
                g.edges.len()
            );
            if let Some(n) = novelty {
                let _ = write!(
                    out,
                    "; novelty {:.3} per place{}",
                    n.structure_per_place,
                    match n.novel {
                        Some(true) => " (novel)",
                        Some(false) => " (familiar)",
                        None => "",
                    }
                );
            }
            let _ = writeln!(out);
        }
        None => {
            let _ = writeln!(out, "map: none served yet");
        }
    }
    let mut gone: Vec<String> = missing.iter().map(|s| s.to_string()).collect();
    match templates {
        Some(wanted) => gone.extend(
            wanted
                .iter()
                .filter(|t| !families.contains(&t.as_str()))
                .map(|t| format!("{WORKER}{t}")),
        ),
        None if families.is_empty() => gone.push("every template worker".into()),
        None => {}
    }
    let verdict = if gone.is_empty() {
        Verdict::Whole
    } else {
        let _ = writeln!(out, "missing: {}", gone.join(", "));
        Verdict::Missing
    };
    (out, verdict)
}

/// `toponet status`: prints the table; `Ok(status)` is the exit status
/// (0 whole, 2 something missing); nothing answering is an error (1).
pub fn status(a: &StatusArgs) -> anyhow::Result<i32> {
    let robot = Name::new(a.robot.clone()).map_err(|e| anyhow::anyhow!("--robot: {e}"))?;
    let health_key = format!("semantic/{robot}/health/**");
    get_cmd::check_target(&health_key, &a.client.connect)?;
    let timeout = Duration::from_secs(a.timeout);
    get_cmd::runtime()?.block_on(async {
        toponet_runtime::cli::init_tracing_or(get_cmd::CLIENT_LOG);
        let session = a.client.open().await?;
        let asked = Instant::now();
        let (graph_key, novelty_key) =
            (keys::semantic_graph(&robot), keys::semantic_novelty(&robot));
        let (health, graph, novelty) = tokio::join!(
            get_cmd::collect_replies(&session, &health_key, timeout),
            get_cmd::collect_replies(&session, &graph_key, timeout),
            get_cmd::collect_replies(&session, &novelty_key, timeout),
        );
        let waited = asked.elapsed();
        let links = get_cmd::links(&session).await;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        let health = health?;
        let error_replies = health.errors.len();
        let mut reports = Vec::new();
        for (key, payload) in &health.values {
            match decode_json::<Health>(payload) {
                Ok(h) => reports.push(h),
                Err(e) => eprintln!("warning: {key} is not a health report ({e}); left out"),
            }
        }
        if reports.is_empty() {
            bail!(
                "{}",
                get_cmd::Unanswered {
                    key: &health_key,
                    waited,
                    timeout,
                    error_replies,
                    links,
                    destination: a.client.destination(),
                    mode: a.client.mode_of(),
                }
            );
        }
        let first = |r: anyhow::Result<get_cmd::Replies>| {
            r.ok()
                .and_then(|r| r.values.into_iter().next())
                .map(|(_, p)| p)
        };
        let graph: Option<GraphView> = first(graph).and_then(|p| decode_json(&p).ok());
        let novelty: Option<Novelty> = first(novelty).and_then(|p| decode_json(&p).ok());
        let (table, verdict) = render(
            robot.as_str(),
            &reports,
            graph.as_ref(),
            novelty.as_ref(),
            a.all,
            a.templates.as_deref(),
        );
        println!(
            "robot {robot} at {}: {} services answered in {:.1} s\n",
            a.client.destination(),
            reports.len(),
            waited.as_secs_f64()
        );
        print!("{table}");
        Ok(match verdict {
            Verdict::Whole => 0,
            Verdict::Missing => 2,
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_runtime::{HealthTask, SessionConfig, open_session};

    fn report(service: &str, instance: &str, counters: &[(&str, u64)]) -> Health {
        Health::new(
            service.into(),
            instance.into(),
            1.0,
            75.0,
            counters.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            BTreeMap::new(),
        )
    }

    #[test]
    fn trouble_counters_are_told_from_work() {
        for bad in [
            "deltas_dropped",
            "evaluations_failed",
            "graph_log_failures",
            "likelihoods_pending_evicted",
            "publish_invalid",
            "workers_lost",
            "polar_answered_late",
            "places_refused",
            "shards_resent",
            "delta_gaps",
            "mapper_down",
            "clock_reset",
            "snapshot_deferred",
            "deltas_other_graph",
            "places_skipped_limit",
            "polar_after_window",
        ] {
            assert!(is_trouble(bad), "{bad}");
        }
        for fine in [
            "scans",
            "places",
            "deltas",
            "resyncs",
            "mapper_up",
            "parts_evaluated",
        ] {
            assert!(!is_trouble(fine), "{fine}");
        }
    }

    #[test]
    fn the_table_names_what_is_missing_and_what_went_wrong() {
        let mut reports = vec![
            report("aggregator", "aa", &[("updates", 4), ("deltas_dropped", 3)]),
            report("scan-integrator", "bb", &[("scans", 120)]),
            report("topo-mapper", "cc", &[("places", 7)]),
        ];
        reports[2].rejected.insert("pose_decode".into(), 2);
        let (t, v) = render("r1", &reports, None, None, false, None);
        assert_eq!(v, Verdict::Missing);
        assert!(
            t.contains("missing: place-worker, every template worker"),
            "{t}"
        );
        assert!(t.contains("aggregator aa: deltas_dropped 3"), "{t}");
        assert!(t.contains("refused input: pose_decode 2"), "{t}");
        // Pipeline order: the integrator first, the aggregator last.
        let at = |s: &str| {
            t.find(&format!("\n{s} "))
                .unwrap_or_else(|| panic!("{s}: {t}"))
        };
        assert!(at("scan-integrator") < at("topo-mapper"));
        assert!(at("topo-mapper") < at("aggregator"));
        assert!(t.contains("1m15s"), "{t}");
        // The trouble counter is not shown as work unless --all.
        assert!(!t.contains("updates 4, deltas_dropped"), "{t}");
        let (t, _) = render("r1", &reports, None, None, true, None);
        assert!(t.contains("deltas_dropped 3, updates 4"), "{t}");

        reports.push(report("place-worker", "dd", &[]));
        reports.push(report("template-worker-pair", "w0", &[("parts", 9)]));
        reports.push(report("template-worker-pair", "w1", &[]));
        reports.push(report("aggregator", "ee", &[]));
        let (t, v) = render("r1", &reports, None, None, false, None);
        assert_eq!(v, Verdict::Whole, "{t}");
        assert!(t.contains("template workers: pair (2 instances)"), "{t}");
        assert!(t.contains("2 instances of aggregator"), "{t}");
        assert!(t.contains("map: none served yet"), "{t}");
        // A family the model needs and nobody serves.
        let wanted = ["pair".to_string(), "star4".to_string()];
        let (t, v) = render("r1", &reports, None, None, false, Some(&wanted));
        assert_eq!(v, Verdict::Missing, "{t}");
        assert!(t.contains("missing: template-worker-star4"), "{t}");
        let (_, v) = render("r1", &reports, None, None, false, Some(&wanted[..1]));
        assert_eq!(v, Verdict::Whole);
    }

    #[test]
    fn spans_read_at_a_glance() {
        assert_eq!(span(4.25), "4.2 s");
        assert_eq!(span(192.0), "3m12s");
        assert_eq!(span(7500.0), "2h05m");
        assert_eq!(span(3.0 * 86400.0 + 4.0 * 3600.0), "3d04h");
    }

    /// Waits until `service`'s health task has declared its queryable
    /// (`HealthTask::start` returns before it has).
    async fn served(s: &zenoh::Session, robot: &Name, service: &str) {
        let key = keys::semantic_health(robot, &Name::new(service).unwrap());
        let declared = toponet_runtime::wire::wait_for_queryable(s, &key, std::future::pending());
        tokio::time::timeout(Duration::from_secs(10), declared)
            .await
            .expect("the health queryable is declared")
            .unwrap();
    }

    /// Against real health tasks on a loopback session: every service
    /// that answers is counted, and status is 2 until they all do.
    #[test]
    fn status_reads_the_health_the_services_serve() {
        let rt = get_cmd::runtime().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{}", toponet_embedded::free_port());
        let robot = Name::new("r7").unwrap();
        let (server, mut tasks) = rt.block_on(async {
            let s = open_session(&SessionConfig {
                listen: vec![endpoint.clone()],
                ..SessionConfig::default()
            })
            .await
            .unwrap();
            let mut tasks = Vec::new();
            for service in ["scan-integrator", "topo-mapper", "place-worker"] {
                let (h, t) = HealthTask::start(&s, &robot, service, 100).unwrap();
                h.incr("scans");
                tasks.push((h, t));
                served(&s, &robot, service).await;
            }
            (s, tasks)
        });
        let args = |robot: &str| StatusArgs {
            robot: robot.into(),
            client: get_cmd::ClientArgs {
                connect: Some(endpoint.clone()),
                mode: "client".into(),
                zenoh_config: None,
            },
            timeout: 5,
            all: false,
            templates: None,
        };
        assert_eq!(status(&args("r7")).unwrap(), 2);
        // Another robot has no services here: an error naming the key.
        let e = status(&args("r8")).unwrap_err().to_string();
        assert!(e.contains("semantic/r8/health/**"), "{e}");
        rt.block_on(async {
            for service in ["aggregator", "template-worker-three"] {
                tasks.push(HealthTask::start(&server, &robot, service, 100).unwrap());
                served(&server, &robot, service).await;
            }
        });
        assert_eq!(status(&args("r7")).unwrap(), 0);
        rt.block_on(async {
            for (_, t) in tasks.drain(..) {
                t.stop().await;
            }
            server.close().await.unwrap();
        });
    }
}
