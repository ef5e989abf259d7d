"""Lagrangian incompressible flow: the FIC forms and the iterative fractional step.

Section 3 of Oñate et al. (2008). With equal-order P1 velocity v, pressure p and
pressure-gradient projection pi, the Galerkin form of Eqs. (21)-(23) is

    M dv/dt + K v - G p - f = 0                       (25a)
    G^T v + L p + Q pi      = 0                       (25b)
    Q^T p + M^ pi           = 0                       (25c)

with, for test functions w (velocity) and q (pressure),

    M  : rho w.v                  (lumped: M_d)
    K v: s(v) : eps(w),  s = 2 mu (eps(v) - div(v) I / 3)        Eq. (8)
    G p: p div(w)            G^T v: q div(v)
    L p: tau grad(q).grad(p) Q pi : tau grad(q).pi     Q^T p: tau w.grad(p)
    M^ : tau w.pi (lumped)    f: rho g.w

Each time step iterates Steps 1-6 of Section 3.4 on the updated configuration: the mesh
keeps its connectivity but its nodes move with the iterate, and every matrix is
assembled again where the nodes are (the first iterate is placed at x^n + dt v^n, a
prediction that saves one or two iterations). The pressure increment solves
``(L + dt S) dp = -(G^T v* + Q pi^j + L p^j)`` with ``S = G^T M_d^-1 G`` (Eq. 29b; the
rows of velocity dofs fixed by walls are removed from ``M_d^-1``) or, as the paper's
alternative, ``S`` a Laplacian, with ``p = 0`` on the free surface.

Several fluids may share one cloud (oil over water, a viscous blob beside water): a
particle's ``material`` picks its :class:`Fluid` from ``FluidSettings.fluids``, and rho
and mu are cell-wise (DG0) coefficients of the forms, each cell the mean over the
materials its nodes hold, each counted once (a wall node holds that of the nearest
fluid particle; see :func:`_cell_properties`). Where the mesh holds fluids of
different rho, the projection pi and the stabilisation term L act on grad p - rho g
rather than grad p (see :meth:`_Step.project`): with both, a layered fluid at rest is
an exact discrete solution. One fluid gives constant cell values and the forms of a
single Newtonian fluid, unchanged.

The stabilisation parameter of Eq. (15), ``tau = 3 h^2 / (8 mu)``, is about 10^4 times
``dt / rho`` for water at h = 1 cm: L then swamps dt S and the pressure collapses. The
default bounds it with an inertial term, ``1/tau = 8 mu / (3 h^2) + c rho / dt``, with
c = 0.8 in 2-D, a little below Kratos' PFEM fluid elements' 1 (``1/tau = rho |v| / h +
rho / dt + 8 mu / h^2``), and c = 2 in 3-D (``FluidSettings.tau_inertia``, measured in
:meth:`FluidSettings.tau_inertia_factor`); ``tau="paper"`` keeps Eq. (15). h is
``V_e^(1/d)`` as in the paper.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from types import MappingProxyType

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import scipy.spatial
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from . import checks, compat
from .fem_mesh import FemMesh
from .mesher import is_flat
from .particles import Kind
from .volume import pressure_on_facets, signed_measure

__all__ = ["Fluid", "FluidSettings", "FractionalStep", "StepResult", "INVERTED", "PRESSURE_KSP_OPTIONS"]

INVERTED = "a cell turned inside out"   # StepResult.failure when the nodes moved too far

_TAU = ("bounded", "paper")
_DRY_WALL_PRESSURE = ("hydrostatic", "zero")
_OPERATORS = ("schur", "laplacian")


def _check_positive(settings, name: str, optional: bool = False) -> None:
    value = checks.real_field(settings, name, "a positive number", optional)
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{type(settings).__name__}.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Fluid:
    """One Newtonian fluid: the material of the particles whose ``material`` names it.

    Attributes:
        rho: density [kg/m^3].
        mu: dynamic viscosity [Pa s].
    """

    __slots__ = ("rho", "mu")
    rho: float
    mu: float

    def __post_init__(self):
        for name in ("rho", "mu"):
            _check_positive(self, name)

    def __reduce__(self):
        # Frozen and slotted: pickle's default would set the slots after creation.
        return (Fluid, (self.rho, self.mu))


# The pressure solve's options unless FluidSettings.petsc_options give others: CG
# with block-Jacobi/ICC(0), rebuilt every step (at 3k particles 15 ms a step against
# 35-50 ms for hypre or GAMG, see the README).
PRESSURE_KSP_OPTIONS = MappingProxyType({
    "ksp_type": "cg", "pc_type": "bjacobi", "sub_pc_type": "icc",
    "ksp_atol": 1e-14, "ksp_max_it": 1000})


@dataclass(frozen=True)
class FluidSettings:
    """Material and solver parameters of the fluid (checked when made: a number may
    be numpy's, a bool is none, a flag is True or False).

    Attributes:
        rho: density [kg/m^3] of material 0 when ``fluids`` is empty.
        mu: dynamic viscosity [Pa s] of material 0 when ``fluids`` is empty.
        fluids: one :class:`Fluid` per material, ``fluids[k]`` for the particles of
            ``material == k``; empty (the default) for the single fluid ``Fluid(rho,
            mu)``. When given, ``rho`` and ``mu`` are not used, and one given other
            than its default is refused.
        gravity: body acceleration [m/s^2], one entry per dimension.
        tau: ``"bounded"`` (default) or ``"paper"`` (Eq. 15), see the module doc.
        tau_inertia: c in the bounded ``1/tau = 8 mu / (3 h^2) + c rho / dt``. None:
            0.8 in 2-D, 2 in 3-D (:meth:`tau_inertia_factor`).
        retry_tau_inertia: the c with which the simulation first retries a step that
            did not converge, at the same dt, when it is larger than the c in use: the
            iterations contract faster with it (by about 1/(1 + c)). None: no such
            retry, straight to the lagged projection and then half the dt (as with
            ``tau="paper"``, which has no c).
        pressure_operator: ``"schur"`` for ``S = G^T M_d^-1 G`` (Eq. 29b) or
            ``"laplacian"`` for the Laplacian approximation.
        free_surface_pressure: impose p = 0 (atmospheric) on free-surface nodes.
        dry_wall_pressure: the pressure held at wall and body nodes wetted only by the
            free surface: ``"hydrostatic"``, extrapolated from the free-surface
            particles that wet them, with the traction of the free-surface facets where
            it is not zero (:mod:`~pfem_dolfinx.waterline`: water at rest stays at rest
            whatever the walls' spacing), or ``"zero"`` (the paper's p = 0 on the whole
            free surface). None: ``"hydrostatic"`` with the bounded tau (2-D and
            3-D), ``"zero"`` with the paper's (:meth:`dry_walls`).
        projection: ``"implicit"`` (Step 2 also carries ``-Q M^_d^-1 Q^T dp``, so the
            pressure does not wait for pi over the iterations: about 4 iterations a step
            instead of 10; Step 4 is unchanged) or ``"lagged"`` (the paper: pi^j in
            Step 2, updated in Step 4; each iteration then shrinks the pressure error by
            only about L / (L + dt S) = 1 / (1 + c) with the bounded tau: 0.56 in 2-D,
            where c = 0.8, and 1/3 in 3-D).
        reuse_preconditioner: build the preconditioner (ICC(0) factors, or an AMG
            hierarchy) on the first iteration of a step and keep it for the others.
        reuse_operator: keep the pressure operator ``L + dt S`` of an iteration for the
            next one while the iterations contract (each at least halves the change of
            v and p); otherwise it is assembled again where the nodes are. The
            right-hand side is always assembled there, so the converged v and p are
            those of the updated matrices; only how fast the iterations get there
            changes. Keeping it saves about 1.3 ms an iteration at 3k particles; in 3-D,
            where slivers move far within a step, keeping it regardless cost
            iterations and retries, hence the contraction test. False assembles it
            every iteration.
        inexact_increments: solve the pressure increments after a step's first to a
            relative tolerance of :meth:`pressure_stop` (unless the KSP's own is
            looser), not :meth:`pressure_ksp_rtol`: each is a correction that the
            stop measures against that tolerance, so its own error is that much
            smaller again. The converged state agrees to the KSP tolerance. False
            solves every increment to the KSP's rtol.
        remesh_projection: before Step 1, correct v^n so that it meets the continuity
            equation of the new mesh (assembled at x^n, where the last step left those
            terms in balance on the old cells): the divergence that new cells bring
            (a contact, a splash merging with the pool, an inserted particle) is then
            taken out by a velocity correction instead of the step's pressure, which
            otherwise stops it within one dt as a peak of about rho |dv| h / dt at one
            node. The velocity change is the same; what the step reports as p is then
            the pressure of the flow, and the impulse of the correction is reported
            per step as ``p_remesh_max``. Not in the paper. Costs an assembly at x^n
            and one more pressure solve per step (see the README).
        max_iterations: most fractional-step iterations in one step.
        tolerance: relative change of v that ends the iterations.
        pressure_tolerance: relative change of p that ends them. None: 1e-3 in 2-D,
            ``tolerance`` in 3-D (:meth:`pressure_stop`).
        petsc_options: options of the pressure solve, under ``petsc_prefix``, on top
            of :data:`PRESSURE_KSP_OPTIONS` (CG with block-Jacobi/ICC(0)): a key given
            here wins, the others stay (:meth:`pressure_options`). Without a
            ``ksp_rtol`` (here or on the command line) the relative tolerance is
            :meth:`pressure_ksp_rtol`.
        petsc_prefix: PETSc options prefix of the pressure KSP.
    """

    rho: float = 1000.0
    mu: float = 1e-3
    fluids: tuple = ()
    gravity: tuple = (0.0, -9.81)
    tau: str = "bounded"
    tau_inertia: float | None = None
    retry_tau_inertia: float | None = 2.0
    pressure_operator: str = "schur"
    free_surface_pressure: bool = True
    dry_wall_pressure: str | None = None
    projection: str = "implicit"
    reuse_preconditioner: bool = True
    reuse_operator: bool = True
    inexact_increments: bool = True
    remesh_projection: bool = False
    max_iterations: int = 20
    tolerance: float = 1e-4
    pressure_tolerance: float | None = None
    petsc_options: dict = field(default_factory=dict)
    petsc_prefix: str = "pfem_pressure_"

    def __post_init__(self):
        for name in ("rho", "mu"):
            _check_positive(self, name)
        self._check_fluids()
        self._check_gravity()
        if self.tau not in _TAU:
            raise ValueError(f"FluidSettings.tau must be one of {_TAU}, got {self.tau!r}")
        if self.dry_wall_pressure is not None and self.dry_wall_pressure not in _DRY_WALL_PRESSURE:
            raise ValueError(f"FluidSettings.dry_wall_pressure must be one of "
                             f"{_DRY_WALL_PRESSURE}, got {self.dry_wall_pressure!r}")
        _check_positive(self, "tau_inertia", optional=True)
        _check_positive(self, "retry_tau_inertia", optional=True)
        for name in ("free_surface_pressure", "reuse_preconditioner", "reuse_operator",
                     "inexact_increments", "remesh_projection"):
            checks.flag_field(self, name)
        checks.integer_field(self, "max_iterations", "an integer >= 1")
        checks.real_field(self, "tolerance", "a number in (0, 1)")
        checks.real_field(self, "pressure_tolerance", "a number in (0, 1)", optional=True)
        if not isinstance(self.petsc_options, dict):
            checks.refuse(self, "petsc_options", "a dict of PETSc options, e.g. {'ksp_type': 'cg'}")
        if not isinstance(self.petsc_prefix, str):
            checks.refuse(self, "petsc_prefix", "a str, e.g. 'pfem_pressure_'")
        if self.pressure_operator not in _OPERATORS:
            raise ValueError(f"FluidSettings.pressure_operator must be one of {_OPERATORS}, "
                             f"got {self.pressure_operator!r}")
        if self.projection not in ("lagged", "implicit"):
            raise ValueError(f"FluidSettings.projection must be 'lagged' or 'implicit', got {self.projection!r}")
        if self.projection == "implicit" and self.pressure_operator != "schur":
            raise ValueError("FluidSettings.projection='implicit' needs pressure_operator='schur'")
        if self.max_iterations < 1:
            raise ValueError(f"FluidSettings.max_iterations must be an integer >= 1, got {self.max_iterations!r}")
        if not (math.isfinite(self.tolerance) and 0 < self.tolerance < 1):
            raise ValueError(f"FluidSettings.tolerance must be in (0, 1), got {self.tolerance!r}")
        if self.pressure_tolerance is not None and not (
                math.isfinite(self.pressure_tolerance) and 0 < self.pressure_tolerance < 1):
            raise ValueError(f"FluidSettings.pressure_tolerance must be in (0, 1) or None, got "
                             f"{self.pressure_tolerance!r}")

    def _check_fluids(self) -> None:
        """``fluids`` as a tuple (a list would be mutable) of :class:`Fluid`."""
        if isinstance(self.fluids, (str, bytes, dict)) or not hasattr(self.fluids, "__iter__"):
            checks.refuse(self, "fluids", "a tuple or list of Fluid(rho, mu), () for one fluid")
        object.__setattr__(self, "fluids", tuple(self.fluids))
        for k, fluid in enumerate(self.fluids):
            if not isinstance(fluid, Fluid):
                raise ValueError(f"FluidSettings.fluids[{k}] must be a Fluid(rho, mu), got {fluid!r}")
        # With fluids, rho and mu are not used: a rho given beside them was dropped
        # without a word (FluidSettings(rho=500.0, fluids=(Fluid(1000.0, 1e-3),))).
        for name in ("rho", "mu"):
            default = type(self).__dataclass_fields__[name].default
            if self.fluids and getattr(self, name) != default:
                raise ValueError(
                    f"FluidSettings: {name}={getattr(self, name)!r} is the single fluid's and "
                    f"is not used when fluids are given; set it in each Fluid(rho, mu) of "
                    f"fluids instead")

    def _check_gravity(self) -> None:
        """``gravity`` as a tuple of 2 or 3 finite floats (an array would not compare)."""
        gravity = self.gravity
        if (isinstance(gravity, (str, bytes)) or not hasattr(gravity, "__len__")
                or not all(checks.is_real(g) for g in gravity)):
            checks.refuse(self, "gravity", "a tuple of 2 or 3 finite numbers, e.g. (0.0, -9.81)")
        if len(gravity) not in (2, 3) or not all(math.isfinite(g) for g in gravity):
            raise ValueError(f"FluidSettings.gravity must have 2 or 3 finite entries, got {gravity!r}")
        object.__setattr__(self, "gravity", tuple(float(g) for g in gravity))

    def tau_inertia_factor(self) -> float:
        """The c of the bounded tau in use: ``tau_inertia``, or its default: 0.8 in
        2-D, 2 in 3-D.

        A smaller c is a larger tau: L then spreads the divergence a new cell brings
        (a splash merging with the pool) over the patch instead of one node's
        pressure taking it, since the P1 G has a zero diagonal. The falling square at
        h = 0.01 m, three jittered draws, has 12.0 steps with a single-node pressure
        peak (6-18) with c = 0.8, 19.0 (17-22) with Kratos' PFEM fluid elements' c = 1
        and 48.7 (43-57) with the first prototype's c = 2, with the same largest drift
        (0.11, 0.12, 0.09 %). Not less: with 0.75 the dam break's surge nose lifted
        off the no-slip floor in 3 of 8 starts (none with 0.8), and below that the
        iterations contract too slowly where the square lands (c = 0.6 did not
        converge there even at dt = 8.8e-6 s), hence ``retry_tau_inertia``. In 3-D
        the column's drift grew from 0.3 to 1.7 % with c = 1, so 3-D keeps c = 2.
        """
        if self.tau_inertia is not None:
            return float(self.tau_inertia)
        return 0.8 if self.gdim == 2 else 2.0

    def dry_walls(self) -> str:
        """``dry_wall_pressure`` in use: the field, or its default.

        ``"hydrostatic"`` with the bounded tau, in 2-D and 3-D: water at rest in a tank
        whose wall particles miss the water line stays at rest (it moved at 0.2 sqrt(g H)
        in 2-D and 0.34 sqrt(g H) in 3-D with p = 0 there), and the dam break and the
        falling square do not change beyond their draws' spread (docs/measured.md). In
        3-D it came with the dry wall cells kept (``RemeshSettings.keep_dry_wall_cells``):
        with them dropped the lattice column of the tests drifted 1.92 % on average
        against 0.33 % with p = 0, with them kept 0.21 %. ``"zero"`` with
        ``tau="paper"``, whose pressure inside collapses (see the module) and then
        disagrees with a hydrostatic one at the walls: the lagged iterations of the
        column's first step stopped converging.
        """
        if self.dry_wall_pressure is not None:
            return self.dry_wall_pressure
        return "hydrostatic" if self.tau == "bounded" else "zero"

    def pressure_stop(self) -> float:
        """The pressure tolerance in use: ``pressure_tolerance``, or its default.

        The pressure iterates contract by about 0.05 an iteration (dam break, a/38), so
        stopping at a change of 1e-3 leaves an error near 5e-5: 3.1 iterations a step
        instead of 3.7, with the same front and volume. In 3-D the column's largest
        drift was 4.3 % with it against 3.3 %, with 8 failed attempts against 5, for
        5 % less time (one run each), so 3-D keeps ``tolerance``.
        """
        if self.pressure_tolerance is not None:
            return float(self.pressure_tolerance)
        return 1e-3 if self.gdim == 2 else self.tolerance

    def pressure_ksp_rtol(self) -> float:
        """The pressure KSP's default relative tolerance: two orders below
        :meth:`pressure_stop` (1e-5 in 2-D, 1e-6 in 3-D).

        Each solve gives an increment that the next iteration corrects, so it needs
        no more digits than the iterations keep. The dam break gives the same front to
        1e-8 with 1e-5 as with 1e-6, in the same iterations, for a fifth less KSP time;
        the 3-D column at 1e-5 drifted to 8.8 % against 5.0 % (1e-8 gave the same 2-D
        front to three digits, with 25 % more KSP time).
        """
        return self.pressure_stop() / 100.0

    def pressure_options(self) -> dict:
        """The pressure KSP's options: :data:`PRESSURE_KSP_OPTIONS` with
        ``petsc_options`` over them. Given alone, ``{"ksp_monitor": None}`` ran
        GMRES with ILU, PETSc's own defaults, where CG with ICC was meant."""
        return {**PRESSURE_KSP_OPTIONS, **self.petsc_options}

    @property
    def gdim(self) -> int:
        return len(self.gravity)

    @property
    def materials(self) -> tuple:
        """The :class:`Fluid` of every material: ``fluids``, or ``(Fluid(rho, mu),)``."""
        return self.fluids or (Fluid(self.rho, self.mu),)

    def properties(self) -> tuple[np.ndarray, np.ndarray]:
        """``(rho, mu)`` of every material as arrays indexed by material."""
        table = self.materials
        return (np.array([f.rho for f in table], dtype=float),
                np.array([f.mu for f in table], dtype=float))

    def check_materials(self, kind: np.ndarray, material: np.ndarray) -> None:
        """Raise ValueError naming every fluid material without a :class:`Fluid`.

        Args:
            kind, material: the cloud's ``kind`` and ``material`` arrays; walls and
                bodies carry no material and are not checked.
        """
        count = len(self.materials)
        used = np.asarray(material)[np.asarray(kind) == Kind.FLUID]
        missing, numbers = np.unique(used[used >= count], return_counts=True)
        if missing.size:
            listed = ", ".join(f"material {k} ({n} fluid particle{'s' if n > 1 else ''})"
                               for k, n in zip(missing.tolist(), numbers.tolist()))
            given = (f"FluidSettings.fluids has {count} (materials 0 to {count - 1})"
                     if self.fluids else "FluidSettings.fluids is empty (material 0 only)")
            raise ValueError(f"no Fluid for {listed}: {given}; give one Fluid per material")


class StepResult:
    """What one fractional-step solve did."""

    __slots__ = ("converged", "iterations", "velocity_change", "pressure_change",
                 "ksp_iterations", "failure", "history", "timings", "remesh_pressure")

    def __init__(self, converged, iterations, velocity_change, pressure_change, ksp_iterations,
                 failure="", history=(), timings=None, remesh_pressure=0.0):
        self.failure = failure
        self.remesh_pressure = remesh_pressure   # largest |psi| of the remesh projection [Pa]
        self.timings = timings or {}  # seconds: assembly, solve, total
        self.history = list(history)  # (velocity change, pressure change) per iteration
        self.converged = converged
        self.iterations = iterations
        self.velocity_change = velocity_change
        self.pressure_change = pressure_change
        self.ksp_iterations = ksp_iterations

    def __repr__(self):
        return (f"StepResult(converged={self.converged}, iterations={self.iterations}, "
                f"dv={self.velocity_change:.2e}, dp={self.pressure_change:.2e}"
                f"{', ' + self.failure if self.failure else ''})")


class _Forms:
    """The abstract UFL forms of Eqs. (21)-(23), compiled once for every mesh to come.

    G and Q^T are one matrix: their rows are the two halves of a P1 vector space of
    2 d components, the velocity test function w and the projection test function w^,
    so that ``[G; Q^T] p`` gives G p and Q^T p at once and ``[G; Q^T]^T [v; pi]`` gives
    G^T v + Q pi. One assembly instead of four, and S + Q M^-1 Q^T comes out of one
    weighted product. The lumped M_d and M^ are one vector in the same way.
    """

    __slots__ = ("v_j", "inertia", "rho", "mu", "excess", "g", "p_c", "pair_c", "momentum",
                 "gradients", "masses", "stabilised_laplacian", "plain_laplacian",
                 "projected_weight", "stabilised_weight", "gradients_of", "continuity_of",
                 "orient", "thick")

    def __init__(self, comm, settings: FluidSettings, jit_options=None):
        gdim = settings.gdim
        domain, Vs, Ws, Ps = compat.abstract_spaces(gdim, 2 * gdim)
        self.v_j = compat.coefficient(Ws, 0)
        # c / dt of the bounded tau, a constant of each step's forms: a retried step
        # may take a larger c (Simulation) without compiling the forms again.
        self.inertia = ufl.Constant(domain)
        # Cell-wise, so that fluids of different rho and mu share one mesh; a cell's
        # value is set from its nodes' materials on every mesh (_cell_properties).
        cellwise = compat.abstract_cellwise_space(domain)
        self.rho = compat.coefficient(cellwise, 1)
        self.mu = compat.coefficient(cellwise, 2)
        # rho minus the densest fluid's, where the mesh holds fluids of different rho.
        self.excess = compat.coefficient(cellwise, 3)
        # +1, or -1 on a flat cell (kept to close a crack in the water) that turned
        # over while the nodes moved: p div w is then integrated with the cell's signed
        # measure, continuous through the turn, not |det J|, which flips its sign.
        self.orient = compat.coefficient(cellwise, 6)
        # 0 on such a flat cell, 1 elsewhere: its viscous and stabilisation terms grow
        # without bound as its measure goes to 0 (its G, mass and weight do not).
        self.thick = compat.coefficient(cellwise, 7)
        self.g = ufl.Constant(domain, shape=(gdim,))
        # A pressure, and a pair [v; pi], whose products with [G; Q^T] and L are wanted.
        self.p_c = compat.coefficient(Vs, 4)
        self.pair_c = compat.coefficient(Ps, 5)
        q, dp = ufl.TestFunction(Vs), ufl.TrialFunction(Vs)
        pair = ufl.TestFunction(Ps)
        w_v = ufl.as_vector([pair[i] for i in range(gdim)])          # velocity rows
        w_pi = ufl.as_vector([pair[gdim + i] for i in range(gdim)])  # projection rows
        dx = ufl.dx(domain=domain)
        # tau is constant on each cell and P1 gradients are too, so these integrands
        # are of degree 1 at most: one quadrature point is exact, whatever degree UFL
        # would estimate for the non-polynomial tau.
        dx_tau = ufl.dx(domain=domain, metadata={"quadrature_degree": 1})

        h = ufl.CellVolume(domain) ** (1.0 / gdim)
        if settings.tau == "paper":
            tau = 3 * h**2 / (8 * self.mu)
        else:
            tau = 1.0 / (8 * self.mu / (3 * h**2) + self.rho * self.inertia)

        def eps(u):
            return ufl.sym(ufl.grad(u))

        def pair_rows(p, v=w_v, pi=w_pi):
            """The integrands of G and Q^T acting on p: the rows [G; Q^T] p with the
            test function (v, pi) of the pair space, or with p = q and a pair
            coefficient (v, pi), the rows of [G; Q^T]^T [v; pi]."""
            return self.orient * p * ufl.div(v), self.thick * tau * ufl.inner(pi, ufl.grad(p))

        def stabilised_laplacian(p):
            return self.thick * tau * ufl.inner(ufl.grad(p), ufl.grad(q))

        deviatoric = 2 * self.mu * (eps(self.v_j) - ufl.div(self.v_j) * ufl.Identity(gdim) / 3)
        ones = ufl.as_vector([1.0] * gdim)
        compile_ = lambda form: compat.CompiledForm(comm, form, jit_options)
        g_p, qt_p = pair_rows(self.p_c)
        # K v^j - f - G p^j, the explicit part of Eq. (27), in the velocity rows and
        # Q^T p^j in the projection rows: Step 1 and Step 4 from one assembly. Its
        # integrand is of degree 1 too (P1 v, cell-wise rho and mu).
        self.momentum = compile_((self.thick * ufl.inner(deviatoric, eps(w_v))
                                  - self.rho * ufl.inner(self.g, w_v) - g_p + qt_p) * dx_tau)
        self.masses = compile_((self.rho * ufl.inner(ones, w_v)                  # M_d
                                + self.thick * tau * ufl.inner(ones, w_pi)) * dx_tau)  # M^ lumped
        self.gradients = compile_(sum(pair_rows(dp)) * dx_tau)                  # [G; Q^T]
        self.stabilised_laplacian = compile_(stabilised_laplacian(dp) * dx_tau)  # L
        # With fluids of different rho, pi projects grad p - rho g and L carries it too
        # (see _Step.project): these are the rho g parts, beyond the densest fluid's.
        weight = self.excess * self.g
        self.projected_weight = compile_(self.thick * tau * ufl.inner(weight, w_pi) * dx_tau)
        self.stabilised_weight = compile_(self.thick * tau * ufl.inner(weight, ufl.grad(q)) * dx_tau)
        # 1/rho per cell: the Laplacian that approximates G^T M_d^-1 G where rho varies.
        self.plain_laplacian = compile_(self.thick * ufl.inner(ufl.grad(dp), ufl.grad(q)) / self.rho * dx)
        # The products of the iterations as vectors: [G; Q^T] p and [G; Q^T]^T [v; pi] + L p,
        # the same integrals as the matrices' rows (one quadrature point is exact for both).
        # Assembling a vector costs a fraction of a matrix, so an iteration that keeps the
        # operator assembles no matrix at all (_Step.assemble).
        v_c = ufl.as_vector([self.pair_c[i] for i in range(gdim)])
        pi_c = ufl.as_vector([self.pair_c[gdim + i] for i in range(gdim)])
        self.gradients_of = compile_((g_p + qt_p) * dx_tau)
        self.continuity_of = compile_((sum(pair_rows(q, v_c, pi_c))
                                       + stabilised_laplacian(self.p_c)) * dx_tau)


def _zero(vec):
    with vec.localForm() as local:
        local.set(0.0)


def _finish(vec):
    """Sum ghost contributions into owners, then copy owners' values to ghosts."""
    vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    vec.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)


def _forward(vec):
    vec.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)


class FractionalStep:
    """The iterative fractional-step solver of Section 3.4 on one rebuilt mesh at a time.

    The constructor compiles the forms once; :meth:`solve` takes the mesh of the step.
    PETSc options of the pressure solve are read under ``settings.petsc_prefix``.

    Args:
        comm: MPI communicator.
        settings: fluid parameters.
        jit_options: passed to the form compiler.
    """

    __slots__ = ("comm", "settings", "forms")

    def __init__(self, comm, settings: FluidSettings | None = None, jit_options=None):
        self.comm = comm
        self.settings = settings or FluidSettings()
        self.forms = _Forms(comm, self.settings, jit_options)
        # Once here, so that a misspelt type or value stops the set-up, not the first step.
        try:
            self._pressure_ksp().destroy()
        except PETSc.Error as err:
            raise ValueError(
                f"the pressure KSP's options {self.settings.pressure_options()} (prefix "
                f"{self.settings.petsc_prefix!r}) were refused by PETSc: {err}") from None

    def _options(self) -> "_ScopedOptions":
        """The settings' PETSc options, in PETSc's database while a step's KSP reads them."""
        return _ScopedOptions(self.settings.petsc_prefix, self.settings.pressure_options())

    def _pressure_ksp(self):
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix(self.settings.petsc_prefix)
        # Before the options: a ksp_rtol given there wins.
        ksp.setTolerances(rtol=self.settings.pressure_ksp_rtol())
        with self._options():
            ksp.setFromOptions()
        return ksp

    # -----------------------------------------------------------------------------------
    def solve(self, fem: FemMesh, x_n: np.ndarray, v_n: np.ndarray, p_n: np.ndarray,
              fixed: np.ndarray, free_surface: np.ndarray, dt: float, projection=None,
              slip_normals: np.ndarray | None = None, material: np.ndarray | None = None,
              balanced: bool = True, tau_inertia: float | None = None,
              prescribed_pressure: np.ndarray | None = None,
              surface_force: np.ndarray | None = None, flat_measure=None):
        """One time step of Steps 1-6 on the mesh ``fem``.

        Args:
            fem: the mesh of this step (its nodes at ``x_n`` on entry).
            x_n, v_n, p_n: per-particle positions, velocities and pressures at t_n.
            fixed: boolean mask of particles whose velocity is prescribed (walls,
                bodies); their velocity is ``v_n`` and they do not move here.
            free_surface: boolean mask of the particles where p = 0 (when
                ``free_surface_pressure``).
            dt: the time step.
            projection: overrides ``settings.projection`` for this step (the simulation
                falls back to ``"lagged"`` when the implicit operator fails: it loses
                definiteness on a patch of wall nodes held by one free-surface node).
            slip_normals: ``(n, d)`` unit wall normals of the particles where only the
                normal velocity is prescribed (slip walls), zero rows elsewhere. Such
                particles do not move; their normal velocity is that of ``v_n`` and
                their tangential velocity is solved for like a fluid node's.
            material: per-particle index into ``settings.materials`` of the fluid
                particles, negative where a particle carries none (walls, bodies; such
                a node holds the material of the nearest fluid particle of the mesh);
                a cell's rho and mu are the mean over the materials its nodes hold,
                each counted once. None: every cell is material 0.
            balanced: whether ``v_n`` and ``p_n`` come from a converged step (False for
                the first step of a run, whose p = 0 holds nothing): only then does the
                remesh projection run, since it takes what is out of balance on the new
                mesh for what the new cells brought.
            tau_inertia: overrides the c of the bounded tau for this step (the
                simulation retries a step that did not converge with a larger one,
                see :meth:`FluidSettings.tau_inertia_factor`).
            prescribed_pressure: per particle, the value of p where ``free_surface``
                holds it (None: 0 everywhere; the simulation gives dry wall nodes
                their hydrostatic pressure, :func:`~pfem_dolfinx.waterline.dry_wall_pressure`).
            surface_force: ``(n, d)`` per particle, a force added to the momentum
                equation's residual (the traction of free-surface facets where the
                prescribed p is not zero, :func:`~pfem_dolfinx.waterline.surface_force`).
            flat_measure: ``(fraction, h)``, h per particle: the cells whose measure is
                below ``fraction`` times the mean h of their nodes to the power d are
                flat cells that close cracks in the water
                (``RemeshSettings.close_cracks``). They carry G (with their signed
                measure: they may turn over, which fails no step) and the mass, no
                viscous or stabilisation terms. None: no cell is flat.

        Returns:
            ``(x, v, p, result)``: per-particle arrays at t_n + dt for the mesh particles
            (other rows copied from the input) and a :class:`StepResult`.
        """
        # The options stay for the whole step: block Jacobi reads its blocks' options
        # when the first solve sets the preconditioner up.
        with self._options():
            return self._solve_step(fem, x_n, v_n, p_n, fixed, free_surface, dt, projection,
                                    slip_normals, material, balanced, tau_inertia,
                                    prescribed_pressure, surface_force, flat_measure)

    def _solve_step(self, fem, x_n, v_n, p_n, fixed, free_surface, dt, projection,
                    slip_normals, material, balanced, tau_inertia, prescribed_pressure,
                    surface_force, flat_measure=None):
        s = self.settings
        start = time.perf_counter()
        slipping = (np.zeros(len(fixed), bool) if slip_normals is None
                    else np.asarray(slip_normals).any(axis=1))
        step = _Step(self, fem, x_n, v_n, p_n, fixed & ~slipping, free_surface, dt,
                     projection or s.projection, slip_normals if slipping.any() else None,
                     material, tau_inertia, prescribed_pressure, surface_force, flat_measure)
        static = fixed | slipping
        x_start = x_n[fem.node_particle].copy()
        node_fixed = static[fem.node_particle][:, None]
        # Step 5 before the first iteration, with v^n: the first matrices are then
        # assembled about where the nodes end up, not at x^n, which saves one or two
        # iterations a step (dam break: 3.1 instead of 4.5). With the remesh projection,
        # with the corrected v^n: 2.8 iterations instead of 3.2.
        remesh_pressure = step.remesh_projection() if s.remesh_projection and balanced else 0.0
        v_start = step.v_old.x.array.reshape(-1, step.bs)[step.node_of_dof]
        fem.mesh.geometry.x[:, :step.bs] = x_start + dt * np.where(node_fixed, 0.0, v_start)
        step.turn(fem.mesh)
        converged, dv_rel, dp_rel, it, failure, history = False, np.inf, np.inf, 0, "", []
        try:
            for it in range(1, s.max_iterations + 1):
                # The operator of the first iteration serves the next ones while they
                # converge (reuse_operator); a new one needs the matrices where the nodes are.
                rebuild = it == 1 or not (s.reuse_operator and _contracting(history))
                minv = step.assemble(first=it == 1, matrices=rebuild)   # on the configuration x^j
                step.predict_velocity(minv)                    # Step 1
                dp = step.pressure_increment(minv, rebuild, later=it > 1)  # Step 2
                p_new = step.p_j.x.array + dp
                p_new[step.p_zero] = step.p_held
                v_new = step.correct_velocity(minv)            # Step 3
                step.update_pressure(p_new)
                step.project()                                 # Step 4
                # Step 6, measured before the move: the change of v and p.
                dv_rel = _relative_change(self.comm, v_new - step.v_j.x.array, v_new,
                                          step.owned_rows, step.v_scale)
                dp_rel = _relative_change(self.comm, dp, p_new, fem.num_owned, step.p_scale)
                step.v_j.x.array[:] = v_new
                history.append((dv_rel, dp_rel))
                if not (np.isfinite(dv_rel) and np.isfinite(dp_rel)):
                    raise _Diverged("non-finite velocity or pressure")
                # Step 5: x^{j+1} = x^n + v^{j+1} dt, fluid nodes only.
                v_nodes = v_new.reshape(-1, step.bs)[step.node_of_dof]
                fem.mesh.geometry.x[:, :step.bs] = x_start + dt * np.where(node_fixed, 0.0, v_nodes)
                step.turn(fem.mesh)
                if dv_rel < s.tolerance and dp_rel < s.pressure_stop():
                    converged = True
                    break
            if _has_inverted_cells(fem.mesh, step.orientation, step.flat):
                converged, failure = False, INVERTED
            elif not converged:
                failure = f"not converged in {it} iterations"
        except _Diverged as err:
            converged, failure = False, str(err)
        x, v, p = x_n.copy(), v_n.copy(), p_n.copy()
        if converged:
            ids, vals = fem.gather(step.v_j)
            v[ids] = vals
            ids, vals = fem.gather(step.p_j)
            p[ids] = vals
            moving = ids[~static[ids]]
            x[moving] = x_n[moving] + dt * v[moving]
        step.destroy()
        timings = dict(step.timings, total=time.perf_counter() - start)
        return x, v, p, StepResult(converged, it, dv_rel, dp_rel, step.ksp_iterations,
                                   failure, history, timings, remesh_pressure)


class _Step:
    """The functions, forms, matrices and solver of one fractional-step solve.

    Made for one mesh and time step by :meth:`FractionalStep.solve`, which calls the
    methods below once per iteration, in the order of Section 3.4.
    """

    def __init__(self, solver: FractionalStep, fem: FemMesh, x_n, v_n, p_n, fixed, free_surface,
                 dt: float, projection: str, slip_normals=None, material=None,
                 tau_inertia: float | None = None, prescribed_pressure=None,
                 surface_force=None, flat_measure=None):
        s, F = solver.settings, solver.forms
        c = s.tau_inertia_factor() if tau_inertia is None else tau_inertia
        self.settings, self.dt, self.comm = s, dt, solver.comm
        self.timings = {"assembly": 0.0, "solve": 0.0}
        tic = time.perf_counter()
        mesh, V, W = fem.mesh, fem.V, fem.W
        self.bs = bs = mesh.geometry.dim
        P = compat.blocked_functionspace(V, (2 * bs,))
        if not np.array_equal(compat.dofmap_list(P), compat.dofmap_list(V)):
            raise RuntimeError("the pair space numbers its nodes unlike the pressure space")
        consts = {F.inertia: dolfinx.fem.Constant(mesh, float(c) / float(dt)),
                  F.g: dolfinx.fem.Constant(mesh, np.asarray(s.gravity, dtype=float))}
        fn = dolfinx.fem.Function
        Q = compat.cellwise_functionspace(mesh)
        self.rho, self.mu, self.orient, self.thick = fn(Q), fn(Q), fn(Q), fn(Q)
        self.orient.x.array[:] = 1.0
        rho_present = _cell_properties(fem, s, x_n, material, self.rho, self.mu)
        self.rho_max = float(rho_present.max())
        # Decided from the whole mesh, so alike on every rank (the assembly is collective).
        self.layered = bool(rho_present.min() < self.rho_max)
        self.v_j, self.v_star, self.v_old = fn(W), fn(W), fn(W)
        self.p_j, self.dp, self.rhs, self.p_c = fn(V), fn(V), fn(V), fn(V)
        self.pair, self.pair_mass, self.weights, self.momentum = fn(P), fn(P), fn(P), fn(P)
        fem.to_function(v_n, self.v_j)
        fem.to_function(v_n, self.v_old)
        fem.to_function(p_n, self.p_j)
        self.pi_j = np.zeros_like(self.v_j.x.array)
        # K v^j - f - G p^j and Q^T p^j where the nodes are, from assemble; Q^T p^j
        # follows p^j through the iteration (Q^T p^{j+1} = Q^T p^j + Q^T dp).
        self.force = self.q_p = self.q_dp = None
        self.mass = self.mhat = None
        self.excess = self.weight_pi = self.weight_q = None
        coeffs = {F.v_j: self.v_j, F.rho: self.rho, F.mu: self.mu, F.p_c: self.p_c,
                  F.pair_c: self.pair, F.orient: self.orient, F.thick: self.thick}
        bound = [("momentum", [P]), ("masses", [P]), ("gradients", [P, V]),
                 ("stabilised_laplacian", [V, V]), ("plain_laplacian", [V, V]),
                 ("gradients_of", [P]), ("continuity_of", [V])]
        if self.layered:
            self.excess, self.weight_pi, self.weight_q = fn(Q), fn(P), fn(V)
            self.excess.x.array[:] = self.rho.x.array - self.rho_max
            coeffs[F.excess] = self.excess
            bound += [("projected_weight", [P]), ("stabilised_weight", [V])]
        self.forms = {name: getattr(F, name).bind(mesh, spaces, coeffs, consts)
                      for name, spaces in bound}
        create = lambda name: dolfinx.fem.petsc.create_matrix(self.forms[name])
        self.B = create("gradients")            # [G; Q^T]
        # The Schur operator takes L's element matrices straight into the product
        # [G; Q^T]^T W [G; Q^T], whose pattern holds L's (1.2 ms less a build at 3k
        # particles than a matrix of its own added to it); the Laplacian operator
        # still adds L as a matrix.
        laplacian = s.pressure_operator == "laplacian"
        self.L = create("stabilised_laplacian") if laplacian else None
        self.lap = create("plain_laplacian") if laplacian else None
        self.implicit = projection == "implicit"
        self.B_scaled = self.A = self.PB = None
        self.slip = (_SlipWalls(fem, P, slip_normals, fixed) if slip_normals is not None
                     else None)
        self.timings["assembly"] += time.perf_counter() - tic

        self.fixed_rows = np.repeat(fixed[fem.dof_particle], bs)
        self.v_fixed = self.v_old.x.array.copy()
        self.owned_rows = fem.num_owned * bs
        self.p_zero = (free_surface[fem.dof_particle] if s.free_surface_pressure
                       else np.zeros(len(fem.dof_particle), bool))
        # The values held where p is prescribed: 0 on the free surface, and what the
        # caller gives (dry wall nodes). dp is 0 there, so p^j keeps them throughout.
        self.p_held = (np.zeros(int(self.p_zero.sum())) if prescribed_pressure is None
                       else np.asarray(prescribed_pressure, dtype=float)[fem.dof_particle][self.p_zero])
        self.p_j.x.array[self.p_zero] = self.p_held
        self.surface_force = (None if surface_force is None or not np.any(surface_force)
                              else np.asarray(surface_force, dtype=float)[fem.dof_particle].ravel())
        self.num_owned = fem.num_owned
        self.owned_p = np.flatnonzero(self.p_zero[: fem.num_owned])
        start = V.dofmap.index_map.local_range[0]
        self.zero_rows = (self.owned_p + start).astype(PETSc.IntType)
        self.any_zero_rows = self.comm.allreduce(self.zero_rows.size) > 0
        self.node_of_dof = _node_of_dof(fem)
        self.orientation = _orientation(mesh)
        self.cell_dofs = compat.cellwise_dofs(Q)
        self.flat = (np.zeros(len(self.orientation), bool) if flat_measure is None
                     else _flat_cells(fem, self.orientation, *flat_measure))
        self.thick.x.array[self.cell_dofs] = np.where(self.flat, 0.0, 1.0)
        # Changes are measured against the field or, when it is near zero (water at
        # rest), against what gravity makes in one step: |g| dt and rho |g| h.
        g_norm = float(np.linalg.norm(s.gravity)) or 1.0
        self.v_scale = g_norm * dt
        # With several fluids, the densest one in the mesh: the pressure a cell of it
        # makes is the largest change one step of gravity brings anywhere.
        self.p_scale = self.rho_max * g_norm * _mean_cell_size(self.comm, self.orientation, bs)
        # A KSP per step: the operator's sizes change with every mesh, and GAMG keeps
        # its coarse solvers' sizes across KSPReset.
        self.ksp = solver._pressure_ksp()
        self.ksp_iterations = 0

    def turn(self, mesh) -> None:
        """Set ``orient`` from the flat cells' orientation now against the step's start."""
        if self.flat.any():
            turned = self.flat & (_orientation(mesh) * self.orientation < 0)
            self.orient.x.array[self.cell_dofs] = np.where(turned, -1.0, 1.0)

    def _halves(self, function) -> np.ndarray:
        """The pair-space array as ``(nodes, 2, d)``: [:, 0] velocity, [:, 1] projection rows."""
        return function.x.array.reshape(-1, 2, self.bs)

    def _assemble_vector(self, f, name: str) -> None:
        """The vector of form ``name`` into Function ``f``, ghosts included."""
        vec = compat.petsc_vec(f)
        _zero(vec)
        dolfinx.fem.petsc.assemble_vector(vec, self.forms[name])
        _finish(vec)

    def _gradients(self, p) -> tuple[np.ndarray, np.ndarray]:
        """``(G p, Q^T p)`` where the nodes are, ghosts included, for a Function ``p``."""
        self.p_c.x.array[:] = p.x.array
        self._assemble_vector(self.pair, "gradients_of")
        halves = self._halves(self.pair)
        return halves[:, 0].ravel(), halves[:, 1].ravel()

    def assemble(self, first: bool, residual: bool = True, matrices: bool = True) -> np.ndarray:
        """M_d, M^, K v - f - G p^j (unless not ``residual``) and Q^T p^j where the nodes
        are, and if ``matrices`` [G; Q^T] (with the Laplacian operator L and the plain
        Laplacian too): only the pressure operator needs matrices, the iterations'
        products are assembled as vectors. Returns M_d^-1."""
        tic = time.perf_counter()
        vectors = [(self.pair_mass, "masses")]
        if self.layered:
            vectors += [(self.weight_pi, "projected_weight"), (self.weight_q, "stabilised_weight")]
        for f, name in vectors:
            self._assemble_vector(f, name)
        for M, name in ((self.B, "gradients"), (self.L, "stabilised_laplacian"),
                        (self.lap, "plain_laplacian")):
            if M is not None and matrices:
                M.zeroEntries()
                dolfinx.fem.petsc.assemble_matrix(M, self.forms[name])
                M.assemble()
        halves = self._halves(self.pair_mass)
        self.mass, self.mhat = halves[:, 0].ravel(), halves[:, 1].ravel()
        if residual:
            self.p_c.x.array[:] = self.p_j.x.array
            self._assemble_vector(self.momentum, "momentum")
            halves = self._halves(self.momentum)
            self.force, self.q_p = halves[:, 0].ravel(), halves[:, 1].ravel()
            if self.surface_force is not None:
                self.force = self.force + self.surface_force
            if self.slip is not None:
                self.force = self.force + self.slip.wall_reaction(self.p_j)
        else:
            self.force, (_, self.q_p) = None, self._gradients(self.p_j)
        if first:   # pi^1 is the projection of p^n on this mesh (Step 4 at j = 0)
            self.project()
        self.timings["assembly"] += time.perf_counter() - tic
        return 1.0 / self.mass

    def predict_velocity(self, minv: np.ndarray) -> None:
        """Step 1: v* = v^n - dt M_d^-1 (K v^j - G p^j - f)."""
        self.v_star.x.array[:] = self.v_old.x.array - self.dt * minv * self.force
        # Fixed dofs carry their prescribed value into G^T v*: that is what removing
        # their rows from M_d^-1 in S assumes. Left free, G^T v* and dt S p^j disagree
        # at the walls and the iterations blow up.
        self.v_star.x.array[self.fixed_rows] = self.v_fixed[self.fixed_rows]
        if self.slip is not None:
            self.slip.prescribe_normal(self.v_star.x.array, self.v_fixed)

    def pressure_increment(self, minv: np.ndarray, rebuild: bool, later: bool) -> np.ndarray:
        """Step 2: (L + dt S) dp = -(G^T v* + Q pi^j + L p^j), dp = 0 where p = 0; the
        operator is assembled afresh if ``rebuild`` (the matrices must then be too).
        ``later``: not the step's first increment (the first's preconditioner serves it)."""
        tic = time.perf_counter()
        b = self._continuity(self.v_star)
        self._prepare_operator(minv, keep=not rebuild, reuse_pc=later)
        self.timings["assembly"] += time.perf_counter() - tic
        if later and self.settings.inexact_increments:
            # A later increment is a correction that the stop compares with
            # pressure_stop: solved to that relative residual, its own error is
            # pressure_stop times smaller still. To the first solve's rtol, two orders
            # below, those solves took a fifth more CG iterations. (An absolute
            # tolerance from the first solve instead let an increment take no
            # iteration, dp = 0, which the stop took for convergence.)
            rtol = self.ksp.getTolerances()[0]
            self.ksp.setTolerances(rtol=max(rtol, self.settings.pressure_stop()))
        return self._solve(b)

    def remesh_projection(self) -> float:
        """Correct v^n by dt M_d^-1 G psi, (L + dt S) psi = -(G^T v^n + Q pi + L p^n), all
        on this mesh at x^n, before the nodes move: v^n then meets the continuity
        equation of this mesh, and Step 2 solves only for the step's own forces.

        The last step ended with these terms in balance on the old cells at the same
        positions, so the residual is what the new cells changed. At x^n, not at the
        predicted positions: there G^T v^n also holds how the cells deform with v^n,
        the physics of the step, which the projection would then take out of p (the
        dam break's largest pressure to t = 0.3 s fell from 0.83 to 0.50 rho g 2a that
        way). Returns the largest |psi|: the pressure that, held over the step, gives
        the impulse of the correction (an impact the new cells make shows there).
        """
        minv = self.assemble(first=True, residual=False)   # K v - f is not in it
        tic = time.perf_counter()
        b = self._continuity(self.v_old)
        self._prepare_operator(minv, keep=False, reuse_pc=False)
        self.timings["assembly"] += time.perf_counter() - tic
        psi = self._solve(b)
        # Step 3's correction, from v^n instead of v* (Step 1 sets v* afresh).
        self.v_star.x.array[:] = self.v_old.x.array
        corrected = self.correct_velocity(minv)
        for f in (self.v_old, self.v_j):
            f.x.array[:] = corrected
        local = float(np.abs(psi[: self.num_owned]).max(initial=0.0))
        return self.comm.allreduce(local, op=MPI.MAX)

    def _continuity(self, v):
        """The PETSc vector -(G^T v + Q pi^j + L p^j) (the right-hand side of Eq. 30a)."""
        vec = compat.petsc_vec
        halves = self._halves(self.pair)
        halves[:, 0] = v.x.array.reshape(-1, self.bs)
        halves[:, 1] = self.pi_j.reshape(-1, self.bs)
        self.p_c.x.array[:] = self.p_j.x.array
        self._assemble_vector(self.rhs, "continuity_of")   # G^T v + Q pi^j + L p^j
        b = vec(self.rhs)
        if self.layered:   # L carries grad p - rho g: its rho g part (see project)
            b.axpy(-1.0, vec(self.weight_q))
        b.scale(-1.0)
        return b

    def _prepare_operator(self, minv: np.ndarray, keep: bool, reuse_pc: bool) -> None:
        """Give the KSP L + dt S assembled where the nodes are, unless ``keep``."""
        if keep:
            return
        dt, ksp = self.dt, self.ksp
        A = self._operator(np.where(self.fixed_rows, 0.0, minv))
        if self.any_zero_rows:   # collective: every rank calls it
            # Dirichlet rows get a diagonal of the matrix's own size, or AMG suffers.
            # Its value does not change dp (row and column are zeroed, b is 0
            # there): one density, the densest fluid's, sets the size well enough.
            A.zeroRowsColumns(self.zero_rows, diag=dt / self.rho_max)
        ksp.setOperators(A)
        # The operator changes little within a step: keep the first preconditioner.
        ksp.getPC().setReusePreconditioner(reuse_pc and self.settings.reuse_preconditioner)

    def _solve(self, b) -> np.ndarray:
        """dp from (L + dt S) dp = b, with dp = 0 where p = 0; ghosts updated."""
        ksp, dp = self.ksp, compat.petsc_vec(self.dp)
        b.array[self.owned_p] = 0.0
        tic = time.perf_counter()
        _zero(dp)
        ksp.solve(b, dp)
        if ksp.getConvergedReason() < 0 and ksp.getType() == "cg":
            # CG breaks down when rounding makes the semi-definite operator slightly
            # indefinite; GMRES does not mind.
            ksp.setType("gmres")
            _zero(dp)
            ksp.solve(b, dp)
        self.ksp_iterations += ksp.getIterationNumber()
        self.timings["solve"] += time.perf_counter() - tic
        if ksp.getConvergedReason() < 0:
            raise _Diverged(f"pressure KSP failed (reason {ksp.getConvergedReason()})")
        _forward(dp)
        return self.dp.x.array.copy()

    def _operator(self, minv_free: np.ndarray):
        """L + dt S, with S = G^T M_d^-1 G (minus Q M^-1 Q^T) or the Laplacian."""
        dt = self.dt
        if self.settings.pressure_operator == "schur":
            # L + [G; Q^T]^T diag(dt M_d^-1, -M^^-1) [G; Q^T]: dt S - Q M^^-1 Q^T in one
            # product (the projection rows weigh nothing when pi is lagged).
            halves = self._halves(self.weights)
            halves[:, 0] = dt * minv_free.reshape(-1, self.bs)
            halves[:, 1] = (-1.0 / self.mhat if self.implicit else 0.0 * self.mhat).reshape(-1, self.bs)
            if self.slip is None:
                self.B_scaled, self.A = _weighted_gram(self.B, self.weights, self.B_scaled, self.A)
            else:
                # At a slip node M_d^-1 is (I - n n^T) / m: project its velocity rows.
                self.B_scaled, self.PB, self.A = self.slip.weighted_gram(
                    self.B, self.weights, self.B_scaled, self.PB, self.A)
            self._add_stabilised_laplacian(self.A)
            return self.A
        same = PETSc.Mat.Structure.SAME_NONZERO_PATTERN
        if self.A is None:
            self.A = self.L.duplicate(copy=True)
        else:
            self.L.copy(self.A, structure=same)
        self.A.axpy(dt, self.lap, structure=same)
        return self.A

    def _add_stabilised_laplacian(self, A) -> None:
        """A += L, L's cell matrices added into A through the local numbering of the
        pressure dofs, which the columns of [G; Q^T] carry."""
        columns = self.B.getLGMap()[1]
        A.setLGMap(columns, columns)
        # An entry of L outside A's pattern would be a wrong operator: raise, never allocate.
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        dolfinx.fem.petsc.assemble_matrix(A, self.forms["stabilised_laplacian"])   # adds to A
        A.assemble()

    def correct_velocity(self, minv: np.ndarray) -> np.ndarray:
        """Step 3: v^{j+1} = v* + dt M_d^-1 G dp, prescribed velocities on fixed dofs."""
        grad_dp, self.q_dp = self._gradients(self.dp)
        if self.slip is not None:
            self.slip.tangential(grad_dp)
        v_new = self.v_star.x.array + self.dt * minv * grad_dp
        v_new[self.fixed_rows] = self.v_fixed[self.fixed_rows]
        return v_new

    def update_pressure(self, p_new: np.ndarray) -> None:
        """p^{j+1} = ``p_new`` = p^j + dp (dp is 0 where p is held at 0), with
        Q^T p^{j+1} = Q^T p^j + Q^T dp: no assembly, the nodes have not moved."""
        self.p_j.x.array[:] = p_new
        self.q_p = self.q_p + self.q_dp

    def project(self) -> None:
        """Step 4: pi^{j+1} = -M^_d^-1 Q^T p^{j+1}, or with fluids of different rho in
        the mesh, the projection of grad p - rho g.

        At hydrostatic rest grad p - rho g is zero in every cell, but grad p jumps
        between layers of different rho, and its nodal projection smooths the jump:
        ``L p + Q pi`` is then not zero at the interface and drives a current. Both pi
        and L act on grad p - rho g instead, which vanishes there: it is the momentum
        residual without inertia and viscosity, which the stabilisation stands for.
        For one rho the two are the same (the lumped projection gives a constant rho g
        back), so the forms of one fluid are left as they were; rho g enters as
        ``(rho - rho_max) g`` (the same for the same reason), nearer zero.
        """
        self.pi_j = -self.q_p / self.mhat
        if self.layered:
            self.pi_j += self._halves(self.weight_pi)[:, 1].ravel() / self.mhat

    def destroy(self) -> None:
        """Free every PETSc object: with a new mesh each step, leaks add up."""
        for obj in (self.B, self.L, self.lap, self.B_scaled, self.PB, self.A, self.ksp,
                    None if self.slip is None else self.slip.projector,
                    None if self.slip is None else compat.petsc_vec(self.slip.reaction)):
            if obj is not None:
                obj.destroy()
        # On 0.5 the PETSc vector of a Function outlives it unless destroyed: about
        # 1 MB a step at 20k particles otherwise.
        for f in (self.v_j, self.v_star, self.v_old, self.p_j, self.dp, self.rhs, self.p_c,
                  self.pair, self.pair_mass, self.weights, self.momentum, self.rho, self.mu,
                  self.excess, self.weight_pi, self.weight_q):
            if f is not None:
                compat.petsc_vec(f).destroy()


class _SlipWalls:
    """Slip nodes: only the normal velocity is prescribed, the tangential one is free.

    Removing the normal row from M_d^-1 (the slip analogue of removing a fixed node's
    rows) makes that node's block ``(I - n n^T) / m``. Since the projector is symmetric
    and idempotent, ``G^T (I - n n^T) M^-1 G = G^T P W B`` with P applied to the
    velocity rows of the scaled [G; Q^T] only, so S stays one product.

    A frictionless wall pushes on the water along the normals of its facets, with the
    water's pressure there. The strong condition keeps only the part of that push
    along the node's normal; where the wall bends at a slip node (its normal the
    average of its facets'), the facets' pushes also have a part along the wall, which
    at rest balances the weight of the water above the bend. Without it, water at
    rest in a slip bowl moved (1e-2 sqrt(g H) after 40 steps): see
    :meth:`wall_reaction`.
    """

    __slots__ = ("nodes", "normals", "projector", "facet_nodes", "facet_dofs",
                 "opposite", "reaction", "is_slip")

    def __init__(self, fem: FemMesh, P, slip_normals: np.ndarray, fixed: np.ndarray):
        bs = fem.mesh.geometry.dim
        normals = np.asarray(slip_normals, dtype=float)[fem.dof_particle]
        self.nodes = np.flatnonzero(normals.any(axis=1))      # local dofs, ghosts too
        self.normals = normals[self.nodes]
        self.projector = self._projector(fem, P, bs)
        self.is_slip = np.zeros(len(fem.dof_particle), dtype=bool)
        self.is_slip[self.nodes] = True
        walls = np.asarray(fixed, dtype=bool) | np.asarray(slip_normals).any(axis=1)
        self._wall_facets(fem, walls)
        self.reaction = dolfinx.fem.Function(fem.W)

    def _wall_facets(self, fem: FemMesh, walls: np.ndarray) -> None:
        """The facets of this rank's cells made only of wall nodes, one at least slip:
        their geometry nodes and dofs (the same local layout for P1) and the node of
        their cell that is not on them (which side the water is on)."""
        mesh = fem.mesh
        tdim = mesh.topology.dim
        owned = mesh.topology.index_map(tdim).size_local     # no ghost cells, but be sure
        nodes = compat.geometry_dofmap(mesh)[:owned]
        dofs = compat.dofmap_list(fem.V)[:owned]
        on_wall = walls[fem.node_particle][nodes]
        slipping = self.is_slip[dofs]
        facet_nodes, facet_dofs, opposite = [], [], []
        for k in range(tdim + 1):
            rest = [j for j in range(tdim + 1) if j != k]
            keep = on_wall[:, rest].all(axis=1) & slipping[:, rest].any(axis=1)
            facet_nodes.append(nodes[keep][:, rest])
            facet_dofs.append(dofs[keep][:, rest])
            opposite.append(nodes[keep, k])
        self.facet_nodes = np.concatenate(facet_nodes)
        self.facet_dofs = np.concatenate(facet_dofs)
        self.opposite = np.concatenate(opposite)

    def wall_reaction(self, p) -> np.ndarray:
        """``sum_F int_F p N_i n_F`` over the wall facets F of the slip nodes' cells, in
        the slip nodes' velocity rows (zero elsewhere), n_F the facet's unit normal out
        of the water: added to the residual K v - f - G p, whose negative drives v.

        ``-int p div w`` leaves at a wall node the water's push on the wall,
        ``int_Gamma p N_i n`` outwards, for the wall's reaction to balance; the strong
        condition balances only its part along the node's normal. A frictionless wall
        pushes back along each of its facets' normals with the water's pressure there,
        ``-int_F p N_i n_F``: this is that reaction (as a residual, its negative), of
        which the condition then overwrites the normal part. On straight walls it is
        along the node's normal and changes nothing; at a bend its part along the wall
        holds up the water above it. A facet inside the mesh gets opposite normals from
        its two cells and cancels; a facet in a cell of another rank is summed in by
        the ghost update.
        """
        values = compat.petsc_vec(self.reaction)
        _zero(values)
        array = self.reaction.x.array
        bs = self.normals.shape[1]
        if len(self.facet_nodes):
            x = self.reaction.function_space.mesh.geometry.x[:, :bs]
            push = pressure_on_facets(x, self.facet_nodes, self.opposite,
                                      p.x.array[self.facet_dofs])
            force = np.zeros((len(array) // bs, bs))
            np.add.at(force, self.facet_dofs.ravel(), push.reshape(-1, bs))
            array[:] = force.ravel()
        _finish(values)
        force = array.reshape(-1, bs)
        force[~self.is_slip] = 0.0
        return array.copy()

    def _projector(self, fem: FemMesh, P, bs: int):
        """I on the pair space, with I - n n^T on the velocity rows of owned slip nodes."""
        index_map = P.dofmap.index_map
        width = 2 * bs
        owned = fem.num_owned
        start = index_map.local_range[0] * width
        rows = owned * width
        per_row = np.ones(rows, dtype=np.int64)
        mine = self.nodes < owned
        nodes, normals = self.nodes[mine], self.normals[mine]
        slip_rows = (nodes[:, None] * width + np.arange(bs)).ravel()
        per_row[slip_rows] = bs
        indptr = np.concatenate([[0], np.cumsum(per_row)])
        indices = np.empty(indptr[-1], dtype=np.int64)
        values = np.ones(indptr[-1])
        plain = np.flatnonzero(per_row == 1)
        indices[indptr[plain]] = start + plain
        first = indptr[slip_rows]
        node_of_row = np.repeat(nodes, bs)
        block = np.eye(bs)[None] - normals[:, :, None] * normals[:, None, :]   # (k, bs, bs)
        for c in range(bs):
            indices[first + c] = start + node_of_row * width + c
            values[first + c] = block[:, :, c].ravel()
        size = index_map.size_global * width
        return PETSc.Mat().createAIJ(((rows, size), (rows, size)),
                                     csr=(indptr.astype(PETSc.IntType), indices.astype(PETSc.IntType),
                                          values), comm=fem.mesh.comm)

    def weighted_gram(self, B, weights, scaled=None, projected=None, result=None):
        """``B^T P diag(weights) B``, reusing the matrices given."""
        scaled = _row_scaled(B, weights, scaled)
        projected = self.projector.matMult(scaled, result=projected)
        return scaled, projected, B.transposeMatMult(projected, result=result)

    def tangential(self, values: np.ndarray) -> None:
        """Remove the normal component at the slip nodes of a velocity-like array."""
        bs = self.normals.shape[1]
        v = values.reshape(-1, bs)
        v[self.nodes] -= self.normals * np.einsum("ij,ij->i", v[self.nodes], self.normals)[:, None]

    def prescribe_normal(self, values: np.ndarray, prescribed: np.ndarray) -> None:
        """Normal component from ``prescribed``, tangential kept, at the slip nodes."""
        bs = self.normals.shape[1]
        self.tangential(values)
        target = prescribed.reshape(-1, bs)[self.nodes]
        values.reshape(-1, bs)[self.nodes] += (
            self.normals * np.einsum("ij,ij->i", target, self.normals)[:, None])


class _ScopedOptions:
    """Options put into PETSc's database for a ``with`` block and taken out after it.

    PETSc's database is one per process. Left there, a first solver's options would
    stay for every later one with the same prefix: a second simulation in the same
    script would run with the first one's KSP. A name already in the database (the
    command line, ``PETSC_OPTIONS``, or an enclosing block) is left as it is: it wins.
    """

    __slots__ = ("prefix", "options", "names")

    def __init__(self, prefix: str, options: dict):
        self.prefix, self.options, self.names = prefix, options, []

    def __enter__(self):
        database = PETSc.Options()
        for key, value in self.options.items():
            name = f"{self.prefix}{key}"
            if not database.hasName(name):
                database.setValue(name, value)
                self.names.append(name)
        return self

    def __exit__(self, *exc) -> None:
        database = PETSc.Options()
        for name in self.names:
            database.delValue(name)
        self.names = []


class _Diverged(RuntimeError):
    pass


def _weighted_gram(B, weights, scaled=None, result=None):
    """``B^T diag(weights) B`` in PETSc, reusing ``scaled`` and ``result`` when given.

    Returns ``(scaled, result)``; ``weights`` is a Function of B's row space.
    """
    scaled = _row_scaled(B, weights, scaled)
    return scaled, B.transposeMatMult(scaled, result=result)


def _row_scaled(B, weights, scaled=None):
    """``diag(weights) B``, into ``scaled`` (same pattern as B) when given."""
    if scaled is None:
        scaled = B.duplicate(copy=True)
    else:
        B.copy(scaled, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
    scaled.diagonalScale(L=compat.petsc_vec(weights))
    return scaled


def _contracting(history) -> bool:
    """Whether the last iteration at least halved the change of v and of p."""
    if len(history) < 2:
        return True
    (dv0, dp0), (dv1, dp1) = history[-2:]
    return dv1 < 0.5 * dv0 and dp1 < 0.5 * dp0


def _mesh_materials(fem: FemMesh, settings: FluidSettings, material) -> np.ndarray:
    """The materials of the mesh's fluid particles, sorted; ``[0]`` when ``material`` is
    None or the mesh has none. The same on every rank: the cloud is replicated."""
    if material is None:
        return np.zeros(1, dtype=np.int64)
    held = np.asarray(material)[fem.particles]
    # Negative: a particle that carries none (what check_materials takes for not fluid).
    settings.check_materials(np.where(held >= 0, Kind.FLUID, Kind.WALL), held)
    present = np.unique(held[held >= 0])
    return present if present.size else np.zeros(1, dtype=np.int64)


def _wall_materials(fem: FemMesh, x: np.ndarray, material: np.ndarray) -> np.ndarray:
    """``material`` with every mesh particle that carries none (walls, bodies) given the
    material of the nearest fluid particle of the mesh.

    A fluid particle stands for the fluid half-way to its neighbours, so the fluid that
    touches a wall particle is that of the nearest fluid particle. Without it, a cell
    of the band between two layers that has wall nodes would count only its fluid
    nodes, of one layer, and take that layer's rho where its neighbours in the band
    take the mean of both. Ties go the same way on every rank (the same tree).
    """
    material = np.asarray(material).copy()
    nodes = fem.particles
    fluid = material[nodes] >= 0
    if fluid.all() or not fluid.any():
        return material
    _, nearest = scipy.spatial.cKDTree(x[nodes[fluid]]).query(x[nodes[~fluid]])
    material[nodes[~fluid]] = material[nodes[fluid]][nearest]
    return material


def _cell_properties(fem: FemMesh, settings: FluidSettings, x, material, rho, mu) -> np.ndarray:
    """Set the DG0 Functions ``rho`` and ``mu`` of every local cell, owned and ghost:
    the mean over the materials its nodes hold, each material counted once, a wall
    node holding that of the nearest fluid particle (:func:`_wall_materials`).

    Each particle stands for the fluid half-way to its neighbours, so an interface
    runs half-way along every edge that joins two materials, and a cell that holds
    two is crossed by it: ``(rho_a + rho_b) / 2``, whatever the split of its nodes.
    That is the mean along each of its edges that cross the interface, the ones along
    which a layered fluid's pressure changes: the P1 interpolant of the hydrostatic
    pressure of two layers (kinked half-way between their rows) then has in every
    cell of the band between them the gradient that balances that cell's weight. The
    mean of the nodes (2:1 and 1:2 of the two materials in neighbouring cells of the
    band) has no P1 pressure that balances it, and a current ran along the interface.
    A cell of one material gets that material's values exactly.

    Args:
        fem: the mesh.
        settings: the fluids.
        x: the positions of all particles (for the walls' nearest fluid particles).
        material: per-particle material, negative where a particle carries none; None
            for material 0 everywhere.
        rho, mu: DG0 Functions on ``fem.mesh``, set here.

    Returns:
        The rho of every material in the mesh, in the order of the materials (the same
        on every rank: the cloud is replicated).
    """
    rho_k, mu_k = settings.properties()
    present = _mesh_materials(fem, settings, material)
    cells = fem.cell_particles()
    if present.size == 1:
        # One material: every cell has it, wall nodes or not.
        held = np.zeros((len(cells), rho_k.size), dtype=bool)
        held[:, present[0]] = True
    else:
        nodes = _wall_materials(fem, x, material)[cells]
        held = (nodes[:, :, None] == np.arange(rho_k.size)).any(axis=1)
    share = held / held.sum(axis=1, keepdims=True)
    dofs = compat.cellwise_dofs(rho.function_space)
    rho.x.array[dofs] = share @ rho_k
    mu.x.array[dofs] = share @ mu_k
    return rho_k[present]


def _flat_cells(fem: FemMesh, orientation: np.ndarray, fraction: float, h: np.ndarray) -> np.ndarray:
    """The local cells the mesher calls flat (:func:`~pfem_dolfinx.mesher.is_flat`),
    from their signed measures and their particles' h."""
    return is_flat(orientation, h[fem.cell_particles()].mean(axis=1), fraction, fem.mesh.geometry.dim)


def _node_of_dof(fem: FemMesh) -> np.ndarray:
    """For each geometry node, the P1 dof at it (same cell-wise layout)."""
    dofs = compat.dofmap_list(fem.V).ravel()
    nodes = compat.geometry_dofmap(fem.mesh).ravel()
    out = np.empty(len(fem.node_particle), dtype=np.int64)
    out[nodes] = dofs
    return out


def _relative_change(comm, change: np.ndarray, value: np.ndarray, owned: int,
                     floor: float) -> float:
    """RMS of ``change`` over the RMS of ``value`` (at least ``floor``), owned entries only."""
    sums = np.array([np.dot(change[:owned], change[:owned]),
                     np.dot(value[:owned], value[:owned]), float(owned)])
    sums = comm.allreduce(sums, op=MPI.SUM)
    count = max(sums[2], 1.0)
    return float(np.sqrt(sums[0] / count) / max(np.sqrt(sums[1] / count), floor))


def _mean_cell_size(comm, orientation: np.ndarray, gdim: int) -> float:
    sums = comm.allreduce(np.array([np.abs(orientation).sum(),
                                    float(orientation.size)]), op=MPI.SUM)
    return float((sums[0] / max(sums[1], 1.0)) ** (1.0 / gdim))


def _orientation(mesh) -> np.ndarray:
    """Signed measure of every local cell (its sign is its orientation)."""
    return signed_measure(mesh.geometry.x[:, :mesh.geometry.dim], compat.geometry_dofmap(mesh))


def _has_inverted_cells(mesh, before: np.ndarray, flat=None) -> bool:
    """True when a cell turned inside out or collapsed while the nodes moved (flat
    cells, which close cracks and hold no volume, may turn over)."""
    after = _orientation(mesh)
    turned = after * before <= 0
    if flat is not None:
        turned &= ~flat
    bad = bool(np.any(turned))
    return mesh.comm.allreduce(bad, op=MPI.LOR)
