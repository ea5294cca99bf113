"""NAVSIM's pickled classes as plain stand-ins: read without executing code, written so navsim loads them.

NAVSIM pickles its dataclasses with the default protocol (``copyreg.__newobj__`` and the instance
``__dict__``), so a stand-in needs only the same module path, class name and attribute names:

* ``navsim.common.dataclasses.Trajectory``: ``poses`` float32 [8, 3] (x, y, heading in the ego
  rear-axle frame at t0), ``trajectory_sampling``;
* ``nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling``: ``num_poses``,
  ``time_horizon`` [s], ``interval_length`` [s].

(From navsim's ``navsim/common/dataclasses.py`` and ``run_create_submission_pickle.py``, v1.1.)

Reading uses :class:`RestrictedUnpickler`: only these classes, numpy arrays and builtin containers
are allowed; any other global is refused with :class:`ForeignPickleError` before anything runs.
"""

from __future__ import annotations

import contextlib
import io
import pickle
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

TRAJECTORY = ("navsim.common.dataclasses", "Trajectory")
TRAJECTORY_SAMPLING = ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")


class ForeignPickleError(ValueError):
    """A pickle that holds a class the restricted unpickler does not allow, or is not a pickle."""


@dataclass
class TrajectorySampling:
    """Stand-in of nuPlan's TrajectorySampling (NAVSIM default: 8 poses over 4 s at 0.5 s)."""

    num_poses: int | None = 8
    time_horizon: float | None = 4.0  # [s]
    interval_length: float | None = 0.5  # [s]


@dataclass
class Trajectory:
    """Stand-in of navsim's Trajectory: poses [N, 3] (x [m], y [m], heading [rad]) in the ego rear-axle frame."""

    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = field(default_factory=TrajectorySampling)


_STAND_INS = {TRAJECTORY: Trajectory, TRAJECTORY_SAMPLING: TrajectorySampling}
_NUMPY = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
          ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
          ("numpy._core.multiarray", "scalar"), ("numpy.core.numeric", "_frombuffer"),
          ("numpy._core.numeric", "_frombuffer")}
_BUILTINS = {("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "bytearray", "complex")}
_BUILTINS |= {("collections", "OrderedDict"), ("_codecs", "encode")}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles NAVSIM's classes as stand-ins; refuses every global not on the allow-list."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _STAND_INS:
            return _STAND_INS[(module, name)]
        if (module, name) in _NUMPY:
            mod = __import__(module, fromlist=[name])
            return getattr(mod, name)
        if (module, name) in _BUILTINS:
            mod = __import__(module)
            return getattr(mod, name)
        raise ForeignPickleError(f"refused class {module}.{name}: the restricted reader allows only NAVSIM "
                                 "trajectories, numpy arrays and plain containers (loading runs no code)")


def load(path: str | Path) -> Any:
    """Read a NAVSIM pickle with :class:`RestrictedUnpickler`. ForeignPickleError naming the file otherwise."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ForeignPickleError(f"{path}: file not found") from None
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except ForeignPickleError as exc:
        raise ForeignPickleError(f"{path}: {exc}") from None
    except Exception as exc:  # truncated, not a pickle, a stand-in given other arguments
        raise ForeignPickleError(f"{path}: not a readable pickle ({type(exc).__name__}: {str(exc)[:200]})") from None


@contextlib.contextmanager
def as_classes(stand_ins: dict[tuple[str, str], type]) -> Iterator[None]:
    """While inside, each stand-in is importable as ``module.name`` of its key, so that pickle writes
    it as that class. A module that is already loaded (a real navsim or nuPlan) is left alone; the
    modules added are removed, and the stand-ins' names restored, on exit."""
    added, renamed = [], []
    try:
        for (module, name), cls in stand_ins.items():
            if module in sys.modules and module not in added:
                continue
            parts = module.split(".")
            for i in range(1, len(parts) + 1):
                mod_name = ".".join(parts[:i])
                if mod_name not in sys.modules:
                    sys.modules[mod_name] = types.ModuleType(mod_name)
                    added.append(mod_name)
            setattr(sys.modules[module], name, cls)
            renamed.append((cls, cls.__module__, cls.__qualname__))
            cls.__module__, cls.__qualname__ = module, name
        yield
    finally:
        for cls, module, qualname in renamed:
            cls.__module__, cls.__qualname__ = module, qualname
        for mod_name in reversed(added):
            sys.modules.pop(mod_name, None)


def dumps(obj: Any) -> bytes:
    """Pickle ``obj`` with the stand-ins written as NAVSIM's classes (protocol 4, as navsim's default)."""
    with as_classes(_STAND_INS):
        return pickle.dumps(obj, protocol=4)
