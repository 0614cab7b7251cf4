"""Optional dependencies: which extra installs what, and a one-line error when one is missing.

The core install (``pip install npd_mpc``) covers kinematics, geometry, the strategies, the MPC
and ``npd-mpc run / plan / feasibility``. The extras:

- ``batch``: pandas, pyarrow, dask[distributed], threadpoolctl — ``npd-mpc report``, batches on
  a Dask cluster, :func:`npd_mpc.compare` and the ``to_dataframe()`` methods;
- ``mesh``: trimesh — obstacles read from mesh files (``shape = "mesh"``);
- ``qp``: piqp, clarabel, proxsuite, highspy, daqp — more QP solvers through qpsolvers;
- ``all``: the three; ``dev``: all of them plus the test and lint tools.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import ConfigurationError

__all__ = ["EXTRAS", "require"]

#: The extra that installs each optional module (import name -> extra).
EXTRAS = {
    "pandas": "batch", "pyarrow": "batch", "dask": "batch", "distributed": "batch",
    "threadpoolctl": "batch", "trimesh": "mesh",
    "piqp": "qp", "clarabel": "qp", "proxsuite": "qp", "highspy": "qp", "daqp": "qp",
}


def require(module: str, extra: str | None = None, feature: str | None = None) -> ModuleType:
    """Import ``module``, or raise a one-line :class:`ConfigurationError` such as
    ``npd-mpc report needs the 'batch' extra: pip install 'npd_mpc[batch]'``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        name = extra or EXTRAS.get(module.split(".")[0], "all")
        what = feature or f"this feature ({module})"
        raise ConfigurationError(
            f"{what} needs the '{name}' extra: pip install 'npd_mpc[{name}]'") from None
