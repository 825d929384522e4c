"""``PipelineConfig``: every option of a run, declared once.

A field declared with ``option(...)`` is an option of a run: the command line's flags (``gpsfusion
run`` and ``reproduce``), the study's method labels (``iba+warm+global+fw30``), the run directories'
names (``iba_k40_warm_global_fw30``) and the check of which option goes with which method are all
generated from it, so that a new option is one field and its help text. The other fields are the
pipeline's own settings (gates, thresholds, the SfM's), set from Python only.

An option's value is one of its ``Literal`` choices, a number in its range, or a tuple of numbers;
``__post_init__`` checks each and the combinations (``requires``), and ``check_method`` whether a
method may take a non-default value (``roles``). Every default is the paper's.
"""

from __future__ import annotations

import re
import types
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import numpy as np

from ..errors import FusionError, InputError
from .drift_filter import GPSNoise, SfMDrift
from .sfm import SfMConfig

# What a method is, for the options that only some methods take:
#   pipeline  the incremental SfM and the fusion BAs (FusionPipeline, Sec. 5.1)
#   fusion    a fusion BA: UBA, IBA, EBA
#   weighted  a fusion BA with a weight of Eq. 22: UBA (beta), IBA (gamma)
#   baseline  a baseline told a GPS noise: iSAM2, the fixed-lag window, the EKF
ROLES = ("pipeline", "fusion", "weighted", "baseline")


@dataclass(frozen=True)
class Option:
    """How a field is an option: its help text; ``label``, its token in study labels and run names
    (None: the value itself, for a choice; a prefix, for a number: ``fw`` in ``fw30``); ``roles``,
    what a method must be to take a non-default value (None: any); ``minimum``, the lowest value a
    number may take (``above``: strictly above it); ``requires``, another field's value that a
    non-default value needs."""

    help: str
    label: str | None = None
    roles: frozenset[str] | None = None
    minimum: float | None = None
    above: bool = False
    requires: tuple[str, Any] | None = None
    metavar: str | tuple[str, ...] | None = None
    in_name: bool = True  # False: an option that changes no result, not in run names or labels


def option(default: Any, help: str, *, label: str | None = None, roles: tuple[str, ...] | None = None,
           minimum: float | None = None, above: bool = False, requires: tuple[str, Any] | None = None,
           metavar: str | tuple[str, ...] | None = None, in_name: bool = True) -> Any:
    """A dataclass field that is an option of a run (``Option``)."""
    return field(default=default, metadata={"option": Option(
        help, label, None if roles is None else frozenset(roles), minimum, above, requires, metavar, in_name)})


@dataclass(frozen=True)
class PipelineConfig:
    """The options of a run of the fusion pipeline and of its baselines, then the pipeline's own
    settings. Field order is the order of the tokens in a run's name."""

    k: int = option(40, "keyframes of the fusion window (Sec. 5.1)", minimum=2, in_name=False, metavar="K")
    seed: int = option(0, "seed of the RANSAC draws", minimum=0, in_name=False, metavar="N")
    weight_scale: float = option(1.0, "beta (UBA) or gamma (IBA) of Eq. 22 times this (Table 4)", label="w",
                                 roles=("weighted",), minimum=0.0, above=True, metavar="S")
    registration_distance: float = option(10.0, "m of GPS travel between t0 and t1 of the registration "
                                          "(Sec. 5.1)", label="r", minimum=0.0, above=True, metavar="M")
    refit_distance: float = option(50.0, "m of GPS travel from t0 at which the registration's heading and "
                                   "scale are refit to all GPS so far (0: never)", label="rf", minimum=0.0,
                                   metavar="M")
    gps_sigma_scale: float = option(1.0, "the baselines' GPS sigma: the GPS model's stationary error times "
                                    "this", label="s", roles=("baseline",), minimum=0.0, above=True, metavar="S")
    lever_arm: tuple[float, float, float] | None = option(
        None, "the GPS antenna in the camera frame (m; x right, y down, z forward): the GPS measures t + R l",
        label="la", roles=("pipeline",), metavar=("LX", "LY", "LZ"))
    damping: Literal["paper", "warm"] = option(
        "paper", "warm: each fusion's lambda starts from the previous one's last accepted lambda "
        "(beyond the paper)", roles=("fusion",))
    gps_keyframes: Literal["newest", "window"] = option(
        "newest", "window: the newest keyframe's GPS target is its SfM position plus the mean GPS-minus-SfM "
        "offset over the window's keyframes (beyond the paper)", roles=("fusion",))
    final: Literal["none", "global"] = option(
        "none", "global: after the last keyframe, one constrained BA of the method over the whole map with "
        "every keyframe's GPS (beyond the paper)", roles=("fusion",))
    gps_bias: Literal["none", "markov"] = option(
        "none", "markov: each fusion's GPS target is the position a Kalman filter of the GPS's Gauss-Markov "
        "bias and the SfM's drift gives (the fixes at their times, counted once), and the global pass's the "
        "smoothed position (beyond the paper; docs/methods.md)", roles=("fusion",))
    image_bound: Literal["paper", "statistical"] = option(
        "paper", "statistical: the global pass's e_t = the 99 %% quantile of the truth's e, sigma^2 chi2(m) with "
        "sigma^2 = e(x*) / (m - n) (m residuals, n unknowns), instead of 1.05^2 e(x*); the windows keep the "
        "paper's, which the tracking rests on (beyond the paper)", roles=("fusion",), requires=("final", "global"))
    baseline_gps: Literal["white", "markov"] = option(
        "white", "markov: the baselines take each fix once at its time, with the Gauss-Markov bias as a state "
        "(iSAM2: a chain of bias variables; the EKF: an augmented state); white: a GPS factor per keyframe, "
        "its error white", roles=("baseline",))
    gps_model: tuple[float, float, float] | None = option(
        None, "the GPS error model of the markov methods: correlation time (s), Gauss-Markov and white "
        "standard deviations per axis (m) (default: the scenario's receiver, else 30 s, 3.2 m, 1.0 m)",
        label="gm", roles=("fusion", "baseline"), metavar=("TAU", "SIGMA_MARKOV", "SIGMA_WHITE"))
    sfm_drift: tuple[float, float, float] = option(
        (0.0015, 0.008, 0.0), "the SfM's drift that the markov methods assume: random walks per sqrt(m) of its "
        "heading (rad) and log-scale, and a white position error (m) (benchmarks.limit fits it)",
        label="sd", roles=("fusion", "baseline"), metavar=("HEADING", "SCALE", "POSITION"))
    final_weight_scale: float = option(
        1.0, "the global pass's beta (UBA) or gamma (IBA) of Eq. 22 times this (gamma x 10: a weaker pull to "
        "the GPS)", label="fw", roles=("weighted",), minimum=0.0, above=True, requires=("final", "global"),
        metavar="S")
    uncertainty: bool = option(False, "each keyframe's horizontal 1-sigma in its fusion window under the image "
                               "error (keyframes.csv sigma_h_m): one more linearisation and solve per keyframe",
                               roles=("pipeline",), in_name=False)

    # --- the pipeline's own settings (not options of the command line) ---------------------------
    gps_gate: float = 15.0  # m: GPS moving against the SfM motion by more than this is an outlier
    gate_interval: float = 1.0  # s: the gate looks back this far (one fix period of a 1 Hz GPS)
    gate_max_age: float = 10.0  # s: after a longer gap in the fused GPS, the returning GPS is believed
    gate_patience: int = 50  # keyframes: after this many rejections in a row, the GPS is believed
    reregister_after_restart: bool = True  # a map rebuilt after a loss is registered again (Sec. 5.1)
    divergence_distance: float = 30.0  # m: GPS and fused SfM this far apart ...
    divergence_time: float = 10.0  # s: ... for this long: the map is broken, rebuilt and registered again
    sfm: SfMConfig = SfMConfig()

    def __post_init__(self) -> None:
        for f, opt in _OPTIONS:
            value = getattr(self, f.name)
            _check_value(f.name, value, opt)
        for f, opt in _OPTIONS:
            if opt.requires is not None and getattr(self, f.name) != f.default:
                other, wanted = opt.requires
                if getattr(self, other) != wanted:
                    raise InputError(f"{flag(f.name)} needs {flag(other)} {wanted}")
        if self.gps_keyframes == "window" and self.lever_arm is not None:
            raise InputError(f"{flag('gps_keyframes')} window and {flag('lever_arm')} cannot be combined")
        if self.gps_bias == "markov" and (self.gps_keyframes == "window" or self.lever_arm is not None):
            raise InputError(f"{flag('gps_bias')} markov gives the fusions their GPS target: it cannot be combined "
                             f"with {flag('gps_keyframes')} window or {flag('lever_arm')}")
        try:
            SfMDrift(*self.sfm_drift)
            self.gps_noise()
        except FusionError as exc:
            raise InputError(f"{flag('sfm_drift')} or {flag('gps_model')}: {exc}") from None

    def gps_noise(self) -> GPSNoise:
        """The GPS error model of the markov methods (``gps_model``, else the default receiver's)."""
        return GPSNoise() if self.gps_model is None else GPSNoise(*self.gps_model)

    # --- which method takes which option --------------------------------------------------------
    def check_method(self, method: str, roles: frozenset[str] | set[str]) -> None:
        """InputError if ``method`` (being ``roles``) is given a non-default option it does not take."""
        for f, opt in _OPTIONS:
            if opt.roles is not None and getattr(self, f.name) != f.default and not opt.roles & set(roles):
                raise InputError(f"{flag(f.name)} is an option of {_role_names(opt.roles)}, not of {method}")

    def for_method(self, roles: frozenset[str] | set[str]) -> "PipelineConfig":
        """These options with those a method of ``roles`` does not take set back to their defaults
        (``reproduce`` gives its options to every run, each taking what applies to it)."""
        values = self.options()
        values.update({f.name: f.default for f, opt in _OPTIONS
                       if opt.roles is not None and not opt.roles & set(roles)})
        return replace(self, **_requirements_met(values))

    def online(self) -> "PipelineConfig":
        """These options without the final pass (``final="none"``, and the options of that pass at
        their defaults): the run whose estimate is this run's before its final pass
        (``SequenceResult.online``)."""
        return replace(self, **_requirements_met({**self.options(), "final": "none"}))

    # --- names and labels -------------------------------------------------------------------------
    def name_tokens(self) -> list[str]:
        """The tokens of a run's name after ``<method>_k<k>``, one per non-default option, in field
        order: ``["warm", "global", "fw30"]``."""
        out = []
        for f, opt in _OPTIONS:
            value = getattr(self, f.name)
            if not opt.in_name or value == f.default:
                continue
            out.append(_token(value, opt))
        return out

    def label_tokens(self) -> list[str]:
        """The study label's tokens after the method (the run name's, without the window size)."""
        return self.name_tokens()

    @classmethod
    def from_tokens(cls, tokens: list[str], roles: frozenset[str] | set[str], where: str, **base: Any) -> "PipelineConfig":
        """The options of a study label's tokens (``["warm", "global", "fw30"]``) for a method of
        ``roles``: a choice is its value, a number its prefix and value; ``base`` the other fields."""
        values: dict[str, Any] = dict(base)
        for token in tokens:
            matches = [(f.name, v) for f, opt in _OPTIONS if opt.roles is None or opt.roles & set(roles)
                       for v in [_parse_token(token, f, opt)] if v is not None]
            if len(matches) != 1:
                raise InputError(f"{where}: unknown option +{token}; this method takes "
                                 f"{', '.join('+' + t for t in label_vocabulary(roles))}")
            name, value = matches[0]
            values[name] = value
        return cls(**values)

    # --- files ----------------------------------------------------------------------------------------
    def options(self) -> dict[str, Any]:
        """The options' values by field name (a run's provenance: summary.json, runs.csv)."""
        return {f.name: getattr(self, f.name) for f, _ in _OPTIONS}


def _requirements_met(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with each option whose requirement (``requires``) is not met set back to its default."""
    values = dict(values)
    changed = True
    while changed:  # (an option set back may be another's requirement)
        changed = False
        for f, opt in _OPTIONS:
            if opt.requires is not None and values[f.name] != f.default and values[opt.requires[0]] != opt.requires[1]:
                values[f.name], changed = f.default, True
    return values


def option_fields() -> list[tuple[Any, Option]]:
    """(field, Option) of every option, in declaration order."""
    return list(_OPTIONS)


def option_type(name: str) -> Any:
    """The annotated type of option ``name`` (a ``Literal`` of its choices, int, float, bool, or an
    optional tuple of floats)."""
    return _TYPES[name]


def choices(name: str) -> tuple | None:
    """The choices of a ``Literal`` option, None for another."""
    kind = _TYPES[name]
    return get_args(kind) if get_origin(kind) is Literal else None


def tuple_length(name: str) -> int | None:
    """The length of an option whose value is an optional tuple of numbers, None for another."""
    kind = _TYPES[name]
    if get_origin(kind) in (Union, types.UnionType):
        kind = [a for a in get_args(kind) if a is not type(None)][0]
    return len(get_args(kind)) if get_origin(kind) is tuple else None


def flag(name: str) -> str:
    """The command-line flag of an option: ``final_weight_scale`` -> ``--final-weight-scale``."""
    return "--" + name.replace("_", "-")


def label_vocabulary(roles: frozenset[str] | set[str]) -> list[str]:
    """The label tokens a method of ``roles`` may carry: every non-default choice, and ``<prefix>N``."""
    out = []
    for f, opt in _OPTIONS:
        if not opt.in_name or not (opt.roles is None or opt.roles & set(roles)):
            continue
        values = choices(f.name)
        out += [c for c in values if c != f.default] if values else [f"{opt.label}N"]
    return out


_ROLE_NAMES = {"pipeline": "the SfM and the fusion BAs", "fusion": "the fusion BAs (uba, iba, eba)",
               "weighted": "uba and iba", "baseline": "the baselines (isam2, isam2-window, ekf)"}


def _role_names(roles: frozenset[str]) -> str:
    return " or ".join(_ROLE_NAMES[r] for r in ROLES if r in roles)


def _token(value: Any, opt: Option) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, tuple):
        return opt.label + "_".join(f"{v:g}" for v in value)
    return f"{opt.label}{value:g}"


_NUMBER = r"-?\d+(?:\.\d+)?(?:e-?\d+)?"


def _parse_token(token: str, f, opt: Option) -> Any:
    """The value ``token`` gives field ``f``, or None if it is not this field's token."""
    kind = _TYPES[f.name]
    if not opt.in_name:
        return None
    if get_origin(kind) is Literal:
        return token if token in get_args(kind) and token != f.default else None
    if opt.label is None or not token.startswith(opt.label):
        return None
    rest = token[len(opt.label):]
    if f.default is None or isinstance(f.default, tuple):  # a tuple of numbers: la1_0_0.5
        parts = rest.split("_")
        if not all(re.fullmatch(_NUMBER, p) for p in parts):
            return None
        return tuple(float(p) for p in parts)
    if not re.fullmatch(_NUMBER, rest):
        return None
    return int(rest) if isinstance(f.default, int) else float(rest)


def _check_value(name: str, value: Any, opt: Option) -> None:
    kind = _TYPES[name]
    if kind is bool:
        if not isinstance(value, bool):
            raise InputError(f"{flag(name)} must be true or false, got {value!r}")
        return
    if get_origin(kind) is Literal:
        choices = get_args(kind)
        if value not in choices:
            raise InputError(f"{flag(name)} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return
    length = tuple_length(name)
    if length is not None:  # a tuple of numbers, perhaps optional
        if value is None and get_origin(kind) in (Union, types.UnionType):
            return
        try:
            numbers = np.asarray(value, float).ravel()
        except (TypeError, ValueError):
            numbers = np.zeros(0)
        if numbers.shape != (length,) or not np.all(np.isfinite(numbers)):
            raise InputError(f"{flag(name)} must be {length} finite numbers, got {value!r}")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not isinstance(value, int)):
        raise InputError(f"{flag(name)} must be {'an integer' if kind is int else 'a number'}, got {value!r}")
    if not np.isfinite(value):
        raise InputError(f"{flag(name)} must be a finite number, got {value!r}")
    if opt.minimum is not None and (value <= opt.minimum if opt.above else value < opt.minimum):
        bound = f"> {opt.minimum:g}" if opt.above else f">= {opt.minimum:g}"
        raise InputError(f"{flag(name)} must be {bound}, got {value!r}")


_TYPES = get_type_hints(PipelineConfig)
_OPTIONS = [(f, f.metadata["option"]) for f in fields(PipelineConfig) if "option" in f.metadata]
