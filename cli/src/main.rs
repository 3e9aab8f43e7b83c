//! `toponet`: the command line of TopoNet. Thin: parses arguments and calls
//! the libraries; every figure it prints comes from `toponet-model`.

mod bench_cmd;
mod check;
mod demo_cmd;
mod eval_cmd;
mod get_cmd;
mod grid_cache;
mod load_cmd;
mod place_cmd;
mod places;
mod recorded;
mod render;
mod render_map;
mod spots;
mod status_cmd;
mod values;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// The `toponet` command line.
#[derive(Parser, Debug)]
#[command(
    name = "toponet",
    version,
    // Bare `toponet` and `-h` print `about` alone, `--help` prints
    // `long_about`: both open with the package description.
    about,
    long_about = concat!(
        env!("CARGO_PKG_DESCRIPTION"),
        "\n\nData defaults to the vendored COLD-Stockholm copy; --data DIR points a \
         command that reads data at any directory in the same format."
    ),
    propagate_version = true
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Every service in one process on a loopback Zenoh session, a held-out
    /// COLD-Stockholm sequence replayed as a robot, the online semantic map scored.
    Demo(demo_cmd::DemoArgs),
    /// Read the semantic map (or any key expression) from a running system.
    Get(get_cmd::GetArgs),
    /// Publish a payload on a key expression, as any Zenoh client could.
    Put(get_cmd::PutArgs),
    /// Which of a robot's services answer, how long they have been up, and
    /// which of their counters tell of trouble (lost, refused, failed).
    ///
    /// Asks `semantic/<robot>/health/**`, `semantic/<robot>/graph` and
    /// `semantic/<robot>/novelty`. Exit status 0 when the four core services
    /// (scan-integrator, topo-mapper, place-worker, aggregator) and a
    /// template worker of each --templates family (without it, of any one
    /// family) answer, 2 when some are missing (they are named), 1 when
    /// nothing answers. Counters add up from each service's start.
    Status(status_cmd::StatusArgs),
    /// Train (or load from the cache) the demo's models and print their files
    /// as shell variables, for services started as separate processes.
    Models(demo_cmd::ModelsArgs),
    /// The local place model: one place's polar grid to room-class likelihoods.
    #[command(subcommand)]
    Place(PlaceCommand),
    /// Leave-one-floor-out evaluation of TopoNet against local SPNs and SPNs + MRF.
    ///
    /// For each split and class setup: trains the place model, the TopoNet
    /// and the MRF on the training floors (or reads them from the cache),
    /// chooses the test-time knobs on held-out training floors, and tests on
    /// the remaining floor. Prints Table A (places) and Table B
    /// (placeholders) beside the paper's figures, under Table A a bound that
    /// needs the true rooms (what classifying each room as one would give),
    /// then TopoNet's confusion, the wrong answers of each method counted by
    /// spot of the building (the eight sequences of a floor come back to the
    /// same spots) and the novelty AUC. --json writes every
    /// figure, --nodes every test map's answers node by node, --out the
    /// pictures.
    Eval(eval_cmd::EvalArgs),
    /// Full-map inference time and memory on real test maps.
    Bench(bench_cmd::BenchArgs),
    /// Many robots at once in one process (own services each, shared
    /// template workers), replaying in real time: unanswered nodes,
    /// latency, CPU.
    Load(load_cmd::LoadArgs),
}

#[derive(Subcommand, Debug)]
enum PlaceCommand {
    /// Train a place model on some floors and write it to a file.
    Train(place_cmd::PlaceTrainArgs),
    /// Leave-one-floor-out evaluation of the place model, beside the paper's figures.
    Eval(place_cmd::PlaceEvalArgs),
}

fn run() -> anyhow::Result<ExitCode> {
    // Before any thread starts (most commands train or evaluate SPNs).
    toponet_runtime::heap::keep_freed_memory();
    run_command(Cli::parse().command)
}

fn run_command(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Place(PlaceCommand::Train(a)) => place_cmd::train(&a)?,
        Command::Place(PlaceCommand::Eval(a)) => place_cmd::eval(&a)?,
        Command::Demo(a) => demo_cmd::demo(&a)?,
        Command::Models(a) => demo_cmd::models(&a)?,
        Command::Get(a) => get_cmd::get(&a)?,
        Command::Put(a) => get_cmd::put(&a)?,
        Command::Status(a) => {
            let code = status_cmd::status(&a)?;
            if code != 0 {
                return Ok(ExitCode::from(code as u8));
            }
        }
        Command::Eval(a) => eval_cmd::eval(&a)?,
        Command::Bench(a) => bench_cmd::bench(&a)?,
        Command::Load(a) => load_cmd::load(&a)?,
    }
    Ok(ExitCode::SUCCESS)
}

/// Output piped into a reader that stops early (`toponet eval | head`):
/// `println!` panics on the closed pipe, since Rust ignores SIGPIPE. That
/// is no error of the command, so the process ends quietly, with the
/// status a shell gives a command SIGPIPE ends (128 + 13), as other Unix
/// tools do. Every other panic reports as before. (A panic hook rather than
/// restoring SIGPIPE's default action, which would need `unsafe`.)
fn quiet_on_closed_pipe() {
    let report = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if is_closed_pipe(message) {
            std::process::exit(141);
        }
        report(info)
    }));
}

/// Whether a panic message is the standard library's on a write to a
/// closed stdout or stderr (EPIPE, 32 on Linux and the BSDs).
fn is_closed_pipe(message: &str) -> bool {
    (message.starts_with("failed printing to stdout")
        || message.starts_with("failed printing to stderr"))
        && message.ends_with("(os error 32)")
}

fn main() -> ExitCode {
    quiet_on_closed_pipe();
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// List defaults are shown as they are typed (comma-separated, so the
    /// help's default can be copied) and parse to the constants the code
    /// uses where no command line is parsed (`CalibrationArgs::with_folds`).
    #[test]
    fn list_defaults_read_as_typed_and_equal_the_constants() {
        let Ok(Cli {
            command: Command::Eval(e),
        }) = parse("eval")
        else {
            panic!("eval parses");
        };
        let fixed = eval_cmd::CalibrationArgs::with_folds(e.calibration.calibration_folds);
        assert_eq!(e.calibration.scale_grid, fixed.scale_grid);
        assert_eq!(e.calibration.temperature_grid, fixed.temperature_grid);
        assert_eq!(e.calibration.pooling_grid, fixed.pooling_grid);
        assert_eq!(e.calibration.rounds_grid, fixed.rounds_grid);
        assert_eq!(e.splits, place_cmd::PAPER_SPLITS);
        assert_eq!(e.classes, [6, 10]);
        let Ok(Cli {
            command: Command::Place(PlaceCommand::Eval(p)),
        }) = parse("place eval")
        else {
            panic!("place eval parses");
        };
        assert_eq!((p.splits, p.classes), (e.splits, e.classes));
        let Ok(Cli {
            command: Command::Bench(b),
        }) = parse("bench")
        else {
            panic!("bench parses");
        };
        assert_eq!(b.near, [155, 105]);
        use clap::CommandFactory;
        let help = Cli::command()
            .find_subcommand_mut("eval")
            .unwrap()
            .render_long_help()
            .to_string();
        for shown in [
            "[default: 456-7,457-6,467-5,567-4]",
            "[default: 6,10]",
            "[default: linear,log-linear]",
            "[default: 1,2,4,8,16]",
        ] {
            assert!(help.contains(shown), "{shown} not in the help");
        }
    }

    /// The standard library's message on a closed pipe is recognised, and
    /// nothing else is (another write error, another panic).
    #[test]
    fn only_a_closed_pipe_ends_quietly() {
        let closed = std::io::Error::from_raw_os_error(32);
        assert!(is_closed_pipe(&format!(
            "failed printing to stdout: {closed}"
        )));
        assert!(is_closed_pipe(&format!(
            "failed printing to stderr: {closed}"
        )));
        let full = std::io::Error::from_raw_os_error(28);
        assert!(!is_closed_pipe(&format!(
            "failed printing to stdout: {full}"
        )));
        assert!(!is_closed_pipe(&format!("index out of bounds: {closed}")));
    }

    fn parse(args: &str) -> Result<Cli, clap::Error> {
        Cli::try_parse_from(std::iter::once("toponet").chain(args.split_whitespace()))
    }

    /// Every range check, in every command that has the option: the bad
    /// value is refused at parse time by a message naming the option and
    /// its range, with `=` or a space before a negative value; a good value
    /// passes.
    #[test]
    fn bad_numbers_are_refused_at_parse_time_naming_option_and_range() {
        let train = [
            "place train -o m.tplc",
            "place eval",
            "eval",
            "bench",
            "models",
            "demo",
            "load",
        ];
        let toponet = ["eval", "bench", "models", "demo", "load"];
        let cases: [(&[&str], &str, &str, &str, &str); 17] = [
            (&train, "--epochs", "0", "at least 1", "12"),
            (&train, "--batch-size", "0", "at least 1", "32"),
            (&train, "--members", "0", "at least 1", "1"),
            (&train, "--learning-rate", "-1", "> 0", "0.05"),
            (&train, "--learning-rate", "0", "> 0", "1e-3"),
            (&train, "--cell-dropout", "1.5", "[0, 1)", "0"),
            (&train, "--label-smoothing", "1", "[0, 1)", "0.1"),
            (&train, "--nearby-radius", "-1", ">= 0", "0"),
            (&train, "--path-views", "-0.5", ">= 0", "0"),
            // Not `place train`, which has no view ring.
            (&train[1..], "--place-view-radius", "-1", "0..=2", "0.2"),
            (&toponet, "--em-prior", "-1", ">= 0", "0"),
            (&toponet, "--train-decompositions", "0", "at least 1", "10"),
            (&toponet, "--star-mixtures", "0", "at least 1", "8"),
            (&toponet, "--em-iterations", "0", "at least 1", "40"),
            (&toponet, "--decompositions", "0", "at least 1", "80"),
            (&toponet, "--place-value-scale", "0", "> 0", "0.2"),
            (&toponet, "--decomposition-temperature", "-1", ">= 0", "0"),
        ];
        for (commands, flag, bad, range, good) in cases {
            for cmd in commands {
                for args in [format!("{cmd} {flag} {bad}"), format!("{cmd} {flag}={bad}")] {
                    let e = parse(&args)
                        .err()
                        .unwrap_or_else(|| panic!("{args}: accepted"));
                    let msg = e.to_string();
                    assert!(
                        msg.contains(&format!("'{flag} <")) && msg.contains(range),
                        "{args}: {msg}"
                    );
                }
                let args = format!("{cmd} {flag} {good}");
                assert!(parse(&args).is_ok(), "{args}: {:?}", parse(&args).err());
            }
        }
        for (args, range) in [
            ("bench --repeats 0", "at least 1"),
            ("eval --scale-grid 0.1,-1", "> 0"),
            ("eval --temperature-grid=-1", ">= 0"),
            ("eval --rounds-grid 0", "1.."),
            ("demo --max-places 0", "at least 1"),
        ] {
            let msg = parse(args).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(msg.contains(range), "{args}: {msg}");
        }
        assert!(parse("bench --repeats 1").is_ok());
    }

    /// `eval --json` where nothing can be written fails before any work:
    /// no model appears in the (empty) cache. The data directory does not
    /// exist, so were the path not checked first the run would still stop
    /// at once, on another error.
    #[test]
    fn an_unwritable_json_fails_before_any_work() {
        let dir = std::env::temp_dir().join(format!("toponet-early-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cache = dir.join("cache");
        std::fs::create_dir_all(&cache).unwrap();
        let args = format!(
            "eval --json /proc/nope.json --cache {} --out {} --data {}",
            cache.display(),
            dir.join("out").display(),
            dir.join("no-data").display()
        );
        let e = run_command(parse(&args).unwrap().command).unwrap_err();
        assert!(
            format!("{e:#}").starts_with("--json /proc/nope.json: cannot be written"),
            "{e:#}"
        );
        assert_eq!(std::fs::read_dir(&cache).unwrap().count(), 0);
        assert!(!dir.join("out").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// An unwritable cache fails at once, naming the directory.
    #[test]
    fn an_unwritable_cache_fails_before_any_work() {
        let file = std::env::temp_dir().join(format!("toponet-cache-file-{}", std::process::id()));
        std::fs::write(&file, "").unwrap();
        for cmd in [
            "models",
            "place eval",
            "eval --calibration-folds 0",
            "bench",
        ] {
            let args = format!("{cmd} --cache {} --data /nonexistent", file.display());
            let e = format!(
                "{:#}",
                run_command(parse(&args).unwrap().command).unwrap_err()
            );
            assert!(
                e.starts_with(&format!(
                    "cache directory {} (--cache): not a directory",
                    file.display()
                )) && e.contains("pass --cache DIR"),
                "{cmd}: {e}"
            );
        }
        std::fs::remove_file(&file).unwrap();
    }

    /// What `main` prints: every cause once, though the errors print
    /// their causes in their own messages.
    #[test]
    fn a_cause_its_error_already_prints_is_not_repeated() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let cold = toponet_mapping::cold::ColdError::Io {
            path: "d/floors".into(),
            error: io,
        };
        let e = anyhow::Error::new(cold).context("opening the dataset at d");
        assert_eq!(
            format!("{e:#}"),
            "opening the dataset at d: d/floors: no such file"
        );
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(format!("{plain:#}"), "outer: inner");
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let m = toponet_model::error::ModelError::from(toponet_spn::Error::from(io));
        assert_eq!(format!("{:#}", anyhow::Error::new(m)), "spn: i/o: gone");
    }

    /// Every comma list of every command refuses an empty item (`a,,b`,
    /// `a,`, `,a`, nothing) at parse time; the message names the option,
    /// the whole value and what it should hold. The same list without the
    /// empty item passes.
    #[test]
    fn an_empty_list_item_is_refused_naming_the_value() {
        let toponet = ["eval", "bench", "models", "demo", "load"];
        let cases: [(&[&str], &str, &str, &str); 11] = [
            (&["place train -o m.tplc"], "--floors", "4", "5"),
            (&["place eval", "eval"], "--classes", "6", "10"),
            (&["place eval", "eval"], "--splits", "456-7", "457-6"),
            (&toponet, "--templates", "star4", "pair"),
            (&["eval"], "--scale-grid", "0.1", "0.2"),
            (&["eval"], "--temperature-grid", "0", "1"),
            (&["eval"], "--pooling-grid", "linear", "log-linear"),
            (&["eval"], "--rounds-grid", "1", "2"),
            (&["bench"], "--near", "155", "105"),
            // Blank items count as empty.
            (&["eval"], "--classes", " ", "6"),
            (&["place train -o m.tplc"], "--floors", " ", "4"),
        ];
        for (commands, flag, a, b) in cases {
            for cmd in commands {
                let mut args: Vec<String> = cmd.split_whitespace().map(String::from).collect();
                args.insert(0, "toponet".into());
                for bad in [
                    format!("{a},,{b}"),
                    format!("{a},"),
                    format!(",{a}"),
                    String::new(),
                ] {
                    let argv = args.iter().cloned().chain([format!("{flag}={bad}")]);
                    let msg = match Cli::try_parse_from(argv) {
                        Ok(_) => panic!("{cmd} {flag}={bad:?}: accepted"),
                        Err(e) => e.to_string(),
                    };
                    assert!(
                        msg.contains(&format!("'{flag} <"))
                            && msg.contains(&format!("'{bad}'"))
                            && msg.contains("empty")
                            && msg.contains("expected"),
                        "{cmd} {flag}={bad:?}: {msg}"
                    );
                }
                if a.trim().is_empty() {
                    continue;
                }
                let good = args.iter().cloned().chain([format!("{flag}={a},{b}")]);
                let parsed = Cli::try_parse_from(good);
                assert!(parsed.is_ok(), "{cmd} {flag}={a},{b}: {:?}", parsed.err());
            }
        }
    }

    /// A subcommand (`"place train"`) of `toponet`, or `toponet` itself ("").
    fn subcommand(path: &str) -> clap::Command {
        use clap::CommandFactory;
        let mut cmd = Cli::command();
        for name in path.split_whitespace() {
            cmd = cmd.find_subcommand(name).expect("a subcommand").clone();
        }
        cmd
    }

    /// Whether a command's `--help` lists the option `--{long}`.
    fn lists(cmd: &str, long: &str) -> bool {
        let mut c = subcommand(cmd);
        let listed = c
            .get_arguments()
            .any(|a| a.get_long() == Some(long) && !a.is_hide_set());
        let line = format!("--{long} <");
        assert_eq!(listed, c.render_long_help().to_string().contains(&line));
        listed
    }

    /// `place train` never reads the view ring (a place value's grids at
    /// test time): it neither lists nor accepts its options; the commands
    /// that compute place values do both.
    #[test]
    fn place_train_offers_no_option_it_ignores() {
        for long in ["place-views", "place-view-radius"] {
            let flag = format!("--{long}");
            assert!(!lists("place train", long), "place train lists {flag}");
            let e = parse(&format!("place train -o m.tplc {flag} 1"))
                .err()
                .unwrap_or_else(|| panic!("place train accepts {flag}"));
            assert_eq!(e.kind(), clap::error::ErrorKind::UnknownArgument, "{e}");
            for cmd in ["place eval", "eval", "bench", "models", "demo", "load"] {
                assert!(lists(cmd, long), "{cmd} does not list {flag}");
                let args = format!("{cmd} {flag} 1");
                assert!(parse(&args).is_ok(), "{args}: {:?}", parse(&args).err());
            }
        }
    }

    /// Bare `toponet` (the short help) opens with the description that
    /// `toponet --help` opens with.
    #[test]
    fn bare_toponet_describes_itself_as_its_help_does() {
        use clap::CommandFactory;
        let bare = parse("").unwrap_err();
        assert_eq!(
            bare.kind(),
            clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
        );
        let first = |s: &str| s.split("\n\n").next().unwrap_or_default().to_string();
        let long = first(&subcommand("").render_long_help().to_string());
        assert_eq!(first(&bare.to_string()), long);
        assert_eq!(first(&Cli::command().render_help().to_string()), long);
    }
}
