"""Study designs: a TOML file that says what a study runs (``serve``, ``simulate``, ``sweep``).

The paper's study is the default, :data:`PAPER_DESIGN` (``app/experiment/designs/paper.toml``);
it gives exactly the built-in protocol (:meth:`Protocol.for_participant`), targets
(:func:`app.experiment.targets.reachable_targets` with ``SessionConfig``'s defaults) and
tolerances. A design's tables and keys (every key is checked; an unknown one is an error that
names it and the file):

``[study]``
    ``name`` (text), ``description`` (text, optional).
``[[conditions]]`` (one or more, in the order of participant index 0)
    ``label`` (text, unique: what the report calls the condition), ``mapping`` (a mode name
    :func:`app.experiment.mapping.parse_mode` knows; one condition per mode, because the
    database records a trial by its mode), ``params`` (optional table: keyword arguments of
    :class:`app.experiment.session.SessionConfig`, e.g. ``wand_length_m``; one session has one
    configuration, so two conditions may not give one parameter different values).
``[trials]``
    ``per_condition`` (1..99; 7), ``without_feedback`` (trial numbers; [4, 6]),
    ``counterbalancing`` (``"latin"``: a balanced Latin square, with two conditions the
    paper's alternation; ``"none"``), ``questionnaires`` (``"session"`` or ``"mode"``).
``[tolerances]``
    ``position_m``, ``angle_deg``, ``dwell_s`` (a target is reached when the effector stays
    within both for the dwell), ``start_position_m``, ``start_angle_deg`` (a trial starts when
    the hand and the robot are that close to the start).
``[targets]``
    ``use`` (the set every trial uses), ``[targets.sets.NAME]`` (the sets; ``paper``,
    ``translation`` and ``rotation`` exist without being written, with the paper's sizes):

    - ``kind = "fibonacci"``: ``n_outer`` outer targets ``distance_m`` along Fibonacci
      directions, each rotated by up to ``max_rotation_deg`` about a random axis from ``seed``
      (default: the study's seed), the unreachable ones redrawn (the paper's; see
      :mod:`app.experiment.targets`).
    - ``kind = "translation"``: the same without rotation (``n_outer``, ``distance_m``).
    - ``kind = "rotation"``: rotations in place, ``rotation_deg`` about the Fibonacci
      directions as axes (``n_outer``, ``rotation_deg``).
    - ``kind = "random"``: directions uniform on the sphere, distance uniform in
      ``[min_distance_m, distance_m]``, rotation up to ``max_rotation_deg``, all drawn from the
      set's own ``seed`` (required: the same targets for every study seed); an unreachable
      target is drawn again from that seed and its number.
    - ``kind = "poses"``: ``poses = [{offset_m = [x, y, z], rotation_deg = [rx, ry, rz]}, ...]``:
      each outer hand target as the start pose moved by ``offset_m`` (world frame) and turned
      about the palm by the rotation vector ``rotation_deg`` (world frame, degrees).

    Every outer target is followed by the centre (the start), as in the paper. Every set is
    checked for reachability (IK with margins, :mod:`app.experiment.targets`): ``fibonacci``
    and ``translation`` redraw an unreachable target's rotation, ``random`` redraws the whole
    target from the set's seed, ``rotation`` is used as given, and ``poses`` (which cannot be
    redrawn) are refused when one is out of reach, naming it (:func:`build_targets`).

Errors are :class:`DesignError` (``FILE: KEY: why``, one line); the commands print it and exit 2.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from app.errors import WandError
from app.experiment.layout import Layout
from app.experiment.mapping import Mode, parse_mode
from app.experiment.protocol import (
    COUNTERBALANCINGS,
    MAX_TRIALS_PER_MODE,
    QUESTIONNAIRE_TIMINGS,
    Counterbalancing,
    Protocol,
    ProtocolError,
    QuestionnaireTiming,
)
from app.experiment.session import SessionConfig
from app.experiment.targets import (
    DEFAULT_MAX_REDRAWS,
    REDRAW_STREAM,
    ReachabilityReport,
    ReachableTargets,
    check_reachability,
    fibonacci_sphere,
    reachable_outer_targets,
    reachable_targets,
    targets_from_hands,
)

#: The packaged default design (the paper's study).
PAPER_DESIGN_NAME = "paper.toml"
TARGET_KINDS = ("fibonacci", "translation", "rotation", "random", "poses")
#: SessionConfig fields a design sets through its own tables (or the command line), never
#: through a condition's ``params``.
RESERVED_PARAMS = frozenset(
    {
        "seed",
        "n_targets",
        "target_distance_m",
        "max_rotation_deg",
        "control_period_s",
        "sample_rate_hz",
        "position_tolerance_m",
        "angle_tolerance_deg",
        "dwell_s",
        "start_position_tolerance_m",
        "start_angle_tolerance_deg",
    }
)
#: Fields a sweep may not vary directly: the target set's and the command line's.
_NOT_OVERRIDDEN = frozenset(
    {"seed", "n_targets", "target_distance_m", "max_rotation_deg", "control_period_s",
     "sample_rate_hz"}
)  # fmt: skip
_TOLERANCES = {
    "position_m": "position_tolerance_m",
    "angle_deg": "angle_tolerance_deg",
    "dwell_s": "dwell_s",
    "start_position_m": "start_position_tolerance_m",
    "start_angle_deg": "start_angle_tolerance_deg",
}


class DesignError(WandError, ValueError):
    """A study design file that cannot be used; the message names the file and the key."""


def paper_design_text() -> str:
    """The packaged paper design's text."""
    return (resources.files("app.experiment") / "designs" / PAPER_DESIGN_NAME).read_text("utf-8")


@dataclass(frozen=True)
class ConditionSpec:
    """One condition: a label, a mapping mode and its session parameters."""

    label: str
    mode: Mode
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TargetSet:
    """One target set of a design (see the module docstring for the kinds)."""

    name: str
    kind: str
    n_outer: int = 15
    distance_m: float = 0.15
    min_distance_m: float = 0.15
    max_rotation_deg: float = 45.0
    rotation_deg: float = 45.0
    seed: int | None = None
    poses: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: The sets every design has unless it defines a set of the same name.
BUILTIN_SETS: dict[str, TargetSet] = {
    "paper": TargetSet("paper", "fibonacci"),
    "translation": TargetSet("translation", "translation", max_rotation_deg=0.0),
    "rotation": TargetSet("rotation", "rotation", distance_m=0.0),
}


@dataclass(frozen=True)
class Design:
    """A parsed study design (:func:`load_design`, :func:`parse_design`)."""

    source: str
    text: str
    name: str
    description: str
    conditions: tuple[ConditionSpec, ...]
    per_condition: int
    without_feedback: tuple[int, ...]
    counterbalancing: Counterbalancing
    questionnaires: QuestionnaireTiming
    tolerances: dict[str, float]
    target_sets: dict[str, TargetSet]
    targets: str
    #: Parameters set after parsing (a sweep's varied values), applied last.
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def sha256(self) -> str:
        """The hash of the file's text (what the database stores beside the text)."""
        return hashlib.sha256(self.text.encode("utf-8")).hexdigest()

    @property
    def target_set(self) -> TargetSet:
        return self.target_sets[self.targets]

    @property
    def modes(self) -> tuple[Mode, ...]:
        return tuple(c.mode for c in self.conditions)

    def label_of(self, mode: Mode | str) -> str:
        """The label of the condition with ``mode`` (the mode's name when there is none)."""
        mode = parse_mode(mode)
        return next((c.label for c in self.conditions if c.mode is mode), mode.value)

    def protocol(self, index: int) -> Protocol:
        """Participant ``index``'s protocol."""
        return Protocol.from_schedule(
            index,
            self.modes,
            self.per_condition,
            self.without_feedback,
            self.counterbalancing,
            self.questionnaires,
        )

    def session_params(self) -> dict[str, Any]:
        """The SessionConfig keyword arguments the design sets (conditions, tolerances,
        target set, overrides)."""
        params: dict[str, Any] = {}
        for condition in self.conditions:
            params.update(condition.params)
        params.update(self.tolerances)
        ts = self.target_set
        params["n_targets"] = 2 * (len(ts.poses) if ts.kind == "poses" else ts.n_outer)
        if ts.kind != "poses":  # what the set asks for, recorded with the session
            params["target_distance_m"] = ts.distance_m
            params["max_rotation_deg"] = (
                ts.rotation_deg if ts.kind == "rotation" else ts.max_rotation_deg
            )
        params.update(self.overrides)
        return params

    def session_config(self, **base: Any) -> SessionConfig:
        """The session's configuration: ``base`` (the command line's: control period, sample
        rate, seed) with the design's parameters over it.

        Raises:
            DesignError: a parameter SessionConfig refuses.
        """
        try:
            return SessionConfig(**{**base, **self.session_params()})
        except (TypeError, ValueError) as exc:
            raise DesignError(f"{self.source}: {exc}") from exc

    def with_overrides(self, **values: Any) -> Design:
        """This design with a sweep's values: ``targets`` (a set's name) or a SessionConfig
        parameter (``wand_length`` stands for ``wand_length_m``; see :func:`resolve_parameter`).

        Raises:
            DesignError: an unknown set or parameter, or a value of the wrong type.
        """
        overrides = dict(self.overrides)
        targets = self.targets
        for key, value in values.items():
            if key == "targets":
                if value not in self.target_sets:
                    raise DesignError(
                        f"{self.source}: targets: no target set {value!r} (sets: "
                        f"{', '.join(sorted(self.target_sets))})"
                    )
                targets = str(value)
                continue
            name = resolve_parameter(key, self.source)
            if name in _NOT_OVERRIDDEN:
                raise DesignError(
                    f"{self.source}: {key}: set by the target set or the command line, not "
                    "varied as a parameter (vary targets=SET instead, or give --seed)"
                )
            overrides[name] = _typed(name, value, f"{self.source}: {key}")
        return dataclasses.replace(self, targets=targets, overrides=overrides)

    def with_target_count(self, n_targets: int) -> Design:
        """This design with ``n_targets`` targets per trial (``n_targets / 2`` outer ones) in
        its target set (simulate's ``--targets``, for short runs).

        Raises:
            DesignError: an odd or too small count, or a set of explicit poses.
        """
        if n_targets < 2 or n_targets % 2:
            raise DesignError(f"{self.source}: targets per trial must be even and >= 2")
        ts = self.target_set
        if ts.kind == "poses":
            if 2 * len(ts.poses) == n_targets:
                return self
            raise DesignError(
                f"{self.source}: targets.sets.{ts.name}: {len(ts.poses)} explicit poses give "
                f"{2 * len(ts.poses)} targets per trial, not {n_targets}"
            )
        sets = {**self.target_sets, ts.name: dataclasses.replace(ts, n_outer=n_targets // 2)}
        return dataclasses.replace(self, target_sets=sets)

    def make_targets(self, robot: Any, layout: Layout, seed: int) -> ReachableTargets:
        """Every mode's trial targets for a session of study seed ``seed``.

        Raises:
            DesignError: a list of poses with one out of reach (see :func:`build_targets`).
        """
        try:
            return build_targets(self.target_set, robot, layout, seed)
        except DesignError as exc:
            raise DesignError(f"{self.source}: {exc}") from exc

    def summary(self) -> dict[str, Any]:
        """Plain values describing the design (stored in a session's config_json)."""
        return {
            "name": self.name,
            "sha256": self.sha256,
            "conditions": [
                {"label": c.label, "mode": c.mode.value, "params": c.params}
                for c in self.conditions
            ],
            "targets": self.targets,
            "overrides": self.overrides,
        }


def resolve_parameter(key: str, source: str = "") -> str:
    """A SessionConfig field named by ``key`` (``wand_length`` -> ``wand_length_m``).

    Raises:
        DesignError: no such field.
    """
    names = {f.name for f in dataclasses.fields(SessionConfig)}
    for candidate in (key, f"{key}_m", f"{key}_deg", f"{key}_s"):
        if candidate in names:
            return candidate
    raise DesignError(
        f"{source + ': ' if source else ''}{key}: not a session parameter (known: "
        f"{', '.join(sorted(names))}, or targets)"
    )


def _typed(name: str, value: Any, where: str) -> Any:
    """``value`` checked against SessionConfig field ``name``'s default's type."""
    default = next(f.default for f in dataclasses.fields(SessionConfig) if f.name == name)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise DesignError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise DesignError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DesignError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise DesignError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise DesignError(f"{where}: expected text, got {value!r}")
        return value
    return value


# --------------------------------------------------------------------------- parsing


class _Table:
    """A TOML table read key by key; :meth:`done` refuses the keys nobody asked for."""

    def __init__(self, data: Any, where: str, source: str) -> None:
        if not isinstance(data, dict):
            raise DesignError(f"{source}: {where}: expected a table, got {data!r}")
        self.data = data
        self.where = where
        self.source = source
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def error(self, name: str, why: str) -> DesignError:
        return DesignError(f"{self.source}: {self.key(name)}: {why}")

    def get(self, name: str, kind: type | tuple[type, ...], default: Any = ...) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                raise self.error(name, "missing")
            return default
        value = self.data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise self.error(name, f"expected {names}, got {value!r}")
        return value

    def number(self, name: str, default: float, minimum: float = 0.0) -> float:
        value = float(self.get(name, (int, float), default))
        if not (math.isfinite(value) and value >= minimum):
            raise self.error(name, f"expected a finite number >= {minimum}, got {value}")
        return value

    def integer(self, name: str, default: Any, lo: int, hi: int) -> int:
        value = int(self.get(name, int, default))
        if not lo <= value <= hi:
            raise self.error(name, f"expected an integer in {lo}..{hi}, got {value}")
        return value

    def table(self, name: str, default: Any = ...) -> _Table:
        value = self.get(name, dict, {} if default is ... else default)
        return _Table(value, self.key(name), self.source)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            known = ", ".join(sorted(self.used)) or "none"
            raise self.error(unknown[0], f"unknown key (known here: {known})")


def load_design(path: str | Path | None = None) -> Design:
    """The design in file ``path`` (None: the packaged paper design).

    Raises:
        DesignError: the file cannot be read or is not a valid design.
    """
    if path is None:
        return parse_design(paper_design_text(), f"<packaged {PAPER_DESIGN_NAME}>")
    file = Path(path)
    try:
        text = file.read_text("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DesignError(f"{file}: cannot read the design: {exc}") from exc
    return parse_design(text, str(file))


def parse_design(text: str, source: str = "<design>") -> Design:
    """A design from its TOML ``text``; ``source`` names it in errors.

    Raises:
        DesignError: invalid TOML, a missing, unknown or invalid key.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DesignError(f"{source}: not valid TOML: {exc}") from exc
    root = _Table(data, "", source)
    for key in data:  # a misspelt table first, before the keys it should have held are missed
        if key not in ("study", "conditions", "trials", "tolerances", "targets"):
            raise root.error(
                key, "unknown key (known: study, conditions, trials, tolerances, targets)"
            )
    study = root.table("study")
    name = study.get("name", str)
    description = study.get("description", str, "")
    study.done()

    conditions = _conditions(root.get("conditions", list), source)

    trials = root.table("trials")
    per_condition = trials.integer("per_condition", 7, 1, MAX_TRIALS_PER_MODE)
    hidden = trials.get("without_feedback", list, [4, 6])
    if not all(isinstance(n, int) and not isinstance(n, bool) for n in hidden):
        raise trials.error("without_feedback", f"expected a list of trial numbers, got {hidden}")
    if any(not 1 <= n <= per_condition for n in hidden):
        raise trials.error(
            "without_feedback", f"trial numbers must be in 1..{per_condition}, got {hidden}"
        )
    counterbalancing = trials.get("counterbalancing", str, "latin")
    if counterbalancing not in COUNTERBALANCINGS:
        raise trials.error(
            "counterbalancing",
            f"expected one of {', '.join(COUNTERBALANCINGS)}, got {counterbalancing!r}",
        )
    questionnaires = trials.get("questionnaires", str, "session")
    if questionnaires not in QUESTIONNAIRE_TIMINGS:
        raise trials.error(
            "questionnaires",
            f"expected one of {', '.join(QUESTIONNAIRE_TIMINGS)}, got {questionnaires!r}",
        )
    trials.done()

    tol = root.table("tolerances")
    tolerances = {}
    for key, config_name in _TOLERANCES.items():
        if key in tol.data:
            tolerances[config_name] = tol.number(key, 0.0)
            if tolerances[config_name] <= 0 and key != "dwell_s":
                raise tol.error(key, "must be > 0")
        tol.used.add(key)
    tol.done()

    targets = root.table("targets")
    sets = dict(BUILTIN_SETS)
    sets_table = targets.table("sets")
    for set_name in sets_table.data:
        sets[set_name] = _target_set(set_name, sets_table.table(set_name), source)
    sets_table.done()
    use = targets.get("use", str, "paper")
    if use not in sets:
        raise targets.error("use", f"no target set {use!r} (sets: {', '.join(sorted(sets))})")
    targets.done()
    root.done()

    design = Design(
        source=source,
        text=text,
        name=name,
        description=description,
        conditions=conditions,
        per_condition=per_condition,
        without_feedback=tuple(sorted(set(hidden))),
        counterbalancing=counterbalancing,
        questionnaires=questionnaires,
        tolerances=tolerances,
        target_sets=sets,
        targets=use,
    )
    design.session_config()  # SessionConfig's own checks, now, with the file's name
    try:
        design.protocol(0)
    except ProtocolError as exc:
        raise DesignError(f"{source}: {exc}") from exc
    return design


def _conditions(items: list[Any], source: str) -> tuple[ConditionSpec, ...]:
    if not items:
        raise DesignError(f"{source}: conditions: a design needs at least one condition")
    conditions: list[ConditionSpec] = []
    set_by: dict[str, tuple[str, Any]] = {}
    for i, item in enumerate(items):
        table = _Table(item, f"conditions[{i}]", source)
        label = table.get("label", str)
        if not label.strip():
            raise table.error("label", "must not be empty")
        mapping = table.get("mapping", str)
        try:
            mode = parse_mode(mapping)
        except WandError as exc:
            raise table.error("mapping", str(exc)) from exc
        params_table = table.table("params")
        params: dict[str, Any] = {}
        for key, value in params_table.data.items():
            where = f"{source}: {params_table.key(key)}"
            names = {f.name for f in dataclasses.fields(SessionConfig)}
            if key not in names:
                raise DesignError(
                    f"{where}: unknown parameter (session parameters: "
                    f"{', '.join(sorted(names - RESERVED_PARAMS))})"
                )
            if key in RESERVED_PARAMS:
                raise DesignError(f"{where}: set by the design's other tables, not by a condition")
            params[key] = _typed(key, value, where)
            if key in set_by and set_by[key][1] != params[key]:
                raise DesignError(
                    f"{where}: {set_by[key][0]} sets it to {set_by[key][1]!r}; one session has "
                    "one value of each parameter"
                )
            set_by[key] = (params_table.key(key), params[key])
            params_table.used.add(key)
        table.done()
        if any(c.label == label for c in conditions):
            raise table.error("label", f"{label!r} is used by another condition")
        if any(c.mode is mode for c in conditions):
            raise table.error(
                "mapping", f"{mode.value!r} is used by another condition (one condition per mode)"
            )
        conditions.append(ConditionSpec(label, mode, params))
    return tuple(conditions)


def _target_set(name: str, table: _Table, source: str) -> TargetSet:
    kind = table.get("kind", str)
    if kind not in TARGET_KINDS:
        raise table.error("kind", f"expected one of {', '.join(TARGET_KINDS)}, got {kind!r}")
    base = BUILTIN_SETS["paper"]
    values: dict[str, Any] = {"name": name, "kind": kind}
    if kind != "poses":
        values["n_outer"] = table.integer("n_outer", base.n_outer, 1, 500)
    if kind in ("fibonacci", "translation", "random"):
        values["distance_m"] = table.number("distance_m", base.distance_m)
    if kind in ("fibonacci", "random"):
        values["max_rotation_deg"] = table.number("max_rotation_deg", base.max_rotation_deg)
        if values["max_rotation_deg"] > 180:
            raise table.error("max_rotation_deg", "must be at most 180")
    if kind == "translation":
        values["max_rotation_deg"] = 0.0
    if kind == "rotation":
        values["distance_m"] = 0.0
        values["rotation_deg"] = table.number("rotation_deg", base.rotation_deg)
        if values["rotation_deg"] > 180:
            raise table.error("rotation_deg", "must be at most 180")
    if kind == "fibonacci":
        values["seed"] = table.get("seed", int, None)
    if kind == "random":
        values["seed"] = table.get("seed", int)
        values["min_distance_m"] = table.number("min_distance_m", values["distance_m"])
        if values["min_distance_m"] > values["distance_m"]:
            raise table.error("min_distance_m", "must be at most distance_m")
    if kind == "poses":
        poses = table.get("poses", list)
        if not poses:
            raise table.error("poses", "needs at least one pose")
        parsed = []
        for i, item in enumerate(poses):
            pose = _Table(item, f"{table.key('poses')}[{i}]", source)
            offset = _vector(pose, "offset_m")
            rotation = _vector(pose, "rotation_deg", (0.0, 0.0, 0.0))
            pose.done()
            parsed.append((offset, rotation))
        values["poses"] = tuple(parsed)
    table.done()
    return TargetSet(**values)


def _vector(table: _Table, name: str, default: Any = ...) -> tuple[float, float, float]:
    value = table.get(name, list, default if default is ... else list(default))
    if len(value) != 3 or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value
    ):
        raise table.error(name, f"expected three finite numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


# --------------------------------------------------------------------------- targets


def build_targets(ts: TargetSet, robot: Any, layout: Layout, seed: int) -> ReachableTargets:
    """The target set's trial targets in every mode, and their reachability.

    ``fibonacci`` and ``translation`` sets redraw an unreachable target's rotation
    (:func:`app.experiment.targets.reachable_targets`); a ``random`` set redraws the whole
    target (direction, distance, rotation) from the target's own stream
    ``default_rng([seed, REDRAW_STREAM, k])``, up to ``DEFAULT_MAX_REDRAWS`` times
    (:func:`app.experiment.targets.reachable_outer_targets`: the first draws are the set's, so a
    reachable target is the same as without redraws, whatever its neighbours needed). A
    ``rotation`` set is checked and used as given; a list of ``poses`` cannot be redrawn: one
    that is out of reach is refused.

    Raises:
        DesignError: a ``poses`` set with a pose out of reach (named, with why).
    """
    if ts.kind in ("fibonacci", "translation"):
        return reachable_targets(
            robot,
            layout,
            ts.seed if ts.seed is not None else seed,
            n_outer=ts.n_outer,
            distance_m=ts.distance_m,
            max_rotation_deg=ts.max_rotation_deg,
        )
    if ts.kind == "random":
        T_start = layout.T_world_hand_start
        if ts.seed is None:  # parse_design requires it; a set built in code may lack it
            raise DesignError(f"targets.sets.{ts.name}: a random set needs its seed")
        set_seed = ts.seed
        first = _random_offsets(ts, np.random.default_rng(set_seed), ts.n_outer)

        def tries(k: int) -> Iterator[tuple[pin.SE3, float]]:
            yield _offset_hand(T_start, *first[k]), float(np.linalg.norm(first[k][1]))
            rng = np.random.default_rng([set_seed, REDRAW_STREAM, k])
            for _ in range(DEFAULT_MAX_REDRAWS):
                offset, rotvec = _random_offsets(ts, rng, 1)[0]
                yield _offset_hand(T_start, offset, rotvec), float(np.linalg.norm(rotvec))

        return reachable_outer_targets(robot, layout, [tries(k) for k in range(ts.n_outer)])
    hands = hand_targets(ts, layout)
    by_mode = {mode: targets_from_hands(mode, layout, hands) for mode in Mode}
    report = check_reachability(robot, layout, by_mode)
    if ts.kind == "poses" and not report.ok:
        raise DesignError(_unreachable_poses(ts, report))
    return ReachableTargets(by_mode, report)


def _unreachable_poses(ts: TargetSet, report: ReachabilityReport) -> str:
    """The error for a ``poses`` set with poses out of reach: each pose, and why."""
    why: dict[int, str] = {}
    for r in report.failures:
        if r.kind == "outer":
            why.setdefault(r.index // 2, f"{r.mode.value}: {'; '.join(r.problems)}")
    parts = []
    for k, text in sorted(why.items()):
        offset, rotation = ts.poses[k]
        parts.append(
            f"poses[{k}] (offset_m = {list(offset)}, rotation_deg = {list(rotation)}) is out "
            f"of reach ({text})"
        )
    return (
        f"targets.sets.{ts.name}: {'; '.join(parts)}; a list of poses is used as given, not "
        "redrawn: move or remove the pose"
    )


def _random_offsets(
    ts: TargetSet, rng: np.random.Generator, n: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` draws of a ``random`` set: (translation m, rotation vector rad), world frame."""
    offsets = []
    for _ in range(n):
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        distance = float(rng.uniform(ts.min_distance_m, ts.distance_m))
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = math.radians(float(rng.uniform(0.0, ts.max_rotation_deg)))
        offsets.append((distance * direction, angle * axis))
    return offsets


def _offset_hand(T_start: pin.SE3, translation: np.ndarray, rotvec: np.ndarray) -> pin.SE3:
    """The start pose moved by ``translation`` and turned about the palm by ``rotvec`` (W)."""
    return pin.SE3(pin.exp3(rotvec) @ T_start.rotation, T_start.translation + translation)


def hand_targets(ts: TargetSet, layout: Layout) -> list[pin.SE3]:
    """The outer hand targets of a ``rotation``, ``random`` or ``poses`` set (world frame)."""
    T_start = layout.T_world_hand_start
    offsets: list[tuple[np.ndarray, np.ndarray]] = []  # (translation, rotation vector in rad)
    if ts.kind == "rotation":
        angle = math.radians(ts.rotation_deg)
        offsets = [(np.zeros(3), angle * axis) for axis in fibonacci_sphere(ts.n_outer)]
    elif ts.kind == "random":  # the first draws (build_targets redraws the unreachable ones)
        offsets = _random_offsets(ts, np.random.default_rng(ts.seed), ts.n_outer)
    elif ts.kind == "poses":
        offsets = [
            (np.array(offset), np.radians(np.array(rotation))) for offset, rotation in ts.poses
        ]
    else:
        raise DesignError(f"target set {ts.name}: kind {ts.kind!r} has no explicit hand targets")
    return [_offset_hand(T_start, translation, rotvec) for translation, rotvec in offsets]
