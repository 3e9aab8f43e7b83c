//! Sub-map templates (GraphSPN): small graphs with a canonical slot order,
//! and parts, the template-shaped pieces of a decomposed map.
//!
//! Slot orders:
//! - singleton: `[A]`;
//! - pair (an edge): `[A, B]`;
//! - three (a path `A - P - B`): `[A, P, B]`, the middle node in slot 1;
//! - four and five (paths of four and five nodes): the nodes in path order,
//!   slot 0 at one end, consecutive slots adjacent;
//! - star with `k` leaves (3 or 4): `[centre, leaf_1, ..., leaf_k]`.
//!
//! Codes (written into model files) are fixed per template and never
//! reused: singleton 0, pair 1, three 2, star3 3, star4 4, four 5, five 6.

use crate::graph::Adjacency;

/// A sub-map template.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum Template {
    /// One node.
    Singleton,
    /// Two adjacent nodes.
    Pair,
    /// A path of three nodes, the middle one in slot 1.
    Three,
    /// A path of four nodes in path order (slot 0 at one end).
    Four,
    /// A centre (slot 0) adjacent to three leaves.
    Star3,
    /// A path of five nodes in path order (slot 0 at one end).
    Five,
    /// A centre (slot 0) adjacent to four leaves.
    Star4,
}

impl Template {
    /// Every template, smallest first, and of two templates of one size the
    /// path first. Reversed, this is the order of matching (see
    /// [`Template::matching_order`]).
    pub const ALL: [Template; 7] = [
        Template::Singleton,
        Template::Pair,
        Template::Three,
        Template::Four,
        Template::Star3,
        Template::Five,
        Template::Star4,
    ];

    /// The paper's set (singleton, pair, three), largest first.
    pub const PAPER: [Template; 3] = [Template::Three, Template::Pair, Template::Singleton];

    /// The distinct templates of `templates` in the order a greedy
    /// decomposition matches them: largest first, and of two templates of
    /// one size the star first. A star needs a node with enough free
    /// neighbours, which the paths (they fit almost anywhere) would otherwise
    /// use up. The order does not depend on the order of `templates`.
    pub fn matching_order(templates: &[Template]) -> Vec<Template> {
        Template::ALL
            .into_iter()
            .rev()
            .filter(|t| templates.contains(t))
            .collect()
    }

    /// Number of slots (nodes).
    pub fn size(self) -> usize {
        match self {
            Template::Singleton => 1,
            Template::Pair => 2,
            Template::Three => 3,
            Template::Four | Template::Star3 => 4,
            Template::Five | Template::Star4 => 5,
        }
    }

    /// The template's edges as slot pairs.
    pub fn edges(self) -> &'static [(usize, usize)] {
        match self {
            Template::Singleton => &[],
            Template::Pair => &[(0, 1)],
            Template::Three => &[(0, 1), (1, 2)],
            Template::Four => &[(0, 1), (1, 2), (2, 3)],
            Template::Five => &[(0, 1), (1, 2), (2, 3), (3, 4)],
            Template::Star3 => &[(0, 1), (0, 2), (0, 3)],
            Template::Star4 => &[(0, 1), (0, 2), (0, 3), (0, 4)],
        }
    }

    /// A short lowercase name, fit for a key expression or a file name.
    pub fn name(self) -> &'static str {
        match self {
            Template::Singleton => "singleton",
            Template::Pair => "pair",
            Template::Three => "three",
            Template::Four => "four",
            Template::Five => "five",
            Template::Star3 => "star3",
            Template::Star4 => "star4",
        }
    }

    /// The template named `name` (see [`Template::name`]).
    pub fn from_name(name: &str) -> Option<Template> {
        Template::ALL.into_iter().find(|t| t.name() == name)
    }

    /// A stable small code (for file formats and hashes): the codes are
    /// `0..ALL.len()`, one per template, and a template keeps its code for
    /// good (saved models name their templates by it).
    pub fn code(self) -> u8 {
        match self {
            Template::Singleton => 0,
            Template::Pair => 1,
            Template::Three => 2,
            Template::Star3 => 3,
            Template::Star4 => 4,
            Template::Four => 5,
            Template::Five => 6,
        }
    }

    /// The template with code `c` (see [`Template::code`]).
    pub fn from_code(c: u8) -> Option<Template> {
        Template::ALL.into_iter().find(|t| t.code() == c)
    }

    /// The slot permutation used to add each training part "in reversed
    /// order": `reversed[s]` is the slot whose node goes into slot `s`. For
    /// paths it is the reversal (an automorphism of the template); for stars
    /// the centre stays and the leaves are reversed.
    pub fn reversed_slots(self) -> &'static [usize] {
        match self {
            Template::Singleton => &[0],
            Template::Pair => &[1, 0],
            Template::Three => &[2, 1, 0],
            Template::Four => &[3, 2, 1, 0],
            Template::Five => &[4, 3, 2, 1, 0],
            Template::Star3 => &[0, 3, 2, 1],
            Template::Star4 => &[0, 4, 3, 2, 1],
        }
    }
}

impl std::fmt::Display for Template {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A template-shaped piece of a graph: `nodes[slot]` is the graph node in
/// that slot of the template.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Part {
    /// The template the part is an instance of.
    pub template: Template,
    /// Graph node per slot, `template.size()` of them.
    pub nodes: Vec<usize>,
}

impl Part {
    /// Whether the part is an instance of its template in `g`: right size,
    /// distinct in-range nodes, and every template edge an edge of `g`.
    pub fn fits(&self, g: &impl Adjacency) -> bool {
        if self.nodes.len() != self.template.size() || self.nodes.iter().any(|&n| n >= g.len()) {
            return false;
        }
        for (i, a) in self.nodes.iter().enumerate() {
            if self.nodes[i + 1..].contains(a) {
                return false;
            }
        }
        self.template
            .edges()
            .iter()
            .all(|&(s, t)| g.has_edge(self.nodes[s], self.nodes[t]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_codes_round_trip() {
        for t in Template::ALL {
            assert_eq!(Template::from_name(t.name()), Some(t));
            assert_eq!(Template::from_code(t.code()), Some(t));
            assert_eq!(t.reversed_slots().len(), t.size());
            // Reversal maps template edges onto template edges.
            let r = t.reversed_slots();
            for &(a, b) in t.edges() {
                let (x, y) = (r[a], r[b]);
                assert!(t.edges().contains(&(x, y)) || t.edges().contains(&(y, x)));
            }
        }
    }

    #[test]
    fn codes_are_stable_and_index_the_template_counts() {
        // Saved models name templates by these codes.
        let known = [
            (Template::Singleton, 0),
            (Template::Pair, 1),
            (Template::Three, 2),
            (Template::Star3, 3),
            (Template::Star4, 4),
            (Template::Four, 5),
            (Template::Five, 6),
        ];
        for (t, c) in known {
            assert_eq!(t.code(), c, "{t}");
        }
        // Distinct and 0..ALL.len(), so `template_counts` can index by code.
        let mut codes: Vec<usize> = Template::ALL.iter().map(|t| t.code() as usize).collect();
        codes.sort_unstable();
        assert_eq!(codes, (0..Template::ALL.len()).collect::<Vec<_>>());
    }

    #[test]
    fn templates_are_matched_largest_first_and_stars_before_paths() {
        assert!(Template::ALL.windows(2).all(|w| w[0].size() <= w[1].size()));
        use Template::*;
        let all = [Pair, Four, Star3, Pair, Five, Singleton, Star4, Three, Five];
        assert_eq!(
            Template::matching_order(&all),
            vec![Star4, Five, Star3, Four, Three, Pair, Singleton]
        );
        // The caller's order does not matter, repeats go.
        assert_eq!(
            Template::matching_order(&[Four, Star3, Four]),
            vec![Star3, Four]
        );
        assert_eq!(
            Template::matching_order(&Template::PAPER),
            Template::PAPER.to_vec()
        );
    }

    #[test]
    fn long_paths_are_paths_in_slot_order() {
        for t in [Template::Four, Template::Five] {
            let n = t.size();
            let consecutive: Vec<(usize, usize)> = (1..n).map(|s| (s - 1, s)).collect();
            assert_eq!(t.edges(), &consecutive[..], "{t}");
            let reversal: Vec<usize> = (0..n).rev().collect();
            assert_eq!(t.reversed_slots(), &reversal[..], "{t}");
        }
    }

    #[test]
    fn a_path_fits_only_where_its_edges_exist() {
        let g: Vec<Vec<usize>> = vec![vec![1], vec![0, 2], vec![1]];
        let ok = Part {
            template: Template::Three,
            nodes: vec![0, 1, 2],
        };
        let bad = Part {
            template: Template::Three,
            nodes: vec![1, 0, 2],
        };
        assert!(ok.fits(&g));
        assert!(!bad.fits(&g));
        let dup = Part {
            template: Template::Pair,
            nodes: vec![1, 1],
        };
        assert!(!dup.fits(&g));
    }
}
