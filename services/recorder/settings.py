"""Recorder settings: env prefix KINESTREAM_RECORDER_, clinic-file section [recorder]."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, ClassVar, Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import SINK_NICE, EnvList, Nice, ShardedSettings


class RecorderSettings(ShardedSettings):
    model_config = SettingsConfigDict(
        env_prefix="KINESTREAM_RECORDER_", extra="forbid", frozen=True
    )
    section: ClassVar[str] = "recorder"

    # Files go to <data_dir>/<site>/<bed>/<session-id>.mcap.
    data_dir: Path = Path("data")
    # A sink: it yields the CPU to the live path and catches up from its queue
    # (runtime.service.yield_cpu; 0 to compete as an equal).
    cpu_nice: Nice = SINK_NICE
    # Record only these beds (empty: every bed of the site), of this worker's share
    # (`workers`/`worker`: the beds partitioned by a stable hash, as fusion's).
    beds: EnvList = []
    # A session ends after this long without any data of its bed (s).
    idle_timeout_s: Annotated[float, Field(gt=0)] = 10.0
    # After a stop command, wait this long for kinematics' session summary (s).
    summary_grace_s: Annotated[float, Field(ge=0, le=30)] = 2.0
    # Close the open chunk at least this often (s): the most a kill -9 can lose. Each stream's
    # samples of a chunk are written as one message just before it closes.
    chunk_period_s: Annotated[float, Field(gt=0, le=1.0)] = 0.5
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    # zstd's level for the chunks: 1 costs ~0.6x the CPU of mcap's default 3 for files ~1 %
    # larger at the recorder's mix (docs/benchmarks.md); up to 22 for the smallest files.
    zstd_level: Annotated[int, Field(ge=1, le=22)] = 1
    # Recover torn files (a recorder killed mid-session) in the beds' directories once they
    # have not changed for this long and no recorder holds them (s; 0: never).
    recover_after_s: Annotated[float, Field(ge=0)] = 10.0
    recover_every_s: Annotated[float, Field(gt=0)] = 30.0
    # After a write error (disk full, too many open files) a bed's messages wait in memory, at
    # most this much over all beds (MB; more are lost, counted), while a new part file of its
    # session is tried this often (s).
    retry_buffer_mb: Annotated[float, Field(ge=0)] = 256.0
    retry_every_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    # fsync at every chunk: survives a power cut, not only a process crash.
    fsync: bool = False
    # Write the Foxglove/rerun viewer channels (FrameTransform, JointState, Imu).
    viewer_channels: bool = True
    # Messages waiting to be written at most (more are lost, counted: a problem in status),
    # and the backlog above which the viewer channels are not derived (counted as shed).
    max_queue: Annotated[int, Field(ge=100)] = 50_000
    # Bed sessions open at once at most (each holds a file); more are refused, counted.
    max_sessions: Annotated[int, Field(ge=1, le=100_000)] = 512
    shed_viewer_above: Annotated[int, Field(ge=1)] = 500
    # At most this many samples a second per viewer channel (0: every sample): derived data,
    # so it is what gives way first under load; the lossless channels keep every sample.
    viewer_rate_hz: Annotated[float, Field(ge=0, le=1000)] = 30.0
    # Derive the viewer channels this often (s; a chunk holds them then): deriving costs
    # mostly per call, and a crash loses at most this much of the (derived) viewer data.
    viewer_period_s: Annotated[float, Field(ge=0, le=10)] = 2.0
    # Keep one raw sample in N on the Imu/MagneticField viewer channels (the lossless
    # channels always keep every sample).
    imu_viewer_decimation: Annotated[int, Field(ge=1, le=1000)] = 1
