"""A restarted fusion keeps a running session's calibration, and only then."""

from __future__ import annotations

import time

from schemas.config import parse_clinic_config
from schemas.messages import Calibration
from services.fusion import state
from services.fusion.engine import FusionEngine
from services.fusion.settings import FusionSettings
from tests.fusion_support import arm_calibration

CONFIG = {
    "site": "s",
    "beds": [
        {
            "id": "bed-1",
            "patient": "p-1",
            "sensors": [
                {"unit": "u", "sensor": 0, "segment": "right_upper_arm", "mount_deg": [0, 0, 90]},
                {"unit": "u", "sensor": 1, "segment": "right_forearm", "mount_deg": [180, 0, 90]},
            ],
        }
    ],
}


def _calibration(mounts: tuple = ((0, 0, 90), (180, 0, 90))) -> Calibration:
    segments = ("right_upper_arm", "right_forearm")
    return arm_calibration(
        site="s", bed="bed-1", unit="u", mounts=tuple(zip(segments, mounts, strict=True))
    )


def test_saved_calibration_comes_back_only_while_the_session_goes_on(tmp_path) -> None:
    now = time.time_ns()
    state.save(tmp_path, site="s", bed="bed-1", calibration=_calibration(), last_data_ns=now)
    got = state.load(tmp_path, site="s", bed="bed-1", now_ns=now + 2 * 10**9, max_pause_s=5.0)
    assert got is not None and got[0] == _calibration() and got[1] == now
    # A pause longer than a session's idle time: a new session, the sensors may have moved.
    assert (
        state.load(tmp_path, site="s", bed="bed-1", now_ns=now + 6 * 10**9, max_pause_s=5) is None
    )
    assert state.load(tmp_path, site="s", bed="bed-2", now_ns=now, max_pause_s=5) is None
    (tmp_path / "s" / "bed-1.json").write_text("{not json")
    assert state.load(tmp_path, site="s", bed="bed-1", now_ns=now, max_pause_s=5) is None


def test_engine_restores_only_a_calibration_that_matches_the_assignment() -> None:
    engine = FusionEngine(parse_clinic_config(CONFIG), FusionSettings(site="s"))
    assert not engine.restore(_calibration(mounts=((0, 0, 0), (180, 0, 90))), last_data_ns=1)
    assert engine.beds["bed-1"].calibration is None
    assert engine.restore(_calibration(), last_data_ns=1)
    bed = engine.beds["bed-1"]
    assert bed.calibration is not None and set(bed.mounts) == {("u", 0), ("u", 1)}
    assert bed.last_data_ns == 1


def _toml(path, bed: str) -> None:
    path.write_text(
        f'site = "s"\n[[beds]]\nid = "{bed}"\npatient = "p-1"\n'
        '[[beds.sensors]]\nunit = "u"\nsensor = 0\nsegment = "right_upper_arm"\n'
    )


def test_a_run_time_assignment_outlives_a_restart_while_the_clinic_file_is_unchanged(
    tmp_path,
) -> None:
    from services.fusion.state import initial_config

    clinic, d = tmp_path / "clinic.toml", tmp_path / "state"
    _toml(clinic, "bed-1")
    settings = FusionSettings(site="s", config=clinic, state_dir=d)
    assert [b.id for b in initial_config(settings).beds] == ["bed-1"]
    # `kinestream assign --set` moved the unit to bed-7; the worker saved it.
    moved = parse_clinic_config({**CONFIG, "beds": [{**CONFIG["beds"][0], "id": "bed-7"}]})
    state.save_assignment(d, site="s", instance="0", config=moved, base=state.file_digest(clinic))
    assert initial_config(settings) == moved
    # Another worker instance has its own file; a different site never takes it.
    assert [b.id for b in initial_config(settings.model_copy(update={"instance": "1"})).beds] == [
        "bed-1"
    ]
    assert state.load_assignment(d, site="x", instance="0", base=state.file_digest(clinic)) is None
    # The clinic file was edited since: the file is the newer decision.
    _toml(clinic, "bed-2")
    assert [b.id for b in initial_config(settings).beds] == ["bed-2"]
    # A torn or foreign file is ignored, never fatal.
    (d / "s" / "assignment.0.json").write_text('{"base": null, "config": {"beds": 3}}')
    assert state.load_assignment(d, site="s", instance="0", base=None) is None


def test_the_store_writes_a_calibration_once_and_every_beds_data_time_in_one_file(
    tmp_path, monkeypatch
) -> None:
    written: list[str] = []
    real_write = state._write
    monkeypatch.setattr(
        state, "_write", lambda p, text: (written.append(p.name), real_write(p, text))
    )
    settings = FusionSettings(site="s", state_dir=tmp_path, instance="0")
    engine = FusionEngine(parse_clinic_config(CONFIG), settings)
    store = state.Store(settings)
    now = time.time_ns()
    store.save(engine)  # nothing calibrated: nothing written
    assert written == []
    assert engine.restore(_calibration(), last_data_ns=now)
    store.save(engine)
    engine.beds["bed-1"].last_data_ns = now + 10 * 10**9  # the session goes on
    store.save(engine)
    assert written == ["bed-1.json", "last-data.0.json", "last-data.0.json"]
    assert state.load_last_data(tmp_path, site="s") == {"bed-1": now + 10 * 10**9}
    # 12 s after the calibration was written, 2 s after the latest data: the session goes on.
    restarted = FusionEngine(parse_clinic_config(CONFIG), settings)
    state.Store(settings).restore(restarted, now_ns=now + 12 * 10**9)
    bed = restarted.beds["bed-1"]
    assert bed.calibration == _calibration() and bed.last_data_ns == now + 10 * 10**9
    # The bed's own file alone is 12 s old: a new session.
    assert (
        state.load(tmp_path, site="s", bed="bed-1", now_ns=now + 12 * 10**9, max_pause_s=5) is None
    )


def test_the_newest_data_time_of_any_worker_wins_and_a_torn_file_is_skipped(tmp_path) -> None:
    now = time.time_ns()
    state.save(tmp_path, site="s", bed="bed-1", calibration=_calibration(), last_data_ns=now)
    state.save_last_data(tmp_path, site="s", instance="0", last_data_ns={"bed-1": now + 1})
    state.save_last_data(tmp_path, site="s", instance="1", last_data_ns={"bed-1": now + 7 * 10**9})
    (tmp_path / "s" / "last-data.2.json").write_text('{"last_data_ns": [1, 2')
    last = state.load_last_data(tmp_path, site="s")
    assert last == {"bed-1": now + 7 * 10**9}
    got = state.load(
        tmp_path, site="s", bed="bed-1", now_ns=now + 9 * 10**9, max_pause_s=5, last_data=last
    )
    assert got is not None and got[1] == now + 7 * 10**9
    assert state.load_last_data(tmp_path, site="other") == {}
