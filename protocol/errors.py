"""The project's error hierarchy.

Every error scout raises on purpose derives from :class:`ScoutError`, so a
caller can catch "anything scout rejected" in one place:

- :class:`ProtocolError`: a message or key that does not decode or validate.
- :class:`MapError`: a map file that is missing, broken or inconsistent.
- :class:`ConfigError`: an impossible parameter or scenario value.
"""

from __future__ import annotations


class ScoutError(Exception):
    """Base class of all errors scout raises deliberately."""


class ProtocolError(ScoutError):
    """A message (or key) that is malformed, of the wrong version, or invalid.

    ``field`` names the offending field (``""`` when the problem is the whole
    payload, for example bytes that are not msgpack).
    """

    def __init__(self, message: str, field: str = "") -> None:
        self.field = field
        self.reason = message  # without the field's name
        super().__init__(f"{field}: {message}" if field else message)


class MapError(ScoutError):
    """A map file or map description that cannot be loaded."""


class ConfigError(ScoutError):
    """A parameter or scenario value that is impossible; names the setting."""

    def __init__(self, message: str, setting: str = "") -> None:
        self.setting = setting
        super().__init__(f"{setting}: {message}" if setting else message)
