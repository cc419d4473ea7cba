"""Joint angles as the paper's plain-text table (pure core): `t_s` then one column per motion.

Columns: `t_s` = seconds on the session clock since the session start, then every analytical
unit of motion recorded, named `<side>_<joint>_<motion>_deg` (schemas.joints), in the catalog
order (right before left, shoulder to ankle). One row per sample time; a motion without a
sample at that time is an empty cell.
"""

from __future__ import annotations

from typing import TextIO

import numpy as np

from schemas.joints import all_columns


def column_order(columns: list[str] | set[str]) -> list[str]:
    """Catalog order (schemas.joints.all_columns), unknown names last, alphabetically."""
    catalog = all_columns()
    known = [c for c in catalog if c in columns]
    return known + sorted(set(columns) - set(catalog))


def joint_table(
    *, t_ns: np.ndarray, columns: dict[str, np.ndarray], t0_ns: int
) -> tuple[list[str], np.ndarray]:
    """(header, table (N, 1+M) float64): t_s from `t0_ns`, then degrees in column order.

    t_ns: (N,) int64 ns; columns: name -> (N,) degrees (NaN where absent); t0_ns: session start."""
    names = column_order(list(columns))
    table = np.empty((len(t_ns), 1 + len(names)))
    table[:, 0] = (np.asarray(t_ns, dtype=np.int64) - int(t0_ns)) * 1e-9
    for i, n in enumerate(names):
        table[:, 1 + i] = columns[n]
    return ["t_s", *names], table


def write_csv(out: TextIO, header: list[str], table: np.ndarray, *, decimals: int = 6) -> int:
    """Write the table as CSV (empty cell for NaN); returns the number of data rows."""
    out.write(",".join(header) + "\n")
    fmt = f"{{:.{decimals}f}}"
    for row in table.tolist():
        out.write(",".join("" if v != v else fmt.format(v) for v in row) + "\n")
    return len(table)
