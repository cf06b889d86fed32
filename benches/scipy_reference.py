#!/usr/bin/env python3
"""scipy `solve_bvp` reference for robust test case I (the Duffing spring-mass, S = dx/dk).

The same Hamiltonian TPBVP desens solves (state x = [q', q], sensitivities S = dx/dk, costates,
u* = -lambda_v / m), written out by hand for scipy, solved from the same default guess as
desens (straight lines between the boundary values, zero sensitivities and costates) on an
initial mesh of 11 nodes, at `tol = 1e-8`, with analytic Jacobians of the field and of the
boundary conditions (scipy's fastest configuration; without them it differences). Prints the median wall time of `repeats` solves, J,
and (if a desens time in ms is passed) the ratio scipy / desens.

    pip install scipy numpy
    python3 benches/scipy_reference.py [repeats] [desens_ms]

`cargo run --release --example solve_timing -- 11 --scipy` runs this script and prints the
ratio in the same run.
"""
import sys
import time

import numpy as np
from scipy.integrate import simpson, solve_bvp

K, M, TF = 1.0, 1.0, 2.0


def rhs(t, y):
    v, q, sv, sq, lv, lq, mv, mq = y
    u = -lv / M
    stiff = K * (1.0 + 3.0 * q * q)
    dv = (-K * q - K * q**3 + u) / M
    dq = v
    dsv = (-stiff * sq - (q + q**3)) / M
    dsq = sv
    # costates: lambda' = -dH/dz, H = u^2/2 + lv dv + lq dq + mv dsv + mq dsq
    dlv = -lq
    dlq = -(lv * (-stiff) / M + mv * (-6.0 * K * q * sq - 1.0 - 3.0 * q * q) / M)
    dmv = -mq
    dmq = -(mv * (-stiff) / M)
    return np.vstack([dv, dq, dsv, dsq, dlv, dlq, dmv, dmq])


def jac(t, y):
    """Analytic Jacobian of `rhs` (8 x 8 x points), so scipy does not difference."""
    v, q, sv, sq, lv, lq, mv, mq = y
    stiff = K * (1.0 + 3.0 * q * q)
    j = np.zeros((8, 8, t.size))
    j[0, 1] = -stiff / M
    j[0, 4] = -1.0 / (M * M)
    j[1, 0] = 1.0
    j[2, 1] = (-6.0 * K * q * sq - 1.0 - 3.0 * q * q) / M
    j[2, 3] = -stiff / M
    j[3, 2] = 1.0
    j[4, 5] = -1.0
    j[5, 1] = (lv * 6.0 * K * q + mv * (6.0 * K * sq + 6.0 * q)) / M
    j[5, 3] = mv * 6.0 * K * q / M
    j[5, 4] = stiff / M
    j[5, 6] = (6.0 * K * q * sq + 1.0 + 3.0 * q * q) / M
    j[6, 7] = -1.0
    j[7, 1] = mv * 6.0 * K * q / M
    j[7, 6] = stiff / M
    return j


def bc_jac(ya, yb):
    ja = np.zeros((8, 8))
    jb = np.zeros((8, 8))
    for i in range(4):
        ja[i, i] = 1.0
        jb[4 + i, i] = 1.0
    return ja, jb


def bc(ya, yb):
    return np.array([ya[0], ya[1] - 1.0, ya[2], ya[3], yb[0], yb[1], yb[2], yb[3]])


def cost(sol):
    t = np.linspace(0.0, TF, 200001)
    u = -sol.sol(t)[4] / M
    return simpson(0.5 * u * u, x=t)


def solve():
    t = np.linspace(0.0, TF, 11)
    y = np.zeros((8, t.size))
    y[1] = 1.0 - t / TF  # q from 1 to 0, everything else 0
    return solve_bvp(rhs, bc, t, y, fun_jac=jac, bc_jac=bc_jac, tol=1e-8, max_nodes=100000)


def main():
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 11
    times = []
    sol = None
    for _ in range(repeats):
        start = time.perf_counter()
        sol = solve()
        times.append(time.perf_counter() - start)
    median = sorted(times)[len(times) // 2] * 1e3
    print(
        f"scipy solve_bvp (tol 1e-8), robust test case I: median {median:.2f} ms over {repeats}, "
        f"status {sol.status}, {sol.x.size} nodes, J = {cost(sol):.8f}"
    )
    if len(sys.argv) > 2:
        desens_ms = float(sys.argv[2])
        print(f"scipy / desens (robust chain, same run): {median / desens_ms:.1f}x")


if __name__ == "__main__":
    main()
