"""The tables of docs/results/speed.md from one ``benchmarks/plan_latency.py`` record (``make bench``), printed
as markdown, so that every number on that page is read off the record and none is typed in.

usage: python benchmarks/speed_tables.py docs/results/speed/bench.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _ms(value) -> str:
    return "-" if value is None else (f"{value / 1e3:.2f} s" if value >= 1e4 else f"{value:.1f}")


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def shipped(report: dict) -> str:
    s = report["shipped"]
    rows = [[r["what"], r["steps"], _ms(r["median_ms"]), _ms(r["p95_ms"]),
             "-" if "speed_up_vs_previous" not in r else f"{r['speed_up_vs_previous']:.2f}x"] for r in s["plan"]]
    rows += [[r["what"], r["steps"], _ms(r["median_ms"]), _ms(r["p95_ms"]), "-"] for r in s["chunk"]]
    out = _table(["what", "steps", "median ms", "p95 ms", "speed-up over the row above"], rows)
    out += f"\n\nThe release's loop against the compiled path: {s['release_loop_over_fast']:.1f}x."
    acc = s.get("compiled_accuracy")
    if acc:
        out += (f" Compiled against eager on {acc['samples']} held-out samples, the same noise: horizon L2 "
                f"{acc['eager_horizon_l2'] * 100:.3f} cm eager, {acc['compiled_horizon_l2'] * 100:.3f} cm compiled, "
                f"the plans at most {acc['max_abs_difference_m'] * 1e6:.2f} µm apart.")
    return out


def plans(report: dict) -> str:
    rows = [[r["preset"], r["variant"], r["steps"], _ms(r["median_ms"]), _ms(r["p95_ms"]),
             _ms(r.get("encode_ms")), "-" if not r.get("flops") else f"{r['flops'] / 1e9:.2f}",
             _ms(r.get("floor_ms"))] for r in report["plans"]]
    return _table(["preset", "variant", "steps", "median ms", "p95 ms", "encoding ms", "GFLOP", "floor ms"], rows)


def accuracy(report: dict) -> str:
    rows = [[r["sampler"], r["steps"], f"{r['horizon_l2'] * 100:.2f}",
             "-" if r["vs_reference"] is None else f"{r['vs_reference'] * 100:.2f}"] for r in report["accuracy"]]
    return _table(["sampler", "steps", "horizon L2 (cm)", "distance to DDIM 100's plans (cm)"], rows)


def policies(report: dict) -> str:
    rows = [[r["policy"], "yes" if r["flow"] else "no", r["mode"], r["steps"], _ms(r["median_ms"]),
             _ms(r["p95_ms"]), "-" if not r.get("flops") else f"{r['flops'] / 1e9:.2f}"] for r in report["policies"]]
    return _table(["policy", "plan", "mode", "steps", "median ms", "p95 ms", "GFLOP"], rows)


def loop(report: dict) -> str:
    rows = [[r["mode"], r["episodes"], _ms(r["control_step_ms"]), _ms(r["planner_ms"]), _ms(r["policy_chunk_ms"]),
             f"{r['plans_per_episode']:.1f}"] for r in report["loop"]]
    return _table(["mode", "episodes", "control step ms", "plan ms", "chunk ms", "plans per episode"], rows)


def scaling(report: dict) -> str:
    knobs: dict[str, list] = {}
    for r in report["scaling"]:
        knobs.setdefault(r["knob"], []).append(r)
    rows = [[knob, " / ".join(str(r["value"]) for r in rs), " / ".join(_ms(r["median_ms"]) for r in rs)]
            for knob, rs in knobs.items()]
    return _table(["knob", "values", "median ms"], rows)


def main(argv: list[str] | None = None) -> int:
    path = Path((argv or sys.argv[1:])[0])
    report = json.loads(path.read_text())
    print(f"Record: {path.name}; {report.get('command')}; {report.get('machine')}; {report.get('date')}; torch "
          f"{report['torch']}, {report['threads']} threads; matmul {report['matmul_flops_per_s'] / 1e9:.0f} GFLOP/s; "
          f"wall {report.get('wall_s')} s; peak RSS {report['peak_rss_mb']:.0f} MB\n")
    for name, render in (("shipped", shipped), ("plans", plans), ("accuracy", accuracy), ("policies", policies),
                         ("loop", loop), ("scaling", scaling)):
        if report.get(name):
            print(f"### {name}\n\n{render(report)}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
