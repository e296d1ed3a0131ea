"""`reloc results`: run the evaluations and benchmarks behind docs/results.md and write it.

Each step is one repo command (`reloc synth`, `reloc eval` or `reloc bench`); its JSON output
lands under `--work` (default data/results/), and a step whose output is there is not run again,
so an interrupted run resumes where it stopped (`--fresh` runs everything again). The page is
then written from those outputs alone: every table carries the commands that made its rows.
`--quick` runs a small plan on a tiny synthetic set (the test of this script uses it).
`--keep PAGE` takes the rows of steps whose output is not here from an earlier page (each row
is known by the command beside it) and says on the new page which they are, so that a run of
a few steps rewrites the page without dropping the rest.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from core.progress import Progress

REPO_ROOT = Path(__file__).resolve().parent.parent
KITCHEN = REPO_ROOT.parent / "shared" / "data" / "7scenes-redkitchen"


@dataclass
class Step:
    """One command; `out` is the JSON it writes (None for data recipes, which write folders)."""

    key: str
    argv: list[str]
    out: str | None = None
    done_when: str | None = None   # a path whose existence means the step ran (data recipes)
    needs: Callable[[], str | None] = field(default=lambda: None)   # a reason to skip, or None

    def command(self) -> str:
        return "reloc " + " ".join(shlex.quote(a) for a in self.argv)


def _kitchen_missing() -> str | None:
    return None if KITCHEN.exists() else f"{KITCHEN} is not here"


def full_plan(work: str, data: str) -> list[Step]:
    d, w = data, work
    ev = ["eval"]
    bench_scene = ["--data", f"{d}/heldout", "--scene", "seq02"]
    return [
        Step("synth-heldout", ["synth", "--out", f"{d}/heldout", "--scenes", "4", "--configs", "4", "--frames", "30",
                               "--seed", "11", "--held-out", "3"], done_when=f"{d}/heldout/.complete"),
        Step("synth-calib48", ["synth", "--out", f"{d}/calib48", "--scenes", "48", "--configs", "2", "--frames", "30",
                               "--seed", "12", "--held-out", "47"], done_when=f"{d}/calib48/.complete"),
        # the rooms in the other look whose validation frames fit the views method's confidence beside calib48's
        Step("synth-calib24-stark", ["synth", "--out", f"{d}/calib24-stark", "--scenes", "24", "--configs", "2",
                                     "--frames", "30", "--seed", "32", "--held-out", "23", "--look", "stark"],
             done_when=f"{d}/calib24-stark/.complete"),
        Step("synth-heldout-stark", ["synth", "--out", f"{d}/heldout-stark", "--scenes", "4", "--configs", "4",
                                     "--frames", "30", "--seed", "31", "--held-out", "3", "--look", "stark"],
             done_when=f"{d}/heldout-stark/.complete"),
        Step("synth-envelope", ["synth", "--out", f"{d}/envelope", "--scenes", "3", "--configs", "2", "--frames", "30",
                                "--seed", "13", "--held-out", "2", "--cameras", "envelope"],
             done_when=f"{d}/envelope/.complete"),
        Step("synth-halls", ["synth", "--out", f"{d}/halls", "--kind", "hall", "--scenes", "2", "--configs", "2",
                             "--frames", "30", "--seed", "21", "--held-out", "1"], done_when=f"{d}/halls/.complete"),
        Step("synth-suites", ["synth", "--out", f"{d}/suites", "--kind", "suite", "--scenes", "2", "--configs", "2",
                              "--frames", "30", "--seed", "23", "--held-out", "1"], done_when=f"{d}/suites/.complete"),
        # the rooms the colour-only method's confidence is fitted on (`--calibrate`; the first 8 of calib48's seed)
        Step("synth-calib8", ["synth", "--out", f"{d}/calib8", "--scenes", "8", "--configs", "2", "--frames", "30",
                              "--seed", "12", "--held-out", "7"], done_when=f"{d}/calib8/.complete"),
        Step("eval-calib48", [*ev, f"{d}/calib48", "--split", "val", "--methods", "ours", "--fresh",
                              "--out", f"{w}/eval-calib48.json"], f"{w}/eval-calib48.json"),
        Step("eval-calib24-stark", [*ev, f"{d}/calib24-stark", "--split", "val", "--methods", "ours", "--fresh",
                                    "--out", f"{w}/eval-calib24-stark.json"], f"{w}/eval-calib24-stark.json"),
        Step("eval-heldout", [*ev, f"{d}/heldout", "--split", "test", "--methods", "ours", "gatsloc", "hybrid",
                              "paper", "retrieval", "--stride", "3", "--fresh", "--out", f"{w}/eval-heldout.json"],
             f"{w}/eval-heldout.json"),
        # the paper's protocol: learning from configuration 01's frames as well as renders
        Step("eval-heldout-paper-protocol", [*ev, f"{d}/heldout", "--split", "test", "--methods", "gatsloc",
                                             "--keyframes", "train/2", "--stride", "3", "--fresh",
                                             "--out", f"{w}/eval-heldout-paper-protocol.json"],
             f"{w}/eval-heldout-paper-protocol.json"),
        Step("eval-envelope", [*ev, f"{d}/envelope", "--split", "val", "--methods", "ours", "gatsloc", "hybrid",
                               "--fresh", "--out", f"{w}/eval-envelope.json"], f"{w}/eval-envelope.json"),
        # the client's gravity (the true one turned 2 degrees), against the same sets without it
        Step("eval-heldout-gravity", [*ev, f"{d}/heldout", "--split", "test", "--methods", "ours", "--stride", "3",
                                      "--gravity-noise", "2", "--fresh", "--out", f"{w}/eval-heldout-gravity.json"],
             f"{w}/eval-heldout-gravity.json"),
        Step("eval-envelope-gravity", [*ev, f"{d}/envelope", "--split", "val", "--methods", "ours",
                                       "--gravity-noise", "2", "--fresh", "--out", f"{w}/eval-envelope-gravity.json"],
             f"{w}/eval-envelope-gravity.json"),
        # the same with the views method's 'envelope' preset: views from near the floor to near the ceiling
        Step("eval-envelope-preset", [*ev, f"{d}/envelope", "--split", "val", "--methods", "ours",
                                      "--preset", "views=envelope", "--gravity-noise", "2", "--fresh",
                                      "--out", f"{w}/eval-envelope-preset.json"], f"{w}/eval-envelope-preset.json"),
        # rooms in another look than every other set's: what of a figure survives the generator's look
        Step("eval-heldout-stark", [*ev, f"{d}/heldout-stark", "--split", "test", "--methods", "ours", "gatsloc",
                                    "--stride", "3", "--fresh", "--out", f"{w}/eval-heldout-stark.json"],
             f"{w}/eval-heldout-stark.json"),
        Step("eval-halls", [*ev, f"{d}/halls", "--split", "val", "--methods", "ours", "--fresh",
                            "--out", f"{w}/eval-halls.json"], f"{w}/eval-halls.json"),
        Step("eval-halls-by-area", [*ev, f"{d}/halls", "--split", "val", "--methods", "ours", "--preset",
                                    "views=by-area", "--fresh", "--out", f"{w}/eval-halls-by-area.json"],
             f"{w}/eval-halls-by-area.json"),
        Step("eval-halls-gravity", [*ev, f"{d}/halls", "--split", "val", "--methods", "ours", "--gravity-noise", "2",
                                    "--fresh", "--out", f"{w}/eval-halls-gravity.json"],
             f"{w}/eval-halls-gravity.json"),
        Step("eval-suites", [*ev, f"{d}/suites", "--split", "val", "--methods", "ours", "--fresh",
                             "--out", f"{w}/eval-suites.json"], f"{w}/eval-suites.json"),
        # frames without depth: the service answers them with 'colour'
        Step("eval-calib8-rgb", [*ev, f"{d}/calib8", "--split", "val", "--rgb-only", "--stride", "2", "--fresh",
                                 "--out", f"{w}/eval-calib8-rgb.json"], f"{w}/eval-calib8-rgb.json"),
        Step("eval-heldout-rgb", [*ev, f"{d}/heldout", "--split", "test", "--rgb-only", "--stride", "3", "--fresh",
                                  "--out", f"{w}/eval-heldout-rgb.json"], f"{w}/eval-heldout-rgb.json"),
        Step("eval-heldout-stark-rgb", [*ev, f"{d}/heldout-stark", "--split", "test", "--rgb-only", "--stride", "3",
                                        "--fresh", "--out", f"{w}/eval-heldout-stark-rgb.json"],
             f"{w}/eval-heldout-stark-rgb.json"),
        Step("eval-heldout-rgb-gravity", [*ev, f"{d}/heldout", "--split", "test", "--rgb-only", "--stride", "3",
                                          "--gravity-noise", "2", "--fresh",
                                          "--out", f"{w}/eval-heldout-rgb-gravity.json"],
             f"{w}/eval-heldout-rgb-gravity.json"),
        Step("routing-heldout", ["routing", f"{d}/heldout", "--split", "test", "--stride", "6",
                                 "--out", f"{w}/routing-heldout.json", "--figure", f"{w}/routing-heldout.png"],
             f"{w}/routing-heldout.json"),
        Step("eval-heldout-30k", [*ev, f"{d}/heldout", "--split", "test", "--methods", "ours", "--stride", "3",
                                  "--fresh", "--mesh-vertices", "30000", "--out", f"{w}/eval-heldout-30k.json"],
             f"{w}/eval-heldout-30k.json"),
        Step("eval-kitchen", [*ev, os.path.relpath(KITCHEN), "--split", "test", "--methods", "ours", "--stride", "1",
                              "--fresh", "--out", f"{w}/eval-kitchen.json"], f"{w}/eval-kitchen.json",
             needs=_kitchen_missing),
        Step("eval-kitchen-train", [*ev, os.path.relpath(KITCHEN), "--split", "train", "--methods", "ours",
                                    "--stride", "1", "--fresh", "--out", f"{w}/eval-kitchen-train.json"],
             f"{w}/eval-kitchen-train.json", needs=_kitchen_missing),
        Step("eval-kitchen-learned", [*ev, os.path.relpath(KITCHEN), "--split", "test", "--methods", "gatsloc",
                                      "hybrid", "--stride", "3", "--fresh", "--out", f"{w}/eval-kitchen-learned.json"],
             f"{w}/eval-kitchen-learned.json", needs=_kitchen_missing),
        Step("eval-kitchen-gravity", [*ev, os.path.relpath(KITCHEN), "--split", "test", "--methods", "ours",
                                      "--stride", "1", "--gravity-noise", "2", "--fresh",
                                      "--out", f"{w}/eval-kitchen-gravity.json"], f"{w}/eval-kitchen-gravity.json",
             needs=_kitchen_missing),
        Step("eval-kitchen-rgb", [*ev, os.path.relpath(KITCHEN), "--split", "test", "--rgb-only", "--stride", "3",
                                  "--fresh", "--out", f"{w}/eval-kitchen-rgb.json"], f"{w}/eval-kitchen-rgb.json",
             needs=_kitchen_missing),
        Step("eval-kitchen-rgb-train", [*ev, os.path.relpath(KITCHEN), "--split", "train", "--rgb-only", "--stride",
                                        "3", "--fresh", "--out", f"{w}/eval-kitchen-rgb-train.json"],
             f"{w}/eval-kitchen-rgb-train.json", needs=_kitchen_missing),
        Step("bench-stages", ["bench", "stages", *bench_scene, "--out", f"{w}/bench-stages.json"],
             f"{w}/bench-stages.json"),
        Step("bench-stages-paper", ["bench", "stages", *bench_scene, "--fpfh-runs", "0", "--method", "paper",
                                    "--out", f"{w}/bench-stages-paper.json"], f"{w}/bench-stages-paper.json"),
        Step("bench-stages-gatsloc", ["bench", "stages", *bench_scene, "--fpfh-runs", "0", "--method", "gatsloc",
                                      "--out", f"{w}/bench-stages-gatsloc.json"], f"{w}/bench-stages-gatsloc.json"),
        Step("bench-http", ["bench", "http", *bench_scene, "--concurrency", "1,2,4,8", "--workers", "1,2",
                            "--requests", "60", "--out", f"{w}/bench-http.json"], f"{w}/bench-http.json"),
        Step("bench-http-rgb", ["bench", "http", *bench_scene, "--concurrency", "1", "--workers", "1",
                                "--requests", "40", "--methods", "views,colour", "--rgb-only",
                                "--out", f"{w}/bench-http-rgb.json"], f"{w}/bench-http-rgb.json"),
        Step("bench-registration", ["bench", "registration", *bench_scene, "--sizes", "25000,50000,100000,200000",
                                    "--no-fpfh", "--out", f"{w}/bench-registration.json"],
             f"{w}/bench-registration.json"),
        Step("bench-http-hall", ["bench", "http", "--data", f"{d}/halls", "--scene", "seq01", "--vertices", "0",
                                 "--concurrency", "1", "--workers", "1", "--requests", "60",
                                 "--out", f"{w}/bench-http-hall.json"], f"{w}/bench-http-hall.json"),
        Step("bench-registration-hall", ["bench", "registration", "--data", f"{d}/halls", "--scene", "seq01",
                                         "--sizes", "0", "--no-fpfh", "--out", f"{w}/bench-registration-hall.json"],
             f"{w}/bench-registration-hall.json"),
        Step("bench-learn", ["bench", "registration", *bench_scene, "--sizes", "50000,100000", "--no-fpfh",
                             "--method", "gatsloc", "--out", f"{w}/bench-learn.json"], f"{w}/bench-learn.json"),
        Step("bench-scenes", ["bench", "scenes", *bench_scene, "--out", f"{w}/bench-scenes.json"],
             f"{w}/bench-scenes.json"),
        Step("bench-jobs", ["bench", "jobs", *bench_scene, "--out", f"{w}/bench-jobs.json"], f"{w}/bench-jobs.json"),
        Step("synth-tracked", ["synth", "--out", f"{d}/tracked", "--scenes", "2", "--configs", "2", "--frames", "60",
                               "--seed", "14", "--held-out", "1", "--cameras", "tracked"],
             done_when=f"{d}/tracked/.complete"),
        Step("bench-track", ["bench", "track", "--data", f"{d}/tracked", "--scene", "seq01", "--frames", "60",
                             "--out", f"{w}/bench-track.json"], f"{w}/bench-track.json"),
        Step("bench-track-http", ["bench", "track", "--data", f"{d}/tracked", "--scene", "seq01", "--frames", "60",
                                  "--http", "--out", f"{w}/bench-track-http.json"], f"{w}/bench-track-http.json"),
        Step("bench-track-kitchen", ["bench", "track", "--data", os.path.relpath(KITCHEN), "--stride", "3",
                                     "--frames", "100", "--out", f"{w}/bench-track-kitchen.json"],
             f"{w}/bench-track-kitchen.json",
             needs=_kitchen_missing),
        Step("bench-fuse", ["bench", "fuse", "--data", os.path.relpath(KITCHEN), "--stride", "2", "--test-stride", "1",
                            "--out", f"{w}/bench-fuse.json"], f"{w}/bench-fuse.json", needs=_kitchen_missing),
    ]


def quick_plan(work: str, data: str) -> list[Step]:
    d, w = data, work
    return [
        Step("synth-tiny", ["synth", "--out", f"{d}/tiny", "--scenes", "1", "--configs", "2", "--frames", "4",
                            "--seed", "5", "--held-out", "0", "--width", "160", "--height", "120"],
             done_when=f"{d}/tiny/.complete"),
        Step("eval-tiny", ["eval", f"{d}/tiny", "--split", "val", "--methods", "ours", "--fresh",
                           "--preset", "sparse", "--out", f"{w}/eval-tiny.json"], f"{w}/eval-tiny.json"),
    ]


# ---------------------------------------------------------------------- tables


def _load(path: str | None) -> dict[str, Any] | None:
    if path is None or not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)  # type: ignore[no-any-return]


def _f(x: Any, digits: int = 3) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def _flags(s: dict[str, Any]) -> str:
    f = s.get("flags") or {}
    if not f:
        return ""
    wrong = f.get("wrong_ok", 0) + f.get("wrong_limited", 0)
    right = f.get("right_ok", 0) + f.get("right_limited", 0)
    frames = s.get("frames") or 0
    share = f" ({100.0 * f.get('wrong_ok', 0) / frames:.1f} % of the frames)" if frames else ""
    auc = s.get("precision_coverage_auc")
    return (f"{f.get('wrong_limited', 0)} of {wrong} wrong, {f.get('right_limited', 0)} of {right} right; "
            f"wrong but `ok`: {f.get('wrong_ok', 0)}{share}"
            + ("" if auc is None else f"; precision-coverage AUC {auc:.3f}"))


@dataclass
class Kept:
    """Rows of an earlier page by the `--out` path of the step that made them: `accuracy`, the
    step's rows of the accuracy table; `speed`, its rows of the speed table. `used` collects the
    keys of the steps whose rows went into the new page."""

    accuracy: dict[str, list[str]] = field(default_factory=dict)
    speed: dict[str, list[str]] = field(default_factory=dict)
    used: list[str] = field(default_factory=list)

    @classmethod
    def of_page(cls, text: str) -> Kept:
        """The rows of a page this script wrote. Accuracy rows come in the order of the
        commands below the table, a step's rows one run of the same data label (neighbouring
        steps have different labels); a speed row carries its step's command, or 'same' for
        the step of the row above it."""
        kept = cls()
        section = ""
        rows: list[str] = []
        commands: list[str] = []
        in_code = False
        current: str | None = None
        for line in text.splitlines():
            if line.startswith("## "):
                section = line[3:].strip()
                continue
            if line.startswith("```"):
                in_code = not in_code
                continue
            if section == "Accuracy":
                if in_code and line.startswith("reloc "):
                    commands.append(line)
                elif line.startswith("| ") and not line.startswith(("| data |", "| --- |")):
                    rows.append(line)
            elif section.startswith("Speed") and line.startswith("| ") and not line.startswith(("| what |", "| --- |")):
                out = _out_of(line)
                if out is not None:
                    current = out
                if current is not None:
                    kept.speed.setdefault(current, []).append(line)
        groups: list[list[str]] = []
        for row in rows:
            label = row.split(" | ")[0]
            if groups and groups[-1][0].split(" | ")[0] == label:
                groups[-1].append(row)
            else:
                groups.append([row])
        for command, group in zip(commands, groups, strict=False):
            out = _out_of(command)
            if out is not None:
                kept.accuracy[out] = group
        return kept


def _out_of(text: str) -> str | None:
    """The path after --out in a command (or a table row holding one), or None."""
    words = text.replace("`", " ").split()
    return words[words.index("--out") + 1] if "--out" in words[:-1] else None


def accuracy_table(rows: list[tuple[str, Step]], kept: Kept | None = None) -> list[str]:
    out = ["| data | method | Pose(5 cm, 5 deg) | median error | flagged `limited`; trust | s a frame | frames |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    commands = []
    for label, step in rows:
        report = _load(step.out)
        if report is None:
            if kept is not None and step.out in kept.accuracy:
                out.extend(kept.accuracy[step.out])
                commands.append(step.command())
                kept.used.append(step.key)
            continue
        for name, s in report["methods"].items():
            wide = s.get("pose_10cm_10deg")
            within = "" if wide is None else f" (10 cm, 10 deg: {_f(wide)})"
            out.append(f"| {label} | {name} | **{_f(s.get('pose_5cm_5deg'))}**{within} | "
                       f"{_f(100 * s['median_translation_m'], 1)} cm, {_f(s['median_rotation_deg'], 2)} deg | "
                       f"{_flags(s)} | {_f(s.get('median_seconds_per_frame'))} | {s.get('frames')} |")
        commands.append(step.command())
    return [*out, "", "```sh", *commands, "```"] if commands else []


def _ms(s: dict[str, Any] | None) -> str:
    return "" if not s else f"median {s['median']:.1f} ms, p95 {s['p95']:.1f} ms"


def speed_rows(steps: dict[str, Step], kept: Kept | None = None) -> list[str]:
    out = ["| what | figure | command |", "| --- | --- | --- |"]
    shown: set[str] = set()

    def load(key: str) -> dict[str, Any] | None:
        """The output of step `key` (None when the plan has no such step); where it is
        missing, the earlier page's rows of the step go in its place (`kept`)."""
        if key not in steps:
            return None
        path = steps[key].out
        fig = _load(path)
        if fig is None and kept is not None and path in kept.speed and key not in kept.used:
            out.extend(kept.speed[path])
            kept.used.append(key)
        return fig

    def command(key: str) -> str:
        """The step's command on its first row, 'same' on the rows after it."""
        if key in shown:
            return "same"
        shown.add(key)
        return f"`{steps[key].command()}`"

    for key, label in (("bench-stages", "one localisation in process, default method"),
                       ("bench-stages-gatsloc", "one localisation in process, `gatsloc`"),
                       ("bench-stages-paper", "one localisation in process, `paper`")):
        fig = load(key)
        if fig:
            stages = ", ".join(f"{k} {v['median']:.1f}" for k, v in fig.get("stages_ms", {}).items())
            out.append(f"| {label} ({fig.get('frames')} frames) | {_ms(fig.get('total_ms'))}; stages (median ms): "
                       f"{stages}{_reference(fig)} | {command(key)} |")
    for key, where in (("bench-http", ""), ("bench-http-hall", ", a generated hall (`halls` seq01)"),
                       ("bench-http-rgb", ", colour alone (no depth: `colour`)")):
        fig = load(key)
        for r in (fig or {}).get("runs", []):
            if "latency_ms" in r:
                reference = _reference(fig) if key not in shown else ""   # on the benchmark's first row
                out.append(f"| HTTP{where}, {r['workers']} worker(s), concurrency {r['concurrency']} | "
                           f"{_ms(r['latency_ms'])}; {r['requests_per_s']:.1f} localisations/s, errors "
                           f"{sum((r.get('errors') or {}).values())}{reference} | {command(key)} |")
    for key, what in (("bench-registration", "registration"),
                      ("bench-registration-hall", "registration of a generated hall (`halls` seq01)"),
                      ("bench-learn", "`gatsloc` learning (its whole record)")):
        fig = load(key)
        for r in (fig or {}).get("sizes", []):
            held = r.get("rss_held_mb")
            out.append(f"| {what}, {r['vertices']} vertices | {r['total_ms'] / 1000:.1f} s; a worker holds "
                       f"{_f(held, 0)} MB; {_f(r.get('record_arrays_mb'), 0)} MB in the store | {command(key)} |")
    fig = load("bench-scenes")
    for name, p in (fig or {}).get("phases", {}).items():
        out.append(f"| {fig['scenes']} scenes in Redis, {fig['workers']} workers, phase {name} | "
                   f"{_ms(p['latency_ms'])}; scene lookup {_ms(p.get('server_scene_ms'))}; cache misses "
                   f"{p.get('cache_misses')} | {command('bench-scenes')} |")
    fig = load("bench-jobs")
    for name, p in (fig or {}).get("phases", {}).items():
        regs = p.get("registrations_completed")
        during = f"; {regs} registrations ended during it, {p['registration_run_s_mean']:.1f} s each" if regs else ""
        out.append(f"| HTTP, {fig['api_workers']} API workers, concurrency {fig['concurrency']}, a registration "
                   f"worker on the same machine: phase {name} | {_ms(p['latency_ms'])}{during} | "
                   f"{command('bench-jobs')} |")
    if fig:
        out.append(f"| p95 while a registration runs / idle | {fig['p95_ratio']:.2f}x "
                   f"({'PASS' if fig['pass'] else 'FAIL'} at most {1 + fig['max_p95_rise']:.2f}x) | same |")
    for key, what in (("bench-track", "tracking, a generated room's walk (synth --cameras tracked)"),
                      ("bench-track-http", "tracking over HTTP (reloc.client), the same walk"),
                      ("bench-track-kitchen", "tracking, the kitchen's test frames at 10 Hz")):
        fig = load(key)
        if fig:
            g, t, wr = fig["global"], fig["tracked"], fig["wrong_prior"]
            where = "" if fig.get("http") else ", in process"
            step = fig.get("step", {})
            out.append(f"| {what}{where} ({fig['scene']['frames']} frames, {100 * step.get('m', float('nan')):.0f} cm "
                       f"and {step.get('deg', float('nan')):.1f} deg apart) | no prior: {_ms(g['ms'])}, Pose(5 cm, "
                       f"5 deg) {_f(g['pose_5cm_5deg'])}; the last `ok` answer as prior: {_ms(t['ms'])} "
                       f"({_f(t['from_prior'])} from the prior: {_ms(t['ms_from_prior'])}), {_f(t['pose_5cm_5deg'])}; "
                       f"a prior 1 m and 45 deg off: {wr['answers_changed']} answers changed{_reference(fig)} | "
                       f"{command(key)} |")
    fig = load("bench-fuse")
    if fig:
        out.append(f"| registration from a scan archive (no mesh), the kitchen's {fig['scan_frames']} frames "
                   f"({fig['archive_mib']:.0f} MiB) | {fig['register_s']:.1f} s, {fig['fused_vertices']} vertices; "
                   f"test frames Pose(5 cm, 5 deg) {_f(fig['pose_5cm_5deg']['fused'])} against it, "
                   f"{_f(fig['pose_5cm_5deg']['shipped'])} against the shipped mesh ({fig['test_frames']} frames) | "
                   f"{command('bench-fuse')} |")
    return out if len(out) > 2 else []


def _reference(fig: dict) -> str:
    """'; reference loop A-B ms' of a benchmark's machine (tools.bench.common.reference_ms, at
    its start, and its end where the benchmark measures it), or '' for a figure from before
    it was recorded."""
    m = fig.get("machine", {})
    if "reference_ms" not in m:
        return ""
    ends = sorted([m["reference_ms"], m.get("reference_ms_at_end", m["reference_ms"])])
    return f"; reference loop {ends[0]:.1f}-{ends[1]:.1f} ms"


ACCURACY_PNG, STAGES_PNG = "results-accuracy.png", "results-stages.png"


def plots(steps: list[Step], folder: Path, redraw: bool = True) -> list[str]:
    """Draw what reads better as a picture beside the page: Pose(5 cm, 5 deg) per set and
    method, and where a localisation's time goes per method. Returns the files drawn; with
    redraw False (some outputs are missing and their rows kept from an earlier page), the
    pictures already in the folder, which a part of the outputs would draw short."""
    if not redraw:
        return [name for name in (ACCURACY_PNG, STAGES_PNG) if (folder / name).exists()]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_key = {s.key: s for s in steps}
    drawn = []
    bars = [(key.removeprefix("eval-"), name, s["pose_5cm_5deg"])
            for key, step in by_key.items() if key.startswith("eval-") and (report := _load(step.out))
            for name, s in report["methods"].items()]
    if bars:
        fig, ax = plt.subplots(figsize=(8, 0.35 * len(bars) + 1.2))
        ax.barh([f"{data}: {name}" for data, name, _ in bars], [v for *_, v in bars], color="#4477aa")
        for i, (*_, v) in enumerate(bars):
            ax.text(min(v, 0.9) + 0.01, i, f"{v:.3f}", va="center")
        ax.set_xlim(0, 1)
        ax.invert_yaxis()
        ax.set_xlabel("Pose(5 cm, 5 deg)")
        fig.tight_layout()
        fig.savefig(folder / ACCURACY_PNG, dpi=100)
        plt.close(fig)
        drawn.append(ACCURACY_PNG)
    stages = [(key.removeprefix("bench-stages").strip("-") or "views", fig_["stages_ms"])
              for key in ("bench-stages", "bench-stages-paper") if key in by_key
              and (fig_ := _load(by_key[key].out))]
    if stages:
        fig, ax = plt.subplots(figsize=(8, 0.6 * len(stages) + 1.5))
        names = list(dict.fromkeys(stage for _, ms in stages for stage in ms if "." not in stage))
        color = {stage: plt.get_cmap("tab20")(i % 20) for i, stage in enumerate(names)}
        for row, (_, ms) in enumerate(stages):
            left = 0.0
            for stage, v in ms.items():
                if "." in stage:   # a part of a stage already counted (routing's levels)
                    continue
                ax.barh(row, v["median"], left=left, color=color[stage])
                if v["median"] > 2.0:
                    ax.text(left + v["median"] / 2, row, stage, ha="center", va="center", fontsize=7)
                left += v["median"]
        ax.set_yticks(range(len(stages)), [name for name, _ in stages])
        ax.set_xlabel("median ms per stage, one localisation in process")
        fig.tight_layout()
        fig.savefig(folder / STAGES_PNG, dpi=100)
        plt.close(fig)
        drawn.append(STAGES_PNG)
    return drawn


def page(steps: list[Step], machine: str, pictures: list[str] | None = None, kept: Kept | None = None) -> str:
    by_key = {s.key: s for s in steps}
    labels = [("48 unseen rooms, `calib48` val, changed configuration", "eval-calib48"),
              ("24 unseen rooms in another look (`--look stark`), `calib24-stark` val, changed configuration",
               "eval-calib24-stark"),
              ("unseen rooms, `heldout` test, every 3rd frame", "eval-heldout"),
              ("the same, learning also from configuration 01's frames (the paper's protocol)",
               "eval-heldout-paper-protocol"),
              ("the same rooms decimated to 30k vertices", "eval-heldout-30k"),
              ("the same, each query with its gravity (the true one turned 2 deg)", "eval-heldout-gravity"),
              ("unseen rooms in another look (`--look stark`: harder, more saturated colours, marble, hexagonal "
               "tiles, concrete and wallpaper motifs on half the surfaces, dimmer ambient light, more lamps), "
               "`heldout-stark` test, every 3rd frame", "eval-heldout-stark"),
              ("unseen rooms, cameras anywhere (0.25 m over the floor to under the ceiling, pitch and roll to "
               "60 deg), `envelope` val", "eval-envelope"),
              ("the same, each query with its gravity (the true one turned 2 deg)", "eval-envelope-gravity"),
              ("the same with gravity, the views method's `envelope` preset (views from 0.3 to 2.4 m over the "
               "floor, five pitches)", "eval-envelope-preset"),
              ("unseen open-plan halls of 150 m^2 or more (12.5-16 x 8-12 m), `halls` val", "eval-halls"),
              ("the same, the views method's `by-area` preset (four eyes per m^2 of free floor)", "eval-halls-by-area"),
              ("the same, each query with its gravity (the true one turned 2 deg)", "eval-halls-gravity"),
              ("unseen suites of 2-4 rooms joined by doorways (45-90 m^2), `suites` val", "eval-suites"),
              ("colour alone (no depth): 8 unseen rooms, `calib8` val, every 2nd frame (fits the confidence)",
               "eval-calib8-rgb"),
              ("colour alone (no depth): unseen rooms, `heldout` test, every 3rd frame", "eval-heldout-rgb"),
              ("the same, each query with its gravity (the true one turned 2 deg)", "eval-heldout-rgb-gravity"),
              ("colour alone (no depth): unseen rooms in another look (`--look stark`), `heldout-stark` test, every "
               "3rd frame", "eval-heldout-stark-rgb"),
              ("7-Scenes redkitchen, real Kinect frames, test half", "eval-kitchen"),
              ("the same, each query with its gravity (the true one turned 2 deg)", "eval-kitchen-gravity"),
              ("the same on the train half", "eval-kitchen-train"),
              ("the same, every 3rd frame, learned methods", "eval-kitchen-learned"),
              ("the same, every 3rd frame, colour alone (no depth; the colour camera's intrinsics and its pose "
               "beside the depth camera fitted on the train half: "
               "`python -m tools.eval.colour_camera --render-match-only`)",
               "eval-kitchen-rgb"),
              ("the same on the train half, which the colour camera's constants are fitted on (with answers "
               "placed by render matching alone; the photometric alignment places them elsewhere, mostly 5-11 cm off "
               "the truth those constants give)", "eval-kitchen-rgb-train"),
              ("tiny synthetic set", "eval-tiny")]
    rows = [(label, by_key[key]) for label, key in labels if key in by_key]
    recipes = [s for s in steps if s.argv[0] == "synth"]
    lines = ["# Results", "",
             "Written by `reloc results` (`make results`) from the outputs of the commands beside each table; "
             "do not edit by hand. "
             f"Machine: {machine}. Written {datetime.now(UTC).strftime('%Y-%m-%d %H:%M')} UTC. The cores of this "
             "virtual machine run at different speeds from one run to the next, and every timing scales with them: "
             "the speed rows name the time of a fixed Python loop (`tools.bench.common.reference_ms`) at the "
             "start (and the end) of their run.", "",
             "## Data", "", "```sh", *[s.command() for s in recipes], "```", "",
             "`heldout`, `calib48` and `envelope` are rooms no network was trained on; their test and validation "
             "configurations move, remove and add objects and change the light, and `envelope`'s are seen from "
             "anywhere in the room (low, high, pitched and rolled cameras); `halls` are open-plan halls of 150 m^2 "
             "or more (`reloc synth --kind hall`) and `suites` 2-4 rooms joined by doorways, 45-90 m^2 in all "
             "(`reloc synth --kind suite`), none of them trained on either. `heldout-stark` is made as `heldout` "
             "is, in another look (`reloc synth --look stark`, `scenes/synth/looks.py`): the palette, texture "
             "families and light that every other set, the encoder's training rooms and every fitted constant "
             "share are not its. `calib48` validation frames fit the "
             "views method's confidence model (`reloc eval ... --calibrate`), and `calib24-stark`'s, rooms in the "
             "other look, check it; the held-out rooms and the kitchen's test half are used for neither training "
             "nor fitting. `gatsloc` and `hybrid` learn each scene from "
             "renders of its mesh in the learn job (`models/gatsloc-grid/MODEL_CARD.md`). Pose(5 cm, 5 deg) is the "
             "share of frames within both; `flagged` counts the answers that are `limited`; the precision-coverage "
             "AUC ranks the frames by confidence and averages the share right among the k most confident over "
             "every k (the map-free benchmark's score of a confidence; 1 only when every frame is right).", "",
             "## Accuracy", "", *accuracy_table(rows, kept), ""]
    pictures = pictures or []
    if ACCURACY_PNG in pictures:
        lines += [f"![Pose(5 cm, 5 deg) per set and method]({ACCURACY_PNG})", ""]
    speed = speed_rows(by_key, kept)
    if speed:
        lines += ["## Speed and scale", "", "640x480 RGB-D frames (JPEG + 16-bit PNG), the held-out room seq02 "
                  "resampled to 60k vertices.", "", *speed, ""]
    if STAGES_PNG in pictures:
        lines += [f"![where a localisation's time goes]({STAGES_PNG})", ""]
    if kept is not None and kept.used:
        lines[2] += (f" The rows of {', '.join(kept.used)} are those of the page this one replaced: their outputs "
                     "were not on this machine.")
    return "\n".join(lines)


# ---------------------------------------------------------------------- running


def _machine() -> str:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{os.cpu_count()} cores, {cpu}"


def _done(step: Step) -> bool:
    marker = step.done_when or step.out
    return marker is not None and os.path.exists(marker)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=str(REPO_ROOT / "docs" / "results.md"), help="the page to write")
    p.add_argument("--work", default="data/results", help="where the steps' JSON outputs are kept")
    p.add_argument("--data", default="data", help="where the data recipes write their sets")
    p.add_argument("--only", help="comma list of step keys to run (the page is written from all outputs)")
    p.add_argument("--fresh", action="store_true", help="run every step again")
    p.add_argument("--quick", action="store_true", help="a small plan on a tiny synthetic set")
    p.add_argument("--list", action="store_true", help="print the plan and exit")
    p.add_argument("--keep", help="an earlier page: the rows of steps whose output is not here are taken from it")


def run(args: argparse.Namespace) -> int:
    steps = (quick_plan if args.quick else full_plan)(args.work, args.data)
    if args.list:
        for s in steps:
            print(f"{s.key:20s} {'done' if _done(s) else 'todo'}  {s.command()}")
        return 0
    only = set(args.only.split(",")) if args.only else None
    todo = [s for s in steps if (only is None or s.key in only) and (args.fresh or not _done(s))]
    os.makedirs(args.work, exist_ok=True)
    progress = Progress(len(todo), "results")
    failed = []
    for step in todo:
        reason = step.needs()
        if reason:
            print(f"skipping {step.key}: {reason}", file=sys.stderr)
            progress.update()
            continue
        print(f"$ {step.command()}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, "-m", "service.cli", *step.argv], cwd=os.getcwd())
        if rc != 0:
            failed.append(step.key)
            print(f"{step.key} failed (exit {rc}) after {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        elif step.done_when:
            Path(step.done_when).touch()
        progress.update()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    kept = Kept.of_page(Path(args.keep).read_text()) if args.keep else None
    drawn = plots(steps, out.parent, redraw=kept is None or all(_done(s) for s in steps if s.out))
    out.write_text(page(steps, _machine(), drawn, kept))
    print(f"wrote {args.out}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
