"""A campaign's run made real: its record (``rtcore.campaign.spec``) as a controller config and a
scenario, commissioned and run as ``rtcore sim`` runs it.

The Dask workers call ``commission`` and ``run_record`` (by name: a worker needs only the
project installed); ``rtcore sim --campaign FILE --run ID`` calls the same functions, so a
campaign's row and the run's own ``rtcore sim --json`` are one computation.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import time

from rtcore.config import ConfigError, RtcoreConfig, load_config, parse, to_plain
from rtcore.runtime.clock import SimClock
from rtcore.sim_plant.faults import FaultSpec


class RunTimeout(Exception):
    """A campaign run went on longer than its ``timeout_s`` (wall clock)."""


class DeadlineClock(SimClock):
    """Lockstep time, as ``SimClock``, that raises ``RunTimeout`` once the wall clock passes
    ``timeout_s`` (checked every 1000 releases: ~1 s of simulated time at 1 kHz)."""

    def __init__(self, timeout_s: float):
        super().__init__()
        self.timeout_s = timeout_s
        self._deadline = time.monotonic() + timeout_s
        self._n = 0

    def sleep_until(self, deadline_ns: int) -> int:
        self._n += 1
        if self._n % 1000 == 0 and time.monotonic() > self._deadline:
            raise RunTimeout(f"the run went on longer than its {self.timeout_s:g} s (timeout_s)")
        return super().sleep_until(deadline_ns)


@functools.lru_cache(maxsize=16)
def _config(path: str, require_thresholds: bool) -> RtcoreConfig:
    return load_config(path or None, require_thresholds=require_thresholds)


@functools.lru_cache(maxsize=16)
def _scenario(name: str):
    from rtcore.cli.wiring import load_scenario

    return load_scenario(name)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run_config(record: dict, *, file=None) -> RtcoreConfig:
    """The controller config of a run: the campaign's config with the run's overrides
    (an override that is not a valid config: ``ConfigError`` naming ``file`` and
    ``factors.config[i]``'s key) and its threshold scale."""
    over = record["config_overrides"] or {}
    cfg = _config(record["config"], "threshold_rad_s" not in over.get("estimator", {}))
    if over:
        merged = _merge(to_plain(cfg), over)
        cfg = dataclasses.replace(parse(RtcoreConfig, merged, file=file or record["campaign"],
                                        key=f"factors.config[{record['config_index']}]"), source=cfg.source)
    if record["threshold_scale"] != 1.0:
        est = cfg.estimator
        thr = tuple(record["threshold_scale"] * d for d in est.threshold_rad_s)
        cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(est, threshold_rad_s=thr))
    return cfg


def robot_scenario(base, record: dict):
    """``base`` (a ``Scenario``) as the run's robot: masses, viscous and Coulomb friction scaled
    by ``1 + model_error_draw`` (links/joints 2, 3), its seed, its noise and its fault."""
    u = record["model_error_draw"]
    p = base.plant
    plant = dataclasses.replace(
        p, mass_scale=tuple(float(m * (1 + d)) for m, d in zip(p.mass_scale, u[:2])),
        viscous_scale=tuple(float(m * (1 + d)) for m, d in zip(p.viscous_scale, u[2:4])),
        coulomb_scale=tuple(float(m * (1 + d)) for m, d in zip(p.coulomb_scale, u[4:6])))
    sensors = base.sensors
    if record["noise_counts_rms"] is not None:
        sensors = dataclasses.replace(sensors, noise_counts_rms=record["noise_counts_rms"])
    faults = (parse(FaultSpec, record["fault"], key="faults"),) if record["fault"] else ()
    return dataclasses.replace(base, plant=plant, sensors=sensors, faults=faults, seed=record["seed"],
                               name=f"{base.name}-{record['kind']}-{record['run_id']}")


def campaign_run(file: str, run_id: int) -> dict:
    """Run ``run_id``'s record of the campaign ``file`` (a ``ConfigError`` naming the file
    for an id it does not have)."""
    from rtcore.campaign.spec import load_campaign

    campaign = load_campaign(file)
    records = campaign.runs()
    if not 0 <= run_id < len(records):
        raise ConfigError(campaign.source, "", f"no run {run_id}: the campaign has runs 0..{len(records) - 1}")
    return records[run_id]


def materialize(record: dict, *, file=None):
    """(config, scenario) of a run record."""
    return run_config(record, file=file), robot_scenario(_scenario(record["scenario"] or "paper-fault"), record)


def plan_key(record: dict) -> str | None:
    """The content hash of what the run's commissioning depends on (None: the scenario runs
    its nominal timing, nothing to plan): robots that share it share one plan."""
    from rtcore.planning.tolerance import plan_cache_key

    cfg, sc = materialize(record)
    if sc.reference == "nominal":
        return None
    healthy = dataclasses.replace(sc, faults=(), reference="nominal")
    return hashlib.sha256(plan_cache_key(cfg, healthy).encode()).hexdigest()[:24]


def commission(record: dict, *, use_cache: bool = True):
    """The run's commissioning (``wiring.planned_trajectory``): (trajectory, kp, kv).
    The workers pass ``use_cache=False``: their plans are Dask's results, held as long as a
    run needs them, not the process's memo of every robot it ever planned."""
    from rtcore.cli.wiring import planned_trajectory

    return planned_trajectory(*materialize(record), use_cache=use_cache)


def commission_on_worker(record: dict):
    return commission(record, use_cache=False)


def simulate(record: dict, plan=None, *, clock=None, duration_s=None, **kw):
    """The run (``wiring.run_sim``) on its plan (None: commission it here)."""
    from rtcore.cli.wiring import run_sim

    cfg, sc = materialize(record)
    traj, kp, kv = plan if plan is not None else commission(record)
    return run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, clock=clock,
                   duration_s=duration_s if duration_s is not None else record["duration_s"],
                   accommodation=record["accommodation"], priority=record["priority"], **kw)


def run_record(record: dict, plan) -> dict:
    """A campaign run on a worker: its ``rtcore sim --json`` report."""
    from rtcore.cli.report import sim_report

    return sim_report(simulate(record, plan, clock=DeadlineClock(record["timeout_s"])))


def check(records: list[dict], file) -> None:
    """Build every run's config and scenario once, so that a bad override, or a fault at or
    after the run's end, fails (``ConfigError`` naming ``file`` and the key) before any run."""
    from rtcore.cli.wiring import run_end_s

    seen = set()
    for r in records:
        key = (r["config_index"], r["threshold_scale"], r["noise_counts_rms"], str(r["fault"]))
        if key not in seen:
            seen.add(key)
            _, sc = materialize(r, file=file)
            try:
                run_end_s(sc, r["duration_s"], option="duration_s")
            except ConfigError as exc:
                raise ConfigError(file, "faults.time_s", exc.message) from None
