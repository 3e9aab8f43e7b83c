//! `toponet`: the command line of TopoNet. Thin: parses arguments and calls
//! the libraries; every figure it prints comes from `toponet-model`.

mod bench_cmd;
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
mod values;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// The `toponet` command line.
#[derive(Parser, Debug)]
#[command(
    name = "toponet",
    version,
    about,
    long_about = "TopoNet: semantic maps from a robot's laser, with sum-product networks.\n\n\
                  Data defaults to the vendored COLD-Stockholm copy; --data DIR points a \
                  command that reads data at any directory in the same format.",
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
    let cli = Cli::parse();
    match cli.command {
        Command::Place(PlaceCommand::Train(a)) => place_cmd::train(&a)?,
        Command::Place(PlaceCommand::Eval(a)) => place_cmd::eval(&a)?,
        Command::Demo(a) => demo_cmd::demo(&a)?,
        Command::Models(a) => demo_cmd::models(&a)?,
        Command::Get(a) => get_cmd::get(&a)?,
        Command::Put(a) => get_cmd::put(&a)?,
        Command::Eval(a) => eval_cmd::eval(&a)?,
        Command::Bench(a) => bench_cmd::bench(&a)?,
        Command::Load(a) => load_cmd::load(&a)?,
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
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
}
