"""A bridge variant's regret per cell, in bridge's place among the committed 6-seed runs of the other policies
(../sweep.csv). Usage: judge.py VARIANT.csv ... (the CSVs variant.py writes)."""

import csv
import sys
from collections import defaultdict
from pathlib import Path


def _rows(path: Path | str) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _mean(v: list[tuple[float, ...]], i: int) -> float:
    return sum(x[i] for x in v) / len(v)


def main() -> None:
    shipped: dict[tuple[str, str], dict[str, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in _rows(Path(__file__).resolve().parents[1] / "sweep.csv"):
        shipped[(r["mission"], r["profile"])][r["policy"]].append((float(r["rmse_m"]), float(r["max_error_m"])))
    variant: dict[tuple[str, str], list[tuple[float, float, int]]] = defaultdict(list)
    for f in sys.argv[1:]:
        for r in _rows(f):
            run = (float(r["rmse_m"]), float(r["max_error_m"]), int(r["flaps"] or 0))
            variant[(r["mission"], r["profile"])].append(run)
    over = 0
    print("cell | bridge rmse/max | variant rmse/max | best rmse/max | rmse regret old -> new | max old -> new")
    for cell in sorted(variant):
        old, new = shipped[cell]["bridge"], variant[cell]
        others = [v for p, v in shipped[cell].items() if p != "bridge"]
        best = [min([_mean(v, i) for v in others] + [_mean(new, i)]) for i in (0, 1)]
        best_old = [min([_mean(v, i) for v in others] + [_mean(old, i)]) for i in (0, 1)]
        reg = [_mean(new, i) / best[i] for i in (0, 1)]
        reg_old = [_mean(old, i) / best_old[i] for i in (0, 1)]
        bad = any(reg[i] > 1.10 and _mean(new, i) - best[i] > 0.005 for i in (0, 1))
        over += bad
        flaps = sum(x[2] for x in new)
        print(
            f"{cell[0]}/{cell[1]} | {_mean(old, 0):.4f}/{_mean(old, 1):.4f} | {_mean(new, 0):.4f}/{_mean(new, 1):.4f}"
            f" | {best[0]:.4f}/{best[1]:.4f} | {reg_old[0]:.3f}x -> {reg[0]:.3f}x | {reg_old[1]:.3f}x -> {reg[1]:.3f}x"
            f"{' | OVER' if bad else ''}{f' | flaps {flaps}' if flaps else ''}"
        )
    print(f"cells over the bound: {over} of {len(variant)}")


if __name__ == "__main__":
    main()
