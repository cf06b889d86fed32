//! The real plant of test case II: the flexible link with exact Coulomb friction and stiction,
//! simulated with events.
//!
//! This is the evaluation plant for residual vibration, and the plant that
//! [`crate::cases::direct_friction`] plans on directly; the indirect plans come from the
//! smoothed and the exact-mode [`crate::cases::flexible_link`] plants. It is the generic
//! event-driven friction plant of [`crate::friction`] ([`crate::friction::StickSlip`] on
//! [`crate::hybrid::simulate()`]) for the link's [`crate::friction::FrictionPlant`]; what stays here is the
//! link's configuration: its parameter checks, its work integrals and the thin API that the
//! planners, examples and CLI use.
//!
//! # Model
//!
//! State `x = [θm, θm', Γ, Γ']`, parameters in the order of
//! [`crate::cases::flexible_link::PARAMETER_NAMES`], and the *net drive* `d = u - Γ/(k n)`
//! \[V\], the voltage left for the motor once the link's reaction is balanced (the link's holding
//! force, in volts). The plant is in one of three [`Mode`]s:
//!
//! | mode | dynamics | leaves it when |
//! |---|---|---|
//! | [`Mode::SlidingForward`] (`s = +1`) | `θm'' = -(v/Jm) θm' - Γ/(Jm n²) + (k/(Jm n))(u - μr s)`, `Γ'' = c θm'' - (c/(m L²)) Γ` | `θm' = 0` |
//! | [`Mode::SlidingBackward`] (`s = -1`) | the same | `θm' = 0` |
//! | [`Mode::Stuck`] | `θm' ≡ 0`, `θm'' = 0`, `Γ'' = -(c/(m L²)) Γ` | `d = μr` or `d = -μr` |
//!
//! At `θm' = 0` while sliding, the motor sticks if `|d| ≤ μr` (the drive torque is inside the
//! stiction band) and otherwise slides in the direction of `d` (a reversal when `d` has the
//! opposite sign). A stuck motor breaks away when `d` crosses `±μr`, in the direction of `d`. At
//! the start, and at every breakpoint of the control, the mode is classified from the state:
//! sliding in the direction of `θm'` when `θm' ≠ 0`, and by the same stiction rule otherwise.
//! (This is the stiction rule of [`crate::friction::hybrid`] with `Fs = Fc = μr`.)
//!
//! Alongside the state the simulator integrates three work integrals (as quadrature outputs,
//! with error control): the input work `∫ k n u θm' dt`, the Coulomb work `∫ k n μr s θm' dt`
//! (the Coulomb torque `k μr s` on the motor shaft times the shaft speed `n θm'`: `k n` times
//! the generic friction work `∫ F w dt`) and the viscous work `∫ v (n θm')² dt`. With `E` the
//! energy of [`FlexibleLink::energy`], the model satisfies
//! `E(t) - E(t₀) = W_input - W_coulomb - W_viscous`; the tests check this balance.
//!
//! # Implementation
//!
//! See [`crate::hybrid::simulate`](mod@crate::hybrid::simulate) for the event driver on
//! diffsol (roots, resets, guards that start at zero, breakpoints with one-sided control
//! limits, `StopTimeAtCurrentTime`). Stick–slip can chatter: more than
//! [`StickSlipOptions::max_events_per_window`] events in any window of length
//! [`StickSlipOptions::event_window`] is the typed error [`StickSlipError::Chattering`].
//!
//! # Output
//!
//! A [`StickSlipSimulation`] holds the state [`Trajectory`] (cubic Hermite dense output, the
//! derivatives being the mode's right-hand side; event and breakpoint times appear twice, with
//! the states and derivatives before and after), the work integrals as a second trajectory, and
//! the mode history as a list of [`ModeSwitch`]es.
//!
//! ```
//! use desens::cases::flexible_link::{FlexibleLink, peak_residual_vibration};
//! use desens::cases::stick_slip::{self, Mode, StickSlipOptions};
//!
//! // A voltage pulse on the nominal link, then u = 0.
//! let p = FlexibleLink::default().parameters_with(&[("c", 4.0)])?;
//! let options = StickSlipOptions { breakpoints: vec![0.5], ..Default::default() };
//! let sim = stick_slip::simulate(&p, &[0.0; 4], 0.0, 6.0, |t| if t < 0.5 { 2.0 } else { 0.0 }, &options)?;
//! assert_eq!(sim.initial_mode, Mode::SlidingForward);
//! assert_eq!(sim.final_mode, Mode::Stuck); // the motor ends held by stiction
//! let residual = peak_residual_vibration(&sim.trajectory, 1.0, 4.0);
//! assert!(residual > 0.0); // while the link keeps swinging on it
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::cell::RefCell;

use nalgebra::DVector;

use crate::cases::flexible_link::{FlexibleLink, PARAMETER_NAMES, Parameters};
use crate::friction;
use crate::hybrid::{HybridError, HybridSimulation};
use crate::integrate::{IntegrationError, WorkCounters};
use crate::plant::Scalar;
use crate::pmp::PmpError;
use crate::problem::Problem;
use crate::simulate::Trajectory;
use crate::solution::Solution;

pub use crate::friction::Mode;

/// Options of [`simulate`]: those of the generic event-driven simulation.
pub type StickSlipOptions = crate::hybrid::HybridOptions;

/// One change of mode.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModeSwitch {
    /// When.
    pub time: f64,
    /// The mode before.
    pub from: Mode,
    /// The mode after.
    pub to: Mode,
}

/// Failures of [`simulate`] and [`feed_forward`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum StickSlipError {
    /// A parameter is not finite or out of its range (`c, m, L, Jm, k, n > 0`, `μr, v ≥ 0`).
    #[error("invalid parameter {name} = {value}")]
    InvalidParameter {
        /// Its name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// An input has the wrong length.
    #[error("{what}: expected {expected} values, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The initial state holds NaN or an infinity.
    #[error("the initial state is not finite")]
    NonFiniteInitialState,
    /// The interval is empty, reversed, not finite, or too short for the solver to resolve.
    #[error("invalid interval: t_start = {t_start}, t_end = {t_end} (need finite t_start < t_end)")]
    InvalidInterval {
        /// Start.
        t_start: f64,
        /// End.
        t_end: f64,
    },
    /// An option is out of range.
    #[error("invalid option {name} = {value}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Its value.
        value: String,
    },
    /// The control function returned NaN or an infinity.
    #[error("the control is not finite at t = {time}")]
    NonFiniteControl {
        /// First time it was.
        time: f64,
    },
    /// The plan's control could not be evaluated ([`feed_forward`]).
    #[error("the plan's control failed: {source}")]
    Plan {
        /// The pointwise failure.
        #[source]
        source: PmpError,
    },
    /// More than `max_events` events within `window` time units.
    #[error("chattering: {events} events within {window} time units at t = {time}")]
    Chattering {
        /// Time of the event that exceeded the budget.
        time: f64,
        /// Events in the window.
        events: usize,
        /// The window length.
        window: f64,
    },
    /// The integrator failed (step size, step budget, non-finite values, solver failures).
    #[error(transparent)]
    Integration(#[from] IntegrationError),
    /// Any other failure of the generic hybrid layer (a mode rule that loops, a grazing event).
    #[error(transparent)]
    Hybrid(HybridError),
}

impl From<HybridError> for StickSlipError {
    fn from(e: HybridError) -> Self {
        match e {
            HybridError::InvalidParameter { index, value, .. } => {
                StickSlipError::InvalidParameter {
                    name: PARAMETER_NAMES.get(index).copied().unwrap_or("?"),
                    value,
                }
            }
            HybridError::DimensionMismatch {
                what,
                expected,
                found,
            } => StickSlipError::DimensionMismatch {
                what,
                expected,
                found,
            },
            HybridError::NonFiniteInitialState => StickSlipError::NonFiniteInitialState,
            HybridError::InvalidInterval { t_start, t_end } => {
                StickSlipError::InvalidInterval { t_start, t_end }
            }
            HybridError::InvalidOption { name, value } => {
                StickSlipError::InvalidOption { name, value }
            }
            HybridError::NonFiniteControl { time } => StickSlipError::NonFiniteControl { time },
            HybridError::Plan { source } => StickSlipError::Plan { source },
            HybridError::Chattering {
                time,
                events,
                window,
            } => StickSlipError::Chattering {
                time,
                events,
                window,
            },
            HybridError::Integration(e) => StickSlipError::Integration(e),
            // A grazing switch: the flow has no derivative there.
            HybridError::Saltation { time, .. } => {
                StickSlipError::Integration(IntegrationError::NonFinite { time })
            }
            other => StickSlipError::Hybrid(other),
        }
    }
}

/// The result of an event-driven simulation.
#[derive(Clone, Debug)]
pub struct StickSlipSimulation {
    /// `[θm, θm', Γ, Γ']` with dense output; event and breakpoint times appear twice.
    pub trajectory: Trajectory,
    /// The cumulative works `[W_input, W_coulomb, W_viscous]` \[J\] at the same times.
    pub work: Trajectory,
    /// The mode at `t_start`.
    pub initial_mode: Mode,
    /// The mode at `t_end`.
    pub final_mode: Mode,
    /// Every change of mode, in time order.
    pub switches: Vec<ModeSwitch>,
    /// Events handled (roots of the switching functions, including those that did not change
    /// the mode, such as a tangential touch of `θm' = 0`).
    pub events: usize,
    /// Integrator work (`jacobian_evaluations` counts Jacobian–vector products).
    pub counters: WorkCounters,
}

impl StickSlipSimulation {
    /// The mode at time `t` (after the switch, at a switching time).
    pub fn mode_at(&self, t: f64) -> Mode {
        self.switches
            .iter()
            .take_while(|s| s.time <= t)
            .last()
            .map_or(self.initial_mode, |s| s.to)
    }

    /// The final state `[θm, θm', Γ, Γ']`.
    pub fn final_state(&self) -> DVector<f64> {
        self.trajectory
            .last_state()
            .cloned()
            .unwrap_or_else(|| DVector::zeros(4))
    }

    /// The link's view of a generic simulation of [`Link`]: the works in the order
    /// `[W_input, W_coulomb, W_viscous]` (the generic outputs are `[∫ F w, input, viscous]`
    /// with `F` in volts, so `W_coulomb = k n ∫ F w`).
    pub(crate) fn from_generic(sim: HybridSimulation<Mode>, parameters: &[f64]) -> Self {
        let q = Parameters::from_slice(parameters);
        let kn = q.k * q.n;
        let reorder = |w: &DVector<f64>| DVector::from_column_slice(&[w[1], kn * w[0], w[2]]);
        let switches = sim
            .switches()
            .map(|s| ModeSwitch {
                time: s.time,
                from: s.from,
                to: s.to,
            })
            .collect();
        let mut work = sim.outputs;
        work.states = work.states.iter().map(reorder).collect();
        work.derivatives = work.derivatives.iter().map(reorder).collect();
        Self {
            trajectory: sim.trajectory,
            work,
            initial_mode: sim.initial_mode,
            final_mode: sim.final_mode,
            switches,
            events: sim.events,
            counters: sim.counters,
        }
    }
}

/// The flexible link as the event-driven simulator sees it: its [`crate::friction::FrictionPlant`] with the
/// input and viscous powers as work outputs.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Link;

impl friction::FrictionPlant for Link {
    fn state_names(&self) -> Vec<String> {
        friction::FrictionPlant::state_names(&FlexibleLink::default())
    }
    fn control_names(&self) -> Vec<String> {
        friction::FrictionPlant::control_names(&FlexibleLink::default())
    }
    fn parameter_names(&self) -> Vec<String> {
        PARAMETER_NAMES.map(String::from).to_vec()
    }
    fn nominal_parameters(&self) -> Vec<f64> {
        friction::FrictionPlant::nominal_parameters(&FlexibleLink::default())
    }
    fn dynamics<T: Scalar>(&self, t: f64, x: &[T], u: &[T], p: &[T], friction: T, dx: &mut [T]) {
        friction::FrictionPlant::dynamics(&FlexibleLink::default(), t, x, u, p, friction, dx);
    }
    fn running_cost<T: Scalar>(&self, t: f64, x: &[T], u: &[T]) -> T {
        friction::FrictionPlant::running_cost(&FlexibleLink::default(), t, x, u)
    }
    fn slip_velocity(&self) -> usize {
        1
    }
    fn coulomb<T: Scalar>(&self, p: &[T]) -> T {
        p[1]
    }
    fn power_terms(&self) -> usize {
        2
    }
    fn power<T: Scalar>(&self, _t: f64, x: &[T], u: &[T], p: &[T], _friction: T, out: &mut [T]) {
        let q = Parameters::from_slice(p);
        let w = x[1];
        out[0] = w * (q.k * q.n) * u[0];
        out[1] = w * w * (q.v * q.n * q.n);
    }
    fn states(&self) -> usize {
        4
    }
    fn controls(&self) -> usize {
        1
    }
    fn parameters(&self) -> usize {
        PARAMETER_NAMES.len()
    }
}

/// Checks the link's parameters: `c, m, L, Jm, k, n > 0`, `μr, v ≥ 0`, all finite.
pub(crate) fn check_parameters(parameters: &[f64]) -> Result<(), StickSlipError> {
    if parameters.len() != PARAMETER_NAMES.len() {
        return Err(StickSlipError::DimensionMismatch {
            what: "parameters",
            expected: PARAMETER_NAMES.len(),
            found: parameters.len(),
        });
    }
    for (i, (&name, &value)) in PARAMETER_NAMES.iter().zip(parameters).enumerate() {
        // mu_r (1) and v (7) may be zero; everything else must be positive.
        let ok = value.is_finite()
            && if i == 1 || i == 7 {
                value >= 0.0
            } else {
                value > 0.0
            };
        if !ok {
            return Err(StickSlipError::InvalidParameter { name, value });
        }
    }
    Ok(())
}

/// Simulates the flexible link with exact Coulomb friction and stiction from `x0 = [θm, θm', Γ,
/// Γ']` over `[t_start, t_end]` under the control `u(t)`, with `parameters` in the order of
/// [`PARAMETER_NAMES`].
///
/// Give the times where `u` jumps as [`StickSlipOptions::breakpoints`]; elsewhere `u` should be
/// smooth (a jump inside a step is still handled, but costs accuracy and steps). The `friction`
/// model of a [`FlexibleLink`] plays no part here: this is the exact plant.
///
/// Errors: invalid input ([`StickSlipError::InvalidParameter`], `DimensionMismatch`,
/// `NonFiniteInitialState`, `InvalidInterval`, `InvalidOption`), a non-finite control, chattering,
/// and integrator failures. Nothing in here panics on bad input; a panic of the caller's
/// control function propagates.
pub fn simulate<U: Fn(f64) -> f64>(
    parameters: &[f64],
    x0: &[f64],
    t_start: f64,
    t_end: f64,
    control: U,
    options: &StickSlipOptions,
) -> Result<StickSlipSimulation, StickSlipError> {
    check_parameters(parameters)?;
    let sim = friction::simulate(
        &Link,
        parameters,
        x0,
        t_start,
        t_end,
        |t, u| u[0] = control(t),
        options,
    )?;
    Ok(StickSlipSimulation::from_generic(sim, parameters))
}

/// Applies an open-loop control `u(t)` (a plan's, `0` after its `tf`) to the link with
/// stiffness `c` and the other parameters nominal, from rest at `t = 0` over
/// `[0, tf + RESIDUAL_WINDOW]`: the evaluation of test case II. `breakpoints` are the times
/// where `u` jumps or has kinks (`tf` is added). A `c` that is not finite and positive is
/// [`StickSlipError::InvalidParameter`].
pub fn apply_plan<U: Fn(f64) -> f64>(
    c: f64,
    tf: f64,
    mut breakpoints: Vec<f64>,
    control: U,
) -> Result<StickSlipSimulation, StickSlipError> {
    let p = FlexibleLink::default()
        .parameters_with(&[("c", c)])
        .map_err(|_| StickSlipError::InvalidParameter {
            name: "c",
            value: c,
        })?;
    breakpoints.push(tf);
    let options = StickSlipOptions {
        breakpoints,
        ..Default::default()
    };
    simulate(
        &p,
        &[0.0; 4],
        0.0,
        tf + crate::cases::flexible_link::RESIDUAL_WINDOW,
        control,
        &options,
    )
}

/// Applies a plan's `u*(t)` on `[t0, tf]` and `u = 0` on `[tf, t_end]` to the exact plant with
/// `parameters`, from the plan's initial state; `tf` is added to the breakpoints.
pub fn feed_forward(
    problem: &Problem<FlexibleLink>,
    plan: &Solution,
    parameters: &[f64],
    t_end: f64,
    options: &StickSlipOptions,
) -> Result<StickSlipSimulation, StickSlipError> {
    let x0 = plan.state(plan.t0);
    let failure = RefCell::new(None);
    let tf = plan.tf;
    let control = |t: f64| {
        if t > tf {
            return 0.0;
        }
        match plan.control(problem, t) {
            Ok(u) => u[0],
            Err(e) => {
                failure.borrow_mut().get_or_insert(e);
                f64::NAN
            }
        }
    };
    let mut options = options.clone();
    options.breakpoints.push(tf);
    let result = simulate(parameters, x0.as_slice(), plan.t0, t_end, control, &options);
    if let Some(source) = failure.into_inner() {
        return Err(StickSlipError::Plan { source });
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cases::flexible_link::{Friction, peak_residual_vibration};
    use crate::integrate::{IntegratorOptions, Method};
    use crate::plant::Plant;
    use std::f64::consts::PI;

    fn nominal() -> Vec<f64> {
        <FlexibleLink as Plant>::nominal_parameters(&FlexibleLink::default())
    }

    fn tight() -> StickSlipOptions {
        StickSlipOptions {
            integrator: IntegratorOptions {
                rtol: 1e-12,
                atol: 1e-12,
                ..IntegratorOptions::default()
            },
            ..StickSlipOptions::default()
        }
    }

    /// A link so heavy (m L² ~ 5e14) that the tip never moves: the motor side is the Coulomb
    /// oscillator `M θm'' + c θm = -F sign(θm')` with `M = Jm n²`, `F = k n μr` (v = 0).
    fn coulomb_oscillator_parameters(mu_r: f64) -> Vec<f64> {
        FlexibleLink::default()
            .parameters_with(&[("m", 1e15), ("v", 0.0), ("mu_r", mu_r)])
            .expect("names")
    }

    #[test]
    fn coulomb_oscillator_loses_2f_over_k_per_half_period() {
        let p = coulomb_oscillator_parameters(0.02);
        let (c, jm, n, k, mu): (f64, f64, f64, f64, f64) = (5.0, 2e-4, 50.0, 0.3, 0.02);
        let (big_m, f) = (jm * n * n, k * n * mu);
        let omega = (c / big_m).sqrt();
        let half_period = PI / omega;
        let drop = 2.0 * f / c; // 0.12 per half period
        let band = f / c; // 0.06
        let a0 = 1.0;
        let x0 = [a0, 0.0, c * a0, 0.0];
        let sim = simulate(&p, &x0, 0.0, 10.0, |_| 0.0, &tight()).expect("simulate");
        assert_eq!(sim.initial_mode, Mode::SlidingBackward);
        // amplitudes 1, 0.88, …, 0.16 reverse; 0.04 < band sticks: 7 reversals and one stick
        let expected_stops = 8;
        assert_eq!(sim.switches.len(), expected_stops, "{:?}", sim.switches);
        let mut max_time_error = 0.0_f64;
        let mut max_amplitude_error = 0.0_f64;
        for (j, s) in sim.switches.iter().enumerate() {
            let kk = (j + 1) as f64;
            let t_exact = kk * half_period;
            let amplitude = a0 - kk * drop;
            let theta_exact = if j % 2 == 0 { -amplitude } else { amplitude };
            let x = sim.trajectory.state(s.time + 1e-15);
            max_time_error = max_time_error.max((s.time - t_exact).abs());
            max_amplitude_error = max_amplitude_error.max((x[0] - theta_exact).abs());
            let expected_to = if j + 1 == expected_stops {
                Mode::Stuck
            } else if j % 2 == 0 {
                Mode::SlidingForward
            } else {
                Mode::SlidingBackward
            };
            assert_eq!(s.to, expected_to, "switch {j}");
            if j + 1 < expected_stops {
                assert!(amplitude > band);
            } else {
                assert!(amplitude.abs() <= band);
            }
        }
        println!(
            "Coulomb oscillator: max |t_k - kπ/ω| = {max_time_error:e}, max |θm(t_k) - closed form| = {max_amplitude_error:e}, {} steps",
            sim.counters.steps
        );
        assert!(max_time_error < 1e-8, "{max_time_error:e}");
        assert!(max_amplitude_error < 1e-8, "{max_amplitude_error:e}");
        // between the events: θm = -s F/c + (θk + s F/c) cos(ω (t - t_k)), checked at mid-arc on
        // the dense output
        let t_mid = 2.5 * half_period; // on the arc from t_2 (θ = +0.76), sliding backward,
        let theta2 = a0 - 2.0 * drop; // around the centre s F/c = +F/c
        let exact = band + (theta2 - band) * (omega * (t_mid - 2.0 * half_period)).cos();
        let err_mid = (sim.trajectory.state(t_mid)[0] - exact).abs();
        println!("mid-arc dense-output error {err_mid:e}");
        assert!(err_mid < 1e-7, "{err_mid:e}");
        // stuck for good after the last event, exactly still
        assert_eq!(sim.final_mode, Mode::Stuck);
        let t_stick = sim.switches.last().expect("stick").time;
        let stuck: Vec<_> = sim
            .trajectory
            .times
            .iter()
            .zip(&sim.trajectory.states)
            .filter(|(t, _)| **t >= t_stick)
            .collect();
        assert!(stuck.len() > 2);
        let theta_stuck = stuck[1].1[0];
        for (_, x) in &stuck[1..] {
            assert_eq!(x[1], 0.0);
            assert_eq!(x[0], theta_stuck);
        }
    }

    #[test]
    fn coulomb_oscillator_with_implicit_methods() {
        // The same closed form, at looser accuracy, through the implicit integrators.
        let p = coulomb_oscillator_parameters(0.02);
        let omega = (5.0_f64 / 0.5).sqrt();
        for method in [Method::Bdf, Method::Esdirk34] {
            let o = StickSlipOptions {
                integrator: IntegratorOptions {
                    method,
                    rtol: 1e-10,
                    atol: 1e-10,
                    ..IntegratorOptions::default()
                },
                ..StickSlipOptions::default()
            };
            let sim =
                simulate(&p, &[1.0, 0.0, 5.0, 0.0], 0.0, 10.0, |_| 0.0, &o).expect("simulate");
            assert_eq!(sim.switches.len(), 8, "{method}");
            let last = sim.switches.last().expect("stick");
            let err = (last.time - 8.0 * PI / omega).abs();
            let theta = sim.final_state()[0];
            println!(
                "{method}: stick time error {err:e}, final θm {theta} (exact 0.04), {} steps",
                sim.counters.steps
            );
            assert!(err < 1e-5, "{method}: {err:e}");
            assert!((theta - 0.04).abs() < 1e-6, "{method}: {theta}");
        }
    }

    #[test]
    fn motor_inside_the_stiction_band_stays_exactly_still() {
        let p = nominal();
        // from rest with Γ = 0 and |u| < μr: nothing moves at all
        let x0 = [0.3, 0.0, 0.0, 0.0];
        let sim =
            simulate(&p, &x0, 0.0, 5.0, |_| 0.3, &StickSlipOptions::default()).expect("simulate");
        assert_eq!(sim.initial_mode, Mode::Stuck);
        assert!(sim.switches.is_empty());
        for x in &sim.trajectory.states {
            assert_eq!(x.as_slice(), &x0);
        }
        // with the link swinging inside the band (|u| + |Γ|/(k n) ≤ μr for |Γ| ≤ 3)
        let x0 = [-0.2, 0.0, 2.0, 3.0];
        let sim =
            simulate(&p, &x0, 0.0, 5.0, |_| -0.3, &StickSlipOptions::default()).expect("simulate");
        assert!(sim.switches.is_empty());
        let omega2: f64 = 5.0 / (0.3 * 0.49);
        let amplitude = (4.0 + 9.0 / omega2).sqrt();
        assert!(0.3 + amplitude / 15.0 <= 0.5);
        let mut max_gamma_error = 0.0_f64;
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            assert_eq!(x[1], 0.0);
            assert_eq!(x[0], -0.2);
            let w = omega2.sqrt();
            let exact = 2.0 * (w * t).cos() + 3.0 / w * (w * t).sin();
            max_gamma_error = max_gamma_error.max((x[2] - exact).abs());
        }
        println!("held motor: link Γ error {max_gamma_error:e}");
        assert!(max_gamma_error < 1e-8);
    }

    /// Energy `E` at every recorded point, and the balance `E + W_c + W_v - W_in - E(0)`.
    fn energy_check(sim: &StickSlipSimulation, p: &[f64]) -> (f64, f64, f64) {
        let link = FlexibleLink::new(Friction::Exact);
        let e0 = link.energy(sim.trajectory.states[0].as_slice(), p);
        let mut max_increase = 0.0_f64;
        let mut max_imbalance = 0.0_f64;
        let mut previous = e0;
        for (x, w) in sim.trajectory.states.iter().zip(&sim.work.states) {
            let e = link.energy(x.as_slice(), p);
            max_increase = max_increase.max(e - previous);
            previous = e;
            max_imbalance = max_imbalance.max((e + w[1] + w[2] - w[0] - e0).abs());
        }
        (e0, max_increase / e0, max_imbalance / e0)
    }

    #[test]
    fn energy_never_increases_and_matches_the_dissipated_work() {
        for (label, p, x0) in [
            ("nominal", nominal(), [0.0, 3.0, 10.0, 0.0]),
            (
                "low friction, c = 2",
                FlexibleLink::default()
                    .parameters_with(&[("mu_r", 0.05), ("c", 2.0)])
                    .expect("names"),
                [0.5, -2.0, 1.0, 4.0],
            ),
        ] {
            let sim = simulate(&p, &x0, 0.0, 20.0, |_| 0.0, &StickSlipOptions::default())
                .expect("simulate");
            let (e0, increase, imbalance) = energy_check(&sim, &p);
            let w = sim.work.last_state().expect("work");
            println!(
                "{label}: E0 = {e0:.6}, E_end = {:.6}, W_c = {:.6}, W_v = {:.6}, switches {}, rel. max increase {increase:e}, rel. imbalance {imbalance:e}",
                FlexibleLink::default().energy(sim.final_state().as_slice(), &p),
                w[1],
                w[2],
                sim.switches.len()
            );
            assert!(sim.switches.len() >= 3, "{label}: {:?}", sim.switches);
            assert_eq!(w[0], 0.0);
            assert!(w[1] > 0.0 && w[2] > 0.0);
            assert!(increase < 1e-9, "{label}: {increase:e}");
            assert!(imbalance < 1e-6, "{label}: {imbalance:e}");
        }
    }

    #[test]
    fn energy_balance_with_input_work() {
        // a driven run through stick, slip and reversals: E(t) - E(0) = W_in - W_c - W_v
        let p = nominal();
        let o = StickSlipOptions {
            breakpoints: vec![1.0],
            ..StickSlipOptions::default()
        };
        let u = |t: f64| if t < 1.0 { 3.0 * (4.0 * t).sin() } else { 0.0 };
        let sim = simulate(&p, &[0.0; 4], 0.0, 6.0, u, &o).expect("simulate");
        let link = FlexibleLink::default();
        let mut max_imbalance = 0.0_f64;
        let mut scale = 0.0_f64;
        for (x, w) in sim.trajectory.states.iter().zip(&sim.work.states) {
            let e = link.energy(x.as_slice(), &p);
            scale = scale.max(e).max(w[0].abs());
            max_imbalance = max_imbalance.max((e + w[1] + w[2] - w[0]).abs());
        }
        println!(
            "driven: {} switches, max |E - W_in + W_c + W_v| / scale = {:e}",
            sim.switches.len(),
            max_imbalance / scale
        );
        assert!(sim.switches.len() >= 3);
        assert!(max_imbalance / scale < 1e-6);
    }

    #[test]
    fn mode_history_of_a_ramp_from_rest() {
        // u = α t from rest: held until u = μr (Γ stays 0 while held), then forward; after
        // the ramp is cut at t1 the motor decelerates against friction and the link's pull.
        let p = nominal();
        let alpha = 2.0;
        let t1 = 0.6;
        let o = StickSlipOptions {
            breakpoints: vec![t1],
            ..tight()
        };
        let sim = simulate(
            &p,
            &[0.0; 4],
            0.0,
            4.0,
            |t| if t < t1 { alpha * t } else { 0.0 },
            &o,
        )
        .expect("simulate");
        assert_eq!(sim.initial_mode, Mode::Stuck);
        let first = sim.switches[0];
        println!("ramp switches: {:?}", sim.switches);
        assert_eq!((first.from, first.to), (Mode::Stuck, Mode::SlidingForward));
        let breakaway_error = (first.time - 0.5 / alpha).abs();
        println!("breakaway time error {breakaway_error:e}");
        assert!(breakaway_error < 1e-9);
        // until the breakaway nothing moves, exactly
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            if *t < first.time {
                assert_eq!(x.as_slice(), &[0.0; 4]);
            }
        }
        // the motor stops while the ramp is cut (u = 0) and is held for good
        let second = sim.switches[1];
        assert_eq!(
            (second.from, second.to),
            (Mode::SlidingForward, Mode::Stuck)
        );
        assert!(second.time > t1);
        assert_eq!(sim.switches.len(), 2);
        assert_eq!(sim.final_mode, Mode::Stuck);
        assert_eq!(sim.mode_at(0.1), Mode::Stuck);
        assert_eq!(sim.mode_at(first.time), Mode::SlidingForward);
        assert_eq!(sim.mode_at(3.9), Mode::Stuck);
    }

    #[test]
    fn breakaway_from_the_edge_of_the_band() {
        // u = μr + β t from rest: stuck at t = 0 (|d| = μr exactly), where diffsol's root
        // function d - μr starts at 0 and cannot see the crossing; the consistency check must
        // release the motor at once. Likewise backwards from d = -μr.
        let p = nominal();
        for (direction, u0) in [
            (Mode::SlidingForward, 0.5_f64),
            (Mode::SlidingBackward, -0.5),
        ] {
            let beta = 2.0 * u0.signum();
            let sim =
                simulate(&p, &[0.0; 4], 0.0, 0.5, |t| u0 + beta * t, &tight()).expect("simulate");
            assert_eq!(sim.initial_mode, Mode::Stuck);
            println!("edge of the band, {direction:?}: {:?}", sim.switches);
            let first = sim.switches[0];
            assert_eq!((first.from, first.to), (Mode::Stuck, direction));
            assert!(first.time < 1e-12, "{}", first.time);
            assert!(sim.final_state()[0] * u0 > 0.0);
            assert_eq!(sim.final_mode, direction);
        }
    }

    #[test]
    fn breakpoint_breakaway_and_reversal() {
        // Held in the band, then a step of u beyond μr at a breakpoint breaks the motor away at
        // exactly that time; a negative step later reverses it.
        let p = nominal();
        let o = StickSlipOptions {
            breakpoints: vec![1.0, 2.0],
            ..StickSlipOptions::default()
        };
        let u = |t: f64| {
            if t < 1.0 {
                0.4
            } else if t < 2.0 {
                1.5
            } else {
                -3.0
            }
        };
        let sim = simulate(&p, &[0.0; 4], 0.0, 3.0, u, &o).expect("simulate");
        println!("step switches: {:?}", sim.switches);
        assert_eq!(sim.initial_mode, Mode::Stuck);
        assert_eq!(
            sim.switches[0],
            ModeSwitch {
                time: 1.0,
                from: Mode::Stuck,
                to: Mode::SlidingForward
            }
        );
        let reversal = sim
            .switches
            .iter()
            .find(|s| s.to == Mode::SlidingBackward)
            .expect("reversal");
        assert_eq!(reversal.from, Mode::SlidingForward);
        assert!(reversal.time > 2.0);
    }

    #[test]
    fn chattering_budget_is_a_typed_error() {
        let p = coulomb_oscillator_parameters(0.02);
        let o = StickSlipOptions {
            event_window: 100.0,
            max_events_per_window: 3,
            ..StickSlipOptions::default()
        };
        match simulate(&p, &[1.0, 0.0, 5.0, 0.0], 0.0, 10.0, |_| 0.0, &o) {
            Err(StickSlipError::Chattering { events, .. }) => assert_eq!(events, 4),
            other => panic!("expected chattering, got {other:?}"),
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let p = nominal();
        let o = StickSlipOptions::default();
        let x0 = [0.0; 4];
        let zero = |_: f64| 0.0;
        let mut bad = p.clone();
        bad[0] = f64::NAN;
        assert!(matches!(
            simulate(&bad, &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::InvalidParameter { name: "c", .. })
        ));
        let mut bad = p.clone();
        bad[4] = 0.0;
        assert!(matches!(
            simulate(&bad, &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::InvalidParameter { name: "Jm", .. })
        ));
        let mut bad = p.clone();
        bad[1] = -0.1;
        assert!(matches!(
            simulate(&bad, &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::InvalidParameter { name: "mu_r", .. })
        ));
        let mut bad = p.clone();
        bad[4] = 1e-320; // 1/Jm overflows: an error, not a panic
        assert!(simulate(&bad, &[0.0, 1.0, 0.0, 0.0], 0.0, 1.0, zero, &o).is_err());
        assert!(matches!(
            simulate(&p[..7], &x0, 0.0, 1.0, zero, &o),
            Err(StickSlipError::DimensionMismatch {
                expected: 8,
                found: 7,
                ..
            })
        ));
        assert!(matches!(
            simulate(&p, &x0[..3], 0.0, 1.0, zero, &o),
            Err(StickSlipError::DimensionMismatch { expected: 4, .. })
        ));
        assert_eq!(
            simulate(&p, &[0.0, f64::INFINITY, 0.0, 0.0], 0.0, 1.0, zero, &o).err(),
            Some(StickSlipError::NonFiniteInitialState)
        );
        for (a, b) in [
            (1.0, 1.0),
            (1.0, 0.0),
            (f64::NAN, 1.0),
            (0.0, f64::INFINITY),
        ] {
            assert!(
                matches!(
                    simulate(&p, &x0, a, b, zero, &o),
                    Err(StickSlipError::InvalidInterval { .. })
                ),
                "({a}, {b})"
            );
        }
        // too short to resolve
        assert!(matches!(
            simulate(&p, &x0, 1.0, 1.0 + 2e-16, zero, &o),
            Err(StickSlipError::InvalidInterval { .. })
        ));
        for bad_options in [
            StickSlipOptions {
                event_window: 0.0,
                ..o.clone()
            },
            StickSlipOptions {
                max_events_per_window: 0,
                ..o.clone()
            },
            StickSlipOptions {
                breakpoints: vec![f64::NAN],
                ..o.clone()
            },
        ] {
            assert!(matches!(
                simulate(&p, &x0, 0.0, 1.0, zero, &bad_options),
                Err(StickSlipError::InvalidOption { .. })
            ));
        }
        let bad_rtol = StickSlipOptions {
            integrator: IntegratorOptions {
                rtol: -1.0,
                ..IntegratorOptions::default()
            },
            ..o.clone()
        };
        assert!(matches!(
            simulate(&p, &x0, 0.0, 1.0, zero, &bad_rtol),
            Err(StickSlipError::Integration(
                IntegrationError::InvalidOption { .. }
            ))
        ));
        // a control that turns NaN
        match simulate(
            &p,
            &x0,
            0.0,
            1.0,
            |t| if t > 0.5 { f64::NAN } else { 2.0 },
            &o,
        ) {
            Err(StickSlipError::NonFiniteControl { time }) => assert!(time > 0.5, "{time}"),
            other => panic!("expected NonFiniteControl, got {other:?}"),
        }
        assert!(matches!(
            simulate(&p, &x0, 0.0, 1.0, |_| f64::NAN, &o),
            Err(StickSlipError::NonFiniteControl { time: 0.0 })
        ));
        // a step budget that runs out
        let few = StickSlipOptions {
            integrator: IntegratorOptions {
                max_steps: 10,
                ..IntegratorOptions::default()
            },
            ..o.clone()
        };
        assert!(matches!(
            simulate(&p, &[0.0, 5.0, 0.0, 0.0], 0.0, 10.0, zero, &few),
            Err(StickSlipError::Integration(
                IntegrationError::TooManySteps { .. }
            ))
        ));
    }

    #[test]
    fn any_parameters_run() {
        // a sweep over the stiffness and the friction, with a pulse then u = 0
        let o = StickSlipOptions {
            breakpoints: vec![0.5],
            ..StickSlipOptions::default()
        };
        let link = FlexibleLink::default();
        for c in [0.5, 1.0, 3.0, 5.0, 9.0, 100.0] {
            for mu_r in [0.0, 0.1, 0.5, 2.0] {
                for m in [0.01, 0.3, 10.0] {
                    let p = link
                        .parameters_with(&[("c", c), ("mu_r", mu_r), ("m", m)])
                        .expect("names");
                    let sim = simulate(
                        &p,
                        &[0.0; 4],
                        0.0,
                        7.0,
                        |t| if t < 0.5 { 2.5 } else { 0.0 },
                        &o,
                    )
                    .unwrap_or_else(|e| panic!("c = {c}, μr = {mu_r}, m = {m}: {e}"));
                    let peak = peak_residual_vibration(&sim.trajectory, 2.0, c);
                    assert!(peak.is_finite());
                    let (_, increase, _) = energy_check_after(&sim, &p, 0.5);
                    assert!(
                        increase < 1e-8,
                        "c = {c}, μr = {mu_r}, m = {m}: {increase:e}"
                    );
                }
            }
        }
    }

    /// Largest relative energy increase after `t_from` (u = 0 there).
    fn energy_check_after(sim: &StickSlipSimulation, p: &[f64], t_from: f64) -> (f64, f64, f64) {
        let link = FlexibleLink::default();
        let mut previous = f64::NAN;
        let mut e_ref = 0.0_f64;
        let mut max_increase = 0.0_f64;
        for (t, x) in sim.trajectory.times.iter().zip(&sim.trajectory.states) {
            if *t < t_from {
                continue;
            }
            let e = link.energy(x.as_slice(), p);
            if previous.is_nan() {
                e_ref = e.max(1e-300);
            } else {
                max_increase = max_increase.max(e - previous);
            }
            previous = e;
        }
        (e_ref, max_increase / e_ref, 0.0)
    }
}
