"""The analytic feasibility test (DESIGN.md §5): the bounds are upper bounds, and what it calls
feasible does not collide."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from npd_mpc.cli import main
from npd_mpc.feasibility import feasibility_test, reconfiguration_bounds
from npd_mpc.run import run_scenario
from npd_mpc.scenario import Scenario, load_scenario

N_ARMS = 240


def _random_cases(rng: np.random.Generator, n: int) -> list[dict]:
    """Random arms (l1, l2, beta), start/target on the X > 0 half of the arm circle with
    X >= 0.3 m, gains, tolerances, speeds and initial heading errors."""
    cases = []
    while len(cases) < n:
        l1, l2 = rng.uniform(0.4, 1.5, 2)
        beta = rng.choice([-1, 1]) * rng.uniform(0.2, 2.6)
        R = math.sqrt(l1**2 + l2**2 + 2 * l1 * l2 * math.cos(beta))
        if R < 0.45:
            continue
        ymax = math.sqrt(R**2 - 0.3**2)
        delta = math.atan2(l2 * math.sin(beta), l1 + l2 * math.cos(beta))
        y0, yd = rng.uniform(-ymax, ymax, 2)
        eps1 = 10 ** rng.uniform(-4, -2)
        if abs(y0 - yd) <= 2 * eps1:
            continue
        cases.append({
            "l1": l1, "l2": l2, "beta": beta, "alpha0": math.asin(y0 / R) - delta, "Y_d": yd,
            "gamma": rng.uniform(1.0, 5.0), "eps1": eps1, "eps2": 10 ** rng.uniform(-3, -1.3),
            "speed": rng.uniform(0.5, 2.0), "phi0": rng.uniform(-0.3, 0.3),
        })
    return cases


def _simulate_t1_t2(cases: list[dict], dt: float = 4e-3) -> tuple[np.ndarray, ...]:
    """Single-robot reduced dynamics (theta = 0), all cases at once, RK4:

        stage 1: phi' = -s sin(phi) / X(alpha) + u_r, alpha' = -u_r, u_r = gamma (Y - Y_d)
        until |Y - Y_d| <= eps1 (T1, linearly interpolated between steps); then with alpha fixed
        stage 2 is phi' = -s sin(phi) / X_2, solved exactly: tan(phi/2) decays like
        exp(-s t / X_2), so T2 = X_2 / s * ln(tan(|phi(T1)|/2) / tan(eps2/2)).
    Returns T1, T2, |phi(T1)| per case.
    """
    g = {k: np.array([c[k] for c in cases]) for k in cases[0]}
    l1, l2, beta, yd, gam, s = g["l1"], g["l2"], g["beta"], g["Y_d"], g["gamma"], g["speed"]

    def xy(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return l1 * np.cos(a) + l2 * np.cos(a + beta), l1 * np.sin(a) + l2 * np.sin(a + beta)

    def f(phi: np.ndarray, al: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X, Y = xy(al)
        ur = gam * (Y - yd)
        return -s * np.sin(phi) / X + ur, -ur

    phi, al = g["phi0"].copy(), g["alpha0"].copy()
    n = len(cases)
    t1 = np.full(n, np.nan)
    phi1 = np.full(n, np.nan)
    al1 = np.full(n, np.nan)
    gap_prev = np.abs(xy(al)[1] - yd) - g["eps1"]
    t = 0.0
    while np.isnan(t1).any():
        k1 = f(phi, al)
        k2 = f(phi + 0.5 * dt * k1[0], al + 0.5 * dt * k1[1])
        k3 = f(phi + 0.5 * dt * k2[0], al + 0.5 * dt * k2[1])
        k4 = f(phi + dt * k3[0], al + dt * k3[1])
        phi_n = phi + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        al_n = al + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        gap = np.abs(xy(al_n)[1] - yd) - g["eps1"]
        hit = np.isnan(t1) & (gap <= 0.0)
        w = gap_prev[hit] / (gap_prev[hit] - gap[hit])  # fraction of the step at the crossing
        t1[hit] = t + w * dt
        phi1[hit] = phi[hit] + w * (phi_n[hit] - phi[hit])
        al1[hit] = al[hit] + w * (al_n[hit] - al[hit])
        phi, al, gap_prev, t = phi_n, al_n, gap, t + dt
        assert t < 200.0, "stage 1 did not end"
    X2 = xy(al1)[0]
    a = np.abs(phi1)
    t2 = np.where(a <= g["eps2"], 0.0,
                  X2 / s * np.log(np.tan(a / 2) / np.tan(g["eps2"] / 2)))
    return t1, t2, a


def test_bounds_are_upper_bounds_on_random_arms_gains_and_targets() -> None:
    """Over 240 random cases the simulated T1, T2 and |phi(T1)| never exceed T1bar, T2bar and
    phibar1. Tolerance: 1e-6 relative (RK4 with dt = 4 ms and the interpolated crossing are
    accurate to ~1e-8 s here)."""
    cases = _random_cases(np.random.default_rng(20260414), N_ARMS)
    t1, t2, phi1 = _simulate_t1_t2(cases)
    bounds = [reconfiguration_bounds(c["l1"], c["l2"], c["alpha0"], c["beta"], c["Y_d"],
                                     gamma=c["gamma"], eps1=c["eps1"], eps2=c["eps2"],
                                     speed=c["speed"], phi_err0=c["phi0"]) for c in cases]
    t1b = np.array([b.T1_bar for b in bounds])
    t2b = np.array([b.T2_bar for b in bounds])
    pb = np.array([b.phi_bar1 for b in bounds])
    assert np.all(t1 <= t1b * (1 + 1e-6) + 1e-9), np.max(t1 - t1b)
    assert np.all(phi1 <= pb * (1 + 1e-6) + 1e-9), np.max(phi1 - pb)
    assert np.all(t2 <= t2b * (1 + 1e-6) + 1e-9), np.max(t2 - t2b)
    # not vacuous: the bounds are finite and the simulated times substantial
    assert np.all(np.isfinite(t1b)) and np.all(np.isfinite(t2b))
    assert np.median(t1) > 0.5 and np.median(t2) > 0.5


def test_bounds_match_the_closed_forms_of_design_section_5() -> None:
    """Thesis arm, Y from 0.2531 to -0.35: T1bar = ln(|Y0 - Yd| / eps1) / (gamma min(X0, Xd))."""
    l1, l2, a0, b, yd = 1.0, 0.8, 0.6, -1.0, -0.35
    r = reconfiguration_bounds(l1, l2, a0, b, yd, gamma=2.0, eps1=1e-3, eps2=1e-2)
    x0, y0 = l1 * math.cos(a0) + l2 * math.cos(a0 + b), l1 * math.sin(a0) + l2 * math.sin(a0 + b)
    R = math.hypot(x0, y0)
    xd = math.sqrt(R**2 - yd**2)
    assert r.Y_0 == pytest.approx(y0, abs=1e-12)
    assert r.X_d == pytest.approx(xd, abs=1e-12)
    assert r.T1_bar == pytest.approx(math.log(abs(y0 - yd) / 1e-3) / (2.0 * min(x0, xd)), rel=1e-12)
    # phibar1 = alpha0 - alpha1, Y(alpha1) = Yd + eps1 (Y0 > Yd): alpha1 + delta = asin(Y1 / R)
    delta = math.atan2(l2 * math.sin(b), l1 + l2 * math.cos(b))
    a1 = math.asin((yd + 1e-3) / R) - delta
    assert r.phi_bar1 == pytest.approx(a0 - a1, rel=1e-12)
    x2 = R * math.cos(a1 + delta)
    eta = math.sin(a0 - a1) / ((a0 - a1) * x2)
    assert r.T2_bar == pytest.approx(math.log((a0 - a1) / 1e-2) / eta, rel=1e-12)


def test_thesis_scenario_is_feasible_and_reports_the_documented_keys() -> None:
    rep = feasibility_test(load_scenario("thesis-reconfiguration"))
    assert rep.feasible
    assert [r.index for r in rep.robots] == [0]  # only platform 1 is in the obstacle's way
    d = rep.to_dict()
    assert {"feasible", "Tc", "robots"} <= set(d)
    assert {"robot", "Y_d", "T1_bar", "T2_bar", "phi_bar1"} <= set(d["robots"][0])
    assert d["robots"][0]["robot"] == 1  # numbered from 1 in everything a user reads
    # Tc: platform 1 (x = -1.5622) reaches the obstacle (x = 8, radii 0.35 + 0.2) at speed 1
    # with lateral offset 0.0031 m: 9.5622 - sqrt(0.55^2 - 0.0031^2)
    assert rep.Tc == pytest.approx(9.5622 - math.sqrt(0.55**2 - 0.0031**2), abs=1e-3)
    assert rep.T_bar <= rep.Tc


def test_obstacle_too_close_is_infeasible() -> None:
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    data["obstacles"][0]["center"] = [3.0, 0.25]
    rep = feasibility_test(Scenario.model_validate(data))
    assert not rep.feasible and rep.Tc < rep.T_bar
    assert "Tc" in rep.reason


def test_feasible_scenarios_do_not_collide() -> None:
    """Random low obstacles in front of platform 1 and random gains: every scenario the test
    calls feasible runs without collision under the reconfiguration strategy."""
    base = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    rng = np.random.default_rng(7)
    n_feasible = n_infeasible = 0
    for _ in range(14):
        data = json.loads(json.dumps(base))
        x = rng.uniform(3.0, 10.0)
        data["obstacles"][0].update(center=[x, rng.uniform(-0.1, 0.6)],
                                    radius=rng.uniform(0.1, 0.35))
        data["strategy"].update(gamma=rng.uniform(1.0, 4.0), eps2=10 ** rng.uniform(-2.5, -1))
        data["duration"] = x + 4.0
        sc = Scenario.model_validate(data)
        rep = feasibility_test(sc)
        if not rep.feasible:
            n_infeasible += 1
            continue
        n_feasible += 1
        m = run_scenario(sc, figures=False).metrics
        assert not m["collided"] and m["success"], (data["obstacles"], m["reason"])
        # the plan was checked in closed loop: the margin holds in the simulated run
        assert m["min_clearance"] >= sc.strategy.margin - 1e-9
    assert n_feasible >= 4 and n_infeasible >= 1  # both verdicts exercised


def test_cli_feasibility_json_and_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["feasibility", "thesis-reconfiguration", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["feasible"] is True and d["robots"][0]["robot"] == 1
    assert main(["feasibility", "thesis-reconfiguration"]) == 0
    out = capsys.readouterr().out
    assert "feasible: yes" in out and "T1bar" in out
    row = out.splitlines()[2].split()
    assert row[0] == "1" and float(row[2]) == pytest.approx(d["robots"][0]["Y_d"], abs=1e-4)
    assert out.splitlines()[-1].startswith("T1bar + T2bar = 7.853 s (robot 1) <= Tc")


def test_posture_singular_at_t0_is_infeasible() -> None:
    """Robot 2 with alpha = pi/2, beta = 0: X_2 = (l1 + l2) cos(pi/2) = 0 at t = 0. The
    simulator would stop there at once, so the test must not answer feasible."""
    data = load_scenario("thesis-reconfiguration").model_dump(mode="json")
    data["team"]["q0"][1][3:5] = [math.pi / 2, 0.0]
    sc = Scenario.model_validate(data)
    rep = feasibility_test(sc)
    assert rep.feasible is False and rep.plan is None
    assert rep.reason.startswith("robot 2 has X_2 = 1.10e-16 m at t = 0 s")
    assert "singularity" in rep.reason
    m = run_scenario(sc, figures=False).metrics
    assert m["status"] == "singularity" and "t = 0.000 s" in m["reason"]
