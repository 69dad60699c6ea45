"""Configuration of closed-loop evaluation, and what evaluation compiles of a network."""

from dataclasses import dataclass, replace
from typing import Any, ClassVar

from orion_jax.nn.config import COMPUTE_DTYPES, DEPTHWISE_FORWARDS

JERK_HEADINGS = ("robot", "aim")  # the metric of each: evaluate.metrics.JERK_METRICS


@dataclass(frozen=True)
class EvalConfig:
    """Navigator and protocol (paper Sec. 4.1; NoMaD deployment loop)."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "episodes": "[1, inf)",
        "seed": "[0, inf)",
        "episode_chunk": "[0, inf)",
        "decision_block": "[0, inf)",
        "compile_workers": "[0, inf)",
        "time_limit_s": "(0, inf)",
        "window_before": "[0, inf)",
        "window_after": "[0, inf)",
        "close_threshold": "[0, inf)",
        "waypoint_index": "[0, inf)",
        "node_spacing_m": "(0, inf)",
        "metric_waypoint_spacing": "[0, inf)",
        "start_pos_noise": "[0, inf)",
        "start_yaw_noise": "[0, inf)",
        "render_strength": "[0, inf)",
        "distractor_shift": "[0, inf)",
        "bootstrap_resamples": "[1, inf)",
        "visit_radius": "[0, inf)",
    }

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "compute_dtype": ("", *COMPUTE_DTYPES),
        "depthwise_forward": ("", *DEPTHWISE_FORWARDS),
        "jerk_heading": JERK_HEADINGS,
    }

    routes: tuple[str, ...] = (
        "indoor-basic",
        "indoor-intersection",
        "outdoor-basic",
        "outdoor-multi-intersection",
    )
    episodes: int = 100
    # episodes simulated at once per route (more run as a sequence of equal chunks; 0 = all):
    # each localises over its node window every decision, ~37 MB of activations per episode
    # at the paper size, so 256 keeps one chunk near 10 GB of GPU memory. The bound holds
    # over stacked checkpoints too: C of them run chunks of episode_chunk // C side by side
    episode_chunk: int = 256
    # decisions per block of the early-exit loop: a batch of episodes stops at the first
    # block boundary after all of them reached the goal (0 = always run the full time limit;
    # the metrics are the same either way)
    decision_block: int = 25
    # several routes share one compiled program per method: their MJX models are padded to
    # one box count and their topological maps to one node count, and each route's arrays
    # are arguments (the expert's path too). False: every route is its own program
    # (compiled ahead in threads, below)
    share_routes: bool = True
    # with share_routes: every route's episodes in one call of the shared program, side by
    # side (R x episodes, in chunks of episode_chunk), rather than one call per route
    batch_routes: bool = False
    # checkpoints of different methods whose networks agree (model and diffusion configs,
    # action statistics, waypoint spacing, parameter shapes) run as one program, stacked on
    # the seeds' axis, their episodes side by side (False: one program per method label,
    # the later ones served by the compilation cache). Off by default: on the 2-core CPU the
    # stacked program compiled slower than one method's (README, Evaluation); on a GPU it
    # fills episode_chunk when one method's episodes do not, which is not measured yet
    stack_methods: bool = False
    # threads that compile ahead while earlier work runs (1 = none; 0 = one thread per 4 CPU
    # cores, at most 4): with share_routes one per method, else one per route
    compile_workers: int = 0
    # the models' compute dtype during evaluation ("" = each checkpoint's model.compute_dtype;
    # "bfloat16" / "float32"): parameters stay float32 either way
    compute_dtype: str = ""
    # the models' depthwise convolutions during evaluation ("" = each checkpoint's
    # model.depthwise_forward; "conv" / "taps", nn.depthwise): the same parameters either way
    depthwise_forward: str = ""
    time_limit_s: float = 300.0
    window_before: int = 4
    window_after: int = 5
    close_threshold: float = 3.0
    waypoint_index: int = 2
    seed: int = 0
    node_spacing_m: float = 1.0  # topological map: one node per ~second of driving (REFERENCE 6)
    # metres per decoded waypoint unit; 0 = the checkpoint's, else expert speed / decision rate
    metric_waypoint_spacing: float = 0.0
    start_pos_noise: float = 0.3  # m, uniform +- on the start x and y
    start_yaw_noise: float = 0.2  # rad, uniform +- on the start heading
    render_strength: float = 0.5  # lighting / texture randomisation of each episode
    distractor_shift: float = 0.1  # m, uniform +- placement of each obstacle box per episode
    bootstrap_resamples: int = 1000
    # whose heading Table 1's H-Jerk column measures (the paper does not say): "robot" (its
    # yaw after each decision) or "aim" (yaw + the followed waypoint's bearing: the direction
    # each decision chose); results.json has both (evaluate.metrics)
    jerk_heading: str = "robot"
    # progress: a subgoal node is visited when the robot comes within this many metres of it
    # (0 = the route's goal tolerance, 1 m indoor and 3 m outdoor; nodes are ~1 m apart, so
    # the outdoor tolerance counts the first few nodes visited at the start)
    visit_radius: float = 0.0


# the model fields only training reads: dropout and drop-connect rates (the evaluator runs the
# network deterministically), and how the backward pass is computed (filter gradients,
# rematerialisation); checkpoints that differ only in these run one compiled evaluator
TRAIN_ONLY = ("drop_connect", "encoder_dropout", "dropout", "depthwise_grad", "remat")


def evaluated_model(model_cfg: Any) -> Any:
    """``model_cfg`` with the :data:`TRAIN_ONLY` fields at their defaults: what evaluation
    compiles of a network."""
    defaults = type(model_cfg)()
    return replace(model_cfg, **{k: getattr(defaults, k) for k in TRAIN_ONLY})
