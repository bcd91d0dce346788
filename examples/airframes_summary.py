"""The airframes sweep's table: per airframe and law, the converged count k/n with its Wilson
95 % interval and the median final-window RMS position error, from the sweep folders.

    python3 examples/airframes_summary.py runs/airframes    (one folder per preset inside)
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from qjax.study import stats


def main(root: str) -> None:
    folders = sorted(p for p in Path(root).iterdir() if (p / "results.parquet").is_file())
    tables = {p.name: pd.read_parquet(p / "results.parquet") for p in folders}
    laws = list(dict.fromkeys(c for t in tables.values() for c in t.controller.unique()))
    print("| law | " + " | ".join(tables) + " |")
    print("| --- |" + " --- |" * len(tables))
    for law in laws:
        cells = []
        for t in tables.values():
            rows = t[t.controller == law]
            k, n = int(rows.converged.sum()), len(rows)
            lo, hi = stats.wilson(k, n)
            cells.append(f"{k}/{n} [{lo:.2f}, {hi:.2f}], {rows.final_window_rms_m.median() * 100:.1f} cm")
        print(f"| {law} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1])
