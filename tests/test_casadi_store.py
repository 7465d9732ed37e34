"""The on-disk store of CasADi functions (ventctl.casadi_store): a structure's equations loaded from it
are the assembled ones, an entry is found by what it is built from and rebuilt when that changes, and a
corrupted entry or a disabled store builds in process."""

import importlib.util
import sys

import numpy as np
import pytest

from ventctl import casadi_store
from ventctl.identify import nonlinear
from ventctl.physics import lung

ca = pytest.importorskip("casadi")

STRUCTURES = [("single_compartment", ()), ("single_compartment", ("orifice_leak", "rohrer_resistance")),
              ("single_compartment", ("inertance", "circuit_compliance")),
              ("single_compartment", ("viscoelastic", "leak")), ("parallel_two_compartment", ()),
              ("series_two_compartment", ("rohrer_resistance",))]


@pytest.fixture
def store(tmp_path, monkeypatch):
    """An empty store, and no structure cached in this process."""
    monkeypatch.setenv(casadi_store.COMPILE_CACHE_ENV, str(tmp_path))
    lung.equations.cache_clear()
    nonlinear.affine_system.cache_clear()
    yield tmp_path
    lung.equations.cache_clear()
    nonlinear.affine_system.cache_clear()


def _values(fn: ca.Function, rng) -> list[np.ndarray]:
    args = [rng.uniform(0.1, 2.0, fn.size_in(i)) for i in range(fn.n_in())]
    return [np.asarray(o) for o in fn(*args)] if fn.n_out() > 1 else [np.asarray(fn(*args))]


@pytest.mark.parametrize("base,effects", STRUCTURES)
def test_equations_from_the_store_are_the_assembled_ones(store, base, effects):
    first = lung.equations(base, effects)                       # assembled and stored
    assert list(store.glob("equations_*.json"))
    lung.equations.cache_clear()
    loaded = lung.equations(base, effects)                      # loaded
    fresh = lung.assemble_equations(base, effects)
    assert loaded.param_names == fresh.param_names and loaded.state_names == fresh.state_names
    assert (loaded.improper, loaded.circuit) == (fresh.improper, fresh.circuit) == (first.improper, first.circuit)
    for name in ("f", "h", "q_aw", "jac", "resistance", "shunt", "drop", "f_cmd", "h_cmd", "q_cmd"):
        a, b = getattr(loaded, name), getattr(fresh, name)
        for va, vb in zip(_values(a, np.random.default_rng(0)), _values(b, np.random.default_rng(0))):
            assert np.array_equal(va, vb), name


def test_the_affine_system_from_the_store_is_the_assembled_one(store):
    for effects, affine in ((("leak",), True), (("orifice_leak",), False)):
        nonlinear.affine_system("single_compartment", effects)
        nonlinear.affine_system.cache_clear()
        loaded = nonlinear.affine_system("single_compartment", effects)
        fresh = nonlinear.assemble_affine_system("single_compartment", effects)
        assert (loaded is not None) == (fresh is not None) == affine
        if affine:
            p = np.random.default_rng(1).uniform(0.1, 2.0, loaded.size_in(0))
            assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(loaded(p), fresh(p)))


def test_an_entry_is_found_by_its_key_and_rebuilt_when_it_is_corrupted_or_the_store_is_off(store, monkeypatch):
    calls = []

    def build():
        calls.append(1)
        x = ca.SX.sym("x")
        return {"f": ca.Function("f", [x], [2 * x]), "flag": True, "names": ["a", "b"]}

    a = casadi_store.stored("t", "key 1", build)
    b = casadi_store.stored("t", "key 1", build)
    assert len(calls) == 1 and float(b["f"](3.0)) == 6.0 and b["flag"] is True and b["names"] == ["a", "b"]
    casadi_store.stored("t", "key 2", build)
    assert len(calls) == 2
    for path in store.glob("t_*.json"):
        path.write_text('{"f": {"casadi": "not a function"')       # half a file
    assert float(casadi_store.stored("t", "key 1", build)["f"](1.0)) == 2.0 and len(calls) == 3
    assert float(casadi_store.stored("t", "key 1", build)["f"](1.0)) == 2.0 and len(calls) == 3   # rewritten
    monkeypatch.setenv(casadi_store.COMPILE_ENV, "0")
    casadi_store.stored("t", "key 1", build)
    assert len(calls) == 4 and a["names"] == ["a", "b"]


def test_the_key_follows_the_source_of_a_users_effect(tmp_path):
    """A component defined outside ventctl is part of its structure's key: editing its module changes it."""
    path = tmp_path / "my_effect_module.py"
    path.write_text("class Thing:\n    pass\n")
    spec = importlib.util.spec_from_file_location("my_effect_module", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["my_effect_module"] = mod
    try:
        spec.loader.exec_module(mod)
        k1 = casadi_store.source_key(mod.Thing, lung)
        path.write_text("class Thing:\n    x = 1\n")
        casadi_store._file_digest.cache_clear()
        assert casadi_store.source_key(mod.Thing, lung) != k1
        assert casadi_store.source_key(lung, mod.Thing) == casadi_store.source_key(mod.Thing, lung)
    finally:
        del sys.modules["my_effect_module"]


def test_code_without_a_source_file_is_built_not_stored(store):
    """A component defined by ``exec`` (a documentation example, a notebook cell) has no source file to
    key it by: what it builds is built in process every time, never stored."""
    ns = {}
    exec("class Thing:\n    pass\n", ns)
    assert casadi_store.source_key(ns["Thing"], lung) is None
    calls = []
    for _ in range(2):
        casadi_store.stored("t", None, lambda: calls.append(1) or {"flag": True})
    assert len(calls) == 2 and not list(store.glob("t_*.json"))


def test_a_store_that_cannot_be_written_is_skipped(tmp_path, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setenv(casadi_store.COMPILE_CACHE_ENV, str(blocker / "store"))   # below a file: no directory
    out = casadi_store.stored("t", "key", lambda: {"flag": True})
    assert out == {"flag": True} and list(tmp_path.iterdir()) == [blocker]
