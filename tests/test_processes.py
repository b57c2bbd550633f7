"""The watchdog of a command line (dimreturn.campaign.processes.ends_when_stuck): a SIGTERM that the
command has not acted on ends it, a SIGTERM it acts on is left to its own clean-up."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

SCRIPT = """
import signal, sys, time
from dimreturn.campaign.processes import ends_when_stuck, signals_raise
lose = sys.argv[1] == "lose"
with signals_raise(signal.SIGTERM), ends_when_stuck(lambda s: f"ended after signal {{s}}", stuck_after_s=0.5,
                                                    cleanup_s={cleanup}):
    ready = False
    while True:
        try:
            if not ready:
                ready = print("ready", flush=True) or True
            time.sleep(0.05)
        except KeyboardInterrupt:
            if not lose:
                break
            # else lost, as Python loses one raised inside a garbage collector's callback
    time.sleep(1.0)  # a clean-up of its own, shorter than cleanup_s
print("left the block", flush=True)
time.sleep(3.0)  # the watchdog is gone: nothing ends the process now
print("exits by itself", flush=True)
"""


@pytest.mark.parametrize("lose", [True, False], ids=["interrupt-lost", "interrupt-acted-on"])
def test_a_sigterm_the_command_does_not_act_on_ends_it_and_one_it_acts_on_is_left_alone(lose):
    cleanup = 2.0
    process = subprocess.Popen([sys.executable, "-c", SCRIPT.format(cleanup=cleanup), "lose" if lose else "act"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert process.stdout.readline().strip() == "ready"
        sent = time.monotonic()
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=30)
        took = time.monotonic() - sent
        if lose:
            assert process.returncode == 128 + signal.SIGTERM, output
            assert f"ended after signal {int(signal.SIGTERM)}" in output and cleanup <= took < cleanup + 5, (took, output)
        else:
            assert process.returncode == 0, output
            assert "left the block" in output and "exits by itself" in output and "ended" not in output, output
    finally:
        process.kill()
        process.wait()
