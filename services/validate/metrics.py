"""Agreement between the IMU and the optical reference: RMSE per motion (paper Table 5), bias and
Bland-Altman 95 % limits of agreement (Bland & Altman 1986)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from schemas.joints import motion_title


@dataclass(frozen=True)
class Agreement:
    """IMU minus reference over the `n` samples where both exist; all values in degrees."""

    column: str
    motion: str
    n: int
    rmse_deg: float
    bias_deg: float  # mean difference (IMU - reference)
    sd_deg: float  # standard deviation of the difference
    loa_low_deg: float  # bias - 1.96 sd
    loa_high_deg: float  # bias + 1.96 sd
    max_abs_deg: float
    r: float  # Pearson correlation

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square of a - b (degrees) over samples where both are finite (NaN if none)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d * d))) if d.size else float("nan")


def agreement(imu: np.ndarray, ref: np.ndarray, *, column: str) -> Agreement:
    """Agreement of two (N,) degree series on the same times (NaN where absent)."""
    a, b = np.asarray(imu, float), np.asarray(ref, float)
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    n = int(ok.sum())
    nan = float("nan")
    if n == 0:
        return Agreement(
            column, motion_title(column, side=False), 0, nan, nan, nan, nan, nan, nan, nan
        )
    bias = float(np.mean(d))
    sd = float(np.std(d, ddof=1)) if n > 1 else 0.0
    r = nan
    if n > 2 and np.std(a[ok]) > 0 and np.std(b[ok]) > 0:
        r = float(np.corrcoef(a[ok], b[ok])[0, 1])
    return Agreement(
        column=column,
        motion=motion_title(column, side=False),
        n=n,
        rmse_deg=float(np.sqrt(np.mean(d * d))),
        bias_deg=bias,
        sd_deg=sd,
        loa_low_deg=bias - 1.96 * sd,
        loa_high_deg=bias + 1.96 * sd,
        max_abs_deg=float(np.max(np.abs(d))),
        r=r,
    )


def format_table(rows: list[Agreement], *, title: str = "RMSE: OptiTrack vs kinestream") -> str:
    """A Table 5-like plain-text table (motion, RMSE) with bias, limits of agreement, r, n."""
    head = ["Motion", "RMSE (°)", "Bias (°)", "95% LoA (°)", "Max |err| (°)", "r", "Samples"]
    body = [
        [
            a.motion,
            f"{a.rmse_deg:.2f}",
            f"{a.bias_deg:+.2f}",
            f"{a.loa_low_deg:+.2f} to {a.loa_high_deg:+.2f}",
            f"{a.max_abs_deg:.2f}",
            f"{a.r:.3f}",
            str(a.n),
        ]
        for a in rows
    ]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]

    def line(cells: list[str]) -> str:
        first = cells[0].ljust(widths[0])
        return "  ".join([first, *(c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True))])

    rule = "-" * len(line(head))
    return "\n".join([title, rule, line(head), rule, *(line(r) for r in body), rule])
