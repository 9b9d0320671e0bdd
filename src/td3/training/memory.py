"""How much memory a run may take on this machine, and the replay buffer's check against it.

Available memory is the kernel's MemAvailable, lowered to what the cgroup still allows where one
sets a limit (containers, batch schedulers): v2's memory.max - memory.current, or v1's
limit_in_bytes - usage_in_bytes. The buffer is checked before it is allocated, since a kernel that
overcommits would accept it and let the OOM killer end the run later.
"""

from __future__ import annotations

from pathlib import Path

from td3.errors import MemoryLimitError

# What a run holds besides its replay buffer: JAX, the networks, the envs (a 1M Ant-v5 run peaks at
# 0.97 GB RSS with a 0.45 GB buffer; see the README's speed table).
RESERVE_BYTES = 1 << 30
_CGROUP_V2 = (Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory.current"))
_CGROUP_V1 = (
    Path("/sys/fs/cgroup/memory/memory.limit_in_bytes"),
    Path("/sys/fs/cgroup/memory/memory.usage_in_bytes"),
)


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # "max" (no limit) and odd contents: None


def available_bytes(meminfo: Path = Path("/proc/meminfo")) -> int | None:
    """Bytes this process can still allocate: MemAvailable and the cgroup's headroom; None if unknown."""
    found: list[int] = []
    try:
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    for limit_file, usage_file in (_CGROUP_V2, _CGROUP_V1):
        limit, usage = _read_int(limit_file), _read_int(usage_file)
        if limit is not None and usage is not None and limit < 1 << 60:  # v1 writes "no limit" as ~2^63
            found.append(max(limit - usage, 0))
    return min(found) if found else None


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_buffer(buffer_size: int, row_bytes: int, available: int | None = None) -> None:
    """Refuse a replay buffer of ``buffer_size`` rows of ``row_bytes`` that would not fit in memory.

    ``available`` defaults to ``available_bytes()``; where that is unknown nothing is checked. A buffer
    larger than the run's steps is fine as long as it fits: rows never written are never touched, so
    they cost no memory (numpy's zeros are mapped lazily), but a run extended later may fill them.
    """
    available = available_bytes() if available is None else available
    if available is None:
        return
    need, room = buffer_size * row_bytes, available - RESERVE_BYTES
    if need <= room:
        return
    fits = max(room // row_bytes, 0)
    raise MemoryLimitError(
        f"buffer_size={buffer_size:,} needs {_gib(need)} of memory ({row_bytes} bytes a transition), "
        f"but this machine has {_gib(available)} available, {_gib(RESERVE_BYTES)} of it kept for the "
        f"rest of the run; the largest buffer_size that fits is {fits:,}: --set buffer_size={fits}"
    )
