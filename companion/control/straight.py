"""`straight`: a deliberately wrong controller, for exercising the safety filter.

It flies u_ref at v_ref at the mission altitude and ignores neighbours and obstacles, so a
swarm flown with it would collide and hit walls unless something downstream stops it: the
safety filter (companion/safety) and the failsafes are tested against it, in the SIL too.
"""

from __future__ import annotations

import numpy as np

from companion.control.types import ControllerSetup, Decision, Observation, checked_geometry
from companion.settings import Strict

ALTITUDE_GAIN = 1.0  # 1/s


class StraightParams(Strict):
    pass


class StraightController:
    name = "straight"

    def __init__(self, setup: ControllerSetup, params: StraightParams) -> None:
        self.setup = setup
        _, self.u_ref = checked_geometry(setup)

    def decide(self, obs: Observation) -> Decision:
        s = self.setup
        climb = ALTITUDE_GAIN * (s.altitude - float(obs.position[2]))
        v = np.array([*(s.v_ref * self.u_ref), climb])
        path = obs.position + np.outer(np.arange(1, 11) * s.dt, v)
        return Decision(velocity=v, trajectory=path, trajectory_dt=s.dt, mode="formation", kappa=1.0)
