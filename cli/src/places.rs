//! The places of COLD sequences with their polar grids and class codes,
//! extracted from the floor maps once per run (in parallel).

use std::collections::BTreeMap;

use anyhow::{Context, bail};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use toponet_mapping::cold::Sequence;
use toponet_mapping::polar::PolarGrid;
use toponet_mapping::trajectory::{PathPlanner, TrajectoryConfig, plan_trajectory_on};
use toponet_mapping::{ClassSetup, Dataset, ViewRing};

use crate::check;
use crate::grid_cache;
use crate::place_cmd::CacheArgs;

/// The places (not placeholders) of one sequence.
pub struct SequencePlaces {
    pub name: String,
    pub floor: u8,
    pub node_ids: Vec<i64>,
    pub codes: Vec<String>,
    pub grids: Vec<PolarGrid>,
    /// Per place, when nearby views were asked for: its own grid first,
    /// then the grids seen from points near it in the same room. Empty
    /// otherwise (and for places on floors no split trains on).
    pub views: Vec<Vec<PolarGrid>>,
    /// Training views along the sequence's simulated trajectory, when asked
    /// for: a grid every `path_spacing` metres of travel, with the class
    /// code of the room outline containing its pose (poses in no room are
    /// skipped). Empty otherwise.
    pub path_views: Vec<(PolarGrid, String)>,
    /// Per place, the grids seen from its view ring's points (without its
    /// own grid; see [`toponet_mapping::ViewRing`]); an empty list per
    /// place when the ring has no points.
    pub ring: Vec<Vec<PolarGrid>>,
}

/// Which grids the places are seen from besides their own.
///
/// Training: extra views of each training place, raytraced from points
/// drawn uniformly in a disc around it, kept where the point is free on the
/// floor map and inside the place's own room outline (so the label holds),
/// and views along the simulated trajectory. A robot passing a place scans
/// it from many such poses; the topological map keeps one. Seeded per
/// (sequence, node), so the views do not depend on the order or the
/// parallelism of extraction.
///
/// Every place, training or test: the grids of its view ring, which its
/// place value is the mean over (deterministic, no labels used).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Views {
    /// Views per place besides its own (0: none).
    pub count: usize,
    /// Radius of the disc, metres.
    pub radius: f64,
    /// Also a view every this many metres along the sequence's simulated
    /// trajectory (0: none); see [`SequencePlaces::path_views`].
    pub path_spacing: f64,
    /// The ring of points every place is also seen from (training and test).
    pub ring: ViewRing,
}

impl Views {
    /// No extra views: every place is its own grid alone.
    pub const NONE: Views = Views {
        count: 0,
        radius: 0.0,
        path_spacing: 0.0,
        ring: ViewRing::NONE,
    };
}

/// Grids every `spacing` metres along the trajectory that visits the
/// sequence's places in timestamp order (default [`TrajectoryConfig`]:
/// clearance-aware shortest paths, on `planner` built for `map` with that
/// config), each with the class code of the room containing its pose;
/// poses in no room outline are skipped.
fn path_views(
    map: &toponet_mapping::cold::FloorMap,
    planner: &PathPlanner,
    rooms: &toponet_mapping::cold::RoomOutlines,
    topo: &toponet_mapping::cold::TopoMap,
    spacing: f64,
) -> anyhow::Result<Vec<(PolarGrid, String)>> {
    let traj = plan_trajectory_on(planner, topo, &TrajectoryConfig::default())?;
    let mut out = Vec::new();
    let mut travelled = 0.0;
    let mut last: Option<(f64, f64)> = None;
    for s in &traj.samples {
        let p = (s.pose_true.x, s.pose_true.y);
        if let Some(q) = last {
            travelled += (p.0 - q.0).hypot(p.1 - q.1);
        }
        last = Some(p);
        if travelled < spacing {
            continue;
        }
        travelled = 0.0;
        if let Some(room) = rooms.room_at(p.0, p.1) {
            out.push((
                PolarGrid::from_floor_map(map, p.0, p.1),
                room.class_code.clone(),
            ));
        }
    }
    Ok(out)
}

/// Points near (x, y) in `room` and free on `map`, up to `n`, drawn from
/// `rng` (at most 8n tries: a place in a cramped corner gets fewer).
fn nearby_points(
    map: &toponet_mapping::cold::FloorMap,
    room: &toponet_mapping::cold::Room,
    (x, y): (f64, f64),
    views: Views,
    rng: &mut ChaCha8Rng,
) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(views.count);
    for _ in 0..8 * views.count {
        if out.len() == views.count {
            break;
        }
        let r = views.radius * rng.random::<f64>().sqrt();
        let a = std::f64::consts::TAU * rng.random::<f64>();
        let (px, py) = (x + r * a.cos(), y + r * a.sin());
        if map.is_free(px, py) && room.contains(px, py) {
            out.push((px, py));
        }
    }
    out
}

impl SequencePlaces {
    /// Class index of every place under `setup` (None: unknown class).
    pub fn labels(&self, setup: ClassSetup) -> Vec<Option<usize>> {
        self.codes.iter().map(|c| setup.class_of_code(c)).collect()
    }

    /// Per place, every grid it is seen from: its own, then its ring's.
    pub fn seen(&self) -> Vec<Vec<&PolarGrid>> {
        self.grids
            .iter()
            .enumerate()
            .map(|(i, g)| {
                std::iter::once(g)
                    .chain(self.ring.get(i).into_iter().flatten())
                    .collect()
            })
            .collect()
    }
}

/// Fails where one of `floors` is not in `data`, saying which it has.
pub fn check_floors(data: &Dataset, floors: &[u8]) -> anyhow::Result<()> {
    if let Some(f) = floors.iter().find(|f| !data.floors().contains(f)) {
        bail!(
            "floor {f} is not in the dataset at {} (it has {:?})",
            data.root().display(),
            data.floors()
        );
    }
    Ok(())
}

/// Floors written as digits, `456` or `4,5,6` (spaces ignored); an empty
/// item between commas is refused ([`check::comma_items`]).
pub fn floor_digits(s: &str) -> Result<Vec<u8>, String> {
    check::comma_items(s, "floor digits, e.g. 456 or 4,5,6")?
        .iter()
        .flat_map(|i| i.chars())
        .filter(|c| !c.is_whitespace())
        .map(|c| {
            c.to_digit(10)
                .map(|d| d as u8)
                .ok_or_else(|| format!("'{c}' is not a floor digit"))
        })
        .collect()
}

/// Parses a split such as `456-7` into (training floors, test floor).
pub fn parse_split(s: &str) -> anyhow::Result<(Vec<u8>, u8)> {
    let (train, test) = s
        .split_once('-')
        .with_context(|| format!("split '{s}' is not of the form TRAIN-TEST, e.g. 456-7"))?;
    let digits = |t: &str| -> anyhow::Result<Vec<u8>> {
        // A missing side is told by the shape check below.
        if t.is_empty() {
            return Ok(Vec::new());
        }
        floor_digits(t).map_err(|e| anyhow::anyhow!("split '{s}': {e}"))
    };
    let train = digits(train)?;
    let test = digits(test)?;
    if train.is_empty() || test.len() != 1 {
        bail!("split '{s}' needs one or more training floors and exactly one test floor");
    }
    if train.contains(&test[0]) {
        bail!("split '{s}' tests on a training floor");
    }
    if let Some(f) = check::first_repeat(&train) {
        bail!("split '{s}' names training floor {f} twice");
    }
    Ok((train, test[0]))
}

/// Extracts the places of every sequence on `floors`, keyed by sequence
/// name, with the extra training views of `views` of each place on the floors in
/// `view_floors`. A floor's grids are taken from the cache when they are
/// there under the same key (see [`crate::grid_cache`]) and stored there
/// otherwise; `--no-cache` extracts afresh (and stores).
pub fn load(
    data: &Dataset,
    floors: &[u8],
    views: Views,
    view_floors: &[u8],
    cache: &CacheArgs,
) -> anyhow::Result<BTreeMap<String, SequencePlaces>> {
    check_floors(data, floors)?;
    let mut out = BTreeMap::new();
    for &f in floors {
        let map = data
            .floor_map(f)
            .with_context(|| format!("loading the map of floor {f}"))?;
        let rooms = if (views.count > 0 || views.path_spacing > 0.0) && view_floors.contains(&f) {
            Some(
                data.rooms(f)
                    .with_context(|| format!("loading the room outlines of floor {f}"))?,
            )
        } else {
            None
        };
        let seqs: Vec<&Sequence> = data.sequences_of_floor(f).collect();
        // A place off the map would be all unknown cells: a map that does
        // not cover its topological maps is the wrong map, not data.
        for s in &seqs {
            let (outside, total) = s.topo.places().fold((0, 0), |(o, t), (_, n)| {
                (o + usize::from(map.cell_at(n.x, n.y).is_none()), t + 1)
            });
            if outside > 0 {
                let [ox, oy, _] = map.origin();
                bail!(
                    "{outside} of the {total} places of {} lie outside the map of floor {f} \
                     ({} x {} cells of {} m from ({ox}, {oy})): the floor map does not cover \
                     its topological maps",
                    s.name,
                    map.width(),
                    map.height(),
                    map.resolution()
                );
            }
        }
        let key = grid_cache::key(f, &map, rooms.as_ref(), &seqs, views);
        let path = grid_cache::path(&cache.dir(), &key);
        let cached = if cache.no_cache || !path.exists() {
            None
        } else {
            match grid_cache::load(&path, &key).and_then(|st| check_stored(st, f, &seqs, &map)) {
                Ok(done) => Some(done),
                Err(e) => {
                    eprintln!(
                        "warning: cached grids {} not used ({e:#}); extracting afresh",
                        path.display()
                    );
                    None
                }
            }
        };
        let done = match cached {
            Some(done) => done,
            None => {
                let done = extract_floor(f, &map, rooms.as_ref(), &seqs, views)?;
                if let Err(e) = grid_cache::save(&path, &key, &done) {
                    eprintln!("warning: grids of floor {f} not cached: {e:#}");
                }
                done
            }
        };
        for sp in done {
            out.insert(sp.name.clone(), sp);
        }
    }
    Ok(out)
}

/// The stored places of `seqs` (all on floor `f`), after checking that
/// they are these sequences' places and that the first place of each
/// raytraces to its stored grid.
fn check_stored(
    stored: Vec<SequencePlaces>,
    f: u8,
    seqs: &[&Sequence],
    map: &toponet_mapping::cold::FloorMap,
) -> anyhow::Result<Vec<SequencePlaces>> {
    if stored.len() != seqs.len() {
        bail!(
            "{} sequences stored, {} on the floor",
            stored.len(),
            seqs.len()
        );
    }
    for (s, sp) in seqs.iter().zip(&stored) {
        let ids: Vec<i64> = s.topo.places().map(|(_, n)| n.id).collect();
        if sp.name != s.name || sp.floor != f || sp.node_ids != ids || sp.grids.len() != ids.len() {
            bail!("the stored {} is not the floor's {}", sp.name, s.name);
        }
        if let (Some((_, n)), Some(own)) = (s.topo.places().next(), sp.grids.first())
            && PolarGrid::from_floor_map(map, n.x, n.y) != *own
        {
            bail!("the first place of {} raytraces to another grid", s.name);
        }
    }
    Ok(stored)
}

/// Raytraces the places of `seqs` (all on floor `f`), in parallel.
fn extract_floor(
    f: u8,
    map: &toponet_mapping::cold::FloorMap,
    rooms: Option<&toponet_mapping::cold::RoomOutlines>,
    seqs: &[&Sequence],
    views: Views,
) -> anyhow::Result<Vec<SequencePlaces>> {
    // One planner for every sequence of the floor.
    let planner = match rooms {
        Some(_) if views.path_spacing > 0.0 => Some(
            PathPlanner::new(map, &TrajectoryConfig::default())
                .with_context(|| format!("planning paths on floor {f}"))?,
        ),
        _ => None,
    };
    seqs.par_iter()
        .map(|s| -> anyhow::Result<SequencePlaces> {
            let mut sp = SequencePlaces {
                name: s.name.clone(),
                floor: f,
                node_ids: Vec::new(),
                codes: Vec::new(),
                grids: Vec::new(),
                views: Vec::new(),
                path_views: Vec::new(),
                ring: Vec::new(),
            };
            if let (Some(rooms), Some(planner)) = (rooms, &planner) {
                sp.path_views = path_views(map, planner, rooms, &s.topo, views.path_spacing)
                    .with_context(|| format!("the trajectory of {}", s.name))?;
            }
            for (_, n) in s.topo.places() {
                sp.node_ids.push(n.id);
                sp.codes.push(n.class_code.clone());
                let own = PolarGrid::from_floor_map(map, n.x, n.y);
                if views.count > 0
                    && let Some(rooms) = rooms
                {
                    let mut v = vec![own.clone()];
                    let room = n.room_id.as_deref().and_then(|r| rooms.get(r));
                    if let Some(room) = room {
                        let mut rng = ChaCha8Rng::seed_from_u64(view_seed(&s.name, n.id));
                        for (px, py) in nearby_points(map, room, (n.x, n.y), views, &mut rng) {
                            v.push(PolarGrid::from_floor_map(map, px, py));
                        }
                    }
                    sp.views.push(v);
                }
                sp.ring.push(views.ring.views(map, n.x, n.y));
                sp.grids.push(own);
            }
            Ok(sp)
        })
        .collect()
}

/// The seed of a place's nearby views: FNV-1a of the sequence name and node id.
fn view_seed(sequence: &str, node: i64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in sequence.bytes().chain(node.to_le_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// One leave-one-floor-out split: its name (`456-7`), training floors, test floor.
pub struct Split {
    pub name: String,
    pub train: Vec<u8>,
    pub test: u8,
}

/// What every leave-one-floor-out command starts from: the parsed splits and
/// class setups, and the places of every floor they touch.
pub struct Protocol {
    pub splits: Vec<Split>,
    pub setups: Vec<ClassSetup>,
    pub places: BTreeMap<String, SequencePlaces>,
}

impl Protocol {
    /// Parses `splits` and `classes` and extracts the places of their
    /// floors, with the extra training views of `views` on the training
    /// floors and its view ring on all.
    pub fn load(
        data: &Dataset,
        splits: &[String],
        classes: &[usize],
        views: Views,
        cache: &CacheArgs,
    ) -> anyhow::Result<Protocol> {
        let t0 = std::time::Instant::now();
        let splits: Vec<Split> = splits
            .iter()
            .map(|s| {
                parse_split(s).map(|(train, test)| Split {
                    name: s.clone(),
                    train,
                    test,
                })
            })
            .collect::<anyhow::Result<_>>()?;
        if let Some(twice) = splits
            .iter()
            .enumerate()
            .find_map(|(i, s)| splits[..i].iter().any(|t| t.name == s.name).then_some(s))
        {
            bail!("split '{}' is given twice", twice.name);
        }
        let setups: Vec<ClassSetup> = classes
            .iter()
            .map(|&c| ClassSetup::from_count(c).map_err(|e| anyhow::anyhow!("--classes: {e}")))
            .collect::<anyhow::Result<_>>()?;
        if let Some(twice) = check::first_repeat(classes) {
            bail!("--classes: {twice} is given twice");
        }
        let mut floors: Vec<u8> = splits
            .iter()
            .flat_map(|s| s.train.iter().copied().chain([s.test]))
            .collect();
        floors.sort_unstable();
        floors.dedup();
        let mut train: Vec<u8> = splits.iter().flat_map(|s| s.train.clone()).collect();
        train.sort_unstable();
        train.dedup();
        eprintln!("extracting polar grids of the places of floors {floors:?} ...");
        let places = load(data, &floors, views, &train, cache)?;
        let views: usize = places.values().flat_map(|s| &s.views).map(Vec::len).sum();
        let path: usize = places.values().map(|s| s.path_views.len()).sum();
        eprintln!(
            "{} sequences, {} places{}{}, in {:.1} s",
            places.len(),
            places.values().map(|s| s.grids.len()).sum::<usize>(),
            if views > 0 {
                format!(" ({views} training views)")
            } else {
                String::new()
            },
            if path > 0 {
                format!(" ({path} views along the trajectories)")
            } else {
                String::new()
            },
            t0.elapsed().as_secs_f64()
        );
        Ok(Protocol {
            splits,
            setups,
            places,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_mapping::cold::{FloorMap, Room};
    use toponet_mapping::polar::CellState;

    /// A 4 m x 4 m free map with a wall at x = 2 m; a room outline over
    /// the left half.
    fn map_and_room() -> (FloorMap, Room) {
        let (w, h, res) = (200, 200, 0.02);
        let cells: Vec<CellState> = (0..w * h)
            .map(|k| {
                if k % w == 100 {
                    CellState::Occupied
                } else {
                    CellState::Free
                }
            })
            .collect();
        let map = FloorMap::from_cells(w, h, res, [0.0, 0.0, 0.0], &cells).unwrap();
        let room = Room::new(
            "4-1PO-1",
            vec![(0.0, 0.0), (1.99, 0.0), (1.99, 4.0), (0.0, 4.0)],
        )
        .unwrap();
        (map, room)
    }

    /// On a real sequence: one view per `spacing` metres of the planned
    /// path (fewer only where the pose is in no room), every one labelled
    /// with a room's class code, the same on a second call.
    #[test]
    fn path_views_follow_the_trajectory_and_its_rooms() {
        let data = Dataset::open_default().unwrap();
        let seq = data.sequences_of_floor(4).next().unwrap();
        let map = data.floor_map(4).unwrap();
        let rooms = data.rooms(4).unwrap();
        let spacing = 2.0;
        let planner = PathPlanner::new(&map, &TrajectoryConfig::default()).unwrap();
        let views = path_views(&map, &planner, &rooms, &seq.topo, spacing).unwrap();
        let length =
            toponet_mapping::plan_trajectory(&map, &seq.topo, &TrajectoryConfig::default())
                .unwrap()
                .length();
        let most = (length / spacing).floor() as usize;
        assert!(
            views.len() <= most && views.len() * 10 >= most * 8,
            "{} views on a {length:.1} m path",
            views.len()
        );
        let codes: Vec<&str> = rooms
            .rooms()
            .iter()
            .map(|r| r.class_code.as_str())
            .collect();
        assert!(views.iter().all(|(_, c)| codes.contains(&c.as_str())));
        assert!(
            views
                .iter()
                .all(|(g, _)| g.count(CellState::Unknown) < g.cells().len())
        );
        assert_eq!(
            views,
            path_views(&map, &planner, &rooms, &seq.topo, spacing).unwrap()
        );
    }

    #[test]
    fn a_split_names_each_floor_once() {
        assert_eq!(parse_split("456-7").unwrap(), (vec![4, 5, 6], 7));
        assert_eq!(parse_split("45-6").unwrap(), (vec![4, 5], 6));
        let e = parse_split("44-7").unwrap_err().to_string();
        assert_eq!(e, "split '44-7' names training floor 4 twice");
        let e = parse_split("454-7").unwrap_err().to_string();
        assert!(e.contains("floor 4 twice"), "{e}");
        assert!(parse_split("456-4").is_err());
    }

    /// `demo --split` is one split, so a comma may stand between its
    /// floors; an empty item between commas is refused, naming the split.
    #[test]
    fn a_split_refuses_an_empty_floor_item() {
        assert_eq!(parse_split("4,5,6-7").unwrap(), (vec![4, 5, 6], 7));
        for bad in ["4,,5-7", "45,-7", ",45-7", "45-7,", "45-,7", "4, ,5-7"] {
            let e = parse_split(bad)
                .err()
                .unwrap_or_else(|| panic!("{bad}: accepted"))
                .to_string();
            assert!(
                e.starts_with(&format!("split '{bad}': ")) && e.contains("empty"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn nearby_points_stay_in_the_disc_the_room_and_free_space() {
        let (map, room) = map_and_room();
        let nearby = Views {
            path_spacing: 0.0,
            count: 50,
            radius: 0.5,
            ring: ViewRing::NONE,
        };
        // A place 0.2 m from the wall: about half the disc is across it.
        let (x, y) = (1.8, 2.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts = nearby_points(&map, &room, (x, y), nearby, &mut rng);
        assert!(pts.len() > 10, "only {} points", pts.len());
        for &(px, py) in &pts {
            assert!(((px - x).powi(2) + (py - y).powi(2)).sqrt() <= 0.5 + 1e-12);
            assert!(room.contains(px, py) && map.is_free(px, py), "({px}, {py})");
        }
        // Seeded: the same seed gives the same points.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(pts, nearby_points(&map, &room, (x, y), nearby, &mut rng));
        assert_ne!(
            view_seed("floor4_cloudy_a1", 3),
            view_seed("floor4_cloudy_a1", 4)
        );
    }
}
