"""`parts scaffold`: files, manifest, refusing to overwrite edits; the loader's use of the files."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.contract.load import load_contract
from parts_cli.errors import InputError
from parts_cli.programs.generate import PROGRAM_FILES, contract_hash, program_body
from parts_cli.programs.guard import GuardedProgram
from parts_cli.programs.loader import load_programs
from parts_cli.programs.reset import ContractReset
from parts_cli.programs.selector import ContractSelector
from parts_cli.programs.verifier import ContractVerifier
from parts_cli.tasks import get_task_spec

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture
def contract_file(tmp_path: Path) -> Path:
    path = tmp_path / "lego_grasp.yaml"
    shutil.copy(ROOT / "contracts" / "lego_grasp.yaml", path)
    return path


def scaffold(*args: str):  # type: ignore[no-untyped-def]
    return runner.invoke(app, ["scaffold", *args])


def said(result, *needles: str) -> bool:  # type: ignore[no-untyped-def]
    """Whether the command's output holds every needle (rich may wrap lines anywhere)."""
    flat = "".join(result.output.split())
    return all("".join(needle.split()) in flat for needle in needles)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_writes_programs_and_manifest(contract_file: Path) -> None:
    result = scaffold(str(contract_file))
    assert result.exit_code == 0, result.output
    folder = contract_file.parent / "lego_grasp"
    manifest = json.loads((folder / "manifest.json").read_text())
    contract = load_contract(contract_file)
    assert manifest["contract"] == "lego_grasp"
    assert manifest["contract_sha256"] == contract_hash(contract)
    for name in PROGRAM_FILES:
        text = (folder / name).read_text()
        assert manifest["files"][name]["sha256"] == sha(folder / name)
        assert "lego_grasp" in text.split('"""')[1]  # the header names the contract
        assert text.endswith(program_body(name))  # plain Python: the library's program
        compile(text, name, "exec")
    selector_header = (folder / "selector.py").read_text().split('"""')[1]
    assert "wrist.brick_centered" in selector_header and "3 consecutive" in selector_header


def test_out_option_and_rerun_is_idempotent(contract_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "elsewhere"
    assert scaffold(str(contract_file), "--out", str(out)).exit_code == 0
    before = {name: sha(out / name) for name in PROGRAM_FILES}
    again = scaffold(str(contract_file), "--out", str(out))
    assert again.exit_code == 0 and said(again, "unchanged")
    assert {name: sha(out / name) for name in PROGRAM_FILES} == before


def test_refuses_to_overwrite_an_edited_file_without_force(contract_file: Path) -> None:
    assert scaffold(str(contract_file)).exit_code == 0
    verifier = contract_file.parent / "lego_grasp" / "verifier.py"
    edited = verifier.read_text() + "\n# my tuning\n"
    verifier.write_text(edited)
    refused = scaffold(str(contract_file))
    assert refused.exit_code == 2
    assert said(refused, "lego_grasp/verifier.py: edited since it was generated", "--force")
    assert not said(refused, "selector.py")
    assert verifier.read_text() == edited
    forced = scaffold(str(contract_file), "--force")
    assert forced.exit_code == 0 and "# my tuning" not in verifier.read_text()


def test_an_edit_that_is_not_utf8_or_hides_code_behind_the_docstring_is_an_edit(
    contract_file: Path,
) -> None:
    """A program file that no longer decodes is refused like any edit (no traceback), and
    code on the line the header docstring closes on makes the file an edited one: it is never
    taken for the library's program while its own code is silently dropped."""
    from parts_cli.programs.generate import is_generated_code

    assert scaffold(str(contract_file)).exit_code == 0
    verifier = contract_file.parent / "lego_grasp" / "verifier.py"
    text = verifier.read_text()
    assert is_generated_code("verifier.py", text)
    closing = text.index('"""', text.index('"""') + 3) + 3
    hidden = text[:closing] + "; import os" + text[closing:]
    assert not is_generated_code("verifier.py", hidden)
    verifier.write_bytes(text.encode() + b"\xff")
    refused = scaffold(str(contract_file))
    assert refused.exit_code == 2 and "Traceback" not in refused.output
    assert said(refused, "lego_grasp/verifier.py: edited since it was generated", "--force")


def test_refuses_a_file_the_manifest_does_not_know(contract_file: Path) -> None:
    folder = contract_file.parent / "lego_grasp"
    folder.mkdir()
    (folder / "reset.py").write_text("# written by hand\n")
    refused = scaffold(str(contract_file))
    assert refused.exit_code == 2 and said(
        refused, "reset.py: exists but manifest.json has no record"
    )
    assert not (folder / "manifest.json").exists() and not (folder / "selector.py").exists()


def test_bad_contract_is_exit_2_with_the_field(contract_file: Path) -> None:
    text = contract_file.read_text().replace("frames: 3", "frames: 0")
    contract_file.write_text(text)
    result = scaffold(str(contract_file))
    assert result.exit_code == 2 and said(result, "entry.frames")
    assert not (contract_file.parent / "lego_grasp").exists()
    assert "Traceback" not in result.output


def test_loader_uses_unedited_files_as_library_programs(
    contract_file: Path, tmp_path: Path
) -> None:
    assert scaffold(str(contract_file)).exit_code == 0
    contract = load_contract(contract_file)
    programs = load_programs([contract], get_task_spec(contract.task), [contract_file])
    assert type(programs.verifiers["lego_grasp"]) is ContractVerifier
    assert type(programs.resets["lego_grasp"]) is ContractReset
    assert programs.notes == []
    assert programs.origins["lego_grasp/selector.py"].startswith("scaffolded file")
    folder = programs.copy_to(tmp_path / "run")
    index = json.loads((folder / "programs.json").read_text())
    for key, entry in index["programs"].items():
        assert entry["sha256"] == sha(folder / key)
    assert sha(folder / "lego_grasp" / "verifier.py") == sha(
        contract_file.parent / "lego_grasp" / "verifier.py"
    )


def test_loader_generates_in_memory_without_files(contract_file: Path) -> None:
    contract = load_contract(contract_file)
    programs = load_programs([contract], get_task_spec(contract.task), [contract_file])
    assert programs.origins["lego_grasp/reset.py"] == "generated in memory"
    assert isinstance(programs.selector.members[0].selector, ContractSelector)
    assert programs.sources["lego_grasp/reset.py"].text.endswith(program_body("reset.py"))


def test_loader_uses_an_edited_file_after_checking_it(contract_file: Path) -> None:
    assert scaffold(str(contract_file)).exit_code == 0
    verifier = contract_file.parent / "lego_grasp" / "verifier.py"
    verifier.write_text(
        verifier.read_text().replace("class ContractVerifier:", "class ContractVerifier:  # tuned")
    )
    contract = load_contract(contract_file)
    programs = load_programs([contract], get_task_spec(contract.task), [contract_file])
    used = programs.verifiers["lego_grasp"]
    assert isinstance(used, GuardedProgram)  # an edited program runs behind a guard
    inner = used.inner
    assert type(inner) is not ContractVerifier and type(inner).__name__ == "ContractVerifier"
    assert any("verifier.py: edited since it was generated" in note for note in programs.notes)
    assert "(edited, checked)" in programs.origins["lego_grasp/verifier.py"]


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        ("raise RuntimeError('boom')", "verify() raised RuntimeError: boom"),
        ("while True: pass", "verify() ran for more than 2 s (a loop that does not end?)"),
        ("return 'success'", "verify() returned 'success', not a Judgement"),
        (
            "return Judgement(Verdict.PENDING, reason=object())",
            "verify() returned the reason <object object",
        ),
        (
            "return Judgement('won', reason='x')",
            "verify() returned the verdict 'won', not one of pending, success",
        ),
    ],
)
def test_an_edited_program_that_misbehaves_in_a_run_is_named_not_a_traceback(
    contract_file: Path, tmp_path: Path, edit: str, says: str
) -> None:
    """What the smoke test never met (here: a file that appears after the check): an
    exception, or a value of the wrong kind, from an edited verifier is a runtime error
    (exit 1) that names the file and the method."""
    from parts_cli.backends.sim import SimBackend, SimConfig
    from parts_cli.programs.guard import ProgramError

    assert scaffold(str(contract_file)).exit_code == 0
    verifier = contract_file.parent / "lego_grasp" / "verifier.py"
    text = verifier.read_text()
    head = "    def verify(self, obs: Observation, steps: int) -> Judgement:\n"
    start = text.index(head) + len(head)
    body = text.index("\n", start) + 1  # after the method's one-line docstring
    assert text[start:body].strip().startswith('"""')
    marker = tmp_path / "misbehave"
    edit = f"        if __import__('os').path.exists({str(marker)!r}):\n            {edit}\n"
    verifier.write_text(text[:body] + edit + text[body:])
    contract = load_contract(contract_file)
    used = load_programs([contract], get_task_spec(contract.task), [contract_file]).verifiers
    sim = SimBackend("lego_sort", SimConfig(evidence=False))
    obs = sim.restage("grasp", 2500)
    sim.close()
    used["lego_grasp"].start(obs)
    used["lego_grasp"].verify(obs, 1)  # as checked
    marker.touch()
    with pytest.raises(ProgramError) as caught:
        used["lego_grasp"].verify(obs, 2)
    assert str(caught.value).startswith(f"{verifier}: ") and says in str(caught.value)
    assert caught.value.exit_code == 1


def test_loader_rejects_a_broken_edit_without_importing_it(
    contract_file: Path, tmp_path: Path
) -> None:
    assert scaffold(str(contract_file)).exit_code == 0
    reset = contract_file.parent / "lego_grasp" / "reset.py"
    reset.write_text("import os\nraise RuntimeError(f'boom in pid {os.getpid()}')\n")
    contract = load_contract(contract_file)
    for _ in range(2):  # each check runs it again, in a child of its own, never in this process
        with pytest.raises(InputError) as caught:  # imported here, it would raise RuntimeError
            load_programs([contract], get_task_spec(contract.task), [contract_file])
        (what,) = [p.what for p in caught.value.problems if "reset.py: import failed" in p.what]
        pid = int(what.split("boom in pid ")[1].split()[0])
        assert pid != os.getpid()


def test_a_program_nested_past_the_parser_is_a_parse_problem_not_a_crash() -> None:
    from parts_cli.programs.check import parse_problems
    from parts_cli.programs.generate import is_generated_code

    deep = ("_deep = " + "-" * 100_000 + "1\n").encode()
    (problem,) = parse_problems({"verifier.py": deep})
    assert problem == "verifier.py: does not parse (nested too deeply for the parser)"
    assert not is_generated_code("verifier.py", deep.decode())


def test_form_feeds_and_line_separators_in_a_contract_leave_the_files_generated(
    contract_file: Path,
) -> None:
    """str.splitlines cuts at \\f and U+2028, which Python's parser does not count as lines:
    an untouched file must still read as the generated one."""
    from parts_cli.programs.generate import is_generated_code

    text = contract_file.read_text()
    start = text.index("  when: >")
    end = text.index("  frames:", start)
    when = " ".join(text[start + len("  when: >") : end].split())
    quoted = when.replace(" and wrist", r"\f and\Lwrist")  # YAML's escapes: \f, U+2028
    assert quoted != when
    contract_file.write_text(text[:start] + f'  when: "{quoted}"\n' + text[end:])
    assert scaffold(str(contract_file)).exit_code == 0
    for name in PROGRAM_FILES:
        written = (contract_file.parent / "lego_grasp" / name).read_text()
        assert is_generated_code(name, written), name


def test_a_contract_path_that_is_not_utf8_is_scaffolded(contract_file: Path) -> None:
    odd = contract_file.with_name("lego\udcff.yaml")  # the byte 0xff in the file name
    contract_file.rename(odd)
    assert scaffold(str(odd)).exit_code == 0
    header = (odd.parent / "lego_grasp" / "selector.py").read_text()
    assert "udcff.yaml" in header  # the byte escaped


def test_a_program_entry_that_is_no_file_is_refused_not_replaced(contract_file: Path) -> None:
    """A dangling link, or a folder, where a program should be: exit 2, not the generated
    program used in its place without a word."""
    assert scaffold(str(contract_file)).exit_code == 0
    folder = contract_file.parent / "lego_grasp"
    contract = load_contract(contract_file)
    (folder / "selector.py").unlink()
    (folder / "selector.py").symlink_to(folder / "nowhere.py")
    with pytest.raises(InputError, match="a link to nothing"):
        load_programs([contract], get_task_spec(contract.task), [contract_file])
    (folder / "selector.py").unlink()
    (folder / "selector.py").mkdir()
    with pytest.raises(InputError, match="not a file"):
        load_programs([contract], get_task_spec(contract.task), [contract_file])


def test_a_blank_agent_command_is_bad_input(
    contract_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PARTS_AGENT", "true")  # a blank --agent does not fall back to it
    for blank in ("", "   "):
        result = scaffold(str(contract_file), "--agent", blank)
        assert result.exit_code == 2 and said(result, "--agent: the command is empty")
    assert not (contract_file.parent / "lego_grasp").exists()


def test_a_scaffold_that_fails_part_way_leaves_nothing_it_calls_an_edit(
    contract_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A folder where a program goes is refused before anything is written; a write that
    fails part way (a full disk, say) leaves the files written so far in the manifest, so
    the next scaffold does not take its own output for a person's edits."""
    from parts_cli.programs import scaffold as scaffolding

    assert scaffold(str(contract_file)).exit_code == 0
    folder = contract_file.parent / "lego_grasp"
    before = {name: (folder / name).read_bytes() for name in ("selector.py", "verifier.py")}
    contract_file.write_text(contract_file.read_text().replace("hold_s: 1.0", "hold_s: 0.9"))
    (folder / "reset.py").unlink()
    (folder / "reset.py").mkdir()
    result = scaffold(str(contract_file))
    assert result.exit_code == 2 and said(result, "reset.py: not a file")
    assert {name: (folder / name).read_bytes() for name in before} == before  # nothing written
    (folder / "reset.py").rmdir()

    real_write = scaffolding.write_atomic

    def full_disk_at_reset(path: Path, text: str) -> None:
        if path.name == "reset.py":
            raise OSError(28, "No space left on device", str(path))
        real_write(path, text)

    monkeypatch.setattr(scaffolding, "write_atomic", full_disk_at_reset)
    assert scaffold(str(contract_file)).exit_code == 1
    monkeypatch.setattr(scaffolding, "write_atomic", real_write)
    result = scaffold(str(contract_file))
    assert result.exit_code == 0, result.output
    assert (folder / "reset.py").is_file()
