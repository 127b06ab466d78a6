"""Free loopback endpoints for the processes of a run."""

from __future__ import annotations

import random
import socket

__all__ = ["free_loopback_endpoint", "ephemeral_range"]


def ephemeral_range() -> tuple[int, int]:
    """The kernel's ephemeral port range (lo, hi): where binding port 0 draws from."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            lo, hi = (int(v) for v in f.read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


_HANDED_OUT: set[int] = set()


def free_loopback_endpoint(host: str = "127.0.0.1", *, tries: int = 200) -> str:
    """``tcp/host:port`` on a port that was free a moment ago and lies outside the ephemeral range.

    The endpoint is handed to a process that binds it later. A port from the ephemeral range (what
    binding port 0 gives) can meanwhile become the source port of any outgoing connection, which
    a 51-process run makes by the hundred (measured: 2 of 50 followers failed to listen), so the
    port is drawn at random below (or above) that range and checked by binding it once. A port is
    never handed out twice by one process: a launcher draws one per follower before any binds, and
    51 independent draws from ~27,000 ports collide in a few percent of runs (measured: once in a
    bench's N = 50 run, "Address already in use").
    """
    lo, hi = ephemeral_range()
    ports = [p for r0, r1 in ((10000, lo - 1), (hi + 1, 65535)) if r1 - r0 >= 1000 for p in range(r0, r1 + 1)]
    rng = random.SystemRandom()
    for _ in range(tries if ports else 0):
        port = rng.choice(ports)  # uniform over every port outside the ephemeral range
        if port in _HANDED_OUT:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return f"tcp/{host}:{port}"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # no room outside: the kernel's pick
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"
