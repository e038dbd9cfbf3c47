"""Full-task RL baselines at a matched budget, composed from the same runtime and learner.

The paper's full-task baselines (Sec. IV-B) train on the complete task with a terminal
label (on LEGO the progress score). Here they are PARTS's own machinery with a synthetic
"bottleneck" that is the whole episode:

    selector   fires at the episode's first step, once per episode (entry always holds)
    residual   active for the whole episode: `full-task` on every action coordinate of the
               robot (bounds 2 cm, 0.3 rad, and the contract's gripper bound), `full-task-masked`
               on the contract's own mask and bounds
    verifier   pending until the deadline (the motion budget is the episode) or the task is
               complete; then the terminal reward r = progress score in [0, 1] on the last
               step, and the label "success" (B+ of the BC term) when progress >= 0.7
    reset      none: the next episode starts from the task's initial state
    learner    the same chunk-level TD3+BC from its defaults (a contract's own learner
               section tunes its local attempts, not a whole episode), with
               gamma = 1 - 1/(steps per episode) so that the terminal reward reaches the
               episode's first chunks, as many gradient
               updates per episode as PARTS makes per budget (updates_per_attempt), and
               lambda_- = 2.5: failed episodes anchor the residual at zero (the base)

`dsrl` is DSRL (Wagenmaker et al., 2025), the paper's noise-steering baseline: the same
whole-episode bottleneck, but the actor's chunk U in [-1, 1]^(C x A) is not added to the
base's actions; it is the base's initial noise x_0 = NOISE_BOUND * U, and the robot executes
the chunk the frozen flow head generates from it, so every action is one the base policy can
produce. Its state is the base's z and the proprioception at the query (the base is queried
once with its own noise for z, then again from the chosen x_0). Its learner is the other
baselines' TD3+BC (DSRL itself uses SAC) with lambda_Q = 0.1: on lego_sort at 20 min of budget
(one seed each) lambda_Q 1 without the BC terms, as DSRL has none, reached progress 0.01,
lambda_Q 1, 0.3 and 0.1 with them 0.475, 0.54 and 0.69, against the base's 0.705; the untrained
actor (x_0 = 0 for every chunk) measures 0.795, so the less its critic moves it, the better
(docs/learner-experiments.md, "DSRL").

`rlt` is the paper's RLT protocol (Xu et al., 2026): one VLA-to-RL handoff per episode, at the
contract's own entry (the human-selected handoff), after which the residual acts on every action
coordinate (the full-task bounds) until the episode's deadline, with no handback to the base;
the same terminal progress reward, no reset, no restaging (an episode whose base never reaches
the handoff runs to its deadline on the base alone). A recurring bottleneck (the LEGO grasp)
cannot be expressed with one handoff, and is refused: there the paper runs RLT as full-task RL.

`expo-ft` is EXPO-FT (Dong et al., 2026): the `full-task` residual as its edit policy, and the
base policy's own network fine-tuned after every episode on the edited chunks the run recorded
(flow matching, `parts_cli.learner.backbone`); at each query the best of EXPO_CANDIDATES edited
samples of the base by its critic Q(s, A-bar, U) runs (`parts_cli.policy.edit_choice`). Its
checkpoints carry the fine-tuned base, which `parts eval` deploys with the residual and the
choice.

The budget is charged exactly as for PARTS (every policy step). A baseline run folder
has `baseline.json`; `parts eval` names it `full_task_rl`, `full_task_rl_masked`, `dsrl`, `rlt`
or `expo_ft`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from parts_cli.backends.protocol import Backend, Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.load import load_contracts
from parts_cli.contract.models import Contract
from parts_cli.contract.models import Learner as LearnerConfig
from parts_cli.errors import InputError
from parts_cli.evaluation.targets import BASELINE_FILE, SOURCE_CONTRACT, is_baseline_dir
from parts_cli.learner.backbone import BackboneSettings, attach_backbone, tunable_policy
from parts_cli.learner.online import OnlineTrainer, TrainConfig
from parts_cli.programs.interfaces import Judgement, ResetResult, Verdict
from parts_cli.replay import AttemptRecord, ReplayStore
from parts_cli.rollout.session import Session, open_session
from parts_cli.writes import write_atomic

BASELINES = {
    "full-task": "full_task_rl",
    "full-task-masked": "full_task_rl_masked",
    "dsrl": "dsrl",
    "rlt": "rlt",
    "expo-ft": "expo_ft",
}
DESCRIPTIONS = {
    "full-task": "the residual on every coordinate over the whole episode",
    "full-task-masked": "the residual on the contract's mask over the whole episode",
    "dsrl": "the base's noise steered over the whole episode",
    "rlt": "the residual on every coordinate from the contract's entry to the deadline",
    "expo-ft": "the residual on every coordinate over the whole episode, the base fine-tuned",
}
SUCCESS_PROGRESS = 0.7  # a terminal progress at least this counts as a success (BC's B+)
FULL_BOUNDS = {"m": 0.02, "rad": 0.3}  # full-task residual bounds per unit; gripper: the contract's
# Updates per episode so that the total matches PARTS's (~175 attempts x 32 per 20 min);
# lambda_- = lambda_+: with a terminal reward the replay holds few or no successful episodes,
# and with the default 0.1 the normalised Q term alone drifted the residual away from the base
# (measured: progress 0.0 against the base's 0.08 on lego_sort, bench of 2026-12-13).
BASELINE_LEARNER = {"updates_per_attempt": 600, "warmup_attempts": 1, "lambda_minus": 2.5}
# DSRL: x_0 = NOISE_BOUND * U, as its "action magnitude" bounds the latent action (the base
# itself draws x_0 ~ N(0, 1), 99.9% of it inside +-3.3).
NOISE_BOUND = 1.5
DSRL_LEARNER = {"lambda_q": 0.1}  # measured best of 1 (without BC), 1, 0.3 and 0.1 (above)
BACKBONE = BackboneSettings()  # EXPO-FT's fine-tuning of the base policy
# EXPO-FT: samples of the base per query, each edited, the best by Q run (EXPO's on-the-fly
# policy; recorded in baseline.json as `candidates`)
EXPO_CANDIDATES = 8


def check_kind(kind: str) -> str:
    if kind not in BASELINES:
        raise InputError(f"--baseline: {kind!r} is not a baseline (known: {', '.join(BASELINES)})")
    return BASELINES[kind]


def baseline_contract(kind: str, contract: Contract, spec: TaskSpec) -> Contract:
    """The synthetic whole-episode contract of baseline `kind`, built from a PARTS contract."""
    name = check_kind(kind)
    if kind == "rlt":
        check_single_handoff(contract)
    deadline = float(spec.deadline_s or 150.0)
    steps = deadline * spec.control_hz
    data = contract.model_dump(mode="json")
    if kind in ("full-task", "dsrl", "rlt", "expo-ft"):
        coordinates = [
            c for c in spec.actions if kind == "dsrl" or c.name.split(".")[0] in spec.arms
        ]  # DSRL's U is the base's noise: every coordinate of its action, in the task's order
        bounds = {
            c.name: contract.action.bounds.get(c.name, FULL_BOUNDS.get(c.unit, 0.5))
            for c in coordinates
        }
        data["action"] = {"mask": list(bounds), "bounds": bounds, "clip": {}, "smoothing": 0.0}
    # The learner's defaults, not the contract's own tuning (that is for its local attempts).
    learner = {
        **LearnerConfig().model_dump(),
        **learner_overrides(kind),
        "gamma": 1.0 - 1.0 / steps,
    }
    if kind != "rlt":  # RLT hands over at the contract's entry; the others at the first step
        data["entry"] = {"when": "task.time >= 0 s", "frames": 1}
    data.update(
        name=name,
        description=f"{name}: {DESCRIPTIONS[kind]}, terminal reward = progress",
        budget={"max_s": deadline},
        compose={"recurs": False},
        learner=learner,
        reset={"retry_in_place": False, "fallback": "restage"},
    )
    return Contract.model_validate(data)


def learner_overrides(kind: str) -> dict[str, float]:
    """What baseline `kind` changes of the learner's defaults (gamma aside)."""
    return {**BASELINE_LEARNER, **(DSRL_LEARNER if kind == "dsrl" else {})}


def check_single_handoff(contract: Contract) -> None:
    """RLT has one handoff per episode: a bottleneck that recurs cannot be its handoff."""
    if contract.compose.recurs:
        raise InputError(
            f"--baseline rlt: {contract.name} recurs (compose.recurs), and RLT hands over to RL"
            " once per episode, for the rest of it; for a recurring bottleneck the paper runs"
            " RLT as full-task RL: --baseline full-task"
        )


@dataclasses.dataclass
class EpisodeClock:
    """The robot time of the episode's first observation, as the selector saw it."""

    start: float | None = None

    def elapsed(self, obs: Observation) -> float:
        return 0.0 if self.start is None else float(obs.time) - self.start


class HandoffSelector:
    """RLT's handoff: the contract's entry (its frames counted), once per episode."""

    def __init__(self, contract: Contract, spec: TaskSpec, clock: EpisodeClock) -> None:
        from parts_cli.programs.selector import ContractSelector

        self.name = contract.name
        self.entry = ContractSelector(contract, spec)
        self.clock = clock
        self.handed_over = False

    def reset(self) -> None:
        self.entry.reset()
        self.clock.start = None
        self.handed_over = False

    def select(self, obs: Observation) -> str | None:
        if self.clock.start is None:
            self.clock.start = float(obs.time)
        if self.handed_over:
            return None
        name = self.entry.select(obs)
        self.handed_over = name is not None
        return name

    def attempt_ended(self, name: str, success: bool) -> None:
        pass

    def rearm(self, name: str) -> None:
        pass  # no handback: one RL phase per episode


class EpisodeStartSelector:
    """Activates the whole-episode bottleneck once, at the episode's first step."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.fired = False

    def reset(self) -> None:
        self.fired = False

    def select(self, obs: Observation) -> str | None:
        if self.fired:
            return None
        self.fired = True
        return self.name

    def attempt_ended(self, name: str, success: bool) -> None:
        pass

    def rearm(self, name: str) -> None:
        pass  # once per episode: the base finishes the episode after the verdict


class TerminalProgressVerifier:
    """Pending until the episode's last step or task completion; then the progress score.

    The attempt's last step is the deadline's: an attempt that begins late (RLT's handoff)
    runs for what is left of the episode by the `clock` its selector keeps (none: the attempt
    begins with the episode).
    """

    def __init__(
        self,
        backend: Backend,
        deadline_s: float,
        control_hz: float,
        clock: EpisodeClock | None = None,
        check_every: int = 30,
    ) -> None:
        self.backend = backend
        self.deadline_s, self.control_hz = deadline_s, control_hz
        self.clock = clock
        self.max_steps = max(1, round(deadline_s * control_hz))
        self.check_every = check_every
        self.last_progress = 0.0

    def start(self, obs: Observation) -> None:
        self.last_progress = 0.0
        elapsed = self.clock.elapsed(obs) if self.clock is not None else 0.0
        self.max_steps = max(1, round((self.deadline_s - elapsed) * self.control_hz))

    def verify(self, obs: Observation, steps: int) -> Judgement:
        complete = steps % self.check_every == 0 and self.backend.task_report().success
        if steps < self.max_steps and not complete:
            return Judgement(Verdict.PENDING)
        progress = float(self.backend.task_report().progress)
        self.last_progress = progress
        verdict = Verdict.SUCCESS if progress >= SUCCESS_PROGRESS else Verdict.FAILURE
        return Judgement(verdict, {"progress": progress}, f"terminal progress {progress:.2f}")


class NoReset:
    """Nothing to prepare: one attempt per episode, and the next episode resets the task."""

    def start(self, obs: Observation) -> None:
        pass

    def reset(
        self, backend: Backend, obs: Observation, success: bool, retries: int, entry_holds: bool
    ) -> ResetResult:
        return ResetResult(ok=True, action="none", message="full-task baseline: no reset")


def baseline_session(
    paths: Sequence[Path],
    backend: str = "sim",
    base_policy: str | None = None,
    seed: int = 0,
    program_paths: Any = None,
    robot_config: Path | None = None,
) -> Session:
    """A session over a baseline's synthetic contract file, with the baseline's programs."""
    session = open_session(list(paths), backend, base_policy, seed, robot_config=robot_config)
    return with_baseline_programs(session)


def with_baseline_programs(session: Session) -> Session:
    """Replace a synthetic contract's generated programs with the baseline's own."""
    (contract,) = session.contracts
    deadline = float(contract.budget.max_s or 150.0)
    steering = {}
    if contract.name == BASELINES["dsrl"]:
        steering[contract.name] = NOISE_BOUND
        check_steerable(session, contract)
    nominal_critics: set[str] = set()
    if contract.name == BASELINES["expo-ft"]:
        tunable_policy(session.base_policy)
        nominal_critics.add(contract.name)  # Q(s, A-bar, U) ranks the base's samples
    selector: Any = EpisodeStartSelector(contract.name)
    clock = None
    if contract.name == BASELINES["rlt"]:
        clock = EpisodeClock()
        selector = HandoffSelector(contract, session.spec, clock)
    hz = session.spec.control_hz
    verifier = TerminalProgressVerifier(session.backend, deadline, hz, clock)
    return dataclasses.replace(
        session,
        selector=selector,
        verifiers={contract.name: verifier},
        resets={contract.name: NoReset()},
        programs=None,
        noise_steering=steering,
        critic_sees_nominal=nominal_critics,
    )


def check_steerable(session: Session, contract: Contract) -> None:
    """DSRL's U must be the base's whole noise: one column per coordinate of its action."""
    if contract.action.mask != session.spec.action_names():
        raise InputError(
            f"{contract.name}: the noise-steering mask must be every action coordinate of "
            f"{session.spec.name} in order ({', '.join(session.spec.action_names())})"
        )
    if session.base_policy.action_dim != len(contract.action.mask):
        raise InputError(
            f"--baseline dsrl: the base policy's actions have {session.base_policy.action_dim} "
            f"coordinates, the task {len(contract.action.mask)}; its noise cannot be steered"
        )


class ProgressRewardStore:
    """The run's replay store, writing the terminal reward = progress into each attempt."""

    def __init__(self, store: ReplayStore, verifier: TerminalProgressVerifier) -> None:
        self.store = store
        self.verifier = verifier

    def write(self, record: AttemptRecord) -> int:
        record.rewards[:] = 0.0
        last_steps = int(record.steps[-1])
        record.rewards[-1, max(last_steps - 1, 0)] = self.verifier.last_progress  # r_T = progress
        record.meta["progress"] = self.verifier.last_progress
        return self.store.write(record)

    def load(self) -> list[AttemptRecord]:
        return self.store.load()

    def __len__(self) -> int:
        return len(self.store)


def attach_progress_reward(trainer: OnlineTrainer) -> OnlineTrainer:
    """Make the trainer record the terminal progress reward (composition on its stores)."""
    for name, store in list(trainer.stores.items()):
        verifier = trainer.session.verifiers[name]
        assert isinstance(verifier, TerminalProgressVerifier)
        trainer.stores[name] = ProgressRewardStore(store, verifier)  # type: ignore[arg-type,assignment]
    return trainer


def write_baseline_contract(
    kind: str, contract_path: Path, folder: Path, spec: TaskSpec | None = None
) -> Path:
    """The synthetic contract as a YAML file (what the run folder keeps as its contract).

    The source contract is fully checked against its task when `spec` is not given; the
    synthetic file is checked again when the run's session opens it.
    """
    if spec is None:
        from parts_cli.tasks import get_task_spec

        contract = load_contracts([contract_path])[0]
        spec = get_task_spec(contract.task)
    else:
        contract = Contract.model_validate(yaml.safe_load(Path(contract_path).read_text()))
    synthetic = baseline_contract(kind, contract, spec)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{synthetic.name}.yaml"
    text = yaml.safe_dump(synthetic.model_dump(mode="json", exclude_none=True), sort_keys=False)
    write_atomic(path, text)  # bench jobs of several seeds write the same file side by side
    return path


def start_baseline_run(
    kind: str,
    contract_path: Path,
    config: TrainConfig,
    runs_root: Path,
    name: str | None,
    session_factory: Any = None,
    spec: TaskSpec | None = None,
) -> OnlineTrainer:
    """A new baseline run folder (its synthetic contract, baseline.json) and its trainer."""
    from parts_cli.learner.train import start_run

    check_kind(kind)
    staging = runs_root / ".baselines"
    path = write_baseline_contract(kind, contract_path, staging, spec)
    config = config.model_copy(update={"contracts": [str(path)]})
    if kind == "rlt":  # full-task episodes only: never restaged to the handoff for practice
        config = config.model_copy(update={"approach_timeout_s": None})
    if "checkpoint_every" not in config.model_fields_set:  # one attempt is a whole episode
        config = config.model_copy(update={"checkpoint_every": 1})
    record = {"kind": kind, "name": BASELINES[kind], "source_contract": str(contract_path),
              "success_progress": SUCCESS_PROGRESS, "learner_overrides": learner_overrides(kind)}  # fmt: skip
    if kind == "dsrl":
        record["noise_bound"] = NOISE_BOUND
    if kind == "expo-ft":
        record["backbone"] = BACKBONE.to_json()
        record["candidates"] = EXPO_CANDIDATES
    # baseline.json is written before config.json: a folder killed while being set up is no
    # run at all, never one that resumes as PARTS.
    factory = session_factory or baseline_session
    # The source contract travels with the run: `parts eval --run` of baselines alone runs the
    # base passively on it (its attempts counted), wherever the command is run from.
    files = {BASELINE_FILE: record, SOURCE_CONTRACT: Path(contract_path).read_text()}
    trainer = start_run(config, runs_root, name, session_factory=factory, extra_files=files)
    if kind == "expo-ft":
        attach_backbone(trainer, BACKBONE, EXPO_CANDIDATES)
    return attach_progress_reward(trainer)


def resume_baseline_run(
    runs_root: Path, run: str | None, budget_s: float | None, session_factory: Any = None
) -> OnlineTrainer:
    """Continue a baseline run (what `parts train --resume` calls when baseline.json is there)."""
    from parts_cli.evaluation.targets import baseline_field, expo_candidates
    from parts_cli.learner.train import resume_run
    from parts_cli.runs import resolve_run

    run_dir = resolve_run(runs_root, run)
    if not is_baseline_dir(run_dir):
        raise InputError(f"{run_dir} is not a baseline run (no {BASELINE_FILE})")
    kind = str(baseline_field(run_dir, "kind"))
    check_kind(kind)
    candidates = expo_candidates(run_dir) if kind == "expo-ft" else None
    if kind == "expo-ft" and candidates is None:  # before anything is opened or locked
        raise InputError(_EXPO_BEFORE_CHOICE.format(run_dir=run_dir))
    trainer = resume_run(
        runs_root, str(run_dir), budget_s, session_factory=session_factory or baseline_session
    )
    if candidates is not None:
        attach_backbone(trainer, BACKBONE, candidates)
    return attach_progress_reward(trainer)


_EXPO_BEFORE_CHOICE = (
    "{run_dir}: an EXPO-FT run made before EXPO's choice among the base's samples by Q (no "
    "'candidates' in its baseline.json; its critic does not see the nominal chunk), which this "
    "version does not train on; `parts eval --run` still deploys it as it was trained: start a "
    "new run to train"
)
