//! The optimal-control problem: plant, horizon, boundary conditions and the parameters to
//! desensitize, validated once by [`ProblemBuilder`].
//!
//! A [`Problem`] is built once and can then be solved by any method (multiple shooting, and
//! later collocation) from any guess, without rebuilding it. It owns the automatically derived
//! [`HamiltonianSystem`] and the two-point boundary conditions of the TPBVP:
//!
//! * each augmented state component `z_i` is [`Boundary::Fixed`] or [`Boundary::Free`] at `t0`
//!   and at `tf`;
//! * a free component at `t0` gives the transversality condition `λ_i(t0) = 0`, a free component at
//!   `tf` gives `λ_i(tf) = ∂φ/∂z_i`.
//!
//! Sensitivities of desensitized parameters are fixed at zero at both ends (`S(t0) = S(tf) = 0`,
//! paper eq. 15). [`Problem::set_sensitivity_target`] moves the terminal target, which is how
//! the σ-continuation ramps the constraint in.

use crate::plant::Plant;
use crate::pmp::HamiltonianSystem;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Invalid problem definitions, found by [`crate::problem::ProblemBuilder::build`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ProblemError {
    /// The plant has no state.
    #[error("the plant has no states")]
    NoStates,
    /// The plant has no control.
    #[error("the plant has no controls")]
    NoControls,
    /// `tf <= t0`.
    #[error("tf must be greater than t0 (t0 = {}, tf = {})", crate::format::num(*t0), crate::format::num(*tf))]
    EmptyHorizon {
        /// Initial time.
        t0: f64,
        /// Final time.
        tf: f64,
    },
    /// A vector has the wrong length.
    #[error("{what}: expected {expected} values, found {found}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// A value is NaN or infinite.
    #[error("{}", crate::format::non_finite(what, *index))]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Index of the entry.
        index: usize,
    },
    /// A parameter value is outside its valid range.
    #[error("parameter {name} = {} is invalid: {reason}", crate::format::num(*value))]
    InvalidParameter {
        /// The parameter.
        name: String,
        /// Its value.
        value: f64,
        /// What it must satisfy.
        reason: &'static str,
    },
    /// A parameter to desensitize does not exist in the plant.
    #[error("unknown parameter {name:?}; the plant has {available:?}")]
    UnknownParameter {
        /// The name asked for.
        name: String,
        /// The plant's parameter names.
        available: Vec<String>,
    },
    /// A parameter was named twice.
    #[error("parameter {name:?} is listed twice")]
    DuplicateParameter {
        /// The repeated name.
        name: String,
    },
    /// A setting was given that the chosen plant does not have (e.g. a friction model for the
    /// spring–mass case).
    #[error("{setting} does not apply to the {case} case")]
    NotApplicable {
        /// The setting.
        setting: &'static str,
        /// The case it was given for.
        case: &'static str,
    },
}

/// A boundary condition on one state component at one end of the horizon.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Boundary {
    /// The component takes this value.
    Fixed(f64),
    /// The component is free; the matching transversality condition on its costate applies.
    Free,
}

/// Builder of a [`Problem`], with validation in [`ProblemBuilder::build`].
#[derive(Clone, Debug)]
pub struct ProblemBuilder<P: Plant> {
    plant: P,
    t0: f64,
    tf: f64,
    initial: Option<Vec<Boundary>>,
    terminal: Option<Vec<Boundary>>,
    parameters: Option<Vec<f64>>,
    desensitize: Vec<String>,
}

impl<P: Plant> ProblemBuilder<P> {
    /// Starts a problem for `plant`, horizon `[0, 1]`, all states free, nominal parameters.
    pub fn new(plant: P) -> Self {
        Self {
            plant,
            t0: 0.0,
            tf: 1.0,
            initial: None,
            terminal: None,
            parameters: None,
            desensitize: Vec::new(),
        }
    }

    /// Sets the horizon `[t0, tf]`.
    pub fn horizon(mut self, t0: f64, tf: f64) -> Self {
        self.t0 = t0;
        self.tf = tf;
        self
    }

    /// Boundary conditions at `t0`, one per plant state.
    pub fn initial(mut self, conditions: Vec<Boundary>) -> Self {
        self.initial = Some(conditions);
        self
    }

    /// Boundary conditions at `tf`, one per plant state.
    pub fn terminal(mut self, conditions: Vec<Boundary>) -> Self {
        self.terminal = Some(conditions);
        self
    }

    /// Fixes the whole initial state.
    pub fn initial_state(self, x0: &[f64]) -> Self {
        self.initial(x0.iter().map(|&v| Boundary::Fixed(v)).collect())
    }

    /// Fixes the whole final state.
    pub fn final_state(self, xf: &[f64]) -> Self {
        self.terminal(xf.iter().map(|&v| Boundary::Fixed(v)).collect())
    }

    /// Overrides the plant's nominal parameter values.
    pub fn parameters(mut self, values: &[f64]) -> Self {
        self.parameters = Some(values.to_vec());
        self
    }

    /// Names the parameters whose sensitivities are driven to zero at `t0` and `tf`.
    pub fn desensitize(mut self, names: &[&str]) -> Self {
        self.desensitize = names.iter().map(|s| s.to_string()).collect();
        self
    }

    /// Validates everything and derives the Hamiltonian system.
    pub fn build(self) -> Result<Problem<P>, ProblemError> {
        let n = self.plant.states();
        let m = self.plant.controls();
        let names = self.plant.parameter_names();
        if n == 0 {
            return Err(ProblemError::NoStates);
        }
        if m == 0 {
            return Err(ProblemError::NoControls);
        }
        if !self.t0.is_finite() || !self.tf.is_finite() {
            // Entry 0 is t0, entry 1 is tf (the message names them).
            return Err(ProblemError::NonFinite {
                what: "horizon",
                index: usize::from(self.t0.is_finite()),
            });
        }
        if self.tf <= self.t0 {
            return Err(ProblemError::EmptyHorizon {
                t0: self.t0,
                tf: self.tf,
            });
        }
        let parameters = self
            .parameters
            .unwrap_or_else(|| self.plant.nominal_parameters());
        if parameters.len() != names.len() {
            return Err(ProblemError::DimensionMismatch {
                what: "parameters",
                expected: names.len(),
                found: parameters.len(),
            });
        }
        if let Some(i) = parameters.iter().position(|v| !v.is_finite()) {
            return Err(ProblemError::NonFinite {
                what: "parameters",
                index: i,
            });
        }
        let initial = self.initial.unwrap_or_else(|| vec![Boundary::Free; n]);
        let terminal = self.terminal.unwrap_or_else(|| vec![Boundary::Free; n]);
        for (what, bc) in [
            ("initial conditions", &initial),
            ("terminal conditions", &terminal),
        ] {
            if bc.len() != n {
                return Err(ProblemError::DimensionMismatch {
                    what,
                    expected: n,
                    found: bc.len(),
                });
            }
            if let Some(i) = bc
                .iter()
                .position(|b| matches!(b, Boundary::Fixed(v) if !v.is_finite()))
            {
                return Err(ProblemError::NonFinite { what, index: i });
            }
        }
        let mut desensitized = Vec::with_capacity(self.desensitize.len());
        for name in &self.desensitize {
            let Some(idx) = names.iter().position(|p| p == name) else {
                return Err(ProblemError::UnknownParameter {
                    name: name.clone(),
                    available: names.clone(),
                });
            };
            if desensitized.contains(&idx) {
                return Err(ProblemError::DuplicateParameter { name: name.clone() });
            }
            desensitized.push(idx);
        }
        let q = desensitized.len();
        let mut initial_z = initial.clone();
        let mut terminal_z = terminal.clone();
        initial_z.extend(std::iter::repeat_n(Boundary::Fixed(0.0), n * q));
        terminal_z.extend(std::iter::repeat_n(Boundary::Fixed(0.0), n * q));
        let system = HamiltonianSystem::new(self.plant, parameters, desensitized);
        // Check the plant evaluates to finite values at the start.
        let x0: Vec<f64> = initial
            .iter()
            .map(|b| match b {
                Boundary::Fixed(v) => *v,
                Boundary::Free => 0.0,
            })
            .collect();
        let mut dx = vec![0.0; n];
        system.plant_dynamics(self.t0, &x0, &vec![0.0; m], system.parameters(), &mut dx);
        if let Some(i) = dx.iter().position(|v| !v.is_finite()) {
            return Err(ProblemError::NonFinite {
                what: "plant dynamics at the initial state",
                index: i,
            });
        }
        Ok(Problem {
            system,
            t0: self.t0,
            tf: self.tf,
            initial: initial_z,
            terminal: terminal_z,
            linear: None,
            parameter_names: names,
        })
    }
}

/// A validated optimal-control problem with its derived two-point boundary-value problem.
#[derive(Debug)]
pub struct Problem<P: Plant> {
    system: HamiltonianSystem<P>,
    t0: f64,
    tf: f64,
    initial: Vec<Boundary>,
    terminal: Vec<Boundary>,
    linear: Option<LinearCondition>,
    parameter_names: Vec<String>,
}

/// A linear terminal condition on some sensitivities, `A (S_I(tf) - target_I) = 0`, set by
/// [`Problem::set_sensitivity_linear`]. Its transversality condition is `λ_{S_I}(tf) ∈ range(Aᵀ)`,
/// written as `Nᵀ λ_{S_I}(tf) = 0` with `N` a basis of the null space of `A`, so the conditions
/// still take one row per component.
#[derive(Clone, Debug)]
struct LinearCondition {
    /// Augmented-state indices of the constrained components.
    components: Vec<usize>,
    matrix: DMatrix<f64>,
    null: DMatrix<f64>,
    target: Vec<f64>,
}

impl<P: Plant + Clone> Clone for Problem<P> {
    fn clone(&self) -> Self {
        Self {
            system: self.system.clone(),
            t0: self.t0,
            tf: self.tf,
            initial: self.initial.clone(),
            terminal: self.terminal.clone(),
            linear: self.linear.clone(),
            parameter_names: self.parameter_names.clone(),
        }
    }
}

impl<P: Plant + Clone> Problem<P> {
    /// The same problem without sensitivity augmentation (the nominal optimal-control problem).
    pub fn nominal(&self) -> Problem<P> {
        let n = self.system.states();
        Problem {
            system: HamiltonianSystem::new(
                self.system.plant().clone(),
                self.system.parameters().to_vec(),
                Vec::new(),
            ),
            t0: self.t0,
            tf: self.tf,
            initial: self.initial[..n].to_vec(),
            terminal: self.terminal[..n].to_vec(),
            linear: None,
            parameter_names: self.parameter_names.clone(),
        }
    }
}

impl<P: Plant> Problem<P> {
    /// The derived Hamiltonian system.
    pub fn system(&self) -> &HamiltonianSystem<P> {
        &self.system
    }
    /// The plant.
    pub fn plant(&self) -> &P {
        self.system.plant()
    }
    /// Initial time.
    pub fn t0(&self) -> f64 {
        self.t0
    }
    /// Final time.
    pub fn tf(&self) -> f64 {
        self.tf
    }
    /// Dimension `2N` of the Hamiltonian state `y = [z, λ]`.
    pub fn dimension(&self) -> usize {
        self.system.dimension()
    }
    /// Conditions on the augmented state at `t0` (length `N`).
    pub fn initial_conditions(&self) -> &[Boundary] {
        &self.initial
    }
    /// Conditions on the augmented state at `tf` (length `N`).
    pub fn terminal_conditions(&self) -> &[Boundary] {
        &self.terminal
    }
    /// Names of all plant parameters.
    pub fn parameter_names(&self) -> &[String] {
        &self.parameter_names
    }
    /// Names of the desensitized parameters.
    pub fn desensitized_names(&self) -> Vec<String> {
        self.system
            .desensitized()
            .iter()
            .map(|&i| self.parameter_names[i].clone())
            .collect()
    }

    /// Sets the terminal target of the fixed sensitivities, `S(tf) = target` (length `n·q`; entries
    /// of sensitivities left free by [`Self::set_sensitivity_conditions`] are ignored).
    pub fn set_sensitivity_target(&mut self, target: &[f64]) -> Result<(), ProblemError> {
        let n = self.system.states();
        let expected = self.system.augmented_states() - n;
        if target.len() != expected {
            return Err(ProblemError::DimensionMismatch {
                what: "sensitivity target",
                expected,
                found: target.len(),
            });
        }
        if let Some(i) = target.iter().position(|v| !v.is_finite()) {
            return Err(ProblemError::NonFinite {
                what: "sensitivity target",
                index: i,
            });
        }
        for (b, &v) in self.terminal[n..].iter_mut().zip(target) {
            if let Boundary::Fixed(_) = b {
                *b = Boundary::Fixed(v);
            }
        }
        if let Some(lin) = &mut self.linear {
            for (t, &i) in lin.target.iter_mut().zip(&lin.components) {
                *t = target[i - n];
            }
        }
        Ok(())
    }

    /// Replaces the terminal conditions of the sensitivities `components` (indices into the
    /// sensitivity block, `0..n·q`) by the linear conditions `A (S_I(tf) - target_I) = 0`, with
    /// `A` of full row rank `r < |I|` and the target `0` until [`Self::set_sensitivity_target`]
    /// moves it. The `|I| - r` remaining degrees of freedom are free, with the matching
    /// transversality conditions. Example: a motion that ends by sticking only needs `S(tf)`
    /// parallel to the arrival velocity, not zero.
    pub fn set_sensitivity_linear(
        &mut self,
        components: &[usize],
        matrix: DMatrix<f64>,
    ) -> Result<(), ProblemError> {
        let n = self.system.states();
        let ns = self.system.augmented_states() - n;
        let m = components.len();
        if matrix.ncols() != m || matrix.nrows() == 0 || matrix.nrows() >= m {
            return Err(ProblemError::DimensionMismatch {
                what: "linear sensitivity condition (columns; rows must be fewer)",
                expected: m,
                found: matrix.ncols(),
            });
        }
        if let Some(&bad) = components.iter().find(|&&i| i >= ns) {
            return Err(ProblemError::DimensionMismatch {
                what: "linear sensitivity condition component",
                expected: ns,
                found: bad,
            });
        }
        if let Some(i) = matrix.iter().position(|v| !v.is_finite()) {
            return Err(ProblemError::NonFinite {
                what: "linear sensitivity condition",
                index: i,
            });
        }
        let r = matrix.nrows();
        let eig = (matrix.transpose() * &matrix).symmetric_eigen();
        let scale = eig.eigenvalues.amax().max(f64::MIN_POSITIVE);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        if eig.eigenvalues[order[m - r]] <= 1e-12 * scale {
            return Err(ProblemError::InvalidParameter {
                name: "linear sensitivity condition".into(),
                value: eig.eigenvalues[order[m - r]],
                reason: "the matrix must have full row rank",
            });
        }
        let mut null = DMatrix::zeros(m, m - r);
        for (j, &k) in order[..m - r].iter().enumerate() {
            null.set_column(j, &eig.eigenvectors.column(k));
        }
        self.linear = Some(LinearCondition {
            components: components.iter().map(|&i| n + i).collect(),
            matrix,
            null,
            target: vec![0.0; m],
        });
        Ok(())
    }

    /// Replaces the terminal conditions of the sensitivities (length `n·q`, in the order of the
    /// augmented state `[S₁, …, S_q]`). A free sensitivity gets `λ_S(tf) = 0`; a fixed one keeps
    /// its target until [`Self::set_sensitivity_target`] moves it. This is how a component whose
    /// sensitivity vanishes identically (the duration of a free-time arc) is left out.
    pub fn set_sensitivity_conditions(
        &mut self,
        conditions: &[Boundary],
    ) -> Result<(), ProblemError> {
        let n = self.system.states();
        let expected = self.system.augmented_states() - n;
        if conditions.len() != expected {
            return Err(ProblemError::DimensionMismatch {
                what: "sensitivity conditions",
                expected,
                found: conditions.len(),
            });
        }
        if let Some(i) = conditions
            .iter()
            .position(|b| matches!(b, Boundary::Fixed(v) if !v.is_finite()))
        {
            return Err(ProblemError::NonFinite {
                what: "sensitivity conditions",
                index: i,
            });
        }
        self.terminal[n..].copy_from_slice(conditions);
        Ok(())
    }

    /// `Ok` when `y0`, `yf` (and `out`, if given) all have length `2N`.
    fn check_boundary_lengths(
        &self,
        y0: Option<&[f64]>,
        yf: &[f64],
        out: Option<usize>,
    ) -> Result<(), ProblemError> {
        let d = self.dimension();
        let lengths = [
            ("y(t0)", y0.map(<[f64]>::len)),
            ("y(tf)", Some(yf.len())),
            ("boundary residual", out),
        ];
        for (what, found) in lengths {
            if let Some(found) = found
                && found != d
            {
                return Err(ProblemError::DimensionMismatch {
                    what,
                    expected: d,
                    found,
                });
            }
        }
        Ok(())
    }

    /// [`Self::boundary_residual`] with its lengths checked: `y0`, `yf` and `out` must all
    /// have length `2N` ([`ProblemError::DimensionMismatch`] otherwise).
    pub fn try_boundary_residual(
        &self,
        y0: &[f64],
        yf: &[f64],
        out: &mut [f64],
    ) -> Result<(), ProblemError> {
        self.check_boundary_lengths(Some(y0), yf, Some(out.len()))?;
        self.boundary_residual_unchecked(y0, yf, out);
        Ok(())
    }

    /// [`Self::boundary_jacobians`] with the length of `yf` checked (`2N`,
    /// [`ProblemError::DimensionMismatch`] otherwise).
    pub fn try_boundary_jacobians(
        &self,
        yf: &[f64],
    ) -> Result<(DMatrix<f64>, DMatrix<f64>), ProblemError> {
        self.check_boundary_lengths(None, yf, None)?;
        Ok(self.boundary_jacobians_unchecked(yf))
    }

    /// Boundary residual `r(y(t0), y(tf))` (length `2N`): `N` rows at `t0`, then `N` at `tf`.
    ///
    /// The solvers call this in their inner loops with slices they sized themselves. Slices
    /// of the wrong length do not panic: every entry of `out` is set to NaN instead, which
    /// the nonlinear solvers report as a non-finite residual. [`Self::try_boundary_residual`]
    /// returns the typed error.
    pub fn boundary_residual(&self, y0: &[f64], yf: &[f64], out: &mut [f64]) {
        if self
            .check_boundary_lengths(Some(y0), yf, Some(out.len()))
            .is_err()
        {
            out.fill(f64::NAN);
            return;
        }
        self.boundary_residual_unchecked(y0, yf, out);
    }

    fn boundary_residual_unchecked(&self, y0: &[f64], yf: &[f64], out: &mut [f64]) {
        let nz = self.system.augmented_states();
        let n = self.system.states();
        let grad = self.system.terminal_gradient(&yf[..n]);
        for i in 0..nz {
            out[i] = match self.initial[i] {
                Boundary::Fixed(a) => y0[i] - a,
                Boundary::Free => y0[nz + i],
            };
            out[nz + i] = match self.terminal[i] {
                Boundary::Fixed(b) => yf[i] - b,
                Boundary::Free => yf[nz + i] - if i < n { grad[i] } else { 0.0 },
            };
        }
        if let Some(lin) = &self.linear {
            let r = lin.matrix.nrows();
            for (row, &c) in lin.components.iter().enumerate() {
                out[nz + c] = if row < r {
                    (0..lin.components.len())
                        .map(|j| lin.matrix[(row, j)] * (yf[lin.components[j]] - lin.target[j]))
                        .sum()
                } else {
                    (0..lin.components.len())
                        .map(|j| lin.null[(j, row - r)] * yf[nz + lin.components[j]])
                        .sum()
                };
            }
        }
    }

    /// Jacobians of [`Self::boundary_residual`] with respect to `y(t0)` and `y(tf)`, each `2N × 2N`.
    ///
    /// A `yf` not of length `2N` gives two `2N × 2N` matrices of NaN rather than a panic;
    /// [`Self::try_boundary_jacobians`] returns the typed error.
    pub fn boundary_jacobians(&self, yf: &[f64]) -> (DMatrix<f64>, DMatrix<f64>) {
        if self.check_boundary_lengths(None, yf, None).is_err() {
            let d = self.dimension();
            return (
                DMatrix::from_element(d, d, f64::NAN),
                DMatrix::from_element(d, d, f64::NAN),
            );
        }
        self.boundary_jacobians_unchecked(yf)
    }

    fn boundary_jacobians_unchecked(&self, yf: &[f64]) -> (DMatrix<f64>, DMatrix<f64>) {
        let nz = self.system.augmented_states();
        let n = self.system.states();
        let d = 2 * nz;
        let mut b0 = DMatrix::zeros(d, d);
        let mut bf = DMatrix::zeros(d, d);
        let hess = self.system.terminal_hessian(&yf[..n]);
        for i in 0..nz {
            match self.initial[i] {
                Boundary::Fixed(_) => b0[(i, i)] = 1.0,
                Boundary::Free => b0[(i, nz + i)] = 1.0,
            }
            match self.terminal[i] {
                Boundary::Fixed(_) => bf[(nz + i, i)] = 1.0,
                Boundary::Free => {
                    bf[(nz + i, nz + i)] = 1.0;
                    if i < n {
                        for j in 0..n {
                            bf[(nz + i, j)] -= hess[(i, j)];
                        }
                    }
                }
            }
        }
        if let Some(lin) = &self.linear {
            let r = lin.matrix.nrows();
            for (row, &c) in lin.components.iter().enumerate() {
                for k in 0..d {
                    bf[(nz + c, k)] = 0.0;
                }
                for (j, &cj) in lin.components.iter().enumerate() {
                    if row < r {
                        bf[(nz + c, cj)] = lin.matrix[(row, j)];
                    } else {
                        bf[(nz + c, nz + cj)] = lin.null[(j, row - r)];
                    }
                }
            }
        }
        (b0, bf)
    }

    /// The default guess at time `t`: states on the straight line between the fixed boundary
    /// values (a free end takes the other end's value, or 0), sensitivities and costates zero.
    pub fn default_guess(&self, t: f64) -> DVector<f64> {
        let nz = self.system.augmented_states();
        let s = (t - self.t0) / (self.tf - self.t0);
        let mut y = DVector::zeros(2 * nz);
        for i in 0..nz {
            let (a, b) = match (self.initial[i], self.terminal[i]) {
                (Boundary::Fixed(a), Boundary::Fixed(b)) => (a, b),
                (Boundary::Fixed(a), Boundary::Free) => (a, a),
                (Boundary::Free, Boundary::Fixed(b)) => (b, b),
                (Boundary::Free, Boundary::Free) => (0.0, 0.0),
            };
            y[i] = a + s * (b - a);
        }
        y
    }
}
