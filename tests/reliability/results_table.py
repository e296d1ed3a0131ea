"""Print the reliability tally (JSON written by the suite with --reliability-results FILE) as
Markdown tables: bad inputs per kind, the schemathesis run, the fault scenarios.

    .venv/bin/pytest tests/reliability --reliability-results data/reliability.json
    .venv/bin/python tests/reliability/results_table.py data/reliability.json
"""
from __future__ import annotations

import json
import sys


def tables(doc: dict) -> str:
    out = ["| kind of bad input | endpoint | tried | 4xx | 5xx | statuses |", "| --- | --- | --- | --- | --- | --- |"]
    total = [0, 0, 0]
    for kind, k in sorted(doc.get("bad_input", {}).items()):
        st = ", ".join(f"{s}: {n}" for s, n in sorted(k["statuses"].items()))
        out.append(f"| {kind} | {k['endpoint']} | {k['tried']} | {k['4xx']} | {k['5xx']} | {st} |")
        total = [total[0] + k["tried"], total[1] + k["4xx"], total[2] + k["5xx"]]
    out.append(f"| **all** | | {total[0]} | {total[1]} | {total[2]} | |")
    fuzz = doc.get("schemathesis")
    if fuzz:
        out += ["", "| schemathesis phase | operations | examples | failures | statuses |",
                "| --- | --- | --- | --- | --- |"]
        for phase, f in sorted(fuzz.items()):
            st = ", ".join(f"{s}: {n}" for s, n in sorted(f.get("statuses", {}).items()))
            out.append(f"| {phase} | {f.get('operations', '')} | {f.get('examples', '')} | {f.get('failures', 0)} "
                       f"| {st} |")
    for section in sorted(set(doc) - {"bad_input", "schemathesis"}):
        out += ["", f"| {section} | observed |", "| --- | --- |"]
        for name, observed in sorted(doc[section].items()):
            out.append(f"| {name} | {observed} |")
    return "\n".join(out)


if __name__ == "__main__":
    print(tables(json.load(open(sys.argv[1] if len(sys.argv) > 1 else "data/reliability.json"))))
