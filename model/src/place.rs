//! The local place model: per class, a DGSM-shaped SPN over a place's polar
//! occupancy grid, giving `log P(x | y = c)` for every class `c`.
//!
//! Shape (Pronobis et al., IROS 2017): the 56 x 21 grid is cut into eight
//! 45-degree views (true sectors of 7 angular cells x 21 rings, 147 cells);
//! per class, one dense SPN per view and one dense SPN over the eight views on
//! top. The cell indicator leaves are shared by all classes; nothing else is.
//! Trained discriminatively (cross-entropy over the class roots) with Adam.
//!
//! Grids are aligned with the map frame: the robot's pose is known when the
//! place is created, so its heading does not enter the observation.

use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toponet_mapping::ClassSetup;
use toponet_mapping::polar::{
    CELLS_PER_VIEW, CellState, NUM_ANGLES, NUM_CELLS, NUM_RINGS, NUM_VIEWS, PolarGrid,
};
use toponet_spn::generate::Dense;
use toponet_spn::learn::{Adam, AdamConfig, EmConfig, Objective, soft_em};
use toponet_spn::{Evidence, MISSING, Network, NetworkBuilder, VarId};

/// How unknown (unobserved) cells enter the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum UnknownCells {
    /// Cells are binary (occupied / free); an unknown cell is marginalised
    /// (both indicators 1).
    Marginalise,
    /// Cells are ternary: unknown is a value of its own.
    ThirdValue,
}

impl UnknownCells {
    fn code(self) -> u8 {
        match self {
            UnknownCells::Marginalise => 0,
            UnknownCells::ThirdValue => 1,
        }
    }

    fn from_code(c: u8) -> Option<Self> {
        match c {
            0 => Some(UnknownCells::Marginalise),
            1 => Some(UnknownCells::ThirdValue),
            _ => None,
        }
    }

    /// Short name, as used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            UnknownCells::Marginalise => "marginalise",
            UnknownCells::ThirdValue => "third-value",
        }
    }
}

/// The structure of the place model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PlaceModelConfig {
    /// Dense SPN over the 147 cells of one view.
    pub view: Dense,
    /// Channels a view SPN hands to the SPN on top. 14 by default, the
    /// original DGSM code's value: over the four leave-one-floor-out
    /// splits it gave 92.87% / 70.55% (6 / 10 classes) against 92.66% /
    /// 69.91% with 4, and lifted TopoNet's places from 95.95% / 74.58% to
    /// 96.62% / 76.05%.
    pub view_outputs: usize,
    /// Dense SPN over the eight views.
    pub top: Dense,
    /// Unknown cells: marginalised (the default: 94.72% / 73.77% over the
    /// four splits, 6 / 10 classes) or a third value (92.85% / 68.63%).
    pub unknown: UnknownCells,
    /// Seed of the random structure and initial weights (member `k` of
    /// an ensemble uses `seed + k`).
    pub seed: u64,
    /// Independently trained members (each its own structure, weights and
    /// mini-batch order); `log P(x | y = c)` is the mean of theirs, a
    /// product of experts. 1 is a single model.
    pub members: usize,
}

impl Default for PlaceModelConfig {
    /// The DGSM shape: views (1, 2, 4, 3), top (4, 4, 5, 5).
    fn default() -> Self {
        PlaceModelConfig {
            view: Dense {
                decompositions: 1,
                subsets: 2,
                mixtures: 4,
                input_mixtures: 3,
            },
            view_outputs: 14,
            top: Dense {
                decompositions: 4,
                subsets: 4,
                mixtures: 5,
                input_mixtures: 5,
            },
            unknown: UnknownCells::Marginalise,
            seed: 0,
            members: 1,
        }
    }
}

/// Settings of discriminative training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainConfig {
    /// The optimiser (its seed drives the mini-batch order).
    pub adam: AdamConfig,
    /// Also train on each grid rotated by 90, 180 and 270 degrees. Off by
    /// default: measured on split 456-7 it cost 20 points, since the
    /// orientation of corridors and rooms in the map frame is informative.
    pub augment_rotations: bool,
    /// Rounds of generative soft EM per class (each class root on its own
    /// places) before the discriminative epochs; 0 skips it.
    pub generative_iterations: usize,
    /// Dirichlet smoothing of the generative counts.
    pub generative_prior: f64,
    /// Share of cells hidden at random in every training sample, each
    /// entering as an unobserved cell does (marginalised, or the third
    /// value): occlusion augmentation, a regulariser natural to SPNs.
    pub cell_dropout: f64,
    /// Label smoothing of the cross-entropy: the target puts this share of
    /// its mass evenly on all classes (0: plain cross-entropy).
    pub label_smoothing: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            adam: AdamConfig {
                learning_rate: 0.05,
                epochs: 12,
                batch_size: 64,
                ..AdamConfig::default()
            },
            augment_rotations: false,
            generative_iterations: 0,
            generative_prior: 0.1,
            cell_dropout: 0.3,
            label_smoothing: 0.0,
        }
    }
}

/// Where training is, for progress bars.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainProgress {
    /// Current epoch, from 0.
    pub epoch: usize,
    /// Steps done so far over all epochs.
    pub step: usize,
    /// Steps in all.
    pub total_steps: usize,
    /// Mean log P(y | x) over the epoch so far.
    pub mean_log_posterior: f64,
}

/// Errors of the place model.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlaceModelError {
    /// The SPN engine refused something.
    #[error(transparent)]
    Spn(#[from] toponet_spn::Error),
    /// The model was trained for another class setup.
    #[error("this place model was trained for {trained} classes, not {asked}")]
    WrongSetup {
        /// Classes of the model.
        trained: usize,
        /// Classes asked for.
        asked: usize,
    },
    /// Input of the wrong shape.
    #[error("invalid input: {0}")]
    Input(String),
    /// A model file that cannot be read.
    #[error("corrupt place model file: {0}")]
    Corrupt(String),
    /// I/O (in the message, not a `source()`, as in `ModelError`).
    #[error("i/o: {0}")]
    Io(std::io::Error),
}

impl From<std::io::Error> for PlaceModelError {
    fn from(e: std::io::Error) -> Self {
        PlaceModelError::Io(e)
    }
}

/// A trained (or untrained) local place model.
#[derive(Clone, Debug)]
pub struct PlaceModel {
    setup: ClassSetup,
    config: PlaceModelConfig,
    /// One network per ensemble member, each with one output per class.
    nets: Vec<Network>,
    vars: Vec<VarId>,
    /// A model of a coarser class setup whose posterior weighs in on the
    /// place values (see [`PlaceModel::with_coarse`]).
    coarse: Option<Coarse>,
}

/// The coarse expert of a place model: a model of a coarser setup, its
/// weight, and the coarse class of every class of the fine setup.
#[derive(Clone, Debug)]
struct Coarse {
    model: Box<PlaceModel>,
    weight: f64,
    groups: Vec<Option<usize>>,
}

impl Coarse {
    /// Adds the expert's term to place values `rows` of the fine setup,
    /// given the coarse model's values `coarse_rows` of the same places.
    /// A row whose coarse values are all `-inf`, or hold a NaN or `+inf`,
    /// is left as it is.
    fn add_to(&self, rows: &mut [Vec<f64>], coarse_rows: &[Vec<f64>]) {
        for (row, cv) in rows.iter_mut().zip(coarse_rows) {
            let m = cv.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let Ok(z) = toponet_spn::logspace::log_sum_exp(cv) else {
                continue;
            };
            if !(m.is_finite() && z.is_finite()) {
                continue;
            }
            for (x, g) in row.iter_mut().zip(&self.groups) {
                // A class with no coarse class gets the coarse model's best.
                let v = g.and_then(|k| cv.get(k).copied()).unwrap_or(m);
                *x += self.weight * (v - z);
            }
        }
    }
}

impl PlaceModel {
    /// A new model with random weights drawn from `config.seed`.
    pub fn new(setup: ClassSetup, config: PlaceModelConfig) -> Result<Self, PlaceModelError> {
        if config.members == 0 {
            return Err(PlaceModelError::Input(
                "a place model needs at least one member".into(),
            ));
        }
        let mut nets = Vec::with_capacity(config.members);
        let mut vars = Vec::new();
        for k in 0..config.members {
            let (net, v) = build(setup, config.seed.wrapping_add(k as u64), &config)?;
            nets.push(net);
            vars = v;
        }
        Ok(PlaceModel {
            setup,
            config,
            nets,
            vars,
            coarse: None,
        })
    }

    /// The model with a coarse expert: a place model of a coarser class
    /// setup (six classes under ten), trained on the same places with
    /// their coarse labels, whose class posterior weighs in on every place
    /// value. The value of class `c` becomes
    ///
    /// `log P(x | c) + weight * log P'(g(c) | x)`,
    ///
    /// where `g(c)` is the coarse class holding `c`
    /// ([`ClassSetup::coarse_class`]) and `P'` the coarse model's posterior
    /// under a uniform prior. A class with no coarse class (ten's LAB, KT,
    /// MR) gets the coarse model's best class's `log P'`, so the coarse
    /// model never counts against it: it only lets the classes it knows
    /// lose where it is sure they are not its best. It is a product of
    /// experts like the ensemble's, one of which decides the coarse
    /// question alone. The coarse model draws each of its boundaries from
    /// more places of each class (six's OFFICE takes in ten's OF and the
    /// MPO of LO) and none of the rare rooms that ten must tell apart, and
    /// it draws them more sharply. Measured over the four splits with
    /// the default models (`toponet place eval`, 10 classes): 72.59%
    /// alone; weight 0.5, 1, 2, 4 and 8 give 73.43%, 73.77%, 73.91%,
    /// 74.12% and 74.32%, every split gaining.
    ///
    /// Errors: a weight that is not positive and finite, a coarse model
    /// that has a coarse model of its own, of the same setup, or that
    /// holds none of this setup's classes.
    pub fn with_coarse(mut self, coarse: PlaceModel, weight: f64) -> Result<Self, PlaceModelError> {
        if !(weight.is_finite() && weight > 0.0) {
            return Err(PlaceModelError::Input(format!(
                "coarse-model weight {weight} (must be positive and finite)"
            )));
        }
        if coarse.coarse.is_some() {
            return Err(PlaceModelError::Input(
                "a coarse model cannot have a coarse model of its own".into(),
            ));
        }
        if coarse.setup == self.setup {
            return Err(PlaceModelError::Input(format!(
                "a coarse model needs another class setup than {}",
                self.setup
            )));
        }
        let groups: Vec<Option<usize>> = (0..self.setup.num_classes())
            .map(|c| self.setup.coarse_class(c, coarse.setup))
            .collect();
        if groups.iter().all(Option::is_none) {
            return Err(PlaceModelError::Input(format!(
                "the {} setup holds none of the {} setup's classes",
                coarse.setup, self.setup
            )));
        }
        self.coarse = Some(Coarse {
            model: Box::new(coarse),
            weight,
            groups,
        });
        Ok(self)
    }

    /// The coarse expert and its weight, if the model has one.
    pub fn coarse(&self) -> Option<(&PlaceModel, f64)> {
        self.coarse.as_ref().map(|c| (&*c.model, c.weight))
    }

    /// The class setup.
    pub fn setup(&self) -> ClassSetup {
        self.setup
    }

    /// The structure settings.
    pub fn config(&self) -> &PlaceModelConfig {
        &self.config
    }

    /// The networks of the ensemble's members (one output per class each).
    pub fn networks(&self) -> &[Network] {
        &self.nets
    }

    /// Weights over all members, and over the coarse model's if there is one.
    pub fn num_weights(&self) -> usize {
        self.nets.iter().map(Network::num_weights).sum::<usize>()
            + self.coarse().map_or(0, |(m, _)| m.num_weights())
    }

    /// Refuses use with another class setup.
    pub fn expect_setup(&self, setup: ClassSetup) -> Result<(), PlaceModelError> {
        if setup == self.setup {
            Ok(())
        } else {
            Err(PlaceModelError::WrongSetup {
                trained: self.setup.num_classes(),
                asked: setup.num_classes(),
            })
        }
    }

    fn cell_value(&self, c: CellState) -> u32 {
        match (c, self.config.unknown) {
            (CellState::Occupied, _) => 0,
            (CellState::Free, _) => 1,
            (CellState::Unknown, UnknownCells::Marginalise) => MISSING,
            (CellState::Unknown, UnknownCells::ThirdValue) => 2,
        }
    }

    /// Evidence for a batch of grids (`rotation` in angular cells).
    fn evidence(
        &self,
        grids: &[&PolarGrid],
        rotation: &[usize],
    ) -> Result<Evidence, PlaceModelError> {
        // All members share the variables, so evidence built on one serves all.
        self.evidence_on(&self.nets[0], grids, rotation)
    }

    /// [`PlaceModel::evidence`] laid out for `net` (a member's network,
    /// possibly taken out of `self` while it trains).
    fn evidence_on(
        &self,
        net: &Network,
        grids: &[&PolarGrid],
        rotation: &[usize],
    ) -> Result<Evidence, PlaceModelError> {
        let mut ev = Evidence::new(net, grids.len());
        for (s, g) in grids.iter().enumerate() {
            let rot = rotation.get(s).copied().unwrap_or(0) % NUM_ANGLES;
            let cells = g.cells();
            for a in 0..NUM_ANGLES {
                let src = (a + NUM_ANGLES - rot) % NUM_ANGLES;
                for r in 0..NUM_RINGS {
                    let c = cells[src * NUM_RINGS + r];
                    ev.set(s, self.vars[a * NUM_RINGS + r], self.cell_value(c))?;
                }
            }
        }
        Ok(ev)
    }

    /// `log P(x | y = c)` for every grid (rows) and class (columns).
    /// For an ensemble, the mean over members (in a fixed order, so the
    /// result is deterministic); with a coarse expert, its term added
    /// ([`PlaceModel::with_coarse`]).
    pub fn log_likelihoods(&self, grids: &[&PolarGrid]) -> Result<Vec<Vec<f64>>, PlaceModelError> {
        let mut out = self.member_mean(grids)?;
        if let Some(c) = &self.coarse {
            c.add_to(&mut out, &c.model.member_mean(grids)?);
        }
        Ok(out)
    }

    /// The mean over the members of `log P(x | y = c)`, without the coarse
    /// expert.
    fn member_mean(&self, grids: &[&PolarGrid]) -> Result<Vec<Vec<f64>>, PlaceModelError> {
        let ev = self.evidence(grids, &[])?;
        let c = self.setup.num_classes();
        let mut out = vec![vec![0.0; c]; grids.len()];
        for net in &self.nets {
            let lv = net.log_values(&ev)?;
            for (s, row) in out.iter_mut().enumerate() {
                for (k, x) in row.iter_mut().enumerate() {
                    *x += lv.get(k, s);
                }
            }
        }
        let m = self.nets.len() as f64;
        if m > 1.0 {
            for x in out.iter_mut().flatten() {
                *x /= m;
            }
        }
        Ok(out)
    }

    /// Place values of places seen from several points each: for every
    /// place (row), the mean over its grids of `log P(x | y = c)`, a product
    /// of experts like the ensemble's (a class must be likely from every
    /// point). A place with one grid gets exactly [`PlaceModel::log_likelihoods`]
    /// of it. Every place needs at least one grid. A coarse expert's term
    /// is taken from its own mean over the same grids.
    pub fn log_likelihoods_of_views(
        &self,
        places: &[Vec<&PolarGrid>],
    ) -> Result<Vec<Vec<f64>>, PlaceModelError> {
        let mut out = self.own_log_likelihoods_of_views(places)?;
        if let Some(c) = &self.coarse {
            c.add_to(&mut out, &c.model.own_log_likelihoods_of_views(places)?);
        }
        Ok(out)
    }

    /// [`PlaceModel::log_likelihoods_of_views`] without the coarse expert's
    /// term: the model's own values. With [`PlaceModel::add_coarse_term`]
    /// on the coarse model's own values of the same places it gives
    /// [`PlaceModel::log_likelihoods_of_views`] to the bit, so a caller can
    /// keep the two apart (the CLI caches each model's values on its own,
    /// and a 10-class model's expert is the 6-class model of the same
    /// floors, whose values the 6-class evaluation has already made).
    pub fn own_log_likelihoods_of_views(
        &self,
        places: &[Vec<&PolarGrid>],
    ) -> Result<Vec<Vec<f64>>, PlaceModelError> {
        if let Some(i) = places.iter().position(|v| v.is_empty()) {
            return Err(PlaceModelError::Input(format!("place {i} has no grid")));
        }
        self.member_mean_of_views(places)
    }

    /// Adds the coarse expert's term to `own`, this model's own values of
    /// some places, given `coarse`, the expert's own values of the same
    /// places (both as [`PlaceModel::own_log_likelihoods_of_views`] gives
    /// them). Without an expert, `own` is left as it is.
    pub fn add_coarse_term(
        &self,
        own: &mut [Vec<f64>],
        coarse: &[Vec<f64>],
    ) -> Result<(), PlaceModelError> {
        let Some(c) = &self.coarse else {
            return Ok(());
        };
        let (nf, nc) = (self.setup.num_classes(), c.model.setup.num_classes());
        if own.len() != coarse.len()
            || own.iter().any(|r| r.len() != nf)
            || coarse.iter().any(|r| r.len() != nc)
        {
            return Err(PlaceModelError::Input(format!(
                "the coarse term needs one row of {nc} coarse values per row of {nf} \
                 values; got {} rows and {} rows",
                own.len(),
                coarse.len()
            )));
        }
        c.add_to(own, coarse);
        Ok(())
    }

    /// [`PlaceModel::log_likelihoods_of_views`] without the coarse expert;
    /// every place has at least one grid.
    fn member_mean_of_views(
        &self,
        places: &[Vec<&PolarGrid>],
    ) -> Result<Vec<Vec<f64>>, PlaceModelError> {
        let refs: Vec<&PolarGrid> = places.iter().flatten().copied().collect();
        let all = self.member_mean(&refs)?;
        let mut rows = all.into_iter();
        Ok(places
            .iter()
            .map(|v| {
                let mut acc = rows.next().unwrap_or_default();
                for row in rows.by_ref().take(v.len().saturating_sub(1)) {
                    for (a, b) in acc.iter_mut().zip(row) {
                        *a += b;
                    }
                }
                if v.len() > 1 {
                    let n = v.len() as f64;
                    acc.iter_mut().for_each(|a| *a /= n);
                }
                acc
            })
            .collect())
    }

    /// Like [`PlaceModel::log_likelihoods`] for raw cells (0 occupied,
    /// 1 free, 2 unknown), checking their count.
    pub fn log_likelihoods_of_cells(
        &self,
        cells: &[Vec<u8>],
    ) -> Result<Vec<Vec<f64>>, PlaceModelError> {
        let grids: Vec<PolarGrid> = cells
            .iter()
            .map(|c| {
                if c.len() != NUM_CELLS {
                    return Err(PlaceModelError::Input(format!(
                        "a grid has {NUM_CELLS} cells, got {}",
                        c.len()
                    )));
                }
                if let Some(x) = c.iter().find(|&&x| x > 2) {
                    return Err(PlaceModelError::Input(format!(
                        "cell value {x} is not 0, 1 or 2"
                    )));
                }
                PolarGrid::from_u8_slice(c).ok_or_else(|| PlaceModelError::Input("bad grid".into()))
            })
            .collect::<Result<_, _>>()?;
        let refs: Vec<&PolarGrid> = grids.iter().collect();
        self.log_likelihoods(&refs)
    }

    /// The most likely class of every grid (uniform class prior).
    pub fn classify(&self, grids: &[&PolarGrid]) -> Result<Vec<usize>, PlaceModelError> {
        Ok(self
            .log_likelihoods(grids)?
            .iter()
            .map(|row| crate::metrics::argmax(row))
            .collect())
    }

    /// The most likely class of every place under the class prior
    /// `log_prior` (one log-probability per class): `argmax_c log P(x | c)
    /// + log P(c)`, with each place's value taken over its grids as in
    /// [`PlaceModel::log_likelihoods_of_views`].
    pub fn classify_with_prior(
        &self,
        places: &[Vec<&PolarGrid>],
        log_prior: &[f64],
    ) -> Result<Vec<usize>, PlaceModelError> {
        self.classify_values_with_prior(&self.log_likelihoods_of_views(places)?, log_prior)
    }

    /// [`PlaceModel::classify_with_prior`] of place values already computed
    /// (one row of this model's classes per place, as
    /// [`PlaceModel::log_likelihoods_of_views`] gives them).
    pub fn classify_values_with_prior(
        &self,
        values: &[Vec<f64>],
        log_prior: &[f64],
    ) -> Result<Vec<usize>, PlaceModelError> {
        let c = self.setup.num_classes();
        if log_prior.len() != c {
            return Err(PlaceModelError::Input(format!(
                "a prior over {} classes for a {c}-class model",
                log_prior.len()
            )));
        }
        if let Some(i) = values.iter().position(|r| r.len() != c) {
            return Err(PlaceModelError::Input(format!(
                "place {i} has {} values for a {c}-class model",
                values[i].len()
            )));
        }
        Ok(values
            .iter()
            .map(|row| {
                let post: Vec<f64> = row.iter().zip(log_prior).map(|(l, p)| l + p).collect();
                crate::metrics::argmax(&post)
            })
            .collect())
    }

    /// The class prior of a training set: label frequencies with one
    /// pseudo-count per class, as log-probabilities.
    pub fn log_prior_of(setup: ClassSetup, labels: &[usize]) -> Vec<f64> {
        let c = setup.num_classes();
        let mut n = vec![1.0f64; c];
        for &l in labels {
            if l < c {
                n[l] += 1.0;
            }
        }
        let total: f64 = n.iter().sum();
        n.iter().map(|x| (x / total).ln()).collect()
    }

    /// Trains discriminatively on `grids` with class indices `labels`;
    /// returns the mean log-posterior of each epoch.
    pub fn train(
        &mut self,
        grids: &[&PolarGrid],
        labels: &[usize],
        cfg: &TrainConfig,
        progress: &mut dyn FnMut(TrainProgress),
    ) -> Result<Vec<f64>, PlaceModelError> {
        let views: Vec<&[PolarGrid]> = grids.iter().map(|g| std::slice::from_ref(*g)).collect();
        self.train_views(&views, labels, cfg, progress)
    }

    /// Like [`PlaceModel::train`] where each sample is a place seen from
    /// several points near it (`views[i]`, none empty; the place's own grid
    /// first by convention): every epoch uses one of them, drawn with the
    /// optimiser's seed. A robot sees a place from many poses as it passes;
    /// training on one pose per place per epoch gives the model that
    /// variety at the cost of one grid per place. A sample with one view
    /// draws nothing, so single-view training equals [`PlaceModel::train`].
    pub fn train_views(
        &mut self,
        views: &[&[PolarGrid]],
        labels: &[usize],
        cfg: &TrainConfig,
        progress: &mut dyn FnMut(TrainProgress),
    ) -> Result<Vec<f64>, PlaceModelError> {
        if let Some(i) = views.iter().position(|v| v.is_empty()) {
            return Err(PlaceModelError::Input(format!("sample {i} has no grid")));
        }
        let grids: Vec<&PolarGrid> = views.iter().map(|v| &v[0]).collect();
        if grids.len() != labels.len() {
            return Err(PlaceModelError::Input(format!(
                "{} grids but {} labels",
                grids.len(),
                labels.len()
            )));
        }
        if !(0.0..1.0).contains(&cfg.label_smoothing) {
            return Err(PlaceModelError::Input(format!(
                "label smoothing {} is outside [0, 1)",
                cfg.label_smoothing
            )));
        }
        let c = self.setup.num_classes();
        if let Some(l) = labels.iter().find(|&&l| l >= c) {
            return Err(PlaceModelError::Input(format!(
                "label {l} out of range for {c} classes"
            )));
        }
        // (grid, rotation) pairs.
        let rotations: &[usize] = if cfg.augment_rotations {
            &[0, 14, 28, 42]
        } else {
            &[0]
        };
        let samples: Vec<(usize, usize)> = (0..grids.len())
            .flat_map(|i| rotations.iter().map(move |&r| (i, r)))
            .collect();
        let gen_steps = cfg.generative_iterations * c;
        let member_steps =
            samples.len().div_ceil(cfg.adam.batch_size.max(1)) * cfg.adam.epochs + gen_steps;
        let total_steps = member_steps * self.nets.len();
        // Members train concurrently, each on its own thread (the engine's
        // passes inside still use the rayon pool): one member alone keeps
        // about 1.3 of the 2 cores busy, since evidence building, dropout
        // and the optimiser step run on one thread. Members share nothing,
        // so the result does not depend on the interleaving.
        let mut nets = std::mem::take(&mut self.nets);
        let done = AtomicUsize::new(0);
        let latest = Mutex::new(None::<TrainProgress>);
        let this = &*self;
        let results: Vec<Result<Vec<f64>, PlaceModelError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = nets
                .iter_mut()
                .enumerate()
                .map(|(k, net)| {
                    let mut member_cfg = *cfg;
                    member_cfg.adam.seed = cfg.adam.seed.wrapping_add(k as u64);
                    let (done, latest, samples) = (&done, &latest, &samples);
                    scope.spawn(move || {
                        let mut report = |p: TrainProgress| {
                            done.fetch_add(1, Ordering::Relaxed);
                            if let Ok(mut l) = latest.lock() {
                                *l = Some(p);
                            }
                        };
                        this.train_member(net, views, labels, samples, &member_cfg, &mut report)
                    })
                })
                .collect();
            let mut report = |step: usize| {
                let last = latest.lock().ok().and_then(|l| *l);
                if let Some(p) = last {
                    progress(TrainProgress {
                        step,
                        total_steps,
                        ..p
                    });
                }
            };
            while !handles.iter().all(|h| h.is_finished()) {
                report(done.load(Ordering::Relaxed));
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            let out = handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(PlaceModelError::Input(
                            "a member's training panicked".into(),
                        ))
                    })
                })
                .collect();
            report(done.load(Ordering::Relaxed));
            out
        });
        self.nets = nets;
        let m = results.len() as f64;
        let mut history = vec![0.0; cfg.adam.epochs];
        for r in results {
            for (acc, x) in history.iter_mut().zip(r?) {
                *acc += x / m;
            }
        }
        Ok(history)
    }

    /// Trains one member's network (see [`PlaceModel::train_views`]).
    fn train_member(
        &self,
        net: &mut Network,
        views: &[&[PolarGrid]],
        labels: &[usize],
        samples: &[(usize, usize)],
        cfg: &TrainConfig,
        progress: &mut dyn FnMut(TrainProgress),
    ) -> Result<Vec<f64>, PlaceModelError> {
        let c = self.setup.num_classes();
        let grids: Vec<&PolarGrid> = views.iter().map(|v| &v[0]).collect();
        let mut samples = samples.to_vec();
        let gen_steps = cfg.generative_iterations * c;
        let total_steps =
            samples.len().div_ceil(cfg.adam.batch_size.max(1)) * cfg.adam.epochs + gen_steps;
        let mut step = 0;
        if cfg.generative_iterations > 0 {
            // Each class root's sub-network is disjoint from the others' (the
            // shared indicator leaves have no parameters) and EM leaves rows
            // it does not reach alone, so all rounds of one class can run
            // back to back on evidence built once.
            let em = EmConfig {
                iterations: cfg.generative_iterations,
                prior: cfg.generative_prior,
            };
            for class in 0..c {
                step += cfg.generative_iterations;
                let g: Vec<&PolarGrid> = grids
                    .iter()
                    .zip(labels)
                    .filter(|(_, l)| **l == class)
                    .map(|(g, _)| *g)
                    .collect();
                if g.is_empty() {
                    continue;
                }
                let ev = self.evidence_on(net, &g, &[])?;
                let ll = soft_em(net, &ev, class, &em)?;
                progress(TrainProgress {
                    epoch: 0,
                    step,
                    total_steps,
                    mean_log_posterior: ll.last().copied().unwrap_or(f64::NAN),
                });
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.adam.seed);
        let mut adam = Adam::new(net, cfg.adam);
        let bs = cfg.adam.batch_size.max(1);
        let classes: Vec<usize> = (0..c).collect();
        let mut history = Vec::new();
        for epoch in 0..cfg.adam.epochs {
            samples.shuffle(&mut rng);
            let (mut total, mut count) = (0.0, 0usize);
            for batch in samples.chunks(bs) {
                let g: Vec<&PolarGrid> = batch
                    .iter()
                    .map(|&(i, _)| match views[i] {
                        [one] => one,
                        many => &many[rng.random_range(0..many.len())],
                    })
                    .collect();
                let rot: Vec<usize> = batch.iter().map(|&(_, r)| r).collect();
                let mut ev = self.evidence_on(net, &g, &rot)?;
                if cfg.cell_dropout > 0.0 {
                    // Occlusion augmentation: a hidden cell enters as an
                    // unobserved one does (marginalised, or the third value).
                    let hidden = self.cell_value(CellState::Unknown);
                    for i in 0..g.len() {
                        for &v in &self.vars {
                            if rng.random::<f64>() < cfg.cell_dropout {
                                ev.set(i, v, hidden)?;
                            }
                        }
                    }
                }
                let obj = Objective::Discriminative {
                    classes: classes.clone(),
                    labels: batch.iter().map(|&(i, _)| labels[i] as u32).collect(),
                    smoothing: cfg.label_smoothing,
                };
                let f = adam.step(net, &ev, &obj)?;
                total += f * batch.len() as f64;
                count += batch.len();
                step += 1;
                progress(TrainProgress {
                    epoch,
                    step,
                    total_steps,
                    mean_log_posterior: total / count as f64,
                });
            }
            history.push(total / count.max(1) as f64);
        }
        Ok(history)
    }

    /// Writes the model to `path`.
    pub fn save(&self, path: &Path) -> Result<(), PlaceModelError> {
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, self.to_bytes())?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Reads a model from `path`.
    pub fn load(path: &Path) -> Result<Self, PlaceModelError> {
        Self::from_bytes(&std::fs::read(path)?)
    }

    /// Serialises the model: a header of its settings, then the network.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.push(self.setup.num_classes() as u8);
        out.push(self.config.unknown.code());
        out.extend_from_slice(&(NUM_CELLS as u32).to_le_bytes());
        out.extend_from_slice(&self.config.seed.to_le_bytes());
        for d in [self.config.view, self.config.top] {
            for x in [d.decompositions, d.subsets, d.mixtures, d.input_mixtures] {
                out.extend_from_slice(&(x as u32).to_le_bytes());
            }
        }
        out.extend_from_slice(&(self.config.view_outputs as u32).to_le_bytes());
        out.extend_from_slice(&(self.nets.len() as u32).to_le_bytes());
        for net in &self.nets {
            let net = toponet_spn::io::to_bytes(net);
            out.extend_from_slice(&(net.len() as u64).to_le_bytes());
            out.extend_from_slice(&net);
        }
        // Version 3: the coarse expert, a flag then its weight and model.
        match &self.coarse {
            None => out.push(0),
            Some(c) => {
                out.push(1);
                out.extend_from_slice(&c.weight.to_le_bytes());
                let m = c.model.to_bytes();
                out.extend_from_slice(&(m.len() as u64).to_le_bytes());
                out.extend_from_slice(&m);
            }
        }
        out
    }

    /// Reads a model written by [`PlaceModel::to_bytes`], strictly.
    pub fn from_bytes(b: &[u8]) -> Result<Self, PlaceModelError> {
        Self::parse(b, true)
    }

    /// [`PlaceModel::from_bytes`]; a coarse model is read only where
    /// `coarse_allowed` (at the top), so nesting cannot recurse.
    fn parse(b: &[u8], coarse_allowed: bool) -> Result<Self, PlaceModelError> {
        let corrupt = |m: &str| PlaceModelError::Corrupt(m.to_string());
        let mut pos = 0usize;
        let mut take = |n: usize| -> Result<&[u8], PlaceModelError> {
            let end = pos
                .checked_add(n)
                .filter(|&e| e <= b.len())
                .ok_or_else(|| corrupt("truncated"))?;
            let s = &b[pos..end];
            pos = end;
            Ok(s)
        };
        if take(8)? != MAGIC {
            return Err(corrupt("not a TopoNet place model (bad magic)"));
        }
        let u32_of = |s: &[u8]| u32::from_le_bytes(s.try_into().expect("4 bytes"));
        let version = u32_of(take(4)?);
        // Version 1 is version 2 without the member count (one member);
        // version 2 is version 3 without the coarse expert.
        if !(1..=FORMAT_VERSION).contains(&version) {
            return Err(PlaceModelError::Corrupt(format!(
                "format version {version}, expected {FORMAT_VERSION}"
            )));
        }
        let classes = take(1)?[0] as usize;
        let setup = ClassSetup::from_count(classes).map_err(|_| corrupt("unknown class count"))?;
        let unknown =
            UnknownCells::from_code(take(1)?[0]).ok_or_else(|| corrupt("unknown cell mode"))?;
        let cells = u32_of(take(4)?) as usize;
        if cells != NUM_CELLS {
            return Err(PlaceModelError::Corrupt(format!(
                "model for {cells}-cell grids, this build uses {NUM_CELLS}"
            )));
        }
        let seed = u64::from_le_bytes(take(8)?.try_into().expect("8 bytes"));
        let mut d = [0usize; 9];
        for x in d.iter_mut() {
            *x = u32_of(take(4)?) as usize;
        }
        let members = if version == 1 {
            1
        } else {
            u32_of(take(4)?) as usize
        };
        if members == 0 || members > MAX_MEMBERS {
            return Err(PlaceModelError::Corrupt(format!(
                "{members} ensemble members (1 to {MAX_MEMBERS} allowed)"
            )));
        }
        let mut net_bytes = Vec::with_capacity(members);
        for _ in 0..members {
            let n = u64::from_le_bytes(take(8)?.try_into().expect("8 bytes"));
            let n = usize::try_from(n).map_err(|_| corrupt("truncated"))?;
            net_bytes.push(take(n)?);
        }
        let coarse = if version >= 3 {
            match take(1)?[0] {
                0 => None,
                1 if !coarse_allowed => {
                    return Err(corrupt("a coarse model with a coarse model of its own"));
                }
                1 => {
                    let w = f64::from_le_bytes(take(8)?.try_into().expect("8 bytes"));
                    let n = u64::from_le_bytes(take(8)?.try_into().expect("8 bytes"));
                    let n = usize::try_from(n).map_err(|_| corrupt("truncated"))?;
                    Some((w, take(n)?))
                }
                f => return Err(PlaceModelError::Corrupt(format!("coarse-model flag {f}"))),
            }
        } else {
            None
        };
        if pos != b.len() {
            return Err(corrupt("trailing bytes"));
        }
        let config = PlaceModelConfig {
            view: Dense {
                decompositions: d[0],
                subsets: d[1],
                mixtures: d[2],
                input_mixtures: d[3],
            },
            top: Dense {
                decompositions: d[4],
                subsets: d[5],
                mixtures: d[6],
                input_mixtures: d[7],
            },
            view_outputs: d[8],
            unknown,
            seed,
            members,
        };
        let arity = if unknown == UnknownCells::ThirdValue {
            3
        } else {
            2
        };
        let mut nets = Vec::with_capacity(members);
        for bytes in net_bytes {
            let net = toponet_spn::io::from_bytes(bytes)?;
            if net.variables().len() != NUM_CELLS
                || net.variables().iter().any(|v| v.arity != arity)
                || net.outputs().len() != setup.num_classes()
            {
                return Err(corrupt("network does not match the header"));
            }
            nets.push(net);
        }
        let vars = (0..NUM_CELLS as u32).map(VarId).collect();
        let model = PlaceModel {
            setup,
            config,
            nets,
            vars,
            coarse: None,
        };
        match coarse {
            None => Ok(model),
            Some((w, bytes)) => {
                let c = PlaceModel::parse(bytes, false)
                    .map_err(|e| PlaceModelError::Corrupt(format!("its coarse model: {e}")))?;
                model
                    .with_coarse(c, w)
                    .map_err(|e| PlaceModelError::Corrupt(e.to_string()))
            }
        }
    }
}

const MAGIC: &[u8; 8] = b"TOPOPLC\0";
const FORMAT_VERSION: u32 = 3;
/// Most ensemble members a model file may declare.
const MAX_MEMBERS: usize = 64;

/// One member's network, its structure and initial weights drawn from `seed`.
fn build(
    setup: ClassSetup,
    seed: u64,
    cfg: &PlaceModelConfig,
) -> Result<(Network, Vec<VarId>), PlaceModelError> {
    let arity = match cfg.unknown {
        UnknownCells::Marginalise => 2,
        UnknownCells::ThirdValue => 3,
    };
    let mut b = NetworkBuilder::new();
    let vars: Vec<VarId> = (0..NUM_CELLS).map(|_| b.variable(arity)).collect();
    let leaves: Vec<_> = vars
        .iter()
        .map(|&v| b.indicator(v))
        .collect::<Result<_, _>>()?;
    let mut roots = Vec::new();
    for c in 0..setup.num_classes() {
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ (0x9e37_79b9_7f4a_7c15u64.wrapping_mul(c as u64 + 1)));
        let mut views = Vec::with_capacity(NUM_VIEWS);
        for v in 0..NUM_VIEWS {
            let cells = &leaves[v * CELLS_PER_VIEW..(v + 1) * CELLS_PER_VIEW];
            let root = cfg
                .view
                .generate(&mut b, cells, cfg.view_outputs, &mut rng)?;
            b.name(root, format!("class{c}/view{v}"));
            views.push(root);
        }
        let root = cfg.top.generate(&mut b, &views, 1, &mut rng)?;
        b.name(root, format!("class{c}/root"));
        roots.push(root);
    }
    for r in roots {
        b.output(r, 0)?;
    }
    let mut net = b.build()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(1));
    net.randomize(&mut rng);
    Ok((net, vars))
}

#[cfg(test)]
mod tests {
    use super::*;
    use toponet_mapping::polar::CellState;

    fn grid(f: impl Fn(usize, usize) -> CellState) -> PolarGrid {
        let mut cells = Vec::with_capacity(NUM_CELLS);
        for a in 0..NUM_ANGLES {
            for r in 0..NUM_RINGS {
                cells.push(f(a, r));
            }
        }
        PolarGrid::try_from(cells).unwrap()
    }

    fn small() -> PlaceModelConfig {
        PlaceModelConfig {
            view: Dense {
                decompositions: 1,
                subsets: 2,
                mixtures: 2,
                input_mixtures: 2,
            },
            view_outputs: 2,
            top: Dense {
                decompositions: 1,
                subsets: 2,
                mixtures: 2,
                input_mixtures: 2,
            },
            ..PlaceModelConfig::default()
        }
    }

    #[test]
    fn learns_two_synthetic_room_shapes_and_round_trips() {
        // "Corridor": walls at ring 8 along east and west; "room": a wall ring at 15.
        let corridor = |s: usize| {
            grid(move |a, r| {
                let east_west = !(10..18).contains(&a) && !(38..46).contains(&a);
                if r == 8 && east_west || (r + s) % 17 == 0 {
                    CellState::Occupied
                } else if r < 8 || !east_west {
                    CellState::Free
                } else {
                    CellState::Unknown
                }
            })
        };
        let room = |s: usize| {
            grid(move |a, r| {
                if r == 15 || (a + s) % 23 == 0 && r > 3 {
                    CellState::Occupied
                } else if r < 15 {
                    CellState::Free
                } else {
                    CellState::Unknown
                }
            })
        };
        let grids: Vec<PolarGrid> = (0..8).flat_map(|s| [corridor(s), room(s)]).collect();
        let labels: Vec<usize> = (0..8).flat_map(|_| [1, 2]).collect();
        let refs: Vec<&PolarGrid> = grids.iter().collect();
        let mut m = PlaceModel::new(ClassSetup::Six, small()).unwrap();
        let cfg = TrainConfig {
            adam: AdamConfig {
                epochs: 15,
                batch_size: 8,
                learning_rate: 0.1,
                ..AdamConfig::default()
            },
            generative_iterations: 0,
            cell_dropout: 0.0,
            ..TrainConfig::default()
        };
        let hist = m.train(&refs, &labels, &cfg, &mut |_| {}).unwrap();
        assert!(
            hist.last().unwrap() > &hist[0],
            "training did not improve: {hist:?}"
        );
        assert_eq!(m.classify(&refs).unwrap(), labels);
        let back = PlaceModel::from_bytes(&m.to_bytes()).unwrap();
        assert_eq!(
            back.log_likelihoods(&refs).unwrap(),
            m.log_likelihoods(&refs).unwrap()
        );
        assert!(back.expect_setup(ClassSetup::Ten).is_err());
    }

    #[test]
    fn a_place_seen_from_several_points_gets_the_mean_of_their_values() {
        let m = PlaceModel::new(ClassSetup::Six, small()).unwrap();
        let g: Vec<PolarGrid> = (0..5)
            .map(|s| {
                grid(move |a, r| {
                    if (a * 7 + r * 3 + s) % 5 == 0 {
                        CellState::Occupied
                    } else if r < 12 {
                        CellState::Free
                    } else {
                        CellState::Unknown
                    }
                })
            })
            .collect();
        let each = m.log_likelihoods(&g.iter().collect::<Vec<_>>()).unwrap();
        assert_ne!(each[0], each[1], "distinct grids, distinct values");
        let places = vec![vec![&g[0]], vec![&g[1], &g[2], &g[3]], vec![&g[4], &g[0]]];
        let got = m.log_likelihoods_of_views(&places).unwrap();
        // One grid: exactly its own value.
        assert_eq!(got[0], each[0]);
        for c in 0..6 {
            let three = (each[1][c] + each[2][c] + each[3][c]) / 3.0;
            assert!((got[1][c] - three).abs() < 1e-12);
            let two = (each[4][c] + each[0][c]) / 2.0;
            assert!((got[2][c] - two).abs() < 1e-12);
        }
        assert!(m.log_likelihoods_of_views(&[vec![&g[0]], vec![]]).is_err());
    }

    /// A coarse expert adds `weight * log P'(g(c) | x)` to each class's
    /// value (its best class's for a class it has none for), over views
    /// as over single grids, and survives a round trip.
    #[test]
    fn a_coarse_expert_adds_its_posterior_of_each_class_group() {
        let g: Vec<PolarGrid> = (0..4)
            .map(|s| {
                grid(move |a, r| {
                    if (a * 5 + r * (s + 2)) % 7 == 0 {
                        CellState::Occupied
                    } else if r < 9 + s {
                        CellState::Free
                    } else {
                        CellState::Unknown
                    }
                })
            })
            .collect();
        let refs: Vec<&PolarGrid> = g.iter().collect();
        let fine = PlaceModel::new(ClassSetup::Ten, small()).unwrap();
        let six =
            PlaceModel::new(ClassSetup::Six, PlaceModelConfig { seed: 9, ..small() }).unwrap();
        let w = 1.5;
        let m = fine.clone().with_coarse(six.clone(), w).unwrap();
        assert_eq!(m.num_weights(), fine.num_weights() + six.num_weights());
        let f = fine.log_likelihoods(&refs).unwrap();
        let c = six.log_likelihoods(&refs).unwrap();
        let got = m.log_likelihoods(&refs).unwrap();
        // DW CR OF LO LAB BA AT KT MR UT into six's classes (None: the best).
        let groups = [
            Some(0),
            Some(1),
            Some(2),
            Some(2),
            None,
            Some(4),
            Some(5),
            None,
            None,
            Some(3),
        ];
        for s in 0..refs.len() {
            let z = c[s].iter().map(|x| x.exp()).sum::<f64>().ln();
            let best = c[s].iter().copied().fold(f64::NEG_INFINITY, f64::max);
            for (k, grp) in groups.iter().enumerate() {
                let lp = grp.map_or(best, |j| c[s][j]) - z;
                assert!(
                    (got[s][k] - (f[s][k] + w * lp)).abs() < 1e-9,
                    "grid {s} class {k}"
                );
            }
        }
        // Over views: the coarse term comes from the coarse model's own mean.
        let places = vec![vec![&g[0], &g[1]], vec![&g[2]]];
        let fv = fine.log_likelihoods_of_views(&places).unwrap();
        let cv = six.log_likelihoods_of_views(&places).unwrap();
        let gv = m.log_likelihoods_of_views(&places).unwrap();
        assert_eq!(gv[1], got[2], "one grid: its own value");
        let z = cv[0].iter().map(|x| x.exp()).sum::<f64>().ln();
        assert!((gv[0][2] - (fv[0][2] + w * (cv[0][2] - z))).abs() < 1e-9);
        // The values kept apart and joined are the same bits.
        let mut own = m.own_log_likelihoods_of_views(&places).unwrap();
        assert_eq!(own, fv, "its own values are the fine model's");
        let coarse_own = six.own_log_likelihoods_of_views(&places).unwrap();
        m.add_coarse_term(&mut own, &coarse_own).unwrap();
        assert_eq!(own, gv);
        let mut plain = fv.clone();
        fine.add_coarse_term(&mut plain, &coarse_own).unwrap();
        assert_eq!(plain, fv, "no expert, no term");
        assert!(m.add_coarse_term(&mut own, &coarse_own[..1]).is_err());
        assert!(
            m.add_coarse_term(&mut own, &fv).is_err(),
            "ten values as six"
        );
        // A round trip keeps it bit for bit; version 2 files still load.
        let back = PlaceModel::from_bytes(&m.to_bytes()).unwrap();
        assert_eq!(back.log_likelihoods(&refs).unwrap(), got);
        assert_eq!(
            back.coarse().map(|(c, w)| (c.setup(), w)),
            Some((ClassSetup::Six, w))
        );
        let mut v2 = fine.to_bytes();
        assert_eq!(v2.pop(), Some(0), "no coarse expert: flag 0 at the end");
        v2[8..12].copy_from_slice(&2u32.to_le_bytes());
        assert_eq!(
            PlaceModel::from_bytes(&v2)
                .unwrap()
                .log_likelihoods(&refs)
                .unwrap(),
            f
        );
        // Refused: bad weights, the same setup, nesting, a damaged coarse part.
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(fine.clone().with_coarse(six.clone(), bad).is_err(), "{bad}");
        }
        assert!(fine.clone().with_coarse(fine.clone(), 1.0).is_err());
        assert!(six.clone().with_coarse(m.clone(), 1.0).is_err());
        let b = m.to_bytes();
        assert!(PlaceModel::from_bytes(&b[..b.len() - 3]).is_err());
        let mut flag = fine.to_bytes();
        *flag.last_mut().unwrap() = 2;
        assert!(PlaceModel::from_bytes(&flag).is_err());
    }

    #[test]
    fn corrupt_files_and_bad_cells_are_errors() {
        let m = PlaceModel::new(ClassSetup::Six, small()).unwrap();
        let b = m.to_bytes();
        assert!(PlaceModel::from_bytes(&b[..b.len() - 1]).is_err());
        let mut c = b.clone();
        c.push(0);
        assert!(PlaceModel::from_bytes(&c).is_err());
        let mut c = b.clone();
        c[8] ^= 0xff;
        assert!(PlaceModel::from_bytes(&c).is_err());
        assert!(m.log_likelihoods_of_cells(&[vec![0; 10]]).is_err());
        assert!(m.log_likelihoods_of_cells(&[vec![7; NUM_CELLS]]).is_err());
        let g = grid(|_, _| CellState::Free);
        assert!(m.classify_with_prior(&[vec![&g]], &[0.0; 3]).is_err());
        let mut m = m;
        let views: Vec<&[PolarGrid]> = vec![std::slice::from_ref(&g), &[]];
        let err = m
            .train_views(&views, &[0, 1], &TrainConfig::default(), &mut |_| {})
            .unwrap_err();
        assert!(err.to_string().contains("sample 1 has no grid"), "{err}");
        let one: Vec<&[PolarGrid]> = vec![std::slice::from_ref(&g)];
        for eps in [-0.1, 1.0, f64::NAN] {
            let cfg = TrainConfig {
                label_smoothing: eps,
                ..TrainConfig::default()
            };
            let err = m.train_views(&one, &[0], &cfg, &mut |_| {}).unwrap_err();
            assert!(err.to_string().contains("label smoothing"), "{err}");
        }
    }

    /// An ensemble is its members: each trains exactly as a single model
    /// with its seed would, and the place values are their mean.
    #[test]
    fn an_ensemble_is_the_mean_of_its_members() {
        let grids: Vec<PolarGrid> = (0..12)
            .map(|s| {
                grid(move |a, r| {
                    if (a * (s + 1) + r) % 7 == 0 {
                        CellState::Occupied
                    } else if r < 10 + s % 5 {
                        CellState::Free
                    } else {
                        CellState::Unknown
                    }
                })
            })
            .collect();
        let labels: Vec<usize> = (0..12).map(|i| i % 3).collect();
        let refs: Vec<&PolarGrid> = grids.iter().collect();
        let cfg = TrainConfig {
            adam: AdamConfig {
                epochs: 2,
                batch_size: 4,
                seed: 5,
                ..AdamConfig::default()
            },
            ..TrainConfig::default()
        };
        let single = |seed: u64| {
            let mut m =
                PlaceModel::new(ClassSetup::Six, PlaceModelConfig { seed, ..small() }).unwrap();
            let mut c = cfg;
            c.adam.seed = cfg.adam.seed + (seed - 3);
            m.train(&refs, &labels, &c, &mut |_| {}).unwrap();
            m.log_likelihoods(&refs).unwrap()
        };
        let (a, b) = (single(3), single(4));
        let mut ens = PlaceModel::new(
            ClassSetup::Six,
            PlaceModelConfig {
                seed: 3,
                members: 2,
                ..small()
            },
        )
        .unwrap();
        let mut last = 0;
        ens.train(&refs, &labels, &cfg, &mut |p| {
            assert!(p.step >= last && p.step <= p.total_steps);
            last = p.step;
        })
        .unwrap();
        assert_eq!(last, 2 * 2 * 3, "two members, two epochs of three batches");
        let e = ens.log_likelihoods(&refs).unwrap();
        for s in 0..refs.len() {
            for c in 0..6 {
                assert_eq!(e[s][c], (a[s][c] + b[s][c]) / 2.0);
            }
        }
        assert_ne!(a, b);
        let back = PlaceModel::from_bytes(&ens.to_bytes()).unwrap();
        assert_eq!(back.log_likelihoods(&refs).unwrap(), e);
        assert_eq!(back.config().members, 2);
        assert!(
            PlaceModel::new(
                ClassSetup::Six,
                PlaceModelConfig {
                    members: 0,
                    ..small()
                }
            )
            .is_err()
        );
    }

    /// Dropout hides a cell as the place model sees an unobserved one, in
    /// either encoding: with every cell hidden, training on any grids is
    /// training on unknown grids.
    #[test]
    fn hidden_cells_enter_training_as_unknown_cells_do() {
        let grids: Vec<PolarGrid> = (0..6)
            .map(|s| {
                grid(move |a, r| {
                    if (a + 3 * s + r) % 5 == 0 {
                        CellState::Occupied
                    } else {
                        CellState::Free
                    }
                })
            })
            .collect();
        let labels: Vec<usize> = (0..6).map(|i| i % 3).collect();
        let blank = vec![PolarGrid::unknown(); grids.len()];
        for unknown in [UnknownCells::Marginalise, UnknownCells::ThirdValue] {
            let trained = |on: &[PolarGrid], cell_dropout: f64| {
                let mut m =
                    PlaceModel::new(ClassSetup::Six, PlaceModelConfig { unknown, ..small() })
                        .unwrap();
                let cfg = TrainConfig {
                    adam: AdamConfig {
                        epochs: 1,
                        batch_size: 64,
                        ..AdamConfig::default()
                    },
                    cell_dropout,
                    ..TrainConfig::default()
                };
                let refs: Vec<&PolarGrid> = on.iter().collect();
                m.train(&refs, &labels, &cfg, &mut |_| {}).unwrap();
                m.log_likelihoods(&grids.iter().collect::<Vec<_>>())
                    .unwrap()
            };
            let hidden = trained(&grids, 1.0);
            assert_eq!(hidden, trained(&blank, 0.0), "{unknown:?}");
            assert_ne!(
                hidden,
                trained(&grids, 0.0),
                "{unknown:?}: training saw nothing"
            );
        }
    }

    /// Files of format 1 (one network, no member count) still load.
    #[test]
    fn a_format_1_file_loads_as_one_member() {
        let m = PlaceModel::new(ClassSetup::Ten, small()).unwrap();
        let b = m.to_bytes();
        // Header: magic 8, version 4, classes 1, unknown 1, cells 4, seed 8,
        // nine u32 shape fields; then the member count.
        let at = 8 + 4 + 1 + 1 + 4 + 8 + 9 * 4;
        let mut v1 = b[..at].to_vec();
        v1[8..12].copy_from_slice(&1u32.to_le_bytes());
        // Version 1 also lacks version 3's coarse-expert flag (0, last).
        v1.extend_from_slice(&b[at + 4..b.len() - 1]);
        let back = PlaceModel::from_bytes(&v1).unwrap();
        let g = grid(|a, r| {
            if a == r {
                CellState::Occupied
            } else {
                CellState::Free
            }
        });
        assert_eq!(
            back.log_likelihoods(&[&g]).unwrap(),
            m.log_likelihoods(&[&g]).unwrap()
        );
        let mut bad = b.clone();
        bad[at..at + 4].copy_from_slice(&0u32.to_le_bytes());
        assert!(PlaceModel::from_bytes(&bad).is_err());
    }

    /// A strong prior overrides weak likelihoods; a uniform one changes
    /// nothing.
    #[test]
    fn class_prior_shifts_the_decision() {
        let m = PlaceModel::new(ClassSetup::Six, small()).unwrap();
        let g = grid(|a, r| {
            if (a + r) % 3 == 0 {
                CellState::Occupied
            } else {
                CellState::Free
            }
        });
        let plain = m.classify(&[&g]).unwrap();
        assert_eq!(
            plain,
            m.classify_with_prior(&[vec![&g]], &[0.0; 6]).unwrap()
        );
        let other = (plain[0] + 1) % 6;
        let mut prior = vec![-1e6; 6];
        prior[other] = 0.0;
        assert_eq!(
            m.classify_with_prior(&[vec![&g]], &prior).unwrap(),
            vec![other]
        );
        let p = PlaceModel::log_prior_of(ClassSetup::Six, &[0, 0, 0, 1]);
        let total: f64 = p.iter().map(|x| x.exp()).sum();
        assert!((total - 1.0).abs() < 1e-12 && p[0] > p[1] && p[1] > p[2]);
    }
}
