use desens::cases::mass_spring;
use desens::shooting::{Guess, MultipleShooting, ShootingOptions, Nodes};
use std::time::Instant;
fn main() {
    for k in [1usize, 4, 8] {
        let mut o = ShootingOptions::default();
        o.nodes = Nodes::Uniform(k);
        o.nonlinear.max_iterations = 100; if let Ok(t) = std::env::var("TOL") { let t: f64 = t.parse().unwrap(); o.integrator.rtol = t; o.integrator.atol = t; } if std::env::var("NOSENS").is_ok() { o.integrator.sensitivity_error_control = false; } if std::env::var("NOLS").is_ok() { o.nonlinear.line_search = false; } if std::env::var("LM").is_ok() { o.nonlinear.method = desens::nonlinear::NonlinearMethod::LevenbergMarquardt; }
        let solver = MultipleShooting::new(o).unwrap();
        for robust in [false, true] {
            let p = mass_spring::problem(robust).unwrap();
            let t = Instant::now();
            let s = solver.solve(&p, &Guess::Default).unwrap();
            println!("K={k} robust={robust} {:?} iters={} J={} t={:?} counters={:?}", s.termination, s.counters.newton_iterations, s.cost, t.elapsed(), s.counters);
            for r in s.log.iter().take(60) { print!("{:.1e}({:.2}) ", r.residual_norm, r.step_length); }
            println!();
        }
    }
}
