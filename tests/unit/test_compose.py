"""compose.yaml describes a real deployment: every service command is a real subcommand, and
it is secure by default (mutual TLS and the ACL on the router, one role's certificate per
service, nothing published beyond this host unless configured)."""

from __future__ import annotations

import argparse
import importlib
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from schemas.config import load_clinic_config
from services.cli import COMMANDS
from tests.conftest import ROOT


def _compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def test_compose_parses_and_uses_the_official_zenoh_image() -> None:
    services = _compose()["services"]
    assert services["zenoh"]["image"].startswith("eclipse/zenoh:")
    assert {"ingest", "kinematics", "recorder"} <= set(services)
    assert any(name.startswith("fusion") for name in services)


def test_every_service_command_is_a_real_kinestream_subcommand() -> None:
    checked = 0
    for name, svc in _compose()["services"].items():
        if name == "zenoh":
            continue
        assert svc["build"] == "."
        command = svc["command"]
        assert command[0] in COMMANDS, f"{name}: {command[0]} is not a kinestream subcommand"
        module = importlib.import_module(COMMANDS[command[0]][0])
        parser = argparse.ArgumentParser(prog=command[0], exit_on_error=False)
        module.add_arguments(parser)
        parser.parse_args(command[1:])  # raises on an unknown flag
        checked += 1
    assert checked >= 5


def test_compose_environment_points_services_at_the_router() -> None:
    compose = _compose()
    env = compose["x-kinestream"]["environment"]
    assert env["KINESTREAM_ZENOH_MODE"] == "client"
    assert env["KINESTREAM_ZENOH_CONNECT"].endswith(":7447")
    for name, svc in _kinestream_services().items():
        assert _env(svc)["KINESTREAM_ZENOH_CONNECT"].startswith("tls/"), name


def test_example_clinic_file_is_valid() -> None:
    cfg = load_clinic_config(ROOT / "docs" / "clinic.example.toml")
    assert cfg.site == "clinic-a"
    assert [s.segment for s in cfg.beds[0].sensors] == ["right_upper_arm", "right_forearm"]


def test_dockerfile_installs_the_package_with_the_cli_entry_point() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "pip install" in text
    assert 'ENTRYPOINT ["kinestream"]' in text


ROLES = {"ingest", "fusion", "kinematics", "recorder"}  # the role is the command's name
TLS = "/etc/kinestream/tls/"


def _kinestream_services() -> dict:
    return {n: s for n, s in _compose()["services"].items() if n != "zenoh"}


def _env(svc: dict) -> dict:
    return {**_compose()["x-kinestream"]["environment"], **svc.get("environment", {})}


def _mounts(svc: dict) -> dict[str, str]:
    """container path -> host path of a service's bind mounts (short syntax)."""
    out = {}
    for v in svc.get("volumes", _compose()["x-kinestream"]["volumes"]):
        host, container, *_ = v.split(":")
        out[container] = host
    return out


def _secrets(svc: dict) -> dict[str, str]:
    """container path -> host file of a service's secrets."""
    files = {k: v["file"] for k, v in _compose()["secrets"].items()}
    return {s["target"]: files[s["source"]] for s in svc.get("secrets", [])}


def _zenoh_file(host_path: str):
    import zenoh

    conf = zenoh.Config.from_file(str(ROOT / host_path))
    return lambda path: json.loads(conf.get_json(path))


def test_the_router_speaks_mutual_tls_only_and_applies_the_acl() -> None:
    router = _compose()["services"]["zenoh"]
    assert router["command"] == ["--config", "/etc/kinestream/router.json5"]
    host_file = _mounts(router)["/etc/kinestream/router.json5"]
    assert host_file == "./docs/zenoh/router-acl.example.json5"
    get = _zenoh_file(host_file)
    assert get("mode") == "router"
    assert get("transport/link/protocols") == ["tls"]
    assert all(e.startswith("tls/") for e in get("listen/endpoints"))
    tls = get("transport/link/tls")
    assert tls["enable_mtls"] is True
    assert {
        tls["listen_certificate"],
        tls["listen_private_key"],
        tls["root_ca_certificate"],
    } == set(_secrets(router))
    acl = get("access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert get("scouting/multicast/enabled") is False


def test_nothing_is_published_beyond_this_host_unless_configured() -> None:
    services = _compose()["services"]
    router = services["zenoh"]
    assert "network_mode" not in router  # on the compose network, not the host's
    (port,) = router["ports"]
    m = re.fullmatch(r"\$\{KINESTREAM_ROUTER_PUBLISH:-([0-9.]+)\}:7447:7447", port)
    assert m and m[1] == "127.0.0.1", port
    # Only ingest is on the host network (the sensor units' UDP broadcast); nothing else is
    # published, nor on the host network.
    assert [n for n, s in services.items() if s.get("network_mode") == "host"] == ["ingest"]
    assert [n for n, s in services.items() if s.get("ports")] == ["zenoh"]


def test_every_service_shows_its_own_roles_certificate() -> None:
    client = "./docs/zenoh/client.example.json5"
    get = _zenoh_file(client)
    tls = get("transport/link/tls")
    assert tls["enable_mtls"] is True and get("transport/link/protocols") == ["tls"]
    wanted = {tls["root_ca_certificate"], tls["connect_certificate"], tls["connect_private_key"]}
    assert wanted == {TLS + "ca.pem", TLS + "client.pem", TLS + "client-key.pem"}
    roles_seen = set()
    for name, svc in _kinestream_services().items():
        role = svc["command"][0]
        assert role in ROLES, name
        env = _env(svc)
        assert _mounts(svc)[env["KINESTREAM_ZENOH_CONFIG_FILE"]] == client, name
        secrets = _secrets(svc)
        assert set(secrets) == wanted, name
        assert secrets[TLS + "ca.pem"] == "./secrets/ca.pem"
        assert secrets[TLS + "client.pem"] == f"./secrets/{role}/client.pem", name
        assert secrets[TLS + "client-key.pem"] == f"./secrets/{role}/client-key.pem", name
        roles_seen.add(role)
    assert roles_seen == ROLES
    # Every role is a subject of the router's ACL, by its certificate's common name.
    site = load_clinic_config(ROOT / "docs" / "clinic.example.toml").site
    acl = _zenoh_file("./docs/zenoh/router-acl.example.json5")("access_control")
    names = {n for s in acl["subjects"] for n in s.get("cert_common_names") or []}
    assert {f"{site}-{r}" for r in ROLES} <= names


def test_make_certs_writes_every_file_compose_mounts(tmp_path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make certificates")
    site = load_clinic_config(ROOT / "docs" / "clinic.example.toml").site
    out = tmp_path / "secrets"
    done = subprocess.run(
        ["sh", str(ROOT / "docs" / "zenoh" / "make-certs.sh"), str(out), site, "zenoh",
         "localhost"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    for name, spec in _compose()["secrets"].items():
        rel = Path(spec["file"]).relative_to("secrets")
        assert (out / rel).is_file(), name
    role = subprocess.run(
        ["openssl", "x509", "-noout", "-subject", "-in", str(out / "ingest" / "client.pem")],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    assert f"CN = {site}-ingest" in role
    san = subprocess.run(
        ["openssl", "x509", "-noout", "-ext", "subjectAltName", "-in", str(out / "router.pem")],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    assert "DNS:zenoh" in san and "DNS:localhost" in san
    assert (out / "ingest" / "client-key.pem").stat().st_mode & 0o077 == 0  # private


def test_the_image_runs_as_the_uid_the_keys_are_given_to() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "--uid 10001" in text and "USER kinestream" in text
    assert "chown 10001" in (ROOT / "compose.yaml").read_text()
