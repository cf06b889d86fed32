"""Quickstart, notebook style: test case I (the Duffing spring-mass of the paper) planned
nominally and robustly, the residual vibration of both plans over the stiffness k, and a plot.

    python python/examples/quickstart.py [OUT_DIR]

writes OUT_DIR/quickstart.png (default results/python/) when matplotlib is installed, and
OUT_DIR/quickstart.csv in any case.
"""

import pathlib
import sys
import time

import numpy as np

import desens

out = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "results/python")
out.mkdir(parents=True, exist_ok=True)

# %% The problem: a built-in case (or desens.Problem.from_dict / from_file for equations).
problem = desens.cases.mass_spring()
print(problem, "parameters", problem.parameters)

# %% Nominal and robust plans (robust: S = dx/dk driven to zero at t0 and tf).
start = time.perf_counter()
nominal = problem.solve()
robust = problem.solve(robust=True)
print(f"solved both in {time.perf_counter() - start:.3f} s")
for plan in (nominal, robust):
    r = plan.report
    print(
        f"  {plan}: J = {plan.cost:.8f}, u*(0) = {r['u0'][0]:.7f}, "
        f"{r['newton_iterations']} Newton iterations"
        + (f", |S(tf)| = {np.abs(plan.S[-1]).max():.1e}" if plan.desensitized else "")
    )

# %% The plans are numpy arrays on a dense grid; u*(t) anywhere.
print("  robust u*(t) at t = 0, 0.5, 1, 1.5, 2:", robust.control([0, 0.5, 1, 1.5, 2]).ravel().round(4))

# %% Residual vibration after tf when the real stiffness is off (15 s window, peak |q|).
k = np.linspace(0.3, 1.7, 57)
peaks_nominal = desens.sweep(nominal, "k", k)
peaks_robust = desens.sweep(robust, "k", k)
for kv in (0.6, 1.4):
    i = int(np.argmin(np.abs(k - kv)))
    print(f"  k = {k[i]:.2f}: peak residual nominal {peaks_nominal[i]:.3f}, robust {peaks_robust[i]:.3f}")

one = robust.simulate(perturb={"k": 0.6}, horizon=15.0)
print(f"  robust plan at k = 0.6: peak {one['peak']:.4f}, RMS {one['rms']:.4f} over {one['horizon']} s")

np.savetxt(
    out / "quickstart.csv",
    np.column_stack([k, peaks_nominal, peaks_robust]),
    delimiter=",",
    header="k,peak_nominal,peak_robust",
    comments="",
)

# %% Plot.
try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
except ImportError:
    print(f"matplotlib is not installed: wrote {out / 'quickstart.csv'} only")
    sys.exit(0)

fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
a.plot(nominal.t, nominal.u[:, 0], label=f"nominal (J = {nominal.cost:.3f})")
a.plot(robust.t, robust.u[:, 0], label=f"robust w.r.t. k (J = {robust.cost:.2f})")
a.set(xlabel="t [s]", ylabel="u*", title="Test case I: optimal control")
a.legend()
b.semilogy(k, peaks_nominal, label="nominal plan")
b.semilogy(k, peaks_robust, label="robust plan")
b.set(xlabel="k (real stiffness)", ylabel="peak |q| after tf", title="Residual vibration")
b.legend()
fig.tight_layout()
fig.savefig(out / "quickstart.png", dpi=120)
print(f"wrote {out / 'quickstart.png'} and {out / 'quickstart.csv'}")
