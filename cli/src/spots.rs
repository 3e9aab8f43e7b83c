//! Wrong place answers grouped by where they are.
//!
//! The eight test sequences of a floor are seen in one floor map, so the
//! same spot of the building comes back in every sequence with nearly the
//! same grid, and a place a model gets wrong in one sequence it mostly gets
//! wrong in all of them. Accuracy over a floor's sequences therefore moves
//! in steps of whole spots: one spot wrong in all eight sequences of a floor
//! of about 90 places is roughly a quarter of a point of the overall mean.
//! `toponet eval` prints how many spots the wrong answers of each method
//! sit at, and which spots cost TopoNet most, so a change can be read as
//! "fixed these spots, broke those" rather than as a bare percentage.

use serde_json::{Value, json};

use crate::render_map::SpotMark;

/// Places of one room whose positions lie within this distance (m) of a
/// spot's first place belong to that spot: half the 0.8 m lattice spacing,
/// so two lattice neighbours are two spots.
pub const SPOT_RADIUS_M: f64 = 0.4;

/// A place this close (m) to its room's outline sits where its label
/// changes: a few centimetres decide it.
pub const ON_OUTLINE_M: f64 = 0.1;

/// The methods whose answers a [`PlaceAnswer`] holds, in its order.
pub const METHODS: [&str; 3] = ["local", "mrf", "toponet"];

/// One labelled place of one test sequence and every method's answer.
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceAnswer {
    /// The floor the sequence is on.
    pub floor: u8,
    /// The room id from `rooms.dat`, when it lists the place.
    pub room: Option<String>,
    /// Position in the floor's map frame (m).
    pub x: f64,
    /// Position in the floor's map frame (m).
    pub y: f64,
    /// Distance to its room's outline in `labels.json` (m), when the room
    /// has one.
    pub outline_m: Option<f64>,
    /// True class index.
    pub truth: usize,
    /// Answers of local SPNs, SPNs + MRF and TopoNet, as in [`METHODS`].
    pub answers: [usize; 3],
}

/// A spot: one room's places within [`SPOT_RADIUS_M`] of the first of them,
/// over all test sequences of its floor.
#[derive(Clone, Debug, PartialEq)]
pub struct Spot {
    /// Indices of its places in the answers it was made from.
    pub members: Vec<usize>,
}

/// Groups places into spots, greedily in the given order: each place joins
/// the first spot of its floor and room whose first place is within
/// [`SPOT_RADIUS_M`], or starts a new one. Places without a room are each
/// grouped only with places that also have none.
pub fn group(answers: &[PlaceAnswer]) -> Vec<Spot> {
    let mut spots: Vec<Spot> = Vec::new();
    for (i, a) in answers.iter().enumerate() {
        let found = spots.iter_mut().find(|s| {
            let f = &answers[s.members[0]];
            f.floor == a.floor && f.room == a.room && (f.x - a.x).hypot(f.y - a.y) <= SPOT_RADIUS_M
        });
        match found {
            Some(s) => s.members.push(i),
            None => spots.push(Spot { members: vec![i] }),
        }
    }
    spots
}

/// One method's wrong answers counted by spot.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MethodSpots {
    /// Wrong answers.
    pub wrong: usize,
    /// Spots with at least one wrong answer.
    pub spots: usize,
    /// Spots of two or more places wrong at every one of them.
    pub every_time: usize,
    /// Wrong answers at places within [`ON_OUTLINE_M`] of their room's
    /// outline.
    pub on_outline: usize,
}

/// Counts method `m`'s wrong answers by spot.
pub fn count(answers: &[PlaceAnswer], spots: &[Spot], m: usize) -> MethodSpots {
    let mut c = MethodSpots::default();
    for s in spots {
        let wrong = wrong_at(answers, &s.members, m);
        c.wrong += wrong;
        c.spots += usize::from(wrong > 0);
        c.every_time += usize::from(s.members.len() >= 2 && wrong == s.members.len());
    }
    c.on_outline = answers
        .iter()
        .filter(|a| a.answers[m] != a.truth && on_outline(a))
        .count();
    c
}

fn on_outline(a: &PlaceAnswer) -> bool {
    a.outline_m.is_some_and(|d| d <= ON_OUTLINE_M)
}

/// Method `m`'s wrong answers at these places.
fn wrong_at(answers: &[PlaceAnswer], members: &[usize], m: usize) -> usize {
    members
        .iter()
        .filter(|&&i| answers[i].answers[m] != answers[i].truth)
        .count()
}

/// Every spot as a mark to draw: the first place's position, the spot's
/// places and method `m`'s wrong answers there.
pub fn marks(answers: &[PlaceAnswer], spots: &[Spot], m: usize) -> Vec<SpotMark> {
    spots
        .iter()
        .map(|s| {
            let f = &answers[s.members[0]];
            SpotMark {
                x: f.x,
                y: f.y,
                places: s.members.len(),
                wrong: wrong_at(answers, &s.members, m),
            }
        })
        .collect()
}

/// What method `m` changes against method `base`: answers it gets right
/// where `base` is wrong (fixed) and wrong where `base` is right (broken),
/// each with the number of spots they sit at.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Changes {
    /// Answers right under `m`, wrong under `base`.
    pub fixed: usize,
    /// Spots with at least one fixed answer.
    pub fixed_spots: usize,
    /// Answers wrong under `m`, right under `base`.
    pub broken: usize,
    /// Spots with at least one broken answer.
    pub broken_spots: usize,
}

/// Counts what method `m` fixes and breaks against method `base`.
pub fn changes(answers: &[PlaceAnswer], spots: &[Spot], m: usize, base: usize) -> Changes {
    let mut c = Changes::default();
    for s in spots {
        let (mut f, mut b) = (0, 0);
        for &i in &s.members {
            let a = &answers[i];
            match (a.answers[m] == a.truth, a.answers[base] == a.truth) {
                (true, false) => f += 1,
                (false, true) => b += 1,
                _ => {}
            }
        }
        c.fixed += f;
        c.fixed_spots += usize::from(f > 0);
        c.broken += b;
        c.broken_spots += usize::from(b > 0);
    }
    c
}

/// The `n` spots with most wrong answers of method `m` (ties in spot
/// order), each as JSON: floor, room, the first place's position, wrong
/// answers of places, the true class and the most frequent wrong answer.
pub fn worst(
    answers: &[PlaceAnswer],
    spots: &[Spot],
    m: usize,
    n: usize,
    classes: &[&str],
) -> Vec<Value> {
    let mut ranked: Vec<(usize, &Spot)> = spots
        .iter()
        .map(|s| (wrong_at(answers, &s.members, m), s))
        .filter(|(w, _)| *w > 0)
        .collect();
    ranked.sort_by_key(|(w, _)| std::cmp::Reverse(*w));
    ranked
        .into_iter()
        .take(n)
        .map(|(wrong, s)| {
            let f = &answers[s.members[0]];
            let answer = most_frequent_wrong(answers, &s.members, m, classes);
            json!({"floor": f.floor, "room": f.room, "x": f.x, "y": f.y,
                   "wrong": wrong, "places": s.members.len(),
                   "truth": classes.get(f.truth), "answer": answer})
        })
        .collect()
}

/// The `n` rooms with most wrong answers of method `m`, each as JSON:
/// floor, room, wrong answers, places, the spots with a wrong answer, and
/// the true class and most frequent wrong answer. Places without a room
/// are left out.
pub fn worst_rooms(
    answers: &[PlaceAnswer],
    spots: &[Spot],
    m: usize,
    n: usize,
    classes: &[&str],
) -> Vec<Value> {
    // (floor, room) -> (its places, its spots with a wrong answer)
    let mut rooms: std::collections::BTreeMap<(u8, &str), (Vec<usize>, usize)> = Default::default();
    for s in spots {
        let f = &answers[s.members[0]];
        let Some(room) = f.room.as_deref() else {
            continue;
        };
        let t = rooms.entry((f.floor, room)).or_default();
        t.0.extend_from_slice(&s.members);
        t.1 += usize::from(wrong_at(answers, &s.members, m) > 0);
    }
    let mut ranked: Vec<_> = rooms
        .into_iter()
        .map(|(key, (members, spots_wrong))| {
            (wrong_at(answers, &members, m), key, members, spots_wrong)
        })
        .filter(|(wrong, ..)| *wrong > 0)
        .collect();
    ranked.sort_by_key(|(wrong, ..)| std::cmp::Reverse(*wrong));
    ranked
        .into_iter()
        .take(n)
        .map(|(wrong, (floor, room), members, spots_wrong)| {
            let truth = answers[members[0]].truth;
            let answer = most_frequent_wrong(answers, &members, m, classes);
            json!({"floor": floor, "room": room, "wrong": wrong, "places": members.len(),
                   "spots_wrong": spots_wrong, "truth": classes.get(truth), "answer": answer})
        })
        .collect()
}

/// The wrong answer method `m` gives most often at these places (the
/// lowest class index among ties), `None` where it is never wrong.
fn most_frequent_wrong<'c>(
    answers: &[PlaceAnswer],
    members: &[usize],
    m: usize,
    classes: &[&'c str],
) -> Option<&'c str> {
    let mut votes = vec![0usize; classes.len()];
    for &i in members {
        let a = answers[i].answers[m];
        if a != answers[i].truth && a < votes.len() {
            votes[a] += 1;
        }
    }
    (0..votes.len())
        .rev()
        .max_by_key(|&c| votes[c])
        .filter(|&c| votes[c] > 0)
        .map(|c| classes[c])
}

/// A setup's spot report, made once and both printed ([`print`]) and
/// written to the JSON: every method's [`MethodSpots`], what TopoNet fixes
/// and breaks against the local model, and TopoNet's ten worst spots and
/// rooms. `spots` is [`group`] of `answers`.
pub fn summary_json(answers: &[PlaceAnswer], spots: &[Spot], classes: &[&str]) -> Value {
    let mut doc = json!({"radius_m": SPOT_RADIUS_M, "places": answers.len(),
                         "spots": spots.len(), "on_outline_m": ON_OUTLINE_M,
                         "places_on_outline": answers.iter().filter(|a| on_outline(a)).count()});
    for (m, name) in METHODS.iter().enumerate() {
        let c = count(answers, spots, m);
        doc[*name] = json!({"wrong": c.wrong, "spots": c.spots, "every_time": c.every_time,
                            "wrong_on_outline": c.on_outline});
    }
    let c = changes(answers, spots, 2, 0);
    doc["toponet_against_local"] = json!({"fixed": c.fixed, "fixed_spots": c.fixed_spots,
                                          "broken": c.broken, "broken_spots": c.broken_spots});
    doc["toponet_worst"] = Value::Array(worst(answers, spots, 2, 10, classes));
    doc["toponet_worst_rooms"] = Value::Array(worst_rooms(answers, spots, 2, 10, classes));
    doc
}

/// Prints a [`summary_json`] report under the setup's confusion matrix,
/// with the five worst spots and rooms.
pub fn print(doc: &Value) {
    let n = |v: &Value| v.as_u64().unwrap_or(0);
    let places = n(&doc["places"]);
    println!(
        "Wrong place answers by spot ({places} place answers at {} spots; a spot: the places of one \
         room within {SPOT_RADIUS_M} m of its first place, over a floor's test sequences):",
        doc["spots"]
    );
    println!(
        "{:>12}  {:>13}  {:>8}  {:>20}  {:>16}",
        "method", "wrong answers", "at spots", "wrong at every place", "on the outline"
    );
    for (key, name) in METHODS.iter().zip(["local SPNs", "SPNs + MRF", "TopoNet"]) {
        let c = &doc[*key];
        println!(
            "{name:>12}  {:>13}  {:>8}  {:>20}  {:>16}",
            n(&c["wrong"]),
            n(&c["spots"]),
            n(&c["every_time"]),
            n(&c["wrong_on_outline"])
        );
    }
    let on = n(&doc["places_on_outline"]);
    println!(
        "on the outline: wrong answers at places within {ON_OUTLINE_M} m of their room's outline, \
         where the label changes; {on} of all {places} place answers ({:.1}%) are there",
        100.0 * on as f64 / places.max(1) as f64
    );
    let c = &doc["toponet_against_local"];
    println!(
        "TopoNet against local SPNs: right where they are wrong at {} answers ({} spots), \
         wrong where they are right at {} ({} spots)",
        c["fixed"], c["fixed_spots"], c["broken"], c["broken_spots"]
    );
    let text = |v: &Value, or: &'static str| v.as_str().map_or(or.to_string(), str::to_string);
    let worst = doc["toponet_worst"]
        .as_array()
        .map_or(&[][..], Vec::as_slice);
    if worst.is_empty() {
        return;
    }
    println!("TopoNet's spots with most wrong answers:");
    for s in worst.iter().take(5) {
        println!(
            "  {} at ({:.1}, {:.1}): {} of {} places, {} taken for {}",
            text(&s["room"], "(no room)"),
            s["x"].as_f64().unwrap_or(f64::NAN),
            s["y"].as_f64().unwrap_or(f64::NAN),
            s["wrong"],
            s["places"],
            text(&s["truth"], "?"),
            text(&s["answer"], "?"),
        );
    }
    println!("and rooms:");
    let rooms = doc["toponet_worst_rooms"]
        .as_array()
        .map_or(&[][..], Vec::as_slice);
    for r in rooms.iter().take(5) {
        let k = n(&r["spots_wrong"]);
        println!(
            "  {}: {} of {} places at {k} {}, {} taken for {}",
            text(&r["room"], "?"),
            r["wrong"],
            r["places"],
            if k == 1 { "spot" } else { "spots" },
            text(&r["truth"], "?"),
            text(&r["answer"], "?"),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(floor: u8, room: &str, x: f64, truth: usize, answers: [usize; 3]) -> PlaceAnswer {
        PlaceAnswer {
            floor,
            room: Some(room.to_string()),
            x,
            y: 0.0,
            outline_m: Some(1.0),
            truth,
            answers,
        }
    }

    #[test]
    fn places_group_by_floor_room_and_distance() {
        let a = vec![
            at(4, "4-DW-1", 0.0, 0, [0, 0, 0]),
            at(4, "4-DW-1", 0.3, 0, [1, 0, 1]),
            // Beyond the radius of the first place: a spot of its own.
            at(4, "4-DW-1", 0.5, 0, [0, 0, 0]),
            // Same position, other room or other floor: other spots.
            at(4, "4-CR-1", 0.1, 1, [1, 1, 1]),
            at(5, "4-DW-1", 0.1, 0, [1, 1, 1]),
        ];
        let s = group(&a);
        let members: Vec<Vec<usize>> = s.iter().map(|s| s.members.clone()).collect();
        assert_eq!(members, vec![vec![0, 1], vec![2], vec![3], vec![4]]);
    }

    #[test]
    fn counts_separate_answers_spots_and_spots_always_wrong() {
        let a = vec![
            at(4, "r", 0.0, 0, [1, 0, 1]),
            at(4, "r", 0.1, 0, [1, 0, 0]),
            at(4, "q", 5.0, 2, [2, 1, 1]),
            at(4, "q", 5.1, 2, [2, 1, 1]),
            at(4, "q", 5.2, 2, [2, 0, 1]),
            at(4, "p", 9.0, 1, [0, 0, 0]),
        ];
        let s = group(&a);
        assert_eq!(s.len(), 3);
        let local = count(&a, &s, 0);
        assert_eq!(
            local,
            MethodSpots {
                wrong: 3,
                spots: 2,
                every_time: 1,
                on_outline: 0
            }
        );
        let mrf = count(&a, &s, 1);
        assert_eq!(
            mrf,
            MethodSpots {
                wrong: 4,
                spots: 2,
                every_time: 1,
                on_outline: 0
            }
        );
        // TopoNet: wrong at all three places of q, at one of the two of r,
        // and at p's one place.
        assert_eq!(
            count(&a, &s, 2),
            MethodSpots {
                wrong: 5,
                spots: 3,
                every_time: 1,
                on_outline: 0
            }
        );
        // Places on their outline count where they are wrong.
        let mut b = a.clone();
        b[0].outline_m = Some(0.05);
        b[1].outline_m = Some(0.05);
        b[5].outline_m = None;
        assert_eq!(count(&b, &s, 0).on_outline, 2);
        assert_eq!(count(&b, &s, 2).on_outline, 1);
        let classes = ["A", "B", "C"];
        let w = worst(&a, &s, 1, 2, &classes);
        assert_eq!(w.len(), 2);
        assert_eq!(w[0]["room"], "q");
        assert_eq!(w[0]["wrong"], 3);
        assert_eq!(w[0]["truth"], "C");
        // Two places taken for B, one for A.
        assert_eq!(w[0]["answer"], "B");
        assert_eq!(w[1]["room"], "p");
        let r = worst_rooms(&a, &s, 1, 5, &classes);
        assert_eq!(r.len(), 2);
        assert_eq!(
            (&r[0]["room"], &r[0]["wrong"], &r[0]["places"]),
            (&json!("q"), &json!(3), &json!(3))
        );
        assert_eq!(r[0]["spots_wrong"], 1);
        let mk = marks(&a, &s, 0);
        let got: Vec<(usize, usize)> = mk.iter().map(|m| (m.places, m.wrong)).collect();
        assert_eq!(got, vec![(2, 2), (3, 0), (1, 1)]);
        // TopoNet against local: r's second place is fixed (its first is
        // wrong under both), q's three places are broken.
        assert_eq!(
            changes(&a, &s, 2, 0),
            Changes {
                fixed: 1,
                fixed_spots: 1,
                broken: 3,
                broken_spots: 1
            }
        );
    }

    #[test]
    fn summary_names_every_method() {
        let a = vec![at(4, "r", 0.0, 0, [1, 0, 1])];
        let j = summary_json(&a, &group(&a), &["A", "B"]);
        assert_eq!(j["spots"], 1);
        // A spot of one place wrong there is not wrong every time: one
        // answer says nothing about repetition.
        assert_eq!(j["local"]["every_time"], 0);
        assert_eq!(j["local"]["spots"], 1);
        for m in METHODS {
            assert!(j[m]["wrong"].is_u64(), "{m}");
        }
        assert_eq!(j["toponet_worst"][0]["answer"], "B");
    }
}
