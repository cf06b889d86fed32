//! Exploration: direct single shooting on the exact stick-slip plant, robust w.r.t. c.
use desens::cases::exact_friction::*;
use desens::cases::flexible_link::FlexibleLink;
use desens::cases::stick_slip::{self, StickSlipOptions};
use desens::simulate::Trajectory;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use std::f64::consts::FRAC_PI_2;

const TF: f64 = 2.0;
const C0: f64 = 5.0;

struct Setup { n: usize, opts: StickSlipOptions, samples: usize, hc: f64 }

impl Setup {
    fn grid(&self) -> Vec<f64> { (0..=self.n).map(|i| TF * i as f64 / self.n as f64).collect() }
    fn ctrl<'a>(&'a self, u: &'a [f64]) -> impl Fn(f64) -> f64 + 'a {
        let n = self.n;
        move |t: f64| {
            let x = (t / TF * n as f64).clamp(0.0, n as f64);
            let i = (x.floor() as usize).min(n - 1);
            let s = x - i as f64;
            u[i] * (1.0 - s) + u[i + 1] * s
        }
    }
    fn sim(&self, u: &[f64], c: f64) -> Trajectory {
        let p = FlexibleLink::default().parameters_with(&[("c", c)]).unwrap();
        stick_slip::simulate(&p, &[0.0; 4], 0.0, TF, self.ctrl(u), &self.opts).unwrap().trajectory
    }
    /// [x(tf) - xf (4), S(tf) (4), Γ samples (M)]
    fn outputs(&self, u: &[f64]) -> DVector<f64> {
        let (a, b, m) = (self.sim(u, C0), self.sim(u, C0 + self.hc), self.sim(u, C0 - self.hc));
        let xa = a.state(TF); let xb = b.state(TF); let xm = m.state(TF);
        let mut out = DVector::zeros(8 + self.samples + 1);
        for k in 0..4 { out[k] = xa[k] - if k == 0 { FRAC_PI_2 } else { 0.0 }; out[4 + k] = (xb[k] - xm[k]) / (2.0 * self.hc); }
        for j in 0..=self.samples { out[8 + j] = a.state(TF * j as f64 / self.samples as f64)[2]; }
        out
    }
    fn cost_parts(&self, u: &[f64], y: &DVector<f64>) -> (f64, DVector<f64>) {
        // simpson weights on Γ samples
        let m = self.samples; let h = TF / m as f64;
        let w = DVector::from_fn(m + 1, |j, _| h / 3.0 * if j == 0 || j == m { 1.0 } else if j % 2 == 1 { 4.0 } else { 2.0 });
        let g = y.rows(8, m + 1);
        let jg: f64 = (0..=m).map(|j| 0.5 * w[j] * (g[j] / C0).powi(2)).sum();
        let hu = TF / self.n as f64;
        let ju: f64 = (0..self.n).map(|i| hu / 3.0 * (u[i]*u[i] + u[i]*u[i+1] + u[i+1]*u[i+1])).sum::<f64>() * 0.5;
        (ju + jg, w)
    }
    fn mass(&self) -> DMatrix<f64> {
        let hu = TF / self.n as f64; let n = self.n;
        let mut mm = DMatrix::zeros(n + 1, n + 1);
        for i in 0..n { mm[(i,i)] += hu/3.0; mm[(i+1,i+1)] += hu/3.0; mm[(i,i+1)] += hu/6.0; mm[(i+1,i)] += hu/6.0; }
        mm
    }
}

fn main() {
    let n: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(50);
    let mut setup = Setup { n, opts: StickSlipOptions::default(), samples: 400, hc: 5e-3 };
    setup.opts.integrator.rtol = 1e-11; setup.opts.integrator.atol = 1e-11;
    setup.opts.breakpoints = setup.grid();
    let start = std::env::args().nth(2).unwrap_or("onemode".into());
    let plan = match start.as_str() { "nominal" => nominal(&ExactOptions::default()).unwrap(), "moving" => nominal_moving(&ExactOptions::default()).unwrap(), _ => robust_one_mode(&ExactOptions::default()).unwrap() };
    let mut u: Vec<f64> = setup.grid().iter().map(|&t| plan.control(t)).collect();
    let skip4 = std::env::args().nth(4).is_some();
    let mm = setup.mass();
    let lchol = mm.clone().cholesky().unwrap().l(); // M = L L^T, u^T M u = |L^T u|^2
    let delta = 1e-5;
    let m = setup.samples;
    let hs = TF / m as f64;
    let wsq = DVector::from_fn(m + 1, |j, _| (hs / 3.0 * if j == 0 || j == m { 1.0 } else if j % 2 == 1 { 4.0 } else { 2.0 }).sqrt() / C0);
    // residual R = [sqrt(rho)(C + mu/rho) (8); L^T u (n+1); sqrt(w) Γ / c (m+1)]
    let resid = |y: &DVector<f64>, u: &[f64], rho: f64, mu: &DVector<f64>| -> DVector<f64> {
        let mut r = DVector::zeros(8 + n + 1 + m + 1);
        for k in 0..8 { if k == 4 && skip4 { continue; } r[k] = rho.sqrt() * (y[k] + mu[k] / rho); }
        let ru = lchol.transpose() * DVector::from_column_slice(u);
        r.rows_mut(8, n + 1).copy_from(&ru);
        for j in 0..=m { r[8 + n + 1 + j] = wsq[j] * y[8 + j]; }
        r
    };
    let iters: usize = std::env::args().nth(3).map(|s| s.parse().unwrap()).unwrap_or(40);
    let mut rho = 100.0;
    let mut mu = DVector::zeros(8);
    let mut nu = 1e-3;
    let mut y = setup.outputs(&u);
    let mut it = 0;
    for outer in 0..12 {
        let mut r = resid(&y, &u, rho, &mu);
        nu = 1e-3;
        for _inner in 0..iters {
            it += 1;
            let cols: Vec<DVector<f64>> = (0..=n).into_par_iter().map(|i| {
                let mut up = u.clone(); up[i] += delta;
                (setup.outputs(&up) - &y) / delta
            }).collect();
            let jy = DMatrix::from_columns(&cols);
            let mut jr = DMatrix::zeros(r.len(), n + 1);
            for k in 0..8 { if k == 4 && skip4 { continue; } jr.row_mut(k).copy_from(&(jy.row(k) * rho.sqrt())); }
            jr.view_mut((8, 0), (n + 1, n + 1)).copy_from(&lchol.transpose());
            for j in 0..=m { jr.row_mut(8 + n + 1 + j).copy_from(&(jy.row(8 + j) * wsq[j])); }
            let jtj = jr.transpose() * &jr;
            let g = jr.transpose() * &r;
            let f0 = r.norm_squared();
            let mut accepted = false;
            for _ in 0..20 {
                let mut a = jtj.clone();
                for i in 0..=n { a[(i, i)] += nu * (1.0 + jtj[(i, i)]); }
                let d = a.lu().solve(&(-&g)).unwrap();
                let ut: Vec<f64> = u.iter().zip(d.iter()).map(|(x, dx)| x + dx).collect();
                let yt = setup.outputs(&ut);
                let rt = resid(&yt, &ut, rho, &mu);
                if rt.norm_squared() < f0 {
                    u = ut; y = yt; r = rt; nu = (nu / 3.0).max(1e-9); accepted = true; break;
                }
                nu *= 4.0;
            }
            if !accepted || (f0 - r.norm_squared()) < 1e-12 * f0 { break; }
        }
        let (j, _) = setup.cost_parts(&u, &y);
        let mut cvec = y.rows(0, 8).into_owned();
        let s_theta = cvec[4];
        if skip4 { cvec[4] = 0.0; }
        mu += &cvec * rho;
        let peaks: Vec<f64> = [4.0, 5.0, 6.0].iter().map(|&c| {
            let p = FlexibleLink::default().parameters_with(&[("c", c)]).unwrap();
            let mut o = setup.opts.clone(); o.breakpoints.push(TF);
            let uu = u.clone(); let s = setup.ctrl(&uu);
            let sim = stick_slip::simulate(&p, &[0.0; 4], 0.0, TF + 5.0, |t| if t > TF { 0.0 } else { s(t) }, &o).unwrap();
            desens::cases::flexible_link::peak_residual_vibration(&sim.trajectory, TF, c)
        }).collect();
        println!("outer {outer} (it {it}): S_th={s_theta:.2e} J={j:.8} |c|inf={:.2e} rho={rho:.0e} nu={nu:.1e} peaks c=4,5,6: {:.2e} {:.2e} {:.2e} mu={:.3?}", cvec.amax(), peaks[0], peaks[1], peaks[2], mu.as_slice());
        if cvec.amax() > 1e-3 { rho *= 10.0; }
        if cvec.amax() < 1e-9 { break; }
    }
    let sim = setup.sim(&u, C0);
    for i in 0..=40 { let t = TF * i as f64 / 40.0; let x = sim.state(t); println!("t={t:.2} u={:+.4} w={:+.4} G={:+.4}", setup.ctrl(&u)(t), x[1], x[2]); }
}
