"""What plans, runs and stores many runs: the paper's grids at a budget (``grids``), the results
store (``store``), the sweep and its executors (``sweep``; ``processes``: the worker pool and
its signal handling), the schedule under a deadline (``plan``), the cost model measured on this
machine (``costs``) and the FLOPs of an update (``flops``), the device a campaign runs on and its
device-hours (``device``), and a record's provenance (``provenance``).

This floor imports the training floor (:mod:`dimreturn.rl`) and the one below it, never the
floors above (:mod:`dimreturn.analysis`, :mod:`dimreturn.book`, :mod:`dimreturn.cli`).
"""
