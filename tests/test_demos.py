"""Every demo runs, coarse and short, on the ranks pytest runs on (1, and 2 under mpirun)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DEMOS = sorted((Path(__file__).parents[1] / "demos").glob("*.py"))


def _load(path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_demo_runs_and_writes_its_output(path, shared_tmp, comm):
    out = shared_tmp / path.stem
    _load(path).main(["--ci", "--out", str(out)])
    comm.barrier()
    assert list(out.glob("*.pvd")), "no ParaView file"
    assert list(out.glob("*.png")), "no PNG snapshot"


def test_water_column_only_isolated_droplets_fly(shared_tmp, comm):
    demo = _load(DEMOS[[p.stem for p in DEMOS].index("water_column")])
    cloud = demo.main(["--ci", "--out", str(shared_tmp / "wc")])
    start = demo.make_cloud(0.146, 0.146 / 12)
    moved = np.linalg.norm(cloud.x - start.x, axis=1) > 0
    # No fluid solver yet: only droplets isolated by the alpha shape move, thrown
    # leftwards and slowed upwards by gravity.
    droplets = np.arange(start.n - 6, start.n)
    assert moved.any() and set(np.flatnonzero(moved)) <= set(droplets.tolist())
    assert (cloud.x[moved, 0] < start.x[moved, 0]).all()
    assert (cloud.v[moved, 1] < start.v[moved, 1] - 9.81 * 5e-3 * 0.99).all()


def test_dam_break_front_is_the_surge_not_a_droplet_landed_ahead():
    from types import SimpleNamespace

    from pfem_dolfinx import Kind, ParticleCloud, geometry

    demo = _load(DEMOS[[p.stem for p in DEMOS].index("dam_break")])
    a = 0.146
    h = a / 10
    surge = geometry.box([h, h], [2 * a, 0.3 * a], h)
    # On the floor 3 h ahead of the surge: the mesh joins it to the floor's wall
    # particles, but it is not the surge.
    droplet = ParticleCloud([[2 * a + 3 * h, h]], h)
    walls = geometry.tank([4 * a, a], h, layers=2)
    cloud = ParticleCloud.concatenate([surge, droplet, walls])
    sim = SimpleNamespace(cloud=cloud, flying=np.zeros(cloud.n, dtype=bool))
    row = demo.front_and_column(a, h)(sim)
    fluid_x = cloud.x[cloud.kind == Kind.FLUID, 0]
    assert row["front_any"] == pytest.approx(fluid_x.max())
    assert row["front"] == pytest.approx(surge.x[:, 0].max())
