"""``python -m dimreturn.book ARGS`` is ``dimreturn book ARGS`` (:mod:`dimreturn.cli`)."""

import sys

from dimreturn.cli import main

sys.exit(main(["book", *sys.argv[1:]]))
