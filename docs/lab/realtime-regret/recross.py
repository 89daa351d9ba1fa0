"""Fly one policy's crosscheck again (real time and the lab, seeds 1..K) and put it in place of that policy's in a
committed several-policy crosscheck of this folder; write its crosscheck table and regret pages again, as
`uavedge scenario crosscheck --policy ...` writes them. Usage: recross.py PROFILE POLICY K (this folder's
PROFILE-crosscheck.json / .md and PROFILE-regret.json / .md)."""

import json
import sys
import tempfile
from pathlib import Path

from experiments.crosscheck import TABLE_HEADER, regret_groups, regret_markdown, run_crosscheck, table_row, to_markdown
from uavedge import atomic


def main() -> None:
    here = Path(__file__).resolve().parent
    profile, policy, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
    stored = json.loads((here / f"{profile}-crosscheck.json").read_text())["crosschecks"]
    with tempfile.TemporaryDirectory() as tmp:
        fresh = {
            m: run_crosscheck(profile, policy, k, Path(tmp) / m, mission=m)
            for m in sorted({r["mission"] for r in stored if r["policy"] == policy})
        }
    results = [fresh[r["mission"]] if r["policy"] == policy else r for r in stored]
    table = TABLE_HEADER + "\n" + "\n".join(table_row(r) for r in results) + "\n"
    atomic.write_json(here / f"{profile}-crosscheck.json", {"crosschecks": results}, indent=1)
    atomic.write_text(here / f"{profile}-crosscheck.md", table + "\n" + "\n".join(to_markdown(r) for r in results))
    regrets = {side: regret_groups(results, side) for side in ("real", "virtual")}
    atomic.write_json(here / f"{profile}-regret.json", regrets, indent=1)
    atomic.write_text(here / f"{profile}-regret.md", regret_markdown(results))
    print(table)


if __name__ == "__main__":
    main()
