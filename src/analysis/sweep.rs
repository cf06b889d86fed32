//! Parameter studies: one- and two-parameter sweeps and Monte Carlo, in parallel with rayon.
//!
//! Every evaluation gets its own copy of the evaluator: [`crate::problem::Problem`] (and so a
//! [`super::PlanCommand`]) holds `RefCell` caches and is not `Sync`, so an evaluator is cloned
//! once per rayon job from a template behind a mutex instead of being shared. Results come back
//! in input order whatever the number of threads, and Monte Carlo samples are all drawn, in
//! order, from one seeded ChaCha8 stream before any evaluation runs, so a run is reproducible
//! bit for bit.

use super::{AnalysisError, Evaluator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// `nominal` with entry `index` replaced by `value`; [`AnalysisError::ParameterIndex`] when
/// `index` is not an entry of `nominal`.
pub fn with_parameter(
    nominal: &[f64],
    index: usize,
    value: f64,
) -> Result<Vec<f64>, AnalysisError> {
    check_index(nominal.len(), index)?;
    let mut p = nominal.to_vec();
    p[index] = value;
    Ok(p)
}

/// A progress counter on stderr for long runs: `label: done/total`, redrawn in place about
/// twenty times per run, and a newline at the end.
#[derive(Debug)]
pub struct Progress {
    label: String,
    total: usize,
    done: AtomicUsize,
    enabled: bool,
}

impl Progress {
    /// A counter that prints.
    pub fn new(label: impl Into<String>, total: usize) -> Self {
        Self {
            label: label.into(),
            total,
            done: AtomicUsize::new(0),
            enabled: true,
        }
    }

    /// A counter that only counts.
    pub fn silent(total: usize) -> Self {
        Self {
            enabled: false,
            ..Self::new("", total)
        }
    }

    /// Evaluations completed so far.
    pub fn done(&self) -> usize {
        self.done.load(Ordering::Relaxed)
    }

    /// Counts one evaluation.
    pub fn tick(&self) {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        if !self.enabled {
            return;
        }
        let stride = (self.total / 20).max(1);
        if done.is_multiple_of(stride) || done == self.total {
            let mut err = std::io::stderr().lock();
            let _ = write!(err, "\r  {}: {done}/{}", self.label, self.total);
            if done == self.total {
                let _ = writeln!(err);
            }
            let _ = err.flush();
        }
    }
}

fn check_index(parameters: usize, index: usize) -> Result<(), AnalysisError> {
    if index < parameters {
        Ok(())
    } else {
        Err(AnalysisError::ParameterIndex { index, parameters })
    }
}

/// Evaluates `metric(evaluator, p)` in parallel for `p` = the nominal parameters with entry
/// `index` set to each of `values`. Results are in the order of `values`.
///
/// # Errors
/// [`AnalysisError::ParameterIndex`], or the first failed evaluation as
/// [`AnalysisError::Sample`].
pub fn sweep<E, R, F>(
    evaluator: &E,
    index: usize,
    values: &[f64],
    progress: Option<&Progress>,
    metric: F,
) -> Result<Vec<R>, AnalysisError>
where
    E: Evaluator + Clone + Send,
    R: Send,
    F: Fn(&E, &[f64]) -> Result<R, AnalysisError> + Sync,
{
    let nominal = evaluator.nominal_parameters();
    check_index(nominal.len(), index)?;
    let points: Vec<Vec<f64>> = values
        .iter()
        .map(|&v| with_parameter(&nominal, index, v))
        .collect::<Result<_, _>>()?;
    evaluate_all(evaluator, &points, progress, &metric)
}

/// Evaluates `metric(evaluator, p)` in parallel at each parameter vector `p` of `points` (each
/// of the evaluator's length). Results are in the order of `points`, whatever the number of
/// threads: the building block of [`sweep`] and [`monte_carlo`], public so that a distributed
/// run can evaluate its share of the samples of [`monte_carlo_points`] exactly as the serial
/// run does.
///
/// # Errors
/// [`AnalysisError::DimensionMismatch`] for a point of the wrong length, or the first failed
/// evaluation as [`AnalysisError::Sample`].
pub fn evaluate_points<E, R, F>(
    evaluator: &E,
    points: &[Vec<f64>],
    progress: Option<&Progress>,
    metric: F,
) -> Result<Vec<R>, AnalysisError>
where
    E: Evaluator + Clone + Send,
    R: Send,
    F: Fn(&E, &[f64]) -> Result<R, AnalysisError> + Sync,
{
    let parameters = evaluator.nominal_parameters().len();
    if let Some(p) = points.iter().find(|p| p.len() != parameters) {
        return Err(AnalysisError::DimensionMismatch {
            what: "parameter vector",
            expected: parameters,
            found: p.len(),
        });
    }
    evaluate_all(evaluator, points, progress, &metric)
}

/// Evaluates `metric` at each parameter vector of `points`, in parallel, in order.
fn evaluate_all<E, R, F>(
    evaluator: &E,
    points: &[Vec<f64>],
    progress: Option<&Progress>,
    metric: &F,
) -> Result<Vec<R>, AnalysisError>
where
    E: Evaluator + Clone + Send,
    R: Send,
    F: Fn(&E, &[f64]) -> Result<R, AnalysisError> + Sync,
{
    let template = Mutex::new(evaluator.clone());
    points
        .par_iter()
        .enumerate()
        .map_init(
            || {
                template
                    .lock()
                    .unwrap_or_else(|poisoned| poisoned.into_inner())
                    .clone()
            },
            |ev, (i, p)| {
                let result = metric(ev, p).map_err(|e| AnalysisError::Sample {
                    index: i,
                    parameters: p.clone(),
                    source: Box::new(e),
                });
                if let Some(progress) = progress {
                    progress.tick();
                }
                result
            },
        )
        .collect()
}

/// Results of a two-parameter sweep, row-major: `values[i * b_values.len() + j]` is at
/// `(a_values[i], b_values[j])`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Grid<R> {
    /// Index of the first parameter.
    pub a_index: usize,
    /// Values of the first parameter (rows).
    pub a_values: Vec<f64>,
    /// Index of the second parameter.
    pub b_index: usize,
    /// Values of the second parameter (columns).
    pub b_values: Vec<f64>,
    /// Results, row-major.
    pub values: Vec<R>,
}

impl<R> Grid<R> {
    /// The result at row `i`, column `j`.
    pub fn get(&self, i: usize, j: usize) -> &R {
        &self.values[i * self.b_values.len() + j]
    }
}

/// [`sweep`] over the grid `a_values × b_values` of parameters `a` and `b`.
pub fn sweep_grid<E, R, F>(
    evaluator: &E,
    (a, a_values): (usize, &[f64]),
    (b, b_values): (usize, &[f64]),
    progress: Option<&Progress>,
    metric: F,
) -> Result<Grid<R>, AnalysisError>
where
    E: Evaluator + Clone + Send,
    R: Send,
    F: Fn(&E, &[f64]) -> Result<R, AnalysisError> + Sync,
{
    let nominal = evaluator.nominal_parameters();
    check_index(nominal.len(), a)?;
    check_index(nominal.len(), b)?;
    if a == b {
        return Err(AnalysisError::InvalidOption {
            name: "grid parameters (must differ)",
            value: format!("{a} and {b}"),
        });
    }
    let mut points = Vec::with_capacity(a_values.len() * b_values.len());
    for &va in a_values {
        for &vb in b_values {
            let mut p = nominal.clone();
            p[a] = va;
            p[b] = vb;
            points.push(p);
        }
    }
    let values = evaluate_all(evaluator, &points, progress, &metric)?;
    Ok(Grid {
        a_index: a,
        a_values: a_values.to_vec(),
        b_index: b,
        b_values: b_values.to_vec(),
        values,
    })
}

/// A parameter distribution for Monte Carlo.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Distribution {
    /// Uniform on `[low, high]`.
    Uniform {
        /// Lower bound.
        low: f64,
        /// Upper bound.
        high: f64,
    },
    /// Normal (Gaussian), by the Box–Muller transform.
    Normal {
        /// Mean.
        mean: f64,
        /// Standard deviation, non-negative.
        std_dev: f64,
    },
}

impl Distribution {
    fn validate(&self) -> Result<(), AnalysisError> {
        let ok = match *self {
            Distribution::Uniform { low, high } => {
                low.is_finite() && high.is_finite() && low <= high
            }
            Distribution::Normal { mean, std_dev } => {
                mean.is_finite() && std_dev.is_finite() && std_dev >= 0.0
            }
        };
        if ok {
            Ok(())
        } else {
            Err(AnalysisError::InvalidOption {
                name: "distribution",
                value: format!("{self:?}"),
            })
        }
    }

    /// One draw.
    pub fn sample<G: Rng>(&self, rng: &mut G) -> f64 {
        match *self {
            Distribution::Uniform { low, high } => low + (high - low) * rng.random::<f64>(),
            Distribution::Normal { mean, std_dev } => {
                // Box–Muller; 1 - U avoids ln(0).
                let u1: f64 = 1.0 - rng.random::<f64>();
                let u2: f64 = rng.random::<f64>();
                mean + std_dev * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            }
        }
    }
}

/// Options of [`monte_carlo`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MonteCarloOptions {
    /// Number of samples, at least 1 (default 1000).
    pub samples: usize,
    /// Seed of the ChaCha8 stream (default 2015). The same seed gives every plan the same
    /// parameter samples (common random numbers).
    pub seed: u64,
    /// Percentiles to report, in `[0, 100]` (default 50, 90, 95, 99).
    pub percentiles: Vec<f64>,
}

impl Default for MonteCarloOptions {
    fn default() -> Self {
        Self {
            samples: 1000,
            seed: 2015,
            percentiles: vec![50.0, 90.0, 95.0, 99.0],
        }
    }
}

/// Result of [`monte_carlo`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MonteCarlo {
    /// The options it ran with.
    pub options: MonteCarloOptions,
    /// The sampled parameter vectors, in draw order.
    pub parameters: Vec<Vec<f64>>,
    /// The metric of each sample.
    pub values: Vec<f64>,
    /// Mean of the metric.
    pub mean: f64,
    /// Sample standard deviation (`N - 1`).
    pub std_dev: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// `(p, value)` for each requested percentile `p`, linear interpolation between order
    /// statistics (rank `p/100 · (N - 1)`).
    pub percentiles: Vec<(f64, f64)>,
}

/// Percentile `p ∈ [0, 100]` of `sorted` (ascending), interpolating linearly between order
/// statistics.
pub(crate) fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (p / 100.0).clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = rank.floor() as usize;
    let hi = rank.ceil() as usize;
    sorted[lo] + (rank - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The parameter vectors that [`monte_carlo`] evaluates, in draw order: `nominal` with each
/// `(index, distribution)` of `distributions` drawn, sample by sample and parameter by parameter
/// in the order given, from one ChaCha8 stream seeded with `options.seed`.
///
/// # Errors
/// [`AnalysisError::InvalidOption`] for no samples or a bad distribution,
/// [`AnalysisError::ParameterIndex`] for an index outside `nominal`.
pub fn monte_carlo_points(
    nominal: &[f64],
    distributions: &[(usize, Distribution)],
    options: &MonteCarloOptions,
) -> Result<Vec<Vec<f64>>, AnalysisError> {
    if options.samples == 0 {
        return Err(AnalysisError::InvalidOption {
            name: "samples",
            value: "0".into(),
        });
    }
    for (index, d) in distributions {
        check_index(nominal.len(), *index)?;
        d.validate()?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    Ok((0..options.samples)
        .map(|_| {
            let mut p = nominal.to_vec();
            for (index, d) in distributions {
                p[*index] = d.sample(&mut rng);
            }
            p
        })
        .collect())
}

/// Monte Carlo over parameter distributions: the nominal parameters with each `(index,
/// distribution)` of `distributions` drawn independently, `metric` evaluated for every sample in
/// parallel. Samples are drawn in order (sample by sample, parameter by parameter in the order
/// given) from a ChaCha8 stream seeded with `options.seed`.
///
/// # Errors
/// [`AnalysisError::ParameterIndex`], [`AnalysisError::InvalidOption`] (no samples, a bad
/// distribution or percentile), or the first failed evaluation as [`AnalysisError::Sample`].
pub fn monte_carlo<E, F>(
    evaluator: &E,
    distributions: &[(usize, Distribution)],
    options: &MonteCarloOptions,
    progress: Option<&Progress>,
    metric: F,
) -> Result<MonteCarlo, AnalysisError>
where
    E: Evaluator + Clone + Send,
    F: Fn(&E, &[f64]) -> Result<f64, AnalysisError> + Sync,
{
    if let Some(&p) = options
        .percentiles
        .iter()
        .find(|p| !(p.is_finite() && (0.0..=100.0).contains(*p)))
    {
        return Err(AnalysisError::InvalidOption {
            name: "percentile",
            value: p.to_string(),
        });
    }
    let points = monte_carlo_points(&evaluator.nominal_parameters(), distributions, options)?;
    let values = evaluate_all(evaluator, &points, progress, &metric)?;
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    let mut sorted = values.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(MonteCarlo {
        options: options.clone(),
        parameters: points,
        mean,
        std_dev: var.sqrt(),
        min: sorted[0],
        max: sorted[sorted.len() - 1],
        percentiles: options
            .percentiles
            .iter()
            .map(|&p| (p, percentile(&sorted, p)))
            .collect(),
        values,
    })
}

/// The insensitivity band of a sweep: the interval of parameter values around `center` over
/// which `residuals ≤ threshold`, with its ends located by linear interpolation between sweep
/// points. `values` must increase. `None` if the residual at the sweep point nearest `center`
/// already exceeds the threshold. An end equal to the first or last sweep value means the band
/// reaches (and may extend beyond) the sweep.
pub fn insensitivity_band(
    values: &[f64],
    residuals: &[f64],
    threshold: f64,
    center: f64,
) -> Option<(f64, f64)> {
    if values.is_empty() || values.len() != residuals.len() {
        return None;
    }
    let c = values
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - center).abs().total_cmp(&(b.1 - center).abs()))
        .map(|(i, _)| i)?;
    if residuals[c] > threshold {
        return None;
    }
    let crossing = |i: usize, j: usize| {
        // Linear interpolation of the threshold crossing between points i (inside) and j.
        let (ri, rj) = (residuals[i], residuals[j]);
        let s = if rj != ri {
            ((threshold - ri) / (rj - ri)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        values[i] + s * (values[j] - values[i])
    };
    let mut lo = c;
    while lo > 0 && residuals[lo - 1] <= threshold {
        lo -= 1;
    }
    let low = if lo == 0 {
        values[0]
    } else {
        crossing(lo, lo - 1)
    };
    let mut hi = c;
    while hi + 1 < values.len() && residuals[hi + 1] <= threshold {
        hi += 1;
    }
    let high = if hi + 1 == values.len() {
        values[hi]
    } else {
        crossing(hi, hi + 1)
    };
    Some((low, high))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 50.0), 3.0);
        assert_eq!(percentile(&v, 100.0), 5.0);
        assert!((percentile(&v, 90.0) - 4.6).abs() < 1e-12);
    }

    #[test]
    fn band_interpolates_crossings() {
        let k = [0.0, 1.0, 2.0, 3.0, 4.0];
        let r = [4.0, 2.0, 0.0, 2.0, 4.0];
        let (lo, hi) = insensitivity_band(&k, &r, 1.0, 2.0).unwrap();
        assert!((lo - 1.5).abs() < 1e-12 && (hi - 2.5).abs() < 1e-12);
        assert!(insensitivity_band(&k, &r, 1.0, 0.0).is_none());
    }

    #[test]
    fn monte_carlo_points_are_the_seeded_draws() {
        let d = [(
            1,
            Distribution::Uniform {
                low: 0.5,
                high: 1.5,
            },
        )];
        let options = MonteCarloOptions {
            samples: 5,
            seed: 3,
            ..Default::default()
        };
        let points = monte_carlo_points(&[2.0, 1.0], &d, &options).expect("valid");
        // The same stream, drawn by hand: entry 0 keeps its nominal value.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for p in &points {
            assert_eq!(p[0], 2.0);
            assert_eq!(p[1], d[0].1.sample(&mut rng));
        }
        assert_eq!(
            points,
            monte_carlo_points(&[2.0, 1.0], &d, &options).unwrap()
        );
        let none = MonteCarloOptions {
            samples: 0,
            ..options.clone()
        };
        assert!(monte_carlo_points(&[2.0, 1.0], &d, &none).is_err());
        assert!(monte_carlo_points(&[2.0], &d, &options).is_err());
    }

    #[test]
    fn uniform_and_normal_moments() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let u = Distribution::Uniform {
            low: 0.6,
            high: 1.4,
        };
        let n = Distribution::Normal {
            mean: 1.0,
            std_dev: 0.1,
        };
        let xs: Vec<f64> = (0..20000).map(|_| u.sample(&mut rng)).collect();
        assert!(xs.iter().all(|x| (0.6..=1.4).contains(x)));
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!((mean - 1.0).abs() < 0.01);
        let ys: Vec<f64> = (0..20000).map(|_| n.sample(&mut rng)).collect();
        let mean = ys.iter().sum::<f64>() / ys.len() as f64;
        let sd = (ys.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / ys.len() as f64).sqrt();
        assert!((mean - 1.0).abs() < 0.005 && (sd - 0.1).abs() < 0.005);
    }
}
