"""SIGTERM takes the node's clean shutdown path (the one Ctrl-C takes), checked without
ROS on the handler the node installs."""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import pytest

from vio_backend.ros.shutdown import TerminateAsInterrupt

# A stand-in for the node's main(): it spins until interrupted, then cleans up and
# returns 0, as vio_backend.ros.node.main does.
MAIN = textwrap.dedent("""
    import sys, time
    from vio_backend.ros.shutdown import terminate_as_interrupt
    terminate_as_interrupt()
    try:
        print("spinning", flush=True)
        while True:
            time.sleep(0.05)
    except KeyboardInterrupt as exc:
        print(f"clean shutdown: {exc}", flush=True)
    sys.exit(0)
""")


def test_the_first_sigterm_interrupts_later_ones_are_ignored():
    handler = TerminateAsInterrupt()
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        handler(signal.SIGTERM, None)
    assert handler.received
    assert handler(signal.SIGTERM, None) is None


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigterm_ends_the_process_cleanly_with_exit_code_zero():
    proc = subprocess.Popen([sys.executable, "-c", MAIN], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "spinning"
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0  # not -15 (a shell's 143)
    assert "clean shutdown: SIGTERM received" in out
