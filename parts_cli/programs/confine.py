"""What the checking child takes from itself before it imports programs it does not trust.

`confine()` runs in `python -m parts_cli.programs.check` before the programs' bytes are
imported. On Linux it sets, for the child and whatever it starts:

- an empty network namespace of its own: no socket reaches anything, loopback included, so a
  program cannot talk to a robot server, a policy server or the internet while it is checked;
- a PID namespace of its own, with a /proc of its own: no other process of the machine can be
  seen, signalled or traced, and none of their /proc entries (`/proc/PID/root` into the
  parent's file system, `/proc/PID/ns/net` into its network) is there to open; whatever the
  program starts dies with the check (its first process is the namespace's init);
- a mount namespace of its own in which every mount is read-only: the program can read the
  user's files but not create, change or delete one (the host's mounts are untouched);
- no capabilities and no way to gain any (`PR_SET_NO_NEW_PRIVS`): it cannot remount, mount,
  unmount or enter another namespace, even as root;
- no file written past `MAX_FILE_BYTES` (`RLIMIT_FSIZE`, where a file system is writable
  after all), private data of at most `DATA_FRACTION` of the machine's memory (`RLIMIT_DATA`:
  a runaway allocation fails in the child instead of swapping the machine; unlike an
  address-space limit it leaves the large reservations of CUDA or a JIT alone), no core dumps.

The namespaces come from `unshare`: directly for a privileged user (root in a container),
inside a new user namespace for an unprivileged one, which the kernel grants only to a process
of one thread. The PID namespace takes a fork: the process that called `confine()` stays
outside only to wait for its child and exit with its status. The limits are soft and hard at
once. Where the kernel refuses a namespace (some containers' seccomp profiles), the child goes
on with what it got and says what it lacks on stderr. Reading stays possible, so this is a
second wall, not a sandbox: nothing of a program runs in the main process before the check
passes.

Programs read the backend's signals; one that reaches the network itself during its smoke test
(a VLM it queries directly, say) fails its check. Such evidence belongs in the backend's or
robot server's signal catalogue, where the verifier reads it with its capture time.
"""

from __future__ import annotations

import ctypes
import os
import sys

MAX_FILE_BYTES = 64 * 2**20
DATA_FRACTION = 0.75  # of physical memory
CLONE_NEWNS = 0x00020000
CLONE_NEWUSER = 0x10000000
CLONE_NEWPID = 0x20000000
CLONE_NEWNET = 0x40000000
MS_NOSUID, MS_NODEV, MS_NOEXEC, MS_REC, MS_PRIVATE = 0x2, 0x4, 0x8, 0x4000, 0x40000
PR_CAPBSET_DROP, PR_SET_NO_NEW_PRIVS = 24, 38
CAPABILITY_VERSION_3 = 0x20080522
SYS_MOUNT_SETATTR = 442  # on x86_64 and on the generic syscall table (aarch64, riscv64)
MOUNT_SETATTR_MACHINES = ("x86_64", "aarch64", "arm64", "riscv64")
AT_FDCWD, AT_RECURSIVE, MOUNT_ATTR_RDONLY = -100, 0x8000, 0x1


def confine() -> list[str]:
    """Apply the limits, the namespaces and the read-only file system to this process; what
    it lacks after all, each said so as to follow "checked with". Call it while the process
    has one thread."""
    if not sys.platform.startswith("linux"):
        return ["no limits, no network namespace and a writable file system (not Linux)"]
    missing = _limits()
    namespaces = _unshare()
    if namespaces & CLONE_NEWPID:
        _wait_outside()  # from here on this is the new namespace's first process
    if not namespaces & CLONE_NEWNET:
        missing.append("no network namespace (the kernel refused one)")
    private = bool(namespaces & CLONE_NEWNS) and _private_mounts()
    own_proc = private and bool(namespaces & CLONE_NEWPID) and _mount_own_proc()
    if not (private and _read_only_mounts()):
        missing.append("a writable file system (no mount namespace, or no read-only remount)")
    if not own_proc:
        missing.append("the machine's other processes in view (no PID namespace of its own)")
    if not _drop_capabilities():
        missing.append("its capabilities (the kernel refused to drop them)")
    return missing


def _limits() -> list[str]:
    import resource

    missing = []
    for name, value in (
        ("RLIMIT_CORE", 0),
        ("RLIMIT_FSIZE", MAX_FILE_BYTES),
        ("RLIMIT_DATA", _data_limit()),
    ):
        which = getattr(resource, name)
        _, hard = resource.getrlimit(which)
        if hard != resource.RLIM_INFINITY:
            value = min(value, hard)
        try:
            resource.setrlimit(which, (value, value))
        except (ValueError, OSError):
            missing.append(f"no {name} limit")
    return missing


def _data_limit() -> int:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") * DATA_FRACTION)
    except (ValueError, OSError):
        return 2**62  # unknown: no practical limit


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _unshare() -> int:
    """Leave for new mount and network namespaces, the most of them the kernel grants; the
    flags obtained (0: none)."""
    libc = _libc()
    if libc is None:
        return 0
    uid, gid = os.getuid(), os.getgid()  # read before: unmapped, they read as "nobody" after
    wanted = (
        CLONE_NEWNS | CLONE_NEWNET | CLONE_NEWPID,
        CLONE_NEWNS | CLONE_NEWNET,
        CLONE_NEWNET,
    )
    for flags in wanted:  # privileged (CAP_SYS_ADMIN)
        if libc.unshare(flags) == 0:
            return flags
    # Unprivileged: a user namespace of one's own gives the right to make the others. The
    # kernel allows that only to a process of one thread.
    for flags in wanted:
        if libc.unshare(CLONE_NEWUSER | flags) == 0:
            _map_self(uid, gid)
            return flags
    return 0


def _wait_outside() -> None:
    """Fork into the new PID namespace (its first process); the parent, still outside, only
    waits for that child and exits with its status, so the caller sees one process end."""
    child = os.fork()
    if child == 0:
        return
    while True:
        try:
            _, status = os.waitpid(child, 0)
            break
        except InterruptedError:
            continue
    code = os.waitstatus_to_exitcode(status)
    os._exit(code if code >= 0 else 128 - code)  # killed by signal N: 128 + N, as a shell says


class _CapHeader(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _CapData(ctypes.Structure):
    _fields_ = [
        ("effective", ctypes.c_uint32),
        ("permitted", ctypes.c_uint32),
        ("inheritable", ctypes.c_uint32),
    ]


def _drop_capabilities() -> bool:
    """No capabilities from here on, for this process and what it starts (the bounding set
    emptied, nothing regained through a set-user-ID program): whether the kernel agreed."""
    libc = _libc()
    if libc is None or libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        return False
    for capability in range(64):  # past the kernel's last one: EINVAL, nothing to drop
        libc.prctl(PR_CAPBSET_DROP, capability, 0, 0, 0)
    none = (_CapData * 2)()
    return bool(libc.capset(ctypes.byref(_CapHeader(CAPABILITY_VERSION_3, 0)), none) == 0)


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


class _MountAttr(ctypes.Structure):
    _fields_ = [
        ("attr_set", ctypes.c_uint64),
        ("attr_clr", ctypes.c_uint64),
        ("propagation", ctypes.c_uint64),
        ("userns_fd", ctypes.c_uint64),
    ]


def _private_mounts() -> bool:
    """In this process's own mount namespace: stop sharing mount events with the parent's."""
    libc = _libc()
    flags = ctypes.c_ulong(MS_REC | MS_PRIVATE)
    return libc is not None and libc.mount(None, b"/", None, flags, None) == 0


def _mount_own_proc() -> bool:
    """A /proc of this PID namespace over the machine's: only this namespace's processes."""
    libc = _libc()
    flags = ctypes.c_ulong(MS_NOSUID | MS_NODEV | MS_NOEXEC)
    return libc is not None and libc.mount(b"proc", b"/proc", b"proc", flags, None) == 0


def _read_only_mounts() -> bool:
    """Make every mount read-only at once (mount_setattr, Linux 5.12+). Device files, pipes
    and sockets already open keep working; nothing can be created, changed or removed."""
    import platform

    libc = _libc()
    if libc is None or platform.machine() not in MOUNT_SETATTR_MACHINES:
        return False  # elsewhere the syscall has another number
    libc.syscall.restype = ctypes.c_long
    attr = _MountAttr(attr_set=MOUNT_ATTR_RDONLY)
    done = libc.syscall(
        ctypes.c_long(SYS_MOUNT_SETATTR),
        ctypes.c_int(AT_FDCWD),
        b"/",
        ctypes.c_uint(AT_RECURSIVE),
        ctypes.byref(attr),
        ctypes.c_size_t(ctypes.sizeof(attr)),
    )
    return bool(done == 0)
