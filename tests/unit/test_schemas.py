"""The shared library: batch encoding, key space, clinic configuration, settings layering."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from runtime.settings import ServiceSettings, load_settings
from runtime.transport import ZenohSettings
from schemas import batches, keys, messages
from schemas.config import load_clinic_config, parse_clinic_config
from schemas.errors import BatchDecodeError, ConfigError, MessageDecodeError
from schemas.joints import JOINTS, all_columns, exercise_name, joints_for, motion_title
from schemas.messages import CalibrateRequest, IngestHealth, Message, from_bytes

EXAMPLE = """
site = "clinic-a"
auto_calibrate = true
[ingest]
host = "0.0.0.0"
port = 7700
[[beds]]
id = "bed-1"
patient = "p-001"
[[beds.sensors]]
unit = "imocap-3f2a9c"
sensor = 0
segment = "right_upper_arm"
mount_deg = [0, 0, 90]
[[beds.sensors]]
unit = "imocap-3f2a9c"
sensor = 1
segment = "right_forearm"
mount_deg = [180, 0, 90]
"""


@pytest.mark.parametrize("kind", list(batches.KINDS.values()), ids=lambda k: k.name)
def test_batch_round_trip_every_kind(kind: batches.BatchKind) -> None:
    rng = np.random.default_rng(kind.code)
    a = kind.empty(17)
    for name in kind.dtype.names:
        field = a[name]
        a[name] = (
            rng.integers(0, 1000, size=field.shape)
            if field.dtype.kind in "iu"
            else rng.normal(size=field.shape)
        )
    payload = batches.encode(kind, a)
    assert len(payload) == batches.HEADER_SIZE + 17 * kind.dtype.itemsize
    got_kind, got = batches.decode(payload, expect=kind)
    assert got_kind is kind
    assert got.tobytes() == a.tobytes()
    # concat: arrays, packed records, strided views and empty parts, as np.concatenate joins them
    parts = [a[:5], a[5:].tobytes(), a[::3], a[:0], got]
    joined = batches.concat(kind, parts)
    assert joined.dtype == kind.dtype and joined.flags.writeable
    want = np.concatenate([a[:5], a[5:], a[::3], a[:0], got])
    assert joined.tobytes() == want.tobytes() and len(joined) == 5 + 12 + 6 + 17
    assert len(batches.concat(kind, [])) == 0


def test_imu_layout_is_packed_little_endian() -> None:
    # 8 + 8 + 4 + 9 * 8 bytes: the layout docs/encoding.md describes.
    assert batches.IMU.dtype.itemsize == 92
    a = batches.IMU.empty(1)
    a["seq"] = 0x01020304
    raw = batches.encode(batches.IMU, a)
    assert raw[:8] == b"KS\x01\x01\x01\x00\x00\x00"
    assert raw[8 + 16 : 8 + 20] == b"\x04\x03\x02\x01"


def test_batch_prefix_identifies_the_kind_and_count_in_one_compare() -> None:
    for kind in batches.KINDS.values():
        x = batches.encode(kind, kind.empty(3))
        assert batches.unpack_prefix(x) == (batches.prefix(kind), 3)
        assert batches.peek(x) == (kind, 3)
    assert batches.prefix(batches.IMU) != batches.prefix(batches.DEVICE_QUAT)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "too short"),
        (b"XX\x01\x01\x00\x00\x00\x00", "magic"),
        (b"KS\x02\x01\x00\x00\x00\x00", "version"),
        (b"KS\x01\x63\x00\x00\x00\x00", "unknown batch kind"),
        (b"KS\x01\x01\x01\x00\x00\x00" + b"\x00" * 91, "must be 100 bytes"),
    ],
)
def test_batch_decode_errors(payload: bytes, message: str) -> None:
    with pytest.raises(BatchDecodeError, match=message):
        batches.decode(payload)


def test_batch_decode_rejects_other_kind() -> None:
    payload = batches.encode(batches.JOINT, batches.JOINT.empty(2))
    with pytest.raises(BatchDecodeError, match="expected a segment batch"):
        batches.decode(payload, expect=batches.SEGMENT)


@given(st.binary(max_size=300))
def test_batch_decode_never_crashes_on_garbage(data: bytes) -> None:
    try:
        kind, arr = batches.decode(data)
    except BatchDecodeError:
        return
    assert len(data) == batches.HEADER_SIZE + len(arr) * kind.dtype.itemsize


def test_keys_carry_site_unit_sensor_and_bed() -> None:
    k = keys.unit_imu("clinic-a", "imocap-3f2a9c", 1)
    assert k == "kinestream/clinic-a/unit/imocap-3f2a9c/1/imu"
    assert keys.parse(k) == {
        "site": "clinic-a",
        "scope": "unit",
        "unit": "imocap-3f2a9c",
        "sensor": "1",
        "leaf": "imu",
    }
    j = keys.bed_joint("clinic-a", "bed-1", "right_elbow")
    assert keys.parse(j)["bed"] == "bed-1"
    assert keys.parse(j)["name"] == "right_elbow"
    assert keys.parse(keys.health("clinic-a", "ingest", "0"))["service"] == "ingest"
    with pytest.raises(ValueError, match="site"):
        keys.unit_imu("clinic/a", "u", 0)
    with pytest.raises(ValueError, match="not a kinestream key"):
        keys.parse("other/clinic-a/unit/u/0/imu")


def test_route_cache_computes_once_per_key_and_stays_bounded() -> None:
    calls: list[str] = []

    def route(key: str) -> str | None:
        calls.append(key)
        return keys.parse(key).get("bed") if key.startswith("kinestream/") else None

    cache = keys.RouteCache(route, max_keys=3)
    j = keys.bed_joint("clinic-a", "bed-1", "right_elbow")
    assert cache.get(j) == "bed-1" and cache.get(j) == "bed-1"
    assert cache.get("junk") is None and cache.get("junk") is None  # None is remembered too
    assert calls == [j, "junk"]
    for i in range(5):  # a flood of new keys: the cache empties rather than grows
        cache.get(keys.bed_joint("clinic-a", f"bed-{i + 2}", "right_elbow"))
        assert len(cache) <= 3
    assert cache.get(j) == "bed-1" and calls.count(j) == 2  # computed again, the same route


def test_one_unit_id_grammar_for_the_clinic_file_and_the_wire() -> None:
    import re

    from services.ingest.protocol import parse_datagram

    unit = "u" * 32
    assert re.fullmatch(keys.UNIT_PATTERN, unit) and not re.fullmatch(keys.UNIT_PATTERN, unit + "u")
    bed = {
        "id": "bed-1",
        "patient": "p-1",
        "sensors": [{"unit": unit, "sensor": 0, "segment": "thorax"}],
    }
    assert parse_clinic_config({"site": "s", "beds": [bed]}).beds[0].sensors[0].unit == unit
    bed["sensors"][0]["unit"] = unit + "u"
    with pytest.raises(ConfigError, match="unit"):
        parse_clinic_config({"site": "s", "beds": [bed]})
    ok = parse_datagram(f"IMC1,{unit},0,1,2,R,0,0,0,0,0,0,0,0,0".encode())
    long = parse_datagram(f"IMC1,{unit}u,0,1,2,R,0,0,0,0,0,0,0,0,0".encode())
    assert ok.accepted == 1 and long.accepted == 0 and list(long.rejected) == ["bad_unit"]


def test_example_config_loads(tmp_path) -> None:
    p = tmp_path / "clinic.toml"
    p.write_text(EXAMPLE)
    cfg = load_clinic_config(p)
    assert cfg.site == "clinic-a"
    assert cfg.ingest == {"host": "0.0.0.0", "port": 7700}
    bed, sensor = cfg.sensor_map()[("imocap-3f2a9c", 1)]
    assert bed.id == "bed-1"
    assert sensor.segment == "right_forearm"
    assert sensor.mount_deg == (180.0, 0.0, 90.0)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (
            lambda t: t.replace('segment = "right_forearm"', 'segment = "right_elbo"'),
            "beds[0].sensors[1].segment",
        ),
        (lambda t: t.replace("sensor = 1", "sensor = 16"), "beds[0].sensors[1].sensor"),
        (lambda t: t.replace('patient = "p-001"', 'patient = "Jane Doe"'), "beds[0].patient"),
        (lambda t: t.replace('site = "clinic-a"', 'site = "clinic a"'), "site"),
        (
            lambda t: t.replace("sensor = 1", "sensor = 0"),
            "beds[0].sensors[1]",
        ),  # same sensor twice
        (lambda t: t + "\nunknown = 1\n", "unknown"),
    ],
)
def test_invalid_config_names_the_field(tmp_path, edit, field: str) -> None:
    p = tmp_path / "clinic.toml"
    p.write_text(edit(EXAMPLE))
    with pytest.raises(ConfigError) as err:
        load_clinic_config(p)
    assert str(p) in str(err.value)
    assert field in str(err.value)


def test_config_file_errors_are_clear(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_clinic_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("site = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_clinic_config(bad)


def test_sensor_assigned_to_two_beds_is_refused() -> None:
    data = {
        "site": "s",
        "beds": [
            {
                "id": "b1",
                "patient": "p1",
                "sensors": [{"unit": "u", "sensor": 0, "segment": "thorax"}],
            },
            {
                "id": "b2",
                "patient": "p2",
                "sensors": [{"unit": "u", "sensor": 0, "segment": "thorax"}],
            },
        ],
    }
    with pytest.raises(ConfigError, match=r"beds\[1\]\.sensors\[0\].*bed b1 and bed b2"):
        parse_clinic_config(data)


class _DemoSettings(ServiceSettings):
    model_config = {"env_prefix": "KINESTREAM_DEMOSVC_"}
    section = "ingest"
    host: str = "127.0.0.1"
    port: int = 1


def test_settings_layering_flags_env_file_defaults(tmp_path, monkeypatch) -> None:
    p = tmp_path / "clinic.toml"
    p.write_text(EXAMPLE)
    assert _DemoSettings().port == 1
    s = load_settings(_DemoSettings, config=p)
    assert (s.site, s.host, s.port) == ("clinic-a", "0.0.0.0", 7700)
    monkeypatch.setenv("KINESTREAM_DEMOSVC_PORT", "7800")
    assert load_settings(_DemoSettings, config=p).port == 7800
    assert load_settings(_DemoSettings, config=p, port=7900, host=None).port == 7900
    monkeypatch.setenv("KINESTREAM_DEMOSVC_PORT", "seventy")
    with pytest.raises(ConfigError, match="port"):
        load_settings(_DemoSettings, config=p)


def test_zenoh_settings_from_environment(monkeypatch) -> None:
    assert ZenohSettings().connect == ["tcp/127.0.0.1:7447"]
    assert ZenohSettings().multicast_scouting is False
    monkeypatch.setenv("KINESTREAM_ZENOH_CONNECT", "tcp/127.0.0.1:1,tcp/127.0.0.1:2")
    monkeypatch.setenv("KINESTREAM_ZENOH_LISTEN", '["tcp/127.0.0.1:3"]')
    s = ZenohSettings()
    assert s.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert s.listen == ["tcp/127.0.0.1:3"]


def test_messages_round_trip_and_schemas() -> None:
    h = IngestHealth(
        site="s", instance="0", t_ns=1, uptime_s=1.0, datagrams=2, records=3,
        rejected={"bad_magic": 1}, oversize_datagrams=0, sensors=[],
    )  # fmt: skip
    assert from_bytes(IngestHealth, h.to_bytes()) == h
    with pytest.raises(MessageDecodeError, match="CalibrateRequest"):
        from_bytes(CalibrateRequest, b'{"duration_s": -1}')
    # Every message has a JSON Schema (the recorder registers it with the message's channel).
    models = [
        m for m in vars(messages).values()
        if isinstance(m, type) and issubclass(m, Message) and m is not Message
    ]  # fmt: skip
    schemas = {m.__name__: m.model_json_schema() for m in models}
    assert {"Calibration", "IngestHealth", "SessionSummary", "AssignmentReply"} <= set(schemas)
    assert schemas["Calibration"]["properties"]["ok"]["type"] == "boolean"


def test_joint_catalog_columns() -> None:
    assert JOINTS["elbow"].columns("right") == [
        "right_elbow_flexion_deg",
        "right_forearm_pronation_deg",
    ]
    assert "left_knee_flexion_deg" in all_columns()
    assert joints_for(["left_upper_arm", "left_forearm"]) == ["left_elbow"]


def test_motion_titles_and_exercise_names() -> None:
    assert motion_title("left_knee_flexion_deg") == "Left knee flexion-extension"
    assert motion_title("left_knee_flexion_deg", side=False) == "Knee flexion-extension"
    assert motion_title("right_forearm_pronation_deg") == "Right forearm pronation-supination"
    assert motion_title("right_tail_wag_deg") == "Right tail wag"  # outside the catalog
    assert exercise_name("flexion_90") == "Elbow flexion to 90°"
    assert exercise_name("pronation") == exercise_name("pronation_supination")
    assert exercise_name("wrist_deviation") == "Wrist deviation"


def test_a_zenoh_file_wins_for_what_it_sets_and_flags_fill_the_rest(tmp_path) -> None:
    import json

    from runtime.transport import zenoh_config

    def get(conf, path: str):
        return json.loads(conf.get_json(path))

    full = tmp_path / "full.json5"
    full.write_text(
        '{ mode: "client", connect: { endpoints: ["tls/router.clinic.local:7447"] },\n'
        '  listen: { endpoints: ["tcp/127.0.0.1:7999"] },\n'
        "  scouting: { multicast: { enabled: true } } }"
    )
    flags = dict(mode="peer", connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"])
    conf = zenoh_config(ZenohSettings(config_file=full, multicast_scouting=False, **flags))
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tls/router.clinic.local:7447"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(conf, "scouting/multicast/enabled") is True
    # A file that sets only TLS: every one of the four comes from the settings.
    tls = tmp_path / "tls.json5"
    tls.write_text('{ transport: { link: { tls: { root_ca_certificate: "/x/ca.pem" } } } }')
    conf = zenoh_config(
        ZenohSettings(config_file=tls, mode="client", connect=["tls/r:1"], listen=[])
    )
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tls/r:1"]
    assert get(conf, "listen/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "transport/link/tls/root_ca_certificate") == "/x/ca.pem"
    # A client listens nowhere unless told to (the peer default is a loopback port).
    conf = zenoh_config(ZenohSettings(config_file=tls, mode="client", connect=["tls/r:1"]))
    assert get(conf, "listen/endpoints") == []
    client = tmp_path / "client.json5"
    client.write_text('{ mode: "client" }')
    assert get(zenoh_config(ZenohSettings(config_file=client)), "listen/endpoints") == []
    # No file: the settings, as before.
    conf = zenoh_config(ZenohSettings())
    assert get(conf, "mode") == "peer" and get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_zenoh_flags_fill_only_what_the_zenoh_config_file_leaves_unset(tmp_path) -> None:
    import argparse
    import json

    from runtime.cli import add_common_arguments, zenoh_settings
    from runtime.transport import zenoh_config

    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tls/router.clinic.local:7447"] } }')
    p = argparse.ArgumentParser()
    add_common_arguments(p)
    args = p.parse_args(
        ["--zenoh-config", str(f), "--mode", "peer", "--connect", "tcp/127.0.0.1:1",
         "--listen", "tcp/127.0.0.1:2"]
    )  # fmt: skip
    conf = zenoh_config(zenoh_settings(args))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/router.clinic.local:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:2"]  # unset: flag
