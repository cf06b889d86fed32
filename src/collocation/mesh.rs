//! Residual estimate and mesh refinement (see the [module docs](super)).

use super::system::*;
use super::*;

/// A planned refinement of the mesh.
#[derive(Clone, Debug)]
pub(super) struct Refinement {
    pub(super) t: Vec<f64>,
    pub(super) y: Vec<f64>,
    /// For each new node, its index on the previous mesh if it was a node there.
    pub(super) old_node: Vec<Option<usize>>,
    /// For each new interval, its index on the previous mesh if it was an interval there.
    pub(super) old_interval: Vec<Option<usize>>,
    pub(super) added: usize,
    pub(super) removed: usize,
}

impl<P: Plant> CollocationSystem<'_, P> {
    /// RMS relative residual of every interval at the current (evaluated) iterate.
    pub(super) fn rms_residuals(&mut self) -> Result<Vec<f64>, CollocationError> {
        let (d, half, m) = (self.d, self.half, self.nodes());
        let system = self.problem.system();
        let offset = 0.5 * (3.0_f64 / 7.0).sqrt();
        let mut value = vec![0.0; d];
        let mut slope = vec![0.0; d];
        let mut field = vec![0.0; d];
        let mut out = Vec::with_capacity(m - 1);
        for i in 0..m - 1 {
            let hi = self.h[i];
            let it = &self.current;
            let (y0, y1) = (&it.y[i * d..(i + 1) * d], &it.y[(i + 1) * d..(i + 2) * d]);
            let (f0, f1) = (&it.f[i * d..(i + 1) * d], &it.f[(i + 1) * d..(i + 2) * d]);
            let col = &it.residual[half + i * d..half + (i + 1) * d];
            let fm = &it.f_mid[i * d..(i + 1) * d];
            let mut mid = 0.0;
            for k in 0..d {
                let r = 1.5 * col[k] / hi / (1.0 + fm[k].abs());
                mid += r * r;
            }
            let mut sides = 0.0;
            for theta in [0.5 - offset, 0.5 + offset] {
                cubic_hermite(theta, hi, y0, f0, y1, f1, &mut value, Some(&mut slope));
                let time = self.t[i] + theta * hi;
                self.work.rhs_evaluations += 1;
                system
                    .field(time, &value, &mut field)
                    .map_err(|source| CollocationError::Pmp { time, source })?;
                for k in 0..d {
                    let r = (slope[k] - field[k]) / (1.0 + field[k].abs());
                    sides += r * r;
                }
            }
            out.push((0.5 * (32.0 / 45.0 * mid + 49.0 / 90.0 * sides)).sqrt());
        }
        Ok(out)
    }

    /// Plans the next mesh from the RMS residuals.
    pub(super) fn refined_mesh(&self, rms: &[f64]) -> Refinement {
        let (d, m) = (self.d, self.nodes());
        let tol = self.options.tolerance;
        let low = self.options.removal_threshold * tol;
        // Interior nodes to remove: both neighbouring intervals far below the tolerance, and
        // no two removals in a row (each merges a pair of intervals).
        let mut remove = vec![false; m];
        if low > 0.0 {
            let mut j = 1;
            while j + 1 < m {
                if rms[j - 1] < low && rms[j] < low {
                    remove[j] = true;
                    j += 2;
                } else {
                    j += 1;
                }
            }
        }
        let capacity = m + 2 * rms.len();
        let mut plan = Refinement {
            t: Vec::with_capacity(capacity),
            y: Vec::with_capacity(capacity * d),
            old_node: Vec::with_capacity(capacity),
            old_interval: Vec::with_capacity(capacity),
            added: 0,
            removed: 0,
        };
        let mut value = vec![0.0; d];
        let it = &self.current;
        for i in 0..m {
            if remove[i] {
                plan.removed += 1;
            } else {
                plan.t.push(self.t[i]);
                plan.y.extend_from_slice(&it.y[i * d..(i + 1) * d]);
                plan.old_node.push(Some(i));
            }
            if i + 1 == m {
                break;
            }
            let parts = match self.options.insertion {
                NodeInsertion::SolveBvp => {
                    if rms[i] >= 100.0 * tol {
                        3
                    } else if rms[i] > tol {
                        2
                    } else {
                        1
                    }
                }
                NodeInsertion::Predicted { max_per_interval } => {
                    if rms[i] > tol {
                        // The residual scales as h³: aim at half the tolerance.
                        let k = (2.0 * rms[i] / tol).cbrt().ceil();
                        (k as usize).clamp(2, max_per_interval + 1)
                    } else {
                        1
                    }
                }
            };
            let hi = self.h[i];
            for p in 1..parts {
                let theta = p as f64 / parts as f64;
                cubic_hermite(
                    theta,
                    hi,
                    &it.y[i * d..(i + 1) * d],
                    &it.f[i * d..(i + 1) * d],
                    &it.y[(i + 1) * d..(i + 2) * d],
                    &it.f[(i + 1) * d..(i + 2) * d],
                    &mut value,
                    None,
                );
                plan.t.push(self.t[i] + theta * hi);
                plan.y.extend_from_slice(&value);
                plan.old_node.push(None);
                plan.added += 1;
            }
        }
        plan.old_interval
            .extend(plan.old_node.windows(2).map(|w| match (w[0], w[1]) {
                (Some(a), Some(b)) if b == a + 1 => Some(a),
                _ => None,
            }));
        plan
    }

    /// Moves to a refined mesh: values from the cubic interpolant, fields reused where the
    /// nodes or intervals are unchanged. The Jacobian source stays (it is interpolated).
    pub(super) fn apply_refinement(&mut self, plan: Refinement) -> Result<(), CollocationError> {
        let d = self.d;
        // The old values move to the trial iterate, whose memory the new mesh then reuses.
        std::mem::swap(&mut self.current, &mut self.trial);
        let Refinement {
            t,
            y,
            old_node,
            old_interval,
            ..
        } = plan;
        self.set_mesh(t, y);
        let m = self.nodes();
        let old = &self.trial;
        let known_nodes: Vec<bool> = old_node.iter().map(Option::is_some).collect();
        for (k, o) in old_node.iter().enumerate() {
            if let Some(i) = *o {
                self.current.f[k * d..(k + 1) * d].copy_from_slice(&old.f[i * d..(i + 1) * d]);
            }
        }
        let known_midpoints: Vec<bool> = old_interval.iter().map(Option::is_some).collect();
        for (k, o) in old_interval.iter().enumerate() {
            if let Some(i) = *o {
                self.current.y_mid[k * d..(k + 1) * d]
                    .copy_from_slice(&old.y_mid[i * d..(i + 1) * d]);
                self.current.f_mid[k * d..(k + 1) * d]
                    .copy_from_slice(&old.f_mid[i * d..(i + 1) * d]);
            }
        }
        Self::evaluate(
            self.problem,
            &self.t,
            &self.h,
            &mut self.current,
            &mut self.bc,
            &mut self.work,
            &known_nodes,
            &known_midpoints,
        )
        .map_err(|(time, source)| CollocationError::Pmp { time, source })?;
        self.trial.resize(m, d);
        Ok(())
    }
}
