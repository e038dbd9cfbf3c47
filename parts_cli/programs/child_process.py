"""Running an untrusted child (a coding agent, the checking child) under a hard deadline.

Its stdout and stderr go to unlinked temporary files, not pipes: a process it leaves
behind (even one that left its process group with `setsid`) cannot keep the parent
waiting for an end of file, and its output costs disk, not memory; only the last
`TAIL_BYTES` of each stream are read back, decoded leniently (any bytes are fine).

Every wait has a deadline, so `run_with_timeout` returns within `timeout_s` plus a few
seconds. Two marks tell whether anything outlived the kill of the child's process group: a
sentinel pipe whose write end the child and its descendants inherit, and a random tag in the
environment they inherit (`CHILD_TAG_ENV`), which a descendant that closed its inherited
descriptors (Python's `subprocess` does by default) still carries. On Linux those processes
are found through /proc and killed too; one that both closed its descriptors and cleared its
environment is not seen.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import select
import signal
import subprocess
import tempfile
import time
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

TAIL_BYTES = 64 * 1024  # kept of each of stdout and stderr
CHILD_TAG_ENV = "PARTS_CHILD_TAG"  # set to a fresh random value for each child
KILLED_EXIT_GRACE_S = 5.0  # for a SIGKILLed child to be reaped
STRAGGLER_GRACE_S = 1.0  # for a killed group to close its descriptors


@dataclass
class Finished:
    """How a child process ended."""

    returncode: int | None  # None: killed at the timeout
    stdout: str  # the last TAIL_BYTES of it, undecodable bytes replaced
    stderr: str
    escaped: bool = False  # something it started outlived the kill of its process group
    escaped_killed: tuple[int, ...] = ()  # the pids of those found and killed


def run_with_timeout(
    argv: list[str],
    cwd: Path,
    timeout_s: float,
    *,
    env: Mapping[str, str],
    pass_fds: Collection[int] = (),
) -> Finished:
    """Run `argv` in its own process group; at the timeout kill the whole group, and after
    a normal exit whatever the child left running, in its group or escaped from it."""
    sentinel, sentinel_write = os.pipe()
    tag = f"{CHILD_TAG_ENV}={secrets.token_hex(16)}"
    try:
        with tempfile.TemporaryFile() as stdout, tempfile.TemporaryFile() as stderr:
            try:
                process = subprocess.Popen(
                    argv,
                    cwd=cwd,
                    env={**env, CHILD_TAG_ENV: tag.partition("=")[2]},
                    stdin=subprocess.DEVNULL,
                    stdout=stdout,
                    stderr=stderr,
                    start_new_session=True,
                    pass_fds=(*pass_fds, sentinel_write),
                )
            finally:
                os.close(sentinel_write)  # only the child's family holds it now
            returncode = _wait(process, timeout_s)
            _kill_group(process.pid)
            escaped = not _closed_by_all(sentinel, STRAGGLER_GRACE_S)
            killed = set(_kill_holders(sentinel) if escaped else ())
            tagged = _kill_tagged(tag.encode())  # those that closed the sentinel, not the tag
            escaped = escaped or bool(tagged)
            found = tuple(sorted(killed | set(tagged)))
            return Finished(returncode, _tail(stdout), _tail(stderr), escaped, found)
    finally:
        os.close(sentinel)


def _wait(process: subprocess.Popen[bytes], timeout_s: float) -> int | None:
    """The exit status, or None when it had to be killed at the timeout."""
    try:
        return process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _kill_group(process.pid)
        with contextlib.suppress(subprocess.TimeoutExpired):  # stuck in the kernel: give up
            process.wait(timeout=KILLED_EXIT_GRACE_S)
        return None


def _kill_group(group: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):  # none left: nothing to do
        os.killpg(group, signal.SIGKILL)


def _closed_by_all(sentinel: int, grace_s: float) -> bool:
    """Whether every holder of the sentinel's write end closed it (died) within `grace_s`."""
    deadline = time.monotonic() + grace_s
    while True:
        remaining = max(deadline - time.monotonic(), 0.0)
        readable, _, _ = select.select([sentinel], [], [], remaining)
        if not readable:
            return False
        if os.read(sentinel, 4096) == b"":  # end of file: no writer left
            return True
        if remaining == 0.0:  # someone keeps writing into it
            return False


def _kill_holders(sentinel: int) -> tuple[int, ...]:
    """SIGKILL every other process holding the sentinel pipe (Linux /proc); their pids."""
    try:
        target = os.readlink(f"/proc/self/fd/{sentinel}")  # "pipe:[inode]", both ends alike
        pids = [int(entry) for entry in os.listdir("/proc") if entry.isdigit()]
    except OSError:
        return ()
    killed = []
    for pid in pids:
        if pid != os.getpid() and _holds(pid, target):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
    return tuple(killed)


def _kill_tagged(tag: bytes) -> tuple[int, ...]:
    """SIGKILL every process whose environment carries `tag` (`NAME=value`); their pids."""
    try:
        pids = [int(entry) for entry in os.listdir("/proc") if entry.isdigit()]
    except OSError:
        return ()
    killed = []
    for pid in pids:
        if pid == os.getpid():
            continue
        try:
            with open(f"/proc/{pid}/environ", "rb") as handle:
                tagged = tag in handle.read().split(b"\0")
        except OSError:  # gone, or not ours to read
            continue
        if tagged:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
    return tuple(killed)


def _holds(pid: int, target: str) -> bool:
    folder = f"/proc/{pid}/fd"
    with contextlib.suppress(OSError):  # gone, or not ours to look at
        for fd in os.listdir(folder):
            with contextlib.suppress(OSError):
                if os.readlink(f"{folder}/{fd}") == target:
                    return True
    return False


def _tail(stream: IO[bytes]) -> str:
    """The last TAIL_BYTES of `stream` (from a line start), as printable text."""
    size = stream.seek(0, os.SEEK_END)
    stream.seek(max(size - TAIL_BYTES, 0))
    raw = stream.read(TAIL_BYTES)
    if size > TAIL_BYTES:
        raw = raw.partition(b"\n")[2] or raw  # drop the cut first line
    text = raw.decode("utf-8", errors="replace")
    return "".join(c if c.isprintable() or c in "\n\t" else "\ufffd" for c in text)
