"""`kinestream progress --patient P`: a patient's range of motion across sessions and sites
(PNG + self-contained HTML, like the session report). The core is pure: catalogue rows in,
series and files out."""

from __future__ import annotations

import argparse
import base64
import html
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from schemas.joints import motion_title
from services.catalogue.db import Stored
from services.catalogue.query import iso
from services.catalogue.rows import CatalogueError
from services.catalogue.sessions_app import add_catalogue_arguments

SITE_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
SITE_COLORS = ("#1f3b73", "#f4a259", "#8cc084", "#c490d1", "#b3261e", "#7fd1c7")


@dataclass(frozen=True)
class Point:
    start_ns: int
    site: str
    bed: str
    session_id: str
    rom_deg: float
    min_deg: float
    max_deg: float
    repetitions: int


def series(stored: Sequence[Stored]) -> dict[str, list[Point]]:
    """motion column -> one point per session that measured it, oldest first."""
    out: dict[str, list[Point]] = {}
    for s in sorted(stored, key=lambda s: (s.row.start_ns, s.id)):
        for m in s.row.motions:
            out.setdefault(m.column, []).append(
                Point(
                    start_ns=s.row.start_ns,
                    site=s.row.site,
                    bed=s.row.bed,
                    session_id=s.row.session_id,
                    rom_deg=m.rom_deg,
                    min_deg=m.min_deg,
                    max_deg=m.max_deg,
                    repetitions=m.repetitions,
                )
            )
    return dict(sorted(out.items()))


def plot_progress(path: str | Path | io.BytesIO, data: dict[str, list[Point]], *, patient: str):
    """One panel per motion: ROM (°) per session against the session date, one marker and
    colour per site."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.dates as mdates
    import matplotlib.pyplot as plt
    import numpy as np

    sites = sorted({p.site for pts in data.values() for p in pts})
    style = {
        s: (SITE_MARKERS[i % len(SITE_MARKERS)], SITE_COLORS[i % len(SITE_COLORS)])
        for i, s in enumerate(sites)
    }
    n = max(1, len(data))
    with plt.rc_context({"font.size": 14, "axes.titlesize": 16}):
        fig, axes = plt.subplots(n, 1, figsize=(14, 3.6 * n), squeeze=False, sharex=True)
        for ax, (col, pts) in zip(axes[:, 0], data.items(), strict=False):
            t = np.array([p.start_ns for p in pts], dtype="datetime64[ns]")
            rom = np.array([p.rom_deg for p in pts])
            ax.plot(t, rom, color="#8a8f99", lw=1, zorder=1)
            for s in sites:
                mask = np.array([p.site == s for p in pts])
                if mask.any():
                    marker, color = style[s]
                    ax.scatter(
                        t[mask], rom[mask], marker=marker, color=color, s=60, label=s, zorder=2
                    )
            ax.set_title(motion_title(col))
            ax.set_ylabel("ROM (°)")
            ax.grid(alpha=0.3)
            ax.legend(title="site", loc="best")
        if not data:
            axes[0, 0].text(0.5, 0.5, "no motion recorded", ha="center", va="center")
        axes[-1, 0].xaxis.set_major_formatter(mdates.DateFormatter("%Y-%m-%d"))
        fig.suptitle(f"Range of motion across sessions: patient {patient}")
        fig.autofmt_xdate()
        fig.tight_layout()
        fig.savefig(path, format="png", dpi=100)
        plt.close(fig)


CSS = """body{font-family:system-ui,sans-serif;margin:2em;color:#1d2433}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #dde3ee;padding:4px 10px}
th{background:#eef2f8}td.n{text-align:right}img{width:100%;max-width:1400px}"""


def render_progress_html(data: dict[str, list[Point]], *, patient: str, png: bytes) -> str:
    parts = []
    for col, pts in data.items():
        rows = "".join(
            "<tr>"
            f"<td>{html.escape(iso(p.start_ns))}</td><td>{html.escape(p.site)}</td>"
            f"<td>{html.escape(p.bed)}</td><td>{html.escape(p.session_id)}</td>"
            f'<td class="n">{p.min_deg:.1f}°</td><td class="n">{p.max_deg:.1f}°</td>'
            f'<td class="n">{p.rom_deg:.1f}°</td><td class="n">{p.repetitions}</td></tr>'
            for p in pts
        )
        parts.append(
            f"<h2>{html.escape(motion_title(col))}</h2><table><tr><th>Session start (UTC)</th>"
            "<th>Site</th><th>Bed</th><th>Session</th><th>Minimum</th><th>Maximum</th>"
            f"<th>ROM</th><th>Repetitions</th></tr>{rows}</table>"
        )
    img = base64.b64encode(png).decode("ascii")
    title = f"Progress of patient {patient}"
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{html.escape(title)}</h1>"
        f'<img alt="Range of motion across sessions" src="data:image/png;base64,{img}">'
        + "".join(parts)
        + "<p>Angles in degrees. Generated by kinestream from the cloud catalogue.</p>"
        "</body></html>\n"
    )


def build_progress(
    stored: Sequence[Stored], *, patient: str, out_dir: str | Path
) -> tuple[Path, Path]:
    data = series(stored)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    plot_progress(buf, data, patient=patient)
    png = buf.getvalue()
    png_path = out / f"progress-{patient}.png"
    png_path.write_bytes(png)
    html_path = out / f"progress-{patient}.html"
    html_path.write_text(render_progress_html(data, patient=patient, png=png), encoding="utf-8")
    return png_path, html_path


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_catalogue_arguments(p)
    p.add_argument("--patient", required=True, help="patient pseudonym")
    p.add_argument("--site", help="only sessions of this site (default: every site)")
    p.add_argument("--since", help="sessions that started at or after (YYYY-MM-DD, UTC)")
    p.add_argument("--until", help="sessions that started before (YYYY-MM-DD, UTC)")
    p.add_argument("--out", default=".", help="output directory (default: here)")


def run(args: argparse.Namespace) -> int:
    from runtime.settings import load_settings
    from services.catalogue.db import Catalogue
    from services.catalogue.query import parse_time_ns
    from services.catalogue.settings import CatalogueSettings

    settings = load_settings(CatalogueSettings, archive_dir=args.archive_dir, url=args.url)
    with Catalogue(settings.database_url(), create=False) as cat:
        found = cat.query(
            patient=args.patient,
            site=args.site,
            since_ns=parse_time_ns(args.since) if args.since else None,
            until_ns=parse_time_ns(args.until) if args.until else None,
            with_motions=True,
        )
    if not found:
        raise CatalogueError(f"no catalogued session of patient {args.patient}")
    png, page = build_progress(found, patient=args.patient, out_dir=args.out)
    sites = sorted({s.row.site for s in found})
    print(f"{len(found)} session(s) at {len(sites)} site(s) ({', '.join(sites)})")
    print(f"wrote {png}\nwrote {page}")
    return 0
