//! Checks made before any work, so that a bad option fails in its first
//! second rather than after minutes of training: range checks for clap's
//! `value_parser` (clap's message names the option, these name the range),
//! comma lists without empty items ([`comma_items`], [`comma_list`]), and
//! output paths tried for writing ([`output_file`], [`output_dir`]).

use std::ffi::OsStr;
use std::fs::OpenOptions;
use std::io::ErrorKind;
use std::path::Path;
use std::str::FromStr;

use anyhow::{Context, bail};
use clap::builder::TypedValueParser;

/// A count of at least 1 (`--epochs`, `--batch-size`, `--max-places`, ...).
pub fn at_least_one(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("'{s}' is not a whole number of at least 1")),
    }
}

/// A finite number that `ok` accepts, else an error naming `range`.
fn number(s: &str, ok: impl Fn(f64) -> bool, range: &str) -> Result<f64, String> {
    let x: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("'{s}' is not a number (must be {range})"))?;
    if x.is_finite() && ok(x) {
        Ok(x)
    } else {
        Err(format!("{x} is not {range}"))
    }
}

/// A finite number >= 0 (`--em-prior`, radii, `--path-views`, ...).
pub fn non_negative(s: &str) -> Result<f64, String> {
    number(s, |x| x >= 0.0, "a finite number >= 0")
}

/// A finite number > 0 (`--learning-rate`, `--place-value-scale`).
pub fn positive(s: &str) -> Result<f64, String> {
    number(s, |x| x > 0.0, "a finite number > 0")
}

/// A share in [0, 1) (`--cell-dropout`, `--label-smoothing`).
pub fn share(s: &str) -> Result<f64, String> {
    number(s, |x| (0.0..1.0).contains(&x), "in [0, 1)")
}

/// The items of a comma-separated list. An empty or blank item (`4,,5`,
/// `4,`, `,4`, or nothing at all) is refused, saying what `expected`
/// items are; every list of the command line goes through here.
pub fn comma_items<'a>(s: &'a str, expected: &str) -> Result<Vec<&'a str>, String> {
    if s.trim().is_empty() {
        return Err(format!("empty; expected {expected}"));
    }
    let items: Vec<&str> = s.split(',').collect();
    if items.iter().any(|i| i.trim().is_empty()) {
        return Err(format!(
            "an item is empty (a comma at an end, or two in a row); expected {expected}"
        ));
    }
    Ok(items)
}

/// The first item of `items` that an earlier one equals (a floor or a
/// class setup given twice).
pub fn first_repeat<T: PartialEq>(items: &[T]) -> Option<&T> {
    items
        .iter()
        .enumerate()
        .find_map(|(i, x)| items[..i].contains(x).then_some(x))
}

/// A comma-separated list option, parsed whole by [`comma_list`]. An
/// alias rather than `Vec` itself: clap's derive splits a `Vec` field into
/// single values, and would hide the value an empty item is in.
pub type List<T> = Vec<T>;

/// The value parser of a [`List`] option: [`comma_items`], then `item` on
/// each item (with its own message). `what` names the items; the
/// option's default serves as the example.
pub fn comma_list<P: TypedValueParser>(item: P, what: &'static str) -> CommaList<P> {
    CommaList { item, what }
}

/// See [`comma_list`].
#[derive(Clone)]
pub struct CommaList<P> {
    item: P,
    what: &'static str,
}

impl<P> TypedValueParser for CommaList<P>
where
    P: TypedValueParser,
    P::Value: Clone + Send + Sync + 'static,
{
    type Value = List<P::Value>;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<Self::Value, clap::Error> {
        let example = arg
            .and_then(|a| a.get_default_values().first())
            .map(|d| format!(", e.g. {}", d.to_string_lossy()))
            .unwrap_or_default();
        let expected = format!("{} separated by commas{example}", self.what);
        // Through a closure parser, so that clap's message names the
        // option and the whole value.
        let items = move |s: &str| {
            comma_items(s, &expected).map(|v| v.into_iter().map(String::from).collect::<Vec<_>>())
        };
        items
            .parse_ref(cmd, arg, value)?
            .iter()
            .map(|i| self.item.parse_ref(cmd, arg, OsStr::new(i)))
            .collect()
    }
}

/// A Zenoh endpoint (`--listen`, `--connect`), checked before any work,
/// with a message that says what one looks like.
pub fn endpoint(flag: &str, s: &str) -> anyhow::Result<()> {
    match zenoh::config::EndPoint::from_str(s) {
        Ok(_) => Ok(()),
        Err(_) => bail!(
            "{flag} {s:?} is not a Zenoh endpoint: write <protocol>/<address>, e.g. \
             tcp/127.0.0.1:7447"
        ),
    }
}

/// A Zenoh endpoint to listen on: [`endpoint`], and a TCP address that can
/// be bound now (bound and let go), so that a port in use or an address
/// not of this host fails in the first second, not after the training.
pub fn listenable(flag: &str, s: &str) -> anyhow::Result<()> {
    endpoint(flag, s)?;
    let Some(address) = s.strip_prefix("tcp/") else {
        return Ok(());
    };
    let address = address.split(['?', '#']).next().unwrap_or(address);
    match std::net::TcpListener::bind(address) {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == ErrorKind::AddrInUse => bail!(
            "{flag} {s}: the address is in use (is another demo running?); pass another \
             --listen, e.g. tcp/127.0.0.1:7448"
        ),
        Err(e) => bail!("{flag} {s}: cannot listen there: {e}"),
    }
}

/// Fails now, naming `flag`, where `path` could not be written as a file
/// later: makes its parent directories (as writing it would), refuses a
/// directory, and opens it for writing without changing it. An existing
/// file is opened to append and left as it was; a new one is created and
/// removed again, so nothing is left behind.
pub fn output_file(flag: &str, path: &Path) -> anyhow::Result<()> {
    let what = || format!("{flag} {}", path.display());
    if path.is_dir() {
        bail!("{}: is a directory, not a file", what());
    }
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Some(file) = d.ancestors().find(|p| p.is_file()) {
            bail!("{}: {} is a file, not a directory", what(), file.display());
        }
        std::fs::create_dir_all(d)
            .with_context(|| format!("{}: creating {}", what(), d.display()))?;
    }
    try_write(path).with_context(|| format!("{}: cannot be written", what()))
}

/// Fails now, naming `flag`, where files could not be written in `dir`
/// later: makes it (as writing into it would), refuses a file, and creates
/// and removes a file in it.
pub fn output_dir(flag: &str, dir: &Path) -> anyhow::Result<()> {
    writable_dir(dir).with_context(|| format!("{flag} {}", dir.display()))
}

/// [`output_dir`] without the flag: the error says what failed.
pub fn writable_dir(dir: &Path) -> anyhow::Result<()> {
    if dir.exists() && !dir.is_dir() {
        bail!("not a directory");
    }
    if let Some(file) = dir.ancestors().find(|p| p.is_file()) {
        bail!("{} is a file, not a directory", file.display());
    }
    std::fs::create_dir_all(dir).context("cannot be created")?;
    let probe = dir.join(format!(".toponet-write-test-{}", std::process::id()));
    try_write(&probe).context("cannot be written in")
}

/// Opens `path` for writing and leaves it as it was: an existing file is
/// opened to append (and not written), a new one created and removed.
fn try_write(path: &Path) -> std::io::Result<()> {
    match OpenOptions::new().append(true).open(path) {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == ErrorKind::NotFound => {
            OpenOptions::new().write(true).create_new(true).open(path)?;
            std::fs::remove_file(path)
        }
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A fresh, empty directory of this test.
    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("toponet-check-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn counts_must_be_at_least_one() {
        assert_eq!(at_least_one("1"), Ok(1));
        assert_eq!(at_least_one("12"), Ok(12));
        assert_eq!(at_least_one("0"), Err("must be at least 1".into()));
        for bad in ["-1", "1.5", "x", ""] {
            let e = at_least_one(bad).unwrap_err();
            assert!(e.contains("at least 1"), "{bad}: {e}");
        }
    }

    #[test]
    fn numbers_outside_their_range_are_refused_naming_it() {
        assert_eq!(non_negative("0"), Ok(0.0));
        assert_eq!(non_negative("0.01"), Ok(0.01));
        assert_eq!(positive("0.05"), Ok(0.05));
        assert_eq!(share("0"), Ok(0.0));
        assert_eq!(share("0.3"), Ok(0.3));
        for (parse, bad, range) in [
            (
                non_negative as fn(&str) -> Result<f64, String>,
                "-1",
                ">= 0",
            ),
            (non_negative, "inf", ">= 0"),
            (non_negative, "nan", ">= 0"),
            (non_negative, "x", ">= 0"),
            (positive, "0", "> 0"),
            (positive, "-0.1", "> 0"),
            (positive, "inf", "> 0"),
            (share, "1", "[0, 1)"),
            (share, "1.5", "[0, 1)"),
            (share, "-0.1", "[0, 1)"),
            (share, "nan", "[0, 1)"),
        ] {
            let e = parse(bad).unwrap_err();
            assert!(e.contains(range), "{bad}: {e}");
        }
    }

    #[test]
    fn an_output_file_is_tried_and_left_as_it_was() {
        let d = temp_dir("file");
        // A new path: accepted, its directories made, the file not left behind.
        let new = d.join("sub/dir/x.json");
        output_file("--json", &new).unwrap();
        assert!(new.parent().unwrap().is_dir());
        assert!(!new.exists());
        // An existing file: accepted, unchanged.
        let old = d.join("old.json");
        std::fs::write(&old, "kept").unwrap();
        output_file("--json", &old).unwrap();
        assert_eq!(std::fs::read_to_string(&old).unwrap(), "kept");
        // A directory is refused, by name.
        let e = format!("{:#}", output_file("--json", &d).unwrap_err());
        assert!(
            e.starts_with("--json ") && e.contains("is a directory"),
            "{e}"
        );
        // Under a file: its directory cannot be made, and the file is named.
        let e = format!("{:#}", output_file("-o", &old.join("x.tplc")).unwrap_err());
        let named = format!("{} is a file, not a directory", old.display());
        assert!(e.starts_with("-o ") && e.ends_with(&named), "{e}");
        // Where nothing can be created (procfs).
        let e = format!(
            "{:#}",
            output_file("--json", Path::new("/proc/nope.json")).unwrap_err()
        );
        assert!(e.contains("/proc/nope.json: cannot be written"), "{e}");
        assert!(!Path::new("/proc/nope.json").exists());
        let left: Vec<_> = std::fs::read_dir(&d).unwrap().collect();
        assert_eq!(left.len(), 2, "{left:?}"); // sub/ and old.json
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn an_output_directory_is_made_and_tried() {
        let d = temp_dir("dir");
        let out = d.join("out/eval");
        output_dir("--out", &out).unwrap();
        assert!(out.is_dir());
        assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0);
        let file = d.join("f");
        std::fs::write(&file, "").unwrap();
        let e = format!("{:#}", output_dir("--out", &file).unwrap_err());
        assert!(e.contains("--out ") && e.contains("not a directory"), "{e}");
        let e = format!("{:#}", output_dir("--out", &file.join("sub")).unwrap_err());
        let named = format!("{} is a file, not a directory", file.display());
        assert!(e.ends_with(&named), "{e}");
        let e = format!(
            "{:#}",
            output_dir("--out", Path::new("/proc/c")).unwrap_err()
        );
        assert!(
            e.contains("/proc/c") && e.contains("cannot be created"),
            "{e}"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }
}
