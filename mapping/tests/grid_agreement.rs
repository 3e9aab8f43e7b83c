//! Polar grids from the rolling grid, built from simulated scans along a
//! real COLD trajectory, agree with those from the floor map.
//!
//! The full-sequence figure comes from `examples/grid_agreement.rs`.

use toponet_mapping::{Dataset, ReplayConfig, TrajectoryConfig, plan_trajectory, replay_agreement};

#[test]
fn rolling_grid_polar_grids_agree_with_the_floor_map() {
    let data = Dataset::open_default().unwrap();
    let seq = data.sequence("floor4_cloudy_a1").unwrap();
    let map = data.floor_map(seq.floor).unwrap();
    let traj = plan_trajectory(&map, &seq.topo, &TrajectoryConfig::default()).unwrap();
    assert!(traj.warnings.is_empty(), "{:?}", traj.warnings);
    assert_eq!(traj.visits().count(), seq.topo.places().count());
    let config = ReplayConfig {
        max_places: Some(15),
        ..ReplayConfig::default()
    };
    let report = replay_agreement(&map, &traj, &config).unwrap();
    assert_eq!(report.places.len(), 15);
    println!(
        "mean {:.4} min {:.4} over {} cells",
        report.mean(),
        report.min(),
        report.compared()
    );
    assert!(
        report.compared() > 15 * 300,
        "too few cells compared: {}",
        report.compared()
    );
    for p in &report.places {
        assert!(
            p.agreement.fraction() >= 0.9,
            "node {}: {:?}",
            p.node,
            p.agreement
        );
    }
}
