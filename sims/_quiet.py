"""Silence MuJoCo's notices about its optional warp backend (and nothing else).

``mujoco.mjx`` probes the optional ``warp`` / ``mujoco_warp`` packages at import and *prints*
(to stdout, not through logging) "Failed to import warp: ..." and "Failed to import mujoco_warp: ..."
when they are absent, which is the normal case on CPU.  :func:`quiet_optional_backends` wraps
such an import: those two lines are dropped, every other line is passed through unchanged.
"""

from __future__ import annotations

import contextlib
import sys

#: the line prefixes that are dropped
DROPPED = ("Failed to import warp:", "Failed to import mujoco_warp:")


class _LineFilter:
    def __init__(self, out):
        self.out, self.buf = out, ""

    def write(self, s):
        self.buf += s
        *lines, self.buf = self.buf.split("\n")
        for line in lines:
            if not line.startswith(DROPPED):
                self.out.write(line + "\n")
        return len(s)

    def flush(self):
        if self.buf and not self.buf.startswith(DROPPED):
            self.out.write(self.buf)
        self.buf = ""
        self.out.flush()


@contextlib.contextmanager
def quiet_optional_backends():
    """Drop MuJoCo's "Failed to import warp / mujoco_warp" lines from stdout and stderr inside the block."""
    out, err = _LineFilter(sys.stdout), _LineFilter(sys.stderr)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            yield
    finally:
        out.flush()
        err.flush()
