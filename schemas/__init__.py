"""kinestream's contracts: every message, key expression, batch layout and joint the services
exchange, and the clinic file. Pure: nothing here opens a socket or a file for writing.

Services import this package, `runtime` (Zenoh sessions, flags, settings) and `recording` (the
session-file format and reader), and never each other.
"""

from schemas.errors import BatchDecodeError, ConfigError, KinestreamError

__all__ = ["BatchDecodeError", "ConfigError", "KinestreamError"]
