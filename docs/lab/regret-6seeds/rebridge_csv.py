"""Fly bridge (the current code) on the cells of a sweep's CSV for seeds 1..K, put those runs in place of the CSV's
bridge runs, regroup, and write the sweep's CSV, the regret page and its heat map again.
Usage: rebridge_csv.py DIR K (DIR holds sweep.csv and regret.md; regret.md keeps its header, up to its tables; also
written: sweep.md, the sweep's table per group)."""

import csv
import sys
import time
from pathlib import Path

from experiments import regret
from experiments.config import run_config
from experiments.sweep import group_runs, run_sweep, to_csv, to_markdown
from uavedge import atomic

INTS = {"seed", "switches_to_onboard", "switches_to_edge", "flaps"}
BOOLS = {"ok", "passed"}


def _value(key: str, text: str) -> object:
    if text == "":
        return None
    if key in BOOLS:
        return text == "True"
    if key in INTS:
        return int(float(text))
    try:
        return float(text)
    except ValueError:
        return text


def _key(line: str) -> tuple[str, ...] | None:
    return tuple(c.strip() for c in line.split("|")[1:4]) if line.startswith("| ") else None


def _rewrite_sweep_md(path: Path, fresh: str, regret_table: str) -> None:
    """The page as it was, but for bridge's rows (from ``fresh``) and its regret table (``regret_table``)."""
    rows = {_key(line): line for line in fresh.split("\n") if "| bridge |" in line}
    lines = [rows.get(_key(line), line) if "| bridge |" in line else line for line in path.read_text().split("\n")]
    text = "\n".join(lines)
    start = text.index("| mission | profile |", text.index("## Regret per cell"))
    atomic.write_text(path, text[:start] + regret_table)


def main() -> None:
    folder, k = Path(sys.argv[1]), int(sys.argv[2])
    with open(folder / "sweep.csv") as f:
        runs = [{key: _value(key, v) for key, v in row.items()} for row in csv.DictReader(f)]
    cells = sorted({(r["mission"], r["profile"]) for r in runs})
    specs = [
        run_config(str(p), mission=str(m), seed=s, virtual=True, plots=False, policy="bridge")
        for m, p in cells
        for s in range(1, k + 1)
    ]
    t0 = time.time()
    sweep = run_sweep(specs, jobs=2)
    runs = [r for r in runs if r["policy"] != "bridge"] + sweep["runs"]
    groups = group_runs(runs)
    result = {"runs": runs, "groups": groups, "runs_per_s": sweep["runs_per_s"]}  # (the rate: bridge's runs)
    atomic.write_text(folder / "sweep.csv", to_csv(result))
    if (folder / "sweep.md").exists():  # bridge's rows and the regret table again; the CSV keeps no checks, so
        _rewrite_sweep_md(folder / "sweep.md", to_markdown(result), regret.to_markdown(groups))  # the rest stays
    page = (folder / "regret.md").read_text()
    if "## Every contender" in page:  # the 6-seed page: the default first, then every contender
        head = page[: page.index("## The default, bridge")]
        body = "## The default, bridge, per cell (95 % bootstrap CI over the seeds, resampled jointly)\n\n"
        body += regret.to_markdown(groups, policy="bridge") + "\n\n## Every contender\n\n" + regret.to_markdown(groups)
    else:  # the 2-seed page: every policy, then the default
        head = page[: page.index("| mission |")]
        body = regret.to_markdown(groups) + "\n\n## The default, bridge\n\n" + regret.to_markdown(groups, "bridge")
    atomic.write_text(folder / "regret.md", head + body)
    regret.plot_heatmap(groups, folder / "regret.png")
    over = [g for g in groups if g["policy"] == "bridge" and not all(map(regret.no_regret, g["regret"].values()))]
    print(f"{len(specs)} bridge runs in {time.time() - t0:.0f} s; bridge over the bound in {len(over)} cells")


if __name__ == "__main__":
    main()
