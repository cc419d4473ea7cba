"""One root exception for the project, with specific subclasses (as foxglove/mcap does)."""


class KinestreamError(Exception):
    """Root of every error kinestream raises on purpose."""


class ConfigError(KinestreamError):
    """The clinic configuration or a setting is invalid; the message names the field."""


class BatchDecodeError(KinestreamError):
    """A payload is not a valid kinestream batch (bad magic, kind, version or length)."""


class MessageDecodeError(KinestreamError):
    """A JSON control message does not match its schema."""
