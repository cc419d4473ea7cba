"""compose.yaml describes a real deployment: every service command is a real subcommand."""

from __future__ import annotations

import argparse
import importlib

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


def test_example_clinic_file_is_valid() -> None:
    cfg = load_clinic_config(ROOT / "docs" / "clinic.example.toml")
    assert cfg.site == "clinic-a"
    assert [s.segment for s in cfg.beds[0].sensors] == ["right_upper_arm", "right_forearm"]


def test_dockerfile_installs_the_package_with_the_cli_entry_point() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "pip install" in text
    assert 'ENTRYPOINT ["kinestream"]' in text
