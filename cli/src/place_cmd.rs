//! `toponet place train` and `toponet place eval`: the local place model on
//! COLD-format data, leave one floor out.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::builder::TypedValueParser;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use sha2::{Digest, Sha256};
use toponet_mapping::polar::{NUM_RINGS, PolarGrid};
use toponet_mapping::{ClassSetup, Dataset, ViewRing};
use toponet_model::metrics::{Confusion, MeanStd, accuracy};
use toponet_model::{PlaceModel, PlaceModelConfig, TrainConfig, UnknownCells};
use toponet_spn::generate::Dense;
use toponet_spn::learn::AdamConfig;

use crate::check;
use crate::places::{self, Protocol, SequencePlaces, Split, Views};
use crate::render::{self, Canvas};
use crate::values::Keyed;

/// The splits of the paper: train on three floors, test on the fourth.
pub const PAPER_SPLITS: [&str; 4] = ["456-7", "457-6", "467-5", "567-4"];

/// The paper's "Local SPNs" place-classification accuracy (DESIGN.md section 6).
pub fn paper_local(classes: usize) -> Option<f64> {
    match classes {
        6 => Some(0.9596),
        10 => Some(0.7906),
        _ => None,
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum UnknownArg {
    /// Unknown cells are marginalised (binary cells).
    Marginalise,
    /// Unknown is a third cell value.
    ThirdValue,
}

/// Where the data is.
#[derive(Args, Clone, Debug)]
pub struct DataArgs {
    /// A directory in the COLD format (floors/, topomaps/); default: $TOPONET_DATA, else the vendored COLD-Stockholm copy (data/cold-stockholm) of the checkout the current directory is in, else of the source tree this binary was built from.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
}

impl DataArgs {
    pub fn open(&self) -> anyhow::Result<Dataset> {
        match &self.data {
            Some(d) => {
                Dataset::open(d).with_context(|| format!("opening the dataset at {}", d.display()))
            }
            None => {
                let d = toponet_mapping::cold::default_data_dir();
                let from_env = std::env::var_os("TOPONET_DATA").is_some_and(|v| !v.is_empty());
                Dataset::open(&d).with_context(|| {
                    if from_env {
                        format!(
                            "opening the dataset at {}, which TOPONET_DATA names (unset it for \
                             the vendored copy, or pass --data DIR)",
                            d.display()
                        )
                    } else {
                        format!(
                            "opening the default dataset at {} (pass --data DIR or set TOPONET_DATA)",
                            d.display()
                        )
                    }
                })
            }
        }
    }
}

/// How the place model is shaped and trained.
#[derive(Args, Clone, Debug)]
pub struct PlaceModelArgs {
    /// Passes over the training places. With every other default (6 / 10
    /// classes): 12 gives 94.72% / 73.77%, 16 gives 93.87% / 73.44%.
    #[arg(long, default_value_t = 12, value_parser = check::at_least_one, allow_negative_numbers = true)]
    pub epochs: usize,
    /// Adam step size. Measured (--place-views 0) over the four splits with 6 classes: 0.02
    /// with --batch-size 32 gave 91.17% against 92.87% for the defaults. With every
    /// other default (6 / 10 classes, against 94.72% / 73.77%): 0.03 gives 94.32% /
    /// 72.49%, 0.08 95.40% / 73.84% (seed 3: 93.38% / 73.04% against 93.48% / 71.36%;
    /// TopoNet's places in `toponet eval` 95.93% / 77.26% against 97.42% / 78.93%),
    /// 0.12 94.25% / 73.73%.
    #[arg(long, default_value_t = 0.05, value_parser = check::positive, allow_negative_numbers = true)]
    pub learning_rate: f64,
    /// Places per Adam step. With every other default (6 / 10 classes): 64
    /// gives 94.72% / 73.77%, 32 gives 93.61% / 73.99%.
    #[arg(long, default_value_t = 64, value_parser = check::at_least_one, allow_negative_numbers = true)]
    pub batch_size: usize,
    /// How unknown cells enter the model (and how cells hidden by
    /// --cell-dropout enter).
    /// Measured over the four splits (6 / 10 classes, other options
    /// default): marginalise 94.72% / 73.77%, third-value 92.85% / 68.63%.
    #[arg(long, value_enum, default_value_t = UnknownArg::Marginalise)]
    pub unknown: UnknownArg,
    /// Also train on every grid rotated by 90, 180 and 270 degrees.
    #[arg(long)]
    pub augment_rotations: bool,
    /// Share of cells hidden at random in each training sample (occlusion
    /// augmentation). With every other default (6 / 10 classes): 0.3 gives
    /// 94.72% / 73.77%, 0.15 gives 93.97% / 73.66%.
    #[arg(long, default_value_t = 0.3, value_parser = check::share, allow_negative_numbers = true)]
    pub cell_dropout: f64,
    /// Label smoothing of the training cross-entropy: this share of each
    /// target goes evenly to all classes (0: plain cross-entropy).
    /// Measured (--place-views 0, 4 view outputs) with 6 classes on split 456-7: 0.1 gave 90.00% against
    /// 95.64% without.
    #[arg(long, default_value_t = 0.0, value_name = "EPS", value_parser = check::share,
          allow_negative_numbers = true)]
    pub label_smoothing: f64,
    /// Rounds of generative EM per class before the discriminative epochs.
    /// Measured over the four splits (6 / 10 classes, other options
    /// default, --coarse-weight 0): 0 gives 94.72% / 72.59%, 5 gives
    /// 94.08% / 72.27%.
    #[arg(long, default_value_t = 0)]
    pub generative: usize,
    /// Sums at the root of each 45-degree view's sub-SPN: the channels the
    /// top sub-SPN mixes over the eight views. Measured (--place-views 0,
    /// --coarse-weight 0) over the four splits (6 / 10 classes): 4 gives 92.66% / 69.91%, 14 (the default,
    /// as in the original DGSM code) 92.87% / 70.55%.
    #[arg(long, default_value_t = PlaceModelConfig::default().view_outputs as u16, value_name = "N",
          value_parser = clap::value_parser!(u16).range(1..=64), allow_negative_numbers = true)]
    pub view_outputs: u16,
    /// Sums per internal region of each view's sub-SPN. Measured (--place-views 0) over the
    /// four splits with 6 classes and 4 view outputs: 4 gives 92.66%, 8
    /// gives 91.89% for 1.5 times the training time.
    #[arg(long, default_value_t = PlaceModelConfig::default().view.mixtures as u16, value_name = "M",
          value_parser = clap::value_parser!(u16).range(1..=64), allow_negative_numbers = true)]
    pub view_mixtures: u16,
    /// Seed of structure, initial weights and mini-batch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Ensemble members, each trained on its own (seeds SEED, SEED+1, ...);
    /// the place values are the mean of their log-likelihoods. Measured (--place-views 0)
    /// over the four splits with 6 classes and 4 view outputs: 1 gives 89.67%,
    /// 3 gives 92.66%, 4 gives 92.98%, within the seed noise (5 members of
    /// 8 epochs: 91.40%). With every other default (6 / 10 classes): 3
    /// gives 94.72% / 73.77%, 5 gives 94.72% / 73.86%.
    #[arg(long, default_value_t = 3, value_name = "K", value_parser = check::at_least_one,
          allow_negative_numbers = true)]
    pub members: usize,
    /// Extra training views per place: grids seen from random free points
    /// near it in the same room; each epoch trains on one view per place
    /// (0: only the place's own grid). Measured (--place-views 0) over the four splits with
    /// 6 classes, one member and 4 view outputs: 0 gives 88.33%, 2 gives
    /// 88.32%, 4 gives 89.67%. With every other default (6 / 10 classes):
    /// 4 gives 94.72% / 73.77%, 8 gives 93.87% / 73.59%.
    #[arg(long, default_value_t = 4, value_name = "N")]
    pub nearby: usize,
    /// Radius of the disc the nearby views are drawn from, metres (0:
    /// --nearby copies of the place's own grid).
    /// With every other default (6 / 10 classes): 0.4 gives 94.72% /
    /// 73.77%, 0.6 gives 92.65% / 72.15% (0.2, measured before the coarse
    /// expert: 92.65% / 70.69% against 94.72% / 72.59%).
    #[arg(long, default_value_t = 0.4, value_name = "M", value_parser = check::non_negative,
          allow_negative_numbers = true)]
    pub nearby_radius: f64,
    /// Also train on a grid every this many metres along each training
    /// sequence's simulated trajectory (clearance-aware shortest paths
    /// between its places in timestamp order), labelled by the room outline
    /// containing the pose; 0: none. Measured (--place-views 0, --coarse-weight 0) over the four splits with
    /// 1 m (about 3,500 extra views per split, 1.7 times the training time):
    /// 92.62% against 92.87% (6 classes), 71.97% against 70.55% (10
    /// classes), both within the seed noise. With every other default, 0.5
    /// m (about 6,800 extra views per split; 23 min for `place eval`):
    /// 94.11% / 72.91% against 94.72% / 73.77% without.
    #[arg(long, default_value_t = 0.0, value_name = "M", value_parser = check::non_negative,
          allow_negative_numbers = true)]
    pub path_views: f64,
    /// Weight of a 10-class model's coarse expert: the 6-class model
    /// trained on the same places (cached like any), whose posterior of
    /// the six-class group of each class is added to the place values,
    /// so the coarse decisions (doorway, corridor, office, printer area)
    /// come from the model trained for them (0: none; 6-class models have
    /// none). Measured over the four splits (10 classes): 0 gives 72.59%,
    /// 0.5 73.43%, 1 (the default: an equal product of experts, not tuned
    /// on the test floors) 73.77%, 2 73.91%, 4 74.12%, 8 74.32%.
    #[arg(long, default_value_t = 1.0, value_name = "W", value_parser = parse_coarse_weight,
          allow_negative_numbers = true)]
    pub coarse_weight: f64,
}

/// The view ring of every place: which grids its place value is the mean
/// over. The place model is never trained on them, so `place train` has
/// no such options and cached models serve any ring.
#[derive(Args, Clone, Copy, Debug)]
pub struct ViewRingArgs {
    /// Points around each place of the training and test maps that its
    /// grid is also raytraced from, evenly spaced on a circle of
    /// --place-view-radius and kept where the place sees them through free
    /// space; the place value is the mean over these grids and its own (0:
    /// its own grid alone). The place model is not trained on them:
    /// cached models serve any value.
    /// Measured over the four splits (6 / 10 classes, --coarse-weight 0):
    /// 0 gives 92.87% / 70.55%, 8 at 0.2 m 94.72% / 72.59%.
    #[arg(long, default_value_t = ViewRing::DEFAULT.count as u16, value_name = "N",
          value_parser = clap::value_parser!(u16).range(0..=ViewRing::MAX_COUNT as i64),
          allow_negative_numbers = true)]
    pub place_views: u16,
    /// Radius (m) of the circle of --place-views. Measured (8 views, 6 /
    /// 10 classes, --coarse-weight 0): 0.1 m 93.85% / 71.53%, 0.15 m 94.39% / 72.71%, 0.2 m
    /// 94.72% / 72.59%, 0.3 m 94.44% / 72.46%, 0.4 m 94.29% / 72.10%,
    /// 0.8 m 87.09% / 67.71% (the views leave the room).
    #[arg(long, default_value_t = ViewRing::DEFAULT.radius, value_name = "M",
          value_parser = parse_view_radius, allow_negative_numbers = true)]
    pub place_view_radius: f64,
}

impl ViewRingArgs {
    /// The ring these options describe.
    pub fn ring(&self) -> ViewRing {
        ViewRing {
            count: usize::from(self.place_views),
            radius: self.place_view_radius,
        }
    }
}

fn parse_coarse_weight(s: &str) -> Result<f64, String> {
    let w: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if !(w.is_finite() && w >= 0.0) {
        return Err(format!("{w} is not a weight (0 or more)"));
    }
    Ok(w)
}

fn parse_view_radius(s: &str) -> Result<f64, String> {
    let r: f64 = s.parse().map_err(|e| format!("{e}"))?;
    ViewRing {
        radius: r,
        ..ViewRing::DEFAULT
    }
    .validate()?;
    Ok(r)
}

impl PlaceModelArgs {
    /// Which grids the places are seen from: the extra training views of
    /// these options, and `ring` around every place.
    pub fn views(&self, ring: ViewRing) -> Views {
        let mut n = Views::NONE;
        n.ring = ring;
        if self.nearby > 0 {
            n.count = self.nearby;
            n.radius = self.nearby_radius;
        }
        if self.path_views > 0.0 {
            n.path_spacing = self.path_views;
        }
        n
    }

    pub fn configs(&self) -> (PlaceModelConfig, TrainConfig) {
        let unknown = match self.unknown {
            UnknownArg::Marginalise => UnknownCells::Marginalise,
            UnknownArg::ThirdValue => UnknownCells::ThirdValue,
        };
        let defaults = PlaceModelConfig::default();
        let model = PlaceModelConfig {
            unknown,
            seed: self.seed,
            members: self.members,
            view: Dense {
                mixtures: usize::from(self.view_mixtures),
                ..defaults.view
            },
            view_outputs: usize::from(self.view_outputs),
            ..defaults
        };
        let train = TrainConfig {
            adam: AdamConfig {
                learning_rate: self.learning_rate,
                epochs: self.epochs,
                batch_size: self.batch_size,
                seed: self.seed,
                ..AdamConfig::default()
            },
            augment_rotations: self.augment_rotations,
            generative_iterations: self.generative,
            cell_dropout: self.cell_dropout,
            label_smoothing: self.label_smoothing,
            ..TrainConfig::default()
        };
        (model, train)
    }
}

/// Where trained models are cached.
#[derive(Args, Clone, Debug)]
pub struct CacheArgs {
    /// Cache directory for trained models, the floors' polar grids and the
    /// models' place values (default: $TOPONET_CACHE or ~/.cache/toponet).
    #[arg(long, value_name = "DIR")]
    pub cache: Option<PathBuf>,
    /// Train the models, raytrace the polar grids and compute the place
    /// values again even where the cache has them. What is made is still
    /// written to the cache (replacing what was there).
    #[arg(long)]
    pub no_cache: bool,
}

impl CacheArgs {
    pub fn dir(&self) -> PathBuf {
        self.dir_and_origin().0
    }

    /// The cache directory, and where it comes from (for messages).
    fn dir_and_origin(&self) -> (PathBuf, &'static str) {
        if let Some(d) = &self.cache {
            return (d.clone(), "--cache");
        }
        if let Ok(d) = std::env::var("TOPONET_CACHE") {
            return (PathBuf::from(d), "$TOPONET_CACHE");
        }
        let home = std::env::var("HOME").unwrap_or_else(|_| ".".into());
        (
            PathBuf::from(home).join(".cache").join("toponet"),
            "the default",
        )
    }

    /// Fails now where the cache directory cannot be made or written in:
    /// every command that reads it also writes what it computes there, so
    /// it would fail later, after the work. `--no-cache` writes there too.
    pub fn check(&self) -> anyhow::Result<()> {
        let (dir, origin) = self.dir_and_origin();
        check::writable_dir(&dir).map_err(|e| {
            anyhow::anyhow!(
                "cache directory {} ({origin}): {e:#}; pass --cache DIR for one that can be written",
                dir.display()
            )
        })
    }
}

#[derive(Args, Debug)]
#[command(mut_arg("no_cache", |a| a.help(
    "Raytrace the polar grids and train the coarse expert again even where the cache has \
     them (the model itself is always trained, and goes to --output). What is made is \
     still written to the cache"
)))]
pub struct PlaceTrainArgs {
    #[command(flatten)]
    pub data: DataArgs,
    #[command(flatten)]
    pub model: PlaceModelArgs,
    /// Class setup: 6 or 10 classes.
    #[arg(long, default_value_t = 6)]
    pub classes: usize,
    /// Floors to train on, e.g. 456 or 4,5,6.
    #[arg(long, default_value = "456", value_parser = parse_floors)]
    pub floors: check::List<u8>,
    /// Where to write the trained model.
    #[arg(long, short, value_name = "PATH")]
    pub output: PathBuf,
    // Where the floors' polar grids and the coarse expert are cached (the
    // model itself goes to --output, is always trained and never cached).
    #[command(flatten)]
    pub cache: CacheArgs,
}

#[derive(Args, Debug)]
pub struct PlaceEvalArgs {
    #[command(flatten)]
    pub data: DataArgs,
    #[command(flatten)]
    pub model: PlaceModelArgs,
    #[command(flatten)]
    pub ring: ViewRingArgs,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Class setups to evaluate (comma-separated).
    #[arg(long, default_value = "6,10", value_parser = classes_list())]
    pub classes: check::List<usize>,
    /// Leave-one-floor-out splits TRAIN-TEST (comma-separated).
    #[arg(long, default_value = "456-7,457-6,467-5,567-4", value_parser = splits_list())]
    pub splits: check::List<String>,
    /// Also write every figure as JSON (accuracies as fractions).
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Classify with the training floors' class frequencies raised to this
    /// power as the prior: 0 (default) is a uniform prior, the argmax of
    /// the place values; 1 adds the training prior; -1 divides it out.
    /// Measured over the four splits with 4 view outputs and one grid per
    /// place (6 / 10 classes): 0 gives 92.66% / 69.91%, -0.5 gives 92.62% / 69.80%, -1 gives
    /// 92.48% / 69.62%.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub prior_weight: f64,
    /// Directory for pictures (example grids, confusion matrices).
    #[arg(long, value_name = "DIR", default_value = "out/place")]
    pub out: PathBuf,
}

/// `--classes` of the leave-one-floor-out commands.
pub fn classes_list() -> check::CommaList<impl TypedValueParser<Value = usize>> {
    check::comma_list(str::parse::<usize>, "class setups (6 or 10)")
}

/// `--splits` of the leave-one-floor-out commands (each checked by
/// [`places::parse_split`] when the protocol is loaded).
pub fn splits_list() -> check::CommaList<impl TypedValueParser<Value = String>> {
    check::comma_list(clap::builder::StringValueParser::new(), "splits TRAIN-TEST")
}

/// `--floors`: [`places::floor_digits`], each floor once.
fn parse_floors(s: &str) -> Result<Vec<u8>, String> {
    let f = places::floor_digits(s)?;
    if let Some(d) = check::first_repeat(&f) {
        return Err(format!("floor {d} is given twice"));
    }
    Ok(f)
}

/// Training places of the given floors: the views of each (its own grid
/// first, then any nearby views) and its class index.
pub fn training_set<'a>(
    all: &'a BTreeMap<String, SequencePlaces>,
    floors: &[u8],
    setup: ClassSetup,
) -> (Vec<&'a [PolarGrid]>, Vec<usize>) {
    let mut views = Vec::new();
    let mut labels = Vec::new();
    for sp in all.values().filter(|s| floors.contains(&s.floor)) {
        for (i, (g, l)) in sp.grids.iter().zip(sp.labels(setup)).enumerate() {
            if let Some(l) = l {
                views.push(match sp.views.get(i) {
                    Some(v) if !v.is_empty() => v.as_slice(),
                    _ => std::slice::from_ref(g),
                });
                labels.push(l);
            }
        }
        for (g, code) in &sp.path_views {
            if let Some(l) = setup.class_of_code(code) {
                views.push(std::slice::from_ref(g));
                labels.push(l);
            }
        }
    }
    (views, labels)
}

/// A key naming a trained model by everything that determines it.
pub fn cache_key(
    kind: &str,
    setup: ClassSetup,
    settings: &str,
    views: &[&[PolarGrid]],
    labels: &[usize],
) -> String {
    let mut h = Sha256::new();
    h.update(kind.as_bytes());
    h.update([setup.num_classes() as u8]);
    h.update(settings.as_bytes());
    for (v, l) in views.iter().zip(labels) {
        // A single view hashes as before, so caches of models trained
        // without nearby views stay valid.
        for g in v.iter() {
            h.update(g.to_u8_vec());
        }
        if v.len() > 1 {
            h.update((v.len() as u32).to_le_bytes());
        }
        h.update((*l as u32).to_le_bytes());
    }
    key_of(h)
}

/// A cache key: the first 80 bits of a SHA-256 digest, in hex (every
/// cache file is named by one).
pub fn key_of(h: Sha256) -> String {
    h.finalize()
        .iter()
        .take(10)
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn progress_bar(total: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>24} [{bar:30}] {pos}/{len} steps {elapsed_precise} eta {eta} {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Trains a place model with a progress bar.
pub fn train_place_model(
    setup: ClassSetup,
    args: &PlaceModelArgs,
    views: &[&[PolarGrid]],
    labels: &[usize],
    what: &str,
) -> anyhow::Result<PlaceModel> {
    let (mcfg, tcfg) = args.configs();
    let mut model = PlaceModel::new(setup, mcfg)?;
    let rot = if tcfg.augment_rotations { 4 } else { 1 };
    let steps = ((views.len() * rot).div_ceil(tcfg.adam.batch_size.max(1)) * tcfg.adam.epochs
        + tcfg.generative_iterations * setup.num_classes())
        * mcfg.members.max(1);
    let pb = progress_bar(steps, what);
    model.train_views(views, labels, &tcfg, &mut |p| {
        pb.set_position(p.step as u64);
        pb.set_message(format!(
            "epoch {} log P(y|x) {:.3}",
            p.epoch + 1,
            p.mean_log_posterior
        ));
    })?;
    pb.finish_and_clear();
    Ok(model)
}

/// Loads the cached model for this training set, or trains and caches it.
/// A model from the cache, or trained and written to it.
pub struct Cached<T> {
    pub model: T,
    /// Whether it was read from the cache (else trained now).
    pub hit: bool,
    /// Its file in the cache.
    pub path: PathBuf,
}

pub fn cached_place_model(
    setup: ClassSetup,
    args: &PlaceModelArgs,
    cache: &CacheArgs,
    views: &[&[PolarGrid]],
    labels: &[usize],
    what: &str,
) -> anyhow::Result<Cached<PlaceModel>> {
    let (mcfg, tcfg) = args.configs();
    // Settings added after the key was first defined enter it only when
    // they are not their neutral value, so models trained before they
    // existed stay valid.
    let TrainConfig {
        label_smoothing, ..
    } = tcfg;
    let untouched = TrainConfig {
        label_smoothing: 0.0,
        ..tcfg
    };
    let mut settings = format!("{mcfg:?}{untouched:?}");
    if label_smoothing != 0.0 {
        settings.push_str(&format!("label_smoothing={label_smoothing}"));
    }
    // Third-value models trained before cell dropout hid cells as the third
    // value (it marginalised them) are other models.
    if mcfg.unknown == UnknownCells::ThirdValue && tcfg.cell_dropout > 0.0 {
        settings.push_str("hidden=third-value");
    }
    let key = cache_key("place-v1", setup, &settings, views, labels);
    let dir = cache.dir();
    let path = dir.join(format!("place-{key}.tplc"));
    if !cache.no_cache && path.exists() {
        match PlaceModel::load(&path) {
            Ok(m) if m.setup() == setup => {
                return Ok(Cached {
                    model: m,
                    hit: true,
                    path,
                });
            }
            Ok(_) => eprintln!(
                "warning: cached model {} has another class setup; retraining",
                path.display()
            ),
            Err(e) => eprintln!(
                "warning: cached model {} unreadable ({e}); retraining",
                path.display()
            ),
        }
    }
    let model = train_place_model(setup, args, views, labels, what)?;
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("creating cache directory {}", dir.display()))?;
    model
        .save(&path)
        .with_context(|| format!("caching the model at {}", path.display()))?;
    Ok(Cached {
        model,
        hit: false,
        path,
    })
}

/// The coarse expert of a model of `setup` trained on `floors`: the
/// model of the coarser setup trained on the same floors (from the cache,
/// or trained and cached now). `None` where the setup has no coarser one,
/// `--coarse-weight` is 0, or the floors have no place of a coarse class.
fn coarse_expert(
    setup: ClassSetup,
    all: &BTreeMap<String, SequencePlaces>,
    floors: &[u8],
    args: &PlaceModelArgs,
    cache: &CacheArgs,
    what: &str,
) -> anyhow::Result<Option<Cached<PlaceModel>>> {
    let Some(coarse) = setup.coarser().filter(|_| args.coarse_weight > 0.0) else {
        return Ok(None);
    };
    let (views, labels) = training_set(all, floors, coarse);
    if views.is_empty() {
        eprintln!("{what}: no {coarse}-class places to train a coarse expert on; none used");
        return Ok(None);
    }
    let what = format!("{what} (coarse)");
    let c = cached_place_model(coarse, args, cache, &views, &labels, &what)?;
    if c.hit {
        eprintln!("{what}: using the cached model");
    }
    Ok(Some(c))
}

/// `model`, trained for its setup on the labelled places of `floors`,
/// with its coarse expert ([`PlaceModel::with_coarse`]) at
/// `--coarse-weight`, where it has one.
pub fn attach_coarse_expert(
    model: PlaceModel,
    all: &BTreeMap<String, SequencePlaces>,
    floors: &[u8],
    args: &PlaceModelArgs,
    cache: &CacheArgs,
    what: &str,
) -> anyhow::Result<PlaceModel> {
    Ok(
        match coarse_expert(model.setup(), all, floors, args, cache, what)? {
            Some(c) => model.with_coarse(c.model, args.coarse_weight)?,
            None => model,
        },
    )
}

/// [`attach_coarse_expert`] for a cached model, keeping the cache files
/// of the model and of its expert, by which their place values are
/// cached ([`Keyed::values`]).
pub fn with_coarse_expert(
    place: Cached<PlaceModel>,
    all: &BTreeMap<String, SequencePlaces>,
    floors: &[u8],
    args: &PlaceModelArgs,
    cache: &CacheArgs,
    what: &str,
) -> anyhow::Result<Keyed> {
    let (model, coarse, hit) =
        match coarse_expert(place.model.setup(), all, floors, args, cache, what)? {
            Some(c) => (
                place.model.with_coarse(c.model, args.coarse_weight)?,
                Some(c.path),
                place.hit && c.hit,
            ),
            None => (place.model, None, place.hit),
        };
    Ok(Keyed {
        model,
        own: place.path,
        coarse,
        hit,
    })
}

pub fn train(a: &PlaceTrainArgs) -> anyhow::Result<()> {
    let setup = ClassSetup::from_count(a.classes).map_err(|e| anyhow::anyhow!("--classes: {e}"))?;
    let floors = &a.floors;
    // Tried before training, not found unwritable after it.
    check::output_file("--output", &a.output)?;
    a.cache.check()?;
    let data = a.data.open()?;
    let t0 = Instant::now();
    // Training never reads a view ring (see `ViewRingArgs`).
    let views = a.model.views(ViewRing::NONE);
    let all = places::load(&data, floors, views, floors, &a.cache)?;
    let (views, labels) = training_set(&all, floors, setup);
    let grids: Vec<&PolarGrid> = views.iter().map(|v| &v[0]).collect();
    if grids.is_empty() {
        bail!("no labelled places on floors {floors:?}");
    }
    eprintln!(
        "training the {}-class place model on {} places of floors {:?} ({} sequences)",
        setup.num_classes(),
        grids.len(),
        floors,
        all.len()
    );
    let model = train_place_model(setup, &a.model, &views, &labels, "training")?;
    let model = attach_coarse_expert(model, &all, floors, &a.model, &a.cache, "training")?;
    let pred = model.classify(&grids)?;
    let truth: Vec<Option<usize>> = labels.iter().map(|&l| Some(l)).collect();
    model
        .save(&a.output)
        .with_context(|| format!("writing {}", a.output.display()))?;
    println!(
        "wrote {} ({} weights); training accuracy {:.2}% in {:.1} s",
        a.output.display(),
        model.num_weights(),
        100.0 * accuracy(&pred, &truth).unwrap_or(f64::NAN),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

struct SplitResult {
    split: String,
    train: Vec<u8>,
    test: u8,
    per_sequence: BTreeMap<String, f64>,
}

pub fn eval(a: &PlaceEvalArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    // Tried before the evaluation, not found unwritable after it.
    if let Some(p) = &a.json {
        check::output_file("--json", p)?;
    }
    a.cache.check()?;
    check::output_dir("--out", &a.out)?;
    let data = a.data.open()?;
    let views = a.model.views(a.ring.ring());
    let Protocol {
        splits,
        setups,
        places: all,
    } = Protocol::load(&data, &a.splits, &a.classes, views, &a.cache)?;

    let mut json_setups = Vec::new();
    println!();
    println!("Local place model: place classification, leave one floor out");
    println!("(accuracy over the places of each test sequence; mean and std over sequences)");
    println!();
    println!(
        "{:>7}  {:>7}  {:>6}  {:>18}  {:>14}",
        "classes", "split", "tested", "ours", "paper (local)"
    );
    for &setup in &setups {
        let mut results = Vec::new();
        let mut confusion = Confusion::new(setup.num_classes());
        for Split { name, train, test } in &splits {
            let (grids, labels) = training_set(&all, train, setup);
            if grids.is_empty() {
                bail!("split {name}: no labelled training places");
            }
            let what = format!("{}cls {name} train", setup.num_classes());
            let place = cached_place_model(setup, &a.model, &a.cache, &grids, &labels, &what)?;
            if place.hit {
                eprintln!("{what}: using the cached model");
            }
            let model = with_coarse_expert(place, &all, train, &a.model, &a.cache, &what)?;
            let values = model.values(&a.cache);
            let prior: Vec<f64> = PlaceModel::log_prior_of(setup, &labels)
                .iter()
                .map(|p| a.prior_weight * p)
                .collect();
            let mut per_sequence = BTreeMap::new();
            let mut tested = 0usize;
            for sp in all.values().filter(|s| s.floor == *test) {
                // A zero prior (the default) leaves the argmax of the place values.
                let pred = model
                    .model
                    .classify_values_with_prior(&values.of_views(&sp.seen())?, &prior)?;
                let truth = sp.labels(setup);
                confusion.add(&pred, &truth);
                tested += truth.iter().filter(|t| t.is_some()).count();
                if let Some(acc) = accuracy(&pred, &truth) {
                    per_sequence.insert(sp.name.clone(), acc);
                }
            }
            let accs: Vec<f64> = per_sequence.values().copied().collect();
            let ms = MeanStd::of(&accs);
            println!(
                "{:>7}  {:>7}  {:>6}  {:>8.2}% ± {:>5.2}%  {:>14}",
                setup.num_classes(),
                name,
                tested,
                100.0 * ms.mean,
                100.0 * ms.std,
                ""
            );
            results.push(SplitResult {
                split: name.clone(),
                train: train.clone(),
                test: *test,
                per_sequence,
            });
        }
        let all_accs: Vec<f64> = results
            .iter()
            .flat_map(|r| r.per_sequence.values().copied())
            .collect();
        let overall = MeanStd::of(&all_accs);
        let paper = paper_local(setup.num_classes())
            .map(|p| format!("{:.2}%", 100.0 * p))
            .unwrap_or_default();
        println!(
            "{:>7}  {:>7}  {:>6}  {:>8.2}% ± {:>5.2}%  {:>14}",
            setup.num_classes(),
            "overall",
            all_accs.len(),
            100.0 * overall.mean,
            100.0 * overall.std,
            paper
        );
        print_confusion(setup, &confusion);
        let png = a.out.join(format!("confusion-{}.png", setup.num_classes()));
        render::confusion_png(
            &png,
            &format!(
                "{} CLASSES  POOLED ACC {:.1}%",
                setup.num_classes(),
                100.0 * confusion.accuracy()
            ),
            setup.classes(),
            &confusion.counts,
        )?;
        eprintln!("wrote {}", png.display());
        json_setups.push(json!({
            "classes": setup.num_classes(),
            "overall": {"mean": overall.mean, "std": overall.std},
            "paper_local": paper_local(setup.num_classes()),
            "splits": results.iter().map(|r| {
                let accs: Vec<f64> = r.per_sequence.values().copied().collect();
                let ms = MeanStd::of(&accs);
                json!({"split": r.split, "train": r.train, "test": r.test, "mean": ms.mean, "std": ms.std,
                       "sequences": r.per_sequence})
            }).collect::<Vec<_>>(),
            "confusion": {"labels": setup.classes(), "counts": confusion.counts},
        }));
        println!();
    }
    let examples = a.out.join("examples.png");
    example_grids_png(
        &examples,
        &all,
        setups.last().copied().unwrap_or(ClassSetup::Six),
    )?;
    eprintln!("wrote {}", examples.display());
    let secs = t0.elapsed().as_secs_f64();
    println!("total time {secs:.1} s");
    if let Some(p) = &a.json {
        let (m, t) = a.model.configs();
        let doc = json!({
            "setups": json_setups,
            "settings": {"model": format!("{m:?}"), "training": format!("{t:?}"),
                         "views": format!("{views:?}"),
                         "coarse_weight": a.model.coarse_weight,
                         "data": data.root().display().to_string()},
            "seconds": secs,
        });
        write_json(p, &doc)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

pub fn write_json(p: &Path, doc: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(d) = p.parent()
        && !d.as_os_str().is_empty()
    {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    std::fs::write(p, serde_json::to_string_pretty(doc)? + "\n")
        .with_context(|| format!("writing {}", p.display()))
}

pub fn print_confusion(setup: ClassSetup, c: &Confusion) {
    let names = setup.classes();
    print!("{:>10}", "truth\\pred");
    for n in names {
        print!("{n:>7}");
    }
    println!();
    for (t, row) in c.counts.iter().enumerate() {
        print!("{:>10}", names[t]);
        for x in row {
            print!("{x:>7}");
        }
        println!();
    }
}

/// Like the paper's Fig. 5: a row of example polar grids per class.
fn example_grids_png(
    path: &Path,
    all: &BTreeMap<String, SequencePlaces>,
    setup: ClassSetup,
) -> anyhow::Result<()> {
    let per_class = 5usize;
    let r = 60i64;
    let cell = 2 * r + 16;
    let left = 70i64;
    let n = setup.num_classes() as i64;
    let mut cv = Canvas::new(
        (left + per_class as i64 * cell) as u32,
        (30 + n * cell) as u32,
    );
    cv.text(
        8,
        8,
        &format!("POLAR GRIDS BY CLASS ({NUM_RINGS} RINGS, MAP FRAME, NORTH UP)"),
        1,
        render::BLACK,
    );
    for c in 0..setup.num_classes() {
        // Spread the examples over sequences deterministically.
        let mut picked = Vec::new();
        'outer: for step in 0.. {
            let mut any = false;
            for sp in all.values() {
                let idx: Vec<usize> = sp
                    .labels(setup)
                    .iter()
                    .enumerate()
                    .filter(|(_, l)| **l == Some(c))
                    .map(|(i, _)| i)
                    .collect();
                if let Some(&i) = idx
                    .get(step * 7 % idx.len().max(1))
                    .filter(|_| step < idx.len())
                {
                    picked.push(&sp.grids[i]);
                    any = true;
                    if picked.len() == per_class {
                        break 'outer;
                    }
                }
            }
            if !any || step > 50 {
                break;
            }
        }
        let y = 30 + c as i64 * cell;
        cv.text(8, y + r - 4, setup.classes()[c], 2, render::PALETTE[c % 10]);
        for (k, g) in picked.iter().enumerate() {
            render::polar_disk(&mut cv, g, left + k as i64 * cell + r + 8, y + r + 8, r);
        }
    }
    cv.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_floors_are_each_given_once() {
        assert_eq!(parse_floors("456").unwrap(), vec![4, 5, 6]);
        assert_eq!(parse_floors("4,5").unwrap(), vec![4, 5]);
        let e = parse_floors("454").unwrap_err().to_string();
        assert_eq!(e, "floor 4 is given twice");
        assert!(parse_floors("").is_err());
    }

    #[test]
    fn an_empty_floor_item_is_refused() {
        for bad in ["4,,5", "4,", ",4", "", " ", "4, ,5"] {
            let e = parse_floors(bad)
                .err()
                .unwrap_or_else(|| panic!("{bad:?}: accepted"))
                .to_string();
            assert!(
                e.contains("empty") && e.contains("expected floor digits"),
                "{bad:?}: {e}"
            );
        }
    }
}
