"""Import OptiTrack Motive CSV exports (format version 1.21 and newer; pure, no I/O but the file).

Layout (Motive 1.x-3.x, "Format Version" 1.21-1.25):

    line 1      take metadata as key,value pairs: Format Version, Take Name, Capture/Export
                Frame Rate, Rotation Type (Quaternion or an Euler order such as XYZ),
                Length Units, Coordinate Space, ...
    (blank)
    header rows one cell per column: asset type ("Rigid Body", "Marker", ...), asset name,
                asset ID, optionally Parent (1.22+), then the quantity ("Rotation", "Position",
                "Mean Marker Error", ...). Newer exports label them in column 0 or 1
                ("Type", "Name", "ID", "Parent"); 1.21 leaves the label cells empty.
    axis row    "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,..."
    data rows   one per frame; an empty field is a missing value (occlusion) -> NaN

Columns are found through the header rows, never by position, so exports with other assets,
other column orders or extra rows read the same. Malformed files raise `MotiveFormatError`
naming the file and line.
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.quat import from_rotation, wxyz
from services.validate.errors import MotiveFormatError

MIN_VERSION = (1, 21)
LENGTH_UNITS_M = {"meters": 1.0, "centimeters": 0.01, "millimeters": 0.001}
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
# Row labels of newer exports (lower case) -> the header row they name.
_ROW_LABELS = {"type": "type", "name": "name", "id": "id", "parent": "parent"}
# Quantities that identify the quantity row of an unlabelled (1.21) header.
_QUANTITIES = {
    "rotation",
    "position",
    "marker quality",
    "mean marker error",
    "error per marker",
    "marker error",
    "size",
    "marker size",
}
_RIGID_BODY = "rigid body"


@dataclass(frozen=True)
class RigidBody:
    """One rigid body's track. Shapes: N = frames of the take.

    `quat` (N, 4) w, x, y, z: rigid body local frame -> Motive world (Y up by default), NaN
    where untracked; `position` (N, 3) metres in the Motive world; `mean_error` (N,) metres or
    None when the export has no marker-error column.
    """

    name: str
    asset_id: str
    parent: str
    quat: np.ndarray
    position: np.ndarray
    mean_error: np.ndarray | None = None

    def tracked(self) -> np.ndarray:
        """(N,) bool: frames with a complete orientation."""
        return np.all(np.isfinite(self.quat), axis=1)


@dataclass(frozen=True)
class MotiveTake:
    """A parsed export: per-frame `frame` (N,) int64, `t_s` (N,) seconds from the take start,
    and every rigid body by name."""

    path: str
    format_version: str
    metadata: dict[str, str]
    frame_rate_hz: float
    rotation_type: str  # "Quaternion" or an Euler order such as "XYZ"
    coordinate_space: str
    frame: np.ndarray
    t_s: np.ndarray
    rigid_bodies: dict[str, RigidBody] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.t_s)

    def rigid_body(self, name: str) -> RigidBody:
        """The rigid body called `name`; MotiveFormatError lists the available ones if absent."""
        try:
            return self.rigid_bodies[name]
        except KeyError:
            have = ", ".join(repr(n) for n in self.rigid_bodies) or "none"
            raise MotiveFormatError(
                f"{self.path}: no rigid body named {name!r} (rigid bodies: {have})"
            ) from None


def _version_tuple(v: str) -> tuple[int, ...] | None:
    m = re.fullmatch(r"\s*(\d+)\.(\d+)\s*", v)
    return (int(m.group(1)), int(m.group(2))) if m else None


def _metadata(cells: list[str], where: str) -> dict[str, str]:
    if not cells or cells[0].strip().lower() != "format version":
        got = ",".join(cells)[:60]
        raise MotiveFormatError(
            f"{where}:1: not a Motive CSV export: line 1 must start with 'Format Version,' "
            f"(got {got!r})"
        )
    meta: dict[str, str] = {}
    for i in range(0, len(cells) - 1, 2):
        key = cells[i].strip()
        if key:
            meta[key] = cells[i + 1].strip()
    return meta


def _blank(cells: list[str]) -> bool:
    return all(not c.strip() for c in cells)


def _classify_headers(
    rows: list[tuple[int, list[str]]], where: str
) -> tuple[dict[str, tuple[int, list[str]]], int]:
    """Header rows -> {"type"|"name"|"id"|"parent"|"quantity": (line, cells)} and the index of
    the first data column (after the row-label cells)."""
    found: dict[str, tuple[int, list[str]]] = {}
    unlabelled: list[tuple[int, list[str]]] = []
    for line, cells in rows:
        label = ""
        for c in cells[:2]:
            if c.strip().lower() in _ROW_LABELS:
                label = _ROW_LABELS[c.strip().lower()]
                break
        if not label and any(c.strip().lower() in _QUANTITIES for c in cells[2:]):
            label = "quantity"
        if label:
            if label in found:
                raise MotiveFormatError(
                    f"{where}:{line}: a second {label!r} header row (first on line "
                    f"{found[label][0]})"
                )
            found[label] = (line, cells)
        else:
            unlabelled.append((line, cells))
    # Format 1.21 has no labels: the rows come in the order type, name, ID (, parent).
    for slot in ("type", "name", "id", "parent"):
        if slot not in found and unlabelled:
            found[slot] = unlabelled.pop(0)
    if unlabelled:
        line = unlabelled[0][0]
        raise MotiveFormatError(f"{where}:{line}: unexpected header row")
    for need in ("type", "name", "quantity"):
        if need not in found:
            raise MotiveFormatError(
                f"{where}: no asset {need} header row before the 'Frame,Time,...' axis row"
            )
    return found, 2


def _to_float(
    matrix: list[list[str]], lines: list[int], labels: list[str], where: str
) -> np.ndarray:
    """Strings (N, C) (empty fields already 'nan') -> float64 (N, C); a bad cell raises naming
    its line and column. Blank-but-not-empty fields (spaces) also read as NaN."""
    if not matrix:
        return np.zeros((0, len(labels)))
    try:
        return np.array(matrix, dtype=np.float64)
    except ValueError:
        pass
    out = np.empty((len(matrix), len(labels)))
    for r, (row, line) in enumerate(zip(matrix, lines, strict=True)):
        for c, (v, label) in enumerate(zip(row, labels, strict=True)):
            try:
                out[r, c] = float(v) if v.strip() else np.nan
            except ValueError:
                raise MotiveFormatError(
                    f"{where}:{line}: {label}: cannot read {v.strip()[:30]!r} as a number"
                ) from None
    return out


def _rotation_to_quat(rot: np.ndarray, rotation_type: str) -> np.ndarray:
    """Motive rotation columns -> (N, 4) wxyz. Quaternion columns are X, Y, Z, W; Euler
    columns X, Y, Z degrees about the named axes, applied in the export's order (taken as
    intrinsic, scipy upper case; unverified against a real Euler export)."""
    out = np.full((len(rot), 4), np.nan)
    ok = np.all(np.isfinite(rot), axis=1)
    if rotation_type == "Quaternion":
        out[ok] = wxyz(rot[ok])
        return out
    if ok.any():
        # Angles are stored by axis (X, Y, Z columns); reorder them to the rotation order.
        idx = ["XYZ".index(a) for a in rotation_type]
        r = Rotation.from_euler(rotation_type, rot[ok][:, idx], degrees=True)
        out[ok] = from_rotation(r)
    return out


def parse_motive(text: str, *, source: str = "<motive>") -> MotiveTake:
    """Parse the text of a Motive CSV export; `source` names it in errors."""
    reader = csv.reader(io.StringIO(text))
    try:
        first = next(reader)
    except StopIteration:
        raise MotiveFormatError(f"{source}: empty file") from None
    except csv.Error as err:
        raise MotiveFormatError(f"{source}:1: {err}") from None
    meta = _metadata(first, source)
    version = meta.get("Format Version", "")
    vt = _version_tuple(version)
    if vt is None:
        raise MotiveFormatError(f"{source}:1: unreadable Format Version {version!r}")
    if vt < MIN_VERSION:
        raise MotiveFormatError(
            f"{source}:1: Motive CSV format {version} is not supported (1.21 and newer)"
        )
    rotation_type = meta.get("Rotation Type", "Quaternion").strip() or "Quaternion"
    if rotation_type.lower() == "quaternion":
        rotation_type = "Quaternion"
    elif rotation_type.upper() in EULER_ORDERS:
        rotation_type = rotation_type.upper()
    else:
        raise MotiveFormatError(f"{source}:1: unknown Rotation Type {rotation_type!r}")
    units = meta.get("Length Units", "Meters").strip().lower() or "meters"
    if units not in LENGTH_UNITS_M:
        raise MotiveFormatError(f"{source}:1: unknown Length Units {meta['Length Units']!r}")
    scale = LENGTH_UNITS_M[units]

    # Header rows up to the axis row "Frame,Time,...".
    headers: list[tuple[int, list[str]]] = []
    axis: list[str] | None = None
    axis_line = 0
    try:
        for cells in reader:
            line = reader.line_num
            if _blank(cells):
                continue
            head = cells[0].strip().lower()
            if head == "frame":
                axis, axis_line = cells, line
                break
            if re.fullmatch(r"-?\d+", head):
                raise MotiveFormatError(
                    f"{source}:{line}: data before the 'Frame,Time,...' axis row (header rows "
                    "missing?)"
                )
            headers.append((line, cells))
    except csv.Error as err:
        raise MotiveFormatError(f"{source}:{reader.line_num}: {err}") from None
    if axis is None:
        raise MotiveFormatError(f"{source}: no 'Frame,Time,...' axis row found")
    rows, first_col = _classify_headers(headers, source)
    width = len(axis)

    def cell(kind: str, j: int) -> str:
        if kind not in rows:
            return ""
        cells = rows[kind][1]
        return cells[j].strip() if j < len(cells) else ""

    axes = [a.strip() for a in axis]
    time_col = next((j for j, a in enumerate(axes) if a.lower().startswith("time")), None)
    if time_col is None:
        raise MotiveFormatError(f"{source}:{axis_line}: no Time column in the axis row")
    frame_col = 0

    # Rigid body columns: name -> quantity -> axis -> column index.
    bodies: dict[str, dict[str, dict[str, int]]] = {}
    info: dict[str, tuple[str, str]] = {}
    for j in range(first_col, width):
        if j in (frame_col, time_col) or cell("type", j).lower() != _RIGID_BODY:
            continue
        name = cell("name", j)
        if not name:
            raise MotiveFormatError(
                f"{source}:{rows['name'][0]}: column {j + 1}: rigid body without a name"
            )
        quantity = cell("quantity", j).lower()
        ax = axes[j].upper()
        slot = bodies.setdefault(name, {}).setdefault(quantity, {})
        if ax in slot:
            raise MotiveFormatError(
                f"{source}:{axis_line}: rigid body {name!r} has two {quantity} {ax} columns "
                f"({slot[ax] + 1} and {j + 1})"
            )
        slot[ax] = j
        info.setdefault(name, (cell("id", j), cell("parent", j)))

    rot_axes = ("X", "Y", "Z", "W") if rotation_type == "Quaternion" else ("X", "Y", "Z")
    wanted: list[int] = [frame_col, time_col]
    labels: list[str] = ["Frame", "Time"]
    layout: dict[str, dict[str, list[int]]] = {}
    for name, q in bodies.items():
        lay: dict[str, list[int]] = {}
        for quantity, need in (("rotation", rot_axes), ("position", ("X", "Y", "Z"))):
            have = q.get(quantity, {})
            missing = [a for a in need if a not in have]
            if missing:
                raise MotiveFormatError(
                    f"{source}:{axis_line}: rigid body {name!r} lacks {quantity} column(s) "
                    f"{', '.join(missing)} (rotation type {rotation_type})"
                )
            lay[quantity] = [len(wanted) + k for k in range(len(need))]
            wanted += [have[a] for a in need]
            labels += [f"column {have[a] + 1} ({name} {quantity} {a})" for a in need]
        err_q = q.get("mean marker error") or q.get("error per marker") or q.get("marker error")
        if err_q:
            j = next(iter(err_q.values()))
            lay["error"] = [len(wanted)]
            wanted.append(j)
            labels.append(f"column {j + 1} ({name} marker error)")
        layout[name] = lay

    # Data rows.
    matrix: list[list[str]] = []
    lines: list[int] = []
    try:
        for cells in reader:
            line = reader.line_num
            if _blank(cells):
                continue
            if len(cells) > width and any(c.strip() for c in cells[width:]):
                raise MotiveFormatError(
                    f"{source}:{line}: {len(cells)} fields, the header has {width}"
                )
            n = len(cells)
            # Empty field = missing value (occlusion); a short row is missing its tail.
            matrix.append([(cells[j] or "nan") if j < n else "nan" for j in wanted])
            lines.append(line)
    except csv.Error as err:
        raise MotiveFormatError(f"{source}:{reader.line_num}: {err}") from None
    data = _to_float(matrix, lines, labels, source)
    if len(data) == 0:
        raise MotiveFormatError(f"{source}: no data rows after line {axis_line}")

    frames = data[:, 0]
    for k, name in ((0, "Frame"), (1, "Time")):
        bad = np.flatnonzero(~np.isfinite(data[:, k]))
        if bad.size:
            raise MotiveFormatError(f"{source}:{lines[bad[0]]}: empty {name} field")
    if np.any(frames != np.round(frames)):
        bad = int(np.flatnonzero(frames != np.round(frames))[0])
        raise MotiveFormatError(f"{source}:{lines[bad]}: Frame {frames[bad]} is not an integer")
    t_s = data[:, 1].copy()
    back = np.flatnonzero(np.diff(t_s) <= 0)
    if back.size:
        raise MotiveFormatError(
            f"{source}:{lines[back[0] + 1]}: Time does not increase ({t_s[back[0]]} then "
            f"{t_s[back[0] + 1]})"
        )

    rate = 0.0
    for key in ("Export Frame Rate", "Capture Frame Rate"):
        try:
            rate = float(meta.get(key, ""))
        except ValueError:
            continue
        if rate > 0:
            break
    if rate <= 0:
        rate = 1.0 / float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.0

    rigid: dict[str, RigidBody] = {}
    for name, lay in layout.items():
        quat = _rotation_to_quat(data[:, lay["rotation"]], rotation_type)
        pos = data[:, lay["position"]] * scale
        err = data[:, lay["error"][0]] * scale if "error" in lay else None
        asset_id, parent = info[name]
        rigid[name] = RigidBody(
            name=name, asset_id=asset_id, parent=parent, quat=quat, position=pos, mean_error=err
        )

    return MotiveTake(
        path=source,
        format_version=version,
        metadata=meta,
        frame_rate_hz=rate,
        rotation_type=rotation_type,
        coordinate_space=meta.get("Coordinate Space", "Global"),
        frame=frames.astype(np.int64),
        t_s=t_s,
        rigid_bodies=rigid,
    )


def read_motive(path: str | Path) -> MotiveTake:
    """Read a Motive CSV export file (UTF-8, with or without BOM; Latin-1 tolerated)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise MotiveFormatError(f"cannot read Motive export {p}: {err}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_motive(text, source=str(p))
