"""Which senders and units ingest accepts (`allow_sources`, `allow_units`); pure."""

from __future__ import annotations

from collections.abc import Iterable
from ipaddress import IPv4Network, IPv6Network, ip_address

from schemas.config import ClinicConfig
from schemas.errors import ConfigError
from schemas.keys import RouteCache


class SourceFilter:
    """Whether a sender's address lies in one of `networks` (cached per address)."""

    def __init__(self, networks: Iterable[IPv4Network | IPv6Network]) -> None:
        self.networks = tuple(networks)
        self._cache: RouteCache[str, bool] = RouteCache(self._allowed)  # the network names hosts

    def allowed(self, host: str) -> bool:
        return self._cache.get(host)

    def _allowed(self, host: str) -> bool:
        try:
            addr = ip_address(host)
        except ValueError:
            return False
        return any(addr in net for net in self.networks)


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
        return frozenset(unit for unit, _ in clinic.sensor_map())
    return frozenset(allow)
