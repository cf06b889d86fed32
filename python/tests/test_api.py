"""The Python API: the paper's numbers, the Rust CLI's results bit for bit, arrays, pickling,
simulation, sweeps, Monte Carlo, re-planning, errors and the GIL."""

import json
import math
import pickle
import subprocess
import threading

import numpy as np
import pytest

import desens


# --- the paper's numbers ---------------------------------------------------------------------


def test_test_case_one_costs(nominal, robust):
    assert nominal.converged and robust.converged
    assert nominal.desensitized == [] and robust.desensitized == ["k"]
    assert nominal.cost == pytest.approx(0.58069024, abs=5e-9)
    assert robust.cost == pytest.approx(69.982408, abs=5e-7)
    assert robust.report["nominal_cost"] == nominal.cost
    assert nominal.termination == "converged"


# --- the same results as the Rust CLI, bit for bit -------------------------------------------


def run_cli(cli, *args):
    done = subprocess.run([str(cli), *map(str, args)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done


def same_solution(plan, solution_file):
    ours = json.loads(plan.solution_json())
    theirs = json.loads(solution_file.read_text())
    assert ours["cost"] == theirs["cost"]
    assert ours["knots"] == theirs["knots"]  # every t, y, y', y'', u: exact floats
    assert ours == theirs


@pytest.mark.parametrize("robust_flag", [False, True])
def test_case_solve_equals_the_cli_bit_for_bit(cli, tmp_path, mass_spring, robust_flag):
    out = tmp_path / "out"
    args = ["solve", "--case", "mass-spring", "--out", out] + (["--robust"] if robust_flag else [])
    run_cli(cli, *args)
    plan = mass_spring.solve(robust=robust_flag)
    same_solution(plan, out / "solution.json")
    report = json.loads((out / "report.json").read_text())
    ours = plan.report
    for key in ("cost", "u0", "lambda0", "residual_norm", "newton_iterations", "counters", "route"):
        assert ours[key] == report[key], key
    # The problem the plan solves is the problem.json the CLI writes.
    assert plan.problem.to_dict() == json.loads((out / "problem.json").read_text())


def test_equation_plant_equals_the_cli_bit_for_bit(cli, tmp_path, examples):
    path = examples / "mass_spring_equations.json"
    out = tmp_path / "out"
    run_cli(cli, "solve", "--problem", path, "--desensitize", "k", "--out", out)
    plan = desens.Problem.from_file(path).solve(desensitize=["k"])
    same_solution(plan, out / "solution.json")
    # Written as equations, test case I has the paper's robust cost too.
    assert plan.cost == pytest.approx(69.982408, abs=5e-7)


def test_simulate_equals_the_cli_bit_for_bit(cli, tmp_path, robust):
    plan_dir = tmp_path / "plan"
    run_cli(cli, "solve", "--case", "mass-spring", "--robust", "--out", plan_dir)
    out = tmp_path / "sim"
    run_cli(cli, "simulate", "--plan", plan_dir / "solution.json", "--perturb", "k=0.6", "--out", out)
    theirs = json.loads((out / "residual.json").read_text())
    ours = robust.simulate(perturb={"k": 0.6})
    assert ours["peak"] == theirs["peak"]
    assert ours["rms"] == theirs["rms"]
    assert ours["horizon"] == theirs["window_s"] == 15.0


# --- arrays ----------------------------------------------------------------------------------


def test_dense_arrays(robust):
    t, x, u, S, lam = robust.t, robust.x, robust.u, robust.S, robust.costates
    assert t.shape == (401,) and t[0] == 0.0 and t[-1] == 2.0
    assert x.shape == (401, 2) and u.shape == (401, 1)
    assert S.shape == (401, 1, 2) and lam.shape == (401, 4)
    assert robust.state_names == ["q'", "q"] and robust.control_names == ["u"]
    # Rest to rest: v(0) = 0, q(0) = 1, x(tf) = 0; S(t0) = S(tf) = 0.
    np.testing.assert_allclose(x[0], [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(x[-1], [0.0, 0.0], atol=1e-8)
    assert np.abs(S[0]).max() < 1e-9 and np.abs(S[-1]).max() < 1e-8
    assert np.abs(S[200]).max() > 1e-3  # but not in between
    # The README's u*(0) and the report's.
    assert u[0, 0] == pytest.approx(-26.381912, abs=5e-6)
    assert robust.report["u0"] == [u[0, 0]]
    # control() and state() at the grid times are the arrays.
    np.testing.assert_array_equal(robust.control(t), u)
    np.testing.assert_array_equal(robust.state(t), x)
    assert robust.control(0.5).shape == (1, 1)
    assert robust.control([0.5, 1.0]).shape == (2, 1)


def test_nominal_sensitivity_is_not_zero(nominal):
    assert nominal.S.shape == (401, 0, 2)
    assert nominal.costates.shape == (401, 2)


# --- pickling --------------------------------------------------------------------------------


def test_plans_and_problems_pickle(robust, mass_spring):
    back = pickle.loads(pickle.dumps(robust))
    assert back.cost == robust.cost and back.converged
    assert back.solution_json() == robust.solution_json()
    np.testing.assert_array_equal(back.u, robust.u)
    assert back.simulate({"k": 1.3})["peak"] == robust.simulate({"k": 1.3})["peak"]
    assert pickle.loads(pickle.dumps(mass_spring)) == mass_spring


def test_corrupt_pickles_are_rejected():
    with pytest.raises(ValueError, match="not a pickled plan"):
        desens._restore_plan("{}")
    with pytest.raises(ValueError):
        desens._restore_plan("not json")


# --- simulation, sweeps, Monte Carlo ---------------------------------------------------------


def test_residual_vibration_of_the_paper(nominal, robust):
    # README: peak residual at k = 0.6 is 0.047 (robust) vs 0.51 (nominal).
    r = robust.simulate(perturb={"k": 0.6})
    n = nominal.simulate(perturb={"k": 0.6})
    assert r["peak"] == pytest.approx(0.047, abs=1.5e-3)
    assert n["peak"] == pytest.approx(0.51, abs=0.01)
    assert r["parameters"] == {"k": 0.6, "m": 1.0}
    assert r["t"][-1] == pytest.approx(17.0)
    assert r["x"].shape == (len(r["t"]), 2)
    # On the nominal plant the plans are at rest after tf.
    assert nominal.simulate()["peak"] < 1e-6
    short = robust.simulate(perturb={"k": 0.6}, horizon=5.0)
    assert short["horizon"] == 5.0 and short["t"][-1] == pytest.approx(7.0)


def test_sweep_is_the_simulations(robust):
    values = np.linspace(0.4, 1.6, 7)
    peaks = desens.sweep(robust, "k", values)
    assert peaks.shape == (7,)
    for v, p in zip(values, peaks):
        assert p == robust.simulate({"k": float(v)})["peak"]
    # Serial in one thread, or parallel: the same numbers.
    np.testing.assert_array_equal(desens.sweep(robust, "k", values, threads=1), peaks)
    rms = desens.sweep(robust, "k", values, metric="rms")
    assert np.all(rms < peaks)


def test_monte_carlo_is_seeded(robust):
    a = desens.monte_carlo(robust, {"k": ("uniform", 0.8, 1.2)}, n=16, seed=7)
    b = desens.monte_carlo(robust, {"k": ("uniform", 0.8, 1.2)}, n=16, seed=7)
    c = desens.monte_carlo(robust, {"k": {"uniform": (0.8, 1.2)}}, n=16, seed=8)
    np.testing.assert_array_equal(a.parameters, b.parameters)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.array_equal(a.parameters, c.parameters)
    assert a.parameters.shape == (16, 2) and np.all(a.parameters[:, 1] == 1.0)
    assert np.all((a.parameters[:, 0] >= 0.8) & (a.parameters[:, 0] <= 1.2))
    assert a.values[3] == robust.simulate({"k": float(a.parameters[3, 0])})["peak"]
    assert a.max == a.values.max() and a.mean == pytest.approx(a.values.mean())
    assert a.failures == []
    normal = desens.monte_carlo(robust, {"k": ("normal", 1.0, 0.05)}, n=8)
    assert normal.seed == 2015


def test_replan_gives_plans_and_failure_records(mass_spring):
    out = desens.replan(mass_spring, "m", [1.0, -1.0, 1.2], robust=True)
    assert isinstance(out[0], desens.Plan) and out[0].converged
    assert out[0].cost == pytest.approx(69.982408, abs=5e-7)
    assert isinstance(out[1], desens.Failure)
    assert out[1].error == "ValueError" and "positive" in out[1].message and out[1].index == 1
    assert isinstance(out[2], desens.Plan) and out[2].problem.parameters["m"] == 1.2
    assert out[2].cost != out[0].cost


# --- bad input raises, and does not crash ----------------------------------------------------


@pytest.mark.parametrize(
    "bad, fragment",
    [
        ({"plant": {"case": "mass-spring"}, "tf": 2.0, "tff": 1}, "tff"),
        ({"plant": {"case": "mass-spring"}, "tf": "two"}, "tf"),
        ({"plant": {"case": "mass-spring"}, "tf": -2.0}, "tf must be greater than t0"),
        ({"plant": {"case": "mass-spring", "parameters": {"k": 1.0, "q": 2.0}}, "tf": 2}, "q"),
        ({"plant": {"case": "mass-spring", "parameters": {"m": 0.0}}, "tf": 2}, "positive"),
        ({"plant": {"case": "mass-spring"}, "tf": float("nan")}, "JSON"),
        ({"plant": {"case": "nope"}, "tf": 2}, "plant.case"),
        (
            {
                "plant": {
                    "states": ["th", "w"],
                    "controls": ["u"],
                    "parameters": {"g": 9.81},
                    "dynamics": ["w", "-g*sin(th) + uu"],
                    "running_cost": "0.5*u^2",
                },
                "tf": 2,
                "initial": [0, 0],
                "terminal": [1, 0],
            },
            'unknown name "uu"',
        ),
        ({"plant": {"case": "mass-spring"}, "tf": 2, "desensitize": ["zz"]}, "zz"),
        ("not a dict", "expected struct ProblemFile"),
    ],
)
def test_bad_problems_raise_value_error(bad, fragment):
    with pytest.raises(ValueError, match=fragment):
        desens.Problem.from_dict(bad)


def test_bad_arguments_raise(robust, mass_spring, tmp_path):
    with pytest.raises(ValueError, match="unknown case"):
        desens.Problem.case("pendulum")
    with pytest.raises(ValueError, match="zz"):
        robust.simulate(perturb={"zz": 1.0})
    with pytest.raises(ValueError, match="positive"):
        robust.simulate(perturb={"m": -1.0})
    with pytest.raises(ValueError, match="horizon"):
        robust.simulate(horizon=-1.0)
    with pytest.raises(ValueError, match="zz"):
        desens.sweep(robust, "zz", [1.0])
    with pytest.raises(ValueError, match="metric"):
        desens.sweep(robust, "k", [1.0], metric="max")
    with pytest.raises(ValueError, match="method"):
        mass_spring.solve(method="simplex")
    with pytest.raises(ValueError, match="samples"):
        desens.monte_carlo(robust, {"k": ("uniform", 0.8, 1.2)}, n=0)
    with pytest.raises(ValueError, match="distribution"):
        desens.monte_carlo(robust, {"k": ("uniform", 1.2, 0.8)}, n=4)
    with pytest.raises(ValueError, match="distribution"):
        desens.monte_carlo(robust, {"k": ("cauchy", 1.0, 0.1)}, n=4)
    with pytest.raises(OSError):
        desens.Problem.from_file(tmp_path / "missing.json")
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{ not json")
    with pytest.raises(ValueError, match="garbage.json"):
        desens.Problem.from_file(garbage)
    with pytest.raises(ValueError, match="abc"):
        desens.sweep(robust, "k", "abc")


def test_non_convergence_raises_solve_error_with_the_last_iterate():
    d = desens.cases.mass_spring().to_dict()
    d["solver"]["shooting"]["nonlinear"]["max_iterations"] = 1
    problem = desens.Problem.from_dict(d)
    with pytest.raises(desens.SolveError) as info:
        problem.solve()
    last = info.value.last_iterate
    assert isinstance(last, desens.Plan) and not last.converged
    assert "did not converge" in str(info.value)
    assert isinstance(info.value, RuntimeError)
    # check=False returns it instead.
    plan = problem.solve(check=False)
    assert not plan.converged and plan.cost == last.cost
    # A failed robust chain reports its stage and still carries an iterate.
    with pytest.raises(desens.SolveError, match="nominal solve") as info:
        problem.solve(robust=True)
    assert info.value.last_iterate is not None
    # Solve errors pickle with their iterate (they cross Dask's process boundaries).
    again = pickle.loads(pickle.dumps(info.value))
    assert again.last_iterate.cost == info.value.last_iterate.cost


# --- built-in cases, problems as data --------------------------------------------------------


def test_problems_are_data(mass_spring, examples):
    assert desens.cases.names() == ["mass-spring", "flexible-link"]
    assert mass_spring.kind == "mass-spring" and mass_spring.tf == 2.0
    assert mass_spring.parameters == {"k": 1.0, "m": 1.0}
    assert mass_spring.uncertain_parameter == "k"
    assert desens.cases.mass_spring(k=1.5).parameters["k"] == 1.5
    link = desens.cases.flexible_link()
    assert link.parameter_names == ["c", "mu_r", "m", "L", "Jm", "k", "n", "v"]
    back = desens.Problem.from_dict(mass_spring.to_dict())
    assert back == mass_spring
    pendulum = desens.Problem.from_file(examples / "pendulum.json")
    assert pendulum.kind == "equations" and pendulum.desensitize == ["l"]
    assert pendulum.parameter_names == ["b", "g", "l"]
    assert "properties" in desens.schema()


def test_collocation_reaches_the_same_robust_cost(mass_spring):
    plan = mass_spring.solve(robust=True, method="collocation")
    assert plan.converged and "collocation" in plan.report["method"]
    assert plan.cost == pytest.approx(69.982408, rel=1e-6)


# --- the GIL ---------------------------------------------------------------------------------


def test_the_gil_is_released_during_a_solve(mass_spring):
    # While a robust solve runs in a thread, this thread keeps running Python code: with the
    # GIL held for the whole solve it could not count at all until the solve returned.
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("plan", mass_spring.solve(robust=True)))
    counted = 0
    worker.start()
    while worker.is_alive():
        counted += 1
    worker.join()
    assert result["plan"].converged
    assert counted > 10_000, counted


def test_solves_in_threads_agree(mass_spring):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        costs = list(pool.map(lambda k: mass_spring.with_parameters({"k": k}).solve().cost, [1.0, 1.0, 1.3]))
    assert costs[0] == costs[1] == mass_spring.solve().cost and costs[2] != costs[0]
    assert not math.isnan(costs[2])
