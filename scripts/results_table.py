"""Merge kdp-benchmark results into one markdown table (per scenario, one row per model).

    .venv/bin/python scripts/results_table.py outputs/bench/expert outputs/bench/kdp_small_ddim10 ...
    .venv/bin/python scripts/results_table.py docs/results/rpid.json outputs/bench/kdp_small_ddim10
"""

from __future__ import annotations

import sys

from kdp_lerobot.evaluation.metrics import markdown_table, read_results


def main(dirs: list[str]) -> None:
    # a kdp-benchmark output folder, or a results.json copied elsewhere (docs/results/*.json)
    results = [read_results(d) for d in dirs]
    lines = []
    for i, r in enumerate(results):
        table = markdown_table(r["summary"], r.get("label", r["policy"])).splitlines()
        lines.extend(table if i == 0 else table[2:])
    rows = lines[2:]
    order = {sc: k for k, sc in enumerate(["InRamp", "Intersection", "Roundabout"])}
    rows.sort(key=lambda row: order.get(row.split("|")[2].strip(), 9))
    print("\n".join(lines[:2] + rows))
    print()
    for r in results:
        lat = ", ".join(f"{sc} {m['decision_latency_ms_median']:.1f} ms" for sc, m in r["summary"].items())
        b = next(iter(r["summary"].values()))["batch_envs"]
        threads = f", {r['torch_threads']} torch thread(s)" if r.get("torch_threads") else ""
        print(f"- {r.get('label', r['policy'])}: seeds {r['seeds']}, median decision call {lat} "
              f"(batch of {b} envs{threads}), wall {r['wall_time_s']:.0f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
