"""The campaign file: a base scenario, the factors crossed over it, healthy robots and seeds.

A campaign file is YAML, validated once as the controller config is (``rtcore.schema``:
unknown keys, types and bounds are one ``ConfigError`` naming the file and the key)::

    name: paper-mass-sweep
    scenario: paper-fault            # shipped scenario name, or a file next to this one
    seed: 1                          # robot k runs with seed + k
    healthy_robots: 20               # runs without fault: robots 0..19
    fault_robots: 10                 # every fault combination on robots 0..9
    faults:                          # crossed: kind x link/joint x scale x time x profile x tau
      kind: [link_mass]
      link: [3]
      scale: [1.02, 1.05, 1.10, 1.25, 1.50]
      time_s: [4.0]
    factors:                         # crossed over every run, healthy or faulted
      model_error: [0.05]            # robot k's link masses and frictions within +-5 %
      noise_counts_rms: [0.1]        # encoder noise (empty: the scenario's)
      priority: [auto]               # the supervisor's hypothesis order (empty: the config's)
      accommodation: [true]
      threshold_scale: [1.0]         # delta = this x the config's delta
      config: [{}]                   # controller config overrides (e.g. estimator gains)

Robot ``k`` is the scenario's robot with link masses, viscous and Coulomb friction scaled by
``1 + u``, ``u`` the k-th row of ``numpy.random.default_rng(seed).uniform(-e, e, (n, 6))``
(``rtcore calibrate``'s draws), and its runs have encoder-noise seed ``seed + k``. A faulted
run on robot k is the healthy run k with the fault added: the same robot, the same noise,
until the fault. A run's parameters are thus a function of the file and its id alone
(``runs``), and ``rtcore sim --campaign FILE --run ID`` re-runs it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rtcore.schema import CONFIG_DIR, ConfigError, load_named, parse, spec, to_plain
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile

CAMPAIGN_DIR = CONFIG_DIR / "campaigns"

# Faults of a link's parameters (``link``) and of a joint's (``joint``); the other is not crossed.
_LINK_FAULTS = (FaultKind.LINK_MASS, FaultKind.PAYLOAD)


@dataclass(frozen=True)
class FaultFactors:
    """Fault parameters crossed into fault combinations (``FaultSpec``'s keys, each a list)."""

    scale: tuple[float, ...] = spec(min=0.0, doc="fault sizes (link mass: x nominal; derating: share kept)")
    kind: tuple[FaultKind, ...] = (FaultKind.LINK_MASS,)
    link: tuple[int, ...] = spec((3,), min=2, max=3, doc="for link_mass and payload faults")
    joint: tuple[int, ...] = spec((2,), min=2, max=3, doc="for friction and derating faults")
    time_s: tuple[float, ...] = spec((4.0,), min=0.0, doc="fault occurrence T, s")
    profile: tuple[Profile, ...] = (Profile.ABRUPT,)
    tau_s: tuple[float, ...] = spec((0.1,), gt=0.0, doc="time constant of an incipient fault, s")

    def combinations(self, file, key: str) -> list[dict]:
        """The distinct faults of the crossing, as ``FaultSpec`` mappings, in file order."""
        out, seen = [], set()
        for kind, link, joint, scale, time_s, profile, tau_s in itertools.product(
                self.kind, self.link, self.joint, self.scale, self.time_s, self.profile, self.tau_s):
            f = {"kind": kind.value, "scale": scale, "time_s": time_s, "profile": profile.value}
            f.update({"link": link} if kind in _LINK_FAULTS else {"joint": joint})
            if profile is Profile.INCIPIENT:
                f["tau_s"] = tau_s
            frozen = json.dumps(f, sort_keys=True)
            if frozen not in seen:
                seen.add(frozen)
                parse(FaultSpec, f, file=file, key=key)       # a derating factor > 1: named here
                out.append(f)
        return out


@dataclass(frozen=True)
class Factors:
    """Factors crossed over every run; an empty list leaves the scenario's or config's value."""

    model_error: tuple[float, ...] = spec((0.05,), min=0.0, max=0.5,
                                          doc="robot k's masses and frictions drawn within +-this")
    noise_counts_rms: tuple[float, ...] = spec((), min=0.0, doc="encoder noise, counts rms")
    priority: tuple[Literal["auto", "dynamics", "saturation"], ...] = ()
    accommodation: tuple[bool, ...] = (True,)
    threshold_scale: tuple[float, ...] = spec((1.0,), gt=0.0, doc="delta = this x the config's delta")
    config: tuple[Any, ...] = spec(({},), doc="controller config overrides, nested as config/rtcore.yaml")

    def combinations(self) -> list[dict]:
        axes = {"model_error": self.model_error, "noise_counts_rms": self.noise_counts_rms or (None,),
                "priority": self.priority or (None,), "accommodation": self.accommodation,
                "threshold_scale": self.threshold_scale, "config": range(len(self.config))}
        return [dict(zip(axes, values)) for values in itertools.product(*axes.values())]

    def _validate(self, file, key):
        for i, c in enumerate(self.config):
            if not isinstance(c, dict):
                raise ConfigError(file, f"{key}.config[{i}]", f"expected a mapping, got {type(c).__name__}")


@dataclass(frozen=True)
class Campaign:
    """A campaign file (module docstring)."""

    name: str
    scenario: str = spec("paper-fault", doc="shipped scenario name, or a YAML file relative to this file")
    config: str = spec("", doc="controller config file relative to this file ('': the shipped one)")
    description: str = ""
    seed: int = spec(0, min=0, doc="robot k runs with seed + k")
    duration_s: float | None = spec(None, gt=0.0, doc="run length (None: the scenario's)")
    healthy_robots: int = spec(0, min=0, doc="runs without fault per factor combination")
    fault_robots: int = spec(1, min=1, doc="robots every fault combination runs on")
    faults: FaultFactors | None = None
    factors: Factors = Factors()
    timeout_s: float = spec(600.0, gt=0.0, doc="a run longer than this (wall clock) fails")
    source: str = ""

    def _validate(self, file, key):
        if self.healthy_robots == 0 and self.faults is None:
            raise ConfigError(file, "healthy_robots", "a campaign needs healthy robots or faults")

    def resolve(self, name: str) -> str:
        """A scenario or config named in the file: a path relative to the file, or a shipped name."""
        if not name or not name.endswith((".yaml", ".yml")):
            return name
        return str((Path(self.source).parent / name).resolve()) if self.source else name

    @property
    def digest(self) -> str:
        """The content hash of the campaign's parameters (the table's runs belong to it)."""
        plain = to_plain(dataclasses.replace(self, source="", description=""))
        return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]

    def runs(self) -> list[dict]:
        """Every run's parameters, by id (``run_id`` = its index): plain, JSON-able records."""
        faults = self.faults.combinations(self.source, "faults") if self.faults is not None else []
        robots = max(self.healthy_robots, self.fault_robots if faults else 0)
        unit = np.random.default_rng(self.seed).random((robots, 6))
        out = []
        for c in self.factors.combinations():
            e = c["model_error"]
            draws = -e + 2.0 * e * unit         # numpy's uniform(-e, e): low + (high - low) * random
            groups = [("healthy", None, self.healthy_robots)] + [("faulted", f, self.fault_robots) for f in faults]
            for kind, fault, n in groups:
                for k in range(n):
                    out.append({
                        "run_id": len(out), "kind": kind, "robot": k, "seed": self.seed + k,
                        "model_error": e, "model_error_draw": draws[k].tolist(), "fault": fault,
                        "noise_counts_rms": c["noise_counts_rms"], "priority": c["priority"],
                        "accommodation": c["accommodation"], "threshold_scale": c["threshold_scale"],
                        "config_index": c["config"], "config_overrides": self.factors.config[c["config"]],
                        "duration_s": self.duration_s, "scenario": self.resolve(self.scenario),
                        "config": self.resolve(self.config), "campaign": self.name,
                        "timeout_s": self.timeout_s,
                    })
        return out


def fault_class(fault: dict | None) -> str:
    """What a run's fault is, less its size: ``healthy``, ``link_mass link 3 abrupt``."""
    if fault is None:
        return "healthy"
    where = f"link {fault['link']}" if "link" in fault else f"joint {fault['joint']}"
    profile = fault["profile"] + (f" tau {fault['tau_s']:g} s" if "tau_s" in fault else "")
    return f"{fault['kind']} {where} {profile} at {fault['time_s']:g} s"


def load_campaign(name_or_file: str | Path) -> Campaign:
    """A shipped campaign by name (config/campaigns/NAME.yaml) or a YAML file, validated."""
    campaign = load_named(Campaign, name_or_file, CAMPAIGN_DIR, "campaign")
    campaign = dataclasses.replace(campaign, source=str(Path(campaign.source).resolve()))
    campaign.runs()                 # every fault combination validated here
    return campaign


def from_mapping(data: dict, *, source: str = "") -> Campaign:
    """A campaign built in code (``rtcore calibrate``), validated as a file would be."""
    return dataclasses.replace(parse(Campaign, data, file=source or "<campaign>"), source=source)
