"""The methods a run can name, and how each is built: ``method(name)``.

A method is a factory ``(calibration, config) -> Estimator`` (``fusion.sequence.Estimator``: fed the
keyframes in order, asked for positions) and the roles that say which options it takes
(``fusion.sequence.config.ROLES``). The built-in methods are the SfM alone, the GPS alone, the
paper's three fusion BAs and the baselines. A plug-in (docs/methods.md) is named
``package.module:factory`` or ``path/to/module.py:factory``, or by the name under which an installed package registers its factory
in the entry-point group ``gps_sfm_fusion.methods``; it takes any option (what it does with them is
its own business) and is checked before any run starts: its module imports, its factory exists, and
what the factory returns has ``add_keyframe`` and ``positions``.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path

from factors.projection import Calibration
from fusion import STRATEGIES, InputError, make_strategy
from fusion.sequence import Estimator, FusionPipeline, GPSOnly, PipelineConfig
from fusion.sequence.estimator import REQUIRED

from .fingerprint import RUN_MODULES, fingerprint
from .gps_model import BASELINE_GPS_SIGMA

Factory = Callable[[Calibration, PipelineConfig], Estimator]


@dataclass(frozen=True)
class Method:
    """A method: its name, its roles (None: any option, a plug-in's business), its factory, and
    the code its runs depend on beyond the run machinery (modules or files: ``benchmarks.fingerprint``)."""

    name: str
    roles: frozenset[str] | None
    factory: Factory
    code: tuple[str | Path, ...] = ()

    def fingerprint(self) -> str:
        """The hash of the code a run of this method depends on (``summary.json``'s ``code``)."""
        return fingerprint((*RUN_MODULES, *self.code))

    @property
    def is_fusion(self) -> bool:
        """A fusion BA (run at every window size of a study; Table 2's image ratios)."""
        return self.roles is not None and "fusion" in self.roles

    @property
    def is_baseline(self) -> bool:
        """Told a GPS noise (the study's sigma sweep)."""
        return self.roles is not None and "baseline" in self.roles


def _fusion(name: str) -> Factory:
    return lambda calibration, config: FusionPipeline(calibration, make_strategy(name, config.weight_scale), config)


def _baseline(name: str, module: str, estimator: str) -> Method:
    """A baseline, its module imported on first use (only its runs load GTSAM's smoothers) and named,
    not imported, here: its code is its runs' alone (``code``)."""
    def factory(calibration: Calibration, config: PipelineConfig) -> Estimator:
        cls = getattr(importlib.import_module(module), estimator)
        return cls(calibration, BASELINE_GPS_SIGMA * config.gps_sigma_scale, config)

    return Method(name, frozenset({"baseline"}), factory, (module,))


BUILT_IN: dict[str, Method] = {m.name: m for m in [
    Method("sfm", frozenset({"pipeline"}), lambda calibration, config: FusionPipeline(calibration, None, config)),
    Method("gps", frozenset(), lambda calibration, config: GPSOnly()),
    *(Method(name, frozenset({"pipeline", "fusion"} | ({"weighted"} if cls.weight_parameter else set())),
             _fusion(name)) for name, cls in STRATEGIES.items()),
    _baseline("isam2", "baselines.isam2", "ISAM2Estimator"),
    _baseline("isam2-window", "baselines.isam2", "FixedLagEstimator"),
    _baseline("ekf", "baselines.ekf", "EKFEstimator"),
]}
METHODS = tuple(BUILT_IN)
FUSION_METHODS = tuple(name for name, m in BUILT_IN.items() if m.is_fusion)
BASELINES = tuple(name for name, m in BUILT_IN.items() if m.is_baseline)


ENTRY_POINTS = "gps_sfm_fusion.methods"
_PROBE = Calibration(500.0, 500.0, 320.0, 176.0)  # what a plug-in's factory is first called with


@cache
def method(name: str) -> Method:
    """The method called ``name``: a built-in one, ``package.module:factory``, or an installed
    package's entry point; InputError (one line) if there is none or a plug-in is not usable."""
    if name in BUILT_IN:
        return BUILT_IN[name]
    if ":" in name:
        module_name, _, attribute = name.rpartition(":")
        try:
            module = _load(module_name)
        except Exception as exc:  # a plug-in's own import error, whatever it is, is the user's to see
            raise InputError(f"method {name!r}: module {module_name!r} does not import "
                             f"({type(exc).__name__}: {_first_line(exc)})") from None
        factory = getattr(module, attribute, None)
        if not callable(factory):
            raise InputError(f"method {name!r}: {module_name} has no factory {attribute!r}") from None
    else:
        found = [e for e in entry_points(group=ENTRY_POINTS) if e.name == name]
        if not found:
            raise InputError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}, a plug-in "
                             f"package.module:factory, or an installed {ENTRY_POINTS} entry point") from None
        try:
            factory = found[0].load()
        except Exception as exc:
            raise InputError(f"method {name!r}: entry point {found[0].value!r} does not load "
                             f"({type(exc).__name__}: {_first_line(exc)})") from None
    _check_plugin(name, factory)
    return Method(name, None, factory, _source_of(factory))


def _source_of(factory: Factory) -> tuple[Path, ...]:
    """A plug-in's own file, for its runs' fingerprint (its package's other modules are not
    followed); none for a factory without one (a ``functools.partial``, a callable instance)."""
    try:
        source = inspect.getsourcefile(factory)
    except TypeError:
        source = None
    return (Path(source),) if source else ()


def _load(module_name: str):
    """A module by its dotted name, or by its file (``path/to/module.py``)."""
    if not module_name.endswith(".py"):
        return importlib.import_module(module_name)
    path = Path(module_name).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"no file {module_name}")
    spec = importlib.util.spec_from_file_location(f"gpsfusion_plugin_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (pickle and dataclasses look it up there)
    spec.loader.exec_module(module)
    return module


def _check_plugin(name: str, factory: Factory) -> None:
    """A plug-in's factory, called once on a probe calibration and the default options, returns an
    object with ``add_keyframe`` and ``positions``."""
    try:
        estimator = factory(_PROBE, PipelineConfig())
    except Exception as exc:
        raise InputError(f"method {name!r}: its factory failed ({type(exc).__name__}: {_first_line(exc)})") from None
    missing = [m for m in REQUIRED if not callable(getattr(estimator, m, None))]
    if missing:
        raise InputError(f"method {name!r}: its factory returned a {type(estimator).__name__} without "
                         f"{' and '.join(missing)} (docs/methods.md)")


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else "no message"
