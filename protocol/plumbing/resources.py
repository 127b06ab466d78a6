"""Resource readings of the calling process."""

from __future__ import annotations

__all__ = ["peak_rss_mib"]


def peak_rss_mib() -> float:
    """This process's own peak resident set size [MiB]: VmHWM of /proc/self/status.

    Not getrusage's ru_maxrss: Linux keeps the larger of it and the parent's at fork across exec,
    so every child of a launcher that holds 200 MiB would report at least 200 MiB.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
