"""'hybrid': views' verification with the best RANSAC poses of 'gatsloc' as more candidates.

A composition: it reads the artifacts and state of 'views' and 'gatsloc' and stores nothing of
its own. The learned method's few best poses (distinct inlier sets) join the retrieved views
in the same ICP verification, so a camera the view index never sampled (low, high, rolled,
far from every rendered eye) can still be answered; the answer's confidence and status are
the views method's.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from typing_extensions import override

from core.timing import StageClock
from methods.base import Artifacts, Frame, LoadedScene, Method, Outcome, Registration, Resources
from methods.gatsloc import GatsLoc, GatsLocConfig
from methods.views import Views, ViewsConfig


@dataclass
class HybridConfig:
    """The two methods' configs; the answer's checks and status are the views method's."""

    views: ViewsConfig = field(default_factory=ViewsConfig)
    gatsloc: GatsLocConfig = field(default_factory=GatsLocConfig)

    @property
    def min_valid_depth(self) -> float:
        return self.views.min_valid_depth


class Hybrid(Method[HybridConfig, None]):
    name = "hybrid"
    Config = HybridConfig
    presets = {"default": {}, "sparse": {"views": {"index": {"positions": 24}}, "gatsloc": {"learn": {"views": 96}}}}
    requires = ("views", "gatsloc")

    def __init__(self, config: HybridConfig, resources: Resources | None = None) -> None:
        super().__init__(config, resources)
        self.views = Views(config.views, self.resources)
        self.gatsloc = GatsLoc(config.gatsloc, self.resources)

    @override
    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        return Artifacts(format=self.format)

    @override
    def load(self, scene: LoadedScene) -> None:
        return None

    def track(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome | None:
        return self.views.track(frame, scene, clock)

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        poses, correspondences = self.gatsloc.hypotheses(frame, scene, clock)
        extra = poses if len(poses) else None
        return self.views.verify(frame, scene.state(self.views.name), clock, extra, correspondences)
