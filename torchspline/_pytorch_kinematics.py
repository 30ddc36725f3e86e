"""pytorch-kinematics' rotation conversions without the rest of the package.

``pytorch_kinematics.transforms.rotation_conversions`` needs only torch, but importing it through its
package first runs ``pytorch_kinematics/__init__.py``: its SDF, URDF, chain and IK modules, and
matplotlib through them. On the 2-core CI VM that took 1.2 s after torch (``python -X importtime``,
2026-12-24), a quarter of a ``torchspline mocap`` run's wall time, against a few ms for the module
alone. So the module is loaded from its file, under a private name; where the file is not where this
expects it (a future layout), the package's own import.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

_MODULE = "pytorch_kinematics.transforms.rotation_conversions"


@functools.cache
def rotation_conversions() -> ModuleType:
    """The module ``pytorch_kinematics.transforms.rotation_conversions`` (the package's own where it was
    imported already)."""
    if _MODULE in sys.modules:
        return sys.modules[_MODULE]
    package = importlib.util.find_spec("pytorch_kinematics")  # finds the package without running it
    locations = package.submodule_search_locations if package is not None else None
    path = Path(next(iter(locations)), "transforms", "rotation_conversions.py") if locations else None
    if path is None or not path.is_file():
        return importlib.import_module(_MODULE)
    spec = importlib.util.spec_from_file_location("torchspline._pytorch_kinematics_rotation_conversions", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
