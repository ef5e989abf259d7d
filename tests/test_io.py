import base64
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from mpi4py import MPI

from pfem_dolfinx import alpha_shape, geometry
from pfem_dolfinx.io import ParaViewSeries, plot_alpha_shape


def _read_array(element):
    raw = base64.b64decode(element.text)
    size = int(np.frombuffer(raw[:8], dtype=np.uint64)[0])
    dtype = {"Float64": np.float64, "Int64": np.int64, "UInt8": np.uint8, "Int8": np.int8,
             "Int32": np.int32}[element.get("type")]
    return np.frombuffer(raw[8:8 + size], dtype=dtype)


def test_series_writes_complete_readable_files(comm, shared_tmp, column_in_tank):
    cloud = column_in_tank
    shape = alpha_shape(cloud) if comm.rank == 0 else None
    series = ParaViewSeries(shared_tmp / "out", "column", comm)
    for t in (0.0, 0.1):
        series.write(t, cloud, None if shape is None else shape.cells)
    comm.barrier()
    pvd = ET.parse(shared_tmp / "out" / "column.pvd").getroot()
    files = [d.get("file") for d in pvd.iter("DataSet")]
    assert len(files) == 4
    mesh = ET.parse(shared_tmp / "out" / files[2]).getroot()
    arrays = {a.get("Name"): a for a in mesh.iter("DataArray")}
    points = _read_array(arrays["Points"]).reshape(-1, 3)
    assert np.array_equal(points[:, :2], cloud.x)
    cells = _read_array(arrays["connectivity"]).reshape(-1, 3)
    expected = alpha_shape(cloud).cells
    assert np.array_equal(cells, expected)
    assert np.array_equal(_read_array(arrays["kind"]), cloud.kind)
    leftovers = list((shared_tmp / "out").glob(".*tmp*"))
    assert leftovers == []


def test_alpha_shape_png(shared_tmp, comm, column_in_tank):
    if comm.rank == 0:
        path = shared_tmp / "shape.png"
        plot_alpha_shape(path, column_in_tank, alpha_shape(column_in_tank))
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_save_figure_writes_the_png_and_no_temporary(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pfem_dolfinx import io

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1], label="line")
    io.finish_axes(ax, "x", "y", "title")
    io.save_figure(fig, tmp_path / "plots" / "f.png")
    assert (tmp_path / "plots" / "f.png").stat().st_size > 0
    assert [p.name for p in (tmp_path / "plots").iterdir()] == ["f.png"]


def _png_size(path):
    """(width, height) in pixels, from the PNG's IHDR chunk."""
    header = path.read_bytes()[16:24]
    return int.from_bytes(header[:4], "big"), int.from_bytes(header[4:], "big")


def test_flow_snapshots_take_the_shape_of_the_domain(tmp_path):
    # A fixed landscape figure left a tall recipient a strip between empty margins.
    from pfem_dolfinx import ParticleCloud
    from pfem_dolfinx.io import plot_flow

    h = 0.05
    for name, size in (("tall", [0.5, 2.0]), ("wide", [2.0, 0.5])):
        cloud = ParticleCloud.concatenate([geometry.box([h, h], [size[0] - h, size[1] - h], h),
                                           geometry.tank(size, h, layers=1)])
        plot_flow(tmp_path / f"{name}.png", cloud, alpha_shape(cloud).cells, name)
    tall, wide = _png_size(tmp_path / "tall.png"), _png_size(tmp_path / "wide.png")
    assert tall[1] > 1.3 * tall[0] and wide[0] > 2.0 * wide[1]


def test_every_snapshot_of_a_run_has_one_colour_scale():
    # Each snapshot scaled its colours to its own pressures: one colour was 3 kPa in
    # one frame and 300 Pa in the next, and a sequence of them could not be compared.
    from pfem_dolfinx import ParticleCloud
    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.io import pressure_scale
    from pfem_dolfinx.simulation import Simulation

    assert pressure_scale(np.array([1.0, 2.0])) == (None, None, "neither")
    assert pressure_scale(np.array([1.0, 2.0]), (0.0, 3.0)) == (0.0, 3.0, "neither")
    assert pressure_scale(np.array([-1.0, 2.0]), (0.0, 3.0))[2] == "min"
    assert pressure_scale(np.array([-1.0, 4.0]), (0.0, 3.0))[2] == "both"
    assert pressure_scale(np.array([1.0, 4.0]), (0.0, 3.0))[2] == "max"
    h = 0.05
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.3, 0.3], h),
                                       geometry.tank([0.5, 0.6], h, layers=2)])
    sim = Simulation(MPI.COMM_WORLD, cloud, FluidSettings(gravity=(0.0, -9.81)))
    low, high = sim._snapshot_pressures()
    # From the walls' height (0.6 m, and the second layer's h below the floor), not
    # from the flow: the same in every frame and after a restart.
    assert (low, high) == (0.0, pytest.approx(1000 * 9.81 * (0.6 + h)))
    sim.cloud.p[:] = 123.0
    assert sim._snapshot_pressures() == (low, high)
    assert Simulation(MPI.COMM_WORLD, cloud, FluidSettings(gravity=(0.0, 0.0)))._snapshot_pressures() is None


def test_a_3d_run_writes_png_snapshots_too(comm, shared_tmp):
    # png_every did nothing in 3-D, without a word, while the README promised PNGs.
    from pfem_dolfinx import ParticleCloud, RemeshSettings
    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.simulation import Simulation, TimeSettings

    h = 0.05
    cloud = ParticleCloud.concatenate([
        geometry.box([h, h, h], [0.15, 0.15, 0.2], h, jitter=0.1, seed=0),
        geometry.tank([0.3 + h, 0.2 + h, 0.3], h, layers=2)])
    sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, 0.0, -9.81)),
                     RemeshSettings(), TimeSettings(dt_max=2e-3))
    out = shared_tmp / "png_3d"
    sim.output(out, every=0, png_every=2, name="run")
    sim.run(1.0, max_steps=3, progress_every=0)
    comm.barrier()
    # The start, every second step, and the run's last.
    assert sorted(p.name for p in out.glob("run_*.png")) == [
        "run_000000.png", "run_000002.png", "run_000003.png"]
    width, height = _png_size(out / "run_000003.png")
    assert width > 300 and height > 200
    # A cloud of no extent (one particle) is a cube, not a NaN aspect.
    if comm.rank == 0:
        from pfem_dolfinx.io import plot_flow
        plot_flow(out / "one.png", ParticleCloud(np.zeros((1, 3)), h), None, "one particle")
        assert _png_size(out / "one.png")[0] > 300


def _series_files(folder, name):
    pvd = ET.parse(folder / f"{name}.pvd").getroot()
    return [(float(d.get("timestep")), d.get("file")) for d in pvd.iter("DataSet")]


def test_a_series_resumed_at_its_last_step_keeps_that_step(tmp_path, column_in_tank):
    # Times written to 12 digits could round a step's time up by 5e-12 relative; the
    # series resumed at it (the checkpoint's time) then dropped that step, and the
    # continued run numbered its files one lower than a run never stopped.
    t_last = 0.12695766741165126            # "0.126957667412" to 12 digits
    series = ParaViewSeries(tmp_path, "s")
    for t in (0.125, t_last):
        series.write(t, column_in_tank, None)
    resumed = ParaViewSeries(tmp_path, "s", resume=t_last)
    assert [t for t, _ in _series_files(tmp_path, "s")] == [0.125, 0.125, t_last, t_last]
    resumed.write(0.13, column_in_tank, None)
    assert len(_series_files(tmp_path, "s")) == 6
    # A .pvd of the earlier format, its times to 12 digits, resumes at the same step.
    text = (tmp_path / "s.pvd").read_text().replace(repr(t_last), f"{t_last:.12g}")
    (tmp_path / "s.pvd").write_text(text)
    ParaViewSeries(tmp_path, "s", resume=t_last)
    assert len(_series_files(tmp_path, "s")) == 4


def test_a_new_or_resumed_series_lists_only_files_that_exist(tmp_path, column_in_tank):
    # Until the first write of the new series the .pvd was the old one, naming files
    # that were just removed: a run killed in its first step left it so.
    series = ParaViewSeries(tmp_path, "s")
    for t in (0.1, 0.2, 0.3):
        series.write(t, column_in_tank, None)
    ParaViewSeries(tmp_path, "s", resume=0.2)
    files = _series_files(tmp_path, "s")
    assert len(files) == 4 and all((tmp_path / name).exists() for _, name in files)
    assert len(list(tmp_path.glob("s_*.vtu"))) == 4
    ParaViewSeries(tmp_path, "s")
    assert not (tmp_path / "s.pvd").exists() and not list(tmp_path.glob("s_*.vtu"))


def test_a_series_removes_the_temporary_files_a_killed_run_left(tmp_path):
    # atomic_write's temporary names: a SIGKILL while writing leaves one.
    left = [".s_mesh_000003.vtu.tmp0123456789ab", ".s.pvd.tmp00aa11bb22cc"]
    others = [".t.pvd.tmp0123456789ab", "s_notes.tmp0123456789ab", ".s.pvd.tmpx"]
    for name in left + others:
        (tmp_path / name).write_text("partial")
    ParaViewSeries(tmp_path, "s")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(others)


def test_the_series_starts_with_the_state_the_run_starts_from(comm, shared_tmp):
    # The first frame was step `every`: ParaView showed no picture of what was set up.
    from pfem_dolfinx import ParticleCloud
    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.simulation import Simulation, TimeSettings

    h = 0.05
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [0.2, 0.3], h),
                                       geometry.tank([0.5, 0.4], h, layers=2)])
    start = cloud.x.copy()
    from pfem_dolfinx import RemeshSettings
    initial_cells = alpha_shape(cloud, RemeshSettings(), np.array([0.0, 1.0])).cells
    sim = Simulation(comm, cloud, FluidSettings(), time_settings=TimeSettings(dt_max=2e-3))
    out = shared_tmp / "start"
    sim.output(out, every=5, png_every=5, name="run")
    sim.run(1.0, max_steps=5, progress_every=0)
    comm.barrier()
    files = _series_files(out, "run")
    assert [t for t, _ in files] == [0.0, 0.0, sim.t, sim.t]
    particles = ET.parse(out / files[1][1]).getroot()
    arrays = {a.get("Name"): a for a in particles.iter("DataArray")}
    assert np.array_equal(_read_array(arrays["Points"]).reshape(-1, 3)[:, :2], start)
    mesh = ET.parse(out / files[0][1]).getroot()
    cells = {a.get("Name"): a for a in mesh.iter("DataArray")}["connectivity"]
    assert np.array_equal(_read_array(cells).reshape(-1, 3), initial_cells)
    assert sorted(p.name for p in out.glob("run_*.png")) == ["run_000000.png", "run_000005.png"]


def _vtu_arrays(path):
    root = ET.parse(path).getroot()
    return root, {a.get("Name"): a for a in root.iter("DataArray")}


def test_3d_cells_are_written_positively_oriented_with_their_time(tmp_path):
    # Qhull does not orient its tetrahedra: about half were written inside out, and
    # ParaView's Integrate Variables gave the column -2.7e-6 m^3 for 2.1e-3.
    from pfem_dolfinx import ParticleCloud
    from pfem_dolfinx.volume import signed_measure

    h = 0.05
    cloud = ParticleCloud.concatenate([
        geometry.box([h, h, h], [0.2, 0.2, 0.3], h, jitter=0.2, seed=3),
        geometry.tank([0.3 + h, 0.3 + h, 0.4], h, layers=2)])
    shape = alpha_shape(cloud)
    assert (signed_measure(cloud.x, shape.cells) < 0).sum() > 0.2 * len(shape.cells)
    series = ParaViewSeries(tmp_path, "c")
    series.write(0.125, cloud, shape.cells)
    _, files = zip(*_series_files(tmp_path, "c"))
    root, arrays = _vtu_arrays(tmp_path / files[0])
    cells = _read_array(arrays["connectivity"]).reshape(-1, 4)
    volume = signed_measure(cloud.x, cells)
    assert (volume > 0).all()
    assert np.isclose(volume.sum(), np.abs(signed_measure(cloud.x, shape.cells)).sum(), rtol=1e-12)
    assert np.array_equal(np.sort(cells, axis=1), np.sort(shape.cells, axis=1))
    for name in files:   # each file alone carries its time, as ParaView reads it
        root, arrays = _vtu_arrays(tmp_path / name)
        field = root.find("UnstructuredGrid/FieldData/DataArray")
        assert field.get("Name") == "TimeValue" and float(field.text) == 0.125


def test_particles_the_water_left_carry_no_pressure_and_the_output_says_which(comm, shared_tmp):
    # A dry wall particle showed the last pressure the water gave it for the rest of the
    # run (a dam-break tank's corner 1.07 kPa from t = 0.06 s on). The cloud keeps it
    # (the first iterate when the particle is wetted again); the output writes p = 0
    # there and says which particles are in the mesh.
    from pfem_dolfinx import ParticleCloud, RemeshSettings
    from pfem_dolfinx.fluid import FluidSettings
    from pfem_dolfinx.particles import Kind
    from pfem_dolfinx.simulation import Simulation, TimeSettings

    a, h = 0.1, 0.1 / 8
    cloud = ParticleCloud.concatenate([geometry.box([h, h], [a, 2 * a], h),
                                       geometry.tank([4 * a + h, 3 * a], h, layers=2)])
    sim = Simulation(comm, cloud, FluidSettings(gravity=(0.0, -9.81)), RemeshSettings(),
                     TimeSettings(dt_max=5e-3))
    out = shared_tmp / "dry_pressure"
    sim.output(out, every=1, png_every=0, name="d")
    sim.run(0.15, progress_every=0)
    comm.barrier()
    entries = _series_files(out, "d")
    first = _vtu_arrays(out / entries[1][1])[1]
    last = _vtu_arrays(out / entries[-1][1])[1]
    kind = _read_array(last["kind"])
    in_mesh = _read_array(last["in_mesh"]).astype(bool)
    p = _read_array(last["p"])
    # Wall particles do not move: found again by their place (merged fluid particles
    # renumber the cloud).
    wall = kind == int(Kind.WALL)
    points = _read_array(last["Points"]).reshape(-1, 3)
    wet_at_start = {tuple(x) for x, wet, k in zip(_read_array(first["Points"]).reshape(-1, 3),
                                                   _read_array(first["in_mesh"]), _read_array(first["kind"]))
                    if wet and k == int(Kind.WALL)}
    dried = wall & ~in_mesh & np.array([tuple(x) in wet_at_start for x in points])
    assert dried.sum() >= 3          # the left wall above the falling water line
    assert (p[~in_mesh] == 0).all()
    assert (p[in_mesh & (kind == int(Kind.FLUID))] > 0).any()
    fluid = kind == int(Kind.FLUID)
    flying = _read_array(last["flying"]).astype(bool)
    assert np.array_equal(flying, fluid & ~in_mesh)
    surface = _read_array(last["free_surface"]).astype(bool)
    assert surface[fluid].any() and not surface[~fluid].any()
