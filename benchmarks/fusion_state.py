"""What fusion's state directory costs its loop each second (the edge's `Store.save`).

    python benchmarks/fusion_state.py [--beds 250] [--repeat 5]

N calibrated beds (one unit of two sensors each, calibrations restored into a `FusionEngine`)
in a fresh state directory on the filesystem of `--dir` (default: the system's temp dir).
Printed, best of `--repeat` seconds each (the machine is shared): the wall time of one
`Store.save` (what the loop waits for once a second: a calibration written once to its bed's
file, every bed's latest data time in one `last-data` file), against the same run's baseline,
every bed's file written every second (`state.save` per bed: how the store saved before).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from _local import ROOT

sys.path.insert(0, str(ROOT))

from schemas.config import parse_clinic_config
from services.fusion import state
from services.fusion.engine import FusionEngine
from services.fusion.settings import FusionSettings
from tests.fusion_support import ARM_MOUNTS, arm_calibration


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--beds", type=int, default=250)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--dir", help="where the state directory goes (default: the temp dir)")
    a = p.parse_args()
    beds = [
        {
            "id": f"bed-{b}",
            "patient": f"p-{b}",
            "sensors": [
                {"unit": f"u{b}", "sensor": i, "segment": seg, "mount_deg": list(m)}
                for i, (seg, m) in enumerate(ARM_MOUNTS)
            ],
        }
        for b in range(a.beds)
    ]
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        settings = FusionSettings(site="bench", state_dir=Path(d), instance="0")
        engine = FusionEngine(parse_clinic_config({"site": "bench", "beds": beds}), settings)
        now = time.time_ns()
        for b in range(a.beds):
            cal = arm_calibration(site="bench", bed=f"bed-{b}", unit=f"u{b}")
            assert engine.restore(cal, last_data_ns=now)
        store = state.Store(settings)
        store.save(engine)  # the calibrations' files: once per calibration

        def every_file() -> None:
            for bed_id, bed in engine.beds.items():
                state.save(
                    Path(d),
                    site="bench",
                    bed=bed_id,
                    calibration=bed.calibration,
                    last_data_ns=bed.last_data_ns,
                )

        def best_ms(fn) -> float:
            times = []
            for _ in range(a.repeat):
                for bed in engine.beds.values():
                    bed.last_data_ns += 10**9  # a second of data later
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
            return 1e3 * min(times)

        old, new = best_ms(every_file), best_ms(lambda: store.save(engine))
    print(f"{a.beds} calibrated beds, best of {a.repeat}:")
    print(f"  every bed's file each second (before): {old:8.2f} ms")
    print(f"  Store.save (one last-data file):       {new:8.2f} ms   ratio {new / old:.3f}")


if __name__ == "__main__":
    main()
