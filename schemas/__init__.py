"""kinestream's shared library: every message, key expression and setting the services exchange.

Services import this package and never each other. Nothing here opens a socket except
`schemas.transport.open_session`, the one place that turns settings into a Zenoh session.
"""

from schemas.errors import BatchDecodeError, ConfigError, KinestreamError

__all__ = ["BatchDecodeError", "ConfigError", "KinestreamError"]
