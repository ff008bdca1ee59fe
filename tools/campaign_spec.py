"""Campaign specifications: the TOML file of ``aac campaign`` -> a list of run tasks (issue 8).

A spec (docs/CAMPAIGNS.md has the full format) has four tables:

    [campaign]    name, design, samples, seed, planners, baseline, seeds, scenarios, config
    [config]      inline configuration on top of ``campaign.config`` (the keys of --config)
    [factors]     dotted configuration keys -> a list of values or a distribution table
    [thresholds]  what marks a run as failed

It is validated like the configuration: an unknown key or a bad value is a :class:`ConfigError`
naming the spec file and the key; every run's resolved configuration is built (and so validated)
before anything runs. Runs = design points x scenarios x seeds x (planners + baseline); each has a
key, a hash of its resolved configuration, scenario (a trajectory file's content too), planner and
seed, so the same run has the same key in any campaign and ``--resume`` can skip it.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import ConfigError, _build, config_from_dict, config_to_dict, read_toml

__all__ = ["CampaignSection", "Thresholds", "Factor", "CampaignSpec", "RunTask", "load_spec",
           "spec_from_dict", "DESIGNS", "DISTRIBUTIONS", "expand_scenarios", "toml_dumps"]

DESIGNS = ("grid", "random", "lhs", "sobol")
DISTRIBUTIONS = ("uniform", "normal", "log-uniform")


@dataclass(frozen=True)
class CampaignSection:
    """``[campaign]``.

    name: the campaign's name (report title). design: "grid" (every combination of the factors'
    lists), "random" (``samples`` independent draws), "lhs" (Latin hypercube) or "sobol"
    (scrambled Sobol; ``samples`` a power of two is best), both from scipy.stats.qmc.
    samples: design points for random / lhs / sobol. seed: the design's seed (draws, scrambling).
    planners: the planners compared (firmware planners: ``aac hil --planner``).
    baseline: the planner every run is paired with on the same world and seed ("unactuated"), or
        "none". seeds: the HIL noise seeds (``aac hil --seed``) each point runs with.
    scenarios: built-in names, trajectory files (relative to the spec) and families
        ``FAMILY:SEED`` or ``FAMILY:A..B`` (seeds A to B inclusive); the 3-D ones (``turn:SEED``,
        ``sill-left:SEED``, ``sill-right:SEED``, the built-in 3-D scenarios, 6-DOF files) run
        the 6-DOF firmware in the 3-D HIL, as ``aac hil`` does (:func:`tools.hil.run_hil_spec`).
    config: a configuration file (relative to the spec) under the inline ``[config]``.
    """

    name: str = "campaign"
    design: str = "grid"
    samples: int = 0
    seed: int = 0
    planners: tuple[str, ...] = ("fmpa3",)
    baseline: str = "unactuated"
    seeds: tuple[int, ...] = (0,)
    scenarios: tuple[str, ...] = ("horizontal",)
    config: str = ""

    def validate(self) -> None:
        from firmware_py.planners import PLANNER_NAMES

        if self.design not in DESIGNS:
            raise ValueError(f"campaign.design must be one of {', '.join(DESIGNS)}, got {self.design!r}")
        if self.design != "grid" and self.samples < 1:
            raise ValueError(f"campaign.samples must be >= 1 for the {self.design!r} design, got {self.samples!r}")
        if self.samples < 0 or self.seed < 0:
            raise ValueError("campaign.samples and campaign.seed must be >= 0")
        if not self.planners:
            raise ValueError("campaign.planners must name at least one planner")
        for p in self.planners + (() if self.baseline == "none" else (self.baseline,)):
            if p not in PLANNER_NAMES:
                raise ValueError(f"campaign: unknown planner {p!r} (planners: {', '.join(PLANNER_NAMES)})")
        if len(set(self.planners)) != len(self.planners):
            raise ValueError("campaign.planners names a planner twice")
        if not self.seeds or any(s < 0 for s in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"campaign.seeds must be distinct integers >= 0, got {list(self.seeds)!r}")
        if not self.scenarios:
            raise ValueError("campaign.scenarios must name at least one scenario")
        if not self.name.strip():
            raise ValueError("campaign.name must not be empty")


@dataclass(frozen=True)
class Thresholds:
    """``[thresholds]``: a run fails a threshold when

    mu_peak_max: its mu_peak exceeds this (0: the run's own mu_s, i.e. the object would slide);
    slid / tipped / lifted: true to count the run's ``slid`` / ``tipped`` / ``lifted`` metric;
    baseline_ratio_max: mu_peak / the baseline's mu_peak exceeds this (1.0: worse than doing
        nothing; 0 disables).
    ratio_floor: the ratio divides by max(baseline mu_peak, ratio_floor), so a world in which the
        baseline needs almost no friction (standing still) does not make 0.01 look a thousand
        times worse than 0.00001 (0.01: well below any mu_s).
    A lift-off (mu infinite) fails mu_peak_max and the ratio.
    """

    mu_peak_max: float = 0.0
    slid: bool = True
    tipped: bool = True
    lifted: bool = True
    baseline_ratio_max: float = 1.0
    ratio_floor: float = 0.01

    def validate(self) -> None:
        for name in ("mu_peak_max", "baseline_ratio_max", "ratio_floor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"thresholds.{name} must be a finite number >= 0, got {v!r}")

    def names(self) -> list[str]:
        """The threshold columns of a row (``fail_<name>``)."""
        out = ["mu_peak"]
        out += [n for n in ("slid", "tipped", "lifted") if getattr(self, n)]
        if self.baseline_ratio_max > 0:
            out.append("baseline_ratio")
        return out


@dataclass(frozen=True)
class Factor:
    """One factor: a configuration key and either ``values`` or a distribution."""

    key: str
    values: tuple | None = None
    distribution: str | None = None
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    levels: int = 0

    def from_unit(self, u: float):
        """The factor's value at quantile ``u`` in [0, 1) (lists: equal shares per value)."""
        if self.values is not None:
            return self.values[min(int(u * len(self.values)), len(self.values) - 1)]
        from scipy.stats import norm

        u = min(max(u, 1e-12), 1.0 - 1e-12)
        if self.distribution == "uniform":
            return self.low + u * (self.high - self.low)
        if self.distribution == "log-uniform":
            return math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        x = self.mean + self.std * float(norm.ppf(u))
        lo = -math.inf if self.low is None else self.low
        hi = math.inf if self.high is None else self.high
        return min(max(x, lo), hi)

    def grid_values(self) -> list:
        if self.values is not None:
            return list(self.values)
        return [self.from_unit((i + 0.5) / self.levels) for i in range(self.levels)]

    def representative(self):
        return self.grid_values()[0] if self.values is not None else self.from_unit(0.5)


@dataclass(frozen=True)
class RunTask:
    """One HIL run: everything a worker needs (picklable plain data)."""

    index: int
    key: str
    role: str                  # "run" or "baseline"
    planner: str
    scenario: str
    seed: int
    point: int                 # design point index
    factors: dict
    table: dict                # the configuration table (base + inline + factors)
    baseline_key: str | None = None


@dataclass
class CampaignSpec:
    path: Path | None
    campaign: CampaignSection
    thresholds: Thresholds
    factors: list[Factor]
    base_table: dict
    scenarios: list[str]
    points: list[dict] = field(default_factory=list)
    tasks: list[RunTask] = field(default_factory=list)
    text_hash: str = ""

    @property
    def factor_keys(self) -> list[str]:
        return [f.key for f in self.factors]


def _set_dotted(table: dict, dotted: str, value) -> None:
    parts = dotted.split(".")
    node = table
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"factors.{dotted!r}: {p!r} is a value, not a table")
        node = nxt
    node[parts[-1]] = value


def _merge(base: dict, top: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _flatten_factors(table: dict, prefix: str = "") -> dict[str, Any]:
    """Leaves of ``[factors]``: lists, or tables with a ``distribution`` key; both quoted
    (``"hil.drive.bandwidth_hz" = [...]``) and nested (``[factors.hil.drive]``) keys work."""
    out = {}
    for k, v in table.items():
        dotted = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and "distribution" not in v:
            out.update(_flatten_factors(v, dotted))
        else:
            out[dotted] = v
    return out


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _parse_factor(key: str, value) -> Factor:
    where = f"factors.{key!r}"
    if isinstance(value, list):
        if not value:
            raise ConfigError(f"{where}: the list of values is empty")
        return Factor(key, values=tuple(value))
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a list of values or a table with a distribution, got {value!r}")
    allowed = {"distribution", "low", "high", "mean", "std", "levels"}
    for k in value:
        if k not in allowed:
            raise ConfigError(f"unknown key '{where}.{k}' (known here: {', '.join(sorted(allowed))})")
    dist = value["distribution"]
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"{where}.distribution must be one of {', '.join(DISTRIBUTIONS)}, got {dist!r}")
    kw: dict[str, Any] = {"distribution": dist}
    for k in ("low", "high", "mean", "std"):
        if k in value:
            kw[k] = _number(f"{where}.{k}", value[k])
    levels = value.get("levels", 0)
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 0:
        raise ConfigError(f"{where}.levels must be an integer >= 0, got {levels!r}")
    kw["levels"] = levels
    if dist in ("uniform", "log-uniform"):
        if "low" not in kw or "high" not in kw or not kw["low"] < kw["high"]:
            raise ConfigError(f"{where}: a {dist} distribution needs low < high")
        if dist == "log-uniform" and kw["low"] <= 0:
            raise ConfigError(f"{where}: a log-uniform distribution needs low > 0")
        for k in ("mean", "std"):
            if k in kw:
                raise ConfigError(f"{where}.{k}: not a parameter of a {dist} distribution (low, high)")
    else:
        if "mean" not in kw or "std" not in kw or not kw["std"] > 0:
            raise ConfigError(f"{where}: a normal distribution needs mean and std > 0 (low / high clip it)")
    return Factor(key, **kw)


_RANGE = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*):(\d+)\.\.(\d+)$")


def expand_scenarios(entries, base_dir: Path | None) -> list[str]:
    """Scenario entries -> scenario specs: ``rough:0..9`` -> rough:0 ... rough:9; a relative
    ``.csv`` path is taken relative to the spec's folder."""
    out: list[str] = []
    for entry in entries:
        m = _RANGE.match(entry.strip())
        if m:
            a, b = int(m.group(2)), int(m.group(3))
            if b < a:
                raise ConfigError(f"campaign.scenarios: empty seed range in {entry!r}")
            out += [f"{m.group(1)}:{s}" for s in range(a, b + 1)]
        elif entry.lower().endswith(".csv") and base_dir is not None and not Path(entry).is_absolute():
            out.append(str((base_dir / entry).resolve()))
        else:
            out.append(entry.strip())
    if len(set(out)) != len(out):
        raise ConfigError("campaign.scenarios names a scenario twice")
    return out


def _design_points(c: CampaignSection, factors: list[Factor]) -> list[dict]:
    if not factors:
        return [{}]
    if c.design == "grid":
        for f in factors:
            if f.values is None and f.levels < 1:
                raise ConfigError(f"factors.{f.key!r}: a distribution in a grid design needs levels >= 1")
        combos = itertools.product(*[f.grid_values() for f in factors])
        return [dict(zip([f.key for f in factors], combo)) for combo in combos]
    d = len(factors)
    if c.design == "random":
        u = np.random.default_rng(c.seed).random((c.samples, d))
    else:
        from scipy.stats import qmc

        engine = qmc.LatinHypercube(d=d, seed=c.seed) if c.design == "lhs" else qmc.Sobol(d=d, scramble=True, seed=c.seed)
        u = engine.random(c.samples)
    return [{f.key: f.from_unit(float(u[i, j])) for j, f in enumerate(factors)} for i in range(c.samples)]


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)


_PLANNER_SECTION = {"unactuated": None, "washout": "washout", "oca": "oca", "gma-sine": "gma",
                    "gma-poly": "gma", "fmpa": "fmpa", "pendulum": "pendulum", "fmpa3": "fmpa3"}


def _relevant(config_dict: dict, scenario: str, planner: str) -> dict:
    """The resolved configuration less what the run cannot read: of ``[scenario]`` only the
    table of its own scenario or family (load_scenario reads no other; ``sill-left`` / ``sill-right``
    read ``sill``, ``turn:SEED`` reads ``turn_family``), of ``[planner]`` only the planner's own
    table (make_planner reads no other; unactuated reads none; fmpa3 on a 3-D scenario reads
    ``fmpa3d``). So the baseline of
    a campaign that sweeps a planner parameter, or a family's parameter, is one run, not many."""
    from hil.families import family_table, parse_family_spec
    from hil.scenarios3d import SCENARIO3D_NAMES, is_scenario3d

    out = dict(config_dict)
    try:
        family = parse_family_spec(scenario)
    except ValueError:
        family = None
    builtin = ("horizontal", "wave") + SCENARIO3D_NAMES
    own = (family_table(family[0]) if family else scenario.replace("-", "_") if scenario in builtin else None)
    out["scenario"] = {own: config_dict["scenario"][own]} if own in config_dict.get("scenario", {}) else {}
    if planner in _PLANNER_SECTION:
        section = _PLANNER_SECTION[planner]
        if section == "fmpa3" and is_scenario3d(scenario):
            section = "fmpa3d"  # fmpa3 runs as fmpa3d on a 3-D scenario ([planner.fmpa3d])
        out["planner"] = {section: config_dict["planner"][section]} if section else {}
    return out


def run_key(config_dict: dict, scenario: str, planner: str, seed: int) -> str:
    """16 hex digits of SHA-256 over the resolved configuration (the parts the run reads, see
    :func:`_relevant`), scenario, planner and seed; a trajectory file's content is hashed too."""
    config_dict = _relevant(config_dict, scenario, planner)
    scenario_id: Any = scenario
    if scenario.lower().endswith(".csv"):
        try:
            scenario_id = [scenario, hashlib.sha256(Path(scenario).read_bytes()).hexdigest()]
        except OSError:
            pass
    blob = json.dumps({"config": config_dict, "scenario": scenario_id, "planner": planner, "seed": seed},
                      sort_keys=True, default=_json_default)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def spec_from_dict(table: dict, path: Path | None = None, text_hash: str = "") -> CampaignSpec:
    """Validate a parsed spec and build its tasks; errors are ConfigErrors naming the key."""
    known = {"campaign", "config", "factors", "thresholds"}
    for k in table:
        if k not in known:
            raise ConfigError(f"unknown key {k!r} (known here: {', '.join(sorted(known))})")
    for k in known:
        if k in table and not isinstance(table[k], dict):
            raise ConfigError(f"{k}: expected a table [{k}]")
    campaign = _build(CampaignSection, table.get("campaign", {}), "campaign")
    thresholds = _build(Thresholds, table.get("thresholds", {}), "thresholds")
    base_dir = path.parent if path is not None else None
    base_table: dict = {}
    if campaign.config:
        cfg_path = Path(campaign.config)
        if not cfg_path.is_absolute() and base_dir is not None:
            cfg_path = base_dir / cfg_path
        base_table = read_toml(cfg_path, "configuration")
        try:
            config_from_dict(base_table)
        except ConfigError as exc:
            raise ConfigError(f"campaign.config {cfg_path}: {exc}") from exc
    base_table = _merge(base_table, table.get("config", {}))
    try:
        config_from_dict(base_table)
    except ConfigError as exc:
        raise ConfigError(f"[config]: {exc}") from exc
    factors = [_parse_factor(k, v) for k, v in _flatten_factors(table.get("factors", {})).items()]
    for f in factors:  # the key exists and takes the factor's kind of value
        if f.key in ("hil.seed",):
            raise ConfigError(f"factors.{f.key!r}: the HIL seed is campaign.seeds")
        trial = _merge(base_table, {})
        _set_dotted(trial, f.key, f.representative())
        try:
            config_from_dict(trial)
        except ConfigError as exc:
            raise ConfigError(f"factors.{f.key!r}: {exc}") from exc
    scenarios = expand_scenarios(campaign.scenarios, base_dir)
    spec = CampaignSpec(path, campaign, thresholds, factors, base_table, scenarios, text_hash=text_hash)
    spec.points = _design_points(campaign, factors)
    spec.tasks = _build_tasks(spec)
    return spec


def check_scenario(scenario: str, config) -> None:
    """Load ``scenario`` as its run will (3-D scenarios through :func:`hil.scenarios3d.
    load_scenario3d`): a ScenarioError names what is wrong."""
    from hil.scenarios3d import is_scenario3d, load_scenario3d
    from hil.vehicle import load_scenario

    if is_scenario3d(scenario):
        load_scenario3d(scenario, config.scenario.scenarios3d(), config.scenario)
    else:
        load_scenario(scenario, config.scenario)


def _build_tasks(spec: CampaignSpec) -> list[RunTask]:
    from hil.vehicle import ScenarioError

    c = spec.campaign
    tasks: list[RunTask] = []
    seen: dict[str, RunTask] = {}
    checked: set = set()
    for p_index, point in enumerate(spec.points):
        table = _merge(spec.base_table, {})
        for k, v in point.items():
            _set_dotted(table, k, v)
        try:
            config = config_from_dict(table)
        except ConfigError as exc:
            raise ConfigError(f"design point {p_index} ({json.dumps(point, default=_json_default)}): {exc}") from exc
        resolved = config_to_dict(config)
        for scenario in spec.scenarios:
            sc_id = (scenario, json.dumps(resolved["scenario"], sort_keys=True, default=_json_default))
            if sc_id not in checked:
                try:
                    check_scenario(scenario, config)
                except ScenarioError as exc:
                    raise ConfigError(f"campaign.scenarios: {exc}") from exc
                checked.add(sc_id)
            for seed in c.seeds:
                base_key = None
                if c.baseline != "none":
                    base_key = run_key(resolved, scenario, c.baseline, seed)
                    if base_key not in seen:
                        t = RunTask(len(tasks), base_key, "baseline", c.baseline, scenario, seed, p_index,
                                    point, table)
                        seen[base_key] = t
                        tasks.append(t)
                for planner in c.planners:
                    if planner == c.baseline:
                        continue
                    key = run_key(resolved, scenario, planner, seed)
                    if key in seen:
                        continue  # two design points that resolve to the same run (grid duplicates)
                    t = RunTask(len(tasks), key, "run", planner, scenario, seed, p_index, point, table, base_key)
                    seen[key] = t
                    tasks.append(t)
    return tasks


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a spec file; a ConfigError names the file and the key."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read campaign spec: {exc.strerror or exc}") from exc
    table = read_toml(path, "campaign spec")
    try:
        return spec_from_dict(table, path.resolve(), hashlib.sha256(raw).hexdigest())
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


# ------------------------------------------------------------------------ a small TOML writer


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def toml_dumps(table: dict, _prefix: str = "") -> str:
    """TOML text of a table of scalars, arrays and sub-tables (None values are left out: they
    mean the key's default)."""
    lines, subs = [], []
    for k, v in table.items():
        if v is None:
            continue
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = ""
    if lines:
        out += (f"[{_prefix}]\n" if _prefix else "") + "\n".join(lines) + "\n"
    for k, v in subs:
        sub = toml_dumps(v, f"{_prefix}.{k}" if _prefix else k)
        if sub:
            out += ("\n" if out else "") + sub
    return out
