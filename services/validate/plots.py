"""Validation figures (matplotlib, Agg): the overlay of paper Figures 9-10 and Bland-Altman plots.

Both are read by clinicians and engineers: large fonts, degrees on every angle axis, a legend,
clinical motion names."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.validate.metrics import Agreement

REF_COLOR = "#222222"
IMU_COLOR = "#d1495b"
FONT = {
    "font.size": 15,
    "axes.titlesize": 17,
    "axes.labelsize": 15,
    "legend.fontsize": 14,
    "xtick.labelsize": 13,
    "ytick.labelsize": 13,
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def overlay_plot(
    path: str | Path,
    *,
    t_s: np.ndarray,
    imu: dict[str, np.ndarray],
    ref: dict[str, np.ndarray],
    stats: dict[str, Agreement],
    title: str = "",
    imu_label: str = "kinestream (IMU)",
    ref_label: str = "OptiTrack (optical)",
) -> Path:
    """One panel per motion: reference and IMU angle (degrees) against time `t_s` (N,) seconds.

    `imu`/`ref` column -> (N,) degrees on the same times; `stats` column -> Agreement (RMSE in
    the panel title). Returns the written PNG path."""
    plt = _pyplot()
    cols = [c for c in imu if c in ref]
    with plt.rc_context(FONT):
        fig, axes = plt.subplots(
            len(cols), 1, figsize=(14, 4.2 * len(cols) + 0.8), sharex=True, squeeze=False
        )
        for ax, col in zip(axes[:, 0], cols, strict=True):
            a = stats.get(col)
            ax.plot(t_s, ref[col], color=REF_COLOR, lw=2.4, label=ref_label)
            ax.plot(t_s, imu[col], color=IMU_COLOR, lw=1.6, ls="--", label=imu_label)
            name = a.motion if a else col
            ax.set_title(f"{name}: RMSE {a.rmse_deg:.2f}°" if a else name, loc="left")
            ax.set_ylabel("Angle (°)")
            ax.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel("Time (s)")
        # One legend above the panels, so it never hides a curve.
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper right", ncol=2, frameon=False)
        fig.suptitle(title or " ", fontsize=18, x=0.01, ha="left")
        fig.tight_layout(rect=(0, 0, 1, 0.97))
        out = Path(path)
        fig.savefig(out, dpi=100)
        plt.close(fig)
    return out


def bland_altman_plot(
    path: str | Path,
    *,
    imu: dict[str, np.ndarray],
    ref: dict[str, np.ndarray],
    stats: dict[str, Agreement],
    title: str = "",
) -> Path:
    """One panel per motion: difference (IMU - reference) against the mean of both, degrees,
    with the bias and the 95 % limits of agreement."""
    plt = _pyplot()
    cols = [c for c in imu if c in ref]
    with plt.rc_context(FONT):
        fig, axes = plt.subplots(1, len(cols), figsize=(7.5 * len(cols), 6.5), squeeze=False)
        for ax, col in zip(axes[0], cols, strict=True):
            a, b = np.asarray(imu[col], float), np.asarray(ref[col], float)
            ok = np.isfinite(a) & np.isfinite(b)
            mean, diff = (a[ok] + b[ok]) / 2, a[ok] - b[ok]
            ax.scatter(mean, diff, s=6, alpha=0.35, color=IMU_COLOR, edgecolors="none")
            s = stats.get(col)
            if s is not None and s.n:
                ax.axhline(s.bias_deg, color=REF_COLOR, lw=2, label=f"mean {s.bias_deg:+.2f}°")
                ax.axhline(
                    s.loa_high_deg,
                    color=REF_COLOR,
                    lw=1.6,
                    ls="--",
                    label=f"95% limits {s.loa_low_deg:+.2f}° / {s.loa_high_deg:+.2f}°",
                )
                ax.axhline(s.loa_low_deg, color=REF_COLOR, lw=1.6, ls="--")
                ax.set_title(f"{s.motion}\nRMSE {s.rmse_deg:.2f}°, n = {s.n}", loc="left")
            else:
                ax.set_title(col, loc="left")
            ax.set_xlabel("Mean of IMU and optical (°)")
            ax.set_ylabel("IMU − optical (°)")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best", framealpha=0.9)
        if title:
            fig.suptitle(title, fontsize=18)
        fig.tight_layout()
        out = Path(path)
        fig.savefig(out, dpi=100)
        plt.close(fig)
    return out
