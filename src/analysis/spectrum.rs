//! Single-sided amplitude spectra of residual vibration (rustfft).

use super::{AnalysisError, Output};
use crate::simulate::Trajectory;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex;
use serde::{Deserialize, Serialize};

/// The taper applied before the FFT.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Window {
    /// Periodic Hann, `w_n = (1 - cos(2π n / N)) / 2`; coherent gain 1/2.
    #[default]
    Hann,
    /// No taper; coherent gain 1.
    Rectangular,
}

impl Window {
    /// The `n` window weights.
    pub fn weights(self, n: usize) -> Vec<f64> {
        match self {
            Window::Hann => (0..n)
                .map(|i| 0.5 * (1.0 - (std::f64::consts::TAU * i as f64 / n as f64).cos()))
                .collect(),
            Window::Rectangular => vec![1.0; n],
        }
    }
}

/// A single-sided amplitude spectrum: a sinusoid `A sin(2π f t + φ)` whose frequency falls on
/// a bin shows as a peak of height `A` at `f` (the window's coherent gain is divided out); the
/// DC bin is the mean.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Spectrum {
    /// Bin frequencies `k / (L Δt)` \[Hz\], `k = 0 … L/2` for an FFT of length `L`.
    pub frequencies: Vec<f64>,
    /// Amplitudes, in the unit of the signal.
    pub amplitudes: Vec<f64>,
    /// Sampling interval `Δt` \[s\].
    pub sample_interval: f64,
    /// Number of signal samples (before zero padding).
    pub samples: usize,
    /// The taper.
    pub window: Window,
}

impl Spectrum {
    /// Frequency resolution of the record, `1 / (N Δt)` \[Hz\] (zero padding interpolates between
    /// bins but does not refine this).
    pub fn resolution(&self) -> f64 {
        1.0 / (self.samples as f64 * self.sample_interval)
    }

    /// The largest amplitude and its frequency, `(f, A)`, excluding the DC bin.
    pub fn peak(&self) -> (f64, f64) {
        self.frequencies.iter().zip(&self.amplitudes).skip(1).fold(
            (f64::NAN, 0.0),
            |best, (&f, &a)| {
                if a > best.1 { (f, a) } else { best }
            },
        )
    }

    /// The amplitude at frequency `f`, interpolated linearly between bins (0 outside).
    pub fn amplitude_at(&self, f: f64) -> f64 {
        let df = self.frequencies.get(1).copied().unwrap_or(0.0);
        if df <= 0.0 || f < 0.0 {
            return 0.0;
        }
        let x = f / df;
        let i = x.floor() as usize;
        if i + 1 >= self.amplitudes.len() {
            return self
                .amplitudes
                .last()
                .copied()
                .filter(|_| i + 1 == self.amplitudes.len())
                .unwrap_or(0.0);
        }
        let s = x - i as f64;
        (1.0 - s) * self.amplitudes[i] + s * self.amplitudes[i + 1]
    }
}

/// The single-sided amplitude spectrum of `signal` sampled every `dt` seconds, tapered by
/// `window` and zero-padded to `fft_length` (at least `signal.len()`; `None` for no padding).
///
/// Scaling: with `W = Σ w_n`, the amplitude of bin `k` is `2 |X_k| / W` for `0 < k < L/2` and
/// `|X_k| / W` at DC and (for even `L`) at Nyquist, so a bin-centred sinusoid of amplitude `A`
/// gives exactly `A` (Hann leaks it into the two neighbouring bins at `A/2`).
pub fn amplitude_spectrum(
    signal: &[f64],
    dt: f64,
    window: Window,
    fft_length: Option<usize>,
) -> Result<Spectrum, AnalysisError> {
    let n = signal.len();
    if n < 2 {
        return Err(AnalysisError::InvalidOption {
            name: "number of samples",
            value: n.to_string(),
        });
    }
    if !(dt.is_finite() && dt > 0.0) {
        return Err(AnalysisError::InvalidOption {
            name: "sample interval",
            value: dt.to_string(),
        });
    }
    let l = fft_length.unwrap_or(n);
    if l < n {
        return Err(AnalysisError::InvalidOption {
            name: "fft length (shorter than the signal)",
            value: l.to_string(),
        });
    }
    let w = window.weights(n);
    let gain: f64 = w.iter().sum();
    let mut buffer: Vec<Complex<f64>> = signal
        .iter()
        .zip(&w)
        .map(|(s, w)| Complex::new(s * w, 0.0))
        .chain(std::iter::repeat_n(Complex::new(0.0, 0.0), l - n))
        .collect();
    FftPlanner::new().plan_fft_forward(l).process(&mut buffer);
    let half = l / 2;
    let amplitudes = (0..=half)
        .map(|k| {
            let single = if k == 0 || (l.is_multiple_of(2) && k == half) {
                1.0
            } else {
                2.0
            };
            single * buffer[k].norm() / gain
        })
        .collect();
    let frequencies = (0..=half).map(|k| k as f64 / (l as f64 * dt)).collect();
    Ok(Spectrum {
        frequencies,
        amplitudes,
        sample_interval: dt,
        samples: n,
        window,
    })
}

/// The amplitude spectrum of `output` over `[from, from + duration)`, sampled at `samples`
/// uniform times `from + j·duration/samples` from the trajectory's dense output (so a window
/// holding a whole number of periods is sampled exactly periodically).
///
/// The output is checked against the trajectory's state first ([`Output::validate`]).
#[allow(clippy::too_many_arguments)]
pub fn residual_spectrum(
    trajectory: &Trajectory,
    output: &Output,
    parameters: &[f64],
    from: f64,
    duration: f64,
    samples: usize,
    window: Window,
    fft_length: Option<usize>,
) -> Result<Spectrum, AnalysisError> {
    if !(duration.is_finite() && duration > 0.0) {
        return Err(AnalysisError::InvalidOption {
            name: "spectrum window duration",
            value: duration.to_string(),
        });
    }
    let n = trajectory.validate()?;
    if !trajectory.times.is_empty() {
        output.validate(n)?;
    }
    let dt = duration / samples.max(1) as f64;
    let signal: Vec<f64> = (0..samples)
        .map(|j| {
            let t = from + dt * j as f64;
            output.evaluate(trajectory.state(t).as_slice(), parameters)
        })
        .collect();
    amplitude_spectrum(&signal, dt, window, fft_length)
}
