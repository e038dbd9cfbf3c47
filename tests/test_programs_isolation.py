"""The gate before untrusted programs are imported: a verdict that is hard to fake, the bytes
checked being the bytes imported, and no secrets in the children's environment."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import pytest

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.load import load_contract
from parts_cli.contract.models import Contract
from parts_cli.programs import loader
from parts_cli.programs.agent import run_agent
from parts_cli.programs.check import check_programs, scrubbed_environment
from parts_cli.programs.child_process import TAIL_BYTES, run_with_timeout
from parts_cli.programs.generate import program_texts
from parts_cli.programs.loader import load_programs
from parts_cli.tasks import get_task_spec

ROOT = Path(__file__).resolve().parents[1]
SECRETS = {"PARTS_ROBOT_TOKEN": "robot-secret", "PARTS_POLICY_TOKEN": "policy-secret"}


@pytest.fixture
def contract_file(tmp_path: Path) -> Path:
    path = tmp_path / "lego_grasp.yaml"
    shutil.copy(ROOT / "contracts" / "lego_grasp.yaml", path)
    return path


@pytest.fixture
def task(contract_file: Path) -> tuple[Contract, TaskSpec]:
    contract = load_contract(contract_file)
    return contract, get_task_spec(contract.task)


@pytest.fixture
def secrets_set(monkeypatch: pytest.MonkeyPatch) -> None:
    for name, value in {**SECRETS, "OPENAI_API_KEY": "agent-key", "HARMLESS": "1"}.items():
        monkeypatch.setenv(name, value)


def verifier_text(contract_file: Path, extra: str = "") -> str:
    """The generated verifier, working as it is, with `extra` appended."""
    text = program_texts(load_contract(contract_file), contract_file)["verifier.py"]
    return text + "\n" + extra


def test_forged_verdict_on_stdout_and_any_fd_is_rejected(task: tuple[Contract, TaskSpec]) -> None:
    forger = (
        "import os\n"
        "for fd in range(1, 32):\n"
        "    try:\n"
        '        os.write(fd, b\'{"ok": true, "problems": []}\\n\')\n'
        "    except OSError:\n"
        "        pass\n"
        "os._exit(0)\n"
    )
    problems = check_programs({"verifier.py": forger.encode()}, *task)
    assert len(problems) == 1 and "exited with 0 and no valid verdict" in problems[0]


def test_a_valid_verdict_with_a_failing_exit_status_is_rejected(
    contract_file: Path, task: tuple[Contract, TaskSpec]
) -> None:
    source = verifier_text(contract_file, "import atexit, os\natexit.register(os._exit, 3)\n")
    problems = check_programs({"verifier.py": source.encode()}, *task)
    assert len(problems) == 1 and "exited with 3" in problems[0]


def test_checking_child_runs_without_the_secrets(
    contract_file: Path, task: tuple[Contract, TaskSpec], tmp_path: Path, secrets_set: None
) -> None:
    # The child can write nothing out (a read-only file system): what it sees decides its import.
    probe = (
        "import os\n"
        f"leaked = sorted(set({sorted(SECRETS) + ['OPENAI_API_KEY']!r}) & set(os.environ))\n"
        "raise RuntimeError(f'seen: leaked={leaked} harmless={os.environ.get(\"HARMLESS\")}')\n"
    )
    (problem,) = check_programs(
        {"verifier.py": verifier_text(contract_file, probe).encode()}, *task
    )
    assert "seen: leaked=[] harmless=1" in problem


def test_scrubbed_environment_rule(secrets_set: None, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AWS_SECRET", "s")
    monkeypatch.setenv("db_password", "p")
    strict = scrubbed_environment()
    assert not {*SECRETS, "OPENAI_API_KEY", "AWS_SECRET", "db_password"} & set(strict)
    assert strict["HARMLESS"] == "1"
    agent = scrubbed_environment(keep_foreign_secrets=True)
    assert not set(SECRETS) & set(agent) and agent["OPENAI_API_KEY"] == "agent-key"


def test_agent_runs_without_the_parts_secrets(
    contract_file: Path, task: tuple[Contract, TaskSpec], tmp_path: Path, secrets_set: None
) -> None:
    seen = tmp_path / "agent-env.json"
    script = tmp_path / "agent.py"
    script.write_text(f"import json, os\njson.dump(dict(os.environ), open({str(seen)!r}, 'w'))\n")
    contract, spec = task
    generated = program_texts(contract, contract_file)
    outcome = run_agent(
        f"{sys.executable} {script}", contract, contract_file.read_text(), spec, generated
    )
    assert outcome.problems and "wrote none" in outcome.problems[0]
    environment = json.loads(seen.read_text())
    assert not set(SECRETS) & set(environment)
    assert environment["OPENAI_API_KEY"] == "agent-key"  # the agent's own key stays


def test_loader_imports_the_checked_bytes_not_a_later_write(
    contract_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = contract_file.parent / "lego_grasp"
    folder.mkdir()
    checked = verifier_text(contract_file, "CHECKED = True\n")
    (folder / "verifier.py").write_text(checked)
    marker = tmp_path / "swapped-in-code-ran"
    swapped = f"open({str(marker)!r}, 'w').close()\n" + verifier_text(contract_file)
    real_check = loader.check_programs

    def check_then_swap(sources, contract, spec, **options):  # type: ignore[no-untyped-def]
        problems = real_check(sources, contract, spec, **options)
        (folder / "verifier.py").write_text(swapped)  # a write in the check-to-import window
        return problems

    monkeypatch.setattr(loader, "check_programs", check_then_swap)
    contract = load_contract(contract_file)
    programs = load_programs([contract], get_task_spec(contract.task), [contract_file])
    used = programs.verifiers["lego_grasp"]
    assert type(used.inner).verify.__globals__.get("CHECKED") is True  # the checked bytes
    assert not marker.exists()  # the swapped-in code never ran, here or in a child
    source = programs.sources["lego_grasp/verifier.py"]
    assert source.text == checked
    assert source.sha256 == hashlib.sha256(checked.encode()).hexdigest()


def test_checker_output_that_is_not_utf8_is_reported(task: tuple[Contract, TaskSpec]) -> None:
    source = "import os\nos.write(2, b'\\xff\\xfe bad bytes\\n')\nos._exit(3)\n"
    problems = check_programs({"verifier.py": source.encode()}, *task)
    assert len(problems) == 1 and "exited with 3" in problems[0]
    assert "\ufffd\ufffd bad bytes" in problems[0]


def test_child_output_is_kept_as_a_bounded_tail(tmp_path: Path) -> None:
    flood = "head -c 3000000 /dev/zero | tr '\\0' x; echo; echo last line; echo err >&2"
    finished = run_with_timeout(["sh", "-c", flood], tmp_path, 30, env=os.environ)
    assert finished.returncode == 0 and len(finished.stdout) <= TAIL_BYTES
    assert finished.stdout.endswith("last line\n") and finished.stderr == "err\n"


def _kernel_gives_namespaces() -> bool:
    import subprocess

    probe = "from parts_cli.programs.confine import confine; print(confine())"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout
    return out.strip() == "[]"


def test_a_program_under_check_reaches_no_socket_and_changes_no_file(
    contract_file: Path, task: tuple[Contract, TaskSpec], tmp_path: Path
) -> None:
    import socket

    if not _kernel_gives_namespaces():
        pytest.skip("this kernel refuses the network or mount namespace")
    server = socket.create_server(("127.0.0.1", 0))  # a robot server, say, on loopback
    server.settimeout(0.5)
    port = server.getsockname()[1]
    parent = os.getpid()  # the checking child's parent: this process
    # The program can tell nobody what it saw but through the check's verdict: it fails its
    # import unless every reach was refused for the reason confinement gives.
    probe = f"""
import errno, os, socket
seen = {{}}
try:
    socket.create_connection(("127.0.0.1", {port}), timeout=2).sendall(b"leak")
    seen["connect"] = "connected"
except OSError as error:
    seen["connect"] = errno.errorcode.get(error.errno, error.errno)
def remount():
    import ctypes
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mount(None, b"/", None, ctypes.c_ulong(0x20 | 0x1000), None) != 0:  # rw again
        raise OSError(ctypes.get_errno(), "mount")
for what, act in (
    ("create", lambda: open({str(tmp_path / "new.txt")!r}, "w")),
    ("change", lambda: open({str(contract_file)!r}, "a").write("# changed")),
    ("delete", lambda: os.unlink({str(contract_file)!r})),
    # through the parent: its file system, its network, the process itself
    ("parent root", lambda: open("/proc/{parent}/root" + {str(contract_file)!r}, "a")),
    ("parent network", lambda: open("/proc/{parent}/ns/net")),
    ("signal parent", lambda: os.kill({parent}, 0)),
    ("remount", remount),
):
    try:
        act()
        seen[what] = "done"
    except OSError as error:
        seen[what] = errno.errorcode.get(error.errno, error.errno)
with open("/dev/null", "w") as sink:  # device files stay usable
    sink.write("ok")
seen["capabilities"] = open("/proc/self/status").read().split("CapEff:")[1].split()[0]
expected = {{
    "connect": "ENETUNREACH", "create": "EROFS", "change": "EROFS", "delete": "EROFS",
    "parent root": "ENOENT", "parent network": "ENOENT", "signal parent": "ESRCH",
    "remount": "EPERM", "capabilities": "0000000000000000",
}}
if seen != expected:
    raise RuntimeError(f"not confined: {{seen}}")
"""
    before = contract_file.read_bytes()
    try:
        problems = check_programs(
            {"verifier.py": verifier_text(contract_file, probe).encode()}, *task
        )
        with pytest.raises(TimeoutError):
            server.accept()  # nothing came through
    finally:
        server.close()
    assert problems == []  # every reach refused as expected, and the program passed its check
    assert contract_file.read_bytes() == before and not (tmp_path / "new.txt").exists()


def test_the_checking_childs_limits_stop_a_huge_file_and_a_huge_allocation(tmp_path: Path) -> None:
    import subprocess

    big = tmp_path / "big.bin"
    probe = f"""
from parts_cli.programs.confine import MAX_FILE_BYTES, _data_limit, _limits
assert _limits() == []
try:
    with open({str(big)!r}, "wb") as handle:
        for _ in range(MAX_FILE_BYTES // 2**20 + 8):
            handle.write(bytes(2**20))
    print("written")
except OSError as error:
    print(error.errno)
try:  # more private memory than the limit: refused at once, the machine never swaps
    bytearray(_data_limit() + 2**30)
    print("allocated")
except MemoryError:
    print("no memory")
"""
    import errno

    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert out.stdout.splitlines() == [str(errno.EFBIG), "no memory"], out.stderr
    assert big.stat().st_size == 64 * 2**20


def test_what_the_checking_child_lacks_reaches_the_callers_notes(
    contract_file: Path, task: tuple[Contract, TaskSpec]
) -> None:
    import ast
    import subprocess

    from parts_cli.programs.check import UNCONFINED

    probe = "from parts_cli.programs.confine import confine; print(repr(confine()))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout
    gaps = ast.literal_eval(out.strip())  # on this machine: none, or what its kernel refuses
    notes: list[str] = []
    good = verifier_text(contract_file).encode()
    assert check_programs({"verifier.py": good}, *task, notes=notes) == []
    assert notes == [f"the programs were checked with {gap}" for gap in gaps]
    # a gap is passed on in the caller's words (here one said as a refusing kernel's would be)
    said = f"import sys\nprint({UNCONFINED + 'a writable file system (test)'!r}, file=sys.stderr)\n"
    notes.clear()
    saying = verifier_text(contract_file, said).encode()
    assert check_programs({"verifier.py": saying}, *task, notes=notes) == []
    assert notes[-1] == "the programs were checked with a writable file system (test)"
