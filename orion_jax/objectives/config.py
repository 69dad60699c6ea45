"""Configuration of the control classes and the pretraining objectives."""

from dataclasses import dataclass
from typing import ClassVar

BIN_SCHEMES = ("equal", "kmeans")
CLASS_SCHEMES = ("ordinal", "repo")
ORD_CENTRES = ("global", "ordinal")


@dataclass(frozen=True)
class ObjectiveConfig:
    """Control classes (paper Sec. 3.2) and loss weights (Eq. 5, NC-ETF)."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "num_bins": "[1, inf)",
        "fov_deg": "[-180, 180]",
        "axis_ema": "[0, 1]",
        "lambda_cdnv": "[0, inf)",
        "lambda_ord": "[0, inf)",
        "lambda_orth": "[0, inf)",
        "etf_cdnv": "[0, inf)",
        "etf_std_norm": "[0, inf)",
        "etf_std_angle": "[0, inf)",
    }

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "bin_scheme": BIN_SCHEMES,
        "class_scheme": CLASS_SCHEMES,
        "ord_centre": ORD_CENTRES,
    }

    num_bins: int = 5  # K ordinal bins; the out-of-view class is K
    fov_deg: tuple[float, float] = (-90.0, 90.0)
    bin_scheme: str = "equal"  # "equal" | "kmeans"
    class_scheme: str = "ordinal"  # "ordinal" | "repo"
    axis_ema: float = 0.95
    # what L_ord's centred class means are centred on: "global" (the count-weighted mean of
    # every sample, OOV included: the paper's mu_bar) or "ordinal" (the unweighted mean of the
    # ordinal class means, as the targets are; no floor under unequal class counts; onc.py)
    ord_centre: str = "global"
    lambda_cdnv: float = 1.0
    lambda_ord: float = 1.0
    lambda_orth: float = 1.0
    etf_cdnv: float = 0.1
    etf_std_norm: float = 10.0
    etf_std_angle: float = 10.0
