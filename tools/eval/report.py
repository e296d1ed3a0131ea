"""The RIO10 table, per-stage timings and the JSON report of `reloc eval`."""
from __future__ import annotations

import math

from tools.eval.metrics import METRIC_KEYS, median_timings, summarize


def _f(x: float, digits: int = 3) -> str:
    return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def method_summary(records: list[dict]) -> dict:
    """The RIO10 metrics of one method's records plus median seconds per frame and stage times."""
    out = summarize(records)
    totals = [sum(r.get("timing_ms", {}).values()) for r in records if r.get("timing_ms")]
    out["median_seconds_per_frame"] = (sorted(totals)[len(totals) // 2] / 1000.0) if totals else float("nan")
    out["median_stage_ms"] = median_timings(records)
    confs = [(r.get("confidence", 0.0), r.get("correct", False)) for r in records]
    if confs:
        from core.confidence import precision_coverage_auc, roc_auc

        out["confidence_auc"] = roc_auc([c for c, _ in confs], [y for _, y in confs])
        out["precision_coverage_auc"] = precision_coverage_auc([c for c, _ in confs], [y for _, y in confs])
        out["flags"] = flag_counts(records)
    return out


GROSS_M = 0.5   # an answer this far off (metres) is a gross error, not a near miss


def flag_counts(records: list[dict]) -> dict[str, int]:
    """How honest the status is: answers with a pose, right or wrong (wrong: off by more than
    5 cm or 5 degrees; gross: more than GROSS_M), counted by status 'ok' or 'limited'."""
    out = {f"{kind}_{status}": 0 for kind in ("right", "wrong", "gross") for status in ("ok", "limited")}
    for r in records:
        if r.get("world_from_camera") is None or r.get("status") not in ("ok", "limited") \
                or not r.get("has_ground_truth", True):
            continue
        kinds = ["right"] if r.get("correct") else ["wrong"]
        t = r.get("translation_error_m")
        if not r.get("correct") and t is not None and math.isfinite(t) and t > GROSS_M:
            kinds.append("gross")
        for kind in kinds:
            out[f"{kind}_{r['status']}"] += 1
    return out


def flags_line(name: str, s: dict) -> str | None:
    """One line per method: the confidence's AUC and what its status flagged."""
    f = s.get("flags")
    if not f:
        return None

    def part(kind: str) -> str:
        return f"{f[kind + '_limited']} of {f[kind + '_limited'] + f[kind + '_ok']}"

    return (f"  {name}: confidence AUC {_f(s.get('confidence_auc', float('nan')))}, precision-coverage AUC "
            f"{_f(s.get('precision_coverage_auc', float('nan')))}; flagged 'limited': "
            f"{part('wrong')} wrong answers ({part('gross')} off by more than {GROSS_M} m), {part('right')} right ones")


def table(summaries: dict[str, dict]) -> str:
    """RIO10's columns, one row per method."""
    w = max([10] + [len(n) for n in summaries])
    head = (f"{'method':<{w}} {'Pose(5cm,5deg)':>14} {'(10cm,10deg)':>12} {'med t (m)':>10} {'med r (deg)':>11} "
            f"{'DCRE(0.05)':>10} {'DCRE(0.15)':>10} {'Outlier(0.5)':>12} {'NaN':>6} {'Score':>6} {'frames':>6} "
            f"{'s/frame':>8}")
    lines = [head, "-" * len(head)]
    for name, s in summaries.items():
        lines.append(f"{name:<{w}} {_f(s['pose_5cm_5deg']):>14} {_f(s.get('pose_10cm_10deg', float('nan'))):>12} "
                     f"{_f(s['median_translation_m']):>10} "
                     f"{_f(s['median_rotation_deg'], 2):>11} {_f(s['dcre_05']):>10} {_f(s['dcre_15']):>10} "
                     f"{_f(s['outlier_05']):>12} {_f(s['nan']):>6} {_f(s['score']):>6} {s['frames']:>6} "
                     f"{_f(s.get('median_seconds_per_frame', float('nan')), 3):>8}")
    return "\n".join(lines)


def timing_table(summaries: dict[str, dict]) -> str:
    """Median milliseconds per stage, one line per method."""
    lines = ["median ms per stage:"]
    w = max([10] + [len(n) for n in summaries])
    for name, s in summaries.items():
        stages = s.get("median_stage_ms", {})
        lines.append(f"  {name:<{w}} " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))
    return "\n".join(lines)


def build_report(summaries: dict[str, dict], primary: str, meta: dict) -> dict:
    """Top level: the primary method's METRIC_KEYS; `methods`: every method's summary."""
    report = {k: summaries[primary][k] for k in METRIC_KEYS} if primary in summaries else {}
    report["primary_method"] = primary
    report["methods"] = summaries
    report["meta"] = meta
    return report
