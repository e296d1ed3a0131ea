"""Methods of the job tests, added to a worker with RELOC_PLUGINS: their `prepare` takes as
long as the environment says (RELOC_TEST_REGISTER_S, RELOC_TEST_LEARN_S), in steps that report
progress, so that a test can watch, cancel or kill a job while it runs. They answer the pose
at the mesh's centroid, 'limited'."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from core.timing import StageClock
from methods.base import Artifacts, Frame, LoadedScene, Method, Outcome, Registration

STEPS = 20


@dataclass
class SlowConfig:
    min_valid_depth: float = 0.0


class _Slow(Method[SlowConfig, np.ndarray]):
    Config = SlowConfig
    seconds_from = ""

    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        seconds = float(os.environ.get(self.seconds_from, "0"))
        for i in range(STEPS):
            time.sleep(seconds / STEPS)
            registration.progress((i + 1) / STEPS)
        clock.lap(self.name)
        centroid = registration.mesh.vertices.astype(np.float64).mean(axis=0)
        return Artifacts({"centroid": centroid}, {"pid": os.getpid()}, self.format)

    def load(self, scene: LoadedScene) -> np.ndarray:
        return np.asarray(scene.artifacts[self.name].arrays["centroid"], np.float64)

    def answer(self, _frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        pose = np.eye(4)
        pose[:3, 3] = scene.state(self.name)
        return Outcome(pose, 0.25, "limited", "low_confidence", 0, clock.times)


class SlowRegister(_Slow):
    """Prepared in the registration job."""

    name = "slowreg"
    seconds_from = "RELOC_TEST_REGISTER_S"


class SlowLearn(_Slow):
    """Prepared in the learn job."""

    name = "slowlearn"
    learns = True
    seconds_from = "RELOC_TEST_LEARN_S"


PLUGINS = "slowreg=tests.service.slow_methods:SlowRegister,slowlearn=tests.service.slow_methods:SlowLearn"
