"""Large studies on Dask: Monte Carlo of the robust test case I plan over the stiffness k, and
robust re-plans over a grid of k, on a LocalCluster with one and then two workers.

    python python/examples/dask_monte_carlo.py [--samples 10000] [--replans 200]

Prints the throughput of each run and the speed-up of two workers over one, and checks that
both runs and the serial functions give the same numbers.
"""

import argparse
import time

import numpy as np

import desens
import desens.dask


def main():
    # Dask's worker processes import this file again: everything runs under the main guard.
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10_000, help="perturbed evaluations")
    parser.add_argument("--replans", type=int, default=200, help="robust re-plans over k")
    parser.add_argument("--workers", type=int, default=2, help="workers of the larger cluster")
    args = parser.parse_args()

    problem = desens.cases.mass_spring()
    plan = problem.solve(robust=True)
    print(f"robust plan: J = {plan.cost:.6f}")
    distributions = {"k": ("uniform", 0.5, 1.5)}
    k_grid = np.linspace(0.6, 1.4, args.replans)

    results = {}
    for workers in sorted({1, args.workers}):
        client = desens.dask.local_client(n_workers=workers)
        try:
            # Warm-up: the workers import desens and receive the plan once.
            desens.dask.sweep(plan, "k", [1.0], client=client)
            t = time.perf_counter()
            mc = desens.dask.monte_carlo(plan, distributions, n=args.samples, seed=2015, client=client)
            t_mc = time.perf_counter() - t
            t = time.perf_counter()
            plans = desens.dask.replan(problem, "k", k_grid, robust=True, client=client)
            t_re = time.perf_counter() - t
        finally:
            cluster = client.cluster
            client.close()
            cluster.close()
        ok = [p for p in plans if isinstance(p, desens.Plan)]
        results[workers] = (mc, plans, t_mc, t_re)
        print(
            f"{workers} worker(s): Monte Carlo {args.samples} evaluations in {t_mc:.2f} s "
            f"({args.samples / t_mc:.0f} evaluations/s; peak residual mean {mc.mean:.4f}, "
            f"p95 {mc.percentiles[95.0]:.4f}, {len(mc.failures)} failures); "
            f"{args.replans} robust re-plans in {t_re:.2f} s ({args.replans / t_re:.1f} plans/s, "
            f"{len(ok)} converged, {args.replans - len(ok)} failure records)"
        )

    if len(results) == 2:
        (mc1, plans1, mc_t1, re_t1), (mc2, plans2, mc_t2, re_t2) = results[1], results[args.workers]
        print(
            f"speed-up of {args.workers} workers over 1: Monte Carlo {mc_t1 / mc_t2:.2f}x, "
            f"re-plans {re_t1 / re_t2:.2f}x"
        )
        assert np.array_equal(mc1.values, mc2.values), "the runs differ"
        costs1 = [p.cost for p in plans1 if isinstance(p, desens.Plan)]
        costs2 = [p.cost for p in plans2 if isinstance(p, desens.Plan)]
        assert costs1 == costs2, "the re-plans differ"

    # The serial function gives the same numbers, for the same seed.
    serial = desens.monte_carlo(plan, distributions, n=args.samples, seed=2015)
    assert np.array_equal(serial.values, results[1][0].values), "serial and Dask differ"
    print("identical to the serial run: yes")


if __name__ == "__main__":
    main()
