"""Which senders and units ingest accepts (`allow_sources`, `allow_units`); pure."""

from __future__ import annotations

from collections.abc import Iterable
from ipaddress import IPv4Network, IPv6Network, ip_address

from schemas.config import ClinicConfig
from schemas.errors import ConfigError

_CACHE_MAX = 65_536  # addresses remembered (the network chooses them: bounded)


class SourceFilter:
    """Whether a sender's address lies in one of `networks` (cached per address)."""

    def __init__(self, networks: Iterable[IPv4Network | IPv6Network]) -> None:
        self.networks = tuple(networks)
        self._cache: dict[str, bool] = {}

    def allowed(self, host: str) -> bool:
        ok = self._cache.get(host)
        if ok is None:
            try:
                addr = ip_address(host)
            except ValueError:
                ok = False
            else:
                ok = any(addr in net for net in self.networks)
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            self._cache[host] = ok
        return ok


def allowed_units(
    allow: str | list[str] | None, *, clinic: ClinicConfig | None
) -> frozenset[str] | None:
    """The unit allowlist of the `allow_units` setting: None (any unit), "assigned" (the units
    of the clinic file's beds) or a list."""
    if allow is None:
        return None
    if allow == "assigned":
        if clinic is None:
            raise ConfigError('allow_units = "assigned" needs the clinic file (--config)')
        return frozenset(s.unit for bed in clinic.beds for s in bed.sensors)
    return frozenset(allow)
