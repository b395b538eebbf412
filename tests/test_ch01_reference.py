"""The chapter 1 reference reproduces the lecture's stitching, the worlds follow the Gymnasium
API, and the demo behaves as the lecture says."""
import time
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from conftest import load_reference
from labkit import stitching
from labkit.datasets import KEYS
from labkit.stitching import A, B, C, D, LEFT, RIGHT, UP

LAB = "ch01_stitching"


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


def test_bc_from_A_copies_trajectory_1_and_ends_at_D(ref):
    path = list(ref["bc_path"])
    assert path[:3] == [A, B, D], stitching.path_names(path)
    assert C not in path and path[-1] == D, stitching.path_names(path)
    assert ref["bc_return"] == 0.0
    np.testing.assert_allclose(ref["bc_pi"][B], [0, 0, 0.5, 0.5])     # the log is split at B
    np.testing.assert_allclose(ref["bc_pi"][C], [0.25] * 4)           # never visited: uniform


def test_offline_rl_stitches_A_B_C(ref):
    assert list(ref["rl_path"]) == [A, B, C], stitching.path_names(ref["rl_path"])
    assert ref["rl_return"] == 1.0
    q = ref["q_table"]
    assert q[B, UP] == pytest.approx(1.0) and q[A, RIGHT] == pytest.approx(0.9)
    assert q[D, LEFT] == pytest.approx(0.9) and q[B, RIGHT] == pytest.approx(0.81)
    logged = np.zeros((4, 4), dtype=bool)
    logged[[A, B, B, D], [RIGHT, RIGHT, UP, LEFT]] = True
    assert np.all(q[~logged] == -np.inf), "unlogged pairs hold -inf"


def test_the_demo_shows_what_the_reference_computes(ref):
    assert tuple(int(s) for s in ref["bc_path"][:3]) == stitching.IMITATE_PATH
    assert tuple(int(s) for s in ref["rl_path"]) == stitching.STITCH_PATH
    assert ref["GAMMA"] == stitching.DEMO_GAMMA
    assert ref["values"] == pytest.approx(stitching.STITCH_VALUES)


def test_a_fantasy_value_at_an_unlogged_action_traps_the_greedy_policy(ref):
    assert set(ref["fantasy_path"]) == {A} and ref["fantasy_return"] == 0.0


def test_gridworld_offline_rl_beats_bc(ref):
    bc, rl = ref["bc_success"], ref["rl_success"]
    assert bc.shape == rl.shape == (10, 3)
    assert rl.mean() > bc.mean(), (rl.mean(), bc.mean())
    assert rl.mean() >= 0.9 and bc.mean() <= 0.2, (rl.mean(), bc.mean())


def test_waypoint_log_is_the_lectures_two_trajectories():
    data = stitching.waypoint_dataset()
    assert tuple(data) == KEYS
    assert data["observations"].tolist() == [A, B, D, B]
    assert data["next_observations"].tolist() == [B, D, B, C]
    assert data["rewards"].tolist() == [0, 0, 0, 1]
    assert data["terminals"].tolist() == [False, False, False, True]
    assert data["timeouts"].tolist() == [False, True, False, False]   # the logger stopped at D


def test_crossing_logger_is_deterministic_and_never_goes_from_start_to_goal():
    env = stitching.CrossingGridEnv()
    for seed in range(10):
        data = stitching.crossing_dataset(seed=seed)
        again = stitching.crossing_dataset(seed=seed)
        assert all(np.array_equal(data[k], again[k]) for k in KEYS)
        ends = np.flatnonzero(data["terminals"] | data["timeouts"])
        assert ends[-1] == len(data["actions"]) - 1
        begins = np.r_[0, ends[:-1] + 1]
        for b, e in zip(begins, ends):
            from_start = data["observations"][b] in env.starts
            assert not (from_start and data["terminals"][e]), f"seed {seed}: a start reaches the goal"
        # consistent with the env's dynamics
        assert np.array_equal(env.next_state[data["observations"], data["actions"]], data["next_observations"])
        # the two kinds cross: some state was left both by a right and by an up
        right = set(data["observations"][data["actions"] == RIGHT])
        up = set(data["observations"][data["actions"] == UP])
        assert right & up, f"seed {seed}: the trajectories do not cross"
    a, b = stitching.crossing_dataset(seed=0), stitching.crossing_dataset(seed=1)
    assert any(not np.array_equal(a[k], b[k]) for k in KEYS), "different seeds should give different logs"


@pytest.mark.parametrize("make", [stitching.WaypointEnv, stitching.CrossingGridEnv])
def test_envs_follow_the_gymnasium_api(make):
    env = make()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    other = [str(w.message) for w in caught if "render" not in str(w.message)]
    assert other == [], other
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs) and info == {}
    obs, _ = env.reset(options={"start": env.starts[-1]})
    assert obs == env.starts[-1]
    with pytest.raises(ValueError):
        env.reset(options={"start": env.n_states})


def test_waypoint_dynamics_bump_and_terminate():
    env = stitching.WaypointEnv(max_steps=3)
    env.reset(options={"start": A})
    assert env.step(UP)[:4] == (A, 0.0, False, False)        # no waypoint above A: bump
    assert env.step(RIGHT)[:4] == (B, 0.0, False, False)
    assert env.step(UP)[:4] == (C, 1.0, True, False)
    env.reset(options={"start": D})
    for _ in range(2):
        env.step(LEFT)
    assert env.step(RIGHT)[3] is True                         # truncated after max_steps


def test_demo_buttons_change_state_figure_and_status():
    box = stitching.stitching_demo()
    image = box.children[1]
    first = image.value
    assert box.state["mode"] == "ready"
    assert box.status.value == "Two mediocre trajectories. Neither reaches the goal from A."
    seen = {first}
    for name, mode, path, words in [("imitate", "imitate", (A, B, D), "never reached"),
                                    ("stitch", "stitch", (A, B, C), "reaches the goal"),
                                    ("reset", "ready", None, "Neither reaches the goal")]:
        start = time.perf_counter()
        box.controls[name].click()
        print(f"{name} click: {time.perf_counter() - start:.3f} s")  # measured, not asserted
        assert box.state["mode"] == mode and box.state["path"] == path
        assert words in box.status.value, box.status.value
        seen.add(image.value)
    assert len(seen) == 3, "each view should draw a different figure"
    assert image.value == first, "reset goes back to the first figure"


def test_demo_has_a_static_fallback():
    bundle = stitching.stitching_demo()._repr_mimebundle_()[0]
    assert "application/vnd.jupyter.widget-view+json" in bundle
    assert bundle["image/png"].startswith(b"\x89PNG")


def test_demo_renders_as_a_static_figure_without_a_kernel():
    """With no widget state saved (JupyterLab's default), nbconvert falls back to the PNG."""
    import nbformat
    from nbconvert import HTMLExporter

    from conftest import REPO, execute

    nb, _ = execute(REPO / "solutions" / LAB / f"{LAB}.ipynb", store_widget_state=False)
    demo = next(c for c in nb.cells if c.id == "demo")
    bundle = demo.outputs[0]["data"]
    assert "application/vnd.jupyter.widget-view+json" in bundle and "image/png" in bundle
    html, _ = HTMLExporter().from_notebook_node(nbformat.from_dict({**nb, "cells": [demo]}))
    assert 'src="data:image/png;base64' in html, "the demo shows nothing without a kernel"
