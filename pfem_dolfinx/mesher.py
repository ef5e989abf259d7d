"""From a particle cloud to the analysis domain: Delaunay, alpha shape, boundaries.

Sections 2.1, 4 and 5 of Oñate et al. (2008). Every step the whole cloud is triangulated
(Delaunay), and a simplex is kept when its circumradius is below ``alpha * h``, h carried
by the particles (Section 5). Simplices that are flat, or whose nodes all belong to one
wall or one body, are dropped. What is left with a fluid node is the fluid mesh; its
boundary facets, free surface (boundary not on a wall or body) and the particles left in
no simplex (isolated, "flying" particles) follow from it. A flat simplex enclosed by
fluid cells (as Qhull makes inside an exact cubic lattice) is a crack of no volume, not
a boundary: the facets around it are not boundary facets.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial

from . import checks
from .particles import Kind, ParticleCloud

# The fluid spacing near walls as a fraction of theirs that RemeshSettings takes (1 is off).
WALL_REFINEMENT_RANGE = (0.1, 1.0)
# alpha and contact_alpha: below 0.5 even a regular lattice falls apart, above 10 the
# fluid fills its convex hull.
ALPHA_RANGE = (0.5, 10.0)

__all__ = ["RemeshSettings", "AlphaShape", "delaunay", "alpha_shape", "circumradius_and_measure",
           "FlatSimplexWarning"]


class FlatSimplexWarning(UserWarning):
    """Many Delaunay simplices with a fluid node are flat: the cloud is degenerate."""


# Fraction of the Delaunay simplices with a fluid node that may be flat before the
# mesher warns (an exact cubic lattice column gives 14-17 %, a jittered one none).
FLAT_WARNING_FRACTION = 0.05
_flat_warning_given = False
# Enclosed flat simplices flatter than this (measure / h^d) stay cracks: at a measure of
# 0 the Jacobian of the cell has no inverse, and near it rounding decides the sign of
# its determinant (about 1e-16 h^d), and with it the sign of the cell's G. Such flat
# ones are made by ties that motions of 1e-7 h broke (a slip wall at rest: 1e-10 h^3).
CRACK_FLOOR = 1e-12

try:
    from scipy.spatial import QhullError
except ImportError:  # scipy < 1.11 keeps it in the private module
    from scipy.spatial.qhull import QhullError

_BACKENDS = ("qhull", "triangle", "auto")


def _triangle_module():
    try:
        import triangle
    except ImportError:
        return None
    return triangle


@dataclass(frozen=True)
class RemeshSettings:
    """Every parameter of the remeshing, in one place (checked when made: a number
    may be numpy's, a bool is none, a flag is True or False).

    Attributes:
        alpha: alpha-shape parameter; a simplex is kept when its circumradius is below
            ``alpha * h`` (the mean h of its nodes). The paper uses 1.3-1.5.
        contact_alpha: alpha for cells of a wall (or body) facet and one fluid node,
            the fluid-wall contact: R < contact_alpha * h. With 1.4 such a cell forms
            at a gap of 2.7 h, with 0.75 at 1.3 h; but then the water is not held off
            the walls soon enough and the solve loses the volume the remesh no longer
            gains (falling square: -16 to -28 % from the solve), so it stays at 1.4.
        min_measure: simplices with area (volume) below ``min_measure * h**gdim`` are
            dropped as flat; they carry no volume and ruin the conditioning. ``None``
            (the default) is 1e-6 in 2-D and 1e-3 in 3-D: slivers (four nearly
            coplanar nodes) are the rule in 3-D Delaunay meshes, and kept ones turn
            inside out at the smallest motion (a 3-D lattice column with 1e-6 failed
            its second step, with 1e-3 it ran without a retry).
        backend: Delaunay backend in 2-D: ``"qhull"`` (scipy), ``"triangle"``
            (Shewchuk's Triangle, optional, non-commercial licence) or ``"auto"``
            (Triangle when installed). 3-D always uses Qhull.
        keep_dry_wall_cells: keep cells made of a wall facet above one free-surface
            fluid node (dropped when False and the caller gives the up direction: with
            p = 0 at the dry wall node they glue the free surface to the wall above it).
            None: kept, in 2-D and 3-D: the dry wall node's hydrostatic pressure
            carries them (``FluidSettings.dry_wall_pressure``;
            :meth:`keeps_dry_wall_cells`).
        remove_distance: a fluid particle closer than ``remove_distance * h`` to another
            fluid particle is merged into it (near-coincident particles ruin the
            conditioning). None: 0.5 in 2-D, 0.2 in 3-D (see :meth:`cloud_health`).
        wall_distance: a fluid particle closer than ``wall_distance * h`` to a wall or
            body particle is removed. None: 0.5 in 2-D, 0.2 in 3-D.
        insert_factor: a particle is inserted at the centroid of an all-fluid cell whose
            measure exceeds ``insert_factor`` times that of the regular simplex of edge
            h (0 disables insertion). None: 2 in 2-D, 3 in 3-D.
        insert_at_walls: also insert in the contact layer, at the centroid of a cell of
            one wall (or body) node grown past ``insert_factor``, when none of its
            nodes is on the free surface and the new particle is more than 1.2
            ``wall_distance * h`` from every solid particle. None: on in 2-D, off in
            3-D (see :meth:`inserts_at_walls`).
        volume_recovery: before every solve, move the fluid free-surface particles
            along their normals so that the mesh measure is the initial fluid volume
            minus the flying particles' (:mod:`pfem_dolfinx.volume`). The alpha shape
            makes volume from nothing wherever water advances over a dry wall (the
            cells between the first fluid row and the wall row, one spacing apart) or
            falls towards one (the last gap is bridged in one step): +4 % in the dam
            break at a/38 without it. A no-op when the volume is right.
        close_cracks: keep the flat simplices that the water encloses (a crack, not a
            free surface: every neighbour a fluid cell, the inside of a wall or another
            such simplex) as cells of the mesh. Dropped, they leave the nodes around
            them pushed by the pressure itself (the divergence form of G): 3-D water at
            rest with one particle 0.006 h off the lattice moved at 7e-2 sqrt(g H) in
            one step. The fluid solver integrates G and the mass on them, with their
            signed measure so that they may turn over, and leaves out their viscous
            and stabilisation terms, which grow without bound as the measure goes to
            0. Those below ``CRACK_FLOOR * h**gdim`` are dropped all the same.
        volume_recovery_offset: the largest move of a particle per step in the
            recovery, as a fraction of its h, in (0, 1]. None: 1 in 2-D, 0.1 in 3-D
            (:meth:`recovery_offset`).
        wall_refinement: the spacing of the fluid near walls and bodies, as a fraction
            of theirs, in [0.1, 1]. Each step a fluid particle within
            ``wall_refinement_band`` spacings of the nearest wall or body particle gets
            ``h = wall_refinement * h_wall``; farther away its h grows linearly back to
            ``h_wall`` over as many spacings again (the walls carry the spacing; a step
            in h instead kept water at rest moving where particles flipped between the
            two spacings). The insertion then fills the band and the merging thins the
            water that leaves it. 1 (the default) leaves every h as it is. 2-D only
            (``Simulation`` raises for a 3-D cloud: a 3-D tank at rest did not stay
            at rest with it).
            Why: the surge of a dam break runs on a foot along the floor one or two
            spacings thick, which a/38 cannot hold; with 0.5 the a/38 front is near
            the converged one, at about five times the cost (see :meth:`refines_near_walls`).
        wall_refinement_band: how far the finer spacing reaches, in spacings of the
            nearest wall or body particle (> 0); the grading back takes as far again.
    """

    alpha: float = 1.4
    contact_alpha: float = 1.4
    min_measure: float | None = None
    backend: str = "qhull"
    keep_dry_wall_cells: bool | None = None
    remove_distance: float | None = None
    wall_distance: float | None = None
    insert_factor: float | None = None
    insert_at_walls: bool | None = None
    volume_recovery: bool = True
    close_cracks: bool = True
    volume_recovery_offset: float | None = None
    wall_refinement: float = 1.0
    wall_refinement_band: float = 3.0

    def keeps_dry_wall_cells(self, gdim: int) -> bool:
        """``keep_dry_wall_cells`` for a cloud of dimension ``gdim`` (its default if None).

        Dropping such a cell makes the free surface run down from its fluid node to
        the wall node below, which then holds a pressure above 0 on the free surface:
        water at rest in a tank whose wall particles do not stand at the heights of the
        water's rows moved (1.5e-2 sqrt(g H) after 40 steps, h = 0.04 m, a tank 0.51 m
        high, water 0.32 m deep). Kept, with the dry wall node at its hydrostatic pressure, the water stays
        at rest (:mod:`~pfem_dolfinx.waterline`). In 3-D, where the cells of two
        free-surface fluid nodes and two wall nodes are judged too, they are kept since
        the twenty-second session, with the hydrostatic dry-wall pressure (before: both
        off); ``gdim`` is kept for the call's sake.
        """
        if self.keep_dry_wall_cells is not None:
            return bool(self.keep_dry_wall_cells)
        return True

    def flat_measure(self, gdim: int) -> float:
        """``min_measure`` for cells of dimension ``gdim`` (its default if None)."""
        if self.min_measure is not None:
            return float(self.min_measure)
        return 1e-6 if gdim == 2 else 1e-3

    def recovery_offset(self, gdim: int) -> float:
        """``volume_recovery_offset`` for a cloud of dimension ``gdim`` (its default if None).

        When water falls onto a wall, the alpha shape bridges the last gap of about
        2.7 h in one step (falling square, h = 0.01 m: +5.3 % of the volume). With 0.1 h
        a step the recovery gave it back over 6 ms and the drift peaked at 4.7 %; with
        1 h it goes in the step it came (largest drift 0.09 % over the run, no step
        retried; 5.1 % and 0.48 % at h = 0.05 and 0.025 m). The dam break never needs
        more than 0.1 h and is the same to the last digit. The impact step then takes
        a shorter dt, so its peak pressure is higher for the same impulse (1.6 MPa over
        0.28 ms against 0.28 MPa over 1.7 ms). Particles whose move would invert or
        squeeze a cell stay where they are, whatever the cap. In 3-D 1 h let the
        column demo drift to 10 % before the lifted triangulation and 21 % after it
        (3-5 % with 0.1), so 3-D keeps 0.1.
        """
        if self.volume_recovery_offset is not None:
            return float(self.volume_recovery_offset)
        return 1.0 if gdim == 2 else 0.1

    def cloud_health(self, gdim: int) -> tuple[float, float, float]:
        """``(remove_distance, wall_distance, insert_factor)`` for a cloud of dimension
        ``gdim``, the defaults where they are None.

        The time step of Eq. (33) is set by the closest pair of nodes, and after every
        step the closest pair sits just above the removal distance: with 0.2 the dam
        break (a/38) ran at dt = 0.22 h / |v| while the median nearest distance was
        0.7 h, 580 steps to t = 0.3 s. Merging below 0.5 h doubles dt (275 steps,
        3.2 instead of 3.7 iterations a step, front and volume drift unchanged:
        10.4 % and 0.06 %), and inserting in cells above twice the regular measure
        instead of three times keeps the particle count (2,888 at the start, 2,887 at
        t = 0.4 s; 2,576 with 3). For comparison, PFEM3D's dam break removes below
        0.7 h. In 3-D, 0.5 / 0.5 / 2 gives the lattice column of the tests a smaller
        drift over 30 steps (largest 0.58 % against 1.49 %) but 4 retried steps
        against 1, and the column demo loses 15 % of its fluid particles (200 -> 171;
        179 with insertion at 1.6), so 3-D keeps 0.2, 0.2 and 3 until it is measured
        better.
        """
        defaults = (0.5, 0.5, 2.0) if gdim == 2 else (0.2, 0.2, 3.0)
        given = (self.remove_distance, self.wall_distance, self.insert_factor)
        return tuple(float(d if v is None else v) for v, d in zip(given, defaults))

    def refines_near_walls(self) -> bool:
        """Whether the fluid spacing is refined near walls and bodies (``wall_refinement < 1``).

        Measured on the dam break (2 ranks, to t = 0.3 s, ``wall_refinement=0.5``, band
        3): a/38 and a/77 are 0.6 % apart on average at the data points, 1.7 % at most
        (2.0 and 3.8 % without), and their front errors against the experiment are
        12.7 and 13.3 % (10.2 and 12.2 % without; plain a/154 gives 12.9 %): the
        refined a/38 is near the converged front. The price is the time step of
        Eq. (33), set by the finer spacing at the surge tip, and the particles of the
        band: the benchmark case took 640 steps in 76 s on 2 ranks (5,578 fluid
        particles at the end) against 302 steps in 16 s (3,080).
        """
        return self.wall_refinement < 1.0

    def inserts_at_walls(self, gdim: int) -> bool:
        """``insert_at_walls`` for a cloud of dimension ``gdim`` (its default if None).

        A flow that stretches along a wall thins out the fluid row next to it, and
        cells of only fluid nodes are not where that happens: the dam break's first
        row above the no-slip floor opened to 2.4 h spacing, cells just past
        ``alpha`` were dropped, and an air pocket inside the water, under the flow,
        put p = 0 on nodes 1.5 h above the floor. When the next mesh closed it, the
        pressure over the patch jumped from 0.3 to 3.5-6 kPa in one step (up to 4
        times the hydrostatic pressure at the floor). With insertion in the contact
        layer the a/38 dam break has 1 step to t = 0.28 s over 3 kPa instead of 7
        (largest 4.3 kPa against 6.1), a/77 5 instead of 67 (5.3 kPa against 9.5),
        and the falling square at h = 0.01 m 44 steps with a single-node peak
        instead of 66. Cells that touch the free surface are left out: at the surge
        tip their centroid lies ahead of the water, and inserting there took the
        front error from 10.4 % to 14.6 %. In 3-D the column demo's largest drift
        was 6.2 % with it against 5.0 % without (its tie-breaking noise is about
        1.5 %), so 3-D leaves it off until it is measured better. The cost in 2-D:
        the dam break's front error is 9.9 % at a/38 and 12.3 % at a/77 (10.4 and
        11.9 % without), so the two resolutions differ by 2.5 % on average instead of
        1.6 %, and there are 7 % more particles by t = 0.3 s.
        """
        if self.insert_at_walls is not None:
            return bool(self.insert_at_walls)
        return gdim == 2

    def __post_init__(self):
        self._check_types()
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"RemeshSettings.alpha must be a positive number, got {self.alpha!r}")
        low, high = ALPHA_RANGE
        if not (low <= self.contact_alpha <= high):
            raise ValueError(f"RemeshSettings.contact_alpha must be in [{low:g}, {high:g}], got "
                             f"{self.contact_alpha!r}")
        if self.alpha < low or self.alpha > high:
            raise ValueError(
                f"RemeshSettings.alpha={self.alpha} is outside [{low:g}, {high:g}]: below {low:g} "
                f"even a regular lattice falls apart, above {high:g} the fluid fills its convex hull"
            )
        if self.min_measure is not None and not (
                math.isfinite(self.min_measure) and 0 <= self.min_measure < 0.1):
            raise ValueError(
                f"RemeshSettings.min_measure must be in [0, 0.1), got {self.min_measure!r}"
            )
        for name in ("remove_distance", "wall_distance"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and 0 <= value < 0.9):
                raise ValueError(f"RemeshSettings.{name} must be in [0, 0.9) or None, got {value!r}")
        if self.insert_factor is not None and not (
                math.isfinite(self.insert_factor)
                and (self.insert_factor == 0 or self.insert_factor > 1.5)):
            raise ValueError(f"RemeshSettings.insert_factor must be 0 (off), above 1.5 or None, got "
                             f"{self.insert_factor!r}")
        if self.volume_recovery_offset is not None and not (0 < self.volume_recovery_offset <= 1.0):
            raise ValueError(f"RemeshSettings.volume_recovery_offset must be in (0, 1] or None, got "
                             f"{self.volume_recovery_offset!r}")
        low, high = WALL_REFINEMENT_RANGE
        if not (low <= self.wall_refinement <= high):
            raise ValueError(f"RemeshSettings.wall_refinement must be in [{low:g}, {high:g}] (1 is "
                             f"off), got {self.wall_refinement!r}")
        if not (math.isfinite(self.wall_refinement_band) and self.wall_refinement_band > 0):
            raise ValueError(f"RemeshSettings.wall_refinement_band must be a positive number of "
                             f"spacings, got {self.wall_refinement_band!r}")
        if self.backend not in _BACKENDS:
            raise ValueError(f"RemeshSettings.backend must be one of {_BACKENDS}, got {self.backend!r}")
        if self.backend == "triangle" and _triangle_module() is None:
            raise ValueError(
                "RemeshSettings.backend='triangle' needs the optional PyPI package 'triangle' "
                "(pip install 'pfem-dolfinx[triangle]')"
            )

    def _check_types(self) -> None:
        """Every number a real number (not a bool), every flag True or False: a str
        ``keep_dry_wall_cells="no"`` is truthy and did the opposite."""
        for name, what in (("alpha", "a positive number"), ("contact_alpha", "a number in [0.5, 10]"),
                           ("wall_refinement", "a number in [0.1, 1] (1 is off)"),
                           ("wall_refinement_band", "a positive number of spacings")):
            checks.real_field(self, name, what)
        for name, what in (("min_measure", "a number in [0, 0.1)"),
                           ("remove_distance", "a number in [0, 0.9)"),
                           ("wall_distance", "a number in [0, 0.9)"),
                           ("insert_factor", "0 (off), a number above 1.5"),
                           ("volume_recovery_offset", "a number in (0, 1]")):
            checks.real_field(self, name, what, optional=True)
        checks.flag_field(self, "volume_recovery")
        checks.flag_field(self, "close_cracks")
        for name in ("keep_dry_wall_cells", "insert_at_walls"):
            checks.flag_field(self, name, optional=True)


class AlphaShape:
    """The analysis domain found in a cloud; all arrays index the cloud's particles.

    Attributes:
        cells: ``(nc, gdim+1)`` fluid simplices (at least one fluid node).
        boundary_facets: ``(nf, gdim)`` facets of the fluid mesh that belong to one cell.
            Facets between a cell and a flat simplex enclosed by fluid cells (or by
            cells and the inside of a wall) are not boundary facets; where such a flat
            simplex lies against a wall, its own facet there (wall nodes only, in no
            cell) is.
        free_surface_facets: the boundary facets not made only of wall or body nodes.
        free_surface: fluid particles on the boundary (pressure is atmospheric there).
        isolated: fluid particles in no fluid simplex ("flying" particles).
        in_mesh: boolean mask of the particles that are nodes of ``cells``.
        solid_cells: kept simplices with no fluid node joining different walls or bodies:
            the candidates for the contact layer of Section 6.2.
        atmospheric: the nodes where the pressure is atmospheric: the free surface, and
            wall or body nodes in no cell with an interior fluid node (wetted only by
            free-surface particles, nothing fixes their pressure otherwise: the pressure
            matrix is singular there).
    """

    __slots__ = (
        "cells", "boundary_facets", "free_surface_facets", "free_surface",
        "isolated", "in_mesh", "solid_cells", "atmospheric",
    )

    def __init__(self, cells, boundary_facets, free_surface_facets, free_surface,
                 isolated, in_mesh, solid_cells, atmospheric=None):
        self.atmospheric = free_surface if atmospheric is None else atmospheric
        self.cells = cells
        self.boundary_facets = boundary_facets
        self.free_surface_facets = free_surface_facets
        self.free_surface = free_surface
        self.isolated = isolated
        self.in_mesh = in_mesh
        self.solid_cells = solid_cells

    @property
    def boundary_nodes(self) -> np.ndarray:
        """Particles on the boundary of the fluid mesh (walls included)."""
        return np.unique(self.boundary_facets)

    def __repr__(self) -> str:
        return (f"AlphaShape(cells={len(self.cells)}, boundary_facets={len(self.boundary_facets)}, "
                f"free_surface={len(self.free_surface)}, isolated={len(self.isolated)})")


# -- Delaunay ------------------------------------------------------------------------------
def _check_points(x: np.ndarray) -> None:
    n, gdim = x.shape
    if n < gdim + 1:
        raise ValueError(f"{n} points cannot make a {gdim}-D simplex: at least {gdim + 1} are needed")
    if not np.isfinite(x).all():
        raise ValueError("point coordinates contain NaN or infinite values")
    centred = x - x.mean(axis=0)
    singular = np.linalg.svd(centred.T @ centred, compute_uv=False)
    if singular[-1] <= 1e-13 * max(singular[0], 1e-300):  # thickness below ~3e-7 of the extent
        word = "collinear" if gdim == 2 else "coplanar (or collinear)"
        raise ValueError(f"all {n} points are {word}: they span no {gdim}-D volume")


def _report_duplicates(x: np.ndarray, missing: np.ndarray) -> None:
    tree = scipy.spatial.cKDTree(x)
    i = int(missing[0])
    _, j = tree.query(x[i], k=2)
    partner = [int(k) for k in np.atleast_1d(j) if k != i][0]
    raise ValueError(
        f"{missing.size} duplicate point(s): particle {i} at {x[i].tolist()} coincides with "
        f"particle {partner}; remove or merge coincident particles before meshing"
    )


def delaunay(x: np.ndarray, backend: str = "qhull",
             tie_length: np.ndarray | float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Delaunay simplices of points and their neighbours.

    Args:
        x: ``(n, gdim)`` points.
        backend: ``"qhull"``, ``"triangle"`` or ``"auto"`` (see :class:`RemeshSettings`).
        tie_length: 3-D only: the length (one, or one per point) in whose units a
            point's position sets the weight that breaks its cospherical ties; a
            particle's own h keeps the ties of a wall lattice broken the same way
            whatever the rest of the cloud does. None: the mean spacing of ``x``.

    Returns:
        ``(simplices, neighbors)``: int arrays of shape ``(ns, gdim+1)``;
        ``neighbors[i, k]`` is the simplex opposite vertex ``k`` of simplex ``i``, -1 on
        the convex hull.

    Raises:
        ValueError: too few points, non-finite, duplicate, collinear or coplanar points.
    """
    x = np.asarray(x, dtype=np.float64)
    _check_points(x)
    gdim = x.shape[1]
    triangle = _triangle_module() if (gdim == 2 and backend in ("triangle", "auto")) else None
    if triangle is not None:
        out = triangle.triangulate({"vertices": x}, "nzQ")
        if "triangles" not in out or len(out["triangles"]) == 0:
            raise ValueError("Delaunay triangulation (Triangle) found no triangle: degenerate points")
        simplices = out["triangles"].astype(np.int64)
        neighbors = out["neighbors"].astype(np.int64)
        # Triangle orders neighbour k opposite vertex k too.
    elif gdim == 3:
        simplices, neighbors = _lifted_delaunay(x, tie_length)
    else:
        try:
            tri = scipy.spatial.Delaunay(x - _reference_point(x))
        except QhullError as err:
            raise ValueError(f"Delaunay triangulation failed (degenerate point set): {err}") from None
        simplices = tri.simplices.astype(np.int64)
        neighbors = tri.neighbors.astype(np.int64)
    used = _mask(x.shape[0], simplices)
    if not used.all():
        _report_duplicates(x, np.flatnonzero(~used))
    return simplices, neighbors


def _reference_point(x: np.ndarray) -> np.ndarray:
    """The point Qhull's 2-D coordinates are taken from: the bounding-box midpoint,
    rounded to a multiple of the power of two at or above the cloud's extent.

    Qhull works in the raw coordinates, where far from the origin (5e6 m, a UTM
    northing) the digits that tell particles 0.04 m apart are rounded away: it found
    72 false duplicates at 1e6 m and dropped a cell at 1e5 m. The rounding makes the
    reference 0 for a cloud about the origin, so that its cells stay bit for bit those
    of its raw coordinates: the cocircular ties of a lattice are broken by rounding,
    which any other shift changes.
    """
    lower, upper = x.min(axis=0), x.max(axis=0)
    step = 2.0 ** math.ceil(math.log2(max(float(np.max(upper - lower)), 1e-300)))
    return np.round(0.5 * (lower + upper) / step) * step


# Size of the lift that breaks cospherical ties, in units of the squared spacing: far
# above rounding (about 1e-10 here), far below any real difference between spheres.
_TIE_LIFT = 1e-6


def _lifted_delaunay(x: np.ndarray, tie_length=None) -> tuple[np.ndarray, np.ndarray]:
    """3-D Delaunay with cospherical ties broken consistently: the lower hull of the
    points lifted to ``|y|^2 + eps w``, y the points in units of their mean spacing and
    w in [0, 1) a fixed function of the position in units of ``tie_length``.

    The eight corners of a lattice cube are cospherical, and Qhull's Delaunay (option
    Qt) fills such ties with flat tetrahedra wherever two cubes split their shared face
    along different diagonals: 1,269 of 6,799 cells in a small lattice tank. Dropped,
    they leave cracks, and the divergence form of G then pushes water at rest by its
    own hydrostatic pressure (a median of 1 g at the interior nodes of that tank). A
    generic lift makes the triangulation a regular one, which has no flat cell: every
    cube is split into thick tetrahedra whose faces match (0 flat cells, the smallest
    h^3 / 6), and away from ties it is the Delaunay triangulation itself.

    w is a function of each point's own position only (not of the cloud's centre or
    mean spacing, which every inserted, merged or dried particle moves): a regular
    triangulation is local, so a particle added in the water changes no tie at a wall.
    With w from the centred cloud, 13 particles inserted in the interior of a gmsh box
    of water at rest re-split the wall squares the contact layer stands on; its alpha
    test then took and gave back up to 4 % of the volume a step, and the water moved
    (0.09 sqrt(g H) after 12 steps).
    """
    centre = x.mean(axis=0)
    extent = np.ptp(x, axis=0)
    spacing = float(np.prod(np.maximum(extent, 1e-300)) / len(x)) ** (1.0 / 3.0)
    y = (x - centre) / spacing
    unit = spacing if tie_length is None else np.asarray(tie_length, dtype=float).reshape(-1, 1)
    # Positions far from the origin lose the digits sin needs: reduce them first
    # (exactly, by whole multiples of 4096 lengths, so w stays a function of x alone).
    u = x / unit
    u = u - 4096.0 * np.floor(u / 4096.0)
    w = np.modf(np.abs(np.sin(u @ np.array([12.9898, 78.233, 37.719])) * 43758.5453))[0]
    lifted = np.column_stack([y, (y * y).sum(axis=1) + _TIE_LIFT * w])
    try:
        hull = scipy.spatial.ConvexHull(lifted, qhull_options="Qt")
    except QhullError as err:
        raise ValueError(f"Delaunay triangulation failed (degenerate point set): {err}") from None
    lower = np.flatnonzero(hull.equations[:, 3] < 0)
    index = np.full(len(hull.simplices), -1, dtype=np.int64)
    index[lower] = np.arange(lower.size)
    simplices = hull.simplices[lower].astype(np.int64)
    neighbors = index[hull.neighbors[lower]]
    return simplices, neighbors


# -- alpha shape ---------------------------------------------------------------------------
def circumradius_and_measure(x: np.ndarray, simplices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumradius and area (volume) of every simplex, in closed form."""
    p0 = x[simplices[:, 0]]
    if x.shape[1] == 2:
        a = x[simplices[:, 1]] - p0
        b = x[simplices[:, 2]] - p0
        det = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        aa = (a * a).sum(axis=1)
        bb = (b * b).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ux = (b[:, 1] * aa - a[:, 1] * bb) / (2 * det)
            uy = (a[:, 0] * bb - b[:, 0] * aa) / (2 * det)
        radius = np.sqrt(ux * ux + uy * uy)
        measure = 0.5 * np.abs(det)
    else:
        a = x[simplices[:, 1]] - p0
        b = x[simplices[:, 2]] - p0
        c = x[simplices[:, 3]] - p0
        bxc = np.cross(b, c)
        det = (a * bxc).sum(axis=1)
        num = ((a * a).sum(axis=1)[:, None] * bxc
               + (b * b).sum(axis=1)[:, None] * np.cross(c, a)
               + (c * c).sum(axis=1)[:, None] * np.cross(a, b))
        with np.errstate(divide="ignore", invalid="ignore"):
            radius = np.linalg.norm(num, axis=1) / (2 * np.abs(det))
        measure = np.abs(det) / 6.0
    radius[~np.isfinite(radius)] = np.inf
    return radius, measure


def _mask(n: int, indices: np.ndarray) -> np.ndarray:
    """Boolean mask of length n, True at every index in ``indices`` (any shape)."""
    mask = np.zeros(n, dtype=bool)
    mask[np.asarray(indices).ravel()] = True
    return mask


def _enclosed_flat(neighbors: np.ndarray, fluid_cell: np.ndarray, flat: np.ndarray,
                   solid: np.ndarray) -> np.ndarray:
    """The flat simplices that lie inside the fluid (or against a wall), not on a free surface.

    A flat simplex (a candidate: a fluid node, dropped for its measure only) is enclosed
    when each of its neighbours is a fluid cell, a solid simplex (no fluid node, small
    enough to be kept: the inside of a wall or body) or an enclosed flat simplex: a
    cluster of flat simplices whose neighbours outside the cluster are all fluid cells or
    solid. One neighbour that is none (the hull) or some other dropped simplex (too big,
    dry) opens the whole cluster.
    """
    if not flat.any():
        return flat
    across = np.where(neighbors >= 0, neighbors, 0)
    good = (neighbors >= 0) & (fluid_cell | flat | solid)[across]
    leaky = flat & ~good.all(axis=1)
    if not leaky.any():
        return flat
    # Clusters of flat simplices (connected through shared facets) open together.
    rows = np.flatnonzero(flat)
    number = np.full(flat.size, -1, dtype=np.int64)
    number[rows] = np.arange(rows.size)
    pair = flat[across[rows]] & (neighbors[rows] >= 0)
    i = np.broadcast_to(number[rows][:, None], pair.shape)[pair]
    j = number[across[rows][pair]]
    graph = scipy.sparse.coo_matrix((np.ones(i.size, dtype=np.int8), (i, j)),
                                    shape=(rows.size, rows.size))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    open_cluster = np.zeros(label.max() + 1, dtype=bool)
    open_cluster[label[leaky[rows]]] = True
    enclosed = np.zeros_like(flat)
    enclosed[rows[~open_cluster[label]]] = True
    return enclosed


def _open_facets(neighbors: np.ndarray, fluid_cell: np.ndarray,
                 flat: np.ndarray | None = None, solid: np.ndarray | None = None) -> np.ndarray:
    """Boundary facets: facets of fluid cells whose neighbour across is not a fluid cell.

    A neighbour that is an enclosed flat simplex (see :func:`_enclosed_flat`) closes the
    facet: a crack of no volume inside the fluid, not a boundary. Where such a simplex
    lies against a solid one instead, its own facet there (solid nodes only) is the wall
    boundary, and is marked too.
    """
    across = np.where(neighbors >= 0, neighbors, 0)
    if flat is None:
        return ((neighbors < 0) | ~fluid_cell[across]) & fluid_cell[:, None]
    enclosed = _enclosed_flat(neighbors, fluid_cell, flat, solid)
    open_facet = ((neighbors < 0) | ~(fluid_cell | enclosed)[across]) & fluid_cell[:, None]
    if enclosed.any():
        open_facet |= enclosed[:, None] & (neighbors >= 0) & solid[across]
    return open_facet


def _facets_where(cells: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Facets opposite vertex k of cell i for every ``mask[i, k]``."""
    nv = cells.shape[1]
    parts = []
    for k in range(nv):
        rows = cells[mask[:, k]]
        parts.append(np.delete(rows, k, axis=1))
    return np.concatenate(parts) if parts else np.empty((0, nv - 1), dtype=cells.dtype)


def alpha_shape(cloud: ParticleCloud, settings: RemeshSettings | None = None,
                up=None) -> AlphaShape:
    """The alpha-shape analysis domain of a cloud (Section 5).

    Args:
        cloud: the particles; their h sets the local alpha radius.
        settings: remeshing parameters (defaults if None).
        up: the direction against gravity, if any; with it, cells of a wall facet that
            lies above the one free-surface fluid node of the cell are dropped where
            ``RemeshSettings.keeps_dry_wall_cells`` says so (3-D by default).
    """
    settings = settings or RemeshSettings()
    # Triangle is fast enough that finding the dry walls costs more than it saves.
    triangle = (cloud.gdim == 2 and settings.backend in ("triangle", "auto")
                and _triangle_module() is not None)
    used = None if triangle else _possible_nodes(cloud, settings)
    if used is None:
        simplices, neighbors = delaunay(cloud.x, settings.backend, cloud.h)
    else:
        try:
            simplices, neighbors = delaunay(cloud.x[used], settings.backend, cloud.h[used])
            simplices = used[simplices]
        except ValueError:
            # The subset can be degenerate where the cloud is not (three flying
            # particles in a row near a wall); where the cloud is too, its message
            # numbers the particles of the subset. The whole cloud's triangulation
            # serves in the first case and raises with the cloud's numbers in the second.
            simplices, neighbors = delaunay(cloud.x, settings.backend, cloud.h)
    return filter_simplices(cloud, simplices, neighbors, settings, up)


def _above_the_water(cloud: ParticleCloud, cells: np.ndarray, free_surface: np.ndarray,
                     up) -> np.ndarray:
    """Wall and body nodes of the mesh higher (by a quarter of their h) than every fluid
    node they share a cell with, and sharing one with a free-surface node: dry, above
    the water line.

    Such a node is held at the pressure the free surface extrapolates to it
    (:mod:`~pfem_dolfinx.waterline`) even where a fluid node of its cells has no open
    facet: the water's top corner node in a corner of two walls can be enclosed by the
    cells that join it to the dry walls above it. Solved for instead, the dry nodes
    there took -210 instead of -392 Pa (-rho g h) and the corner +100 instead of 0, and
    a gmsh box of water at rest moved (4e-2 to 1.3e-1 sqrt(g H)).
    """
    fluid = cloud.kind == Kind.FLUID
    height = cloud.x @ np.asarray(up, dtype=float)
    highest = np.where(fluid[cells], height[cells], -np.inf).max(axis=1)   # per cell
    # A quarter of h above, not merely above: a wall node at the water line's height
    # stays solved for (as it was), and rounding does not decide which it is: with
    # `>` the demo's 1- and 2-rank runs parted at step 171 and one step was retried.
    # A node is below (or level with) the water of one of its cells where that cell's
    # highest fluid node comes within the margin; per cell corner, not through a
    # per-node maximum (np.maximum.at: 1.2 ms a step at 3k particles), and the same
    # decision bit for bit, since adding the margin keeps the order of floats.
    node = cells.ravel()
    reached = np.repeat(highest, cells.shape[1]) + 0.25 * cloud.h[node] >= height[node]
    below = _mask(cloud.n, node[reached])
    surface = _mask(cloud.n, free_surface)
    beside_surface = _mask(cloud.n, cells[surface[cells].any(axis=1)])
    return np.flatnonzero(~fluid & beside_surface & ~below)


def _possible_nodes(cloud: ParticleCloud, settings: RemeshSettings) -> np.ndarray | None:
    """The particles that can be a node of a cell the alpha shape keeps, or None for all.

    A kept cell has a circumradius R below ``alpha * h`` and a node that is not a wall
    particle, so its nodes lie within 2 R of that node: a wall particle farther than
    ``2 * max(alpha, contact_alpha) * max(h)`` from every other particle (fluid, body,
    bed) is in no circumsphere of a kept cell. Leaving it out of the triangulation
    therefore keeps every kept cell Delaunay and makes no new cell that passes the
    criterion: the alpha shape is the same (up to how cocircular ties are broken), and
    the dry walls of a tank, most of its particles in 3-D, are not triangulated every
    step (3-D benchmark column, 15.5k particles: Qhull 0.30 s instead of 1.13 s; 2-D
    dam break with Qhull: 13 ms instead of 17). Only cells between two walls far from
    everything else, which nothing uses, are lost.
    """
    wall = cloud.kind == Kind.WALL
    if not wall.any() or wall.all():
        return None
    reach = 2.0 * max(settings.alpha, settings.contact_alpha) * float(cloud.h.max()) * (1 + 1e-9)
    others = np.flatnonzero(~wall)
    distance, _ = scipy.spatial.cKDTree(cloud.x[others]).query(
        cloud.x[wall], distance_upper_bound=reach)
    near = np.zeros(cloud.n, dtype=bool)
    near[others] = True
    near[np.flatnonzero(wall)[np.isfinite(distance)]] = True
    if near.sum() < cloud.gdim + 1 or near.all():
        return None
    return np.flatnonzero(near)


def is_flat(measure: np.ndarray, h_mean: np.ndarray, fraction: float, gdim: int) -> np.ndarray:
    """The rule that calls a simplex flat: its measure (of either sign) at most
    ``fraction * h_mean**gdim`` (``RemeshSettings.flat_measure``). The alpha shape drops
    such simplices unless they close a crack; the fluid solver and the time step's
    inversion bound tell those it kept by the same rule."""
    return np.abs(measure) <= fraction * h_mean**gdim


def _warn_if_degenerate(n_flat: int, n_fluid: int) -> None:
    """Warn once per process when many simplices with a fluid node are flat.

    Only simplices with a fluid node count: the walls are exact lattices in every run and
    their flat simplices are dropped as all-wall anyway.
    """
    global _flat_warning_given
    if _flat_warning_given or n_flat <= FLAT_WARNING_FRACTION * n_fluid:
        return
    _flat_warning_given = True
    warnings.warn(
        f"{n_flat} of the {n_fluid} Delaunay simplices with a fluid node "
        f"({100 * n_flat / n_fluid:.0f} %) are flat: the particle cloud is degenerate "
        "(collinear, coplanar or cospherical points, e.g. an exact cubic lattice). Flat "
        "simplices are dropped, but those the fluid encloses are kept, to close the "
        "cracks they would leave (RemeshSettings.close_cracks; this warning is given once)",
        FlatSimplexWarning, stacklevel=4)


def filter_simplices(cloud: ParticleCloud, simplices: np.ndarray, neighbors: np.ndarray,
                     settings: RemeshSettings, up=None) -> AlphaShape:
    """Apply the alpha criterion and find boundaries; see :func:`alpha_shape`."""
    gdim = cloud.gdim
    h_mean = cloud.h[simplices].mean(axis=1)
    radius, measure = circumradius_and_measure(cloud.x, simplices)
    kind = cloud.kind[simplices]
    fluid_node = kind == Kind.FLUID
    solid_nodes = (~fluid_node).sum(axis=1)
    # A cell of a wall facet and one fluid node is the fluid-wall contact (Section
    # 6.1); with alpha = 1.4 it forms while the particle is still 2.7 h from the wall,
    # which is why its alpha is a setting of its own.
    alpha = np.where(solid_nodes >= gdim, settings.contact_alpha, settings.alpha)
    thick = ~is_flat(measure, h_mean, settings.flat_measure(gdim), gdim)
    keep = (radius < alpha * h_mean) & thick

    has_fluid = fluid_node.any(axis=1)
    # Flat simplices with a fluid node: dropped (no volume to integrate on), but one
    # enclosed by fluid cells is a crack inside the water, not a free surface. Qhull
    # makes many of them in an exact cubic lattice (eight cospherical corners).
    flat = ~thick & has_fluid
    n_flat = int(np.count_nonzero(flat))
    solid = None
    if n_flat:
        _warn_if_degenerate(n_flat, int(np.count_nonzero(has_fluid)))
        solid = ~has_fluid & (radius < alpha * h_mean)   # inside a wall or body, or kept
    else:
        flat = None
    # A simplex of nodes of one wall or one body is inside that solid, never fluid.
    owner = cloud.body[simplices].astype(np.int64) * 8 + kind
    one_solid = (owner == owner[:, :1]).all(axis=1) & ~has_fluid
    fluid_cell = keep & has_fluid
    if flat is not None and settings.close_cracks:
        # A flat simplex enclosed by the water is a crack, and leaving it out of the
        # mesh is not neutral: G p (the divergence form) then pushes the nodes around
        # it with the pressure itself. Kept, it closes the crack; the fluid solver
        # gives it G and mass but no viscous or stabilisation terms (fluid._flat_cells).
        # Its circumradius says nothing here (a flat triangle's is unbounded).
        crack = (_enclosed_flat(neighbors, fluid_cell, flat, solid)
                 & (measure > CRACK_FLOOR * h_mean**gdim))
        fluid_cell |= crack
        flat = flat & ~crack
    solid_cells = simplices[keep & ~has_fluid & ~one_solid]

    open_facet = _open_facets(neighbors, fluid_cell, flat, solid)
    if up is not None and not settings.keeps_dry_wall_cells(gdim):
        # A wall facet higher than the one free-surface fluid node of its cell bounds a
        # wedge of air, not water: its weight has no pressure to carry it and the water
        # climbs the wall there. Cells of a wall facet below or beside the node are the
        # fluid-wall contact of Section 6.1 and stay.
        on_surface = _mask(cloud.n, _facets_where(simplices, open_facet))
        # In 3-D a cell of two free-surface fluid nodes and two wall nodes, one of
        # them above the water line, is such a wedge too: it adds to the fluid nodes'
        # mass and, all its nodes at p = 0, nothing to their support (a lattice tank
        # at rest: its surface nodes at the walls fell at 0.25 g). In 2-D only the
        # cells of one fluid node are judged (cells of two change the dam break).
        lone = ((solid_nodes == gdim) if gdim == 2 else (solid_nodes >= 2)) & fluid_cell
        lone &= ~(fluid_node & ~on_surface[simplices]).any(axis=1)
        if lone.any():
            rows = np.flatnonzero(lone)
            height = cloud.x[simplices[rows]] @ np.asarray(up, dtype=float)
            is_fluid = fluid_node[rows]
            wall_height = np.where(is_fluid, 0.0, height).sum(axis=1) / (~is_fluid).sum(axis=1)
            fluid_height = np.where(is_fluid, height, 0.0).sum(axis=1) / is_fluid.sum(axis=1)
            dry = rows[wall_height > fluid_height]
            if dry.size:
                fluid_cell[dry] = False
                open_facet = _open_facets(neighbors, fluid_cell, flat, solid)
    boundary_facets = _facets_where(simplices, open_facet)
    cells = simplices[fluid_cell]

    solid_facet = (cloud.kind[boundary_facets] != Kind.FLUID).all(axis=1)
    free_surface_facets = boundary_facets[~solid_facet]
    on_boundary = _mask(cloud.n, boundary_facets)
    in_mesh = _mask(cloud.n, cells)
    is_fluid = cloud.kind == Kind.FLUID
    free_surface = np.flatnonzero(on_boundary & is_fluid)
    isolated = np.flatnonzero(is_fluid & ~in_mesh)
    interior_fluid = is_fluid & ~on_boundary
    supported = _mask(cloud.n, cells[interior_fluid[cells].any(axis=1)])
    unsupported = np.flatnonzero(in_mesh & ~is_fluid & ~supported)
    if up is not None:
        unsupported = np.union1d(unsupported, _above_the_water(cloud, cells, free_surface, up))
    atmospheric = np.union1d(free_surface, unsupported)
    return AlphaShape(cells, boundary_facets, free_surface_facets, free_surface,
                      isolated, in_mesh, solid_cells, atmospheric)
