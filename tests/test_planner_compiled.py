"""The compiled solver (PlannerOptions.compiled): same optimum as CasADi's virtual machine, cached
on disk so a second planner loads it instead of compiling."""

import shutil

import pytest

from purpose_planner import collocation
from purpose_planner.planner import Planner
from purpose_planner.tasks import PlannerOptions, PlanRequest

# Only the test that compiles needs gcc (CI's machine has it); the other two run everywhere.
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="compiling the solver needs gcc")

# a small problem keeps the one-off compile short (the reference grid takes minutes)
REQUEST = PlanRequest(task="strong", grid=5, target_m=(0.3, 0.5), payload_kg=2.0)


@needs_gcc
def test_compiled_solver_reaches_the_same_optimum_and_is_loaded_from_the_cache(tmp_path, monkeypatch):
    options = dict(passes=("fatrop",), fallback=None)
    reference = Planner(options=PlannerOptions(**options)).plan(REQUEST)
    assert reference.ok, reference.message
    compiled = Planner(options=PlannerOptions(compiled=True, cache_dir=str(tmp_path), **options)).plan(REQUEST)
    assert compiled.ok, compiled.message
    assert compiled.passes[0]["objective"] == pytest.approx(reference.passes[0]["objective"], rel=1e-9)
    assert compiled.iterations == reference.iterations
    cached = list(tmp_path.glob("fatrop_pass-*.casadi.gz"))
    assert len(cached) == 1

    # a second planner (a new process in practice) must load it, not compile: building a
    # solver from scratch is made to fail
    def no_build(*args, **kwargs):
        raise AssertionError("the compiled solver was rebuilt instead of loaded")

    monkeypatch.setattr(collocation.ca, "nlpsol", no_build)
    user_folder = tmp_path / "user"
    user_folder.mkdir()
    monkeypatch.chdir(user_folder)
    again = Planner(options=PlannerOptions(compiled=True, cache_dir=str(tmp_path), **options)).plan(REQUEST)
    assert again.ok
    assert list(user_folder.iterdir()) == []  # loading leaves nothing in the working folder
    assert again.passes[0]["objective"] == pytest.approx(reference.passes[0]["objective"], rel=1e-9)


def test_a_different_problem_gets_its_own_cache_entry(tmp_path):
    nlp_a = Planner()._transcription(REQUEST.validated()).nlp
    nlp_b = Planner()._transcription(PlanRequest(task="blend", grid=5).validated()).nlp
    opts = {"fatrop": {"print_level": 0}}
    a = collocation.solver_cache_path("fatrop_pass", "fatrop", nlp_a, opts, str(tmp_path))
    assert a == collocation.solver_cache_path("fatrop_pass", "fatrop", nlp_a, opts, str(tmp_path))
    assert a != collocation.solver_cache_path("fatrop_pass", "fatrop", nlp_b, opts, str(tmp_path))
    assert a != collocation.solver_cache_path("fatrop_pass", "fatrop", nlp_a, {"fatrop": {"print_level": 1}},
                                              str(tmp_path))


def test_without_a_compiler_the_planner_warns_and_solves_uncompiled(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))   # no gcc on the PATH
    planner = Planner(options=PlannerOptions(compiled=True, cache_dir=str(tmp_path), passes=("fatrop",),
                                             fallback=None))
    with pytest.warns(RuntimeWarning, match="virtual machine"):
        plan = planner.plan(REQUEST)
    assert plan.ok, plan.message
    assert not list(tmp_path.glob("*.casadi*"))
