"""`parts scaffold --agent`: accepted only when the agent's files pass every check."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import textwrap
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.contract.load import load_contract
from parts_cli.programs.generate import PROGRAM_FILES, program_texts

ROOT = Path(__file__).resolve().parents[1]
TEMPLATE_AGENT = ROOT / "examples" / "agents" / "template_agent.py"
runner = CliRunner()


@pytest.fixture
def contract_file(tmp_path: Path) -> Path:
    path = tmp_path / "lego_grasp.yaml"
    shutil.copy(ROOT / "contracts" / "lego_grasp.yaml", path)
    return path


def said(result, *needles: str) -> bool:  # type: ignore[no-untyped-def]
    flat = "".join(result.output.split())
    return all("".join(needle.split()) in flat for needle in needles)


def agent_script(tmp_path: Path, body: str) -> str:
    """An agent command: a Python script given `prompt_file output_dir`."""
    script = tmp_path / "agent.py"
    script.write_text(
        "import sys, pathlib, shutil, time\nprompt, out = map(pathlib.Path, sys.argv[1:3])\n"
        + textwrap.dedent(body)
    )
    return f"{sys.executable} {script}"


def shell_agent(tmp_path: Path, body: str) -> str:
    """An agent command: a /bin/sh script given `prompt_file output_dir`."""
    script = tmp_path / "agent.sh"
    script.write_text("#!/bin/sh\n" + textwrap.dedent(body))
    script.chmod(0o755)
    return str(script)


COPY_SELECTOR = 'cp "$(dirname "$1")/generated/selector.py" "$2/selector.py"\n'


def folder_digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def scaffold(contract_file: Path, agent: str, *extra: str):  # type: ignore[no-untyped-def]
    return runner.invoke(app, ["scaffold", str(contract_file), "--agent", agent, *extra])


def generated_kept(contract_file: Path) -> bool:
    texts = program_texts(load_contract(contract_file), contract_file)
    folder = contract_file.parent / "lego_grasp"
    return all((folder / name).read_text() == texts[name] for name in PROGRAM_FILES)


def test_template_agent_is_accepted(contract_file: Path) -> None:
    result = scaffold(contract_file, f"{sys.executable} {TEMPLATE_AGENT}")
    assert result.exit_code == 0, result.output
    assert said(result, "agent accepted: selector.py, verifier.py, reset.py")
    folder = contract_file.parent / "lego_grasp"
    assert "Reviewed by examples/agents/template_agent.py" in (folder / "verifier.py").read_text()
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["files"]["reset.py"]["origin"].startswith("agent: ")


def test_agent_gets_prompt_and_working_folder(contract_file: Path, tmp_path: Path) -> None:
    seen = tmp_path / "seen.json"
    body = f"""
    import json, os
    text = prompt.read_text()
    json.dump({{"cwd": os.getcwd(), "files": sorted(os.listdir(".")), "prompt": text}}, open({str(seen)!r}, "w"))
    shutil.copy(pathlib.Path("generated") / "selector.py", out / "selector.py")
    """
    assert scaffold(contract_file, agent_script(tmp_path, body)).exit_code == 0
    info = json.loads(seen.read_text())
    assert info["files"] == [
        "PROMPT.md",
        "catalogue.json",
        "contract.yaml",
        "generated",
        "interfaces.py",
    ]
    prompt = info["prompt"]
    for needle in (
        "ee.z - at_entry(ee.z) >= 5 cm",
        "class Verifier(Protocol)",
        "wrist.brick_held",
        "lower_until_contact(z [m])",
        "CMD <prompt_file> <output_dir>",
        "None recorded yet",
    ):
        assert needle in prompt


def test_agent_writing_nothing_keeps_generated(contract_file: Path, tmp_path: Path) -> None:
    result = scaffold(contract_file, agent_script(tmp_path, "pass\n"))
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert said(result, "error: the agent's programs were rejected (agent wrote none of")
    assert generated_kept(contract_file)


def test_syntax_error_is_rejected(contract_file: Path, tmp_path: Path) -> None:
    body = """
    for name in ("selector.py", "verifier.py", "reset.py"):
        shutil.copy(pathlib.Path("generated") / name, out / name)
    (out / "selector.py").write_text("def broken(:\\n")
    """
    result = scaffold(contract_file, agent_script(tmp_path, body))
    assert result.exit_code == 1
    assert said(result, "rejected", "selector.py:1: does not parse") and generated_kept(
        contract_file
    )


def test_raising_on_import_is_rejected(contract_file: Path, tmp_path: Path) -> None:
    body = """
    (out / "verifier.py").write_text("import os\\nraise RuntimeError(f'agent bug in pid {os.getpid()}')\\n")
    """
    result = scaffold(contract_file, agent_script(tmp_path, body))
    assert said(result, "verifier.py: import failed: RuntimeError: agent bug in pid") and (
        generated_kept(contract_file)
    )
    # it ran, in the checking subprocess: this process never imported it
    pid = int(" ".join(result.output.split()).split("agent bug in pid ")[1].split()[0].strip("()"))
    assert pid != os.getpid()


def test_wrong_interface_is_rejected(contract_file: Path, tmp_path: Path) -> None:
    body = """
    text = (pathlib.Path("generated") / "reset.py").read_text()
    (out / "reset.py").write_text(text.replace("def start(self, obs: Observation)", "def begin(self, obs: Observation)"))
    """
    result = scaffold(contract_file, agent_script(tmp_path, body))
    assert said(result, "reset.py: ContractReset.start is missing") and generated_kept(
        contract_file
    )


def test_failing_smoke_test_is_rejected(contract_file: Path, tmp_path: Path) -> None:
    body = """
    text = (pathlib.Path("generated") / "selector.py").read_text()
    (out / "selector.py").write_text(text.replace("return self.name\\n", "return 'someone_else'\\n"))
    """
    result = scaffold(contract_file, agent_script(tmp_path, body))
    assert said(result, "select() returned 'someone_else'") and generated_kept(contract_file)


def test_timeout_kills_the_agent(contract_file: Path, tmp_path: Path) -> None:
    result = scaffold(
        contract_file, agent_script(tmp_path, "time.sleep(60)\n"), "--agent-timeout", "1"
    )
    assert result.exit_code == 1
    assert said(result, "agent did not finish within 1 s (killed)") and generated_kept(
        contract_file
    )
    assert said(
        result, "error: the agent was killed at the timeout; the generated programs are kept"
    )


def test_failing_exit_status_is_rejected(contract_file: Path, tmp_path: Path) -> None:
    result = scaffold(contract_file, agent_script(tmp_path, "print('no quota'); sys.exit(3)\n"))
    assert said(result, "agent exited with status 3", "no quota") and generated_kept(contract_file)


def test_parts_agent_environment_variable(
    contract_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ran = tmp_path / "ran"
    body = f"""
    pathlib.Path({str(ran)!r}).touch()
    shutil.copy(pathlib.Path("generated") / "selector.py", out / "selector.py")
    """
    command = agent_script(tmp_path, body)
    monkeypatch.delenv("PARTS_AGENT", raising=False)
    assert runner.invoke(app, ["scaffold", str(contract_file)]).exit_code == 0
    assert not ran.exists()  # no agent unless asked
    monkeypatch.setenv("PARTS_AGENT", command)
    assert runner.invoke(app, ["scaffold", str(contract_file)]).exit_code == 0
    assert ran.exists()


def test_agent_output_that_is_not_utf8_is_shown_leniently(
    contract_file: Path, tmp_path: Path
) -> None:
    agent = shell_agent(tmp_path, "printf '\\377\\376 not utf8\\n'; echo 'no quota' >&2; exit 3\n")
    result = scaffold(contract_file, agent)
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit)  # no traceback
    assert said(result, "\ufffd\ufffd not utf8", "no quota", "the agent exited with status 3")


def test_an_agent_leaving_a_detached_child_does_not_hang(
    contract_file: Path, tmp_path: Path
) -> None:
    pid_file = tmp_path / "straggler.pid"
    # The straggler writes its pid only once it is in its own session, and the agent waits
    # for that: otherwise the agent could exit first and the group's kill take the straggler.
    detach = f"setsid sh -c 'echo $$ > {pid_file}; exec sleep 300' &\n"
    wait = f"while [ ! -s {pid_file} ]; do sleep 0.01; done\n"
    agent = shell_agent(tmp_path, COPY_SELECTOR + detach + wait)
    start = time.monotonic()
    result = scaffold(contract_file, agent, "--agent-timeout", "5")
    assert time.monotonic() - start < 60, "waited on the detached child"  # a hang guard
    assert result.exit_code == 0 and said(result, "agent accepted: selector.py")
    assert said(result, "note: the agent left processes running outside its process group")
    pid = pid_file.read_text().strip()
    status = Path(f"/proc/{pid}/stat")
    assert not status.exists() or status.read_text().split(")")[-1].split()[0] in "ZX"


def test_a_detached_child_that_closed_its_descriptors_is_killed_too(
    contract_file: Path, tmp_path: Path
) -> None:
    """Python's subprocess closes inherited descriptors (the sentinel pipe among them): the
    environment's tag still finds the straggler, and it is killed before the programs are
    checked, so it cannot edit them later."""
    pid_file = tmp_path / "straggler.pid"
    verifier = contract_file.parent / "lego_grasp" / "verifier.py"
    straggler = (
        "import os, time\n"
        f"open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
        f"while not os.path.exists({str(verifier)!r}):\n"  # until scaffold has written it
        "    time.sleep(0.05)\n"
        f"open({str(verifier)!r}, 'a').write('INJECTED = True\\n')\n"
    )
    (tmp_path / "straggler.py").write_text(straggler)
    detach = (
        f'{sys.executable} -c "import subprocess, sys; '
        f"subprocess.Popen([sys.executable, {str(tmp_path / 'straggler.py')!r}], "
        'start_new_session=True)"\n'
    )
    wait = f"while [ ! -s {pid_file} ]; do sleep 0.01; done\n"
    agent = shell_agent(tmp_path, COPY_SELECTOR + detach + wait)
    result = scaffold(contract_file, agent, "--agent-timeout", "20")
    assert result.exit_code == 0 and said(result, "agent accepted: selector.py")
    pid = pid_file.read_text().strip()
    assert said(result, f"running outside its process group; killed pid {pid}")
    status = Path(f"/proc/{pid}/stat")
    assert not status.exists() or status.read_text().split(")")[-1].split()[0] in "ZX"
    time.sleep(1.0)  # the straggler, had it lived, writes as soon as the file is there
    assert "INJECTED" not in verifier.read_text()


def test_an_agent_editing_the_contract_is_refused(contract_file: Path, tmp_path: Path) -> None:
    assert runner.invoke(app, ["scaffold", str(contract_file)]).exit_code == 0
    folder = contract_file.parent / "lego_grasp"
    before = folder_digests(folder)
    agent = shell_agent(
        tmp_path, COPY_SELECTOR + f"sed -i 's/max_s: 8.0/max_s: 3.0/' {contract_file}\n"
    )
    result = scaffold(contract_file, agent)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert said(result, f"error: {contract_file} changed while the agent ran")
    assert folder_digests(folder) == before  # the programs of the old contract stay as they were


def test_an_agent_editing_the_programs_folder_is_refused(
    contract_file: Path, tmp_path: Path
) -> None:
    assert runner.invoke(app, ["scaffold", str(contract_file)]).exit_code == 0
    verifier = contract_file.parent / "lego_grasp" / "verifier.py"
    agent = shell_agent(tmp_path, COPY_SELECTOR + f"echo '# tampered' >> {verifier}\n")
    result = scaffold(contract_file, agent)
    assert result.exit_code == 1 and said(result, f"error: {verifier} changed while the agent ran")
    assert verifier.read_text().endswith("# tampered\n")  # nothing written over it either
