"""Which planner a config names: r2se's own (``generalist``, ``diffusion``, ``ego_mlp``) or a user's class.

A user's planner is named ``module:Class`` (``examples.my_planner:PooledBevPlanner``, imported
with the current directory on ``sys.path``) or ``path/to/file.py:Class``. The class must be a
:class:`r2se.planner.base.Planner` built as ``Class(vocabulary)`` (vocabulary: float32 tensor
[M, 8, 3]) and categorical over that vocabulary, with ``aux["imi_logits"]`` [B, M] for imitation
pretraining and a class attribute ``adapter_targets`` (globs over its ``nn.Linear`` names) for
refinement. Importing the module runs its code: name only modules you trust (a checkpoint of a
user's planner records the name and imports it again when it is loaded).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import torch

from r2se.config import ConfigError, ModelConfig
from r2se.planner.base import Planner

BUILTIN = ("generalist", "ego_mlp", "diffusion")


def check_spec(spec: str, field: str = "planner") -> str:
    """``spec`` if it is a built-in name or has the form ``module:Class``; ConfigError otherwise."""
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"{field} = {spec!r}: generalist, diffusion, ego_mlp or module:Class")
    if spec in BUILTIN:
        return spec
    mod, sep, cls = spec.rpartition(":")
    if not sep or not mod or not cls.isidentifier():
        raise ConfigError(f"{field} = {spec!r}: generalist, diffusion, ego_mlp, or a planner class as module:Class "
                          "(e.g. examples.my_planner:PooledBevPlanner or path/to/file.py:MyPlanner)")
    return spec


def is_builtin(spec: str) -> bool:
    return spec in BUILTIN


def planner_class(spec: str) -> type[Planner]:
    """The class a ``module:Class`` spec names (imports the module); ConfigError naming what failed."""
    check_spec(spec)
    mod_name, _, cls_name = spec.rpartition(":")
    try:
        if mod_name.endswith(".py") or "/" in mod_name or os.sep in mod_name:
            path = Path(mod_name)
            if not path.is_file():
                raise ConfigError(f"planner = {spec!r}: no file {path} (relative paths start at the current folder)")
            name = "r2se_user_" + "".join(c if c.isalnum() else "_" for c in str(path.resolve()))
            module = sys.modules.get(name)
            if module is None:
                s = importlib.util.spec_from_file_location(name, path)
                module = importlib.util.module_from_spec(s)
                sys.modules[name] = module
                try:
                    s.loader.exec_module(module)
                except BaseException:
                    del sys.modules[name]  # a failed import is not cached
                    raise
        else:
            if "" not in sys.path and os.getcwd() not in sys.path:  # `module:Class` is relative to the current folder
                sys.path.insert(0, os.getcwd())
            module = importlib.import_module(mod_name)
    except ConfigError:
        raise
    except Exception as exc:  # the user's module failed to import: say which and why
        raise ConfigError(f"planner = {spec!r}: cannot import {mod_name} ({type(exc).__name__}: {exc})") from None
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise ConfigError(f"planner = {spec!r}: {mod_name} has no {cls_name!r}")
    if not (isinstance(cls, type) and issubclass(cls, Planner)):
        raise ConfigError(f"planner = {spec!r}: {cls_name} is not a subclass of r2se.planner.base.Planner")
    return cls


def build_planner(kind: str, vocabulary: np.ndarray, cfg: ModelConfig = ModelConfig(), seed: int = 0) -> Planner:
    """A fresh planner of ``kind`` (a built-in name or ``module:Class``) over ``vocabulary`` [M, 8, 3],
    initialised from ``seed``."""
    from r2se.planner.baselines import EgoStatusMLP
    from r2se.planner.model import Generalist

    torch.manual_seed(seed)
    voc = torch.as_tensor(np.asarray(vocabulary), dtype=torch.float32)
    if kind == "generalist":
        return Generalist(voc, cfg)
    if kind == "ego_mlp":
        return EgoStatusMLP(voc)
    if kind == "diffusion":
        from r2se.planner.diffusion import DiffusionGeneralist

        return DiffusionGeneralist(voc, cfg)
    if ":" not in str(kind):
        raise ValueError(f"unknown planner kind {kind!r}; known: {', '.join(BUILTIN)}, or module:Class")
    cls = planner_class(kind)
    try:
        planner = cls(voc)
    except Exception as exc:
        raise ConfigError(f"planner = {kind!r}: {cls.__name__}(vocabulary) failed ({type(exc).__name__}: {exc}); "
                          "a planner class is built with the vocabulary tensor [M, 8, 3] as its only argument") from None
    if not isinstance(getattr(planner, "vocabulary", None), torch.Tensor):
        raise ConfigError(f"planner = {kind!r}: {cls.__name__} must keep the vocabulary as a buffer "
                          "(self.register_buffer('vocabulary', ...)): r2se reads it from checkpoints")
    return planner
