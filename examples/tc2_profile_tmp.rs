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
fn chain(t0: f64, lt: f64, kl: usize, ljt: Option<f64>, jt: f64, fixed: bool) -> (f64, String) {
    let tight = ExactOptions::default().shooting;
    let mut info = String::new();
    let g = line(t0);
    let b = if fixed {
        let a = solve(&opts(lt, kl, 1e-10, 1), Some(t0), &Guess::Function(&g), ljt);
        solve(&opts(lt, kl, lt * 10.0, 50), None, &Guess::Solution(&a), ljt)
    } else {
        solve(&opts(lt, kl, lt * 10.0, 50), None, &Guess::Function(&g), ljt)
    };
    info += &format!("free it {} conv {} ", b.counters.newton_iterations, b.converged());
    let c = solve(&tight, None, &Guess::Solution(&b), Some(jt));
    info += &format!("polish it {} conv {} J {:.12} res {:.1e}", c.counters.newton_iterations, c.converged(), c.cost, c.residual_norm);
    (c.cost, info)
}
fn main() {
    let cfgs: Vec<(f64, f64, usize, Option<f64>, f64, bool)> = vec![
        (1.0, 1e-6, 4, None, 1e-6, true),
        (1.0, 1e-6, 4, Some(1e-4), 1e-6, true),
        (1.0, 1e-6, 4, Some(1e-5), 1e-6, true),
        (1.0, 1e-5, 4, None, 1e-6, true),
        (1.0, 1e-5, 4, Some(1e-4), 1e-6, true),
        (1.0, 1e-6, 2, None, 1e-6, true),
        (1.0, 1e-6, 4, None, 1e-5, true),
        (1.0, 1e-6, 4, None, 1e-6, false),
        (2.0, 1e-6, 4, None, 1e-6, true),
        (2.0, 1e-6, 8, None, 1e-6, true),
        (2.0, 1e-6, 8, Some(1e-4), 1e-6, true),
        (1.5, 1e-6, 4, None, 1e-6, true),
        (1.5, 1e-6, 8, None, 1e-6, true),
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
                104 => { desens::cases::exact_friction::nominal_moving(&ExactOptions::default()).unwrap(); }
                _ => {}
            }
        }
        return;
    }
    for (ci, &(t0, lt, kl, ljt, jt, fixed)) in cfgs.iter().enumerate() {
        if which != usize::MAX && ci != which { continue; }
        let mut ts = vec![]; let mut info = String::new();
        for _ in 0..reps { let st = Instant::now(); info = chain(t0, lt, kl, ljt, jt, fixed).1; ts.push(st.elapsed().as_secs_f64()*1e3); }
        ts.sort_by(f64::total_cmp);
        println!("T0 {t0} lt {lt:e} K {kl} ljt {ljt:?} jt {jt:e} fixed {fixed}: {:.2} ms (min {:.2}) | {info}", ts[reps/2], ts[0]);
    }
}
