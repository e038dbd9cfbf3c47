"""Bad flags through the CLI: exit 2, one clear message, no traceback, nothing written."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from typer.testing import CliRunner

from parts_cli.cli.app import app
from parts_cli.cli.train import MAX_TRAIN_SEED
from parts_cli.errors import InputError
from parts_cli.evaluation.episodes import parse_seeds
from parts_cli.runs import parse_duration

ROOT = Path(__file__).resolve().parents[1]
CONTRACT = str(ROOT / "contracts" / "lego_grasp.yaml")
HUGE = "99999999999999999999999"
runner = CliRunner()


def flat(text: str) -> str:
    """The output without whitespace and rich's box characters (messages wrap at 80 columns)."""
    return "".join(ch for ch in text if not ch.isspace() and ch not in "│╭╮╰╯─")


def refused(args: list[str], *needles: str) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert flat(needle) in flat(result.output), result.output
    return result.output


def nothing_in(folder: Path) -> bool:
    return not folder.exists() or not any(folder.iterdir())


# --seeds: the bounds are checked before the range is listed -------------------------------


def test_a_huge_seed_range_is_refused_before_it_is_listed() -> None:
    with pytest.raises(InputError) as caught:
        parse_seeds("1000-99999999999999", 20, "lego_sort")
    assert (
        "[99999999999999] outside the evaluation range 1000..1999" in caught.value.problems[0].what
    )
    with pytest.raises(InputError, match="seed 1000 is given twice"):
        parse_seeds(",".join(["1000-1999"] * 1000), 20, "lego_sort")  # 10^6 seeds, never listed
    with pytest.raises(InputError, match="--episodes: more than"):
        parse_seeds(None, 10**15, "lego_sort")
    refused(["base", "eval", "--seeds", "1000-99999999999999"], "outside the evaluation range")


# --seed: bounded by what the code can seed ---------------------------------------------------


def test_seed_options_have_bounds(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    run = runs / "r1"
    run.mkdir(parents=True)
    for seed, bound in (("-1", "greater than or equal to 0"), (HUGE, "less than or equal to")):
        refused(["retrain", "--run", str(run), "--select", "best", "--seed", seed], bound)
        assert nothing_in(run)
    train = ["train", "--contract", CONTRACT, "--budget", "1s", "--runs-dir", str(runs / "new")]
    refused([*train, "--seed", HUGE, "--quiet"], f"less than or equal to {MAX_TRAIN_SEED}")
    assert not (runs / "new").exists()
    refused(
        ["base", "train", "--demos", str(tmp_path), "--out", str(tmp_path / "b"), "--seed", HUGE],
        "less than or equal to 4294967295",
    )
    assert not (tmp_path / "b").exists()
    refused(["bench", "lego", "--train-seeds", str(MAX_TRAIN_SEED + 2)], "--train-seeds")


# --budget: a finite duration, at most 1000 h ----------------------------------------------------


@pytest.mark.parametrize("budget", ["9" * 400, "9" * 400 + "h", "1001h", "60001m", "3600001"])
def test_an_infinite_or_absurd_budget_is_refused_naming_the_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, budget: str
) -> None:
    def run_forever(*args: object, **kwargs: object) -> None:
        raise AssertionError("started with an unchecked budget (it would run for ever)")

    monkeypatch.setattr("parts_cli.learner.train.start_run", run_forever)
    monkeypatch.setattr("parts_cli.evaluation.bench.run_bench", run_forever)
    runs = tmp_path / "runs"
    train = ["train", "--contract", CONTRACT, "--runs-dir", str(runs), "--quiet"]
    refused([*train, "--budget", budget], "--budget:", "is longer than the limit of 1000h")
    assert not runs.exists()
    bench = tmp_path / "bench"
    refused(["bench", "lego", "--budget", budget, "--out", str(bench)], "the limit of 1000h")
    assert not bench.exists()
    assert parse_duration("1000h") == parse_duration("60000m") == 3_600_000.0  # the limit itself


def test_training_seeds_stay_clear_of_the_held_out_seeds_and_the_sims_range() -> None:
    from parts_cli.backends.sim.backend import MAX_SEED as SIM_MAX_SEED
    from parts_cli.evaluation.local import LOCAL_SELECTION_SEED_BASE
    from parts_cli.learner.online import EPISODE_SEED_BASE
    from parts_cli.rollout.dry_run import DRY_RUN_SEED_BASE
    from parts_cli.rollout.local_eval import HELD_OUT_SEED_BASE

    past_last = EPISODE_SEED_BASE + 10_000 * (MAX_TRAIN_SEED + 1)  # the episodes of seed <= MAX
    assert past_last <= min(DRY_RUN_SEED_BASE, HELD_OUT_SEED_BASE, LOCAL_SELECTION_SEED_BASE)
    assert past_last * 1000 <= SIM_MAX_SEED  # restages: 1000 * episode seed + ...


# --constant, --task ---------------------------------------------------------------------------


def test_a_coordinate_given_twice_to_constant_is_refused() -> None:
    twice = ["--constant", "right.gripper=0.1", "--constant", "right.gripper=0.2"]
    needle = "right.gripper is given twice"
    refused(["dry-run", "--contract", CONTRACT, "--episodes", "1", *twice], needle)
    refused(["eval", "--base-only", "--task", "lego_sort", *twice], needle)
    twice = ["--offset", "right.gripper=-0.1", "--offset", "right.gripper=-0.2"]
    refused(["eval", "--base-only", "--task", "lego_sort", *twice], needle)


def test_offset_is_checked_before_anything_runs(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    base_only = ["eval", "--base-only", "--task", "lego_sort", "--episodes", "1", "--out", str(out)]
    refused([*base_only, "--offset", "right.gripper"], "expected COORDINATE=VALUE")
    refused([*base_only, "--offset", "left.gripper=0.1"], "no action coordinate left.gripper")
    refused([*base_only, "--offset", "right.gripper=-1"], "as wide as right.gripper's whole range")
    refused(["eval", "--local", "--offset", "right.gripper=-0.1"], "--offset apply to full-task")
    assert nothing_in(out)


def test_task_contract_and_base_policy_go_with_base_only(tmp_path: Path) -> None:
    refused(["eval", "--task", "lego_sort"], "--task goes with --base-only")
    refused(
        ["eval", "--run", str(tmp_path), "--contract", CONTRACT, "--base-policy", str(tmp_path)],
        "--contract, --base-policy go with --base-only",
    )
    refused(["eval", "--local", "--task", "lego_sort"], "--task goes with --base-only")


# parts scaffold ---------------------------------------------------------------------------------


@pytest.fixture
def contract_file(tmp_path: Path) -> Path:
    path = tmp_path / "lego_grasp.yaml"
    shutil.copy(CONTRACT, path)
    return path


@pytest.mark.parametrize("timeout", ["-1", "0", "nan", "inf"])
def test_agent_timeout_must_be_positive_seconds(contract_file: Path, timeout: str) -> None:
    out = contract_file.parent / "out"
    args = ["scaffold", str(contract_file), "--out", str(out), "--agent", "/bin/true"]
    refused([*args, "--agent-timeout", timeout], "--agent-timeout", "is not a number of seconds")
    assert not out.exists()


def test_missing_episodes_are_refused(contract_file: Path) -> None:
    out = contract_file.parent / "out"
    missing = contract_file.parent / "nonexist.npz"
    refused(
        ["scaffold", str(contract_file), "--out", str(out), "--episodes", str(missing)],
        f"--episodes: {missing} does not exist",
    )
    assert not out.exists()


def test_an_agent_that_cannot_start_is_bad_input(contract_file: Path) -> None:
    out = contract_file.parent / "out"
    not_executable = contract_file.parent / "agent.txt"
    not_executable.write_text("not a program\n")
    for command, reason in (
        (str(contract_file.parent / "no-such-agent"), "no-such-agent: not found"),
        ("no-such-agent-on-path --flag", "no-such-agent-on-path: not found"),
        (str(not_executable), "agent.txt: not executable"),
        ("agent 'unclosed", "does not split into a command"),
    ):
        refused(["scaffold", str(contract_file), "--out", str(out), "--agent", command], reason)
        assert not out.exists()


def test_an_agent_that_ran_and_failed_exits_1_keeping_the_generated_programs(
    contract_file: Path,
) -> None:
    out = contract_file.parent / "out"
    command = f"{sys.executable} -c 'import sys; sys.exit(3)'"
    result = runner.invoke(
        app, ["scaffold", str(contract_file), "--out", str(out), "--agent", command]
    )
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert flat("the agent exited with status 3; the generated programs are kept") in flat(
        result.output
    )
    assert sorted(p.name for p in out.iterdir()) == [
        "manifest.json",
        "reset.py",
        "selector.py",
        "verifier.py",
    ]


# parts robot catalogue --------------------------------------------------------------------------


def test_catalogue_refuses_other_schemes_and_a_refused_token_is_bad_input() -> None:
    from parts_cli.backends.sim import SimBackend
    from parts_cli.serve.robot_server import host_robot

    for url in ("http://127.0.0.1:1", "ws://127.0.0.1:1", "127.0.0.1:1"):
        refused(["robot", "catalogue", url, "--token", "x"], "expected remote://HOST:PORT")
    server, service = host_robot(lambda: SimBackend("lego_sort"), "tok")
    with server:
        url = f"remote://127.0.0.1:{server.port}"
        refused(["robot", "catalogue", url, "--token", "wrong"], "refused the token", "--token")
    service.close()


# parts base info --------------------------------------------------------------------------------


def test_base_info_names_each_bad_field_of_a_malformed_config(tmp_path: Path) -> None:
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    (checkpoint / "config.json").write_text(json.dumps({"chunk_size": "x", "task": 5}))
    (checkpoint / "weights.safetensors").write_bytes(b"")
    output = refused(
        ["base", "info", str(checkpoint)], "the base policy's configuration is damaged"
    )
    config = checkpoint / "config.json"
    lines = [line.strip() for line in output.splitlines()[1:] if line.strip()]
    assert f"{config}: task: Input should be a valid string" in lines
    assert f"{config}: chunk_size: Extra inputs are not permitted" in lines
    assert f"{config}: network: Field required" in lines
    assert all(line.startswith(f"{config}: ") for line in lines)
    assert "errors.pydantic.dev" not in output and "input_value" not in output


def test_names_in_messages_print_as_written(tmp_path: Path) -> None:
    """A flag's value is quoted verbatim: `mod:X:` is no emoji code, and brackets in a
    folder name are no markup (`[/x]` used to crash the error message itself)."""
    result = runner.invoke(app, ["robot", "serve", "--token", "t", "--backend", "nosuchmod:X"])
    assert result.exit_code == 2 and "--backend nosuchmod:X: cannot import" in result.output
    result = runner.invoke(app, ["eval", "--run", str(tmp_path / "[/x]")])
    assert result.exit_code == 2, result.output
    assert "[/x]:nosuchrunfolder" in flat(result.output) and "Traceback" not in result.output
    out = tmp_path / "schema[bold]:warning:.json"
    result = runner.invoke(app, ["contract", "schema", "--out", str(out)])
    assert result.exit_code == 0 and out.name in flat(result.output)


# addresses, counts and names that used to slip past the checks (stop 42's audit) -------------


@pytest.mark.parametrize("address", ["ws://127.0.0.1:abc", "ws://bad:99999", "ws://[::1"])
def test_a_malformed_policy_server_address_is_an_input_error(address: str) -> None:
    refused(
        ["eval", "--base-only", "--task", "lego_sort", "--episodes", "1", "--base-policy", address],
        f"not a server address: '{address}'",
    )


def test_a_malformed_robot_server_address_is_refused_before_the_token_is_asked_for(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("PARTS_ROBOT_TOKEN", raising=False)
    refused(["robot", "catalogue", "remote://[::1", "--token", "x"], "not a server address")
    refused(
        ["eval", "--base-only", "--task", "lego_sort", "--backend", "remote://h:99999"],
        "not a server address: 'remote://h:99999'",
    )


def test_a_schema_check_against_a_folder_or_a_binary_file_says_so(tmp_path: Path) -> None:
    refused(["contract", "schema", "--check", "--out", str(tmp_path)], "is a folder")
    binary = tmp_path / "schema.json"
    binary.write_bytes(b"{}\xff\xfe")
    refused(["contract", "docs", "--check", "--out", str(binary)], "is not UTF-8 text (byte 2)")
    assert binary.read_bytes() == b"{}\xff\xfe"


def test_counts_without_an_end_are_refused(tmp_path: Path) -> None:
    refused(["bench", "sim", "--steps", HUGE], "--steps")
    refused(["bench", "sim", "--episodes", "100000"], "less than or equal to 1000")
    refused(["dry-run", "--contract", CONTRACT, "--episodes", "100000000"], "--episodes")
    refused(
        ["dry-run", "--contract", CONTRACT, "--episode-seconds", "1e9"],
        "--episode-seconds: 1e+09 s is longer than lego_sort's deadline of 150 s",
    )
    refused(["dry-run", "--contract", CONTRACT, "--episode-seconds", "inf"], "not a finite number")


def test_a_method_named_twice_and_an_empty_run_name_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    refused(
        ["bench", "lego", "--methods", "parts,parts", "--out", str(out)],
        "--methods: parts named more than once",
    )
    assert not out.exists()
    runs = tmp_path / "runs"
    refused(
        ["train", "--contract", CONTRACT, "--run", "", "--budget", "1s", "--runs-dir", str(runs)],
        "--run: '' is not a usable run name",
    )
    assert nothing_in(runs)


def test_a_base_policy_config_of_another_format_or_chunking_names_its_file(
    tmp_path: Path,
) -> None:
    from parts_cli.policy.base import SHIPPED_CHECKPOINT

    for field, value, needle in (
        ("format", "v999", "'v999' is not 'parts.base_policy.v1'"),
        ("execute_steps", 100, "execute_steps E=100 exceeds the chunk size C=16"),
    ):
        folder = tmp_path / field
        shutil.copytree(SHIPPED_CHECKPOINT, folder)
        config = json.loads((folder / "config.json").read_text())
        config[field] = value
        (folder / "config.json").write_text(json.dumps(config))
        refused(["base", "info", str(folder)], f"{folder / 'config.json'}", needle)


def test_seed_lists_name_the_bad_part_and_the_repeated_seed() -> None:
    refused(["base", "eval", "--seeds", "1,a"], "'a' is not a seed")
    refused(["base", "eval", "--seeds", "1000,1001,1000"], "seed 1000 is given twice")
