"""``pfem_dolfinx.cli`` for the benchmark drivers, loaded from its file.

Importing the package would import dolfinx, and with it MPI, into a driver that only
starts ``mpirun``.
"""

import importlib.util
from pathlib import Path


def _load():
    path = Path(__file__).resolve().parents[1] / "pfem_dolfinx" / "cli.py"
    spec = importlib.util.spec_from_file_location("pfem_dolfinx_cli", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


cli = _load()
