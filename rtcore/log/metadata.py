"""The log's metadata records: software version, resolved config and scenario, layout, run options.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from rtcore.log.schemas import META_CONFIG, META_LAYOUT, META_RUN, META_SCENARIO, META_SOFTWARE
from rtcore.records import RecordLayout


# -- metadata ---------------------------------------------------------------------------------
def software_version() -> dict[str, str]:
    """rtcore's distribution version and, when run from a git work tree, ``git describe``."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for dist in ("rtcore", "mcap", "numpy"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "unknown"
    repo = Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], check=False, cwd=repo,
                           capture_output=True, text=True, timeout=5)
        out["git_describe"] = r.stdout.strip() if r.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        out["git_describe"] = ""
    return out


def run_metadata(cfg, scenario=None, *, layout: RecordLayout, kp=None, kv=None, backend: str = "",
                 lossless: bool = False, extra: dict | None = None):
    """(metadata, attachments, scenario_faults) for ``McapRecorder`` from a run's config objects."""
    import yaml

    from rtcore.config import to_plain

    plain_cfg = to_plain(cfg)
    source = plain_cfg.pop("source", "")
    cfg_yaml = yaml.safe_dump(plain_cfg, sort_keys=False)
    robot_path = cfg.resolve(cfg.control.robot)
    try:
        robot_yaml = robot_path.read_text()
    except OSError:
        robot_yaml = ""
    meta = {
        META_SOFTWARE: software_version(),
        META_CONFIG: {"yaml": cfg_yaml, "source": source, "robot_file": str(robot_path),
                      "robot_yaml": robot_yaml},
        META_LAYOUT: {"columns": json.dumps(list(layout.columns)),
                      "task_names": json.dumps(list(layout.task_names))},
    }
    run = {"rate_hz": repr(cfg.timing.rate_hz), "period_ns": str(cfg.timing.period_ns),
           "kp": json.dumps(list(kp or cfg.control.kp)), "kv": json.dumps(list(kv or cfg.control.kv)),
           "backend": backend, "lossless": json.dumps(lossless), "argv": json.dumps(sys.argv),
           "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": os.uname().nodename}
    attachments = [("config.yaml", "application/yaml", cfg_yaml.encode())]
    faults = []
    if scenario is not None:
        plain_sc = to_plain(scenario)
        plain_sc.pop("source", None)
        sc_yaml = yaml.safe_dump(plain_sc, sort_keys=False)
        meta[META_SCENARIO] = {"yaml": sc_yaml, "name": scenario.name, "source": getattr(scenario, "source", "")}
        run["velocity_sensor"] = json.dumps(bool(scenario.sensors.ideal))
        attachments.append(("scenario.yaml", "application/yaml", sc_yaml.encode()))
        faults = plain_sc.get("faults", [])
    run.update({k: json.dumps(v) for k, v in (extra or {}).items()})
    meta[META_RUN] = run
    return meta, attachments, faults




