"""Peak resident memory of a command: ``python -m rtcore.tools.peak_rss [--json] -- CMD ARGS...``.

Runs CMD as a child process and reports, once it has exited, its exit status, wall time and
peak RSS: ``peak_rss_mb`` from ``wait4`` (the largest of the process and of each descendant
it waited for, e.g. the MCAP writer), and ``main_peak_rss_mb``, the command's own process
(its ``VmHWM``, read from /proc until it exits: a peak in its last poll interval is missed).
Used by the soak suite (tests/test_soak.py) and for docs/results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

POLL_S = 0.2


def _vm_hwm_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def measure(cmd: list[str], *, stdout=None, stderr=None, env=None) -> dict:
    """Run ``cmd`` to its end; {exit_status, wall_s, peak_rss_mb, main_peak_rss_mb}."""
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=stdout, stderr=stderr, env=env)
    hwm = 0
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        hwm = max(hwm, _vm_hwm_kb(proc.pid) or 0)
        time.sleep(POLL_S)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {"exit_status": proc.returncode, "wall_s": time.monotonic() - t0,
            "peak_rss_mb": usage.ru_maxrss / 1024.0, "main_peak_rss_mb": hwm / 1024.0 if hwm else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcore.tools.peak_rss", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        p.error("no command given")
    r = measure(cmd)
    r["command"] = cmd
    if args.json:
        print(json.dumps(r, indent=2), file=sys.stderr)
    else:
        print(f"exit {r['exit_status']}, {r['wall_s']:.1f} s, peak RSS {r['peak_rss_mb']:.1f} MB "
              f"(main process {r['main_peak_rss_mb'] or float('nan'):.1f} MB)", file=sys.stderr)
    return r["exit_status"]


if __name__ == "__main__":
    raise SystemExit(main())
