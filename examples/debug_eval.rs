use desens::cases::mass_spring;
use std::time::Instant;
fn main() {
    for robust in [false, true] {
        let p = mass_spring::problem(robust).unwrap();
        let sys = p.system();
        let d = sys.dimension();
        let mut y: Vec<f64> = (0..d).map(|i| 0.1 * (i as f64 + 1.0)).collect();
        let v: Vec<f64> = (0..d).map(|i| 0.3 - 0.05 * i as f64).collect();
        let mut out = vec![0.0; d];
        let n = 200_000;
        let t = Instant::now();
        for i in 0..n { y[0] = 0.1 + 1e-9 * i as f64; sys.field(0.3, &y, &mut out).unwrap(); }
        let a = t.elapsed().as_secs_f64() / n as f64 * 1e9;
        let t = Instant::now();
        for i in 0..n { y[0] = 0.1 + 1e-9 * i as f64; sys.field_jacobian_vector(0.3, &y, &v, &mut out).unwrap(); }
        let b = t.elapsed().as_secs_f64() / n as f64 * 1e9;
        let t = Instant::now();
        for _ in 0..n { sys.field_jacobian_vector(0.3, &y, &v, &mut out).unwrap(); }
        let c = t.elapsed().as_secs_f64() / n as f64 * 1e9;
        println!("robust={robust}: field {a:.0} ns (new point), jvp {b:.0} ns (new point), jvp {c:.0} ns (cached point)");
    }
}
