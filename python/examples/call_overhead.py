"""The Python call overhead of a robust test case I solve.

    python python/examples/call_overhead.py [repeats]

Each repeat times `problem.solve(robust=True)` from Python (`perf_counter` around the call)
and reads the time the library itself spent in the solve (`report["solve_seconds"]`, measured
in Rust around the nominal solve + σ-continuation). The difference is what the binding adds:
building the typed problem from its data, releasing and re-taking the GIL, wrapping the
result. Medians over the repeats, in the same process; then the same for a nominal solve and
for `plan.u` / `desens.sweep` conversions.
"""

import statistics
import sys
import time

import numpy as np

import desens

repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 21
problem = desens.cases.mass_spring()


def measure(label, call):
    call()  # warm-up
    outer, inner = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        plan = call()
        outer.append(time.perf_counter() - t)
        inner.append(plan.report["solve_seconds"])
    o, i = statistics.median(outer), statistics.median(inner)
    over = [a - b for a, b in zip(outer, inner)]
    d = statistics.median(over)
    print(
        f"{label}: Python call median {o * 1e3:.3f} ms, library solve median {i * 1e3:.3f} ms, "
        f"overhead median {d * 1e3:.3f} ms = {100 * d / i:.2f} % of the solve "
        f"(min {min(over) * 1e3:.3f} ms, max {max(over) * 1e3:.3f} ms; {repeats} repeats)"
    )
    return plan


robust = measure("robust test case I", lambda: problem.solve(robust=True))
measure("nominal test case I", lambda: problem.solve())

t = time.perf_counter()
for _ in range(repeats):
    robust.u
print(f"plan.u (401 x 1, u* by the minimum principle): {(time.perf_counter() - t) / repeats * 1e3:.3f} ms")
t = time.perf_counter()
for _ in range(repeats):
    robust.x
print(f"plan.x (401 x 2): {(time.perf_counter() - t) / repeats * 1e3:.3f} ms")
