"""The allow-list of Modbus TCP clients (``modbus.allow``): networks, or bare addresses."""

from __future__ import annotations

import ipaddress
from collections.abc import Sequence

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def parse_allow(entries: Sequence[str]) -> list[Network]:
    """Allowed client networks (a bare address is a /32 or /128); raises ValueError."""
    return [ipaddress.ip_network(e.strip(), strict=False) for e in entries]


def peer_allowed(peer_host: str, allow: Sequence[Network]) -> bool:
    """Whether a peer may connect (an empty list allows everyone; IPv4-mapped IPv6 counts as
    its IPv4 address)."""
    if not allow:
        return True
    try:
        ip = ipaddress.ip_address(peer_host.split("%")[0])
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return any(ip in net for net in allow)
