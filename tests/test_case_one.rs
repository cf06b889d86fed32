use desens::cases::mass_spring;
use desens::shooting::{Guess, MultipleShooting};
use std::time::Instant;

#[test]
fn probe() {
    let t = Instant::now();
    let pn = mass_spring::problem(false).unwrap();
    let s = MultipleShooting::default();
    let n = s.solve(&pn, &Guess::Default).unwrap();
    println!("nominal J={:.10} u0={:.10} it={} conv={} {:?}", n.cost, n.control(&pn, 0.0).unwrap()[0], n.counters.newton_iterations, n.converged(), t.elapsed());
    let t = Instant::now();
    let pr = mass_spring::problem(true).unwrap();
    let r = s.solve(&pr, &Guess::Default).unwrap();
    println!("robust direct J={:.10} u0={:.10} it={} conv={} {:?}", r.cost, r.control(&pr, 0.0).unwrap()[0], r.counters.newton_iterations, r.converged(), t.elapsed());
    let t = Instant::now();
    let plan = desens::robust::solve_robust(&pr, &s, &Default::default()).unwrap();
    println!("robust cont J={:.10} u0={:.10} it={} conv={} {:?}", plan.robust.cost, plan.robust.control(&pr, 0.0).unwrap()[0], plan.robust.counters.newton_iterations, plan.robust.converged(), t.elapsed());
    println!("lam0 n {:?} r {:?}", n.initial_costate(), r.initial_costate());
}
