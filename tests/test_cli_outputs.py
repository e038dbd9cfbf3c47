"""Output paths are checked before any work (exit 2, nothing written), and a failing file system
is a one-line runtime error (exit 1), never a traceback."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.cli.common import handle_errors
from parts_cli.errors import InputError
from parts_cli.writes import check_output

runner = CliRunner()
CONTRACT = "contracts/lego_grasp.yaml"


def _outputs(tmp_path: Path) -> tuple[Path, Path]:
    folder = tmp_path / "a-folder"
    folder.mkdir()
    plain = tmp_path / "a-file"
    plain.write_text("kept\n")
    return folder, plain


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["contract", "schema", "--out", "{folder}"], "--out: {folder} is a folder"),
        (["contract", "docs", "--out", "{file}/x.md"], "--out: {file} is a file, so"),
        (["base", "eval", "--seeds", "1000", "--json", "{folder}"], "--json: {folder} is a folder"),
        (["bench", "sim", "--json", "{file}/x.json"], "--json: {file} is a file, so"),
        (
            ["eval", "--base-only", "--task", "lego_sort", "--episodes", "1", "--json", "{folder}"],
            "--json: {folder} is a folder",
        ),
        (
            ["eval", "--base-only", "--task", "lego_sort", "--episodes", "1", "--out", "{file}"],
            "--out: {file} is a file, not a folder",
        ),
        (["eval", "--local", "--json", "{folder}"], "--json: {folder} is a folder"),
        (["train", "--contract", CONTRACT, "--runs-dir", "{file}"], "--runs-dir: {file} is a file"),
        (["dry-run", "--contract", CONTRACT, "--json", "{folder}"], "--json: {folder} is a folder"),
        (["scaffold", CONTRACT, "--out", "{file}"], "--out: {file} is a file, not a folder"),
        (["base", "demos", "--out", "{file}/demos"], "--out: {file} is a file, so"),
        (["base", "train", "--demos", "missing", "--out", "{file}"], "--out: {file} is a file"),
    ],
)
def test_an_unwritable_output_exits_2_before_any_work(
    tmp_path: Path, args: list[str], fragment: str
) -> None:
    folder, plain = _outputs(tmp_path)
    fill = {"folder": str(folder), "file": str(plain)}
    result = runner.invoke(app, [arg.format(**fill) for arg in args])
    assert result.exit_code == 2, result.output
    # rich may fold a path anywhere: compare without whitespace
    assert "".join(fragment.format(**fill).split()) in "".join(result.output.split())
    assert "Traceback" not in result.output
    # nothing was written: the folder is still empty and the file untouched
    assert list(folder.iterdir()) == []
    assert plain.read_text() == "kept\n"


def test_check_output_accepts_new_paths_and_refuses_read_only_folders(tmp_path: Path) -> None:
    assert check_output(tmp_path / "new" / "deeper" / "x.json", "--json").name == "x.json"
    assert check_output(tmp_path / "new-folder", "--out", folder=True).name == "new-folder"
    assert check_output(tmp_path, "--out", folder=True) == tmp_path
    if os.geteuid() == 0:
        return  # root writes anywhere; the permission check cannot be seen
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(InputError, match="is not writable"):
            check_output(locked / "x.json", "--json")
    finally:
        locked.chmod(0o700)


def test_a_folder_replaced_whole_is_checked_where_it_is_built(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`base demos` and `base train` build their folder beside `--out` and rename it in: the
    parent must be writable (an immutable one lost a whole training at save time), and the probe
    never lands inside the old folder (a kill there left a file that blocked every --overwrite)."""
    from parts_cli import writes

    out = tmp_path / "ckpt"
    out.mkdir()
    probed: list[Path] = []
    real = writes._new_temp_file

    def recorded(path: Path) -> tuple[Path, int]:
        probed.append(path.parent)
        return real(path)

    monkeypatch.setattr(writes, "_new_temp_file", recorded)
    check_output(out, "--out", folder=True, replaced=True)
    check_output(out, "--out", folder=True)  # a folder written into: probed inside
    assert probed == [tmp_path, out]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"] and not any(out.iterdir())


def test_a_file_system_failure_is_one_line_and_exit_1(tmp_path: Path) -> None:
    probe = typer.Typer()

    @probe.command()
    @handle_errors
    def write() -> None:
        raise OSError(28, "No space left on device", str(tmp_path / "state.json"))

    result = runner.invoke(probe, [])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    message = "".join(result.output.split())  # rich may fold the path anywhere
    assert f"error:Nospaceleftondevice:{tmp_path / 'state.json'}" in message


def test_one_process_at_a_time_in_a_folder(tmp_path: Path) -> None:
    from parts_cli.runs import exclusive

    with (
        exclusive(tmp_path, "evaluating"),
        pytest.raises(
            InputError,
            match=f"another parts process {os.getpid()} is evaluating there, "
            "so this one cannot start training",
        ),
        exclusive(tmp_path, "training"),
    ):
        pass
    with exclusive(tmp_path, "training"):  # free again once the first is done
        pass


def test_an_eval_into_a_busy_folder_is_refused_before_it_announces_anything(
    tmp_path: Path,
) -> None:
    import subprocess
    import sys

    folder = tmp_path / "eval"
    hold = (
        "import sys, time; from pathlib import Path; from parts_cli.runs import RunLock; "
        f"lock = RunLock(Path({str(folder)!r}), 'evaluating'); print('held', flush=True); "
        "time.sleep(120)"
    )
    holder = subprocess.Popen([sys.executable, "-c", hold], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        args = ["eval", "--base-only", "--task", "lego_sort", "--seeds", "1000", "--out"]
        result = runner.invoke(app, [*args, str(folder)])
    finally:
        holder.kill()
        holder.wait()
    assert result.exit_code == 2 and "is evaluating there" in result.output
    assert "evaluating base on" not in result.output
    assert list(folder.iterdir()) == [folder / ".lock"]  # nothing of a second evaluation


def test_a_json_through_a_symlink_keeps_the_link(tmp_path: Path) -> None:
    from parts_cli.writes import write_output

    target = tmp_path / "real.json"
    target.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_output(link, {"a": 1})
    assert link.is_symlink() and '"a": 1' in target.read_text()
    assert check_output(Path("/dev/null"), "--json") == Path(
        "/dev/null"
    )  # a device is written through
    write_output(Path("/dev/null"), {"a": 1})


def test_video_and_resume_are_refused_together() -> None:
    result = runner.invoke(
        app, ["eval", "--base-only", "--task", "lego_sort", "--video", "--resume"]
    )
    assert result.exit_code == 2 and "--video films episodes as they run" in result.output
