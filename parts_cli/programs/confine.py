"""What the checking child takes from itself before it imports programs it does not trust.

`confine()` is the first thing `python -m parts_cli.programs.check` does, before the
programs' bytes are imported. On Linux it sets, for the child and whatever it starts:

- no core dumps (`RLIMIT_CORE` 0);
- no file written past `MAX_FILE_BYTES` (`RLIMIT_FSIZE`: the write fails, the disk stays free);
- at most `MAX_ADDRESS_BYTES` of address space (`RLIMIT_AS`: a runaway allocation fails in the
  child instead of swapping the machine);
- an empty network namespace of its own (`unshare(CLONE_NEWNET)`, inside a new user namespace
  where the user is unprivileged): no socket reaches anything, loopback included, so a program
  cannot talk to a robot server, a policy server or the internet while it is being checked.

The limits are soft and hard at once, so an unprivileged program cannot raise them again.
Where the kernel refuses the namespace (some containers), the child goes on with the limits
alone and says so on stderr. This is a second wall, not a sandbox: the files the user can
read and write stay readable and writable, which is why nothing of a program runs in the
main process before the check passes.
"""

from __future__ import annotations

import ctypes
import os
import sys

MAX_FILE_BYTES = 64 * 2**20
MAX_ADDRESS_BYTES = 16 * 2**30  # torch and MuJoCo reserve a few GiB of address space at import
CLONE_NEWUSER = 0x10000000
CLONE_NEWNET = 0x40000000


def confine() -> list[str]:
    """Apply the limits and the network namespace to this process; what could not be done."""
    if not sys.platform.startswith("linux"):
        return ["not Linux: no limits and no network namespace"]
    missing = _limits()
    if not _own_network():
        missing.append("no network namespace (the kernel refused one)")
    return missing


def _limits() -> list[str]:
    import resource

    missing = []
    for name, value in (
        ("RLIMIT_CORE", 0),
        ("RLIMIT_FSIZE", MAX_FILE_BYTES),
        ("RLIMIT_AS", MAX_ADDRESS_BYTES),
    ):
        which = getattr(resource, name)
        _, hard = resource.getrlimit(which)
        if hard != resource.RLIM_INFINITY:
            value = min(value, hard)
        try:
            resource.setrlimit(which, (value, value))
        except (ValueError, OSError):
            missing.append(name)
    return missing


def _own_network() -> bool:
    """Move this process into a new, empty network namespace."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return False
    if libc.unshare(CLONE_NEWNET) == 0:  # privileged (root in a container, CAP_SYS_ADMIN)
        return True
    uid, gid = os.getuid(), os.getgid()  # read before: unmapped, they read as "nobody" after
    # Unprivileged: a user namespace of one's own gives the right to make the network one. The
    # kernel allows that only to a process of one thread, which the child is at this point.
    if libc.unshare(CLONE_NEWUSER | CLONE_NEWNET) == 0:
        _map_self(uid, gid)
        return True
    return False


def _map_self(uid: int, gid: int) -> None:
    """Map this user to itself inside the new user namespace (files keep their owner)."""
    try:
        with open("/proc/self/setgroups", "w") as handle:
            handle.write("deny")
        with open("/proc/self/uid_map", "w") as handle:
            handle.write(f"{uid} {uid} 1")
        with open("/proc/self/gid_map", "w") as handle:
            handle.write(f"{gid} {gid} 1")
    except OSError:  # unmapped ids only change what `id` shows inside
        pass
