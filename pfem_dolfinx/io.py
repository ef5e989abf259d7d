"""ParaView output of the mesh and the particles of every step, and PNG pictures.

The mesh changes every step, so every written step is a new ``.vtu`` grid. The cloud is
replicated and holds the solution, so one rank writes each file whole: the fluid mesh
(cells over the cloud's points, particle fields as point data) and the particles as a
point cloud. A ``.pvd`` collection ties the steps together with their times. Every file
is written to a temporary name and renamed, so a crash leaves it complete or absent.
"""

from __future__ import annotations

import base64
import glob
import os
import uuid
from pathlib import Path

import numpy as np

from .particles import ParticleCloud
from .volume import signed_measure

__all__ = ["write_vtu", "positively_oriented", "ParaViewSeries", "plot_alpha_shape", "plot_flow", "atomic_write",
           "remove_temporaries"]

_VTK_CELL = {2: 5, 3: 10}  # triangle, tetrahedron
_VTK_VERTEX = 1
_VTK_TYPE = {np.dtype(np.float64): "Float64", np.dtype(np.float32): "Float32",
             np.dtype(np.int64): "Int64", np.dtype(np.int32): "Int32",
             np.dtype(np.int8): "Int8", np.dtype(np.uint8): "UInt8"}


def atomic_write(path, data: bytes) -> None:
    """Write bytes to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A name of its own for every write: a signal handler may write the same file
    # while the code it interrupted is half-way through writing it (interrupt.py).
    tmp = path.with_name(f".{path.name}.tmp{uuid.uuid4().hex[:12]}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # A full disk or a Ctrl-C: the file is complete or absent, and no temporary
        # file is left beside it.
        tmp.unlink(missing_ok=True)
        raise


def remove_temporaries(folder, stem: str) -> None:
    """Remove the temporary files :func:`atomic_write` left in ``folder`` for files whose
    name starts with ``stem``: a run killed (SIGKILL) while writing leaves one, which
    nothing reads but which stays. Call it where no write to those files can be under
    way (a signal handler may write a checkpoint while the code it interrupted does)."""
    import re

    pattern = re.compile(rf"\.{re.escape(stem)}.*\.tmp[0-9a-f]{{12}}")
    for path in Path(folder).glob(f".{glob.escape(stem)}*.tmp*"):
        if pattern.fullmatch(path.name):
            path.unlink(missing_ok=True)


def _data_array(name: str, array: np.ndarray) -> str:
    array = np.ascontiguousarray(array)
    if array.dtype == np.bool_:
        array = array.astype(np.uint8)
    if array.dtype not in _VTK_TYPE:
        array = array.astype(np.float64)
    components = 1 if array.ndim == 1 else array.shape[1]
    raw = array.tobytes()
    payload = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    return (f'<DataArray type="{_VTK_TYPE[array.dtype]}" Name="{name}" '
            f'NumberOfComponents="{components}" format="binary">{payload}</DataArray>\n')


def _pad3(x: np.ndarray) -> np.ndarray:
    return np.column_stack([x, np.zeros((x.shape[0], 3 - x.shape[1]))]) if x.shape[1] < 3 else x


def write_vtu(path, points, cells, cell_type, point_data=None, cell_data=None,
              field_data=None) -> None:
    """An unstructured grid in VTK XML (base64 binary), written atomically.

    Args:
        points: ``(n, gdim)`` coordinates.
        cells: ``(nc, k)`` point indices of each cell.
        cell_type: VTK cell type id shared by all cells.
        point_data, cell_data: name -> array (scalars ``(n,)`` or vectors ``(n, c)``).
        field_data: name -> one number for the whole grid (``TimeValue``, which
            ParaView reads as the time of a file opened on its own).
    """
    points = _pad3(np.asarray(points, dtype=np.float64))
    cells = np.asarray(cells, dtype=np.int64)
    nc, k = cells.shape
    parts = ['<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
             'byte_order="LittleEndian" header_type="UInt64">\n<UnstructuredGrid>\n']
    if field_data:
        parts.append("<FieldData>\n")
        for name, value in field_data.items():
            # Plain Python numbers: numpy 2 writes a float64 as "np.float64(0.1)".
            value = int(value) if isinstance(value, (int, np.integer)) else float(value)
            kind = "Int64" if isinstance(value, int) else "Float64"
            parts.append(f'<DataArray type="{kind}" Name="{name}" NumberOfTuples="1" '
                         f'format="ascii">{value!r}</DataArray>\n')
        parts.append("</FieldData>\n")
    parts += [f'<Piece NumberOfPoints="{points.shape[0]}" NumberOfCells="{nc}">\n<Points>\n',
              _data_array("Points", points), "</Points>\n<Cells>\n",
              _data_array("connectivity", cells.ravel()),
              _data_array("offsets", np.arange(1, nc + 1, dtype=np.int64) * k),
              _data_array("types", np.full(nc, cell_type, dtype=np.uint8)), "</Cells>\n"]
    for tag, data in (("PointData", point_data), ("CellData", cell_data)):
        parts.append(f"<{tag}>\n")
        for name, array in (data or {}).items():
            parts.append(_data_array(name, _pad3(array) if np.ndim(array) == 2 and
                                     np.shape(array)[1] == 2 else array))
        parts.append(f"</{tag}>\n")
    parts.append("</Piece>\n</UnstructuredGrid>\n</VTKFile>\n")
    atomic_write(path, "".join(parts).encode("ascii"))


def positively_oriented(x: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """``cells`` with their first two nodes swapped where the simplex is inside out.

    VTK takes a simplex's orientation from its node order: ParaView's Cell Size and
    Integrate Variables give an inside-out tetrahedron a negative volume. Qhull does
    not orient its simplices, and about half the cells of a 3-D alpha shape were
    written so (the column's Integrate Variables gave -2.7e-6 m^3 for 2.1e-3).
    """
    cells = np.asarray(cells, dtype=np.int64)
    if cells.size == 0:
        return cells
    flipped = np.flatnonzero(signed_measure(np.asarray(x, dtype=np.float64), cells) < 0)
    if flipped.size == 0:
        return cells
    cells = cells.copy()
    cells[flipped, :2] = cells[flipped, 1::-1]
    return cells


class ParaViewSeries:
    """A time series of the fluid mesh and the particles, for ParaView.

    Writes ``<folder>/<name>.pvd`` with two parts per step (0: mesh, 1: particles) and
    one ``.vtu`` per part and step. Only rank 0 of ``comm`` writes; cells held by other
    ranks are gathered to it. Step files of an earlier series of the same name in the
    same folder are removed when the series starts, so the folder holds one run; a
    series resumed at time ``resume`` (a run continued from a checkpoint) keeps the
    earlier series' steps up to that time and goes on after them.

    The step that ends a run is written even when it is not one of every N
    (``write(..., end_of_run=True)``). The ``.pvd`` marks it, and the series drops it
    when the run goes on (the next write, or a series resumed from a checkpoint): the
    series of a continued run is that of a run never stopped.

    Args:
        folder: output directory (made if needed).
        name: stem of the files.
        comm: MPI communicator (None for serial use).
        resume: the time a continued run starts from, or None for a new series.
    """

    __slots__ = ("folder", "name", "comm", "_entries", "_end_of_run")

    def __init__(self, folder, name="pfem", comm=None, resume: float | None = None):
        self.folder = Path(folder)
        self.name = name
        self.comm = comm
        self._entries: list[tuple[float, int, str]] = []
        self._end_of_run = False
        if comm is not None and comm.rank != 0:
            return
        if resume is not None:
            # Steps written after the checkpoint, by the run that was stopped, are redone.
            # The .pvd's times are rounded: until the times were written in full, to 12
            # digits, which could put the checkpoint's own step 5e-12 after it and drop
            # it (a helper's audit: 26 of 111 steps of a coarse dam break).
            entries, end_of_run = _read_pvd(self.pvd_path)
            self._entries = [e for e in entries if e[0] <= resume * (1 + 1e-9)]
            if self._entries and self._entries[-1][2] == end_of_run:
                # The end of the run that wrote the checkpoint: the continued run goes on
                # after it, and a run never stopped has no step there.
                del self._entries[-2:]
        # The .pvd first, then the files it no longer lists: a run killed in between
        # leaves a collection of files that exist (it listed deleted ones for a step).
        if self._entries:
            self._write_pvd()
        else:
            self.pvd_path.unlink(missing_ok=True)
        kept = {entry[2] for entry in self._entries}
        for old in self.folder.glob(f"{glob.escape(name)}_*_[0-9]*.vtu"):
            if old.name not in kept:
                old.unlink()
        remove_temporaries(self.folder, name)

    @property
    def pvd_path(self) -> Path:
        return self.folder / f"{self.name}.pvd"

    def write(self, t: float, cloud: ParticleCloud, cells: np.ndarray | None,
              fields: dict | None = None, end_of_run: bool = False) -> None:
        """Write one step: the mesh ``cells`` over the cloud, and the particles.

        Args:
            t: time of the step.
            cloud: the particles (identical on every rank).
            cells: this rank's fluid cells (particle indices), or None.
            fields: extra per-particle arrays to write (e.g. free-surface flags).
            end_of_run: the step ends a run and is written only for that; it is
                dropped when the next step is written.
        """
        if self.comm is not None and self.comm.size > 1:
            gathered = self.comm.gather(cells, root=0)
            if self.comm.rank != 0:
                return
            cells = np.vstack([c for c in gathered if c is not None and len(c)] or
                              [np.empty((0, cloud.gdim + 1), np.int64)])
        if self._end_of_run:
            # The run went on past the end it had: that step is not one of every N.
            # Its files are replaced by this step's, which take its numbers.
            del self._entries[-2:]
        step = len(self._entries) // 2
        data = {"v": cloud.v, "p": cloud.p, "kind": cloud.kind, "body": cloud.body,
                "material": cloud.material, "h": cloud.h, "mass": cloud.mass}
        data.update(fields or {})
        mesh_file = f"{self.name}_mesh_{step:06d}.vtu"
        particles_file = f"{self.name}_particles_{step:06d}.vtu"
        if cells is None:
            cells = np.empty((0, cloud.gdim + 1), np.int64)
        time_value = {"TimeValue": float(t)}
        write_vtu(self.folder / mesh_file, cloud.x, positively_oriented(cloud.x, cells),
                  _VTK_CELL[cloud.gdim], data, field_data=time_value)
        vertices = np.arange(cloud.n, dtype=np.int64)[:, None]
        write_vtu(self.folder / particles_file, cloud.x, vertices, _VTK_VERTEX, data,
                  field_data=time_value)
        self._entries += [(t, 0, mesh_file), (t, 1, particles_file)]
        self._end_of_run = bool(end_of_run)
        self._write_pvd()

    def _write_pvd(self) -> None:
        # Times in full (the shortest repr that reads back the same float): a resumed
        # series compares them with the checkpoint's.
        rows = "".join(f'<DataSet timestep="{float(t)!r}" part="{part}" file="{name}"/>\n'
                       for t, part, name in self._entries)
        # A comment, which ParaView skips, so that a series resumed from a checkpoint
        # knows which step only ended a run.
        mark = (f"{_END_OF_RUN}{self._entries[-1][2]} -->\n" if self._end_of_run else "")
        text = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                f"<Collection>\n{rows}</Collection>\n{mark}</VTKFile>\n")
        atomic_write(self.pvd_path, text.encode("ascii"))


_END_OF_RUN = "<!-- the end of a run, not one of every N steps: "


def _read_pvd(path: Path) -> tuple[list[tuple[float, int, str]], str | None]:
    """``(time, part, file)`` of the data sets of a ``.pvd`` this module wrote, up to
    the first whose file is missing, and the particles file of the step it marks as
    only the end of a run (none of either if there is no such file)."""
    import re

    if not path.exists():
        return [], None
    text = path.read_text()
    pattern = re.compile(r'<DataSet timestep="([^"]+)" part="(\d+)" file="([^"]+)"/>')
    entries = []
    for t, part, name in pattern.findall(text):
        if not (path.parent / name).exists():
            break
        entries.append((float(t), int(part), name))
    at = text.find(_END_OF_RUN)
    end_of_run = text[at + len(_END_OF_RUN):].split(" ", 1)[0] if at >= 0 else None
    # Whole steps only (mesh and particles): the numbering goes on after them.
    return entries[: 2 * (len(entries) // 2)], end_of_run


def snapshot_path(folder, name: str, step: int) -> Path:
    """The PNG snapshot of step ``step`` of the series ``name``."""
    return Path(folder) / f"{name}_{step:06d}.png"


def remove_snapshots(folder, name: str, keep) -> None:
    """Remove the PNG snapshots of the series ``name`` in ``folder`` whose step
    ``keep(step)`` rejects (an earlier run's, or those a continued run writes again)."""
    import re

    pattern = re.compile(rf"{re.escape(name)}_(\d{{6}})\.png")
    for path in Path(folder).glob(f"{glob.escape(name)}_*.png"):
        match = pattern.fullmatch(path.name)
        if match and not keep(int(match.group(1))):
            path.unlink()


def plot_alpha_shape(path, cloud: ParticleCloud, shape, title: str = "") -> None:
    """A PNG of a 2-D alpha-shape mesh: cells, walls, free surface and isolated particles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from .particles import Kind

    if cloud.gdim != 2:
        raise ValueError("plot_alpha_shape draws 2-D clouds only")
    fig, ax = plt.subplots(figsize=_fitted_size(cloud.x, extra_width=0.6), dpi=120)
    x = cloud.x
    ax.triplot(x[:, 0], x[:, 1], shape.cells, lw=0.3, color="0.6")
    walls = cloud.kind != Kind.FLUID
    ax.plot(x[walls, 0], x[walls, 1], "s", ms=1.5, color="k", label="wall / body particles")
    ax.add_collection(LineCollection(x[shape.free_surface_facets], colors="tab:blue", lw=1.2,
                                     label="free-surface facets"))
    fs = shape.free_surface
    ax.plot(x[fs, 0], x[fs, 1], "o", ms=2, color="tab:blue", label="free-surface nodes")
    iso = shape.isolated
    ax.plot(x[iso, 0], x[iso, 1], "o", ms=4, color="tab:red", label="isolated particles")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"alpha shape: {len(shape.cells)} cells, {len(fs)} free-surface "
                          f"nodes, {len(iso)} isolated")
    ax.legend(loc="upper right", fontsize=7)
    _save(fig, path, tight=True)


def plot_flow(path, cloud: ParticleCloud, cells, title: str = "", p_range=None) -> None:
    """A PNG of a flow: in 2-D the fluid mesh and particles coloured by pressure, walls
    black; in 3-D an oblique view of the particles (:func:`_plot_flow_3d`).

    Args:
        p_range: ``(low, high)`` the pressures [Pa] the colour scale spans, the same for
            every snapshot of a run so that one colour is one pressure throughout
            (pressures beyond it take the end colours, and the colour bar's ends are
            arrows); None: each snapshot's own range.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .particles import Kind

    x = cloud.x
    if cloud.gdim == 3:
        _plot_flow_3d(plt, path, cloud, title, p_range)
        return
    fig, ax = plt.subplots(figsize=_fitted_size(x, extra_width=1.8), dpi=110)
    if cells is not None and len(cells):
        ax.triplot(x[:, 0], x[:, 1], cells, lw=0.2, color="0.7")
    fluid = cloud.kind == Kind.FLUID
    low, high, extend = pressure_scale(cloud.p[fluid], p_range)
    points = ax.scatter(x[fluid, 0], x[fluid, 1], c=cloud.p[fluid], s=3, cmap="viridis",
                        vmin=low, vmax=high)
    fig.colorbar(points, ax=ax, label="p [Pa]", shrink=0.8, extend=extend)
    ax.plot(x[~fluid, 0], x[~fluid, 1], "s", ms=1.2, color="k")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    _save(fig, path, tight=True)


def pressure_scale(p: np.ndarray, p_range=None):
    """``(low, high, extend)`` of a snapshot's colour scale: ``p_range`` with the colour
    bar's ``extend`` for the pressures beyond it ("neither", "min", "max", "both"), or
    (None, None, "neither") for the pressures' own range."""
    if p_range is None:
        return None, None, "neither"
    low, high = (float(value) for value in p_range)
    below = bool(p.size) and bool(p.min() < low)
    above = bool(p.size) and bool(p.max() > high)
    return low, high, {(False, False): "neither", (True, False): "min",
                       (False, True): "max", (True, True): "both"}[(below, above)]


def _plot_flow_3d(plt, path, cloud: ParticleCloud, title: str, p_range=None) -> None:
    """An oblique view of a 3-D flow: fluid particles coloured by pressure, the walls'
    and bodies' particles faint grey, at equal scale along the three axes.

    Particles, not the mesh: the cells of a 3-D mesh hide one another, and the fluid's
    shape is read from its particles as in ParaView's point view.
    """
    from matplotlib.ticker import MaxNLocator

    from .particles import Kind

    x = cloud.x
    fig = plt.figure(figsize=(9.0, 5.5), dpi=110)
    ax = fig.add_subplot(projection="3d")
    fluid = cloud.kind == Kind.FLUID
    ax.scatter(*x[~fluid].T, s=1, color="0.6", alpha=0.15, depthshade=False)
    low, high, extend = pressure_scale(cloud.p[fluid], p_range)
    points = ax.scatter(*x[fluid].T, c=cloud.p[fluid], s=6, cmap="viridis", depthshade=False,
                        vmin=low, vmax=high)
    fig.colorbar(points, ax=ax, label="p [Pa]", shrink=0.7, pad=0.08, extend=extend)
    extent = np.ptp(x, axis=0) if len(x) else np.zeros(3)
    # Each axis at least a thousandth of the longest; a cloud at one point, a cube.
    ratio = (np.maximum(extent / extent.max(), 1e-3) if extent.max() > 0 else np.ones(3))
    ax.set_box_aspect(tuple(ratio))     # a tuple: matplotlib scales an array in place
    # Ticks in proportion to each axis's length: a narrow tank's labels ran together.
    for axis, length in zip((ax.xaxis, ax.yaxis, ax.zaxis), ratio):
        axis.set_major_locator(MaxNLocator(max(2, int(round(6 * length)))))
    ax.view_init(elev=20, azim=-60)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    _save(fig, path, tight=True)


def _fitted_size(x, extra_width: float, box=(9.0, 5.0)) -> tuple[float, float]:
    """A figure size [in] whose axes take the particles' extent at equal aspect within
    ``box``, plus ``extra_width`` for a colour bar or legend: a fixed size left a tall
    recipient a strip in the middle of a wide, empty figure."""
    extent = np.ptp(x[:, :2], axis=0) if len(x) else np.ones(2)
    extent = np.maximum(extent, 1e-3 * max(float(extent.max()), 1e-300))
    scale = min(box[0] / extent[0], box[1] / extent[1])
    width, height = extent * scale
    return (max(width, 2.5) + extra_width, max(height, 2.5) + 0.8)


def finish_axes(ax, xlabel: str, ylabel: str, title: str = "", legend: str = "best") -> None:
    """The labels, a small legend (at ``legend``, a matplotlib location) and a light grid
    every validation plot has."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8, loc=legend)
    ax.grid(alpha=0.3)


def save_figure(fig, path) -> None:
    """Lay out, write atomically (a half-written PNG is never left) and close ``fig``."""
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path, tight: bool = False) -> None:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.png")
    fig.savefig(tmp, bbox_inches="tight" if tight else None)
    plt.close(fig)
    os.replace(tmp, path)
