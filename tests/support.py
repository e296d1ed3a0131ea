"""Helpers several test packages share."""
from __future__ import annotations

import time

TERMINAL = ("done", "failed", "cancelled")


def settled(client, response, headers: dict[str, str], timeout_s: float = 120.0):
    """`response` of a registration, after the learn job it queued (SceneInfo `learning`) has
    ended: tests that compare a scene before and after something else then see it whole."""
    if response.status_code not in (200, 201):
        return response
    learning = response.json().get("learning")
    deadline = time.monotonic() + timeout_s
    while learning and learning["status"] not in TERMINAL:
        if time.monotonic() > deadline:
            raise AssertionError(f"learn job {learning['job_id']} did not end in {timeout_s} s")
        time.sleep(0.05)
        learning = client.get(f"/admin/jobs/{learning['job_id']}", headers=headers).json()
    return response
