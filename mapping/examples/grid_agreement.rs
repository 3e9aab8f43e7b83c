//! Replays a COLD sequence with simulated scans into the rolling grid and
//! prints how well its polar grids agree with the floor map's at every place.
//!
//! `cargo run --release -p toponet-mapping --example grid_agreement [sequence] [data dir]`

use std::time::Instant;

use toponet_mapping::{
    Dataset, PolarGrid, ReplayConfig, TrajectoryConfig, plan_trajectory, replay_agreement,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let name = args
        .next()
        .unwrap_or_else(|| "floor4_cloudy_a1".to_string());
    let dir = args
        .next()
        .map_or_else(toponet_mapping::default_data_dir, Into::into);

    let t = Instant::now();
    let data = Dataset::open(&dir)?;
    let seq = data
        .sequence(&name)
        .ok_or_else(|| format!("no sequence {name}"))?;
    let map = data.floor_map(seq.floor)?;
    println!(
        "loaded {name} (floor {}, {} nodes) in {:.2?}",
        seq.floor,
        seq.topo.len(),
        t.elapsed()
    );

    let t = Instant::now();
    let traj = plan_trajectory(&map, &seq.topo, &TrajectoryConfig::default())?;
    println!(
        "trajectory: {} samples, {} places visited, {:.1} m, {} skipped, planned in {:.2?}",
        traj.samples.len(),
        traj.visits().count(),
        traj.length(),
        traj.warnings.len(),
        t.elapsed()
    );
    for w in &traj.warnings {
        println!("  skipped node {}: {}", w.node, w.message);
    }

    // Polar grid extraction speed on the floor map.
    let places: Vec<_> = seq.topo.places().map(|(_, n)| (n.x, n.y)).collect();
    let _ = PolarGrid::from_floor_map(&map, places[0].0, places[0].1); // builds the tables
    let t = Instant::now();
    let rounds = 10;
    for _ in 0..rounds {
        for &(x, y) in &places {
            std::hint::black_box(PolarGrid::from_floor_map(&map, x, y));
        }
    }
    let per_grid = t.elapsed().as_secs_f64() * 1e3 / (rounds * places.len()) as f64;
    println!(
        "polar grid extraction: {per_grid:.3} ms/grid over {} grids",
        rounds * places.len()
    );

    let t = Instant::now();
    let report = replay_agreement(&map, &traj, &ReplayConfig::default())?;
    println!("replayed {} scans in {:.2?}", report.scans, t.elapsed());
    println!(
        "agreement rolling grid vs floor map over {} places: mean {:.2}%, min {:.2}%, pooled {:.2}% of {} cells compared ({:.0} per place)",
        report.places.len(),
        100.0 * report.mean(),
        100.0 * report.min(),
        100.0 * report.pooled(),
        report.compared(),
        report.compared() as f64 / report.places.len().max(1) as f64
    );
    let mut worst: Vec<_> = report.places.iter().collect();
    worst.sort_by(|a, b| a.agreement.fraction().total_cmp(&b.agreement.fraction()));
    for p in worst.iter().take(3) {
        println!(
            "  worst: node {} {:.2}% of {}",
            p.node,
            100.0 * p.agreement.fraction(),
            p.agreement.compared
        );
    }
    Ok(())
}
