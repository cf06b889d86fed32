//! Classical input shapers (Singer & Seering 1990) and shaped rest-to-rest references.
//!
//! A shaper is a sequence of impulses `A_i δ(t - t_i)` with `Σ A_i = 1`. Convolved with any
//! command, it multiplies the residual vibration of a mode `(ω, ζ)` by
//! `V(ω, ζ) = e^{-ζω t_N} |Σ A_i e^{(ζω + i ω_d) t_i}|`, `ω_d = ω √(1 - ζ²)`:
//!
//! * **ZV** (zero vibration): two impulses, `V(ω₀) = 0`; `A = [1, K] / (1 + K)`,
//!   `t = [0, π/ω_d]`, `K = exp(-ζπ/√(1 - ζ²))`.
//! * **ZVD** (zero vibration and derivative): three impulses, `V(ω₀) = 0` and `∂V/∂ω (ω₀) = 0`;
//!   `A = [1, 2K, K²] / (1 + K)²`, `t = [0, π/ω_d, 2π/ω_d]`.
//!
//! Undamped, the shapers last half a period (ZV) and a whole period (ZVD) of the design mode.
//!
//! Reference: N. C. Singer, W. P. Seering, *Preshaping command inputs to reduce system
//! vibration*, J. Dyn. Sys., Meas., Control 112 (1990) 76–82.

use super::AnalysisError;
use rustfft::num_complex::Complex;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// An impulse sequence `Σ A_i δ(t - t_i)`, `Σ A_i = 1`, `t_0 = 0`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Shaper {
    /// Impulse amplitudes `A_i`.
    pub amplitudes: Vec<f64>,
    /// Impulse times `t_i` \[s\], increasing from 0.
    pub times: Vec<f64>,
}

fn check_mode(omega: f64, zeta: f64) -> Result<(f64, f64), AnalysisError> {
    if !(omega.is_finite() && omega > 0.0) {
        return Err(AnalysisError::InvalidOption {
            name: "shaper frequency ω",
            value: omega.to_string(),
        });
    }
    if !(zeta.is_finite() && (0.0..1.0).contains(&zeta)) {
        return Err(AnalysisError::InvalidOption {
            name: "shaper damping ratio ζ",
            value: zeta.to_string(),
        });
    }
    let root = (1.0 - zeta * zeta).sqrt();
    Ok((omega * root, (-zeta * PI / root).exp()))
}

impl Shaper {
    /// The identity (one unit impulse at 0): the base command unshaped.
    pub fn identity() -> Self {
        Self {
            amplitudes: vec![1.0],
            times: vec![0.0],
        }
    }

    /// The ZV shaper for the mode `ω` [rad/s], `ζ ∈ [0, 1)`.
    pub fn zv(omega: f64, zeta: f64) -> Result<Self, AnalysisError> {
        let (wd, k) = check_mode(omega, zeta)?;
        Ok(Self {
            amplitudes: vec![1.0 / (1.0 + k), k / (1.0 + k)],
            times: vec![0.0, PI / wd],
        })
    }

    /// The ZVD shaper for the mode `ω` [rad/s], `ζ ∈ [0, 1)`.
    pub fn zvd(omega: f64, zeta: f64) -> Result<Self, AnalysisError> {
        let (wd, k) = check_mode(omega, zeta)?;
        let d = (1.0 + k) * (1.0 + k);
        Ok(Self {
            amplitudes: vec![1.0 / d, 2.0 * k / d, k * k / d],
            times: vec![0.0, PI / wd, 2.0 * PI / wd],
        })
    }

    /// Length of the shaper, `t_N` \[s\].
    pub fn duration(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0)
    }

    /// `Σ A_i e^{(ζω + i ω_d) t_i}` and its derivative with respect to `ω` (at fixed `ζ`).
    pub fn transform(&self, omega: f64, zeta: f64) -> (Complex<f64>, Complex<f64>) {
        let s = Complex::new(zeta, (1.0 - zeta * zeta).max(0.0).sqrt());
        let mut value = Complex::new(0.0, 0.0);
        let mut derivative = Complex::new(0.0, 0.0);
        for (&a, &t) in self.amplitudes.iter().zip(&self.times) {
            let e = (s * omega * t).exp() * a;
            value += e;
            derivative += e * s * t;
        }
        (value, derivative)
    }

    /// The residual-vibration ratio `V(ω, ζ)`: the amplitude of the residual vibration of the
    /// mode `(ω, ζ)` after an impulse shaped by this shaper, over that after the bare impulse.
    pub fn residual_ratio(&self, omega: f64, zeta: f64) -> f64 {
        (-zeta * omega * self.duration()).exp() * self.transform(omega, zeta).0.norm()
    }
}

/// A shaped rest-to-rest reference from `start` to `end`: the smooth base step
/// `r_b(t) = end + (start - end)(1 - σ(t / T_b))`, `σ(τ) = 10τ³ - 15τ⁴ + 6τ⁵` on `[0, 1]` (zero
/// velocity and acceleration at both ends; a plain step when `T_b = 0`), convolved with the
/// shaper: `r(t) = end + (start - end) Σ A_i (1 - σ((t - t0 - t_i) / T_b))`.
///
/// It lasts `T_b + t_N`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShapedReference {
    /// The shaper.
    pub shaper: Shaper,
    /// Start time `t0` \[s\].
    pub t0: f64,
    /// Initial position.
    pub start: f64,
    /// Final position.
    pub end: f64,
    /// Duration `T_b` of the base step \[s\], `≥ 0`.
    pub base_duration: f64,
}

/// The quintic rest-to-rest profile `σ(τ)`, 0 before 0 and 1 from 1 on.
fn smooth_step(tau: f64) -> f64 {
    if tau <= 0.0 {
        0.0
    } else if tau >= 1.0 {
        1.0
    } else {
        tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    }
}

impl ShapedReference {
    /// A reference of total duration `duration` (base step `duration - t_N`).
    ///
    /// # Errors
    /// [`AnalysisError::InvalidOption`] when the shaper alone is longer than `duration`.
    pub fn with_duration(
        shaper: Shaper,
        t0: f64,
        start: f64,
        end: f64,
        duration: f64,
    ) -> Result<Self, AnalysisError> {
        let base_duration = duration - shaper.duration();
        if !(base_duration.is_finite() && base_duration >= 0.0) {
            return Err(AnalysisError::InvalidOption {
                name: "duration (shorter than the shaper)",
                value: format!("{duration} < {}", shaper.duration()),
            });
        }
        Ok(Self {
            shaper,
            t0,
            start,
            end,
            base_duration,
        })
    }

    /// Total duration `T_b + t_N`.
    pub fn duration(&self) -> f64 {
        self.base_duration + self.shaper.duration()
    }

    /// `r(t)` (the value to the right at a jump).
    pub fn position(&self, t: f64) -> f64 {
        let mut progress = 0.0;
        for (&a, &ti) in self.shaper.amplitudes.iter().zip(&self.shaper.times) {
            let s = t - self.t0 - ti;
            let step = if self.base_duration > 0.0 {
                smooth_step(s / self.base_duration)
            } else if s >= 0.0 {
                1.0
            } else {
                0.0
            };
            progress += a * step;
        }
        self.end + (self.start - self.end) * (1.0 - progress)
    }

    /// Where `r` is not smooth: the start and end of every shifted base step.
    pub fn breakpoints(&self) -> Vec<f64> {
        let mut b: Vec<f64> = self
            .shaper
            .times
            .iter()
            .flat_map(|&ti| [self.t0 + ti, self.t0 + ti + self.base_duration])
            .collect();
        b.sort_by(f64::total_cmp);
        b.dedup();
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn textbook_conditions() {
        for zeta in [0.0, 0.1] {
            let zv = Shaper::zv(2.0, zeta).unwrap();
            let zvd = Shaper::zvd(2.0, zeta).unwrap();
            assert!((zv.amplitudes.iter().sum::<f64>() - 1.0).abs() < 1e-15);
            assert!((zvd.amplitudes.iter().sum::<f64>() - 1.0).abs() < 1e-15);
            assert!(zv.transform(2.0, zeta).0.norm() < 1e-14);
            let (v, dv) = zvd.transform(2.0, zeta);
            assert!(v.norm() < 1e-14 && dv.norm() < 1e-13, "{v} {dv}");
            // ZV alone does not have the zero derivative.
            assert!(zv.transform(2.0, zeta).1.norm() > 0.1);
        }
    }

    #[test]
    fn reference_is_rest_to_rest() {
        let r = ShapedReference::with_duration(Shaper::zvd(1.0, 0.0).unwrap(), 0.0, 1.0, 0.0, 8.0)
            .unwrap();
        assert_eq!(r.position(0.0), 1.0);
        assert!(r.position(8.0).abs() < 1e-15);
        assert!(r.position(9.0).abs() < 1e-15);
        assert!(
            ShapedReference::with_duration(Shaper::zvd(1.0, 0.0).unwrap(), 0.0, 1.0, 0.0, 2.0)
                .is_err()
        );
    }
}
