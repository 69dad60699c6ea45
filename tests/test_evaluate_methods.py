"""Which evaluated methods run as one program (no compile: the grouping rule alone)."""

import os
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from orion_jax.config import override, preset
from orion_jax.diffusion import ActionStats
from orion_jax.evaluate.methods import (
    Method,
    baseline_method,
    program_tag,
    split_members,
    stack_methods,
    waypoint_spacing,
)


def _method(label, cfg, seeds=1, width=4, stats=None, spacing=0.2):
    params = [{"w": np.full((width, 2), float(i), np.float32)} for i in range(seeds)]
    return Method(label, "model", cfg, params, stats or ActionStats.default(), spacing)


def test_methods_whose_networks_agree_share_one_program_in_order():
    cfg = preset("tiny")
    bf16 = override(cfg, {"model.compute_dtype": "bfloat16"})
    orion, nomad = _method("orion", cfg, seeds=2), _method("nomad", cfg)
    methods = [
        orion,
        _method("bf16", bf16),  # another compute dtype compiles another program
        baseline_method("random", cfg),  # no params: its own program
        nomad,
        _method("wide", cfg, width=5),  # other parameter shapes
        _method("stats", cfg, stats=ActionStats(np.array([-1.0, -4.0]), np.array([5.0, 4.0]))),
        _method("spacing", cfg, spacing=0.3),
        _method("orion+nomad", cfg, width=3),  # reads like the joint label: not the same program
    ]
    programs = stack_methods(methods)
    assert [p.label for p, _ in programs] == [
        "orion+nomad+",
        "bf16",
        "random",
        "wide",
        "stats",
        "spacing",
        "orion+nomad",
    ]
    joint, members = programs[0]
    assert members == (orion, nomad)
    assert [float(p["w"][0, 0]) for p in joint.params] == [0.0, 1.0, 0.0]  # orion's 2, nomad's 1
    assert split_members(["o0", "o1", "n0"], members) == {"orion": ["o0", "o1"], "nomad": ["n0"]}
    with pytest.raises(ValueError, match="2 traces for members with 3 seeds"):
        split_members(["o0", "o1"], members)
    assert programs[2][0].params is None and programs[2][1] == (methods[2],)


def test_methods_of_one_network_share_one_evaluator_tag():
    """Unstacked methods of one network (other params, same shapes) run one jitted evaluator
    and one compiled program: their tags agree and hash; shapes, seeds, dtypes or the network
    tell tags apart."""
    cfg = preset("tiny")
    orion, nomad = _method("orion", cfg), _method("nomad", cfg)
    nomad.params[0]["w"] += 3.0  # other values, same shapes
    assert program_tag(orion) == program_tag(nomad)
    assert len({program_tag(orion): 0, program_tag(nomad): 1}) == 1
    half = replace(orion, label="half", params=[{"w": np.zeros((4, 2), np.float16)}])
    others = [
        _method("wide", cfg, width=5),
        _method("two", cfg, seeds=2),
        half,
        _method("bf16", override(cfg, {"model.compute_dtype": "bfloat16"})),
        baseline_method("random", cfg),
        baseline_method("expert", cfg),
    ]
    tags = [program_tag(m) for m in [orion, *others]]
    assert len(set(tags)) == len(tags)


def test_a_baselines_tag_holds_what_its_evaluator_compiles_in():
    """A ProgramCache keeps programs by tag across calls, so a baseline's tag changes with
    its kind, action statistics, waypoint spacing and sampler shapes, not only its label."""
    cfg = preset("tiny")
    random = baseline_method("random", cfg)
    tag = program_tag(random)
    assert program_tag(baseline_method("random", cfg)) == tag
    assert program_tag(replace(random, kind="expert")) != tag
    assert program_tag(replace(random, spacing=random.spacing * 2)) != tag
    other = ActionStats.default()._replace(min=ActionStats.default().min * 2)
    assert program_tag(replace(random, action_stats=other)) != tag
    fewer = override(cfg, {"diffusion.num_samples": 4})
    assert program_tag(replace(random, run_cfg=fewer)) != tag


def test_kept_evaluators_serve_one_network_and_hold_one_routes_own(monkeypatch):
    """The evaluators kept between calls: methods of one network get one, a shared route's
    serves every shared route, and a route's own are dropped once another route's are built."""
    from orion_jax.evaluate import programs

    built = []

    def make_route_evaluator(method, setup, *args):
        built.append((method.label, setup.name))
        return object()

    monkeypatch.setattr(programs, "make_route_evaluator", make_route_evaluator)
    cfg = preset("tiny")
    orion, nomad = _method("orion", cfg), _method("nomad", cfg)
    own_a, own_b = (SimpleNamespace(name=n, shared_fns=None) for n in ("a", "b"))
    shared = [SimpleNamespace(name=n, shared_fns=object()) for n in ("s1", "s2")]
    kept: dict = {}

    def evaluator(method, setup):
        return programs._evaluator(method, setup, None, False, kept, "run")

    assert evaluator(orion, own_a) is evaluator(nomad, own_a)
    assert evaluator(orion, shared[0]) is evaluator(nomad, shared[1])
    assert evaluator(orion, own_b) is not None
    assert built == [("orion", "a"), ("orion", "s1"), ("orion", "b")]
    assert sorted(str(tag[0]) for tag in kept) == ["None", "b"]  # route a's own is gone


def test_training_only_fields_leave_one_program(monkeypatch):
    """Checkpoints that differ only in what training reads (dropout rates, the backward
    pass's options) stack and share one evaluator; a field the forward pass reads does not.
    The claim under it: with those fields changed (remat aside, which the evaluator switches
    off) the deterministic forward of every network part traces to the same program."""
    import jax

    from orion_jax import policy
    from orion_jax.evaluate import programs, rollout
    from orion_jax.evaluate.config import TRAIN_ONLY, evaluated_model

    cfg = preset("tiny")
    trained = {
        "model.drop_connect": 0.0,
        "model.encoder_dropout": 0.5,
        "model.dropout": 0.3,
        "model.depthwise_grad": "grouped",
        "model.remat": True,
    }
    assert sorted(k.split(".")[1] for k in trained) == sorted(TRAIN_ONLY)
    other = override(cfg, trained)
    orion, nomad = _method("orion", cfg), _method("nomad", other)
    fused = _method("fused", override(cfg, {"model.trunk_norm": "fused"}))
    assert program_tag(orion) == program_tag(nomad) != program_tag(fused)
    assert [p.label for p, _ in stack_methods([orion, nomad, fused])] == ["orion+nomad", "fused"]
    assert evaluated_model(other.model) == evaluated_model(cfg.model) == cfg.model

    no_remat = override(other, {"model.remat": False})
    params = jax.eval_shape(lambda k: policy.init_policy(k, cfg.model), jax.random.key(0))
    size, d, t = cfg.model.image_size, cfg.model.encoding_size, cfg.model.context_size + 1
    img = jax.ShapeDtypeStruct((2, size, size, 3), np.uint8)
    feats = jax.ShapeDtypeStruct((2, t, d), np.float32)
    feat = jax.ShapeDtypeStruct((2, d), np.float32)
    mask = jax.ShapeDtypeStruct((2,), bool)
    parts = [
        (lambda p, m, x: policy.encode_obs(p, m, x), (img,)),
        (lambda p, m, o, g: policy.encode_goal(p, m, o, g), (img, img)),
        (lambda p, m, o, g, k: policy.aggregate_context(p, m, o, g, k), (feats, feat, mask)),
        (lambda p, m, z: policy.predict_distance(p, m, z), (feat,)),
    ]
    for fn, args in parts:
        programs_of = [
            str(jax.make_jaxpr(lambda p, *a, m=m, fn=fn: fn(p, m, *a))(params, *args))
            for m in (cfg.model, no_remat.model)
        ]
        assert programs_of[0] == programs_of[1]

    seen = []
    monkeypatch.setattr(rollout, "model_fns_from_policy", lambda m, *stride: seen.append(m))
    monkeypatch.setattr(rollout, "make_evaluator", lambda *a, **k: None)
    setup = SimpleNamespace(run_cfg=cfg, expert=None, shared_fns=None, fns=None)
    programs.make_route_evaluator(nomad, setup, None, False)
    assert seen == [cfg.model]  # built without remat, at the default rates


def test_seeds_of_one_method_agree_in_the_evaluated_network(tmp_path):
    """Checkpoints of one method label are its seeds: ones that differ only in training-only
    fields load as one method; a network field apart is an error naming it and both files."""
    from orion_jax.config import to_dict
    from orion_jax.evaluate.methods import checkpoint_label, load_methods
    from orion_jax.train.checkpoint import save_checkpoint

    cfg = preset("tiny")

    def ckpt(name, changes, state=None, **meta):
        params = {"w": np.zeros((2, 2), np.float32)}
        return str(
            save_checkpoint(
                tmp_path / name,
                {"params": params, **(state or {})},
                config=to_dict(override(cfg, changes)),
                meta={"method": "orion", "stage": 2} | meta,
            )
        )

    a = ckpt("a.npz", {})
    # how a run was computed, where it wrote, and its seeds may differ between seeds
    free = {"model.remat": True, "model.depthwise_grad": "grouped", "train.out_dir": "elsewhere"}
    b = ckpt("b.npz", {**free, "data.seed": 5, "train.seed": 1})
    c = ckpt("c.npz", {"model.encoding_size": 24, "train.seed": 2})
    (method,) = load_methods([a, b])
    assert method.label == "orion" and len(method.params) == 2
    named = r"differ in model\.encoding_size \(\d+ vs 24\): .*a\.npz against .*c\.npz"
    with pytest.raises(ValueError, match=named):
        load_methods([a, b, c])
    # seeds are separate runs at one image size: one file twice, two checkpoints of one
    # run (one seed), or another rendered size are named
    with pytest.raises(ValueError, match=r"a\.npz is given twice for method 'orion'"):
        load_methods([a, a])
    later = ckpt("a-later.npz", {})
    with pytest.raises(ValueError, match=r"a\.npz and .*a-later\.npz are both seed 0"):
        load_methods([a, later])
    big = ckpt("big.npz", {"arena.image_size": 24, "train.seed": 3})
    with pytest.raises(ValueError, match=r"differ in arena\.image_size: .*a\.npz has 16"):
        load_methods([a, big])
    # seeds are trained alike: other steps, dropout or method, or an init encoder against
    # none, are named (each field with both values), as are checkpoints of other steps
    steps = ckpt("steps.npz", {"train.seed": 4, "train.steps": 500, "model.dropout": 0.0})
    apart = r"a\.npz and .*steps\.npz are seeds of .*"
    apart += r"\(model\.dropout: 0\.1 vs 0\.0; train\.steps: 20 vs 500\)"
    with pytest.raises(ValueError, match=apart):
        load_methods([a, steps])
    init = ckpt("init.npz", {"train.seed": 6, "train.init_encoder": "s1/ckpt.npz"})
    with pytest.raises(ValueError, match=r"init_encoder: none vs a stage-1 encoder"):
        load_methods([a, init])
    other = ckpt("other.npz", {"train.seed": 7}, method="cdnv")
    with pytest.raises(ValueError, match=r"method: 'orion' vs 'cdnv'"):
        load_methods([a, other], "mine")
    # seeds trained on data recorded at other frame rates (checkpoint meta data_hz)
    at4, at3 = (ckpt(f"hz{r}.npz", {"train.seed": 20 + r}, data_hz=float(r)) for r in (4, 3))
    with pytest.raises(ValueError, match=r"data_hz: 4\.0 vs 3\.0"):
        load_methods([at4, at3])
    assert load_methods([a, at4])[0].data_hz == 4.0  # a checkpoint that does not say agrees
    at = [ckpt(f"at{n}.npz", {"train.seed": n}, {"step": np.int32(n * 100)}) for n in (1, 2)]
    with pytest.raises(ValueError, match=r"saved at step: 100 vs 200"):
        load_methods(at)
    # a run length in epochs resolves per run (data.seed can change the data's size): the
    # final checkpoints of two such seeds agree; so does one tracks file named two ways
    by_epochs = [
        ckpt(f"ep{n}.npz", {"train.seed": 10 + n, "data.seed": n, "train.epochs": 1.0,
                            "train.steps": 414 + n}, {"step": np.int32(414 + n)})
        for n in (0, 1)
    ]  # fmt: skip
    assert len(load_methods(by_epochs)[0].params) == 2
    # ... but not checkpoints before their run's end, even at one step (other schedules)
    early = [
        ckpt(f"early{n}.npz", {"train.seed": 12 + n, "train.epochs": 1.0,
                               "train.steps": 100 + 10 * n}, {"step": np.int32(50)})
        for n in (0, 1)
    ]  # fmt: skip
    with pytest.raises(ValueError, match=r"saved at step: 50 of 100 vs 50 of 110"):
        load_methods(early)
    warm = [  # a warm-up in epochs resolves per run too
        ckpt(f"warm{n}.npz", {"train.seed": 14 + n, "optim.warmup_epochs": 0.5,
                              "optim.warmup_steps": 10 + n})
        for n in (0, 1)
    ]  # fmt: skip
    assert len(load_methods(warm)[0].params) == 2
    data = tmp_path / "tracks.npz"
    named_two_ways = [
        ckpt(f"path{n}.npz", {"train.seed": 20 + n, "data.paths": path})
        for n, path in enumerate((str(data), os.path.relpath(data)))
    ]
    assert len(load_methods(named_two_ways)[0].params) == 2
    # sweep cells (their loss weights and learning-rate scale live outside the config)
    cells = [
        ckpt(f"cell{n}.npz", {"train.seed": 30 + n}, cell=f"lambdas={w}")
        for n, w in enumerate(("1-1-1", "1-0-0"))
    ]
    with pytest.raises(ValueError, match=r"cell: 'lambdas=1-1-1' vs 'lambdas=1-0-0'"):
        load_methods(cells, "one")  # written before checkpoints recorded their hyper
    hyper = {"onc_weights": [1.0, 1.0, 1.0], "lr_scale": 1.0}
    weighted = [
        ckpt(f"hyper{n}.npz", {"train.seed": 40 + n}, hyper=hyper | {"onc_weights": w})
        for n, w in enumerate(([1.0, 1.0, 1.0], [1.0, 0.0, 0.0]))
    ]
    with pytest.raises(ValueError, match=r"hyper\.onc_weights: \[1\.0, 1\.0, 1\.0\] vs \[1\.0, 0"):
        load_methods(weighted, "one")
    alike = [ckpt(f"alike{n}.npz", {"train.seed": 50 + n}, hyper=hyper) for n in (0, 1)]
    assert len(load_methods([alike[0], alike[1]], "one")[0].params) == 2
    # --label once per checkpoint gives each its own row; once labels them all
    rows = load_methods([a, steps, other], ["x", "y", "x+"])
    assert [(m.label, len(m.params)) for m in rows] == [("x", 1), ("y", 1), ("x+", 1)]
    assert [m.label for m in load_methods([a, b], ["both"])] == ["both"]
    with pytest.raises(ValueError, match=r"--label given 2 times for 3 checkpoints"):
        load_methods([a, b, steps], ["x", "y"])
    # a stage-1 checkpoint has no policy to drive
    s1 = ckpt("s1.npz", {}, stage=1)
    with pytest.raises(ValueError, match=r"s1\.npz is a stage-1 checkpoint"):
        load_methods([s1])
    # a sweep checkpoint of before session 18 has no stage in its meta: its method's
    old = save_checkpoint(
        tmp_path / "old-sweep.npz",
        {"params": {"w": np.zeros((2, 2), np.float32)}},
        config=to_dict(cfg),
        meta={"method": "cdnv", "variant": "method=cdnv"},
    )
    with pytest.raises(ValueError, match=r"old-sweep\.npz is a stage-1 checkpoint"):
        load_methods([str(old)])
    # sweep checkpoints: a grid cell's seeds are one row; other cells (stage 2 from other
    # stage-1 encoders) rows of their own (the sweep writes each cell's name, seed left out)
    cells = [
        ckpt(f"v{i}.npz", {"train.seed": seed}, method="nomad", cell=cell)
        for i, (seed, cell) in enumerate(
            [(0, "nomad (method=orion)"), (1, "nomad (method=orion)"), (0, "nomad (method=cdnv)")]
        )
    ]
    loaded = load_methods(cells)
    assert [(m.label, len(m.params)) for m in loaded] == [
        ("nomad (method=orion)", 2),
        ("nomad (method=cdnv)", 1),
    ]
    assert checkpoint_label({"variant": "seed=3"}, "orion") == "orion"  # no cell: the method


@pytest.mark.parametrize("share", [False, True])
def test_ahead_compiles_run_once_per_network_in_worker_threads(monkeypatch, share):
    """With two compile workers, the evaluator compiled ahead (per route, or once for shared
    routes) is built once per network: a second method of the same network runs the first
    one's program; a network of other shapes gets its own. (The protocol's bookkeeping only:
    compiling and running are stubbed, the metrics and table are the real ones.)"""
    from orion_jax.evaluate import runner

    over = {"evaluate.share_routes": share, "evaluate.compile_workers": 2}
    cfg = preset("tiny", {"evaluate.episodes": 2, **over})
    orion, nomad, wide = _method("orion", cfg), _method("nomad", cfg), _method("wide", cfg, width=5)
    nomad.params[0]["w"] += 1.0
    route = SimpleNamespace(
        node_poses=np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),
        goal_pose=np.array([2.0, 0.0, 0.0]),
        goal_tolerance=0.5,
    )
    steps = np.linspace(0.0, 2.0, 5)
    poses = np.stack([steps, 0 * steps, 0 * steps], axis=-1)
    trace = SimpleNamespace(
        poses=np.stack([poses, poses]),  # [E, T, 3]: both episodes reach the goal
        active=np.ones((2, 5), bool),
        collisions=np.zeros(2, np.int32),
        start_pose=np.zeros((2, 3)),
        aim=np.zeros((2, 5)),
    )
    compiled, ran = [], []

    def setup(name):
        return SimpleNamespace(name=name, route=route, run_cfg=cfg)

    def compile_method(method, route_setup, nav, keys):
        compiled.append((method.label, route_setup.name))
        return f"program of {method.label} on {route_setup.name}"

    def run_method(method, route_setup, nav, keys, program, evaluators):
        ran.append((method.label, route_setup.name, program))
        return [trace]

    monkeypatch.setattr(runner, "setup_route", lambda name, run_cfg: setup(name))
    monkeypatch.setattr(runner, "setup_routes", lambda names, run_cfg: [setup(n) for n in names])
    monkeypatch.setattr(runner, "map_environment", lambda s: "Indoor")
    monkeypatch.setattr(runner, "compile_method", compile_method)
    monkeypatch.setattr(runner, "run_method", run_method)
    res = runner.evaluate([orion, nomad, wide], ["a", "b"], cfg)
    assert res["meta"]["compile_workers"] == 2 and res["meta"]["shared_program"] == share
    places = ["a"] if share else ["a", "b"]  # a shared program is compiled on the first route
    assert sorted(compiled) == sorted((m, r) for m in ("orion", "wide") for r in places)
    for r in ("a", "b"):
        home = "a" if share else r
        assert ("nomad", r, f"program of orion on {home}") in ran
        assert ("wide", r, f"program of wide on {home}") in ran
        assert res["routes"][r]["nomad"]["success"]["mean"] == 1.0


def test_waypoint_unit_is_metres_per_frame_times_frames_per_waypoint():
    """Training divides the targets by metric spacing x data.waypoint_spacing (REFERENCE
    sec. 1), so evaluation multiplies by both; an explicit evaluate value is the whole unit.
    Checkpoints of other waypoint spacings are other programs (other context stride)."""
    cfg = preset("tiny")
    wide = override(cfg, {"data.waypoint_spacing": 2})
    meta = {"metric_waypoint_spacing": 0.2}
    assert waypoint_spacing(cfg, meta) == pytest.approx(0.2)
    assert waypoint_spacing(wide, meta) == pytest.approx(0.4)
    given = override(wide, {"data.metric_spacing": (0.3,)})
    assert waypoint_spacing(given, None) == pytest.approx(0.6)
    expert_rate = waypoint_spacing(cfg, None)
    assert waypoint_spacing(wide, None) == pytest.approx(2 * expert_rate)
    fixed = override(wide, {"evaluate.metric_waypoint_spacing": 0.5})
    assert waypoint_spacing(fixed, meta) == 0.5
    one, two = _method("one", cfg), _method("two", wide)
    assert program_tag(one) != program_tag(two)
    assert len(stack_methods([one, two])) == 2


def test_unknown_jerk_heading_stops_before_any_route():
    from orion_jax.evaluate import runner

    cfg = preset("tiny")  # a config built in Python (the CLI's --set refuses it earlier)
    cfg = replace(cfg, evaluate=replace(cfg.evaluate, jerk_heading="yaw"))
    with pytest.raises(ValueError, match="evaluate.jerk_heading must be one of robot, aim"):
        runner.evaluate([baseline_method("random", cfg)], ["no-such-route"], cfg)


def test_visit_radius_decides_which_nodes_progress_counts(monkeypatch):
    """Nodes at 0, 1 and 2 m, goal tolerance 1 m, a robot that stops at 0.8 m: within the
    tolerance nodes 0 and 1 are visited (progress 2/3), within evaluate.visit_radius 0.1 m
    only the start's (1/3); a negative radius is refused before any route runs."""
    from orion_jax.evaluate import runner

    route = SimpleNamespace(
        node_poses=np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),
        goal_pose=np.array([2.0, 0.0, 0.0]),
        goal_tolerance=1.0,
    )
    x = np.linspace(0.2, 0.8, 4)
    trace = SimpleNamespace(
        poses=np.stack([x, 0 * x, 0 * x], axis=-1)[None],
        active=np.ones((1, 4), bool),
        collisions=np.zeros(1, np.int32),
        start_pose=np.zeros((1, 3)),
        aim=np.zeros((1, 4)),
    )
    monkeypatch.setattr(
        runner, "setup_route", lambda name, run_cfg: SimpleNamespace(name=name, route=route)
    )
    monkeypatch.setattr(runner, "map_environment", lambda s: "Indoor")
    monkeypatch.setattr(runner, "run_method", lambda *a: [trace])
    shown = {}
    for radius in (0.0, 0.1):
        over = {"evaluate.episodes": 1, "evaluate.compile_workers": 1}
        cfg = preset("tiny", {**over, "evaluate.visit_radius": radius})
        res = runner.evaluate([_method("m", cfg)], ["a"], cfg)
        shown[radius] = res["routes"]["a"]["m"]["progress"]["mean"]
        assert res["routes"]["a"]["m"]["success"]["mean"] == 0.0
    assert shown == {0.0: pytest.approx(2 / 3), 0.1: pytest.approx(1 / 3)}
    assert "within 0.1 m" in res["meta"]["progress_rule"]
    for value, said in ((-1.0, r"in \[0, inf\), got -1.0"), (float("nan"), "a finite number")):
        with pytest.raises(ValueError, match=f"evaluate.visit_radius must be {said}"):
            preset("tiny", {"evaluate.visit_radius": value})  # when it is set
        tiny = preset("tiny")  # built in Python, past the set-time check: evaluate checks it
        bad = replace(tiny, evaluate=replace(tiny.evaluate, visit_radius=value))
        for name in ("setup_route", "run_method"):  # refused before any route is built
            monkeypatch.setattr(runner, name, lambda *a: pytest.fail("a route ran first"))
        with pytest.raises(ValueError, match="evaluate.visit_radius must be a finite number >= 0"):
            runner.evaluate([_method("m", bad)], ["a"], bad)
