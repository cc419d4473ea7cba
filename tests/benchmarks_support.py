"""The benchmark scripts as modules, for the tests that run their parts: benchmarks/ is no
package (its scripts import each other and benchmarks/_local.py by plain name), so its folder
goes on sys.path."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

from tests.conftest import ROOT


def benchmark(name: str) -> ModuleType:
    """benchmarks/<name>.py as a module (imported once)."""
    folder = str(ROOT / "benchmarks")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    return importlib.import_module(name)
