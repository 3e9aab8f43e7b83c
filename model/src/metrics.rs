//! Accuracies, their mean and standard deviation, and confusion matrices.

/// Mean and (population) standard deviation of a set of figures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeanStd {
    /// Arithmetic mean (NaN for no figures).
    pub mean: f64,
    /// Standard deviation over the figures (0 for one figure).
    pub std: f64,
}

impl MeanStd {
    /// Mean and standard deviation of `xs`.
    pub fn of(xs: &[f64]) -> MeanStd {
        if xs.is_empty() {
            return MeanStd {
                mean: f64::NAN,
                std: f64::NAN,
            };
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        MeanStd {
            mean,
            std: var.sqrt(),
        }
    }
}

/// Share of `predicted[i] == truth[i]` over the pairs whose truth is known.
pub fn accuracy(predicted: &[usize], truth: &[Option<usize>]) -> Option<f64> {
    let mut n = 0usize;
    let mut ok = 0usize;
    for (p, t) in predicted.iter().zip(truth) {
        if let Some(t) = t {
            n += 1;
            ok += (p == t) as usize;
        }
    }
    (n > 0).then(|| ok as f64 / n as f64)
}

/// Index of the largest value (the first on ties; NaN never wins; 0 for an
/// empty or all-`-inf` row): the decision rule of every classifier here.
pub fn argmax(row: &[f64]) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (k, &p) in row.iter().enumerate() {
        if p > best.1 {
            best = (k, p);
        }
    }
    best.0
}

/// A confusion matrix: `counts[truth][predicted]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Confusion {
    /// `counts[truth][predicted]`.
    pub counts: Vec<Vec<usize>>,
}

impl Confusion {
    /// An empty matrix for `n` classes.
    pub fn new(n: usize) -> Self {
        Confusion {
            counts: vec![vec![0; n]; n],
        }
    }

    /// Adds pairs whose truth is known; out-of-range classes are ignored.
    pub fn add(&mut self, predicted: &[usize], truth: &[Option<usize>]) {
        let n = self.counts.len();
        for (&p, t) in predicted.iter().zip(truth) {
            if let Some(t) = *t
                && t < n
                && p < n
            {
                self.counts[t][p] += 1;
            }
        }
    }

    /// Adds the counts of `other` (a matrix of the same size).
    pub fn merge(&mut self, other: &Confusion) {
        for (row, o) in self.counts.iter_mut().zip(&other.counts) {
            for (a, b) in row.iter_mut().zip(o) {
                *a += b;
            }
        }
    }

    /// Share of the diagonal.
    pub fn accuracy(&self) -> f64 {
        let total: usize = self.counts.iter().flatten().sum();
        let diag: usize = (0..self.counts.len()).map(|i| self.counts[i][i]).sum();
        diag as f64 / total.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_and_accuracy() {
        let m = MeanStd::of(&[0.5, 1.0]);
        assert!((m.mean - 0.75).abs() < 1e-12 && (m.std - 0.25).abs() < 1e-12);
        assert_eq!(accuracy(&[1, 2, 3], &[Some(1), None, Some(0)]), Some(0.5));
        assert_eq!(accuracy(&[1], &[None]), None);
        let mut c = Confusion::new(3);
        c.add(&[0, 1, 1], &[Some(0), Some(2), None]);
        assert_eq!(c.counts[2][1], 1);
        assert!((c.accuracy() - 0.5).abs() < 1e-12);
        let mut d = Confusion::new(3);
        d.add(&[2, 2], &[Some(2), Some(0)]);
        d.merge(&c);
        assert_eq!(d.counts[2][1], 1);
        assert_eq!(d.counts[2][2], 1);
        assert_eq!(d.counts[0][2], 1);
        assert_eq!(d.counts[0][0], 1);
        assert_eq!(d.counts.iter().flatten().sum::<usize>(), 4);
    }
}
