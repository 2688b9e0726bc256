"""Speed laws: separation distance -> speed override.

The paper's law (Lasota et al., eq. 1): the speed reduction

    alpha(d) = 1                               d <  d_stop
             = 1 - beta (d - d_stop)^gamma     d_stop <= d <= d_slow
             = 0                               d >  d_slow

and the override is 100 (1 - alpha) percent. With beta = (d_slow - d_stop)^-gamma the curve
is continuous: alpha falls from 1 at d_stop to 0 at d_slow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class LawConfigError(ValueError):
    """Speed-law parameters refused, with the reason."""


@dataclass(frozen=True)
class LasotaParams:
    d_stop_m: float = 0.06
    d_slow_m: float = 0.15
    gamma: float = 1.0
    beta: float | None = None        # None: (d_slow - d_stop)^-gamma, the continuous choice
    allow_discontinuous: bool = False

    def __post_init__(self):
        for name in ("d_stop_m", "d_slow_m", "gamma"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise LawConfigError(f"{name} = {v}: must be finite")
        if self.d_stop_m < 0:
            raise LawConfigError(f"d_stop_m = {self.d_stop_m}: must be >= 0")
        if self.d_slow_m <= self.d_stop_m:
            raise LawConfigError(f"d_slow_m = {self.d_slow_m} must be greater than d_stop_m = {self.d_stop_m}")
        if self.gamma <= 0:
            raise LawConfigError(f"gamma = {self.gamma}: must be > 0")
        if self.beta is not None:
            if not math.isfinite(self.beta) or self.beta < 0:
                raise LawConfigError(f"beta = {self.beta}: must be finite and >= 0")
            alpha_at_slow = 1.0 - self.beta * (self.d_slow_m - self.d_stop_m) ** self.gamma
            if alpha_at_slow < -1e-9 and not self.allow_discontinuous:
                raise LawConfigError(
                    f"beta = {self.beta} makes alpha reach {alpha_at_slow:.4f} < 0 before d_slow "
                    f"(override above 100 %); use beta <= {self.beta_continuous:.6g} or allow_discontinuous")
            if abs(alpha_at_slow) > 1e-9 and not self.allow_discontinuous:
                raise LawConfigError(
                    f"beta = {self.beta} makes the speed curve jump at d_slow (alpha = {alpha_at_slow:.4f} "
                    f"just inside, 0 outside); the continuous beta is {self.beta_continuous:.6g}; "
                    f"set allow_discontinuous to accept it")

    @property
    def beta_continuous(self) -> float:
        return (self.d_slow_m - self.d_stop_m) ** -self.gamma

    @property
    def beta_effective(self) -> float:
        return self.beta_continuous if self.beta is None else self.beta


def lasota_alpha(d_m: float, p: LasotaParams) -> float:
    """Speed reduction alpha in [0, 1] (1 = stopped). NaN or negative distance -> 1 (stop)."""
    if not (d_m >= p.d_stop_m):  # also catches NaN
        return 1.0
    if d_m > p.d_slow_m:
        return 0.0
    alpha = 1.0 - p.beta_effective * (d_m - p.d_stop_m) ** p.gamma
    return min(1.0, max(0.0, alpha))


def lasota_override_percent(d_m: float, p: LasotaParams) -> float:
    """Speed override in percent, 100 (1 - alpha)."""
    return 100.0 * (1.0 - lasota_alpha(d_m, p))
