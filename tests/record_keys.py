"""The record key of every run of every grid at every budget, as committed in
``tests/record_keys.json``: the test that behaviour-preserving changes keep every stored record
valid. Regenerate only on purpose (a budget resized, a hyperparameter changed), and say so in the
commit: ``.venv/bin/python tests/record_keys.py``."""

from __future__ import annotations

import json
from pathlib import Path

from dimreturn.config import BUDGET_NAMES
from dimreturn.campaign.grids import GRIDS

PATH = Path(__file__).with_name("record_keys.json")


def current() -> dict[str, dict[str, list[str]]]:
    """``{grid: {budget: [sorted keys]}}`` of the grids as the code resolves them now."""
    return {name: {budget: sorted(c.key for c in grid.configs(budget)) for budget in BUDGET_NAMES}
            for name, grid in GRIDS.items()}


def committed() -> dict[str, dict[str, list[str]]]:
    return json.loads(PATH.read_text())


if __name__ == "__main__":
    PATH.write_text(json.dumps(current(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {PATH}")
