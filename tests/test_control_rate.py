"""A control rate faster than the decision rate: schedule, re-targeting, env ticks, evaluation."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.arena.config import (
    ArenaConfig,
    control_schedule,
    control_ticks,
    decision_substeps,
    physics_step,
)
from orion_jax.arena.env import ArenaEnv, EnvParams
from orion_jax.arena.maps import parse_map
from orion_jax.evaluate.controller import pd_control, retarget, tracking_control

CFG = ArenaConfig(image_size=16, texture_size=16)
OPEN = """name: open
cell_size: 1.0
theme: office
######
#....#
#.>..#
#...G#
######
"""


def test_control_ticks_and_schedule():
    assert control_ticks(CFG) == 1  # control_hz 0: the decision rate
    assert control_ticks(dataclasses.replace(CFG, control_hz=4.0)) == 1
    fast = dataclasses.replace(CFG, control_hz=12.0)
    assert control_ticks(fast) == 3
    starts, elapsed = control_schedule(fast)  # 12 physics steps of 0.25 / 12 s per decision
    assert np.flatnonzero(starts).tolist() == [0, 4, 8]
    np.testing.assert_allclose(elapsed[[0, 4, 8]], [0.0, 0.25 / 3, 0.5 / 3], atol=1e-7)
    assert physics_step(CFG) * decision_substeps(CFG) == pytest.approx(0.25)  # one decision
    assert np.flatnonzero(control_schedule(CFG)[0]).tolist() == [0]
    with pytest.raises(ValueError, match=r"arena.control_hz \(10.0\).*whole multiple"):
        control_ticks(dataclasses.replace(CFG, control_hz=10.0))
    with pytest.raises(ValueError, match=r"arena.control_hz \(2.0\)"):
        control_ticks(dataclasses.replace(CFG, control_hz=2.0))
    with pytest.raises(ValueError, match="faster than the physics.*at most 48 Hz"):
        control_ticks(dataclasses.replace(CFG, control_hz=52.0))


def test_retarget_hand_worked():
    wp = jnp.array([1.0, 0.5])
    here = jnp.array([2.0, 3.0, 0.7])
    np.testing.assert_allclose(retarget(wp, here, here), wp, atol=1e-6)
    # decided facing +x at the origin; now 0.4 m further on, turned left by 90 degrees:
    # the point (1, 0.5) is 0.6 m ahead and 0.5 m to the right... seen from the new heading
    now = jnp.array([0.4, 0.0, np.pi / 2])
    np.testing.assert_allclose(retarget(wp, jnp.zeros(3), now), [0.5, -0.6], atol=1e-6)
    # at the decision's own pose and time the tracked command is the decision's command
    cmd = tracking_control(wp, here, here, 0.0, 0.25, 0.25 / 3, 1.0, 1.5)
    np.testing.assert_allclose(cmd, pd_control(wp, 0.25, 1.0, 1.5), atol=1e-6)
    # later in the decision, the same remaining offset needs more speed (time left 0.125 s)
    slow = tracking_control(jnp.array([0.1, 0.0]), here, here, 0.0, 0.25, 0.08, 1.0, 1.5)
    late = tracking_control(jnp.array([0.1, 0.0]), here, here, 0.125, 0.25, 0.08, 1.0, 1.5)
    np.testing.assert_allclose([slow[0], late[0]], [0.4, 0.8], atol=1e-6)


@pytest.fixture(scope="module")
def envs():
    gmap = parse_map(OPEN, "open.map")
    return ArenaEnv(gmap, CFG), ArenaEnv(gmap, dataclasses.replace(CFG, control_hz=12.0))


def test_step_control_asks_at_each_tick_and_retargeting_lands_nearer(envs):
    """One compiled decision per env, two controllers picked by a traced flag.

    burst: full speed for the first 0.07 s of the decision, then stop. Held (asked once):
    the whole 0.25 s decision (12 physics steps of 0.25 / 12 s) at 1 m/s = 0.25 m; at 12 Hz
    it is asked again at 1/12 s and 2/12 s, so 4 steps = 1/12 m. track: a waypoint 0.2 m
    ahead, 5 cm left; steering to it again from the pose at each 12 Hz tick ends nearer to
    it than the held arc (v, omega) does."""
    held, fast = envs
    assert (held.control_ticks, fast.control_ticks) == (1, 3)
    state = jax.jit(lambda k: held.reset(k, EnvParams()))(jax.random.key(0))
    wp = jnp.array([0.2, 0.05])

    def decide(env):
        def run(s, tracks):
            start = s.pose

            def control(pose, elapsed):
                burst = jnp.where(elapsed < 0.07, jnp.array([1.0, 0.0]), jnp.zeros(2))
                track = tracking_control(wp, start, pose, elapsed, 0.25, 0.25 / 3, 1.0, 1.5)
                return jnp.where(tracks, track, burst)

            return env.step_control(s, control).pose

        return jax.jit(run)

    x0 = float(state.pose[0])
    moved = [float(decide(env)(state, False)[0]) - x0 for env in envs]
    np.testing.assert_allclose(moved, [0.25, 0.25 / 3], atol=1e-4)
    miss_held, miss_fast = (
        float(jnp.linalg.norm(retarget(wp, state.pose, decide(env)(state, True)))) for env in envs
    )
    assert miss_fast < 0.9 * miss_held, (miss_held, miss_fast)


def test_evaluate_cli_runs_the_controller_at_control_hz(tmp_path, capsys, monkeypatch):
    """``orion evaluate --set arena.control_hz=12``: the rollout gets the env's 3 control ticks
    per decision and the policy's tracker, each recorded command is the decision-rate PD
    command of the followed candidate, and the rate is recorded. (That the ticks change the
    physics is the step-control test above.)"""
    from orion_jax.cli import main
    from orion_jax.config import preset
    from orion_jax.evaluate import rollout

    (tmp_path / "open.map").write_text(OPEN)
    route, out = str(tmp_path / "open.map"), tmp_path / "fast"
    built = []
    make = rollout.make_evaluator

    def spy(policy, env, *args, **kwargs):
        built.append((env.control_ticks, policy.track is not None))
        return make(policy, env, *args, **kwargs)

    monkeypatch.setattr(rollout, "make_evaluator", spy)
    argv = ["evaluate", "--preset", "tiny", "--policy", "random", "--routes", route]
    argv += ["--episodes", "2", "--out", str(out), "--trace"]
    for kv in ("arena.image_size=16", "arena.texture_size=16", "evaluate.time_limit_s=1.0"):
        argv += ["--set", kv]
    capsys.readouterr()
    assert main([*argv, "--set", "arena.control_hz=12"]) == 0
    assert built and set(built) == {(3, True)}
    saved = json.loads((out / "results.json").read_text())
    # one progress line on stderr per method and route, with the table's success rate
    cell = saved["routes"][route]["random"]
    err = capsys.readouterr().err
    assert f"[1/1] {route}: random, 2 episodes x 1 seed(s), " in err, err
    said = f"s, success {cell['success']['mean']:.2f}, progress {cell['progress']['mean']:.2f}"
    assert err.rstrip().endswith(said), err
    assert main([*argv, "--set", "arena.control_hz=12", "--no-progress"]) == 0
    assert "[1/1]" not in capsys.readouterr().err
    meta = saved["meta"]
    assert (meta["decision_hz"], meta["control_hz"]) == (4.0, 12.0)
    assert saved["versions"]["jax"] == jax.__version__  # the install it ran on
    fast = np.load(out / "traces" / "open__random__seed0.npz")
    arena = preset("tiny").arena
    wp = jnp.asarray(fast["candidates"][:, :, 0, 2])  # [E, T, 2] the followed waypoint

    def held(w):
        return pd_control(w, 1.0 / arena.decision_hz, arena.max_speed, arena.max_omega)

    want = jax.vmap(jax.vmap(held))(wp)
    np.testing.assert_allclose(fast["command"], np.asarray(want), atol=1e-6)
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate",
                "--preset",
                "tiny",
                "--policy",
                "random",
                "--routes",
                route,
                "--set",
                "arena.control_hz=10",
            ]
        )
        != 0
    )
    assert "arena.control_hz (10.0) must be 0 or a whole multiple" in capsys.readouterr().err
