"""Every record committed in ``results/`` is valid for the current code: complete, its key the hash
of its config, and its config one that the current grids (or the campaign's cells not yet in them)
resolve at its budget (so a change of a budget or a default that would orphan committed records
fails here, not silently in the book)."""

import json
import re
import subprocess
from pathlib import Path

import pytest

from dimreturn.config import Config
from dimreturn.campaign.costs import budget_configs
from dimreturn.campaign.grids import campaign_configs
from dimreturn.campaign.store import Store

RESULTS = Path(__file__).resolve().parents[1] / "results"
KEYS = Store(RESULTS).keys()


@pytest.mark.parametrize("key", KEYS)
def test_a_committed_record_is_valid_and_current(key):
    problems = Store(RESULTS).problems(key)
    assert problems == [], f"record {key}: {'; '.join(problems)}"
    config = Config.from_dict(json.loads((RESULTS / key / "config.json").read_text()))
    assert config.key == key
    # the book's grids, and the campaign's cells that have not joined them yet
    current = {c.key for c in budget_configs(config.budget) + campaign_configs(config.budget)}
    assert key in current, (f"record {key} ({config.method} {config.env} H={config.horizon} at {config.budget}) "
                            f"is no config of the current grids or the campaign at its budget")
    prov = json.loads((RESULTS / key / "provenance.json").read_text())
    commit = prov["git"]["commit"]
    assert re.fullmatch(r"[0-9a-f]{40}", commit or "") and not prov["git"]["dirty"], \
        f"record {key} was not made by committed code"


def _full_history() -> bool:
    """Whether this checkout has the project's whole history: not a release tarball (no git program,
    or no repository, or another repository's work tree it was unpacked in) nor a shallow clone."""
    def git(*args):
        return subprocess.run(["git", "-C", str(RESULTS.parent), *args], capture_output=True, text=True)

    try:
        top, shallow = git("rev-parse", "--show-toplevel"), git("rev-parse", "--is-shallow-repository")
    except OSError:  # no git program
        return False
    return (top.returncode == 0 and Path(top.stdout.strip()).resolve() == RESULTS.parent.resolve()
            and shallow.returncode == 0 and shallow.stdout.strip() == "false")


@pytest.mark.skipif(not _full_history(), reason="needs the project's git history (a full clone)")
@pytest.mark.parametrize("key", KEYS)
def test_a_committed_record_was_made_by_a_commit_of_this_history(key):
    commit = json.loads((RESULTS / key / "provenance.json").read_text())["git"]["commit"]
    ancestor = subprocess.run(["git", "-C", str(RESULTS.parent), "merge-base", "--is-ancestor", commit, "HEAD"])
    assert ancestor.returncode == 0, f"record {key} was made by commit {commit}, which is not in this history"
