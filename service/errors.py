"""What the runtime raises for a caller to answer: each maps to one HTTP status
(`service.api.errors`)."""
from __future__ import annotations


class SceneNotFound(LookupError):
    def __init__(self, scene_id: str) -> None:
        super().__init__(f"scene {scene_id!r} is not registered")


class UnknownModel(ValueError):
    """Registration named a model that is not installed (422)."""


class NotReady(RuntimeError):
    """The worker cannot serve this call now (no model loaded, ...): 503."""


class Saturated(RuntimeError):
    """The bounded queue is full: 429 with Retry-After."""

    def __init__(self, what: str, retry_after_s: int) -> None:
        super().__init__(f"too many {what} pending; retry later")
        self.retry_after_s = retry_after_s


class MethodNotAvailable(ValueError):
    """A localisation named a method this scene or deployment does not answer with (422)."""


class JobFailed(RuntimeError):
    """A registration that was waited for failed: the job's error, with the status it maps to
    (422 for an unreadable upload, 409 when cancelled or superseded, 5xx else)."""

    def __init__(self, detail: str, status_code: int) -> None:
        super().__init__(detail)
        self.status_code = status_code
