use desens::cases::direct_friction::*;
use desens::cases::exact_friction::*;

fn main() {
    let nominal_plan = nominal(&ExactOptions::default()).unwrap();
    for (d, n) in [(Desensitize::None, 60), (Desensitize::None, 120), (Desensitize::Vibration, 60), (Desensitize::Full, 60)] {
        let t = std::time::Instant::now();
        let opts = DirectOptions { desensitize: d, intervals: n, ..Default::default() };
        let r = plan(|t| nominal_plan.control(t), &opts);
        let p = match r { Ok(p) => p, Err(DirectError::NotConverged { last, .. }) => { println!("NOT CONVERGED"); *last }, Err(e) => panic!("{e}") };
        let peaks: Vec<f64> = [4.0, 5.0, 6.0].iter().map(|&c| p.peak_residual(c).unwrap()).collect();
        println!("{d:?} N={n}: J={:.10} viol={:.1e} it={} sims={} S={:.3?} peaks={:.3?} end={:?} {:.2}s", p.cost, p.violation, p.iterations, p.simulations, p.sensitivity, peaks, p.motion_end(1e-3).unwrap(), t.elapsed().as_secs_f64());
        println!("  structure {:?}", p.structure(1e-3).unwrap());
    }
    println!("indirect nominal J = {}", nominal_plan.cost);
}
