//! The two room-class setups of the COLD-Stockholm experiments and the one
//! table mapping room codes to their classes.
//!
//! Class indices are the model's class order: index `c` of a likelihood
//! vector, an indicator or a confusion matrix is [`ClassSetup::name`]`(c)`.

use std::fmt;
use std::str::FromStr;

/// Names of the six classes, in model index order.
const SIX: [&str; 6] = ["DW", "CR", "OFFICE", "PT", "BA", "AT"];

/// Names of the ten classes, in model index order.
const TEN: [&str; 10] = ["DW", "CR", "OF", "LO", "LAB", "BA", "AT", "KT", "MR", "UT"];

/// Every room code of the data with its class index in the six- and the
/// ten-class setup (`None`: the code marks a node of unknown class there).
///
/// This is the single source of truth for code-to-class mapping.
const CODE_TABLE: [(&str, Option<usize>, Option<usize>); 22] = [
    ("DW", Some(0), Some(0)),
    ("CR", Some(1), Some(1)),
    ("1PO", Some(2), Some(2)),
    ("2PO", Some(2), Some(2)),
    ("PRO", Some(2), Some(2)),
    ("MPO", Some(2), Some(3)),
    ("LO", None, Some(3)),
    ("PT", Some(3), Some(9)),
    ("BA", Some(4), Some(5)),
    ("AT", Some(5), Some(6)),
    ("KT", None, Some(7)),
    ("MR", None, Some(8)),
    ("LMR", None, Some(8)),
    ("CF", None, Some(8)),
    ("RL", None, Some(4)),
    ("LR", None, Some(4)),
    ("LAB", None, Some(4)),
    ("WS", None, Some(9)),
    ("UT", None, Some(9)),
    ("EV", None, None),
    ("ST", None, None),
    ("UN", None, None),
];

/// A class setup: which room classes the model distinguishes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum ClassSetup {
    /// DW, CR, OFFICE, PT, BA, AT (the TopoNets six-class experiments).
    Six,
    /// DW, CR, OF, LO, LAB, BA, AT, KT, MR, UT.
    Ten,
}

/// A class count that names no setup.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no class setup has {0} classes (expected 6 or 10)")]
pub struct UnknownClassCount(pub usize);

/// A string that names no setup.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown class setup {0:?} (expected \"six\", \"ten\", \"6\" or \"10\")")]
pub struct UnknownClassSetup(pub String);

impl ClassSetup {
    /// Both setups, six first.
    pub const ALL: [ClassSetup; 2] = [ClassSetup::Six, ClassSetup::Ten];

    /// The class names in model index order.
    pub fn classes(&self) -> &'static [&'static str] {
        match self {
            ClassSetup::Six => &SIX,
            ClassSetup::Ten => &TEN,
        }
    }

    /// How many classes the setup has (6 or 10).
    pub fn num_classes(&self) -> usize {
        self.classes().len()
    }

    /// The class index of a room code such as `"1PO"`; `None` for a code
    /// that maps to no class of this setup (a node of unknown class) and
    /// for codes the data does not define.
    pub fn class_of_code(&self, code: &str) -> Option<usize> {
        let (_, six, ten) = CODE_TABLE.iter().find(|(c, _, _)| *c == code)?;
        match self {
            ClassSetup::Six => *six,
            ClassSetup::Ten => *ten,
        }
    }

    /// The setup with `n` classes.
    pub fn from_count(n: usize) -> Result<Self, UnknownClassCount> {
        match n {
            6 => Ok(ClassSetup::Six),
            10 => Ok(ClassSetup::Ten),
            _ => Err(UnknownClassCount(n)),
        }
    }

    /// The name of class `idx`, `None` past the last class.
    pub fn name(&self, idx: usize) -> Option<&'static str> {
        self.classes().get(idx).copied()
    }

    /// The class index of a class name (`"OFFICE"` in six, `"OF"` in ten).
    pub fn index_of_name(&self, name: &str) -> Option<usize> {
        self.classes().iter().position(|c| *c == name)
    }

    /// The setup whose classes group this one's: six under ten, none
    /// under six.
    pub fn coarser(&self) -> Option<ClassSetup> {
        match self {
            ClassSetup::Ten => Some(ClassSetup::Six),
            ClassSetup::Six => None,
        }
    }

    /// The class of `coarse` that holds class `class` of this setup: the
    /// one class that every room code of `class` with a class in `coarse`
    /// maps to. `None` where no code of `class` has a class there (ten's
    /// LAB, KT and MR in six), where its codes fall into two classes
    /// there, and for a class index past the last. Ten into six: DW, CR,
    /// OF -> OFFICE, LO -> OFFICE (its MPO; LO is unknown in six), BA, AT,
    /// UT -> PT (its PT; WS and UT are unknown in six).
    pub fn coarse_class(&self, class: usize, coarse: ClassSetup) -> Option<usize> {
        if class >= self.num_classes() {
            return None;
        }
        let mut found = None;
        for (code, _, _) in CODE_TABLE.iter() {
            if self.class_of_code(code) != Some(class) {
                continue;
            }
            match (found, coarse.class_of_code(code)) {
                (_, None) => {}
                (None, Some(k)) => found = Some(k),
                (Some(f), Some(k)) if f == k => {}
                (Some(_), Some(_)) => return None,
            }
        }
        found
    }
}

/// Every room code the data defines, in table order.
pub fn room_codes() -> impl Iterator<Item = &'static str> {
    CODE_TABLE.iter().map(|(c, _, _)| *c)
}

/// Whether `code` is one of the room codes the data defines.
pub fn is_room_code(code: &str) -> bool {
    CODE_TABLE.iter().any(|(c, _, _)| *c == code)
}

impl fmt::Display for ClassSetup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ClassSetup::Six => f.write_str("six"),
            ClassSetup::Ten => f.write_str("ten"),
        }
    }
}

impl FromStr for ClassSetup {
    type Err = UnknownClassSetup;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "six" | "6" => Ok(ClassSetup::Six),
            "ten" | "10" => Ok(ClassSetup::Ten),
            _ => Err(UnknownClassSetup(s.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_orders_are_the_model_order() {
        assert_eq!(
            ClassSetup::Six.classes(),
            ["DW", "CR", "OFFICE", "PT", "BA", "AT"]
        );
        assert_eq!(
            ClassSetup::Ten.classes(),
            ["DW", "CR", "OF", "LO", "LAB", "BA", "AT", "KT", "MR", "UT"]
        );
        assert_eq!(ClassSetup::Six.num_classes(), 6);
        assert_eq!(ClassSetup::Ten.num_classes(), 10);
    }

    #[test]
    fn ten_classes_fall_into_six_by_their_codes() {
        let ten = ClassSetup::Ten;
        let six = ClassSetup::Six;
        let groups: Vec<Option<&str>> = (0..10)
            .map(|c| ten.coarse_class(c, six).and_then(|k| six.name(k)))
            .collect();
        assert_eq!(
            groups,
            [
                Some("DW"),
                Some("CR"),
                Some("OFFICE"),
                Some("OFFICE"),
                None,
                Some("BA"),
                Some("AT"),
                None,
                None,
                Some("PT"),
            ]
        );
        // Every setup is its own coarsening, and a class past the last has none.
        for s in ClassSetup::ALL {
            for c in 0..s.num_classes() {
                assert_eq!(s.coarse_class(c, s), Some(c));
            }
            assert_eq!(s.coarse_class(s.num_classes(), six), None);
        }
        assert_eq!(ten.coarser(), Some(six));
        assert_eq!(six.coarser(), None);
        // Six into ten: OFFICE's codes fall into OF and LO, so it has none.
        assert_eq!(six.coarse_class(2, ten), None);
        assert_eq!(six.name(3).and(six.coarse_class(3, ten)), Some(9));
    }

    #[test]
    fn codes_map_as_the_data_readme_says() {
        let six = ClassSetup::Six;
        let ten = ClassSetup::Ten;
        for code in ["1PO", "2PO", "MPO", "PRO"] {
            assert_eq!(six.name(six.class_of_code(code).unwrap()), Some("OFFICE"));
        }
        for code in ["EV", "UN", "KT", "MR", "LMR", "RL", "LR", "WS"] {
            assert_eq!(six.class_of_code(code), None, "{code}");
        }
        let expect_ten = [
            ("1PO", "OF"),
            ("2PO", "OF"),
            ("PRO", "OF"),
            ("MPO", "LO"),
            ("LO", "LO"),
            ("RL", "LAB"),
            ("LR", "LAB"),
            ("LAB", "LAB"),
            ("MR", "MR"),
            ("LMR", "MR"),
            ("CF", "MR"),
            ("WS", "UT"),
            ("PT", "UT"),
            ("UT", "UT"),
            ("KT", "KT"),
            ("DW", "DW"),
            ("CR", "CR"),
            ("BA", "BA"),
            ("AT", "AT"),
        ];
        for (code, class) in expect_ten {
            assert_eq!(ten.name(ten.class_of_code(code).unwrap()), Some(class));
        }
        for code in ["EV", "UN", "ST", "XYZ", ""] {
            assert_eq!(ten.class_of_code(code), None);
        }
    }

    #[test]
    fn every_class_has_a_code() {
        for setup in ClassSetup::ALL {
            for c in 0..setup.num_classes() {
                assert!(room_codes().any(|code| setup.class_of_code(code) == Some(c)));
            }
        }
    }

    #[test]
    fn setups_parse_and_count() {
        assert_eq!(ClassSetup::from_count(6), Ok(ClassSetup::Six));
        assert_eq!(ClassSetup::from_count(10), Ok(ClassSetup::Ten));
        assert!(ClassSetup::from_count(7).is_err());
        assert_eq!("Ten".parse::<ClassSetup>(), Ok(ClassSetup::Ten));
        assert_eq!("6".parse::<ClassSetup>(), Ok(ClassSetup::Six));
        assert!("five".parse::<ClassSetup>().is_err());
        assert_eq!(ClassSetup::Six.name(6), None);
        assert_eq!(ClassSetup::Ten.index_of_name("UT"), Some(9));
    }
}
