"""How much a run's in-run evaluations swing, against what binomial noise alone would give.

    .venv/bin/python benchmarks/diag_eval_swing.py RUN [RUN ...] [--from-rate 0.3] [--json FILE]

For every run folder, the first-set evaluations of metrics/eval.csv (rows of eval_episodes
episodes; a confirmed pass's row holds both sets and is left out) from the first one whose
success rate reaches --from-rate on: the mean absolute change of the success rate between
consecutive evaluations, and what it would be if the policy had not changed between them, the
same policy measured twice on fresh sets of that many episodes: E|X1 - X2| / n with X1, X2 ~
Binomial(n, p) at each pair's mean rate p. A ratio well above 1 means the policy itself moves
in and out of success from one version to the next (docs/results.md 0.12, on lego stacking).

A diagnostic, not a speed benchmark: it reads CSV files only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path


def binomial_mean_abs_change(p: float, n: int) -> float:
    """E|X1 - X2| / n for independent X1, X2 ~ Binomial(n, p)."""
    pmf = [math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
    return sum(pmf[i] * pmf[j] * abs(i - j) for i in range(n + 1) for j in range(n + 1)) / n


def swing(run_dir: Path, from_rate: float = 0.3) -> dict:
    """The figures of one run folder (see the module doc). FileNotFoundError without eval.csv."""
    with open(run_dir / "metrics" / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    sizes = [int(float(r["episodes"])) for r in rows if r.get("episodes")]
    n = min(sizes) if sizes else 0  # the first set's size; confirmed rows hold more
    rates = [float(r["success_rate"]) for r in rows
             if r.get("episodes") and int(float(r["episodes"])) == n]
    start = next((i for i, rate in enumerate(rates) if rate >= from_rate), None)
    out = {"run": str(run_dir), "episodes_per_set": n, "evaluations": 0,
           "mean_rate": None, "mean_abs_change": None, "binomial_mean_abs_change": None,
           "ratio": None}
    if start is None or len(rates) - start < 2:
        return out
    late = rates[start:]
    pairs = list(zip(late, late[1:]))
    observed = sum(abs(a - b) for a, b in pairs) / len(pairs)
    expected = sum(binomial_mean_abs_change((a + b) / 2, n) for a, b in pairs) / len(pairs)
    out.update(evaluations=len(late), mean_rate=sum(late) / len(late), mean_abs_change=observed,
               binomial_mean_abs_change=expected,
               ratio=observed / expected if expected > 0 else None)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--from-rate", type=float, default=0.3,
                        help="start at the first evaluation with at least this success rate")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    results = []
    for run in args.runs:
        try:
            results.append(swing(run, args.from_rate))
        except FileNotFoundError:
            print(f"{run}: no metrics/eval.csv (not a run folder, or no evaluation yet)",
                  file=sys.stderr)
            return 2
    print("run | evaluations | mean success | mean |change| | binomial alone | ratio")
    for r in results:
        if r["ratio"] is None:
            print(f"{r['run']} | {r['evaluations']} | never {args.from_rate:.0%} | - | - | -")
            continue
        print(f"{r['run']} | {r['evaluations']} | {r['mean_rate']:.2f} | "
              f"{r['mean_abs_change']:.3f} | {r['binomial_mean_abs_change']:.3f} | "
              f"{r['ratio']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
