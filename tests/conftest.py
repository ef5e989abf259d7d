"""Shared fixtures. Every test runs on 1 rank and under `mpirun -n 2`."""

import faulthandler
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from pfem_dolfinx import Kind, ParticleCloud, geometry


def pytest_configure(config):
    """Under mpirun, a pytest base folder per rank: in the shared default one the two
    ranks' clean-ups of old runs race ("Directory not empty" warnings)."""
    if MPI.COMM_WORLD.size > 1 and not config.option.basetemp:
        config.option.basetemp = tempfile.mkdtemp(prefix=f"pfem_pytest_rank{MPI.COMM_WORLD.rank}_")
        config._pfem_basetemp = config.option.basetemp


def pytest_unconfigure(config):
    made = getattr(config, "_pfem_basetemp", None)
    if made:
        shutil.rmtree(made, ignore_errors=True)


@pytest.fixture
def comm():
    return MPI.COMM_WORLD


@pytest.fixture
def no_hang():
    """End the process if the test takes more than 120 s: a rank left waiting for ever
    in a collective (the error it waits for raised on another rank only) then fails
    the mpirun job instead of hanging the suite."""
    faulthandler.dump_traceback_later(120, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.fixture
def shared_tmp(comm):
    """One temporary folder that every rank sees (pytest's tmp_path differs per rank),
    removed after the test: pytest's own clean-up does not know it."""
    path = tempfile.mkdtemp(prefix="pfem_test_") if comm.rank == 0 else None
    path = Path(comm.bcast(path, root=0))
    yield path
    comm.barrier()
    if comm.rank == 0:
        shutil.rmtree(path, ignore_errors=True)


def rank0_shape(comm, cloud, settings=None):
    """Alpha shape on rank 0 only, as the solver does (other ranks hold no cells)."""
    from pfem_dolfinx import alpha_shape

    return alpha_shape(cloud, settings) if comm.rank == 0 else None


def lattice_tank_3d(h=0.04, top=0.24, interface=None):
    """Water on the exact lattice of geometry.box in a 3-D tank (two wall layers), up to
    ``top``; with ``interface``, material 1 above that height and material 0 below."""
    water = geometry.box([h, h, h], [0.32, 0.24, top], h)
    if interface is not None:
        water.material[water.x[:, 2] > interface] = 1
    tank = geometry.tank([0.32 + h, 0.24 + h, 0.4], h, layers=2)
    return ParticleCloud.concatenate([water, tank])


@pytest.fixture
def column_in_tank():
    """A jittered 2-D water column in a tank with two flying droplets."""
    h = 0.02
    fluid = geometry.box([h, h], [0.3, 0.5], h, jitter=0.15, seed=1)
    walls = geometry.tank([0.8, 0.7], h, layers=2, body=0)
    drops = ParticleCloud([[0.6, 0.6], [0.62, 0.66]], h)
    return ParticleCloud.concatenate([fluid, walls, drops])
