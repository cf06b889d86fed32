//! The cart with Coulomb friction (issue 11, item 4), planned only through the public generic
//! exact-friction API.

use desens::cases::cart_friction::{CartFriction, FINAL_TIME, TARGET};
use desens::friction::plan::{ArcMode, FrictionTask, PlanOptions, plan_nominal, plan_robust};

fn task() -> FrictionTask {
    FrictionTask {
        x0: vec![0.0; 4],
        xf: TARGET.to_vec(),
        tf: FINAL_TIME,
        desensitize: vec!["k".into()],
    }
}

#[test]
fn cart_plans_probe() {
    let cart = CartFriction::default();
    let t0 = std::time::Instant::now();
    let nominal = plan_nominal(&cart, &task(), &PlanOptions::default()).expect("nominal");
    let t1 = t0.elapsed();
    println!("nominal J = {:.10} res {:e} {:?} in {t1:?}", nominal.cost, nominal.residual_norm, nominal.structure());
    let t0 = std::time::Instant::now();
    let robust = plan_robust(&cart, &task(), &PlanOptions::default()).expect("robust");
    let t1 = t0.elapsed();
    println!("robust J = {:.10} res {:e} {:?} in {t1:?}", robust.cost, robust.residual_norm, robust.structure());
    println!("{:?}", robust.after_stick);
    for i in 0..=30 {
        let t = i as f64 * 0.1;
        println!("{t:.2} {:?} {:.5} | {:?} {:.5}", nominal.state(t).as_slice(), nominal.control(t)[0], robust.state(t).as_slice(), robust.control(t)[0]);
    }
    assert_eq!(nominal.arcs[0].mode, ArcMode::Forward);
}
