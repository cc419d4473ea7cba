"""`kinestream status`: health reports in, the site's problems out."""

from __future__ import annotations

from schemas.messages import (
    FusionHealth,
    IngestHealth,
    KinematicsHealth,
    RecorderHealth,
    SensorCounters,
)
from services.status.core import site_status

NOW = 1_700_000_000_000_000_000


def _reports(changes: dict | None = None, *, t_ns: int = NOW - 500_000_000) -> dict:
    ingest = IngestHealth(
        site="s", instance="0", t_ns=t_ns, uptime_s=60.0, datagrams=3600, records=7200,
        rejected={}, oversize_datagrams=0,
        sensors=[SensorCounters(unit="u1", sensor=k, kind="R", received=3600, lost=k)
                 for k in (0, 1)],
    )  # fmt: skip
    fusion = FusionHealth(
        site="s", instance="0", t_ns=t_ns, samples_in=7200, samples_out=7190, unassigned=0,
        resyncs=0, resets=0, late_dropped=0, decode_errors=0, sensors=2,
    )  # fmt: skip
    kin = KinematicsHealth(
        site="s", instance="0", t_ns=t_ns, segments_in=7190, angles_out=3595, stale_skipped=0,
        decode_errors=0,
    )  # fmt: skip
    rec = RecorderHealth(
        site="s", instance="0", t_ns=t_ns, received=20000, unrouted=0, decode_errors=0,
        open_sessions=1, closed_files=0, write_errors=0, queue=12,
    )  # fmt: skip
    out = {("ingest", "0"): ingest, ("fusion", "0"): fusion, ("kinematics", "0"): kin,
           ("recorder", "0"): rec}  # fmt: skip
    for (service, instance), update in (changes or {}).items():
        key = (service, instance)
        if update is None:
            del out[key]
        else:
            out[key] = out.get(key, out[(service, "0")]).model_copy(update=update)
    return out


def test_a_healthy_site_has_one_line_per_process_and_no_problem() -> None:
    st = site_status(_reports())
    assert st.problems == [] and st.warnings == []
    assert [line.split()[0] for line in st.lines] == ["ingest", "fusion", "kinematics", "recorder"]
    assert "2 sensors, 7200 records, 1 lost, 0 rejected" in st.lines[0]
    assert "7200 samples in, 7190 out" in st.lines[1]


def test_a_missing_service_is_a_problem() -> None:
    st = site_status(_reports({("recorder", "0"): None}))
    assert st.problems == ["no recorder is running (no health report)"]
    assert st.lines[-1].split() == ["recorder", "-", "not", "running"]
    # Another host's clock 12 s off is no problem: the reports were heard live.
    assert site_status(_reports(t_ns=NOW - 12 * 10**9)).problems == []


def test_what_is_wrong_is_named() -> None:
    st = site_status(
        _reports({
            ("recorder", "0"): {"write_errors": 2, "failing_beds": ["bed-3"],
                                "held_bytes": 1_500_000},
            ("fusion", "1"): {"instance": "1", "unassigned": 300, "unassigned_units": ["u7"]},
            ("ingest", "0"): {"rejected": {"bad_number": 3, "non_ascii": 9}},
            ("kinematics", "0"): {"invalid": 4},
        }),
    )  # fmt: skip
    assert st.problems == [
        "recorder 0: cannot write the files of 1 beds (bed-3; disk full?), 1.5 MB held in "
        "memory, retrying"
    ]
    assert st.warnings == [
        "ingest 0: 12 records rejected (mostly non_ascii)",
        "fusion 1: 300 samples from units no bed claims: u7",
        "kinematics 0: 0 undecodable messages, 4 segment samples that are no rotation",
    ]
    assert [line.split()[:2] for line in st.lines][1:3] == [["fusion", "0"], ["fusion", "1"]]


def test_write_errors_are_a_problem_while_they_last_and_a_loss_for_good() -> None:
    over = site_status(_reports({("recorder", "0"): {"write_errors": 7}}))
    assert over.problems == [] and over.warnings == ["recorder 0: 7 write errors (recovered)"]
    lost = site_status(_reports({("recorder", "0"): {"write_errors": 7, "not_written": 40}}))
    assert lost.problems == ["recorder 0: 40 messages lost to write errors"]


def test_names_from_the_bus_reach_the_terminal_escaped() -> None:
    """A unit id, an instance or a reject reason from a forged report cannot send escape
    sequences to the operator's terminal (clear screen, retitle, recolour, reorder text)."""
    evil = "u\x1b[2J\x1b]0;owned\x07\u202e\x9b31m\n"
    st = site_status(
        _reports({
            ("fusion", "0"): {"instance": "0\x1b[1A", "unassigned": 5, "unassigned_units": [evil]},
            ("ingest", "0"): {"rejected": {"bad\x1b[31m": 2}},
        }),
    )  # fmt: skip
    text = "\n".join(st.lines + st.warnings + st.problems)
    assert all(c.isprintable() for c in text.replace("\n", ""))
    assert st.warnings == [
        "ingest 0: 2 records rejected (mostly bad\\x1b[31m)",
        "fusion 0\\x1b[1A: 5 samples from units no bed claims: "
        "u\\x1b[2J\\x1b]0;owned\\x07\\u202e\\x9b31m\\n",
    ]
    assert st.lines[1].startswith("fusion      0\\x1b[1A ")


def test_raw_data_lost_at_any_stage_is_a_problem() -> None:
    """Issue 9: loss the host or a service caused (not the sensors' radio) exits 1."""
    st = site_status(
        _reports({
            ("ingest", "0"): {"rx_dropped": 45_215, "evicted": 16},
            ("fusion", "0"): {"queue_dropped": 3},
            ("kinematics", "0"): {"queue_dropped": 2, "rejected": {"bundle": 1, "invalid": 4},
                                  "beds_evicted": 5},
            ("recorder", "0"): {"queue_dropped": 7, "queue": 12_000},
        }),
    )  # fmt: skip
    assert st.problems == [
        "ingest 0: the host dropped 45215 datagrams before ingest read them (overloaded: fewer "
        "beds per host, or more cores)",
        "fusion 0: 3 input messages lost (overloaded)",
        "kinematics 0: 2 input messages lost (overloaded)",
        "recorder 0: 7 messages lost unrecorded (overloaded)",
        "recorder 0: 12000 messages waiting (disk too slow?)",
    ]
    assert st.warnings == [
        "ingest 0: 16 idle sensors dropped from a full sensor table",
        "kinematics 0: input refused (bundle 1), 5 beds forgotten to make room",
    ]
    # The sensors' own gaps (radio) and viewer channels left off are not problems.
    calm = site_status(_reports({("recorder", "0"): {"viewer_shed": 900}}))
    assert calm.problems == [] and calm.warnings == []


def test_refusals_by_reason_are_warnings() -> None:
    """Fusion's and the recorder's `rejected` (fuzz findings 4, 5) show as warnings."""
    st = site_status(
        _reports({
            ("fusion", "0"): {"rejected": {"command": 167, "bundle": 2}},
            ("recorder", "0"): {"rejected": {"model": 918, "kind": 0, "time": 1}},
        }),
    )  # fmt: skip
    assert st.problems == []
    assert st.warnings == [
        "fusion 0: input refused (bundle 2, command 167)",
        "recorder 0: input refused, not recorded (model 918, time 1)",
    ]


def test_a_poor_calibration_grade_is_a_warning_naming_bed_and_joint() -> None:
    """Kinematics' `calibration_grades` (docs/calibration.md): a poor one is a warning per bed
    and joint; good and fair grades say nothing."""
    grades = {"bed-1/right_elbow": "poor", "bed-2/left_elbow": "fair", "bed-3/right_knee": "good",
              "bed-4/left_knee": "poor"}  # fmt: skip
    st = site_status(_reports({("kinematics", "0"): {"calibration_grades": grades}}))
    assert st.problems == []
    assert st.warnings == [
        "bed bed-1, right elbow: calibration quality poor (kinematics 0): recalibrate before "
        "recording",
        "bed bed-4, left knee: calibration quality poor (kinematics 0): recalibrate before "
        "recording",
    ]
    fine = {"bed-1/right_elbow": "fair"}
    assert site_status(_reports({("kinematics", "0"): {"calibration_grades": fine}})).warnings == []
