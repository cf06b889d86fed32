//! The discretised collocation system on one mesh: its unknowns, residual, Jacobian blocks and
//! workspaces, and the solution built from it (see the [module docs](super)).

use super::*;
use crate::linalg::LinalgError;

// ---------------------------------------------------------------------------------------------
// The discretised system
// ---------------------------------------------------------------------------------------------

/// Work counters of one solve.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Work {
    pub(super) newton_iterations: u64,
    pub(super) residual_evaluations: u64,
    pub(super) jacobian_evaluations: u64,
    pub(super) rhs_evaluations: u64,
    pub(super) field_jacobians: u64,
    pub(super) jacobian_vector_products: u64,
}

/// Values of the discretisation at one iterate: `y`, `f = G(y)` at the nodes, the midpoint
/// values and fields, and the global residual.
#[derive(Clone, Debug, Default)]
pub(super) struct Iterate {
    pub(super) y: Vec<f64>,
    pub(super) f: Vec<f64>,
    pub(super) y_mid: Vec<f64>,
    pub(super) f_mid: Vec<f64>,
    pub(super) residual: Vec<f64>,
}

impl Iterate {
    /// Sizes the buffers for `nodes` mesh points; their contents are dead afterwards.
    pub(super) fn resize(&mut self, nodes: usize, d: usize) {
        for v in [
            &mut self.y,
            &mut self.f,
            &mut self.y_mid,
            &mut self.f_mid,
            &mut self.residual,
        ] {
            v.clear();
        }
        self.y.resize(nodes * d, 0.0);
        self.f.resize(nodes * d, 0.0);
        self.y_mid.resize((nodes - 1) * d, 0.0);
        self.f_mid.resize((nodes - 1) * d, 0.0);
        self.residual.resize(nodes * d, 0.0);
    }
}

/// Value and time-derivative of the cubic Hermite interpolant on `[t_i, t_i + h]` at `θ ∈ [0, 1]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn cubic_hermite(
    theta: f64,
    h: f64,
    y0: &[f64],
    f0: &[f64],
    y1: &[f64],
    f1: &[f64],
    value: &mut [f64],
    derivative: Option<&mut [f64]>,
) {
    let (s, s2, s3) = (theta, theta * theta, theta * theta * theta);
    let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
    let h10 = s3 - 2.0 * s2 + s;
    let h01 = -2.0 * s3 + 3.0 * s2;
    let h11 = s3 - s2;
    for k in 0..value.len() {
        value[k] = h00 * y0[k] + h * h10 * f0[k] + h01 * y1[k] + h * h11 * f1[k];
    }
    if let Some(dv) = derivative {
        let d00 = 6.0 * s2 - 6.0 * s;
        let d10 = 3.0 * s2 - 4.0 * s + 1.0;
        let d01 = -d00;
        let d11 = 3.0 * s2 - 2.0 * s;
        for k in 0..dv.len() {
            dv[k] = (d00 * y0[k] + d01 * y1[k]) / h + d10 * f0[k] + d11 * f1[k];
        }
    }
}

/// The collocation system of a problem on one mesh, with its workspaces.
pub(super) struct CollocationSystem<'a, P: Plant> {
    pub(super) problem: &'a Problem<P>,
    pub(super) options: &'a CollocationOptions,
    pub(super) d: usize,
    pub(super) half: usize,
    pub(super) t: Vec<f64>,
    pub(super) h: Vec<f64>,
    pub(super) current: Iterate,
    pub(super) trial: Iterate,
    pub(super) bc: Vec<f64>,
    pub(super) lu: BlockLu,
    /// `G_y` from the last AD evaluation, on the mesh where it was evaluated.
    pub(super) jacobians: JacobianSource,
    /// Scratch `d × d` blocks `A`, `B`, `C` of one interval.
    pub(super) block_a: Vec<f64>,
    pub(super) block_b: Vec<f64>,
    pub(super) block_c: Vec<f64>,
    pub(super) block_ca: Vec<f64>,
    pub(super) block_cb: Vec<f64>,
    pub(super) work: Work,
    pub(super) log: Vec<IterationRecord>,
}

/// The field Jacobians `G_y` (`d × d` column-major each) at the nodes and midpoints of the mesh
/// on which they were last evaluated by AD. On that mesh they are used as they are; on a
/// refined mesh they are interpolated in time (quadratically on each source interval through
/// its node, midpoint and node values), which gives the simplified-Newton matrix.
#[derive(Clone, Debug, Default)]
pub(super) struct JacobianSource {
    pub(super) t: Vec<f64>,
    pub(super) nodes: Vec<f64>,
    pub(super) midpoints: Vec<f64>,
    /// The source mesh is the current mesh.
    pub(super) on_current_mesh: bool,
}

impl JacobianSource {
    pub(super) fn is_empty(&self) -> bool {
        self.t.len() < 2
    }

    /// `G_y` at time `time` into `out`; `cursor` is the source interval to start the search
    /// from (times are visited in increasing order).
    pub(super) fn interpolate(&self, time: f64, cursor: &mut usize, out: &mut [f64]) {
        let dd = out.len();
        let last = self.t.len() - 2;
        while *cursor < last && time > self.t[*cursor + 1] {
            *cursor += 1;
        }
        let i = *cursor;
        let theta = (time - self.t[i]) / (self.t[i + 1] - self.t[i]);
        let a = &self.nodes[i * dd..(i + 1) * dd];
        let mid = &self.midpoints[i * dd..(i + 1) * dd];
        let b = &self.nodes[(i + 1) * dd..(i + 2) * dd];
        let l0 = 2.0 * (theta - 0.5) * (theta - 1.0);
        let lm = -4.0 * theta * (theta - 1.0);
        let l1 = 2.0 * theta * (theta - 0.5);
        for (((o, x), y), z) in out.iter_mut().zip(a).zip(mid).zip(b) {
            *o = l0 * x + lm * y + l1 * z;
        }
    }
}

impl<'a, P: Plant> CollocationSystem<'a, P> {
    pub(super) fn new(
        problem: &'a Problem<P>,
        options: &'a CollocationOptions,
        t: Vec<f64>,
        y: Vec<f64>,
    ) -> Self {
        let d = problem.dimension();
        let half = d / 2;
        let mut s = Self {
            problem,
            options,
            d,
            half,
            t: Vec::new(),
            h: Vec::new(),
            current: Iterate::default(),
            trial: Iterate::default(),
            bc: vec![0.0; d],
            lu: BlockLu::new(d),
            jacobians: JacobianSource::default(),
            block_a: vec![0.0; d * d],
            block_b: vec![0.0; d * d],
            block_c: vec![0.0; d * d],
            block_ca: vec![0.0; d * d],
            block_cb: vec![0.0; d * d],
            work: Work::default(),
            log: Vec::new(),
        };
        s.set_mesh(t, y);
        let m = s.nodes();
        s.trial.resize(m, d);
        s
    }

    pub(super) fn nodes(&self) -> usize {
        self.t.len()
    }

    pub(super) fn size(&self) -> usize {
        self.nodes() * self.d
    }

    /// Installs a new mesh with values `y` (length `M d`). The trial iterate is not resized (a refinement still reads the old values from it).
    pub(super) fn set_mesh(&mut self, t: Vec<f64>, y: Vec<f64>) {
        let (m, d) = (t.len(), self.d);
        self.h.clear();
        self.h.extend(t.windows(2).map(|w| w[1] - w[0]));
        self.t = t;
        self.current.resize(m, d);
        self.current.y.copy_from_slice(&y);
        self.jacobians.on_current_mesh = false;
    }

    /// Evaluates `f`, the midpoint values and the residual of `it.y`; `Err((t, e))` at the
    /// first failed evaluation of the field. Nodes with `known_nodes[i]` already hold their
    /// `f`, intervals with `known_midpoints[i]` their midpoint value and field (empty slices:
    /// nothing known).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn evaluate(
        problem: &Problem<P>,
        t: &[f64],
        h: &[f64],
        it: &mut Iterate,
        bc: &mut [f64],
        work: &mut Work,
        known_nodes: &[bool],
        known_midpoints: &[bool],
    ) -> Result<(), (f64, PmpError)> {
        let system = problem.system();
        let d = problem.dimension();
        let half = d / 2;
        let m = t.len();
        work.residual_evaluations += 1;
        for (i, &ti) in t.iter().enumerate() {
            if known_nodes.get(i) == Some(&true) {
                continue;
            }
            work.rhs_evaluations += 1;
            system
                .field(ti, &it.y[i * d..(i + 1) * d], &mut it.f[i * d..(i + 1) * d])
                .map_err(|e| (ti, e))?;
        }
        for i in 0..m - 1 {
            let hi = h[i];
            let (y0, y1) = (&it.y[i * d..(i + 1) * d], &it.y[(i + 1) * d..(i + 2) * d]);
            let (f0, f1) = (&it.f[i * d..(i + 1) * d], &it.f[(i + 1) * d..(i + 2) * d]);
            let fm = &mut it.f_mid[i * d..(i + 1) * d];
            if known_midpoints.get(i) != Some(&true) {
                let ym = &mut it.y_mid[i * d..(i + 1) * d];
                for k in 0..d {
                    ym[k] = 0.5 * (y0[k] + y1[k]) - 0.125 * hi * (f1[k] - f0[k]);
                }
                let tm = t[i] + 0.5 * hi;
                work.rhs_evaluations += 1;
                system.field(tm, ym, fm).map_err(|e| (tm, e))?;
            }
            let row = &mut it.residual[half + i * d..half + (i + 1) * d];
            for k in 0..d {
                row[k] = y1[k] - y0[k] - hi / 6.0 * (f0[k] + 4.0 * fm[k] + f1[k]);
            }
        }
        problem.boundary_residual(&it.y[..d], &it.y[(m - 1) * d..], bc);
        it.residual[..half].copy_from_slice(&bc[..half]);
        let n = m * d;
        it.residual[n - half..].copy_from_slice(&bc[half..]);
        if it.residual.iter().any(|v| !v.is_finite()) {
            return Err((t[m - 1], PmpError::NonFinite { time: t[m - 1] }));
        }
        Ok(())
    }

    pub(super) fn evaluate_current(&mut self) -> Result<(), CollocationError> {
        Self::evaluate(
            self.problem,
            &self.t,
            &self.h,
            &mut self.current,
            &mut self.bc,
            &mut self.work,
            &[],
            &[],
        )
        .map_err(|(time, source)| CollocationError::Pmp { time, source })
    }

    /// Evaluates `G_y` by AD at the nodes and midpoints of the current iterate; the current
    /// mesh becomes the Jacobian source.
    pub(super) fn evaluate_jacobians(&mut self) -> Result<(), CollocationError> {
        let (d, m) = (self.d, self.nodes());
        let dd = d * d;
        let system = self.problem.system();
        let source = &mut self.jacobians;
        source.t.clear();
        source.t.extend_from_slice(&self.t);
        source.nodes.resize(m * dd, 0.0);
        source.midpoints.resize((m - 1) * dd, 0.0);
        for i in 0..m {
            let time = self.t[i];
            self.work.field_jacobians += 1;
            let j = system
                .field_jacobian(time, &self.current.y[i * d..(i + 1) * d])
                .map_err(|source| CollocationError::Pmp { time, source })?;
            source.nodes[i * dd..(i + 1) * dd].copy_from_slice(j.as_slice());
        }
        for i in 0..m - 1 {
            let time = self.t[i] + 0.5 * self.h[i];
            self.work.field_jacobians += 1;
            let j = system
                .field_jacobian(time, &self.current.y_mid[i * d..(i + 1) * d])
                .map_err(|source| CollocationError::Pmp { time, source })?;
            source.midpoints[i * dd..(i + 1) * dd].copy_from_slice(j.as_slice());
        }
        source.on_current_mesh = true;
        Ok(())
    }

    /// Writes the collocation Jacobian built from the Jacobian source into the block storage.
    pub(super) fn assemble(&mut self) {
        let (d, half, m) = (self.d, self.half, self.nodes());
        let dd = d * d;
        let stride = 2 * d;
        self.lu.resize(m);
        self.work.jacobian_evaluations += 1;
        let (b0, bf) = self
            .problem
            .boundary_jacobians(&self.current.y[(m - 1) * d..]);
        let first = self.lu.panel_mut(0);
        for r in 0..half {
            for c in 0..d {
                first[r * stride + c] = b0[(r, c)];
            }
        }
        let source = &self.jacobians;
        let direct = source.on_current_mesh;
        let mut cursor = 0;
        if direct {
            self.block_b.copy_from_slice(&source.nodes[..dd]);
        } else {
            source.interpolate(self.t[0], &mut cursor, &mut self.block_b);
        }
        for i in 0..m - 1 {
            let hi = self.h[i];
            std::mem::swap(&mut self.block_a, &mut self.block_b);
            if direct {
                self.block_b
                    .copy_from_slice(&source.nodes[(i + 1) * dd..(i + 2) * dd]);
                self.block_c
                    .copy_from_slice(&source.midpoints[i * dd..(i + 1) * dd]);
            } else {
                source.interpolate(self.t[i] + 0.5 * hi, &mut cursor, &mut self.block_c);
                source.interpolate(self.t[i + 1], &mut cursor, &mut self.block_b);
            }
            // Column-major d × d blocks: A (node i), B (node i+1), C (midpoint).
            let (a, b, c) = (&self.block_a, &self.block_b, &self.block_c);
            multiply(c, a, &mut self.block_ca, d);
            multiply(c, b, &mut self.block_cb, d);
            let (ca, cb) = (&self.block_ca, &self.block_cb);
            let (h6, h3, h12) = (hi / 6.0, hi / 3.0, hi * hi / 12.0);
            // Rows N … N+d of panel i: [L_i  R_i]; the carried rows' right part starts at zero.
            let panel = self.lu.panel_mut(i);
            for row in panel[..half * stride].chunks_exact_mut(stride) {
                row[d..].fill(0.0);
            }
            for (r, row) in panel[half * stride..].chunks_exact_mut(stride).enumerate() {
                for col in 0..d {
                    let k = col * d + r;
                    let delta = if r == col { 1.0 } else { 0.0 };
                    row[col] = -delta - h6 * a[k] - h3 * c[k] - h12 * ca[k];
                    row[d + col] = delta - h6 * b[k] - h3 * c[k] + h12 * cb[k];
                }
            }
        }
        let last = self.lu.panel_mut(m - 1);
        for r in 0..half {
            for c in 0..d {
                last[(half + r) * stride + c] = bf[(half + r, c)];
            }
        }
    }

    /// Assembles and factorises the Jacobian, with `G_y` evaluated afresh at the current
    /// iterate if `fresh` (or if there is no Jacobian source yet); returns whether it was.
    pub(super) fn assemble_and_factor(&mut self, fresh: bool) -> Result<bool, CollocationError> {
        let fresh = fresh || self.jacobians.is_empty();
        if fresh {
            self.evaluate_jacobians()?;
        }
        self.assemble();
        let (mesh_nodes, size) = (self.nodes(), self.size());
        self.lu.factor().map_err(|e| match e {
            LinalgError::Singular { column } => CollocationError::SingularJacobian {
                mesh_nodes,
                column,
                size,
            },
            other => CollocationError::Linear(other),
        })?;
        Ok(fresh)
    }
}

impl<P: Plant> CollocationSystem<'_, P> {
    /// Dense-output solution at the current iterate.
    pub(super) fn build_solution(&mut self, method: String) -> Result<Solution, CollocationError> {
        let problem = self.problem;
        let system = problem.system();
        let (d, m) = (self.d, self.nodes());
        let controls = system.controls();
        let mut knots = Vec::with_capacity(m);
        for i in 0..m {
            let time = self.t[i];
            let y = &self.current.y[i * d..(i + 1) * d];
            let dy = self.current.f[i * d..(i + 1) * d].to_vec();
            let mut ddy = vec![0.0; d];
            let mut u = vec![0.0; controls];
            let pmp = |source| CollocationError::Pmp { time, source };
            self.work.jacobian_vector_products += 1;
            system
                .field_jacobian_vector_forward(time, y, &dy, &mut ddy)
                .map_err(pmp)?;
            system.optimal_control(time, y, &mut u).map_err(pmp)?;
            knots.push(Knot {
                t: time,
                y: y.to_vec(),
                dy,
                ddy,
                u,
            });
        }
        let n = self.size();
        let half = self.half;
        let residual = &self.current.residual;
        let boundary = max_abs(&residual[..half]).max(max_abs(&residual[n - half..]));
        let mut solution = Solution {
            method,
            states: system.states(),
            controls,
            desensitized: problem.desensitized_names(),
            t0: problem.t0(),
            tf: problem.tf(),
            nodes: self.t.clone(),
            knots,
            cost: 0.0,
            boundary_residual: boundary,
            interval_defects: Vec::new(),
            residual_norm: max_abs(residual),
            counters: SolveCounters::default(),
            termination: Termination::Converged,
            log: self.log.clone(),
            newton_matrix: None,
        };
        solution.cost = quadrature_cost(problem, &solution)
            .map_err(|source| CollocationError::CostQuadrature { source })?;
        Ok(solution)
    }
}

/// `out = x y` for column-major `d × d` matrices.
pub(super) fn multiply(x: &[f64], y: &[f64], out: &mut [f64], d: usize) {
    for (out_col, y_col) in out.chunks_exact_mut(d).zip(y.chunks_exact(d)) {
        out_col.fill(0.0);
        for (x_col, &ykc) in x.chunks_exact(d).zip(y_col) {
            for (o, xv) in out_col.iter_mut().zip(x_col) {
                *o += xv * ykc;
            }
        }
    }
}

pub(super) fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0_f64, |a, x| a.max(x.abs()))
}
