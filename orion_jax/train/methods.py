"""The training methods the paper compares, as a registry of (stage, family, loss weights).

A method's *family* fixes the compiled program (which losses exist); its loss
weights are traced numbers, so methods of one family (ORION and its loss
ablations) train together in one vmapped program.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """One row of the paper's comparisons."""

    name: str
    stage: int  # 1 = encoder pretraining, 2 = end-to-end policy training
    family: str  # stage 1: "onc" | "nc-etf" | "ce"; stage 2: "nomad" | "vint" | "nc-joint"
    onc_weights: tuple[float, float, float] = (
        0.0,
        0.0,
        0.0,
    )  # lambda_cdnv, lambda_ord, lambda_orth
    description: str = ""


_ONC_FULL = (1.0, 1.0, 1.0)

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("orion", 1, "onc", _ONC_FULL, "CDNV + ordinal projection + orthogonal compactness"),
        Method("cdnv", 1, "onc", (1.0, 0.0, 0.0), "loss ablation: CDNV only"),
        Method("cdnv+ord", 1, "onc", (1.0, 1.0, 0.0), "loss ablation: CDNV + ordinal projection"),
        Method("ord+orth", 1, "onc", (0.0, 1.0, 1.0), "loss ablation: ordinal + orthogonal"),
        Method("cdnv+orth", 1, "onc", (1.0, 0.0, 1.0), "loss ablation: CDNV + orthogonal"),
        Method("nc-etf", 1, "nc-etf", description="Simplex-ETF NC (CDNV, STD Norm, STD Angle)"),
        Method("ce", 1, "ce", description="cross-entropy over the direction bins"),
        Method(
            "nomad", 2, "nomad", description="diffusion policy, no pretraining (or stage-1 init)"
        ),
        Method("vint", 2, "vint", description="regression head trained with MSE"),
        Method("nc-joint", 2, "nc-joint", _ONC_FULL, "ORION losses as auxiliary terms from step 0"),
    )
}


def get_method(name: str) -> Method:
    """The registered method called ``name``; a clear error otherwise."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return METHODS[name]


def methods_for_stage(stage: int) -> tuple[str, ...]:
    """Names of the methods of one stage, in registry order."""
    return tuple(n for n, m in METHODS.items() if m.stage == stage)


# the families whose losses order the direction bins along an axis (Eqs. 2-4)
ORDINAL_FAMILIES = ("onc", "nc-joint")


def check_method_config(cfg) -> None:
    """Refuse a config its method cannot train, naming the fields: a run of no length
    (``train.steps`` 0 and no ``train.epochs``); and the ORION terms order the K direction
    bins, so they need ``objective.class_scheme="ordinal"`` (REPO's orthant classes have no
    order, and with num_bins=7 would pass for 7 bins and an OOV class)."""
    check_run_length(cfg)
    method = get_method(cfg.train.method)
    scheme = cfg.objective.class_scheme
    if method.family in ORDINAL_FAMILIES and scheme != "ordinal":
        raise ValueError(
            f"train.method={method.name!r} orders the direction bins: it needs "
            f"objective.class_scheme='ordinal', got {scheme!r} (REPO classes go with nc-etf "
            "or ce)"
        )


def check_run_length(cfg) -> None:
    """ValueError naming both fields for a run of no length (``train.steps`` 0 without
    ``train.epochs``), before any data is read (a sweep's ``[stage2]`` too, when its file is
    read; ``train.sources.resolve_epochs`` checks again when a run starts)."""
    t = cfg.train
    if t.epochs <= 0 and t.steps < 1:
        raise ValueError(
            f"train.steps is {t.steps} and train.epochs {t.epochs:g}: the run has no length "
            "(give --steps N or --epochs E)"
        )


def configure_for_method(cfg):
    """The config with what the method implies: ViNT needs the regression policy. Refuses
    what the method cannot train (:func:`check_method_config`)."""
    from dataclasses import replace

    check_method_config(cfg)
    method = get_method(cfg.train.method)
    policy = "vint" if method.family == "vint" else "nomad"
    if cfg.model.policy == policy:
        return cfg
    return replace(cfg, model=replace(cfg.model, policy=policy))


def checkpoint_stage(meta: dict) -> int | None:
    """A checkpoint's training stage: its meta's, else its method's (sweep checkpoints written
    before session 18 have no stage in their meta), else None."""
    if "stage" in meta:
        return meta["stage"]
    if meta.get("method") in METHODS:
        return METHODS[meta["method"]].stage
    return None
