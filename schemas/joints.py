"""Body segments and joints: the one catalog every service reads (documented in docs/joints.md).

Segment frames follow ISB (Wu et al. 2002, 2005): X anterior, Y along the segment towards
proximal (up in the calibration pose), Z to the right. In the calibration pose (standing or
seated, arms at the sides, palms facing the body) every segment frame coincides with the body
frame, so every joint angle is 0 there.

A joint's angles come from the distal segment's orientation relative to the proximal one,
decomposed in an intrinsic Euler sequence (`sequence`, scipy upper-case notation). Each motion
takes one of the three Euler angles (`index`) times `sign` so that the clinical positive
direction (flexion, abduction, internal rotation, pronation, ...) reads positive. Left-side
joints are mirrored through the sagittal plane first, so both sides read the same.
"""

from __future__ import annotations

from dataclasses import dataclass

SIDES = ("right", "left")
AXIAL_SEGMENTS = ("head", "thorax", "pelvis")
LIMB_SEGMENTS = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")
SEGMENTS: tuple[str, ...] = AXIAL_SEGMENTS + tuple(
    f"{side}_{seg}" for side in SIDES for seg in LIMB_SEGMENTS
)


@dataclass(frozen=True)
class Motion:
    """One analytical unit of motion: column `<side>_<label>_<name>_deg`."""

    label: str  # e.g. "elbow", or "forearm" for pronation-supination
    name: str  # e.g. "flexion", "pronation"
    index: int  # which angle of the Euler sequence
    sign: int  # +1 or -1: makes the clinical positive direction positive
    positive: str  # what a positive reading means, for the docs and reports
    negative: str


@dataclass(frozen=True)
class Joint:
    name: str  # "elbow"
    proximal: str  # limb segment without side, or an axial segment
    distal: str
    sequence: str  # intrinsic Euler sequence, scipy notation ("ZXY")
    motions: tuple[Motion, ...]
    note: str = ""

    def segments(self, side: str) -> tuple[str, str]:
        def full(seg: str) -> str:
            return seg if seg in AXIAL_SEGMENTS else f"{side}_{seg}"

        return full(self.proximal), full(self.distal)

    def columns(self, side: str) -> list[str]:
        return [f"{side}_{m.label}_{m.name}_deg" for m in self.motions]


JOINTS: dict[str, Joint] = {
    j.name: j
    for j in (
        Joint(
            "shoulder",
            "thorax",
            "upper_arm",
            "ZXY",
            (
                Motion("shoulder", "flexion", 0, +1, "flexion", "extension"),
                Motion("shoulder", "abduction", 1, -1, "abduction", "adduction"),
                Motion("shoulder", "rotation", 2, +1, "internal rotation", "external rotation"),
            ),
            note="Z-X'-Y'' reaches gimbal lock at ±90° abduction: there flexion and rotation "
            "are not separable and read unreliably.",
        ),
        Joint(
            "elbow",
            "upper_arm",
            "forearm",
            "ZXY",
            (
                Motion("elbow", "flexion", 0, +1, "flexion", "extension (hyperextension)"),
                Motion("forearm", "pronation", 2, +1, "pronation", "supination"),
            ),
            note="Paper Table 3: flexion about the mediolateral axis, pronation-supination about "
            "the forearm's long axis. The middle angle (carrying angle) is not reported.",
        ),
        Joint(
            "wrist",
            "forearm",
            "hand",
            "XZY",
            (
                Motion("wrist", "flexion", 0, +1, "palmar flexion", "dorsal extension"),
                Motion("wrist", "deviation", 1, +1, "radial deviation", "ulnar deviation"),
            ),
            note="In the calibration pose the palm faces the body, so palmar flexion turns about "
            "the anterior (X) axis and radial deviation about the mediolateral (Z) axis.",
        ),
        Joint(
            "hip",
            "pelvis",
            "thigh",
            "ZXY",
            (
                Motion("hip", "flexion", 0, +1, "flexion", "extension"),
                Motion("hip", "abduction", 1, -1, "abduction", "adduction"),
                Motion("hip", "rotation", 2, +1, "internal rotation", "external rotation"),
            ),
        ),
        Joint(
            "knee",
            "thigh",
            "shank",
            "ZXY",
            (
                Motion("knee", "flexion", 0, -1, "flexion", "extension (hyperextension)"),
                Motion("knee", "rotation", 2, +1, "internal rotation", "external rotation"),
            ),
        ),
        Joint(
            "ankle",
            "shank",
            "foot",
            "ZXY",
            (
                Motion("ankle", "dorsiflexion", 0, +1, "dorsiflexion", "plantar flexion"),
                Motion("ankle", "inversion", 1, +1, "inversion", "eversion"),
                Motion("ankle", "rotation", 2, +1, "internal rotation", "external rotation"),
            ),
        ),
    )
}


def joint_id(side: str, joint: str) -> str:
    """Key chunk for a joint of one side, e.g. `right_elbow`."""
    return f"{side}_{joint}"


def split_joint_id(jid: str) -> tuple[str, Joint]:
    side, _, name = jid.partition("_")
    if side not in SIDES or name not in JOINTS:
        raise ValueError(f"unknown joint {jid!r}")
    return side, JOINTS[name]


def joints_for(segments: set[str] | list[str]) -> list[str]:
    """Joint ids computable from a set of segments (both of a joint's segments present)."""
    have = set(segments)
    out = []
    for side in SIDES:
        for j in JOINTS.values():
            prox, dist = j.segments(side)
            if prox in have and dist in have:
                out.append(joint_id(side, j.name))
    return out


def parse_column(column: str) -> tuple[str, Joint, Motion] | None:
    """`right_elbow_flexion_deg` -> (side, joint, motion); None for a name outside the catalog."""
    side, _, rest = column.removesuffix("_deg").partition("_")
    if side in SIDES:
        for joint in JOINTS.values():
            for m in joint.motions:
                if rest == f"{m.label}_{m.name}":
                    return side, joint, m
    return None


def all_columns() -> list[str]:
    return [c for side in SIDES for j in JOINTS.values() for c in j.columns(side)]


# Clinical names of the exercises kinematics recognises (paper Table 4); others are prettified.
EXERCISE_NAMES = {
    "flexion_90": "Elbow flexion to 90°",
    "flexion_max": "Elbow flexion to maximum",
    "pronation": "Forearm pronation-supination",
    "pronation_supination": "Forearm pronation-supination",
}


def exercise_name(exercise: str) -> str:
    """`flexion_90` -> "Elbow flexion to 90°"; an unknown label prettified ("Abduction")."""
    return EXERCISE_NAMES.get(exercise, exercise.replace("_", " ").capitalize())


def motion_title(column: str, *, side: bool = True) -> str:
    """`right_elbow_flexion_deg` -> "Right elbow flexion-extension" (`side=False`: "Elbow
    flexion-extension", the clinical name of the pair); a column outside the catalog
    prettified."""
    found = parse_column(column)
    if found is None:
        return column.removesuffix("_deg").replace("_", " ").capitalize()
    s, _, m = found
    pair = f"{m.positive}-{m.negative.split(' (')[0]}"
    return f"{s.capitalize()} {m.label} {pair}" if side else f"{m.label.capitalize()} {pair}"
