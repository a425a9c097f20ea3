"""The input validators of formsim.checks, and that every whole-number option uses them."""

from __future__ import annotations

import numpy as np
import pytest

from formsim import FormsimError, load_scenario, simulate_batch
from formsim.checks import integer


@pytest.mark.parametrize("value", [3, np.int64(3), np.int32(3), np.uint8(3), np.intp(3)], ids=repr)
def test_integer_accepts_python_and_numpy_integers(value):
    out = integer("k", value, minimum=1)
    assert out == 3 and type(out) is int


@pytest.mark.parametrize(
    "value", [True, False, np.bool_(True), 2.0, np.float64(2.0), "2", None, [2]], ids=repr
)
def test_integer_refuses_bools_floats_and_others_naming_the_field(value):
    with pytest.raises(FormsimError, match=r"^time\.max_steps: expected an integer, got ") as e:
        integer("time.max_steps", value)
    assert e.value.field == "time.max_steps"


def test_integer_minimum_names_the_field_and_the_bound():
    assert integer("seed", 0, minimum=0) == 0
    assert integer("n", -5) == -5  # no minimum: any integer
    with pytest.raises(FormsimError, match=r"^k \(0\) must be >= 1$"):
        integer("k", np.int64(0), minimum=1)


def test_whole_number_options_share_the_validator(tmp_path):
    """numpy integers pass and bools fail alike, in the scenario, the engine, the
    studies and the animation (each used to check by hand, and they had drifted)."""
    from formsim.outputs.animation import save_animation
    from formsim.scenario import scenario_from_dict
    from formsim.studies.sweep import plan_sweep
    from formsim.studies.tune import make_problem

    sc = load_scenario("paper-a", {"time.t_final": 0.2})
    data = sc.to_dict()
    data["time"]["max_steps"] = np.int64(50_000)
    assert scenario_from_dict(data).time.max_steps == 50_000
    data["time"]["max_steps"] = True
    with pytest.raises(FormsimError, match=r"time\.max_steps: expected an integer, got True"):
        scenario_from_dict(data)
    x0, v0 = sc.positions[None], sc.velocities[None]
    kept = simulate_batch(sc, x0, v0, store="trajectory", every=np.int64(5)).trajectories[0]
    full = simulate_batch(sc, x0, v0, store="trajectory").trajectories[0]
    assert np.array_equal(kept.t, full.t[::5])
    with pytest.raises(FormsimError, match=r"^every: expected an integer, got True"):
        simulate_batch(sc, x0, v0, every=True)
    assert plan_sweep(sc, samples=np.int64(2), seed=np.int64(1)).n_runs == 2
    with pytest.raises(FormsimError, match=r"^--samples: expected an integer, got True"):
        plan_sweep(sc, samples=True)
    with pytest.raises(FormsimError, match=r"^--seed \(-1\) must be >= 0"):
        make_problem(sc, ["protocol.a=0.5:5"], seed=-1)
    assert make_problem(sc, ["protocol.a=0.5:5"], samples=np.int32(3)).samples == 3
    result = None  # the animation checks its options before it reads the result
    with pytest.raises(FormsimError, match=r"^fps: expected an integer, got 2\.5"):
        save_animation(result, tmp_path / "a.gif", fps=2.5)
    with pytest.raises(FormsimError, match=r"^max_frames \(1\) must be >= 2"):
        save_animation(result, tmp_path / "a.gif", max_frames=np.int64(1))
