"""The MuJoCo sim of cable_insert: socket physics, the demonstrator on both routers, stages,
restaging, signals, the simulated human, the Gymnasium env and recorded demonstrations."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from parts_cli.backends.protocol import Backend, Human, TaskReport
from parts_cli.backends.sim import SimBackend, SimConfig, make_sim_backend
from parts_cli.backends.sim.arm import ACTION_HIGH, ACTION_LOW
from parts_cli.backends.sim.cable import (
    CARRY_Z,
    CLEARANCE,
    COLLAR_TOP,
    PERCEPTION_NOISE,
    POLICY_FIELDS,
    PORT_RGB,
    RESTAGE_HANDOVER,
    RESTAGE_SCRIPT_S,
    SEATED_DEPTH,
    TEST_PORT_SHIFT,
    CableConfig,
    CableSimBackend,
    CableTracker,
    PlugState,
    half_turn,
    port_pixels,
)
from parts_cli.backends.sim.cable_demonstrator import CableDemoConfig, CableDemonstrator, CablePhase
from parts_cli.backends.sim.config import CONTROL_HZ
from parts_cli.backends.sim.seeds import SEED_RANGES
from parts_cli.errors import InputError
from parts_cli.tasks import get_task_spec

DEMO_SEEDS = range(6)  # demonstration seeds
MISS = 1.5 * CLEARANCE + 0.002  # off the port along the router's x axis: onto the collar


@pytest.fixture(scope="module")
def sims() -> Iterator[dict[str, CableSimBackend]]:
    """One backend per router model, without wrist evidence."""
    backends = {
        router: CableSimBackend("cable_insert", CableConfig(router=router, evidence=False))  # type: ignore[arg-type]
        for router in ("demo", "test")
    }
    yield backends
    for backend in backends.values():
        backend.close()


@pytest.fixture(scope="module")
def sim(sims: dict[str, CableSimBackend]) -> CableSimBackend:
    return sims["test"]


# -- driving the hand -------------------------------------------------------------------------
def _grip_over_port(sim: CableSimBackend, seed: int) -> None:
    """The episode of `seed` with the connector put in the closed gripper over the port."""
    sim.reset(seed)
    sim.hold_plug_over_port(np.random.default_rng(seed))


def _router_x(sim: CableSimBackend) -> np.ndarray:
    yaw = float(sim.layout.dest[2])
    return np.array([np.cos(yaw), np.sin(yaw)])


def _carry_and_push(
    sim: CableSimBackend, seed: int, off: float
) -> tuple[list[PlugState], list[float]]:
    """From the operator's grip over the port (`hold_plug_over_port`), carry the connector so that its bottom centre is
    `off` along the router's own x axis from the true port, 5 mm above the mouth, turned to the
    router's yaw; then lower the hand at the demonstrator's insertion speed to a target 7 mm
    past seated. Absolute ee targets through `step`: (the states, `right.wrench.fz`) while
    pushing."""
    _grip_over_port(sim, seed)
    goal = sim.layout.port("dest") + off * _router_x(sim)
    ee_yaw = float(sim.reading.yaw[0])
    yaw = ee_yaw + half_turn(float(sim.layout.dest[2]) - ee_yaw)
    grip = sim.reading.ee[0, :2] - sim.state.tip[:2]  # the grip's planar offset, carried along
    mouth_z = float(sim.reading.ee[0, 2] - (sim.state.bottom - COLLAR_TOP))  # bottom at the mouth
    z = mouth_z + 0.005
    for _ in range(45):
        sim.step(np.array([*(goal + grip), z, yaw, 0.0]))
    state = sim.state
    assert state.held(0) and not state.seated
    assert np.hypot(*(state.tip[:2] - goal)) < 5e-4
    assert state.bottom - COLLAR_TOP == pytest.approx(0.005, abs=0.001)
    states, fz = [], []
    for _ in range(60):
        z = max(mouth_z - SEATED_DEPTH - 0.007, z - 0.025 / CONTROL_HZ)
        obs = sim.step(np.array([*(goal + grip), z, yaw, 0.0]))
        states.append(sim.state)
        fz.append(obs.signals["right.wrench.fz"])
    return states, fz


def _release(sim: CableSimBackend) -> PlugState:
    """Open the gripper, rise 5 cm and wait 1 s: the connector's state then."""
    action = sim.hold_command()
    action[4] = 1.0
    for _ in range(20):
        sim.step(action)
    action[2] += 0.05
    for _ in range(30):
        sim.step(action)
    assert not sim.state.held(0)
    return sim.state


# -- physics ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("router", "seed"), [("test", 2000), ("test", 2001), ("demo", 2002)])
def test_a_connector_pushed_down_over_the_port_seats_and_stays_seated(
    sims: dict[str, CableSimBackend], router: str, seed: int
) -> None:
    sim = sims[router]
    states, _ = _carry_and_push(sim, seed, 0.0)
    pushed = states[-1]
    assert pushed.seated and pushed.depth >= SEATED_DEPTH and pushed.held(0)
    assert sim.ground_truth("insert", "right") is False  # seated, not yet let go
    released = _release(sim)
    assert released.seated and released.depth >= SEATED_DEPTH and released.upright
    assert np.hypot(*released.offset) <= CLEARANCE
    assert sim.ground_truth("insert", "right") is True
    report = sim.task_report()
    assert report.success and report.progress == 1.0 and report.stages["insert"] == (1, 1)


@pytest.mark.parametrize(("seed", "sign"), [(2000, 1.0), (2001, -1.0), (2003, 1.0)])
def test_a_connector_pushed_down_beside_the_port_lands_on_the_collar(
    sim: CableSimBackend, seed: int, sign: float
) -> None:
    states, fz = _carry_and_push(sim, seed, sign * MISS)
    assert not any(s.seated for s in states)
    assert max(s.depth for s in states) < SEATED_DEPTH
    assert min(s.bottom for s in states) > COLLAR_TOP - 0.003  # stopped at the mouth
    assert max(fz) > 0.5  # the collar pushes back on the held connector
    released = _release(sim)
    assert not released.seated
    assert sim.ground_truth("insert", "right") is False
    assert not sim.task_report().success


def test_lower_until_contact_stops_on_the_collar_with_the_held_connector(
    sim: CableSimBackend,
) -> None:
    """The held connector touching the router is contact below; its own pads are not."""
    _grip_over_port(sim, 2004)
    goal = sim.layout.port("dest") + MISS * _router_x(sim)
    ee = sim.reading.ee[0]
    x, y = goal + ee[:2] - sim.state.tip[:2]
    assert sim.primitive("move_ee_to", "right", 60, x=float(x), y=float(y), z=float(ee[2])).ok
    assert sim.state.held(0)
    result = sim.primitive("lower_until_contact", "right", 120, z=0.0)
    assert result.ok and result.message == "contact"
    assert sim.state.bottom == pytest.approx(COLLAR_TOP, abs=0.002)
    assert sim.reading.ee[0, 2] > 0.03  # far above the height asked for


# -- the demonstrator on both routers ----------------------------------------------------------
@dataclass
class Episodes:
    reports: dict[int, TaskReport] = field(default_factory=dict)
    stages: set[tuple[tuple[int, int], ...]] = field(default_factory=set)  # every step's
    aims: dict[int, tuple[float, float]] = field(default_factory=dict)  # at the first insert
    shifts: dict[int, float] = field(default_factory=dict)


def _run(sim: CableSimBackend, seeds: range) -> Episodes:
    """The demonstrator on `seeds` as `demos` records them, checking every step's report."""
    out = Episodes()
    for seed in seeds:
        sim.reset(seed)
        demonstrator = CableDemonstrator(sim, CableDemoConfig(), seed=seed)
        while sim.data.time < sim.config.deadline_s - 1e-9 and sim.tracker.completion_s is None:
            sim.step(demonstrator.perturb(demonstrator.act()))
            report = sim.task_report()
            stages = report.stages
            assert set(stages) == {"unplug", "transport", "insert"}
            assert all(trials == 1 for _, trials in stages.values())  # per episode
            # each stage holds only where the one before it did (a seated connector was carried)
            assert stages["unplug"][0] >= stages["transport"][0] >= stages["insert"][0]
            assert report.progress == (stages["unplug"][0] + stages["insert"][0]) / 2
            assert report.success == (stages["insert"][0] == 1)
            out.stages.add(tuple(stages.values()))
            if demonstrator.phase == CablePhase.INSERT and seed not in out.aims:
                tip = sim.state.tip[:2]
                out.aims[seed] = (
                    float(np.hypot(*(tip - sim.layout.perceived_dest))),
                    float(np.hypot(*(tip - sim.layout.port("dest")))),
                )
        out.reports[seed] = sim.task_report()
        out.shifts[seed] = sim.layout.port_shift
    return out


@pytest.fixture(scope="module")
def episodes(sims: dict[str, CableSimBackend]) -> dict[str, Episodes]:
    return {router: _run(sims[router], DEMO_SEEDS) for router in ("demo", "test")}


def test_the_demonstrator_solves_the_demo_router(episodes: dict[str, Episodes]) -> None:
    reports = episodes["demo"].reports.values()
    solved = [r for r in reports if r.success and r.progress == 1.0]
    assert len(solved) >= 5
    assert all(r.completion_s is not None and r.completion_s < 30.0 for r in solved)


def test_the_same_demonstrator_misses_the_test_routers_shifted_port(
    episodes: dict[str, Episodes],
) -> None:
    """It aims at the perceived port (the case centre): with the test router's port off it,
    insertion fails more often, and every failure is an insertion one."""
    demo, test = episodes["demo"], episodes["test"]
    solved = {router: sum(r.success for r in e.reports.values()) for router, e in episodes.items()}
    assert solved["test"] < solved["demo"]
    for report in test.reports.values():
        if not report.success:
            assert report.stages == {"unplug": (1, 1), "transport": (1, 1), "insert": (0, 1)}
    for seed in DEMO_SEEDS:
        to_perceived, _ = demo.aims[seed]
        assert to_perceived < 0.002
        to_perceived, to_port = test.aims[seed]
        assert to_perceived < 0.002 and to_port > test.shifts[seed] - 0.002


def test_stages_are_per_episode_and_progress_is_their_fraction(
    sim: CableSimBackend, episodes: dict[str, Episodes]
) -> None:
    sim.reset(7)
    report = sim.task_report()
    assert report.stages == {"unplug": (0, 1), "transport": (0, 1), "insert": (0, 1)}
    assert report.progress == 0.0 and not report.success and report.completion_s is None
    # every step of every episode passed the checks in `_run`; all four levels were reached
    seen = episodes["demo"].stages | episodes["test"].stages
    assert {
        ((0, 1), (0, 1), (0, 1)),
        ((1, 1), (0, 1), (0, 1)),
        ((1, 1), (1, 1), (0, 1)),
        ((1, 1), (1, 1), (1, 1)),
    } <= seen
    failed = [r for r in episodes["test"].reports.values() if not r.success]
    assert failed and all(r.progress == 0.5 for r in failed)  # unplugged, not inserted


# -- the routers ------------------------------------------------------------------------------
def _geom_xy(sim: CableSimBackend, name: str) -> np.ndarray:
    return sim.data.geom(name).xpos[:2].copy()


@pytest.mark.parametrize("router", ["demo", "test"])
def test_the_test_routers_port_is_off_the_case_centre_along_its_yaw(
    sims: dict[str, CableSimBackend], router: str
) -> None:
    sim = sims[router]
    shifts = []
    for seed in range(1000, 1008):
        sim.reset(seed)
        layout = sim.layout
        socket = np.mean([_geom_xy(sim, f"dest_collar{k}") for k in range(4)], axis=0)
        case = _geom_xy(sim, "dest_case")
        np.testing.assert_allclose(socket, layout.port("dest"), atol=1e-9)
        np.testing.assert_allclose(case, layout.dest[:2], atol=1e-9)
        assert np.hypot(*(layout.perceived_dest - case)) < 5 * PERCEPTION_NOISE
        shift = socket - case
        yaw = float(layout.dest[2])
        along = float(shift @ [np.cos(yaw), np.sin(yaw)])
        across = float(shift @ [-np.sin(yaw), np.cos(yaw)])
        assert along == pytest.approx(layout.port_shift, abs=1e-9)
        assert across == pytest.approx(0.0, abs=1e-9)
        shifts.append(layout.port_shift)
        # the source router's socket is at its case's centre on both models
        source = np.mean([_geom_xy(sim, f"source_collar{k}") for k in range(4)], axis=0)
        np.testing.assert_allclose(source, _geom_xy(sim, "source_case"), atol=1e-9)
    if router == "demo":
        assert shifts == [0.0] * len(shifts)
    else:
        assert all(TEST_PORT_SHIFT[0] <= s <= TEST_PORT_SHIFT[1] for s in shifts)
        assert len(set(shifts)) == len(shifts)  # drawn per episode


# -- restaging --------------------------------------------------------------------------------
def test_restage_hands_over_a_carry_short_of_the_port_and_the_wrist_sees_it() -> None:
    sim = CableSimBackend("cable_insert", CableConfig(router="test", evidence=True))
    obs = sim.reset(1000)
    assert obs.signals["wrist.port_visible"] == 0.0  # from home the collar is out of view
    deadline = sim.config.deadline_s
    clock = [sim.robot_time()]
    for seed in (2001, 2002):
        obs = sim.restage("insert", seed)
        clock.append(sim.robot_time())
        # the scripted carry ran on the robot clock: it goes on, by about a carry's time
        assert 2.0 < clock[-1] - clock[-2] < RESTAGE_SCRIPT_S
        state = sim.state
        assert state.held(0) and not state.seated and not state.in_source
        # still carrying, at the carry's height, a little short of the perceived port
        assert -0.006 <= float(sim.reading.ee[0, 2]) - CARRY_Z <= 0.025  # (perturbed upward)
        assert state.bottom > COLLAR_TOP + 0.03
        short = float(np.hypot(*(state.tip[:2] - sim.layout.perceived_dest)))
        assert short <= RESTAGE_HANDOVER[1] + 1e-9
        assert float(np.hypot(*sim.data.qvel[sim.scene.plug_qvel : sim.scene.plug_qvel + 2])) > 0.01
        assert 2.0 < obs.info["episode_time"] < RESTAGE_SCRIPT_S
        assert obs.policy_input is not None
        left = obs.policy_input[POLICY_FIELDS.index("time.left")]
        assert left == pytest.approx(1.0 - obs.info["episode_time"] / deadline, abs=1e-6)
        assert obs.policy_input[POLICY_FIELDS.index("plug.held")] == 1.0
        assert obs.policy_input[POLICY_FIELDS.index("plug.unplugged")] == 1.0
        stages = sim.task_report().stages
        assert stages["unplug"] == (1, 1)  # unplugged and carrying
        for _ in range(4):
            obs = sim.step(sim.hold_command())
            clock.append(sim.robot_time())
        assert obs.signals["wrist.port_visible"] == 1.0
        assert clock[-5] <= obs.signal_times["wrist.port_visible"] <= obs.time
        assert sim.state.held(0)  # the grip holds
    assert all(b > a for a, b in zip(clock, clock[1:], strict=False))  # never back in time
    with pytest.raises(InputError, match="unknown subtask"):
        sim.restage("grasp", 2000)
    with pytest.raises(InputError, match="not supported"):
        sim.restage("unplug", 2000)
    with pytest.raises(InputError, match="impossible seed"):
        sim.restage("insert", -1)
    sim.close()


def test_port_pixels_counts_the_collars_colour() -> None:
    yellow = np.zeros((8, 8, 3), dtype=np.uint8)
    yellow[:] = (np.array(PORT_RGB) * 255).astype(np.uint8)
    grey = np.full((8, 8, 3), 128, dtype=np.uint8)
    half = np.concatenate([yellow[:4], grey[:4]])
    assert port_pixels(yellow) == 1.0 and port_pixels(grey) == 0.0
    assert port_pixels(half) == pytest.approx(0.5)


# -- signals ----------------------------------------------------------------------------------
def test_observe_publishes_the_task_catalogue_with_capture_times(sim: CableSimBackend) -> None:
    assert isinstance(sim, Backend) and isinstance(sim.human, Human)
    obs = sim.reset(1001)
    spec = get_task_spec("cable_insert")
    expected = {f"right.{s.name}" if s.per_arm else s.name for s in spec.signals}
    assert set(obs.signals) == expected == set(obs.signal_times)
    for _ in range(10):
        obs = sim.step(sim.hold_command())
    assert all(np.isfinite(v) for v in obs.signals.values())
    for name, time in obs.signal_times.items():
        # without evidence the wrist signal was never captured (-1, as in lego_sort)
        assert time == (-1.0 if name.startswith("wrist.") else obs.time)
    assert obs.time == pytest.approx(10 / CONTROL_HZ, abs=1e-9)
    assert obs.proprio.shape == (6,) and obs.proprio.dtype == np.float32
    assert obs.policy_input is not None and obs.policy_input.dtype == np.float32
    assert obs.policy_input.shape == (len(POLICY_FIELDS),) == (17,)
    assert obs.signals["right.ee.z"] == pytest.approx(sim.reading.ee[0, 2])
    assert obs.signals["plug.held"] == 0.0 and obs.signals["task.unplugged"] == 0.0


def test_wrench_fz_is_zero_at_rest_and_grows_on_the_collar(sim: CableSimBackend) -> None:
    sim.reset(1002)
    at_rest = [sim.step(sim.hold_command()).signals["right.wrench.fz"] for _ in range(10)]
    assert max(abs(f) for f in at_rest) < 1e-6
    _grip_over_port(sim, 2005)
    in_air = [sim.step(sim.hold_command()).signals["right.wrench.fz"] for _ in range(10)]
    assert max(abs(f) for f in in_air) < 0.05  # the connector's own weight is in the grip
    states, fz = _carry_and_push(sim, 2005, MISS)
    pressed = [f for f, s in zip(fz, states, strict=True) if s.held(0)]
    assert max(pressed) > 0.5 and max(pressed) > 10 * max(abs(f) for f in in_air)


# -- the simulated human ----------------------------------------------------------------------
def test_human_labels_from_truth_and_flips_with_error_rate_one() -> None:
    honest = CableSimBackend("cable_insert", CableConfig(evidence=False))
    liar = CableSimBackend("cable_insert", CableConfig(evidence=False), human_error_rate=1.0)
    for backend in (honest, liar):
        backend.reset(1003)
    assert honest.human.label("insert", {"arm": "right"}) is False
    assert liar.human.label("insert", {"arm": "right"}) is True
    _carry_and_push(honest, 2006, 0.0)
    _release(honest)
    assert honest.ground_truth("insert", "right") is True
    assert honest.human.label("insert", {"arm": "right"}) is True
    assert honest.human.label("insert", {}) is True  # the first arm by default
    assert honest.human.labels == 3
    with pytest.raises(InputError, match="error rate"):
        CableSimBackend("cable_insert", CableConfig(evidence=False), human_error_rate=1.5)
    for backend in (honest, liar):
        backend.close()


def test_restore_scene_puts_the_connector_back_in_the_gripper(sim: CableSimBackend) -> None:
    _carry_and_push(sim, 2007, 0.0)
    _release(sim)
    assert sim.state.seated and not sim.state.held(0)
    assert sim.human.restore_scene("insert", "seated") is True
    state = sim.state
    assert state.held(0) and not state.seated and state.bottom > COLLAR_TOP
    assert np.hypot(*(state.tip[:2] - sim.layout.perceived_dest)) < 0.01
    assert sim.ground_truth("insert", "right") is False
    for _ in range(30):  # the hold command keeps it in the closed gripper
        sim.step(sim.hold_command())
    assert sim.state.held(0) and sim.state.bottom > COLLAR_TOP
    assert sim.hold_command()[4] == 0.0


def test_the_operators_placements_depend_on_the_episode_not_on_earlier_ones(
    sim: CableSimBackend,
) -> None:
    """The same episode gives the same placement whatever the operator did before it: held-out
    attempts after a training run are those of a fresh session."""

    def placed(backend: CableSimBackend, seed: int, restaged: bool) -> np.ndarray:
        backend.restage("insert", seed) if restaged else backend.reset(seed)
        backend.human.restore_scene("insert", "failed")
        return np.concatenate([backend.state.tip, [backend.state.yaw]])

    fresh = CableSimBackend("cable_insert", CableConfig(evidence=False))
    try:
        for restaged in (False, True):
            alone = placed(fresh, 3001, restaged)
            for seed in (3002, 3003):  # an operator who has already placed it on other episodes
                placed(sim, seed, restaged)
            np.testing.assert_array_equal(placed(sim, 3001, restaged), alone)
        assert not np.array_equal(placed(sim, 3001, False), placed(sim, 3002, False))
    finally:
        fresh.close()


# -- input guards -----------------------------------------------------------------------------
def test_nan_actions_hold_the_last_command_and_bad_shapes_are_input_errors(
    sim: CableSimBackend,
) -> None:
    sim.reset(1004)
    action = sim.hold_command()
    action[:3] += [0.02, -0.01, 0.03]
    sim.step(action)
    before = sim.hold_command()
    np.testing.assert_array_equal(before, action)
    for bad in (np.full(5, np.nan), np.array([0.0, 0.0, np.nan, 0.0, 1.0]), np.full(5, np.inf)):
        obs = sim.step(bad)
        np.testing.assert_array_equal(sim.hold_command(), before)
        assert obs.policy_input is not None and np.isfinite(obs.policy_input).all()
        assert np.isfinite(sim.data.qpos).all() and np.isfinite(sim.data.mocap_pos).all()
    for shape in ((3,), (1, 5), (10,)):
        with pytest.raises(InputError, match="shape"):
            sim.step(np.zeros(shape))
    with pytest.raises(InputError, match="impossible seed"):
        sim.reset(-1)
    with pytest.raises(InputError, match="unknown arm"):
        sim.ground_truth("insert", "left")
    with pytest.raises(InputError, match="unknown subtask"):
        sim.ground_truth("grasp", "right")


def test_reset_is_deterministic_by_seed(sim: CableSimBackend) -> None:
    runs = []
    for _ in range(2):
        sim.reset(1005)
        demonstrator = CableDemonstrator(sim, CableDemoConfig(perturb_rate=1.0), seed=3)
        rows = [sim.step(demonstrator.perturb(demonstrator.act())).policy_input for _ in range(90)]
        runs.append(np.stack(rows))  # type: ignore[arg-type]
    np.testing.assert_array_equal(runs[0], runs[1])


def test_make_sim_backend_builds_each_tasks_backend() -> None:
    cable = make_sim_backend("cable_insert", CableConfig(router="demo", evidence=False))
    assert isinstance(cable, CableSimBackend) and cable.config.router == "demo"
    cable.close()
    lego = make_sim_backend("lego_sort", SimConfig(evidence=False))
    assert isinstance(lego, SimBackend)
    lego.close()
    with pytest.raises(InputError, match="runs cable_insert"):
        CableSimBackend("lego_sort")


# -- the Gymnasium env ------------------------------------------------------------------------
def test_the_gym_env_passes_check_env_and_renders() -> None:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.utils.env_checker import check_env

    from parts_cli.envs import CABLE_INSERT_ID, CableInsertEnv

    env = gym.make(CABLE_INSERT_ID, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails, except the physical units
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        check_env(env.unwrapped)
    observations, actions = env.observation_space, env.action_space
    assert isinstance(observations, spaces.Dict) and isinstance(actions, spaces.Box)
    assert observations["policy_input"].shape == (len(POLICY_FIELDS),)
    np.testing.assert_allclose(actions.low, ACTION_LOW, atol=1e-4)  # the arm's command ranges
    np.testing.assert_allclose(actions.high, ACTION_HIGH, atol=1e-4)
    env.close()
    env = gym.make(CABLE_INSERT_ID, render_mode="rgb_array", width=96, height=64, router="demo")
    assert env.unwrapped.backend.config.router == "demo"  # type: ignore[attr-defined]
    obs, info = env.reset()
    assert info["seed"] in SEED_RANGES["training"] and env.observation_space.contains(obs)
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()
    with pytest.raises(ValueError, match="render_mode 'bogus'"):
        CableInsertEnv(render_mode="bogus")


def test_the_gym_env_rewards_progress_and_ends_at_success_or_the_deadline() -> None:
    from parts_cli.envs import CableInsertEnv

    env = CableInsertEnv(router="demo")
    backend = env.backend
    env.reset(seed=0)
    demonstrator = CableDemonstrator(backend, CableDemoConfig(), seed=0)
    rewards, terminated, truncated = [], False, False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(demonstrator.act().astype(np.float32))
        rewards.append(reward)
    assert terminated and not truncated and info["progress"] == 1.0
    assert sum(rewards) == pytest.approx(1.0)
    assert sorted(r for r in rewards if r) == pytest.approx([1 / 2] * 2)
    env.reset(seed=1)
    hold = backend.hold_command().astype(np.float32)
    steps = int(round(backend.config.deadline_s * CONTROL_HZ))
    for step in range(1, steps + 1):
        _, reward, terminated, truncated, _ = env.step(hold)
        assert reward == 0.0 and not terminated and truncated == (step == steps)
    env.close()


# -- demonstrations ---------------------------------------------------------------------------
def test_demos_records_cable_insert_episodes(tmp_path: Path) -> None:
    from parts_cli.demos import demos, read_demos

    out = tmp_path / "d"
    meta = demos(out, episodes=2, task="cable_insert", deadline_s=20)
    meta_read, episodes = read_demos(out)
    assert meta_read == meta and meta["task"] == "cable_insert" and meta["router"] == "demo"
    assert len(meta["policy_input_layout"]) == len(POLICY_FIELDS) == 17
    assert meta["phase_names"] == [p.value for p in CablePhase]
    assert len(episodes) == 2
    for episode, record in zip(episodes, meta["episodes"], strict=True):
        steps = len(episode.time)
        assert steps == record["steps"] > 0 and steps <= 20 * CONTROL_HZ
        assert episode.policy_input.shape == (steps, 17)
        assert episode.actions.shape == (steps, 5) and episode.proprio.shape == (steps, 6)
        assert episode.phase.shape == (steps,) and np.all(np.diff(episode.time) > 0)
        assert record["success"] and record["progress"] == 1.0  # the demo router is solved


def test_a_base_policy_of_the_other_task_is_refused() -> None:
    """Both tasks name the same five actions; the checkpoint's task tells them apart."""
    from parts_cli.policy.base import SHIPPED_CHECKPOINTS, load_base_policy

    spec = get_task_spec("cable_insert")
    with pytest.raises(InputError, match="trained for task 'lego_sort', not 'cable_insert'"):
        load_base_policy(SHIPPED_CHECKPOINTS["lego_sort"], spec)
    policy = load_base_policy(None, spec)  # the shipped one of the task
    assert policy.config.task == "cable_insert"


def test_base_eval_names_the_router_with_router_or_brick_size(tmp_path: Path) -> None:
    """`--router` is `--brick-size` under the cable task's own word; both give the same episode."""
    import json

    from typer.testing import CliRunner

    from parts_cli.cli.app import app

    runner = CliRunner()
    figures = []
    for flag in ("--router", "--brick-size"):
        out = tmp_path / f"{flag.strip('-')}.json"
        args = ["base", "eval", "--task", "cable_insert", flag, "demo", "--seeds", "1000"]
        result = runner.invoke(app, [*args, "--json", str(out)])
        assert result.exit_code == 0, result.output
        assert "demo router" in " ".join(result.output.split())
        timings = ("wall_s", "infer_ms_median")  # the rest is a function of the seed
        figures.append({k: v for k, v in json.loads(out.read_text()).items() if k not in timings})
    assert figures[0] == figures[1]
    bad = runner.invoke(app, ["base", "eval", "--task", "cable_insert", "--router", "shifted"])
    assert bad.exit_code == 2 and "--brick-size/--router: 'shifted'" in bad.output


def test_the_stages_stay_as_the_deadline_found_them() -> None:
    """A training attempt may run past the deadline: a connector seated and let go after it
    earns nothing, and the deadline's own step (its clock a hair under) still counts."""

    @dataclass
    class Plug:
        holding: bool
        in_source: bool = False
        bottom: float = COLLAR_TOP + 0.02
        offset: tuple[float, float] = (0.0, 0.0)
        seated: bool = False

        def held(self, arm: int) -> bool:
            return self.holding

    carried = Plug(holding=True)
    inserted = Plug(holding=False, seated=True)
    tracker = CableTracker(deadline_s=1.0)
    tracker.update(0.5, carried)  # unplugged, and near the port
    tracker.update(0.9999999999999971, carried)
    tracker.update(1.0 + 1 / 30, inserted)
    report = tracker.report()
    assert report.progress == 0.5 and not report.success and report.stages["insert"] == (0, 1)
    on_time = CableTracker(deadline_s=1.0)
    on_time.update(0.5, carried)
    on_time.update(0.9999999999999971, inserted)
    assert on_time.report().success and on_time.report().progress == 1.0
