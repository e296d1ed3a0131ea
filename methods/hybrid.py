"""'hybrid': views' verification with the paper method's RANSAC pose as one more candidate.

A composition: it reads the artifacts and state of 'views' and 'paper' and stores nothing of
its own; the answer's confidence and status are the views method's.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from typing_extensions import override

from core.timing import StageClock
from methods.base import Artifacts, Frame, LoadedScene, Method, Outcome, Registration, Resources
from methods.paper import Paper, PaperConfig
from methods.views import Views, ViewsConfig


@dataclass
class HybridConfig:
    """The two methods' configs; the answer's checks and status are the views method's."""

    views: ViewsConfig = field(default_factory=ViewsConfig)
    paper: PaperConfig = field(default_factory=PaperConfig)

    @property
    def min_valid_depth(self) -> float:
        return self.views.min_valid_depth


class Hybrid(Method[HybridConfig, None]):
    name = "hybrid"
    Config = HybridConfig
    presets = {"default": {}}
    requires = ("views", "paper")
    needs_models = True

    def __init__(self, config: HybridConfig, resources: Resources | None = None) -> None:
        super().__init__(config, resources)
        self.views = Views(config.views, self.resources)
        self.paper = Paper(config.paper, self.resources)

    @override
    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        return Artifacts(format=self.format)

    @override
    def load(self, scene: LoadedScene) -> None:
        return None

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        estimate, corr = self.paper.hypothesis(frame, scene, clock)
        extra = None if estimate.world_from_camera is None else estimate.world_from_camera[None]
        return self.views.verify(frame, scene.state(self.views.name), clock, extra, len(corr))
