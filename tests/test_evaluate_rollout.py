"""The closed loop on a toy corridor world (pure JAX), so the loop is tested without the arena."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.evaluate import batching, metrics, rollout
from orion_jax.evaluate.policies import Limits, expert_policy, make_policy

DT = 0.25
SIZE = 16


def _toy_env():
    """A unicycle in a corridor |y| < 1; touching a wall counts one contact event."""

    def reset(world, key):
        noise = 0.1 * jax.random.normal(key, (3,))
        return {
            "pose": jnp.zeros(3) + noise * jnp.array([1.0, 1.0, 0.5]),
            "touch": jnp.bool_(False),
            "events": jnp.int32(0),
        }

    def step(world, state, cmd):
        x, y, yaw = state["pose"]
        x = x + cmd[0] * DT * jnp.cos(yaw)
        y = y + cmd[0] * DT * jnp.sin(yaw)
        touch = jnp.abs(y) >= 1.0
        pose = jnp.stack([x, jnp.clip(y, -1.0, 1.0), yaw + cmd[1] * DT])
        events = state["events"] + (touch & ~state["touch"]).astype(jnp.int32)
        return {"pose": pose, "touch": touch, "events": events}

    def observe(world, state):
        shade = (jnp.mod(state["pose"][0] * 40.0, 255.0)).astype(jnp.uint8)
        return jnp.broadcast_to(shade, (SIZE, SIZE, 3))

    env = rollout.EnvFns(reset, step, observe, lambda s: s["pose"], lambda s: s["events"])

    def expert(state):
        x, y, yaw = state["pose"]
        err = jnp.arctan2(-y, 1.0) - yaw
        return jnp.stack([jnp.float32(1.0), jnp.clip(2.0 * err, -1.5, 1.5)])

    return env, expert


def _route(env, n=8):
    poses = jnp.stack([jnp.arange(n, dtype=jnp.float32), jnp.zeros(n), jnp.zeros(n)], 1)
    images = jax.vmap(lambda p: env.observe(None, {"pose": p}))(poses)
    return rollout.Route(images, poses, poses[-1], jnp.float32(0.5), jnp.float32(1.0))


NAV = rollout.NavConfig(num_decisions=40, window_before=4, window_after=5, close_threshold=3.0)
LIM = Limits(dt=DT, max_v=1.0, max_omega=1.5, waypoint_index=2, spacing=0.25)


def _metrics(trace, route):
    return metrics.batch_metrics(jax.device_get(trace), route, visit_radius=0.5)


def test_expert_succeeds_and_freezes_after_goal():
    env, expert = _toy_env()
    route = _route(env)
    run = rollout.make_evaluator(
        expert_policy(lambda k: jnp.zeros(()), lambda s, p, path: (expert(s), p), 8),
        env,
        None,
        NAV,
        DT,
    )
    trace = run(None, route, jax.random.split(jax.random.key(0), 3))
    m = _metrics(trace, route)
    assert m["success"].tolist() == [1.0, 1.0, 1.0] and np.all(m["progress"] == 1.0)
    # 7 m at <= 1 m/s and 4 decisions/s: at least 28 decisions, then inactive.
    t_hit = np.asarray(trace.success_time)
    assert np.all(t_hit >= 7.0 - 0.5 - 0.3) and np.all(t_hit < NAV.num_decisions * DT)
    active = np.asarray(trace.active)
    assert np.all(active.sum(1) == np.round(t_hit / DT))
    last = np.asarray(trace.poses)[:, -1]
    hit = np.asarray(trace.poses)[np.arange(3), active.sum(1) - 1]
    assert np.allclose(last, hit)  # frozen after success
    assert np.all(np.diff(np.asarray(trace.closest), axis=1) >= 0)  # oracle never goes back
    assert np.all(np.asarray(trace.probe_class) == -1)  # no model, no class probe
    # no waypoint to aim at: the expert's aim is its heading, so both jerks agree
    assert np.array_equal(np.asarray(trace.aim), np.asarray(trace.poses)[..., 2])
    assert np.array_equal(m["aim_jerk"], m["heading_jerk"])


def test_early_exit_blocks_equal_the_full_scan_and_stop():
    """Blocks of 7 (40 decisions -> 6 x 7, the last padded) give the full scan's metrics,
    and stop once every episode has reached the goal."""
    env, expert = _toy_env()
    calls = []

    def counted_step(world, state, cmd):  # one host callback per physics step the program runs
        jax.debug.callback(lambda x: calls.append(1), cmd[0])
        return env.step(world, state, cmd)

    counted = env._replace(step=counted_step)
    route = _route(env)
    pol = expert_policy(lambda k: jnp.zeros(()), lambda s, p, path: (expert(s), p), 8)
    keys = jax.random.split(jax.random.key(0), 3)
    full = jax.device_get(rollout.make_evaluator(pol, counted, None, NAV, DT)(None, route, keys))
    calls_full = len(calls)
    calls.clear()
    nav = NAV._replace(decision_block=7)
    blocked = jax.device_get(rollout.make_evaluator(pol, counted, None, nav, DT)(None, route, keys))
    hit = int(np.max(np.round(np.asarray(full.success_time) / DT)))
    ran = 7 * -(-hit // 7)  # decisions up to the first block boundary after the last goal
    assert ran < NAV.num_decisions and len(calls) * NAV.num_decisions == calls_full * ran
    assert blocked.poses.shape == full.poses.shape
    assert np.array_equal(blocked.active, full.active)
    act = full.active
    assert np.array_equal(blocked.poses[act], full.poses[act])
    assert np.array_equal(blocked.poses[:, -1], full.poses[:, -1])  # frozen after the goal
    for name in ("success", "success_time", "collisions", "start_pose"):
        assert np.array_equal(getattr(blocked, name), getattr(full, name)), name
    m_full, m_blocked = _metrics(full, route), _metrics(blocked, route)
    for name in metrics.METRICS + metrics.EXTRA_METRICS:
        assert np.array_equal(m_full[name], m_blocked[name]), name


def test_block_layout_and_clear_error():
    assert batching.block_layout(40, 0) == (1, 40)
    assert batching.block_layout(40, 50) == (1, 40)
    assert batching.block_layout(1200, 25) == (48, 25)
    assert batching.block_layout(40, 7) == (6, 7)
    with pytest.raises(ValueError, match="evaluate.decision_block"):
        batching.block_layout(10, -1)


def test_tied_carry_keeps_values_and_batches_a_scan_body_once(monkeypatch):
    """``tie_to`` changes no value (-0.0, NaN, ints, bools; keys pass through), and under vmap
    a scan whose carry starts as constants batches its body once instead of once per leaf
    that turns batched (counted where JAX's scan batching rule batches the body)."""
    tree = {
        "f": jnp.array([-0.0, jnp.nan, 1.5]),
        "i": jnp.int32(7),
        "b": jnp.bool_(True),
        "k": jax.random.key(1),
    }
    keys = jax.random.split(jax.random.key(0), 3)
    out = jax.jit(jax.vmap(lambda k: batching.tie_to(tree, jax.random.key_data(k))))(keys)
    np.testing.assert_array_equal(np.signbit(out["f"][:, 0]), [True] * 3)
    assert np.isnan(out["f"][:, 1]).all() and (out["f"][:, 2] == 1.5).all()
    assert out["i"].dtype == jnp.int32 and (out["i"] == 7).all() and out["b"].all()
    assert jax.dtypes.issubdtype(out["k"].dtype, jax.dtypes.prng_key)
    assert batching.tie_to(tree, None) is tree  # no anchor leaves: nothing to tie to

    from jax._src.interpreters import batching as jax_batching

    batch_jaxpr, calls = jax_batching.batch_jaxpr, []
    monkeypatch.setattr(
        jax_batching, "batch_jaxpr", lambda *a, **k: calls.append(1) or batch_jaxpr(*a, **k)
    )

    def episode(key, tie):
        # a counter and a flag that turn batched only through the key, a step apart
        carry = (jnp.float32(0), jnp.float32(0), jnp.int32(0))
        if tie:
            carry = batching.tie_to(carry, jax.random.key_data(key))
        noise = jax.random.normal(key, (4,))

        def body(c, x):
            a, b, n = c
            return (a + x, b + a, n + 1), a

        return jax.lax.scan(body, carry, noise)

    counts = []
    for tie in (False, True):
        calls.clear()
        jax.make_jaxpr(jax.vmap(lambda k, tie=tie: episode(k, tie)))(keys)
        counts.append(len(calls))
    assert counts[1] == 1 < counts[0]


def test_wall_touches_counted_through_the_loop():
    env, _ = _toy_env()

    def zigzag(state):  # drive into the upper wall, away, and into it again
        yaw = state["pose"][2]
        return jnp.stack([jnp.float32(1.0), jnp.where(yaw < 1.2, 1.5, -1.5)])

    nav = NAV._replace(num_decisions=12)
    run = rollout.make_evaluator(
        expert_policy(lambda k: jnp.zeros(()), lambda s, p, path: (zigzag(s), p), 8),
        env,
        None,
        nav,
        DT,
    )
    trace = jax.device_get(run(None, _route(env), jax.random.split(jax.random.key(3), 1)))
    touching = np.abs(trace.poses[0, :, 1]) >= 1.0
    assert int(trace.collisions[0]) == metrics.contact_events(touching) >= 1


@pytest.mark.parametrize("policy_name", ["nomad", pytest.param("vint", marks=pytest.mark.slow)])
def test_tiny_policy_full_loop_is_deterministic(policy_name):
    from orion_jax.config import preset
    from orion_jax.diffusion import ActionStats
    from orion_jax.evaluate.probes import nearest_mean_probe
    from orion_jax.policy import init_policy

    cfg = preset("tiny", {"model.policy": policy_name})
    env, _ = _toy_env()
    route = _route(env)
    params = init_policy(jax.random.key(0), cfg.model)
    # A class probe whose only populated mean near the features' scale is class 1 (class 3
    # sits nearer still, at the origin, but was never seen): every decision must read 1.
    c, d = 6, cfg.model.encoding_size
    means = 1e3 * np.eye(c, d, dtype=np.float32)
    means[1], means[3] = 1e-3, 0.0
    valid = np.array([True, True, True, False, True, True])
    params = {**params, "nc_probe": nearest_mean_probe(means, valid)}
    pol = make_policy("model", cfg, ActionStats.default(), LIM)
    model = rollout.model_fns_from_policy(cfg.model)
    nav = NAV._replace(num_decisions=6, keep_candidates=True)
    run = rollout.make_evaluator(pol, env, model, nav, DT)
    keys = jax.random.split(jax.random.key(1), 2)
    a = jax.device_get(run(params, route, keys))
    # a second evaluator, traced anew, gives the same episodes for the same keys; other keys
    # other samples
    again = rollout.make_evaluator(pol, env, model, nav, DT)
    b = jax.device_get(again(params, route, keys))
    other = jax.device_get(run(params, route, jax.random.split(jax.random.key(2), 2)))
    assert not np.allclose(other.candidates, a.candidates)
    samples = cfg.diffusion.num_samples if policy_name == "nomad" else 1
    assert a.candidates.shape == (2, 6, samples, 8, 2)
    assert np.all(np.isfinite(a.poses)) and np.array_equal(a.poses, b.poses)
    assert np.array_equal(a.closest, b.closest)
    assert np.all(a.probe_class == 1)
    # The command is the controller applied to waypoint 2 of the followed candidate.
    wp = a.candidates[:, :, 0, 2]
    # and the aim is that waypoint's world heading from the pose the decision was taken at
    yaw_before = np.concatenate([a.start_pose[:, None, 2], a.poses[:, :-1, 2]], axis=1)
    turn = metrics.wrap_degrees(np.degrees(a.aim - yaw_before - np.arctan2(wp[..., 1], wp[..., 0])))
    assert np.allclose(turn, 0.0, atol=1e-3)
    v = np.clip(wp[..., 0] / DT, 0.0, 1.0)
    assert np.allclose(a.command[..., 0], np.where(np.abs(wp[..., 0]) < 1e-3, 0.0, v), atol=1e-5)
    # Different episode seeds give different start poses.
    assert not np.allclose(a.start_pose[0], a.start_pose[1])


def test_random_policy_runs():
    from orion_jax.config import preset
    from orion_jax.diffusion import ActionStats

    cfg = preset("tiny")
    env, _ = _toy_env()
    rand = make_policy("random", cfg, ActionStats.default(), LIM)
    run = rollout.make_evaluator(rand, env, None, NAV._replace(num_decisions=5), DT)
    tr = jax.device_get(run(None, _route(env), jax.random.split(jax.random.key(0), 4)))
    assert tr.poses.shape == (4, 5, 3) and np.all(tr.command[..., 0] >= 0.0)
    assert np.all(np.abs(tr.command[..., 1]) <= LIM.max_omega + 1e-6)
    # random: each episode its own commands (the controller saturates many of them)
    assert len({tr.command[e].round(6).tobytes() for e in range(4)}) == 4


@pytest.mark.parametrize("stride", [1, 2])
def test_context_frames_are_every_stride_th_decision_oldest_first(stride):
    """The model sees the newest frame and the ones ``context_stride`` decisions apart before
    it (data.waypoint_spacing frames apart in training), the first frame standing in for
    decisions before the episode began."""
    from orion_jax.config import preset
    from orion_jax.diffusion import ActionStats

    frames = 3  # T: two context frames + the newest

    def shade(f):  # the toy frame's grey level, one feature per frame
        return f[:, 0, 0, :1].astype(jnp.float32)

    def digits(z):  # the T shades of the context as one base-256 number (exact in float32)
        return z[:, 0] * 65536.0 + z[:, 1] * 256.0 + z[:, 2]

    model = rollout.ModelFns(
        encode_obs=lambda p, f: shade(f),
        encode_goal=lambda p, o, g: jnp.zeros((o.shape[0], 1)),
        aggregate_context=lambda p, o, g, m: o[..., 0],
        predict_distance=lambda p, z: digits(z),
        context_frames=frames,
        feature_dim=1,
        context_stride=stride,
    )
    env, _ = _toy_env()
    rand = make_policy("random", preset("tiny"), ActionStats.default(), LIM)
    run = rollout.make_evaluator(rand, env, model, NAV._replace(num_decisions=7), DT)
    tr = jax.device_get(run(None, _route(env), jax.random.split(jax.random.key(2), 1)))
    before = np.concatenate([tr.start_pose[:, None], tr.poses[:, :-1]], axis=1)[0]
    seen = np.asarray(jax.vmap(lambda p: env.observe(None, {"pose": p}))(before))
    level = seen[:, 0, 0, 0].astype(np.float64)
    assert len(set(level.tolist())) > 3  # the robot moved: frames differ
    for t in range(7):
        back = [max(0, t - k * stride) for k in range(frames - 1, -1, -1)]  # oldest first
        want = level[back[0]] * 65536 + level[back[1]] * 256 + level[back[2]]
        assert tr.distance[0, t] == want, (t, back)


def test_policy_is_conditioned_on_the_subgoal_nodes_context():
    """The policy acts on the context of the subgoal node (the one after the closest, once
    the closest is near), not the closest node's nor the final goal's: a toy goal encoder
    tags each node by its image, the distance head puts node 3 nearest, and the policy
    sees node 4's tag."""
    from orion_jax.evaluate.policies import Policy

    def shade(f):  # the toy frame's grey level: a node's tag
        return f[:, 0, 0, :1].astype(jnp.float32)

    model = rollout.ModelFns(
        encode_obs=lambda p, f: shade(f),
        encode_goal=lambda p, o, g: shade(g),
        aggregate_context=lambda p, o, g, m: g,  # z = the node's tag
        predict_distance=lambda p, z: jnp.abs(z[:, 0] - 120.0),  # node 3 (shade 120) is nearest
        context_frames=2,
        feature_dim=1,
    )

    def act(params, z, env_state, pstate, key, route):  # stands still, shows z as candidates
        return jnp.zeros(2), jnp.broadcast_to(z[0], (1, 8, 2)), pstate

    seen = Policy("shows-z", True, lambda key: jnp.zeros((0,)), act)
    env, _ = _toy_env()
    route = _route(env)
    tags = np.asarray(shade(route.node_images))[:, 0]
    assert tags[3] == 120 and len(set(tags.tolist())) == len(tags)  # every node its own tag
    nav = NAV._replace(num_decisions=3, keep_candidates=True)
    run = rollout.make_evaluator(seen, env, model, nav, DT)
    tr = jax.device_get(run(None, route, jax.random.split(jax.random.key(0), 2)))
    assert np.all(tr.closest == 3) and np.all(tr.subgoal == 4)
    np.testing.assert_array_equal(tr.candidates[..., 0, 0], tags[4])  # not tags[3], tags[-1]


def test_chunk_layout_equal_chunks_and_clear_error():
    assert batching.chunk_layout(100, 0) == (1, 100)
    assert batching.chunk_layout(100, 256) == (1, 100)
    assert batching.chunk_layout(1024, 256) == (4, 256)
    assert batching.chunk_layout(1000, 256) == (4, 250)
    chunks, size = batching.chunk_layout(1001, 256)
    assert (chunks, size) == (4, 251) and 0 <= chunks * size - 1001 < chunks
    with pytest.raises(ValueError, match="evaluate.episode_chunk"):
        batching.chunk_layout(10, -1)


def test_chunked_episodes_equal_one_vmap():
    """Episodes run in chunks (the last one padded) give exactly the all-at-once traces; with
    stacked checkpoints the chunk bounds the episodes of all of them at once (C = 2
    checkpoints at episode_chunk 4 run chunks of 2 each)."""
    from orion_jax.config import preset
    from orion_jax.diffusion import ActionStats

    cfg = preset("tiny")
    env, _ = _toy_env()
    rand = make_policy("random", cfg, ActionStats.default(), LIM)
    keys = jax.random.split(jax.random.key(4), 5)
    nav = NAV._replace(num_decisions=4)
    whole = rollout.make_evaluator(rand, env, None, nav, DT)(None, _route(env), keys)
    parts = rollout.make_evaluator(
        rand, env, None, nav._replace(episode_chunk=4), DT, stacked_params=True
    )
    text = str(jax.make_jaxpr(parts)(jnp.zeros(2), _route(env), keys))
    assert "3" in set(re.findall(r"length=(\d+)", text))  # 5 episodes: 3 chunks of 2
    chunked = parts(jnp.zeros(2), _route(env), keys)  # the random policy ignores the params
    for a, b in zip(jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(chunked)):
        assert b.shape == (2,) + a.shape
        assert np.array_equal(np.asarray(b[0]), np.asarray(a))
        assert np.array_equal(np.asarray(b[1]), np.asarray(a))


def test_routes_of_different_lengths_side_by_side_equal_one_at_a_time():
    """Routes padded to one node count on a route axis, their episodes in chunks across
    routes: each route's trace equals its own unpadded call."""
    env, expert = _toy_env()
    pol = expert_policy(lambda k: jnp.zeros(()), lambda s, p, path: (expert(s), p), 8)
    nav = NAV._replace(num_decisions=12, episode_chunk=4)
    short, long_ = _route(env, 5), _route(env, 8)
    keys = jax.random.split(jax.random.key(6), 6).reshape(2, 3)
    padded = [rollout.pad_route(r, 8) for r in (short, long_)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *padded)
    both = rollout.make_evaluator(pol, env, None, nav, DT, route_axis=True)(None, stacked, keys)
    one = rollout.make_evaluator(pol, env, None, nav, DT)
    for r, route in enumerate((short, long_)):
        alone = one(None, route, keys[r])
        for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(both)):
            np.testing.assert_allclose(np.asarray(b)[r], np.asarray(a), atol=1e-5)
    assert int(np.asarray(both.closest)[0].max()) <= 4  # the short route's window stays in it


@pytest.mark.slow
def test_stacked_checkpoints():
    from orion_jax.config import preset
    from orion_jax.diffusion import ActionStats
    from orion_jax.policy import init_policy

    cfg = preset("tiny")
    env, _ = _toy_env()
    route = _route(env)
    nav = NAV._replace(num_decisions=3)
    params = jax.vmap(lambda k: init_policy(k, cfg.model))(jax.random.split(jax.random.key(0), 2))
    pol = make_policy("model", cfg, ActionStats.default(), LIM)
    model = rollout.model_fns_from_policy(cfg.model)
    keys = jax.random.split(jax.random.key(0), 2)
    run = rollout.make_evaluator(pol, env, model, nav, DT, stacked_params=True)
    out = jax.device_get(run(params, route, keys))
    assert out.poses.shape == (2, 2, 3, 3)
    single = rollout.make_evaluator(pol, env, model, nav, DT)
    second = jax.tree_util.tree_map(lambda x: x[1], params)
    alone = jax.device_get(single(second, route, keys))
    assert np.allclose(out.poses[1], alone.poses, atol=1e-5)
