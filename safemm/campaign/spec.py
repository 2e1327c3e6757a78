"""Campaign specs as data: a base scenario and what is randomized, loaded from TOML.

A campaign file names its base scenario (a built-in name or a scenario file, relative to
the campaign file) and holds a ``[campaign]`` table::

    scenario = "car_paper"

    [overrides]              # optional: fields of the base scenario replaced
    max_steps = 60
    planner = { candidates = 64 }

    [campaign]
    name = "car_paper"
    episodes = 1000
    seed = 0                 # base seed: episode i draws from SeedSequence([seed, i])

    [campaign.start]         # start state uniform in a box inside the safe box
    dims = [0, 1]
    lo = [-1.9, -1.0]
    hi = [-1.1, 1.0]

    [campaign.truth]         # "gp_prior", "random_wind" or "base"
    kind = "gp_prior"

    [campaign.obstacles]     # shift every unsafe box by up to `shift` per component
    shift = 0.25

    [campaign.observations]  # first observations uniform in a box of GP inputs
    count = 9

Every table and key is optional except ``scenario``, ``campaign.name`` and
``campaign.episodes``; unknown keys are errors (:class:`CampaignSpecError`) that name the
key and the closest known one. Key reference: ``docs/campaigns/README.md``.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safemm.scenario import PlannerConfig, Scenario, ScenarioError, load_scenario, scenario_to_dict

__all__ = [
    "CampaignSpecError",
    "StartSpec",
    "TruthSpec",
    "ObstacleSpec",
    "ObservationSpec",
    "RecordSpec",
    "CampaignSpec",
    "spec_from_dict",
    "load_spec",
    "spec_payload",
    "spec_from_payload",
    "TRUTH_KINDS",
]

TRUTH_KINDS = ("base", "gp_prior", "random_wind")
"""How an episode's ground truth is chosen: the base scenario's, a draw from the GP prior
of the scenario's kernel, or the seeded random wind family (quadrotor)."""

# which (system, plant) pairs each truth kind serves ("user": a user system, e.g. declared)
_TRUTH_USE = {
    "base": {("car", "ode"), ("car", "mujoco"), ("quadrotor", "ode"), ("quadrotor", "mujoco"),
             ("user", "ode"), ("user", "mujoco")},
    "gp_prior": {("car", "ode"), ("car", "mujoco"), ("quadrotor", "ode"), ("quadrotor", "mujoco"),
                 ("user", "ode")},
    "random_wind": {("quadrotor", "ode"), ("quadrotor", "mujoco")},
}


def _system_kind(base: Scenario) -> str:
    """``"car"``, ``"quadrotor"`` or ``"user"`` (any other system, e.g. declared)."""
    return base.system if base.system in ("car", "quadrotor") else "user"


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class CampaignSpecError(ValueError):
    """An invalid campaign spec; the message names the key path and the offending value."""


# ---------------------------------------------------------------------------------------
# small checked readers
# ---------------------------------------------------------------------------------------


def _keys(value: Any, path: str, required: tuple[str, ...], optional: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise CampaignSpecError(f"{path} must be a table, got {type(value).__name__} {value!r}")
    known = required + optional
    for key in value:
        if key not in known:
            hint = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
            tip = f"did you mean {hint[0]!r}?" if hint else f"known keys: {sorted(known)}"
            full = f"{path}.{key}" if path else key
            raise CampaignSpecError(f"unknown key {full!r} in {path or 'the top level'}; {tip}")
    missing = [k for k in required if k not in value]
    if missing:
        full = [f"{path}.{k}" if path else k for k in missing]
        raise CampaignSpecError(f"missing required key(s) {full} in {path or 'the top level'}")
    return value


def _num(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CampaignSpecError(f"{path} must be a number, got {type(value).__name__} {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise CampaignSpecError(f"{path} must be finite, got {out!r}")
    return out


def _pos(value: Any, path: str) -> float:
    out = _num(value, path)
    if out <= 0:
        raise CampaignSpecError(f"{path} must be positive, got {out!r}")
    return out


def _nonneg(value: Any, path: str) -> float:
    out = _num(value, path)
    if out < 0:
        raise CampaignSpecError(f"{path} must be >= 0, got {out!r}")
    return out


def _int(value: Any, path: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CampaignSpecError(f"{path} must be an integer, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise CampaignSpecError(f"{path} must be >= {minimum}, got {value}")
    return int(value)


def _vec(value: Any, path: str, size: int | None = None) -> tuple[float, ...]:
    if isinstance(value, (str, bytes, dict)) or not isinstance(value, (list, tuple)):
        raise CampaignSpecError(f"{path} must be a list, got {type(value).__name__} {value!r}")
    out = tuple(_num(v, f"{path}[{i}]") for i, v in enumerate(value))
    if size is not None and len(out) != size:
        raise CampaignSpecError(f"{path} has {len(out)} components, needs {size}: {list(out)}")
    return out


def _str(value: Any, path: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise CampaignSpecError(f"{path} must be a string, got {type(value).__name__} {value!r}")
    if choices is not None and value not in choices:
        hint = difflib.get_close_matches(value, choices, n=1)
        tip = f"; did you mean {hint[0]!r}?" if hint else ""
        raise CampaignSpecError(f"unknown {path} {value!r}; known: {list(choices)}{tip}")
    return value


# ---------------------------------------------------------------------------------------
# the spec
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StartSpec:
    """Start states drawn uniformly from a box inside the safe box."""

    lo: tuple[float, ...]
    """Lower corner, full state dimension n (state units); components not randomized
    equal the base scenario's ``x0``."""
    hi: tuple[float, ...]
    """Upper corner, shape (n,) (state units), ``lo <= hi``."""


@dataclass(frozen=True)
class TruthSpec:
    """How each episode's ground truth of the unknown function is chosen."""

    kind: str
    """``"base"`` (the base scenario's truth), ``"gp_prior"`` (a draw from ``GP(mean,
    k)`` with the scenario's kernel: the Bayesian setting of the paper's probability
    statement) or ``"random_wind"`` (the seeded :class:`~safemm.plants.RandomWind`
    family, quadrotor only)."""
    sigma_f: float | None = None
    """Signal variance of the prior (unit of ``w`` squared); None: the scenario's
    ``gp.sigma_f``. Only for ``"gp_prior"``."""
    length_scale: float | None = None
    """Length scale of the prior (m); None: the scenario's ``gp.length_scale``."""
    mean: float = 0.0
    """Constant prior mean (unit of ``w``); the learner's prior mean is 0."""
    margin: float | None = None
    """How far beyond the scenario's GP domain the draw extends on every side (m); the
    truth is clamped outside. None: two length scales."""
    step: float | None = None
    """Node spacing of the draw (m); None: ``length_scale / 8``."""
    clip: tuple[float, float] | None = None
    """Bounds on the drawn truth (unit of ``w``); None: an exact prior draw. The MuJoCo
    car needs the lost share below 1 (positive friction)."""


@dataclass(frozen=True)
class ObstacleSpec:
    """Random shifts of the unsafe boxes, keeping the safe box (and so every start) and
    the goal box clear."""

    shift: tuple[float, ...]
    """Largest shift per state component (state units, shape (n,)); each constrained
    component of each unsafe box moves by a uniform draw in ``[-shift, shift]``. A box
    whose draw would overlap the interior of the safe or goal box is drawn again (up to
    ``tries`` times, then left in place)."""
    tries: int = 200
    """Draws per box before it is left unshifted (1)."""


@dataclass(frozen=True)
class ObservationSpec:
    """The GP's first observations drawn uniformly from a box of GP inputs."""

    count: int
    """Number of first observations (1)."""
    lo: tuple[float, ...]
    """Lower corner of the sampling box, shape (q,) (unit of the GP inputs, m)."""
    hi: tuple[float, ...]
    """Upper corner, shape (q,) (m)."""


@dataclass(frozen=True)
class RecordSpec:
    """Which finished episodes are re-run with recordings (``.rrd``, ``.mcap``)."""

    failures: int = 10
    """At most this many episodes with an unsafe entry, a containment or band violation
    or an error (1)."""
    slowest: int = 2
    """Plus this many episodes with the largest planning time (1)."""
    unreached: int = 2
    """Plus this many episodes that did not reach the goal (1)."""


@dataclass(frozen=True)
class CampaignSpec:
    """A campaign: a base scenario, the number of episodes and what is randomized."""

    name: str
    """Identifier; the default output folder is ``logs/campaigns/<name>``."""
    base: Scenario
    """The base scenario with the spec's overrides applied."""
    source: str
    """The base scenario as named in the spec (built-in name or path)."""
    episodes: int
    """Number of episodes (1); raising it later extends the campaign (resume)."""
    seed: int = 0
    """Base seed (1): episode ``i``'s draws come from ``SeedSequence([seed, i])``."""
    vary_planner_seed: bool = True
    """Whether each episode gets its own planner seed (else the base scenario's)."""
    start: StartSpec | None = None
    """Start-state randomization; None: the base ``x0``."""
    truth: TruthSpec = TruthSpec("base")
    """Ground-truth randomization."""
    obstacles: ObstacleSpec | None = None
    """Unsafe-box shifts; None: the base boxes."""
    observations: ObservationSpec | None = None
    """First-observation randomization; None: the base ones."""
    record: RecordSpec = RecordSpec()
    """Which episodes are re-run with recordings."""
    timeout_s: float | None = None
    """Wall-time limit of one episode (s); an episode over it counts as a crashed worker
    (retried once, then an error row). None: no limit."""
    retries: int = 1
    """Re-runs of an episode whose worker crashed or timed out (1)."""
    text: str = ""
    """The spec file's text (kept with the results)."""
    table: dict = dataclasses.field(default_factory=dict, compare=False)
    """The validated ``[campaign]`` table as given (rebuilds the spec on a worker)."""

    @property
    def key(self) -> str:
        """Hash of everything that decides an episode's outcome (not ``episodes``,
        ``record``, ``timeout_s``, ``retries``): a results folder holds one key only."""
        payload = {
            "base": scenario_to_dict(self.base),
            "seed": self.seed,
            "vary_planner_seed": self.vary_planner_seed,
            "start": None if self.start is None else dataclasses.asdict(self.start),
            "truth": dataclasses.asdict(self.truth),
            "obstacles": None if self.obstacles is None else dataclasses.asdict(self.obstacles),
            "observations": None
            if self.observations is None
            else dataclasses.asdict(self.observations),
        }
        blob = json.dumps(payload, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


# ---------------------------------------------------------------------------------------
# parsing
# ---------------------------------------------------------------------------------------

_TOP = ("scenario",)
_TOP_OPT = ("overrides", "campaign")
_CAMPAIGN = ("name", "episodes")
_CAMPAIGN_OPT = (
    "seed", "vary_planner_seed", "start", "truth", "obstacles", "observations", "record",
    "timeout_s", "retries", "description",
)  # fmt: skip
_OVERRIDES = ("max_steps", "seed", "beta", "planner")
_PLANNER_KEYS = tuple(f.name for f in dataclasses.fields(PlannerConfig))


def _resolve_base(source: str, base_dir: Path | None) -> Scenario:
    from safemm.scenario import builtin_scenarios

    if source in builtin_scenarios():
        return load_scenario(source)
    path = Path(source)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if not path.is_file():
        raise CampaignSpecError(
            f"scenario = {source!r} is neither a built-in scenario ({builtin_scenarios()}) "
            f"nor a file (looked at {path})"
        )
    try:
        return load_scenario(path)
    except ScenarioError as exc:
        raise CampaignSpecError(f"scenario = {source!r}: {exc}") from exc


def _apply_overrides(base: Scenario, data: dict) -> Scenario:
    d = _keys(data, "overrides", (), _OVERRIDES)
    changes: dict[str, Any] = {}
    if "max_steps" in d:
        changes["max_steps"] = _int(d["max_steps"], "overrides.max_steps", 1)
    if "seed" in d:
        changes["seed"] = _int(d["seed"], "overrides.seed", 0)
    if "beta" in d:
        changes["gp"] = dataclasses.replace(base.gp, beta=_pos(d["beta"], "overrides.beta"))
    if "planner" in d:
        p = _keys(d["planner"], "overrides.planner", (), _PLANNER_KEYS)
        try:
            changes["planner"] = dataclasses.replace(base.planner, **p)
        except (ScenarioError, TypeError) as exc:
            raise CampaignSpecError(f"overrides.planner = {p!r}: {exc}") from exc
    if not changes:
        return base
    try:
        return dataclasses.replace(base, **changes)
    except ScenarioError as exc:
        raise CampaignSpecError(f"overrides: {exc}") from exc


def _parse_start(data: Any, base: Scenario) -> StartSpec:
    d = _keys(data, "campaign.start", ("lo", "hi"), ("dims",))
    n = len(base.x0)
    names = base.system_obj().state_names
    if "dims" in d:
        if not isinstance(d["dims"], list) or not d["dims"]:
            raise CampaignSpecError(f"campaign.start.dims must be a non-empty list, got {d['dims']!r}")
        dims = [_int(v, f"campaign.start.dims[{i}]") for i, v in enumerate(d["dims"])]
        bad = [i for i in dims if i >= n]
        if bad:
            raise CampaignSpecError(
                f"campaign.start.dims = {dims} has index(es) {bad} outside the state (n = {n})"
            )
        if len(set(dims)) != len(dims):
            raise CampaignSpecError(f"campaign.start.dims repeats an index: {dims}")
    else:
        dims = list(range(n))
    lo_d = _vec(d["lo"], "campaign.start.lo", len(dims))
    hi_d = _vec(d["hi"], "campaign.start.hi", len(dims))
    lo, hi = list(base.x0), list(base.x0)
    for k, i in enumerate(dims):
        if lo_d[k] > hi_d[k]:
            raise CampaignSpecError(
                f"campaign.start is inverted in {names[i]}: lo = {lo_d[k]!r} > hi = {hi_d[k]!r}"
            )
        lo[i], hi[i] = lo_d[k], hi_d[k]
    slo, shi = base.safe.lo.tolist(), base.safe.hi.tolist()
    out = [
        f"{names[i]}: [{lo[i]!r}, {hi[i]!r}] not in [{slo[i]!r}, {shi[i]!r}]"
        for i in range(n)
        if lo[i] < slo[i] or hi[i] > shi[i]
    ]
    if out:
        raise CampaignSpecError(f"campaign.start leaves the safe box in {'; '.join(out)}")
    return StartSpec(tuple(lo), tuple(hi))


def _parse_truth(data: Any, base: Scenario) -> TruthSpec:
    d = _keys(
        data, "campaign.truth", ("kind",),
        ("sigma_f", "length_scale", "mean", "margin", "step", "clip"),
    )  # fmt: skip
    kind = _str(d["kind"], "campaign.truth.kind", TRUTH_KINDS)
    use = (_system_kind(base), base.plant)
    if use not in _TRUTH_USE[kind]:
        ok = [k for k, u in _TRUTH_USE.items() if use in u]
        raise CampaignSpecError(
            f"campaign.truth.kind = {kind!r} does not serve the {base.system_obj().name} on "
            f"the {base.plant!r} plant; use one of {ok}"
        )
    extra = [k for k in d if k != "kind"]
    if kind != "gp_prior" and extra:
        raise CampaignSpecError(
            f"campaign.truth.{extra[0]} is only used by kind = 'gp_prior', not {kind!r}"
        )
    clip = None
    if "clip" in d:
        c = _vec(d["clip"], "campaign.truth.clip", 2)
        if c[0] > c[1]:
            raise CampaignSpecError(f"campaign.truth.clip = {list(c)} is inverted")
        clip = (c[0], c[1])
    if kind == "gp_prior" and base.system == "car" and base.plant == "mujoco":
        if clip is None or clip[1] >= 1.0:
            raise CampaignSpecError(
                "campaign.truth.clip = [lo, hi] with hi < 1 is needed for the MuJoCo car: its "
                f"patches' friction is mu_dry (1 - g) and must stay positive (got {clip!r})"
            )
    return TruthSpec(
        kind=kind,
        sigma_f=_pos(d["sigma_f"], "campaign.truth.sigma_f") if "sigma_f" in d else None,
        length_scale=_pos(d["length_scale"], "campaign.truth.length_scale")
        if "length_scale" in d
        else None,
        mean=_num(d.get("mean", 0.0), "campaign.truth.mean"),
        margin=_nonneg(d["margin"], "campaign.truth.margin") if "margin" in d else None,
        step=_pos(d["step"], "campaign.truth.step") if "step" in d else None,
        clip=clip,
    )


def _parse_obstacles(data: Any, base: Scenario) -> ObstacleSpec:
    d = _keys(data, "campaign.obstacles", ("shift",), ("tries",))
    n = len(base.x0)
    if not base.unsafe:
        raise CampaignSpecError(
            f"campaign.obstacles: the scenario {base.name!r} has no unsafe box to shift"
        )
    raw = d["shift"]
    if isinstance(raw, (int, float)) and not isinstance(raw, bool):
        shift = (_nonneg(raw, "campaign.obstacles.shift"),) * n
    else:
        shift = _vec(raw, "campaign.obstacles.shift", n)
        neg = [i for i, s in enumerate(shift) if s < 0]
        if neg:
            raise CampaignSpecError(
                f"campaign.obstacles.shift must be >= 0; component(s) {neg} are not: {list(shift)}"
            )
    tries = _int(d.get("tries", 200), "campaign.obstacles.tries", 1)
    return ObstacleSpec(shift, tries)


def _parse_observations(data: Any, base: Scenario) -> ObservationSpec:
    d = _keys(data, "campaign.observations", ("count",), ("lo", "hi"))
    system = base.system_obj()
    idx = list(system.gp_inputs)
    q = len(idx)
    count = _int(d["count"], "campaign.observations.count", 1)
    if ("lo" in d) != ("hi" in d):
        raise CampaignSpecError("campaign.observations needs both lo and hi, or neither")
    if "lo" in d:
        lo = _vec(d["lo"], "campaign.observations.lo", q)
        hi = _vec(d["hi"], "campaign.observations.hi", q)
    else:  # the safe box on the GP inputs, inside the GP domain
        lo = tuple(float(max(a, b)) for a, b in zip(base.safe.lo[idx], base.gp.domain_lo))
        hi = tuple(float(min(a, b)) for a, b in zip(base.safe.hi[idx], base.gp.domain_hi))
    bad = [i for i in range(q) if lo[i] > hi[i]]
    if bad:
        raise CampaignSpecError(
            f"campaign.observations box is inverted in component(s) {bad}: lo {list(lo)}, "
            f"hi {list(hi)}"
        )
    return ObservationSpec(count, lo, hi)


def _parse_record(data: Any) -> RecordSpec:
    d = _keys(data, "campaign.record", (), ("failures", "slowest", "unreached"))
    return RecordSpec(**{k: _int(v, f"campaign.record.{k}") for k, v in d.items()})


def spec_from_dict(data: dict, base_dir: Path | None = None, text: str = "") -> CampaignSpec:
    """Build and validate a campaign from its plain-data (TOML) form.

    Parameters
    ----------
    data : dict
        The parsed TOML document (see the module docstring).
    base_dir : Path, optional
        Folder that a relative ``scenario`` path is resolved against (the spec's folder).
    text : str
        The source text, kept with the results.

    Raises
    ------
    CampaignSpecError
        On an unknown key (naming it and the closest known one), a missing key, a wrong
        type or value, or a base scenario that does not load.
    """
    top = _keys(data, "", _TOP, _TOP_OPT)
    source = _str(top["scenario"], "scenario")
    base = _resolve_base(source, base_dir)
    if "overrides" in top:
        base = _apply_overrides(base, top["overrides"])
    if "campaign" not in top:
        raise CampaignSpecError("missing required table [campaign]")
    return _from_campaign(base, source, top["campaign"], text)


def _from_campaign(base: Scenario, source: str, table: Any, text: str) -> CampaignSpec:
    c = _keys(table, "campaign", _CAMPAIGN, _CAMPAIGN_OPT)
    name = _str(c["name"], "campaign.name")
    if not _NAME.match(name):
        raise CampaignSpecError(
            f"campaign.name = {name!r} must be letters, digits, '_', '-' or '.' (it names a folder)"
        )
    if "description" in c:
        _str(c["description"], "campaign.description")
    vary = c.get("vary_planner_seed", True)
    if not isinstance(vary, bool):
        raise CampaignSpecError(f"campaign.vary_planner_seed must be true or false, got {vary!r}")
    return CampaignSpec(
        name=name,
        base=base,
        source=source,
        episodes=_int(c["episodes"], "campaign.episodes", 1),
        seed=_int(c.get("seed", 0), "campaign.seed"),
        vary_planner_seed=vary,
        start=_parse_start(c["start"], base) if "start" in c else None,
        truth=_parse_truth(c["truth"], base) if "truth" in c else TruthSpec("base"),
        obstacles=_parse_obstacles(c["obstacles"], base) if "obstacles" in c else None,
        observations=_parse_observations(c["observations"], base) if "observations" in c else None,
        record=_parse_record(c["record"]) if "record" in c else RecordSpec(),
        timeout_s=_pos(c["timeout_s"], "campaign.timeout_s") if "timeout_s" in c else None,
        retries=_int(c.get("retries", 1), "campaign.retries"),
        text=text,
        table=dict(c),
    )


def spec_payload(spec: CampaignSpec) -> dict:
    """The spec as plain data (the base scenario as its dict form, the campaign table):
    what workers receive, so that a worker whose code differs in ways that do not matter
    (or that runs on another node, without the spec's files) rebuilds the same spec."""
    return {"scenario": scenario_to_dict(spec.base), "source": spec.source,
            "campaign": spec.table, "text": spec.text}


def spec_from_payload(payload: dict) -> CampaignSpec:
    """Inverse of :func:`spec_payload`."""
    from safemm.scenario import scenario_from_dict

    base = scenario_from_dict(payload["scenario"])
    return _from_campaign(base, payload["source"], payload["campaign"], payload["text"])


def load_spec(path: str | Path) -> CampaignSpec:
    """Load and validate a campaign file; errors start with the file.

    ``path`` may also be a bare name ``NAME``, read as ``campaigns/NAME.toml`` in the
    working directory (the example specs of the repository).

    Raises
    ------
    FileNotFoundError
        If no such file exists.
    CampaignSpecError
        If the file is not valid TOML or not a valid campaign.
    """
    p = Path(path)
    if not p.is_file() and p.suffix != ".toml" and (Path("campaigns") / f"{path}.toml").is_file():
        p = Path("campaigns") / f"{path}.toml"
    if not p.is_file():
        known = sorted(q.stem for q in Path("campaigns").glob("*.toml")) if Path("campaigns").is_dir() else []
        raise FileNotFoundError(
            f"no campaign file {str(path)!r} (resolved: {p.resolve()}); specs in ./campaigns: {known}"
        )
    try:  # "utf-8-sig": a byte-order mark is accepted
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CampaignSpecError(f"{p}: not a text (UTF-8) file, so not a campaign TOML: byte at "
                                f"offset {exc.start}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignSpecError(f"{p}: not valid TOML: {exc}") from exc
    try:
        return spec_from_dict(data, base_dir=p.parent, text=text)
    except CampaignSpecError as exc:
        raise CampaignSpecError(f"{p}: {exc}") from exc
