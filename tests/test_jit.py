"""CasADi functions compiled to C (npd_mpc.jit): the same numbers as CasADi's virtual machine,
a disk cache, and the virtual machine when no compiler works.

Tolerance: none. The generated C code performs the virtual machine's operations in the same
order in IEEE double precision (no fast-math), so the outputs are compared for equality.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from npd_mpc import ReducedModel, Team, jit
from npd_mpc.mpc import MpcSettings
from npd_mpc.mpc.problem import MpcProblem
from npd_mpc.team import NumericFunction

Q0 = np.array(
    [[-1.5622, 0.2469, 0.0, 0.6, -1.0], [-1.9952, -0.5031, 0.0, 0.6, -1.0],
     [-1.1292, -0.5031, 0.0, 0.6, -1.0]]
).ravel()


@pytest.fixture()
def fresh(monkeypatch, tmp_path):
    """An empty cache folder and a process that has loaded nothing yet."""
    monkeypatch.setenv("NPD_MPC_CACHE", str(tmp_path))
    monkeypatch.delenv("NPD_MPC_JIT", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(jit, "_loaded", {})
    monkeypatch.setattr(jit, "_state", {"compiled": 0, "cached": 0, "failed": 0, "reason": ""})
    return tmp_path


def _function(scale: float) -> ca.Function:
    x = ca.SX.sym("x", 3)
    y = ca.SX.sym("y", 2, 2)
    out = ca.vertcat(ca.sin(x[0]) * ca.exp(x[1]) / (1 + x[2] ** 2), ca.atan2(x[1], x[0]))
    return ca.Function("jit_test", [x, y], [scale * out, ca.jacobian(out, x), y @ y.T])


def test_compiled_outputs_equal_the_virtual_machine(fresh) -> None:
    f = _function(1.5)
    g = jit.compiled(f)
    assert g is not f and jit.status()["compiled"] == 1
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = rng.standard_normal(3), rng.standard_normal((2, 2))
        for a, b in zip(f(x, y), g(x, y)):
            assert np.array_equal(np.asarray(a), np.asarray(b))


def test_the_mpc_linearisation_is_the_same_compiled(fresh, monkeypatch) -> None:
    """The MPC's stage functions and rollout, for a 4-robot team with unequal links travelling
    diagonally: the compiled problem's QP equals the virtual machine's exactly."""
    team = Team([(1.0, 0.8), (0.9, 0.7), (1.1, 0.8), (1.0, 0.6)])
    q = []
    for i in range(4):
        th = np.pi / 2 * i + 0.3
        ee = 0.5 * np.array([np.cos(th), np.sin(th)])
        phi, al, be = 0.5 + 0.1 * i, 0.5, -0.9
        l1, l2 = team.l1[i], team.l2[i]
        bx = l1 * np.cos(al) + l2 * np.cos(al + be)
        by = l1 * np.sin(al) + l2 * np.sin(al + be)
        c, s = np.cos(phi), np.sin(phi)
        q.append([*(ee - np.array([c * bx - s * by, s * bx + c * by])), phi, al, be])
    model, z0 = ReducedModel.from_q(team, np.asarray(q).ravel())
    settings = MpcSettings(horizon=6, step=0.1)
    fast = MpcProblem(model, settings)
    assert jit.status()["compiled"] >= 3  # stage, state, rollout
    monkeypatch.setenv("NPD_MPC_JIT", "0")
    slow = MpcProblem(model, settings)
    rng = np.random.default_rng(4)
    u = 0.3 * rng.standard_normal((6, model.n_u))
    zz = fast.rollout(z0, u)
    assert np.array_equal(zz, slow.rollout(z0, u))
    for a, b in zip(fast.evaluate(zz, u), slow.evaluate(zz, u)):
        for x, y in zip(a, b):
            assert np.array_equal(x, y)


def test_a_second_process_loads_the_cached_library(fresh, monkeypatch) -> None:
    jit.compiled(_function(2.0))
    libs = list(fresh.glob("jit_test_*.so"))
    assert len(libs) == 1
    monkeypatch.setattr(jit, "_loaded", {})  # as in a new process
    monkeypatch.setenv("CC", str(fresh / "no-such-compiler"))  # a compile would now fail
    g = jit.compiled(_function(2.0))
    assert jit.status()["cached"] == 1 and jit.status()["failed"] == 0
    assert float(g([1.0, 2.0, 3.0], np.eye(2))[0][0]) == pytest.approx(
        2.0 * np.sin(1.0) * np.exp(2.0) / 10.0, rel=1e-15)
    # another function (another source) is another library
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        jit.compiled(_function(3.0))
    assert jit.status()["failed"] == 1 and len(list(fresh.glob("jit_test_*.so"))) == 1


@pytest.mark.parametrize("cc", ["no-such-compiler", "false"])
def test_without_a_working_compiler_the_virtual_machine_runs(fresh, monkeypatch, cc) -> None:
    monkeypatch.setenv("CC", cc)
    f = _function(1.0)
    with pytest.warns(RuntimeWarning, match="virtual machine"):
        assert jit.compiled(f) is f
    st = jit.status()
    assert st["failed"] == 1 and st["compiled"] == 0
    assert ("no C compiler" in st["reason"]) if cc != "false" else ("failed" in st["reason"])
    # said once per process
    with pytest.warns() as record:
        assert jit.compiled(_function(4.0)) is not None
        import warnings

        warnings.warn("marker", UserWarning, stacklevel=1)
    assert [str(w.message) for w in record] == ["marker"]
    assert not list(fresh.glob("*.so"))


def test_off_by_environment(fresh, monkeypatch) -> None:
    monkeypatch.setenv("NPD_MPC_JIT", "off")
    f = _function(1.0)
    assert not jit.enabled() and jit.compiled(f) is f
    assert jit.status() == {"compiled": 0, "cached": 0, "failed": 0, "reason": ""}
    fn = NumericFunction(jit.compiled(f))
    assert fn.call_all([0.0, 1.0, 0.0], np.eye(2))[0][0] == 0.0


def test_suspended_compiles_nothing_unless_asked(fresh, monkeypatch) -> None:
    """Inside ``suspended`` (every batch run) nothing is compiled; NPD_MPC_JIT=1 still asks for
    it; the state is restored on leaving, also after an exception."""
    f = _function(5.0)
    with jit.suspended():
        assert not jit.enabled() and jit.compiled(f) is f
        with jit.suspended():
            assert not jit.enabled()
        assert not jit.enabled()
        monkeypatch.setenv("NPD_MPC_JIT", "1")
        assert jit.enabled()
        monkeypatch.delenv("NPD_MPC_JIT")
    assert jit.enabled()
    with pytest.raises(RuntimeError), jit.suspended():
        raise RuntimeError("boom")
    assert jit.enabled() and jit.status()["compiled"] == 0


def test_a_batch_run_uses_the_virtual_machine(fresh) -> None:
    from npd_mpc.batch import default_run
    from npd_mpc.scenario import load_scenario

    sc = load_scenario("bench-standard").model_copy(update={"duration": 0.3})
    m = default_run(sc, "mpc-osqp")
    assert m["status"] == "completed"
    assert jit.status()["compiled"] == 0 and not list(fresh.glob("*.so"))


def test_the_cache_keeps_the_newest_libraries(fresh, monkeypatch) -> None:
    import os
    import time

    monkeypatch.setattr(jit, "MAX_FILES", 2)
    made = []
    for k, scale in enumerate((1.0, 2.0, 3.0)):
        before = set(fresh.glob("*.so"))
        jit.compiled(_function(scale))
        (new,) = set(fresh.glob("*.so")) - before
        stamp = time.time() - 100 + 10 * k  # written in this order
        os.utime(new, (stamp, stamp))
        made.append(new)
    assert set(fresh.glob("*.so")) == set(made[1:]) and jit.status()["compiled"] == 3


def test_numeric_function_takes_every_array_layout_and_returns_fresh_arrays() -> None:
    """NumericFunction fills matrix inputs through column-major views of its buffers: a C-order
    array, its transpose's transpose (not contiguous), a Fortran-order one, a flat column-major
    vector and a list give CasADi's own numbers (exactly: the same evaluation); a sparse output
    is densified; returned arrays are not overwritten by the next call."""
    x = ca.SX.sym("x", 3, 4)
    y = ca.SX.sym("y", 2)
    f = ca.Function("f", [x, y], [ca.mtimes(x.T, ca.vertcat(y, 1.0)),
                                  ca.jacobian(ca.vec(x) * y[1], y), x * 2.0])
    nf = NumericFunction(f)
    rng = np.random.default_rng(0)
    xv = rng.standard_normal((3, 4))
    yv = rng.standard_normal(2)
    want = [np.asarray(o) for o in f(xv, yv)]
    for arg in (xv, np.ascontiguousarray(xv.T).T, np.asfortranarray(xv), xv.ravel(order="F"),
                xv.tolist()):
        got = nf.call_all(arg, yv)
        assert got[0].shape == (4,) and got[1].shape == (12, 2) and got[2].shape == (3, 4)
        for g, w in zip(got, want):
            assert np.array_equal(g, w.reshape(g.shape))
    first = nf.call_all(xv, yv)
    nf.call_all(-xv, yv)
    assert np.array_equal(first[2], 2.0 * xv)
