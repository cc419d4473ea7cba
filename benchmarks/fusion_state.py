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
from schemas.messages import Calibration, SensorCalibration
from services.fusion import state
from services.fusion.assignment import mount_quat
from services.fusion.engine import FusionEngine
from services.fusion.settings import FusionSettings

SEGMENTS = (("right_upper_arm", (0, 0, 90)), ("right_forearm", (180, 0, 90)))
EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def calibration(bed: str, unit: str) -> Calibration:
    sensors = [
        SensorCalibration(
            unit=unit,
            sensor=i,
            segment=seg,
            mount_nominal=tuple(mount_quat(m)),
            sensor_to_segment=(1.0, 0.0, 0.0, 0.0),
            correction_deg=3.0,
            acc_mean=(0.0, 9.8, 0.0),
            mag_mean=(0.0, 20.0, -40.0),
            basis=EYE,
            m_matrix=EYE,
            gyr_norm_max=0.01,
            acc_std_max=0.01,
        )
        for i, (seg, m) in enumerate(SEGMENTS)
    ]
    return Calibration(site="bench", bed=bed, t_ns=1, ok=True, sensors=sensors)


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
                for i, (seg, m) in enumerate(SEGMENTS)
            ],
        }
        for b in range(a.beds)
    ]
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        settings = FusionSettings(site="bench", state_dir=Path(d), instance="0")
        engine = FusionEngine(parse_clinic_config({"site": "bench", "beds": beds}), settings)
        now = time.time_ns()
        for b in range(a.beds):
            assert engine.restore(calibration(f"bed-{b}", f"u{b}"), last_data_ns=now)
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
