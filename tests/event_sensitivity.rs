use desens::cases::event_sensitivity;
use desens::cases::flexible_link::FlexibleLink;
use desens::cases::stick_slip::{self, StickSlipOptions};
use desens::integrate::IntegratorOptions;
use desens::plant::Plant;

fn tight(breakpoints: Vec<f64>) -> StickSlipOptions {
    StickSlipOptions {
        integrator: IntegratorOptions { rtol: 1e-12, atol: 1e-12, ..Default::default() },
        breakpoints,
        ..Default::default()
    }
}

#[test]
fn explore() {
    let p = FlexibleLink::default().nominal_parameters();
    for w0 in [5.0, 10.0, 20.0, 40.0] {
        for u0 in [-0.8, -1.0, -1.5, -2.0] {
            for te in [1.0, 1.5] {
            let x0 = [0.0, w0, 0.0, 0.0];
            let o = tight(vec![]);
            let Ok(r) = event_sensitivity::sensitivities(&p, &x0, 0.0, te, |_| u0, &[0], &o) else { println!("fail"); continue };
            let h = 1e-5 * p[0];
            let mut pp = p.clone(); pp[0] += h;
            let mut pm = p.clone(); pm[0] -= h;
            let sp = stick_slip::simulate(&pp, &x0, 0.0, te, |_| u0, &o).unwrap();
            let sm = stick_slip::simulate(&pm, &x0, 0.0, te, |_| u0, &o).unwrap();
            let fd = (sp.final_state() - sm.final_state()) / (2.0 * h);
            let err = (&fd - r.sensitivity.column(0)).amax() / fd.amax();
            let errnj = (&fd - r.sensitivity_without_jumps().column(0)).amax() / fd.amax();
            println!("w0 {w0} u {u0} te {te}: {:?} rel {err:e} nojump {errnj:e} S1- {:?}", r.simulation.switches.iter().map(|s| (s.time, s.to)).collect::<Vec<_>>(), r.events.first().map(|e| e.sensitivity_before[(1,0)]));
            }
        }
    }
}
