"""Configuration of the control classes and the pretraining objectives."""

from dataclasses import dataclass
from typing import ClassVar

BIN_SCHEMES = ("equal", "kmeans")
CLASS_SCHEMES = ("ordinal", "repo")
ORD_CENTRES = ("global", "ordinal")


@dataclass(frozen=True)
class ObjectiveConfig:
    """Control classes (paper Sec. 3.2) and loss weights (Eq. 5, NC-ETF)."""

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
