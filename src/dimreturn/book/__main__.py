"""``python -m dimreturn.book ARGS`` is ``dimreturn book ARGS`` (:mod:`dimreturn.cli`)."""

import sys

from dimreturn.cli import entry

entry(["book", *sys.argv[1:]])
