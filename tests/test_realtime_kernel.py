"""motion.realtime's reading of the kernel's preemption, and the one warning a real-time stream
gets on a kernel that is not known to preempt itself fully."""
import logging

import pytest

from motion import realtime


def test_the_rt_flag_wins_then_the_dynamic_mode_in_force_then_unknown(tmp_path):
    flag, mode = tmp_path / "realtime", tmp_path / "preempt"
    assert realtime.kernel_preemption(str(flag), str(mode)) == "unknown"          # neither readable
    mode.write_text("none voluntary (full) lazy\n")
    assert realtime.kernel_preemption(str(flag), str(mode)) == "full"
    mode.write_text("(none) voluntary full\n")
    assert realtime.kernel_preemption(str(flag), str(mode)) == "none"
    flag.write_text("0\n")
    assert realtime.kernel_preemption(str(flag), str(mode)) == "none"
    flag.write_text("1\n")
    assert realtime.kernel_preemption(str(flag), str(mode)) == "rt"


@pytest.mark.parametrize("mode, warned", [("none", True), ("voluntary", True), ("unknown", True),
                                          ("full", False), ("lazy", False), ("rt", False)])
def test_a_fifo_thread_is_warned_once_unless_the_kernel_preempts_fully(monkeypatch, caplog, mode, warned):
    reads = []
    monkeypatch.setattr(realtime, "kernel_preemption", lambda: reads.append(mode) or mode)
    monkeypatch.setattr(realtime, "_kernel_checked", realtime.threading.Event())
    with caplog.at_level(logging.WARNING, logger=realtime.__name__):
        realtime.warn_unless_realtime_kernel()
        realtime.warn_unless_realtime_kernel()
    found = [r.getMessage() for r in caplog.records if "not real-time" in r.getMessage()]
    assert len(found) == (1 if warned else 0)
    assert reads == [mode]                        # read once: each stream start calls it, in its FIFO thread
    if warned:
        assert f"preemption {mode}" in found[0] and "PREEMPT_RT" in found[0]
