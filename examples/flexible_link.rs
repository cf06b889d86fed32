use desens::cases::exact_friction::{self, ExactFrictionError, ExactOptions, ExactPlan};

fn report(label: &str, p: &ExactPlan) {
    println!("{label}: J={:.10} res={:.2e} its={} steps={} check={:?}", p.cost, p.residual_norm, p.counters.newton_iterations, p.counters.continuation_steps, p.check_modes());
    for a in p.structure() { println!("   {:?} {:.5}..{:.5}", a.mode, a.t_start, a.t_end); }
    for c in [4.0, 5.0, 6.0] { println!("   c={c}: peak {:?}", p.peak_residual(c).map(|v| format!("{v:.3e}"))); }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let o = ExactOptions::default();
    let t = std::time::Instant::now();
    let n = exact_friction::nominal(&o)?;
    println!("nominal time {:?}", t.elapsed());
    report("nominal", &n);
    report("moving", &exact_friction::nominal_moving(&o)?);

    let t = std::time::Instant::now();
    match exact_friction::robust(&o) {
        Ok(r) => report("robust", &r),
        Err(ExactFrictionError::Stalled { lambda, step, last_good }) => { println!("stalled at {lambda} step {step}"); report("last good", &last_good);
            for a in &last_good.arcs {
                let ws: Vec<String> = (0..=10).map(|i| format!("{:.4}", a.solution.state(i as f64 / 10.0)[1])).collect();
                let y = a.solution.evaluate_derivative(0.0);
                println!("  {:?} T={:.4} w: {} | wdot0={:.4} u0={:.4} u1={:.4} G0={:.4} Sw0={:.3e} Sw1={:.3e}", a.mode, a.duration, ws.join(" "), y[1] / a.duration, a.solution.control(&a.problem, 0.0).unwrap()[0], a.solution.control(&a.problem, 1.0).unwrap()[0], a.solution.state(0.0)[2], a.solution.evaluate(0.0)[6], a.solution.evaluate(1.0)[6]);
            }
        }
        Err(e) => println!("error {e}"),
    }
    println!("robust time {:?}", t.elapsed());
    Ok(())
}
