"""The simulated human: labels from ground truth (optionally wrong) and scene restoration."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from parts_cli.backends.sim.bricks import free_positions

if TYPE_CHECKING:
    from parts_cli.backends.sim.backend import SimBackend
    from parts_cli.backends.sim.cable import CableSimBackend


class _GroundTruthLabeller:
    """Stands in for a person: `label` reads the simulator's truth, flipped with `error_rate`."""

    def __init__(self, backend: Any, error_rate: float = 0.0, seed: int = 0) -> None:
        if not 0.0 <= error_rate <= 1.0:
            from parts_cli.errors import InputError

            raise InputError(f"human error rate {error_rate} is not in [0, 1]")
        self.backend = backend
        self.error_rate = error_rate
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.labels = 0
        self.restores = 0

    def begin_episode(self, episode_seed: int, restaged: bool = False) -> None:
        """The backend started the episode of `episode_seed` (or restaged an entry from it): from
        here on the person's draws (restorations, label errors) are a function of that episode,
        not of what came before it, so held-out episodes after a training run are the episodes
        of a fresh session."""
        self.rng = np.random.default_rng((self.seed, episode_seed, int(restaged)))

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        """Whether the attempt succeeded: ground truth now (the backend's: a brick lifted and
        held, a connector seated and let go)."""
        arm = str(evidence.get("arm", self.backend.arms.names[0]))
        truth = bool(self.backend.ground_truth(subtask, arm))
        self.labels += 1
        if self.error_rate and self.rng.random() < self.error_rate:
            return not truth
        return truth


class SimulatedHuman(_GroundTruthLabeller):
    """The simulated person of `lego_sort`: ground-truth labels, and bricks put back."""

    backend: SimBackend

    def restore_scene(self, subtask: str, reason: str) -> bool:
        """Put bricks that left the table (or lie in a wrong bin) back on it; True if any is loose."""
        backend = self.backend
        state = backend.state
        wrong_bin = (state.bin >= 0) & (state.bin != backend.layout.colour)
        misplaced = np.nonzero(state.off_table | wrong_bin)[0]
        data = backend.data
        if len(misplaced):
            keep = ~np.isin(np.arange(len(state.pos)), misplaced) & (state.bin < 0)
            spots = free_positions(self.rng, len(misplaced), state.pos[keep, :2])
            height = backend.config.bricks.height
            for brick, xy in zip(misplaced, spots, strict=True):
                address = backend.scene.brick_qpos[brick]
                data.qpos[address : address + 3] = [xy[0], xy[1], height / 2]
                data.qpos[address + 3 : address + 7] = [1.0, 0.0, 0.0, 0.0]
                vel = backend.scene.brick_qvel[brick]
                data.qvel[vel : vel + 6] = 0.0
            mujoco.mj_forward(backend.model, data)
            backend.refresh_state()
            if backend.camera is not None:  # the wrist view shows the scene as it is now
                backend.capture_evidence()
        self.restores += 1
        loose = (backend.state.bin < 0) & ~backend.state.off_table & ~backend.tracker.sorted_now
        return bool(loose.any())


class CableHuman(_GroundTruthLabeller):
    """The simulated operator of `cable_insert`: ground-truth labels (the connector seated and
    let go), and a connector put back in the gripper."""

    backend: CableSimBackend

    def restore_scene(self, subtask: str, reason: str) -> bool:
        """Pull a stuck or seated connector out, put it back in the gripper over the port."""
        self.backend.hold_plug_over_port(self.rng)
        self.restores += 1
        return True
