use desens::cases::exact_friction::{ExactOptions, arc_problem};
use desens::free_time::Duration;
use desens::shooting::{Guess, MultipleShooting, Nodes, ShootingOptions};
use desens::solution::Solution;
use desens::integrate::IntegratorOptions;
use nalgebra::DVector;
use std::time::Instant;
const X0: f64 = std::f64::consts::FRAC_PI_2;
fn line(t: f64) -> impl Fn(f64) -> DVector<f64> {
    move |s: f64| { let mut y = DVector::zeros(10); y[0] = s * X0; y[4] = t; y }
}
fn opts(tol: f64, kk: usize, ntol: f64, maxit: u64) -> ShootingOptions {
    let mut o = ExactOptions::default().shooting;
    o.integrator.rtol = tol; o.integrator.atol = tol; o.nodes = Nodes::Uniform(kk);
    o.nonlinear.tolerance = ntol; o.nonlinear.max_iterations = maxit;
    o
}
fn tol(t: f64) -> IntegratorOptions { IntegratorOptions { rtol: t, atol: t, ..Default::default() } }
fn solve(o: &ShootingOptions, free: Option<f64>, g: &Guess, jt: Option<f64>) -> Solution {
    let p = arc_problem(1.0, match free { None => Duration::Free, Some(t) => Duration::Fixed(t) }, false).unwrap();
    let solver = MultipleShooting::new(o.clone()).unwrap();
    match jt { None => solver.solve(&p, g).unwrap(), Some(jt) => solver.solve_with_jacobian_integrator(&p, g, &tol(jt)).unwrap() }
}
fn estimate(s: &Solution) -> f64 {
    let y = s.evaluate(0.0);
    let (t0, j, h) = (y[4], s.cost, y[9]);
    let jp = -h;
    let a = (j - jp * t0) * t0.powi(3) / 4.0;
    let b = jp + 3.0 * a / t0.powi(4);
    (3.0 * a / b).powf(0.25)
}
fn poly(t: f64) -> impl Fn(f64) -> DVector<f64> {
    let ml2 = 0.3 * 0.49;
    move |s: f64| {
        let p = 10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5);
        let p1 = 30.0 * s * s - 60.0 * s.powi(3) + 30.0 * s.powi(4);
        let p2 = 60.0 * s - 180.0 * s * s + 120.0 * s.powi(3);
        let p3 = 60.0 - 360.0 * s + 360.0 * s * s;
        let mut y = DVector::zeros(10);
        y[0] = X0 * p; y[1] = X0 * p1 / t; y[2] = ml2 * X0 * p2 / (t * t); y[3] = ml2 * X0 * p3 / (t * t * t); y[4] = t;
        y
    }
}
#[derive(Clone, Copy, Debug)]
struct Cfg { t0: f64, lt: f64, kl: usize, ljt: Option<f64>, jt: f64, fixed_its: u64, ntol: f64, poly: bool }
const C: Cfg = Cfg { t0: 1.0, lt: 1e-6, kl: 4, ljt: Some(1e-4), jt: 1e-6, fixed_its: 1, ntol: 1e-5, poly: false };
fn chain(c: Cfg) -> (f64, String) {
    let tight = ExactOptions::default().shooting;
    let mut info = String::new();
    let gl = line(c.t0);
    let gp = poly(c.t0);
    let g: &dyn Fn(f64) -> DVector<f64> = if c.poly { &gp } else { &gl };
    let b = if c.fixed_its > 0 {
        let a = solve(&opts(c.lt, c.kl, 1e-10, c.fixed_its), Some(c.t0), &Guess::Function(g), c.ljt);
        solve(&opts(c.lt, c.kl, c.ntol, 50), None, &Guess::Solution(&a), c.ljt)
    } else {
        solve(&opts(c.lt, c.kl, c.ntol, 50), None, &Guess::Function(g), c.ljt)
    };
    info += &format!("free it {} conv {} ", b.counters.newton_iterations, b.converged());
    let s = solve(&tight, None, &Guess::Solution(&b), Some(c.jt));
    info += &format!("polish it {} conv {} J {:.12} res {:.1e}", s.counters.newton_iterations, s.converged(), s.cost, s.residual_norm);
    (s.cost, info)
}
fn main() {
    let cfgs: Vec<Cfg> = vec![
        C,
        Cfg { ntol: 1e-4, ..C },
        Cfg { ntol: 1e-3, ..C },
        Cfg { fixed_its: 2, ..C },
        Cfg { fixed_its: 0, ..C },
        Cfg { fixed_its: 0, poly: true, ..C },
        Cfg { poly: true, ..C },
        Cfg { t0: 1.2, ..C },
        Cfg { t0: 2.0, ..C },
        Cfg { t0: 1.5, ..C },
        Cfg { kl: 8, ..C },
        Cfg { kl: 2, ..C },
        Cfg { ljt: Some(1e-3), ..C },
        Cfg { jt: 1e-5, ..C },
        Cfg { lt: 3e-7, ..C },
        Cfg { lt: 3e-6, ..C },
        Cfg { t0: 0.8, ..C },
    ];
    let which: usize = std::env::args().nth(1).map(|a| a.parse().unwrap()).unwrap_or(usize::MAX);
    let reps: usize = std::env::args().nth(2).map(|a| a.parse().unwrap()).unwrap_or(7);
    if which >= 100 {
        let tight = ExactOptions::default().shooting;
        let conv = desens::cases::exact_friction::nominal(&ExactOptions::default()).unwrap().arcs[0].solution.clone();
        let b = solve(&opts(1e-6, 4, 1e-5, 50), None, &Guess::Solution(&conv), None);
        for _ in 0..reps {
            match which {
                100 => { desens::cases::exact_friction::nominal(&ExactOptions::default()).unwrap(); }
                101 => { solve(&tight, None, &Guess::Solution(&conv), None); }
                102 => { solve(&tight, None, &Guess::Solution(&b), Some(1e-6)); }
                103 => { solve(&tight, None, &Guess::Solution(&b), None); }
                105 => { for t in [0.8, 1.0, 1.1, 1.2, 1.218, 1.3, 1.5, 2.0] { let g = line(t); let a = solve(&ExactOptions::default().shooting, Some(t), &Guess::Function(&g), None); let y = a.evaluate(0.0); let y1 = a.evaluate(1.0); println!("T {t} J {:.6} lT0 {:.6} lT1 {:.2e} conv {}", a.cost, y[9], y1[9], a.converged()); } }
                106 | 107 | 108 | 109 => {
                    let g = line(2.0);
                    let s = match which {
                        106 => solve(&tight, Some(2.0), &Guess::Function(&g), Some(1e-6)),
                        107 => { let a = solve(&opts(1e-6, 4, 1e-10, 1), Some(2.0), &Guess::Function(&g), Some(1e-4)); solve(&tight, Some(2.0), &Guess::Solution(&a), Some(1e-6)) }
                        108 => { let a = solve(&opts(1e-6, 4, 1e-10, 2), Some(2.0), &Guess::Function(&g), Some(1e-4)); solve(&tight, Some(2.0), &Guess::Solution(&a), Some(1e-6)) }
                        _ => { let a = solve(&opts(1e-6, 8, 1e-10, 1), Some(2.0), &Guess::Function(&g), Some(1e-6)); solve(&tight, Some(2.0), &Guess::Solution(&a), Some(1e-6)) }
                    };
                    if reps == 1 { println!("J {:.12} it {} res {:.1e} conv {}", s.cost, s.counters.newton_iterations, s.residual_norm, s.converged()); }
                }
                104 => { desens::cases::exact_friction::nominal_moving(&ExactOptions::default()).unwrap(); }
                _ => {}
            }
        }
        return;
    }
    for (ci, &c) in cfgs.iter().enumerate() {
        if which != usize::MAX && ci != which { continue; }
        let mut ts = vec![]; let mut info = String::new();
        for _ in 0..reps { let st = Instant::now(); info = chain(c).1; ts.push(st.elapsed().as_secs_f64()*1e3); }
        ts.sort_by(f64::total_cmp);
        println!("{c:?}: {:.2} ms (min {:.2}) | {info}", ts[reps/2], ts[0]);
    }
}
