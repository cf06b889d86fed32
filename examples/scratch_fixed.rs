use desens::cases::smoothed_friction::*;
fn main() {
    for start in [3.0, 10.0] {
        let t = std::time::Instant::now();
        let o = SmoothedOptions { free_final_position: true, robust_start_eps: start, ..Default::default() };
        match eps_continuation(true, SmoothingModel::Tanh, &[0.1, 0.03, 0.01], &o) {
            Ok(plans) => for p in plans { println!("start {start} eps={} J={:.10} n={} res={:.1e} {:.1}s", p.eps, p.cost(), p.nodes.len()-1, p.solution.boundary_residual, t.elapsed().as_secs_f64()); },
            Err(e) => { println!("start {start}: {e}"); if let Some(l) = e.last_good() { println!("  last good eps={} J={}", l.eps, l.cost()); } }
        }
    }
}
