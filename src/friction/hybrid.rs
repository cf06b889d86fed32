//! Any [`FrictionPlant`] as a [`HybridPlant`]: exact Coulomb friction with stiction, simulated
//! with events.
//!
//! # Modes, guards, resets
//!
//! With the slip velocity `w`, the Coulomb level `Fc`, the stiction level `Fs ≥ Fc` and the
//! holding force `F_h(t, x, u, p)` (the friction force that keeps `w' = 0`, by AD, see
//! [`holding_force`]):
//!
//! | mode | friction force | guards (positive inside) | leaves it when |
//! |---|---|---|---|
//! | [`Mode::SlidingForward`] | `F = +Fc` | `[w, 1]` | `w = 0` |
//! | [`Mode::SlidingBackward`] | `F = −Fc` | `[−w, 1]` | `w = 0` |
//! | [`Mode::Stuck`] | `F = F_h`, `w' ≡ 0` | `[Fs − F_h, Fs + F_h]` | `F_h = ±Fs` (breakaway) |
//!
//! The reset of an event that ends a slide (a stick or a reversal) sets `w = 0` exactly; a
//! breakaway has the identity reset (`w` is already 0).
//!
//! # The stiction rule
//!
//! At `w = 0` (a slide reaching rest, the start, a breakpoint of the control) the plant sticks
//! if `|F_h| ≤ Fs` (with `F_h` evaluated at `w = 0`), and otherwise slides in the direction of
//! `F_h`, the net drive: a *reversal* when that is against the previous motion. A stuck plant
//! breaks away when `F_h` reaches `+Fs` (forward) or `−Fs` (backward). Away from rest the mode
//! is the direction of `w`. With `Fs > Fc` a plant that breaks away slides with the net force
//! `|F_h| − Fc > 0` in its direction, so it does not stick again at once.
//!
//! # Outputs
//!
//! The first quadrature output is the friction work `W_f = ∫ F w dt` (the energy the friction
//! dissipates; zero while stuck), then the plant's own power terms
//! ([`FrictionPlant::power_terms`], e.g. the input work `∫ u v dt`). For a conservative plant
//! with energy `E`, `E(t) − E(t₀) = W_input − W_f`.

use num_dual::Dual;

use super::{FrictionModel, FrictionPlant, friction_force, holding_force, lift};
use crate::hybrid::{HybridError, HybridPlant};
use crate::plant::Scalar;
use crate::pmp::Buf;

/// The friction regime of a [`FrictionPlant`] simulated with events.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Mode {
    /// `w = 0`, held by stiction.
    Stuck,
    /// `w > 0`, Coulomb friction `+Fc` against the motion.
    SlidingForward,
    /// `w < 0`, Coulomb friction `−Fc` against the motion.
    SlidingBackward,
}

impl Mode {
    /// The friction sign `s` (0 when stuck).
    pub fn sign(self) -> f64 {
        match self {
            Mode::Stuck => 0.0,
            Mode::SlidingForward => 1.0,
            Mode::SlidingBackward => -1.0,
        }
    }

    /// The stiction rule at rest: stuck inside the band `|F_h| ≤ Fs`, sliding in the direction
    /// of `F_h` outside it.
    pub fn at_rest(holding: f64, stiction: f64) -> Mode {
        if holding.abs() <= stiction {
            Mode::Stuck
        } else if holding > 0.0 {
            Mode::SlidingForward
        } else {
            Mode::SlidingBackward
        }
    }

    /// The friction model that this mode applies.
    pub fn model(self) -> FrictionModel {
        match self {
            Mode::Stuck => FrictionModel::Stuck,
            m => FrictionModel::Sliding { sign: m.sign() },
        }
    }
}

/// A [`FrictionPlant`] with exact Coulomb friction and stiction, as a [`HybridPlant`] (see the
/// module docs).
#[derive(Clone, Copy, Debug)]
pub struct StickSlip<'a, P> {
    /// The friction plant.
    pub plant: &'a P,
}

impl<'a, P: FrictionPlant> StickSlip<'a, P> {
    /// The hybrid view of `plant`.
    pub fn new(plant: &'a P) -> Self {
        Self { plant }
    }

    /// The holding force at `(t, x)` with the slip velocity set to zero.
    fn holding_at_rest(&self, t: f64, x: &[f64], u: &[f64], p: &[f64]) -> f64 {
        let w = self.plant.slip_velocity();
        if x[w] == 0.0 {
            return holding_force(self.plant, t, x, u, p);
        }
        let mut rest: Buf<f64> = Buf::from_slice(x);
        rest[w] = 0.0;
        holding_force(self.plant, t, &rest, u, p)
    }

    fn rule_at_rest(&self, t: f64, x: &[f64], u: &[f64], p: &[f64]) -> Mode {
        Mode::at_rest(self.holding_at_rest(t, x, u, p), self.plant.stiction(p))
    }
}

impl<P: FrictionPlant> HybridPlant for StickSlip<'_, P> {
    type Mode = Mode;

    fn states(&self) -> usize {
        FrictionPlant::states(self.plant)
    }
    fn controls(&self) -> usize {
        FrictionPlant::controls(self.plant)
    }
    fn parameters(&self) -> usize {
        FrictionPlant::parameters(self.plant)
    }
    fn guards(&self) -> usize {
        2
    }

    fn validate_parameters(&self, p: &[f64]) -> Result<(), HybridError> {
        if let Some(index) = p.iter().position(|v| !v.is_finite()) {
            return Err(HybridError::InvalidParameter {
                index,
                value: p[index],
                reason: "must be finite",
            });
        }
        self.plant.validate_parameters(p)?;
        let w = self.plant.slip_velocity();
        if w >= FrictionPlant::states(self.plant) {
            return Err(HybridError::DimensionMismatch {
                what: "slip-velocity index",
                expected: FrictionPlant::states(self.plant),
                found: w,
            });
        }
        let (coulomb, stiction): (f64, f64) = (self.plant.coulomb(p), self.plant.stiction(p));
        if !(coulomb.is_finite() && stiction.is_finite() && coulomb >= 0.0 && stiction >= coulomb) {
            return Err(HybridError::InvalidFriction { coulomb, stiction });
        }
        Ok(())
    }

    fn field<T: Scalar>(&self, mode: Mode, t: f64, x: &[T], u: &[T], p: &[T], dx: &mut [T]) {
        if mode != Mode::Stuck {
            let f = friction_force(self.plant, mode.model(), t, x, u, p);
            self.plant.dynamics(t, x, u, p, f, dx);
            return;
        }
        // Stuck: f = f0 + F d (affine in F), with f0 = f(F = 0) and d = ∂f/∂F from one dual
        // evaluation, and F_h = −f0_w / d_w. Written row by row as f0_i − f0_w (d_i / d_w), so
        // that the slip acceleration is exactly zero and a row that is an exact multiple of it
        // (the link's Γ'' = c θm'' − …) has no round-off residue: a plant held at rest stays
        // exactly at rest.
        let (xd, ud, pd) = (lift(x), lift(u), lift(p));
        let mut out: Buf<Dual<T>> = Buf::from_elem(Dual::from_re(T::from(0.0)), x.len());
        let f = Dual::new(T::from(0.0), T::from(1.0));
        self.plant.dynamics(t, &xd, &ud, &pd, f, &mut out);
        let w = self.plant.slip_velocity();
        let (slip, rate) = (out[w].re, out[w].eps);
        for (d, o) in dx.iter_mut().zip(&out) {
            *d = o.re - slip * (o.eps / rate);
        }
        dx[w] = T::from(0.0);
    }

    fn guard<T: Scalar>(&self, mode: Mode, t: f64, x: &[T], u: &[T], p: &[T], g: &mut [T]) {
        let w = x[self.plant.slip_velocity()];
        match mode {
            Mode::SlidingForward => {
                g[0] = w;
                g[1] = T::from(1.0);
            }
            Mode::SlidingBackward => {
                g[0] = -w;
                g[1] = T::from(1.0);
            }
            Mode::Stuck => {
                let fh = holding_force(self.plant, t, x, u, p);
                let fs = self.plant.stiction(p);
                g[0] = fs - fh;
                g[1] = fs + fh;
            }
        }
    }

    fn reset<T: Scalar>(&self, from: Mode, _to: Mode, _t: f64, x: &[T], _p: &[T], out: &mut [T]) {
        out.copy_from_slice(x);
        if from != Mode::Stuck {
            out[self.plant.slip_velocity()] = T::from(0.0);
        }
    }

    fn next_mode(&self, from: Mode, guard: usize, t: f64, x: &[f64], u: &[f64], p: &[f64]) -> Mode {
        match from {
            Mode::Stuck => {
                if guard == 0 {
                    Mode::SlidingForward
                } else {
                    Mode::SlidingBackward
                }
            }
            _ => self.rule_at_rest(t, x, u, p),
        }
    }

    fn classify(&self, _current: Option<Mode>, t: f64, x: &[f64], u: &[f64], p: &[f64]) -> Mode {
        let w = x[self.plant.slip_velocity()];
        if w > 0.0 {
            Mode::SlidingForward
        } else if w < 0.0 {
            Mode::SlidingBackward
        } else {
            self.rule_at_rest(t, x, u, p)
        }
    }

    fn outputs(&self) -> usize {
        1 + self.plant.power_terms()
    }

    fn output_rates<T: Scalar>(
        &self,
        mode: Mode,
        t: f64,
        x: &[T],
        u: &[T],
        p: &[T],
        out: &mut [T],
    ) {
        let f = friction_force(self.plant, mode.model(), t, x, u, p);
        out[0] = f * x[self.plant.slip_velocity()];
        self.plant.power(t, x, u, p, f, &mut out[1..]);
    }

    fn entry_event(
        &self,
        mode: Mode,
        t: f64,
        x: &[f64],
        u: &[f64],
        p: &[f64],
    ) -> Option<(Mode, usize)> {
        match mode {
            // A kick of w is absorbed at once, as by a stick from the slide that decelerates
            // against the drive.
            Mode::Stuck => {
                let via = if self.holding_at_rest(t, x, u, p) >= 0.0 {
                    Mode::SlidingBackward
                } else {
                    Mode::SlidingForward
                };
                Some((via, 0))
            }
            _ => None,
        }
    }
}
