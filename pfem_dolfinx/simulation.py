"""The PFEM time loop: remesh, solve, move the particles, repeat (Section 2.1).

One step of :class:`Simulation`:

1. alpha shape of the cloud (rank 0); volume recovery (rank 0, the positions
   broadcast): the fluid free-surface particles move along their normals so that the
   mesh measure is the initial volume minus the flying particles', at most
   ``recovery_offset(gdim) * h`` per step (the alpha shape makes volume from nothing
   where water advances over a dry wall; see :mod:`pfem_dolfinx.volume`); then the
   dolfinx mesh of the fluid cells (all ranks);
2. time step from Eq. (33), ``dt = courant * min_i h_i^min / |v_i|``, capped by
   ``dt_max`` and by ``inversion_margin`` times the time at which a cell would turn
   inside out with its fluid nodes at their present velocities (the nearest
   distances are found on rank 1 when there is one, while rank 0 works on its alpha
   shape; an error on either is raised on every rank);
3. the fractional step of Section 3.4, with p = 0 on the free surface and the
   hydrostatic pressure on wall nodes wetted only by it (:mod:`pfem_dolfinx.waterline`);
   a step that does not converge is retried, first
   with the larger c in tau of ``FluidSettings.retry_tau_inertia``, then with the
   paper's lagged projection, then with half the time step, and logged (one whose
   cells turned inside out goes straight to half the time step); after a cut
   the time step grows back by ``TimeSettings.growth`` a step;
4. isolated ("flying") particles move ballistically under gravity; they rejoin the
   fluid when the alpha shape takes them back. Their mass is counted while they fly,
   so the total fluid volume (mesh plus flying particles) is what is conserved;
5. diagnostics (CSV), ParaView files and PNG snapshots;
6. keep the cloud healthy, from this step's mesh: merge fluid particles closer than
   ``remove_distance * h``, remove fluid particles closer than ``wall_distance * h``
   to a wall, insert particles in fluid cells grown too large (state interpolated),
   all in :class:`~pfem_dolfinx.RemeshSettings` (:mod:`pfem_dolfinx.cloud_health`).

The cloud and the time are the whole state: a run restarted from a checkpoint continues
exactly as the uninterrupted run on the same number of ranks.
"""

from __future__ import annotations

import csv
import hashlib
import io as _io
import json
import math
import numbers
import operator
import os
import pickle
import signal
import time
import warnings
import zipfile
import zlib
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
from mpi4py import MPI

from . import checks, cli, cloud_health, io, waterline
from .interrupt import StopAtStepEnd, launcher_pid, raise_for
from .fem_mesh import create_fem_mesh
from .fluid import INVERTED, FluidSettings, FractionalStep, StepResult
from .mesher import RemeshSettings, alpha_shape, is_flat
from .particles import Kind, ParticleCloud
from .volume import facet_normals, recover_volume, signed_measure, time_to_inversion
from .walls import (behind_wall, beside_every_wall, on_the_wall, slip_normals, surface_depth,
                    normal_part, surface_particles, upstream_velocity)

__all__ = ["TimeSettings", "Simulation", "StepInfo", "SparseFluidWarning", "DenseFluidWarning",
           "CoarseWallWarning", "TurnedWallWarning"]


class SparseFluidWarning(UserWarning):
    """The starting fluid is much sparser than its h: it starts as spray."""


class DenseFluidWarning(UserWarning):
    """The starting fluid is much denser than its h (a cloud at h / 2 labelled h)."""


# A fluid whose median nearest distance is below this many h is said: gmsh's
# tetrahedral nodes give 0.84, a lattice jittered by 0.3 h 0.75, while second-order gmsh
# nodes at h / 2 (0.5) moved water at rest at 0.11 sqrt(g H) (a helper's audit).
DENSE_FLUID_RATIO = 0.6


class CoarseWallWarning(UserWarning):
    """The walls' particles are much farther apart than the fluid's h."""


class TurnedWallWarning(UserWarning):
    """A wall body's normals point away from all of the fluid (walked the wrong way?)."""


@dataclass(frozen=True)
class TimeSettings:
    """Time stepping (checked when made: a number may be numpy's, a bool is none).

    Attributes:
        dt_max: largest time step [s].
        courant: factor on the time step of Eq. (33), in (0, 1].
        dt_min: a step that needs a smaller dt than this fails the run.
        retries: how many times a failed step is retried: a step whose cells turned
            inside out with half the dt; one that did not converge first with the
            lagged projection, then with half the dt.
        growth: after a step that needed a smaller dt, the next step takes at most that
            dt, and the bound grows by ``growth`` a step back to ``dt_max`` (Eq. 33
            still applies): a flow that needed half the dt once mostly needs it again,
            and every failed attempt costs a whole solve.
        inversion_margin: dt is at most this fraction of the time at which the first
            cell of the mesh would turn inside out with its fluid nodes moving at their
            present velocities (a step whose cells turn inside out is retried: a whole
            solve lost). Not part of Eq. (33); 0 turns it off.
        viscous_number: dt is at most ``viscous_number * rho h^2 / mu`` over the fluid
            particles. Step 1 takes the viscous term K v^j of the last iteration, so the
            iterations contract only while dt mu / (rho h^2) is small. Dam break at
            h = 0.02 m, 1 rank: with mu = 100 Pa s, 101 of 341 steps to t = 0.1 s were
            retried (7.8 s), none of 834 with 0.03 (7.3 s); with mu = 10, 114 of 375 to
            t = 0.5 s (9.2 s), 14 of 440 with 0.03 (5.3 s). No one value suits both
            (0.05: none and 75; 0.02: none and none, 10.8 and 6.0 s). For water it is
            10^4 times Eq. (33)'s dt and changes nothing. Not part of Eq. (33); 0 turns
            it off.
    """

    dt_max: float = 5e-3
    courant: float = 0.5
    dt_min: float = 1e-7
    retries: int = 6
    growth: float = 1.25
    inversion_margin: float = 0.8
    viscous_number: float = 0.03

    def __post_init__(self):
        for name, what in (("dt_max", "a positive number"), ("courant", "a number in (0, 1]"),
                           ("dt_min", "a number in (0, dt_max)"), ("growth", "a number above 1"),
                           ("inversion_margin", "a number in [0, 1)"),
                           ("viscous_number", "a number >= 0 (0 is off)")):
            checks.real_field(self, name, what)
        checks.integer_field(self, "retries", "a non-negative integer")
        if not (math.isfinite(self.dt_max) and self.dt_max > 0):
            raise ValueError(f"TimeSettings.dt_max must be positive, got {self.dt_max!r}")
        if not (0 < self.courant <= 1):
            raise ValueError(f"TimeSettings.courant must be in (0, 1], got {self.courant!r}")
        if not (0 < self.dt_min < self.dt_max):
            raise ValueError(f"TimeSettings.dt_min must be in (0, dt_max), got {self.dt_min!r}")
        if self.retries < 0:
            raise ValueError(f"TimeSettings.retries must be a non-negative integer, got {self.retries!r}")
        if not (math.isfinite(self.growth) and self.growth > 1):
            raise ValueError(f"TimeSettings.growth must be a number above 1, got {self.growth!r}")
        if not (math.isfinite(self.inversion_margin) and 0 <= self.inversion_margin < 1):
            raise ValueError(f"TimeSettings.inversion_margin must be in [0, 1), got {self.inversion_margin!r}")
        if not (math.isfinite(self.viscous_number) and self.viscous_number >= 0):
            raise ValueError(f"TimeSettings.viscous_number must be a number >= 0 (0 is off), "
                             f"got {self.viscous_number!r}")


class StepInfo:
    """What one step did, as written to the diagnostics CSV.

    ``volume`` and ``total_volume`` are measured after the solve (mesh, and mesh plus
    flying particles): the honest measure, the drift shows there. ``volume_remesh`` is
    the change of the mesh volume from the end of the last step to the start of the
    solve (new cells, merged and inserted particles, and the volume recovery);
    ``volume_recovered`` the part of it the volume recovery made. ``dt_inversion`` is the
    bound on dt from the predicted inversion of a cell (``inf`` when none was due).
    ``p_remesh_max`` is the largest pressure of the remesh projection (0 without it,
    see ``FluidSettings.remesh_projection``).

    ``pushed`` counts the fluid particles moved back out to ``wall_distance * h`` from a
    wall at the end of the step (:func:`~pfem_dolfinx.cloud_health.wall_pushes`).
    ``escaped`` counts the fluid particles this step found inside or behind a wall or
    below every wall (water that went over a wall's top and fell outside, or through a
    wall); they are removed at the end of the step. ``volume_escaped`` is the volume all
    such particles took with them before this step (their mass over their rho), and
    ``volume_drift`` is ``(total_volume + volume_escaped) / volume0 - 1``: water that
    left the container is not a loss of the solver, and the volume recovery does not
    make it again inside.
    """

    __slots__ = ("step", "t", "dt", "iterations", "retries", "particles", "fluid_particles",
                 "isolated", "removed", "inserted", "pushed", "escaped", "volume", "total_volume",
                 "volume_escaped", "volume_drift", "volume_solve", "volume_remesh", "volume_recovered", "kinetic", "potential", "p_max",
                 "p_max_over_neighbours", "p_remesh_max", "dt_inversion", "ms",
                 "ms_remesh", "ms_assembly", "ms_solve", "extra")

    def row(self) -> dict:
        out = {name: getattr(self, name) for name in self.__slots__ if name != "extra"}
        out.update(self.extra)
        return out


class Simulation:
    """A PFEM fluid simulation of a particle cloud.

    Args:
        comm: MPI communicator.
        cloud: the particles (fluid and walls); copied, identical on every rank.
        fluid: fluid parameters.
        remesh: remeshing parameters (alpha shape, particle removal and insertion).
        time_settings: time stepping.
        extractors: callables ``f(sim) -> dict`` of extra diagnostics columns (a front
            position, a probe), evaluated after every step on every rank; one that
            raises on one rank raises on every rank. ``sim.flying`` is then the mask
            of the particles that flew (were in no cell) in that step.

    The set-up checks fail on every rank together (a cloud that is None or has a NaN
    on one rank only is every rank's error, and so are settings that differ between
    ranks). Every method is collective: call it on every rank, with the same arguments.
    """

    __slots__ = ("comm", "cloud", "fluid", "remesh", "time_settings", "solver", "t",
                 "step_count", "volume0", "extractors", "history", "_series", "_csv",
                 "_out", "_output_name", "_png_every", "_vtk_every", "_previous_volume", "dt_limit",
                 "flying", "volume_escaped", "_columns", "_restored", "_written_to",
                 "_end_png")

    def __init__(self, comm, cloud: ParticleCloud, fluid: FluidSettings | None = None,
                 remesh: RemeshSettings | None = None, time_settings: TimeSettings | None = None,
                 extractors=()):
        if not isinstance(comm, MPI.Comm):     # without one, no rank can tell the others
            raise TypeError(f"Simulation: comm must be a Comm, got {type(comm).__name__}; "
                            f"the order is {_ORDER}")
        _check_set_up(comm, cloud, fluid, remesh, time_settings, extractors)
        self.comm = comm
        self.fluid = fluid or FluidSettings()
        self.remesh = remesh or RemeshSettings()
        self.time_settings = time_settings or TimeSettings()
        self.cloud = cloud.copy()
        self.solver = FractionalStep(comm, self.fluid)
        self.t = 0.0
        self.step_count = 0
        self.dt_limit = self.time_settings.dt_max   # lowered after a step needed a smaller dt
        self.flying = np.zeros(self.cloud.n, dtype=bool)   # in no cell in the last step
        self.extractors = list(extractors)
        self.history: list[dict] = []
        self._series = self._csv = self._out = self._output_name = self._columns = None
        self._png_every = self._vtk_every = 0
        # Whether the output continues a folder's files: after restore, or in a folder
        # this simulation wrote to itself (see _open_output).
        self._restored = False
        self._written_to: set = set()
        self._end_png = None          # the PNG of the last run's end, not one of png_every
        self.volume0 = self._initialise_mass()
        self.volume_escaped = 0.0   # taken out of the container by escaped particles

    # -- set-up -------------------------------------------------------------------------
    def _up(self):
        g = np.asarray(self.fluid.gravity, dtype=float)
        norm = np.linalg.norm(g)
        return None if norm == 0 else -g / norm

    def _alpha_shape(self):
        """The alpha shape on rank 0 (None elsewhere); its error on every rank."""
        return _run_on(self.comm, 0, lambda: alpha_shape(self.cloud, self.remesh, self._up()),
                       share_value=False)

    def _initialise_mass(self) -> float:
        """Mass of every fluid particle from its share of the initial mesh."""
        shape = self._alpha_shape()
        volume, nodal = _run_on(self.comm, 0, lambda: _volumes(self.cloud, shape))
        fluid = self.cloud.kind == Kind.FLUID
        _warn_if_spray(self.cloud, nodal == 0, self.remesh.alpha)
        self.cloud.mass[fluid] = self._densities()[fluid] * np.where(
            nodal[fluid] > 0, nodal[fluid], self.cloud.h[fluid] ** self.cloud.gdim)
        self._previous_volume = volume
        return volume + self._flying_volume(np.flatnonzero(fluid & (nodal == 0)))

    def _densities(self) -> np.ndarray:
        """rho of every particle's fluid (NaN for walls and bodies, which have none)."""
        rho = self.fluid.properties()[0]
        fluid = self.cloud.kind == Kind.FLUID
        return np.where(fluid, rho[np.where(fluid, self.cloud.material, 0)], np.nan)

    def _snapshot_pressures(self):
        """The colour scale of the PNG snapshots: 0 to rho g H, H the walls' height along
        gravity and rho the densest fluid's, the same in every snapshot of a run (and
        after a restart: the walls do not move). Scaled to each frame instead, one
        colour meant 3 kPa in one snapshot and 300 Pa in the next. None (each frame's
        own range) without gravity or walls."""
        up = self._up()
        walls = self.cloud.x[self.cloud.kind == Kind.WALL]
        if up is None or len(walls) < 2:
            return None
        height = float(np.ptp(walls @ up))
        scale = float(np.max(self.fluid.properties()[0])) * float(np.linalg.norm(self.fluid.gravity)) * height
        return (0.0, scale) if scale > 0 else None

    def _materials(self) -> np.ndarray:
        """The fluid particles' materials, -1 for walls and bodies (they carry none)."""
        return np.where(self.cloud.kind == Kind.FLUID, self.cloud.material, -1)

    def _flying_volume(self, isolated) -> float:
        """Volume of the given (isolated) fluid particles: their masses over their rho."""
        isolated = np.asarray(isolated, dtype=np.int64)
        material = self.cloud.material[isolated]
        # One sum per material, then one division: for one fluid this is the sum of
        # the masses over rho, as it always was.
        return float(sum(self.cloud.mass[isolated[material == k]].sum() / fluid.rho
                         for k, fluid in enumerate(self.fluid.materials)
                         if (material == k).any()))

    def output(self, folder, every: int = 10, png_every: int = 0, name: str = "pfem") -> None:
        """Write ParaView files every ``every`` steps and PNG snapshots every
        ``png_every`` (0 for either: never; in 3-D an oblique view of the particles),
        and the diagnostics CSV every step, to ``folder``.

        A simulation restored from a checkpoint (:meth:`restore`, before or after this
        call) goes on with the folder's output: the CSV rows and ParaView steps up to the
        checkpoint are kept, those a stopped run wrote after it are dropped (they are
        computed again). A new simulation replaces the files of an earlier run of the
        same ``name`` in ``folder``. Which of the two is decided at the first step.

        The last step of :meth:`run` (at ``t_end`` or ``max_steps``) is written to the
        ParaView series and as a PNG even when it is not one of every ``every`` or
        ``png_every``; when the run goes on (another ``run()``, or a restore from the
        checkpoint written there) that step is dropped, so that the files are those a
        run never stopped would write. A new run removes the PNG snapshots
        (``<name>_<step>.png``) of an earlier one.

        Collective: call it on every rank, not on rank 0 alone (rank 0 writes the
        files; a call on one rank leaves the ranks' collectives unmatched, and the
        next step hangs).
        """
        for label, value in (("every", every), ("png_every", png_every)):
            if not _is_count(value):
                raise ValueError(f"Simulation.output: {label} must be an integer >= 0 (0: never), "
                                 f"got {value!r}")
        out = Path(folder)

        def make():
            if out.exists() and not out.is_dir():
                raise ValueError(f"Simulation.output: {str(out)!r} is a file, not a folder; "
                                 "give the folder the files go into")
            blocker = cli.file_in_the_way(out)
            if blocker is not None:
                # mkdir's NotADirectoryError, which the ValueError above is for too.
                raise ValueError(f"Simulation.output: {str(out)!r} lies inside "
                                 f"{str(blocker)!r}, which is a file, not a folder")
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                # mkdir's own "No such file or directory" for /proc/x names no folder.
                raise type(err)(err.errno, f"Simulation.output cannot make the folder "
                                           f"{str(out)!r}: {err.strerror}") from None

        # Rank 0 makes the folder; its error (a file in the way, no permission) is
        # every rank's, or the others would wait for it in the first step.
        _run_on(self.comm, 0, make, share_value=False)
        self._out, self._csv = out, out / f"{name}_diagnostics.csv"
        self._vtk_every, self._png_every = int(every), int(png_every)
        self._series, self._output_name = None, name

    def _open_output(self) -> None:
        """Start the output series at the first step: anew, or after the checkpoint this
        simulation was restored from (collective)."""
        name, csv_path = self._output_name, self._csv
        # Continued: a restored run's folder, or one this simulation wrote before (a
        # second output() call). A simulation that made steps before its first output()
        # call starts the folder anew: it kept the rows and ParaView steps of another
        # run up to its own step count, as if they were its own.
        target = (Path(self._out).resolve(), name)
        continues = self._restored or target in self._written_to
        resume = self.t if self.step_count and continues else None
        self._written_to.add(target)

        step, every = self.step_count, self._png_every

        def prepare():   # the files on rank 0; the series (which writes there) everywhere
            if self.comm.rank == 0:
                if csv_path.exists():
                    if resume is None:
                        csv_path.unlink()
                    else:
                        _keep_rows_up_to(csv_path, step)
                # A new run's snapshots replace an earlier run's; a continued run keeps
                # those up to its checkpoint, but not one that only ended a run there.
                io.remove_snapshots(self._out, name, lambda k: resume is not None and (
                    k < step or (k == step and bool(every) and k % every == 0)))
            return io.ParaViewSeries(self._out, name, self.comm, resume)

        made = _attempt(prepare)
        _publish(self.comm, 0, made, share_value=False)
        self._series, self._end_png = made[0], None
        self._columns = None        # the CSV's header, read or written with the first row

    # -- the loop -----------------------------------------------------------------------
    def run(self, t_end: float, max_steps: int | None = None, progress_every: int = 10,
            checkpoint_every: int = 0, checkpoint_path=None, log=print) -> None:
        """Advance to ``t_end`` (or ``max_steps`` steps), printing progress on rank 0.

        Progress every ``progress_every`` steps (0: none); a checkpoint to
        ``checkpoint_path`` (a file, not a folder) every ``checkpoint_every`` steps (0:
        none) and, whenever ``checkpoint_path`` is given, at the end of a run that made
        a step. A ``t_end`` at or before the present time does nothing.

        Ctrl-C (SIGINT), SIGTERM or SIGUSR1 stops the run at the end of the step it is
        in, on every rank; the checkpoint is written (when ``checkpoint_path`` is given),
        then ``KeyboardInterrupt`` or ``SystemExit`` is raised. A second one stops at
        once (:mod:`pfem_dolfinx.interrupt`). The signal also has rank 0 write the
        checkpoint of the last whole step at once, so that a run killed before its step
        ends (mpirun kills its ranks 0.5-2 s after Ctrl-C) still leaves one.
        """
        _check_run_agrees(self.comm, t_end, max_steps, progress_every, checkpoint_every,
                          checkpoint_path)
        if checkpoint_path is not None:
            # Rank 0 writes it: a folder in the way is its error, and every rank's. What a
            # run killed while writing it left goes (no write of it is under way yet).
            _run_on(self.comm, 0, lambda: _prepare_checkpoint_file(checkpoint_path))
        if (progress_every and checkpoint_path is not None and self.comm.size > 1
                and self.comm.rank == 0 and self.t < t_end - 1e-12):
            # mpirun gives its ranks 0.5-2 s after Ctrl-C (see interrupt.py); say what waits.
            # The pid itself: Open MPI 5 runs mpirun as prterun, and pgrep mpirun finds
            # nothing there.
            launcher = launcher_pid()
            target = "<pid of mpirun>" if launcher is None else str(launcher)
            log(f"to stop with {checkpoint_path} written: kill -USR1 {target} (at the "
                f"end of the step), or Ctrl-C (the step before it when the step outlasts "
                f"mpirun's grace; Open MPI 6 gives none)", flush=True)
        steps, stopped, written = 0, 0, False
        last = None
        if checkpoint_path is not None and self.comm.rank == 0:
            last = _LastWholeStep(checkpoint_path, log)
            last.keep(self)
        with StopAtStepEnd(self.comm, on_signal=last and last.write) as stop:
            while self.t < t_end - 1e-12 and (max_steps is None or steps < max_steps):
                info = self._step(t_end, max_steps is not None and steps + 1 >= max_steps)
                if last is not None:
                    last.keep(self)
                steps += 1
                if progress_every and self.step_count % progress_every == 0 and self.comm.rank == 0:
                    # The drift counts escaped water back in (it left the container,
                    # the run did not lose it): how much there is, said beside it.
                    escaped = (f" (escaped {100 * info.volume_escaped / self.volume0:.2f} %)"
                               if info.volume_escaped > 0 else "")
                    log(f"step {info.step:5d}  t={info.t:.4f}  dt={info.dt:.2e}  "
                        f"particles={info.particles} (isolated {info.isolated})  "
                        f"iterations={info.iterations}  volume drift="
                        f"{100 * info.volume_drift:+.3f} %{escaped}  "
                        f"p_max={info.p_max:.0f} Pa  {info.ms:.1f} ms/step", flush=True)
                written = checkpoint_every and self.step_count % checkpoint_every == 0
                if written:
                    self._checkpoint_and_say(checkpoint_path, progress_every, log)
                stopped = stop.requested()
                if stopped:
                    break
            if checkpoint_path is not None and steps and not written:
                # The end of the run too, so that it can be continued from where it
                # stopped (before, with checkpoint_every=0 only a stopped run wrote it).
                self._checkpoint_and_say(checkpoint_path, progress_every, log)
        if stopped:
            if self.comm.rank == 0:
                where = (f"; continue from {checkpoint_path}" if checkpoint_path is not None
                         else " (no checkpoint_path: nothing to continue from)")
                log(f"stopped by {signal.Signals(stopped).name} after step {self.step_count} "
                    f"at t={self.t:.4f}{where}", flush=True)
            raise_for(stopped)

    def _checkpoint_and_say(self, path, progress_every: int, log) -> None:
        self.checkpoint(path)
        if progress_every and self.comm.rank == 0:
            log(f"step {self.step_count:5d}  t={self.t:.4f}  checkpoint written to {path}", flush=True)

    def step(self, t_end: float = math.inf) -> StepInfo:
        """One PFEM step, at most to ``t_end``; returns its :class:`StepInfo`.

        Raises:
            ValueError: ``t_end`` is not after the present time (the step would take a
                dt of zero or below, which ended in six failed retries).
        """
        return self._step(t_end, last=False)

    def _step(self, t_end: float, last: bool) -> StepInfo:
        """:meth:`step`; ``last``: the last step ``run()`` makes (its ``max_steps``),
        written to the output as a step that reaches ``t_end`` is."""
        if not (checks.is_real(t_end) and t_end > self.t):
            raise ValueError(f"Simulation.step: t_end ({t_end!r}) must be a time after the present "
                             f"time t={self.t:.6g}; run(t_end) does nothing there instead")
        start = time.perf_counter()
        if self._out is not None and self._series is None:
            self._open_output()
        if not (self.cloud.kind == Kind.FLUID).any():
            # The cloud is the same on every rank, so every rank stops here.
            raise RuntimeError(f"step {self.step_count + 1} at t={self.t:.6g}: no fluid "
                               "particle is left (the last ones escaped or were removed at "
                               "a wall): nothing to simulate")
        shape = self._alpha_shape()
        if self.step_count == 0:
            # The state the run starts from, as step 0 of the output, on this step's
            # mesh: a series that began at step `every` had no picture of the set-up.
            self._write_fields(0, shape, end=False)
        recovered, volume_start = self._recover_volume(shape)
        fem = self._fluid_mesh(shape)
        remesh_time = time.perf_counter() - start
        # What rank 0 derives from its alpha shape, in one broadcast. Slip walls: only
        # their normal velocity is prescribed.
        horizon = min(self.dt_limit, t_end - self.t)
        # The nearest distances need only the cloud and which particles are in the mesh,
        # which every rank knows from its FemMesh: the helper rank finds them while
        # rank 0 works on its alpha shape.
        helper = self._helper_rank()
        nodes = fem.particles if fem is not None else np.empty(0, np.int64)
        h_min = (_attempt(lambda: _nearest_distance(self.cloud, nodes))
                 if self.comm.rank == helper else None)
        prepared = _run_on(self.comm, 0, lambda: (
            _pressure_references(self.cloud, shape, self._up()),
            shape.isolated,
            *_slip_state(self.cloud, shape),
            self._inversion_time(shape, horizon),
            self._waterline(shape)))
        atmospheric, isolated, slip_normals, slip_start, inversion, (held, traction) = prepared
        h_min = _publish(self.comm, helper, h_min)
        dt = min(self._time_step(h_min), horizon)
        # A step whose cells turn inside out is redone at half the dt: a whole solve
        # lost. Where the nodes' present velocities already invert a cell within dt,
        # start below that time instead (never below a sixteenth of dt: past that the
        # prediction is too rough to trust and the retry decides).
        dt_inversion = (self.time_settings.inversion_margin * inversion
                        if np.isfinite(inversion) else math.inf)
        dt = min(dt, max(dt_inversion, dt / 16))
        # The last two steps to t_end share what is left, so that the run does not end
        # on a sliver of a step: with dt small, p takes up within it whatever the new
        # mesh left of divergence, rho |dv| h / dt (the falling square's last step, dt
        # 5.7e-5 s: 147 kPa, 1.6 times its neighbours').
        # What is left may exceed a whole dt by the rounding of t (t_end = 10 dt_max
        # ended on two half steps): within run()'s 1e-12 s of the end it is one step.
        left = t_end - self.t
        if dt + 1e-12 < left < 2 * dt:
            dt = 0.5 * left

        fixed = self.cloud.kind != Kind.FLUID
        # A slip particle held this step is prescribed, never at the slip it had last
        # step: the wall's velocity, and in the mesh (next) its water's along the wall.
        _keep_wall_velocity(self.cloud, self.cloud.slip & (
            True if slip_normals is None else ~slip_normals.any(axis=1)))
        if slip_start is not None:
            self.cloud.v[slip_start[0]] = slip_start[1]
        surface = np.zeros(self.cloud.n, dtype=bool)
        surface[atmospheric] = True
        retries, projection, tau_inertia, cut = 0, None, None, False
        solver_time = {"assembly": 0.0, "solve": 0.0, "total": 0.0}
        if fem is None:     # every fluid particle flies: nothing to solve
            x, v, p = self.cloud.x.copy(), self.cloud.v.copy(), self.cloud.p.copy()
            result = StepResult(True, 0, 0.0, 0.0, 0)
        while fem is not None:
            v_n = self._arriving_velocity(shape, slip_normals, dt)
            x, v, p, result = self.solver.solve(fem, self.cloud.x, v_n, self.cloud.p,
                                                fixed, surface, dt, projection, slip_normals,
                                                self._materials(), balanced=self.step_count > 0,
                                                tau_inertia=tau_inertia,
                                                prescribed_pressure=held, surface_force=traction,
                                                flat_measure=self._flat_measure())
            for key in solver_time:
                solver_time[key] += result.timings[key]
            if result.converged:
                break
            if retries >= self.time_settings.retries or dt / 2 < self.time_settings.dt_min:
                raise RuntimeError(
                    f"step {self.step_count + 1} at t={self.t:.6g} did not converge "
                    f"({result.failure}) even with dt={dt:.3g}")
            fem.move_geometry(self.cloud.x)
            retries += 1
            stiffer = self.fluid.retry_tau_inertia
            if (tau_inertia is None and result.failure != INVERTED and stiffer is not None
                    and self.fluid.tau == "bounded" and stiffer > self.fluid.tau_inertia_factor()):
                tau_inertia = stiffer   # first a smaller tau, same dt: faster iterations
                change = f"with c = {stiffer:g} in tau"
            elif (projection is None and self.fluid.projection == "implicit"
                    and result.failure != INVERTED):
                projection = "lagged"   # then the paper's own Step 2, same dt
                change = "with the lagged projection"
            else:
                dt /= 2
                cut = True
                change = f"with dt={dt:.3g}"
            if self.comm.rank == 0:
                print(f"step {self.step_count + 1}: {result.failure}; retrying {change}",
                      flush=True)
        del fem
        # The dt that worked bounds the next step's; the bound then grows back.
        self.dt_limit = dt if cut else min(self.time_settings.dt_max,
                                           self.dt_limit * self.time_settings.growth)
        x_start = self.cloud.x
        self.cloud.x, self.cloud.v, self.cloud.p = x, v, p
        # A slip particle out of the mesh (dry) keeps no slip velocity: kept, it came
        # back as the node's v^n when the water did, and a sloshing slip tank gained
        # energy every period (KE peaks 3.3 to 30 in 5 s, h = 0.012 m).
        dry = self.cloud.slip.copy()
        dry[nodes] = False
        _keep_wall_velocity(self.cloud, dry)
        self._fly(isolated, dt)
        self.t += dt
        self.step_count += 1
        if self.remesh.refines_near_walls():
            self.cloud.h = cloud_health.wall_refined_spacing(self.cloud, self.remesh)

        # The cloud's health, decided from this step's cloud and mesh and applied last.
        # What needs only the cloud (behind a wall, pairs too close) the helper rank
        # decides while rank 0 measures the mesh and picks the cells to insert in.
        checked = (_attempt(lambda: cloud_health.cloud_checks(
            self.cloud, self.remesh, _down(self.fluid.gravity), x_start))
                   if self.comm.rank == helper else None)
        grown = (_attempt(lambda: cloud_health.new_particles(self.cloud, self.remesh, shape))
                 if self.comm.rank == 0 else None)
        info = self._diagnostics(shape, isolated, dt, result, retries)
        escaped, pushed, remove = _publish(self.comm, helper, checked)
        new = _publish(self.comm, 0, grown)
        info.escaped = int(escaped.sum())
        # After this row: its volumes still hold the escaped particles.
        self.volume_escaped += self._flying_volume(np.flatnonzero(escaped))
        info.volume_recovered = recovered
        info.dt_inversion = dt_inversion
        # Where the volume went: the solve (same cells, moved nodes) or the remesh
        # (new cells, and particles merged or inserted) since the last step ended.
        info.volume_solve = info.volume - volume_start
        info.volume_remesh = volume_start - self._previous_volume
        self._previous_volume = info.volume
        self._write_fields(info.step, shape, last or self.t >= t_end - 1e-12)
        # Health last: the cloud alone is then the state to restart.
        info.pushed = int(pushed[0].size)
        info.removed, info.inserted = self._keep_cloud_healthy(pushed, remove, new, escaped)
        elapsed = time.perf_counter() - start
        phases = np.array([elapsed, remesh_time, solver_time["assembly"], solver_time["solve"]])
        self.comm.Allreduce(MPI.IN_PLACE, phases, op=MPI.MAX)
        phases *= 1e3
        info.ms, info.ms_remesh, info.ms_assembly, info.ms_solve = (float(v) for v in phases)
        self._write_row(info)
        return info

    def _fluid_mesh(self, shape):
        """The dolfinx mesh of this step's alpha shape, or None when no cell has a fluid
        node: every fluid particle is isolated and flies this step (a spray between
        leaving the pool and landing), which is not an error."""
        flies = _run_on(self.comm, 0, lambda: not bool(
            (self.cloud.kind[shape.cells] == Kind.FLUID).any()))
        return None if flies else create_fem_mesh(self.comm, self.cloud, shape)

    def _helper_rank(self) -> int:
        """The rank that does the cloud-only work while rank 0 does the alpha shape's."""
        return 1 if self.comm.size > 1 else 0

    def _waterline(self, shape):
        """The pressure held at dry wall nodes and the traction it leaves on the free
        surface (:mod:`~pfem_dolfinx.waterline`), or (None, None) for p = 0 there."""
        if self.fluid.dry_walls() != "hydrostatic" or shape is None:
            return None, None
        # The last step's p, once there is one (a restored run has it too).
        last = self.cloud.p if self.step_count > 0 else None
        held = waterline.dry_wall_pressure(self.cloud, shape, self._densities(),
                                           self.fluid.gravity, last)
        if not held.any():
            return None, None
        return held, waterline.surface_force(self.cloud, shape, held)

    def _inversion_time(self, shape, horizon: float) -> float:
        """When the first cell would turn inside out with every fluid node moving at
        its present velocity (walls and bodies held, as the solve holds them)."""
        if not self.time_settings.inversion_margin:
            return np.inf
        fluid = (self.cloud.kind == Kind.FLUID)[:, None]
        cells = shape.cells
        flat_measure = self._flat_measure()
        if flat_measure is not None and cells.size:
            # The flat cells that close cracks may turn over (fluid._flat_cells).
            fraction, h = flat_measure
            cells = cells[~is_flat(signed_measure(self.cloud.x, cells), h[cells].mean(axis=1),
                                   fraction, self.cloud.gdim)]
        return time_to_inversion(self.cloud.x, np.where(fluid, self.cloud.v, 0.0),
                                 cells, horizon)

    def _flat_measure(self):
        """What tells the fluid solver the flat cells that close cracks (the measure
        below which the mesher calls a cell flat, and h), or None when none are kept."""
        if not self.remesh.close_cracks:
            return None
        return self.remesh.flat_measure(self.cloud.gdim), self.cloud.h

    def _time_step(self, h_min: np.ndarray) -> float:
        """Eq. (33): the smallest h_i^min / |v_i| over fluid nodes, times the Courant
        factor; at most ``dt_max`` and the viscous bound (``TimeSettings.viscous_number``)."""
        ts = self.time_settings
        fluid = self.cloud.kind == Kind.FLUID
        speed = np.linalg.norm(self.cloud.v[fluid], axis=1)
        with np.errstate(divide="ignore"):
            limit = np.min(np.where(speed > 0, h_min[fluid] / speed, np.inf), initial=np.inf)
        dt = min(ts.dt_max, ts.courant * limit)
        if ts.viscous_number > 0 and fluid.any():
            rho, mu = (table[self.cloud.material[fluid]] for table in self.fluid.properties())
            h = self.cloud.h[fluid]
            bound = ts.viscous_number * rho * h ** 2 / mu
            k = int(np.argmin(bound))
            if bound[k] < ts.dt_min:
                # Otherwise the run crawls at that dt for ever (rho = 1e-30: 5e-32 s a step).
                raise ValueError(
                    f"the viscous bound of the time step, viscous_number * rho h^2 / mu = "
                    f"{ts.viscous_number:g} * {rho[k]:g} * {h[k]:g}^2 / "
                    f"{mu[k]:g} = {bound[k]:.3g} s, is below TimeSettings.dt_min = "
                    f"{ts.dt_min:g} s: check the fluid's rho [kg/m^3] and mu [Pa s], or "
                    f"turn the bound off with TimeSettings(viscous_number=0)")
            dt = min(dt, float(bound[k]))
        return float(dt)

    def _fly(self, isolated: np.ndarray, dt: float) -> None:
        """Ballistic motion of isolated particles: gravity only, pressure atmospheric."""
        g = np.asarray(self.fluid.gravity, dtype=float)
        self.cloud.v[isolated] += dt * g
        self.cloud.x[isolated] += dt * self.cloud.v[isolated]
        self.cloud.p[isolated] = 0.0

    def _recover_volume(self, shape) -> tuple[float, float]:
        """Move the free surface to the target volume (rank 0); the signed volume moved
        and the mesh measure after the move, on every rank.

        The target is the initial fluid volume minus what flies and what escaped
        particles took out of the container: the cells of this step's shape should
        hold the rest. Rank 0 decides and broadcasts the moved
        positions, so every rank's cloud stays identical (as for the cloud's health).
        """
        if not self.remesh.volume_recovery:
            return 0.0, _run_on(self.comm, 0, lambda: _mesh_volume(self.cloud, shape))
        def decide():
            target = self.volume0 - self.volume_escaped - self._flying_volume(shape.isolated)
            x, recovery = recover_volume(self.cloud, shape, target,
                                         self.remesh.recovery_offset(self.cloud.gdim))
            moved = np.flatnonzero((x != self.cloud.x).any(axis=1))
            return moved, x[moved], recovery.moved, recovery.after

        moved, positions, volume, after = _run_on(self.comm, 0, decide)
        self.cloud.x[moved] = positions
        return float(volume), float(after)

    # -- cloud health ---------------------------------------------------------------------
    def _keep_cloud_healthy(self, pushed, remove: np.ndarray, new, escaped) -> tuple[int, int]:
        """Move the particles pushed out from the walls, hand the mass of merged flying
        particles on, add the new particles, then remove (indices of the cloud before
        the adding)."""
        index, x, v = pushed
        self.cloud.x[index], self.cloud.v[index] = x, v
        heirs, masses = cloud_health.flying_mass_heirs(self.cloud, self.remesh, remove,
                                                       self.flying, escaped)
        np.add.at(self.cloud.mass, heirs, masses)
        if new is not None and new.n:
            self.cloud.add(new)
            self.flying = np.concatenate([self.flying, np.zeros(new.n, dtype=bool)])
        if remove.size:
            self.cloud.remove(remove)
            self.flying = np.delete(self.flying, remove)
        return int(remove.size), int(0 if new is None else new.n)

    def _arriving_velocity(self, shape, slip_normals, dt: float) -> np.ndarray:
        """The cloud's velocities as the step's v^n: at the slip nodes of the mesh, the
        velocity of the water arriving there within ``dt`` (:func:`walls.upstream_velocity`),
        found anew for each dt a retry tries."""
        if slip_normals is None:
            return self.cloud.v
        def upstream():
            nodes = np.flatnonzero(slip_normals.any(axis=1) & shape.in_mesh)
            return nodes, upstream_velocity(self.cloud.x, self.cloud.v, shape.cells, nodes,
                                            slip_normals[nodes], dt)
        nodes, arriving = _run_on(self.comm, 0, upstream)
        v_n = self.cloud.v.copy()
        v_n[nodes] = arriving
        return v_n

    # -- diagnostics and output -----------------------------------------------------------
    def _diagnostics(self, shape, isolated, dt, result, retries) -> StepInfo:
        cloud = self.cloud
        def measure():
            volume, nodal = _volumes(cloud, shape)
            in_mesh = (nodal > 0) & (cloud.kind == Kind.FLUID)
            mass = cloud.mass.copy()
            mass[in_mesh] = self._densities()[in_mesh] * nodal[in_mesh]
            return volume, _peak_over_neighbours(cloud, shape), mass

        volume, peak, mass = _run_on(self.comm, 0, measure)
        cloud.mass[:] = mass
        fluid = cloud.kind == Kind.FLUID
        g = np.asarray(self.fluid.gravity, dtype=float)
        info = StepInfo()
        info.step, info.t, info.dt = self.step_count, self.t, dt
        info.iterations, info.retries = result.iterations, retries
        info.particles, info.fluid_particles = cloud.n, int(fluid.sum())
        info.isolated, info.removed, info.inserted, info.pushed = len(isolated), 0, 0, 0
        info.escaped = 0   # the caller counts them
        info.volume = float(volume)
        info.total_volume = float(volume + self._flying_volume(isolated))
        info.volume_escaped = self.volume_escaped   # before this step's escaped go
        info.volume_drift = (info.total_volume + self.volume_escaped) / self.volume0 - 1
        info.kinetic = float(0.5 * (cloud.mass[fluid] * (cloud.v[fluid] ** 2).sum(axis=1)).sum())
        info.potential = float(-(cloud.mass[fluid] * (cloud.x[fluid] @ g)).sum())
        info.p_max = float(cloud.p[fluid].max(initial=0.0))
        info.p_max_over_neighbours = peak
        info.p_remesh_max = float(result.remesh_pressure)
        self.flying = np.zeros(cloud.n, dtype=bool)
        self.flying[isolated] = True
        # Every rank runs them: one that raises on one rank raises on every rank.
        info.extra = _agreed_columns(self.comm, _attempt(self._extracted))
        return info

    def _extracted(self) -> dict:
        """The columns the extractors give for this step."""
        extra = {}
        for k, extractor in enumerate(self.extractors):
            columns = extractor(self)
            named = f"extractor {k} ({getattr(extractor, '__name__', extractor)!s})"
            if not isinstance(columns, dict):
                raise TypeError(f"{named} returned {type(columns).__name__}; an extractor "
                                "returns a dict of diagnostics columns, e.g. {'front': x_max}")
            for column, value in columns.items():
                # Found here, in the step that made it, not at the first checkpoint
                # (the history's JSON), possibly hundreds of steps later.
                if not _is_number(value):
                    raise TypeError(f"{named} column {column!r} is {_described(value)}; a column "
                                    "is one number a step, e.g. {'probe': float(p[3])}")
            extra.update(columns)
        return extra

    def _write_row(self, info: StepInfo) -> None:
        row = info.row()
        if self._out is not None:
            # Rank 0 appends; its error (columns that differ from the header) is raised
            # as the same ValueError on every rank.
            _run_on(self.comm, 0, lambda: self._append_row(row))
        self.history.append(row)

    def _append_row(self, row: dict) -> None:
        """Append ``row`` to the diagnostics CSV under its header, by column name (rank 0).

        Each row was written in its own keys' order under the first row's header, so
        an extractor that returned its keys in another order swapped the values under
        their names, and a column that came later gave rows longer than the header.
        """
        if self._columns is None:
            self._columns = _csv_header(self._csv)     # a continued run's CSV has its own
        new = self._columns is None
        if not new:
            _check_columns(self._csv, row, self._columns)
        columns = list(row) if new else self._columns
        with open(self._csv, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            if new:
                writer.writeheader()
            writer.writerow(row)
        self._columns = columns

    def _write_fields(self, step: int, shape, end: bool) -> None:
        """The output of every N steps (step 0 too), and of the step that ends a run
        (``end``): its last state would be missing otherwise (dropped again if the run
        goes on)."""
        if self._out is None:
            return
        if self._vtk_every and (step % self._vtk_every == 0 or end):
            # Collective (the cells are gathered), then rank 0 writes: its error is
            # everyone's.
            written = _attempt(lambda: self._series.write(
                self.t, self.cloud, None if shape is None else shape.cells,
                fields=_shape_fields(self.cloud, shape),
                end_of_run=step % self._vtk_every != 0))
            _publish(self.comm, 0, written, share_value=False)
        if self._png_every and (step % self._png_every == 0 or end):
            path = io.snapshot_path(self._out, self._series.name, step)
            last_end, self._end_png = self._end_png, (
                None if step % self._png_every == 0 else path)

            def plot():
                if last_end is not None:     # the run went on past that end
                    last_end.unlink(missing_ok=True)
                io.plot_flow(path, self.cloud, shape.cells, f"t = {self.t:.3f} s",
                             self._snapshot_pressures())
            _run_on(self.comm, 0, plot, share_value=False)

    # -- checkpoints ------------------------------------------------------------------------
    def checkpoint(self, path) -> None:
        """Write the whole state (cloud, time, step, initial volume, the diagnostics
        history) atomically.

        Collective: call it on every rank, not on rank 0 alone (rank 0 writes the file
        and tells the others; a call on one rank leaves the ranks' collectives
        unmatched, and the next step hangs).
        """
        write = lambda: io.atomic_write(path, _checkpoint_bytes(self._state()))
        # Every rank returns once the file is complete, or raises if it could not be.
        _run_on(self.comm, 0, write, share_value=False)

    def _state(self) -> dict:
        """What a checkpoint holds, copied: the state between two steps."""
        return dict(t=self.t, step=self.step_count, volume0=self.volume0,
                    volume_escaped=self.volume_escaped, volume_previous=self._previous_volume,
                    dt_limit=self.dt_limit, history=list(self.history),
                    **{name: array.copy() for name, array in self.cloud.as_dict().items()})

    def restore(self, path) -> None:
        """Continue from a checkpoint written by :meth:`checkpoint`.

        Collective: call it on every rank, not on rank 0 alone (every rank holds the
        whole cloud; restored on one rank only, the ranks hold different clouds and
        times, and the run hangs).
        """
        data = _checkpoint(path)
        state = _checkpoint_scalars(path, data)
        cloud = _checkpoint_cloud(path, data)
        if cloud.gdim != self.fluid.gdim:
            raise ValueError(f"{path}: the checkpoint's cloud is {cloud.gdim}-D, this "
                             f"simulation is {self.fluid.gdim}-D (its gravity)")
        if not (cloud.kind == Kind.FLUID).any():
            raise ValueError(f"{path}: the checkpoint's cloud has no fluid particles")
        # Before any state changes: a checkpoint of other fluids leaves this one as it was.
        try:
            self.fluid.check_materials(cloud.kind, cloud.material)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        history = _history_of(path, data)
        self.cloud = cloud
        self.t = state["t"]
        self.step_count = int(state["step"])
        self.volume0 = state["volume0"]
        self.volume_escaped = state.get("volume_escaped", 0.0)
        self.dt_limit = state.get("dt_limit", self.time_settings.dt_max)
        # A diagnostic only (the remesh's share of the volume change in the next
        # row): unknown in checkpoints written before it was kept.
        self._previous_volume = state.get("volume_previous", math.nan)
        self.history = history
        self.flying = np.zeros(self.cloud.n, dtype=bool)
        self._restored = True


# -- helpers -------------------------------------------------------------------------------
_CHECKPOINT_KEYS = ("x", "t", "step", "volume0", "v", "p", "kind", "body", "h", "mass", "work")

# The numbers of a checkpoint besides the cloud, what each must be and the test of it
# (the last three are absent from older checkpoints). The time loop took them as they
# were: a hand-edited t = NaN or step = -1 ran on, dt_limit = -1e-3 stepped back in
# time, volume0 = 0 was a ZeroDivisionError in the first step.
_CHECKPOINT_SCALARS = (
    ("t", "a time >= 0", lambda value: math.isfinite(value) and value >= 0),
    ("step", "a step count, a whole number >= 0",
     lambda value: math.isfinite(value) and value == int(value) and value >= 0),
    ("volume0", "a volume > 0", lambda value: math.isfinite(value) and value > 0),
    ("volume_escaped", "a volume >= 0", lambda value: math.isfinite(value) and value >= 0),
    ("dt_limit", "a time step > 0", lambda value: math.isfinite(value) and value > 0),
    ("volume_previous", "a volume (NaN when unknown)", lambda value: not math.isinf(value)),
)

# The number of axes of each array of the cloud in a checkpoint.
_CHECKPOINT_AXES = {"x": 2, "v": 2, "normal": 2, "p": 1, "kind": 1, "body": 1, "h": 1,
                    "mass": 1, "work": 1, "slip": 1, "material": 1}


def _checkpoint_scalars(path, data: dict) -> dict:
    """The numbers of a checkpoint as floats, or a ``ValueError`` that names the key."""
    state = {}
    for key, what, good in _CHECKPOINT_SCALARS:
        if key not in data:
            continue
        array = np.asarray(data[key])
        value = float(array) if array.ndim == 0 and array.dtype.kind in "iuf" else None
        if value is None or not good(value):
            # The Python value: numpy 2 writes np.float64(-1.0) for a numpy scalar.
            shown = repr(array.item()) if array.ndim == 0 else f"an array of shape {array.shape}"
            raise ValueError(f"{path}: the checkpoint's {key!r} must be {what}, got {shown}")
        state[key] = value
    return state


def _checkpoint_cloud(path, data: dict) -> ParticleCloud:
    """The cloud of a checkpoint, or a ``ValueError`` that names the array and the file."""
    for key, axes in _CHECKPOINT_AXES.items():
        if key in data and np.ndim(data[key]) != axes:
            raise ValueError(f"{path}: the checkpoint's {key!r} has shape "
                             f"{np.shape(data[key])}; it must have {axes} "
                             f"ax{'is' if axes == 1 else 'es'}, one row per particle")
    try:
        return ParticleCloud.from_dict(data)
    except ValueError as err:     # a length, a NaN, a kind: named by the cloud's checks
        raise ValueError(f"{path}: the checkpoint's {err}") from None


def _checkpoint_bytes(state: dict) -> bytes:
    buffer = _io.BytesIO()
    np.savez(buffer, **{**state, "history": _history_bytes(state["history"])})
    return buffer.getvalue()


def _history_of(path, data: dict) -> list[dict]:
    """The diagnostics of the steps before a checkpoint, so that a continued run's
    history is the whole run's, as an uninterrupted one's is (none in old checkpoints)."""
    if "history" not in data:
        return []
    try:
        history = json.loads(zlib.decompress(data["history"].tobytes()).decode())
    except (zlib.error, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path} is not a pfem-dolfinx checkpoint: its history could not be "
                         f"read ({type(err).__name__}: {err}); the file is corrupt") from None
    if not (isinstance(history, list) and all(isinstance(row, dict) for row in history)):
        # Read as JSON, but not what a run writes: the first step failed to append to it.
        raise ValueError(f"{path}: the checkpoint's 'history' must be a list of diagnostics "
                         f"rows (dicts), got {type(history).__name__}")
    return history


class _LastWholeStep:
    """The state after the last whole step, kept on rank 0 to be written the moment a
    signal comes: mpirun (and a batch system) kills the ranks soon after its SIGTERM,
    and a step longer than that would leave no checkpoint of where the run was."""

    __slots__ = ("path", "log", "state")

    def __init__(self, path, log):
        self.path, self.log, self.state = path, log, None

    def keep(self, sim: "Simulation") -> None:
        self.state = sim._state()

    def write(self, signum: int) -> None:
        state = self.state
        try:
            io.atomic_write(self.path, _checkpoint_bytes(state))
            said = (f"{signal.Signals(signum).name} in step {int(state['step']) + 1}: "
                    f"{self.path} holds step {int(state['step'])} (t={float(state['t']):.4f}) "
                    "in case this step cannot end; stopping at its end")
        except Exception as err:     # the stop at the step's end will try again
            said = f"{signal.Signals(signum).name}: could not write {self.path}: {err}"
        try:
            self.log(said, flush=True)
        except RuntimeError:         # the handler came inside a print of the same stream
            pass


# What numpy raises for a file that is not a whole .npz archive: a truncated one is a
# BadZipFile when opened, one with a damaged array a BadZipFile (bad CRC) or a zlib,
# EOF or reshape error when that array is read.
_UNREADABLE = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def _check_archive_magic(path) -> None:
    """Refuse a file that is neither a zip archive (an .npz) nor a .npy array by its
    first bytes: numpy takes anything else for a pickle, and its error advised loading
    the file unsafely with ``allow_pickle=True``."""
    try:
        with open(path, "rb") as f:
            start = f.read(6)
    except OSError:
        return      # missing, a folder, unreadable: np.load says so, as before
    if not start:
        raise ValueError(f"{path} is not a pfem-dolfinx checkpoint: it is empty")
    if not (start.startswith(b"PK") or start == b"\x93NUMPY"):
        raise ValueError(f"{path} is not a pfem-dolfinx checkpoint: it is not an .npz archive "
                         f"(it starts with {start!r})")


def _checkpoint(path) -> dict:
    """Every array of a checkpoint file, read, or a ``ValueError`` that says it is not one."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"a checkpoint path is a str or a path, got {type(path).__name__} {path!r}")
    _check_archive_magic(path)
    try:
        data = np.load(path)
    except FileNotFoundError:
        raise
    except _UNREADABLE as err:
        raise ValueError(f"{path} is not a pfem-dolfinx checkpoint (numpy could not read "
                         f"it: {err})") from None
    files = getattr(data, "files", None)      # None: a .npy array, not an archive
    if files is None:
        raise ValueError(f"{path} is not a pfem-dolfinx checkpoint: it has no {list(_CHECKPOINT_KEYS)}")
    with data:
        missing = [key for key in _CHECKPOINT_KEYS if key not in files]
        if missing:
            raise ValueError(f"{path} is not a pfem-dolfinx checkpoint: it has no {missing}")
        arrays = {}
        for key in files:
            try:
                arrays[key] = data[key]
            except _UNREADABLE as err:
                raise ValueError(f"{path} is not a pfem-dolfinx checkpoint: its array {key!r} "
                                 f"could not be read ({type(err).__name__}: {err}); the file is "
                                 "truncated or corrupt") from None
    return arrays


def _attempt(compute):
    """``(compute(), None)``, or ``(None, the error it raised)``."""
    try:
        return compute(), None
    except Exception as err:  # noqa: BLE001  handed to _publish, raised on every rank
        return None, err


def _run_on(comm, root: int, compute, share_value: bool = True):
    """``compute()`` on ``root`` only; its value on every rank (or on ``root`` only, None
    elsewhere), its error raised on every rank."""
    return _publish(comm, root, _attempt(compute) if comm.rank == root else None, share_value)


def _publish(comm, root: int, attempt, share_value: bool = True):
    """The value of ``root``'s attempt on every rank (or on ``root`` only); its error on
    every rank.

    Work done on one rank must fail on all of them: an error raised on that rank alone
    would leave the others waiting in the next collective for ever.
    """
    if not share_value:
        value, error = attempt if comm.rank == root else (None, None)
        failed = comm.bcast(None if error is None else f"{type(error).__name__}: {error}", root=root)
        if failed is not None:
            raise error if comm.rank == root else RuntimeError(f"on rank {root}: {failed}")
        return value
    value, error = comm.bcast(_picklable(attempt) if comm.rank == root else None, root=root)
    if error is not None:
        own = attempt[1] if comm.rank == root else None
        raise own if own is not None else error
    return value


def _agreed_columns(comm, attempt) -> dict:
    """The extractors' columns of this rank's ``attempt``: the first error of any rank
    raised on every rank, and a column whose values differ between ranks an error
    that names it (collective, one allgather).

    Every rank runs the extractors: one rank's error alone would leave the others
    waiting for ever in the next collective, and a column made from one rank's part
    of a dolfinx mesh (``assemble_scalar`` without the sum over the ranks, a probe
    that only its owner can evaluate) would put rank 0's part in the CSV.
    """
    columns, error = attempt
    gathered = comm.allgather((_portable(error), None if error is not None else columns))
    _raise_first(comm, [error for error, _ in gathered], error)
    every_rank = [given for _, given in gathered]
    # Over every rank's names: a column that rank 0 lacks is missing from the CSV too.
    names = list(dict.fromkeys(name for given in every_rank for name in given))
    differs = _first_difference([{name: given.get(name) for name in names} for given in every_rank],
                                same=_same_number)
    if differs:
        name = differs[0]
        values = ", ".join(f"rank {rank}: {given.get(name)!r}" for rank, given in enumerate(every_rank))
        raise ValueError(f"extractor column {name!r} differs between the ranks ({values}): the "
                         "CSV would hold rank 0's. Make it from the whole cloud (sim.cloud is "
                         "the same on every rank) or sum a rank's part over the ranks, e.g. "
                         "comm.allreduce(dolfinx.fem.assemble_scalar(form))")
    return columns


def _same_number(a, b) -> bool:
    """One extractor value and another alike: to 1e-9 relative, NaN equal to NaN, and
    None (a column a rank lacks) only to None."""
    if a is None or b is None:
        return a is b
    a, b = float(a), float(b)
    return a == b or (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-9)


def _portable(error):
    """An error as ``(type, message)`` for the other ranks (None for none): a type
    that cannot travel goes as a RuntimeError that names it."""
    if error is None:
        return None
    try:
        pickle.dumps(type(error))
        return type(error), str(error)
    except Exception:  # noqa: BLE001  a class made inside a function
        return RuntimeError, f"{type(error).__name__}: {error}"


def _raise_first(comm, errors: list, own) -> None:
    """Raise the error of the first rank in ``errors`` that has one, the same on
    every rank; with the ranks that raised it when not every rank did."""
    failed = [rank for rank, error in enumerate(errors) if error is not None]
    if not failed:
        return
    kind, message = errors[failed[0]]
    ranks = [rank for rank in failed if errors[rank] == errors[failed[0]]]
    if len(ranks) == comm.size and own is not None:
        raise own       # every rank's own: as on one rank, with its traceback
    if len(ranks) < comm.size:
        message = f"{message} (on rank(s) {ranks} of {comm.size})"
    try:
        shared = kind(message)
    except Exception:  # noqa: BLE001  a type that wants more than a message
        shared = RuntimeError(f"{kind.__name__}: {message}")
    raise shared from own


def _picklable(attempt):
    value, error = attempt
    if error is None:
        return value, None
    try:
        pickle.dumps(error)
        return None, error
    except Exception:  # noqa: BLE001  an error that cannot travel goes as its message
        return None, RuntimeError(f"{type(error).__name__}: {error}")


def _mesh_volume(cloud: ParticleCloud, shape) -> float:
    return float(np.abs(signed_measure(cloud.x, shape.cells)).sum())


def _volumes(cloud: ParticleCloud, shape) -> tuple[float, np.ndarray]:
    """Mesh volume and each fluid particle's share of it: of every cell, the same part
    to each of its fluid nodes (walls and bodies hold no water).

    So the fluid particles' shares add up to the mesh volume, and a particle that only
    touches a wall (a droplet grazing a rim, the tip of a surge on the floor) holds the
    whole of the cells it makes with the wall: when it flies off again, the mesh loses
    those cells and the particle carries their volume. With a (d+1)-th of each cell
    to every node, walls included, it carried a third of them and the rest was lost
    (a droplet over a rim left with 0.32 h^2 of its h^2).
    """
    cells = shape.cells
    measure = np.abs(signed_measure(cloud.x, cells))
    fluid = (cloud.kind == Kind.FLUID)[cells]
    holders = fluid.sum(axis=1, keepdims=True)
    # A cell without a fluid node (none is kept, but be safe) is shared by all.
    share = np.where(holders > 0, fluid / np.maximum(holders, 1), 1.0 / cells.shape[1])
    nodal = np.bincount(cells.ravel(), (share * measure[:, None]).ravel(), minlength=cloud.n)
    return float(measure.sum()), nodal


def _shape_fields(cloud: ParticleCloud, shape) -> dict:
    """Per particle, what this step's alpha shape made of it, for ParaView to threshold
    on: a node of the mesh (``in_mesh``), a fluid node of its free surface
    (``free_surface``), a fluid particle of no cell, flying (``flying``); and ``p``,
    atmospheric (0) on the particles in no cell.

    The cloud keeps a wall particle's last pressure when the water leaves it: it is the
    first iterate when the particle is a node again (a tank's corner, in and out of the
    mesh as its cocircular tie goes one way or the other; from 0, the remesh projection
    took the difference for divergence and the water at rest moved at 0.03 sqrt(g H)).
    Written as it is, that pressure showed on dry walls for the rest of a run (a
    dam-break tank's corner 1.07 kPa from t = 0.06 s on; a helper's audit).
    """
    n = cloud.n
    fields = {"in_mesh": np.zeros(n, dtype=bool), "free_surface": np.zeros(n, dtype=bool),
              "flying": np.zeros(n, dtype=bool)}
    if shape is not None:
        fields["in_mesh"][:] = shape.in_mesh
        fields["free_surface"][shape.free_surface] = True
        fields["flying"][shape.isolated] = True
    fields["p"] = np.where(fields["in_mesh"], cloud.p, 0.0)
    return fields


def _peak_over_neighbours(cloud: ParticleCloud, shape) -> float:
    """The largest fluid pressure over the largest pressure of that node's mesh
    neighbours (walls included): above 1 the peak stands alone, far above 1 it is a
    single-node spike; 0 when the fluid carries no positive pressure."""
    fluid = np.flatnonzero(cloud.kind == Kind.FLUID)
    if fluid.size == 0 or cloud.p[fluid].max() <= 0 or shape.cells.size == 0:
        return 0.0
    top = fluid[np.argmax(cloud.p[fluid])]
    around = np.setdiff1d(shape.cells[(shape.cells == top).any(axis=1)], [top])
    if around.size == 0:
        return 0.0
    highest = cloud.p[around].max()
    return float(cloud.p[top] / highest) if highest > 0 else math.inf


def _is_number(value) -> bool:
    """One real number or bool (numpy's too, or a 0-d array of one): a diagnostics value."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    return isinstance(value, (numbers.Real, np.bool_))


def _described(value) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    if isinstance(value, (str, bytes)):
        return f"a {type(value).__name__} {value!r}"
    if isinstance(value, (list, tuple)):
        return f"a {type(value).__name__} of {len(value)} entries"
    return f"a {type(value).__name__}"


def _is_count(value) -> bool:
    """An integer >= 0 (a number of steps; not a bool, not a float)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 0


def _history_bytes(history: list[dict]) -> np.ndarray:
    """The diagnostics rows as the zlib-compressed bytes of their JSON (floats
    round-trip exactly; numpy scalars an extractor returned become numbers). Each row
    repeats its column names, which compress away: 453 dam-break steps take 406 KB as
    text, 98 KB compressed."""
    text = json.dumps(history, default=lambda value: value.item() if hasattr(value, "item")
                      else str(value))
    return np.frombuffer(zlib.compress(text.encode(), 6), dtype=np.uint8)


_ORDER = "(comm, cloud, fluid, remesh, time_settings)"


def _check_set_up(comm, cloud, fluid, remesh, time_settings, extractors) -> None:
    """Every check of the arguments of :class:`Simulation`, failing on every rank together.

    A check that raised on one rank only (a cloud built on rank 0 alone, a NaN in one
    rank's copy) left the others waiting for ever in the comparison of the clouds. So
    each rank checks its own arguments, and one ``allgather`` of the outcomes decides:
    an argument's error first, then settings or a cloud that differ between ranks, then
    the checks of the cloud (then the same everywhere), each raised on every rank.
    """
    own = _attempt(lambda: _check_arguments(cloud, fluid, remesh, time_settings, extractors))[1]
    several = own is None and comm.size > 1
    digest = _cloud_digest(cloud) if several else None
    settings = _settings_fields(fluid, remesh, time_settings) if several else None
    later = None if own is not None else _attempt(
        lambda: _check_cloud(cloud, fluid or FluidSettings(), remesh or RemeshSettings()))[1]
    outcomes = comm.allgather((_portable(own), digest, settings, _portable(later)))
    _raise_first(comm, [outcome[0] for outcome in outcomes], own)
    _check_settings_agree([outcome[2] for outcome in outcomes])
    _check_same_on_every_rank([outcome[1] for outcome in outcomes])
    _raise_first(comm, [outcome[3] for outcome in outcomes], later)


def _settings_fields(fluid, remesh, time_settings) -> tuple:
    """Each settings object (its default for None) as ``(class name, ((field, repr),
    ...))``: what the ranks compare, exact for floats (repr round-trips)."""
    def shown(value):       # a dict's order is not a setting
        return repr(dict(sorted(value.items(), key=str)) if isinstance(value, dict) else value)

    return tuple((type(settings).__name__,
                  tuple((f.name, shown(getattr(settings, f.name))) for f in fields(settings)))
                 for settings in (fluid or FluidSettings(), remesh or RemeshSettings(),
                                  time_settings or TimeSettings()))


def _check_settings_agree(every_rank: list) -> None:
    """Raise on every rank when a settings object differs between ranks (given every
    rank's :func:`_settings_fields`; None on one rank).

    Each rank runs its own settings: a density computed from the rank (or from a file
    only rank 0 read) gave each rank its own matrices, and the solves hung or gave
    nonsense.
    """
    if every_rank[0] is None:
        return
    for k, (name, _) in enumerate(every_rank[0]):
        differs = _first_difference([dict(settings[k][1]) for settings in every_rank])
        if differs:
            field, ranks, other, value = differs
            raise ValueError(
                f"{name} differs between ranks: {field} is {other} on rank(s) {ranks} and "
                f"{value} on rank 0; every rank must make the same settings (compute a value "
                f"on rank 0 and broadcast it: comm.bcast(value, root=0))")


def _first_difference(every_rank: list[dict], same=operator.eq):
    """``(name, ranks, their value, rank 0's)`` of the first entry of rank 0's dict that
    another rank's differs in (the ranks where it does, by ``same``), or None when all
    agree."""
    for name, value in every_rank[0].items():
        ranks = [rank for rank, given in enumerate(every_rank) if not same(given[name], value)]
        if ranks:
            return name, ranks, every_rank[ranks[0]][name], value
    return None


def _check_arguments(cloud, fluid, remesh, time_settings, extractors) -> None:
    """The checks of one rank's arguments of :class:`Simulation` alone."""
    _check_types(cloud, fluid, remesh, time_settings)
    gdim = (fluid or FluidSettings()).gdim
    if cloud.gdim != gdim:
        example = "(0.0, -9.81)" if cloud.gdim == 2 else "(0.0, 0.0, -9.81)"
        raise ValueError(f"the cloud is {cloud.gdim}-D but gravity has {gdim} entries "
                         f"(FluidSettings' default is 2-D): give FluidSettings(gravity={example})")
    # Arrays changed in place since the cloud was made: a NaN velocity stops the set-up.
    cloud.check()
    _check_extractors(extractors)


def _check_extractors(extractors) -> None:
    """A list (or tuple) of callables: a single one, or None, failed as "not iterable"."""
    if not isinstance(extractors, (list, tuple)):
        name = getattr(extractors, "__name__", "")
        remedy = (f"write extractors=[{name if name.isidentifier() else 'f'}]" if callable(extractors)
                  else "leave it out, or give [], for none" if extractors is None
                  else "e.g. extractors=[front]")
        raise TypeError(f"Simulation: extractors must be a list of callables f(sim) -> dict, "
                        f"got {type(extractors).__name__}; {remedy}")
    if not all(callable(f) for f in extractors):
        raise TypeError("extractors must be callables f(sim) -> dict")


def _check_cloud(cloud: ParticleCloud, fluid: FluidSettings, remesh: RemeshSettings) -> None:
    """The checks of a cloud a run can start from (the same on every rank)."""
    if not (cloud.kind == Kind.FLUID).any():
        raise ValueError("the cloud has no fluid particles: nothing to simulate")
    fluid.check_materials(cloud.kind, cloud.material)
    _check_nothing_behind_walls(cloud, fluid.gravity)
    _check_walls_face_some_fluid(cloud)
    _check_nothing_beside_every_wall(cloud, fluid.gravity)
    _check_nothing_against_walls(cloud, remesh)
    _check_spacing_is_h(cloud, remesh)
    _check_walls_as_fine_as_fluid(cloud, remesh)
    if remesh.refines_near_walls() and cloud.gdim == 3:
        # Measured: a 3-D tank at rest with wall_refinement=0.5 had its floor pressure
        # at 0.45 rho g H after 20 steps, moved at 0.39 sqrt(g H) and retried 5 steps.
        raise ValueError("RemeshSettings.wall_refinement < 1 works in 2-D only: in 3-D "
                         "a tank at rest with it did not stay at rest")


def _check_types(cloud, fluid, remesh, time_settings) -> None:
    """A ``TypeError`` that names the argument of :class:`Simulation` given in the
    wrong place (settings passed positionally in another order, a list for a cloud):
    otherwise it fails later as an attribute error deep in the set-up."""
    if cloud is None:
        raise TypeError("Simulation: cloud must be a ParticleCloud, got NoneType; build it on "
                        "every rank, or on rank 0 and broadcast it: cloud = comm.bcast(cloud, "
                        "root=0)")
    expected = (("cloud", cloud, ParticleCloud, False),
                ("fluid", fluid, FluidSettings, True), ("remesh", remesh, RemeshSettings, True),
                ("time_settings", time_settings, TimeSettings, True))
    for name, value, kind, optional in expected:
        if not (isinstance(value, kind) or (optional and value is None)):
            raise TypeError(f"Simulation: {name} must be a {kind.__name__}"
                            f"{' or None' if optional else ''}, got {type(value).__name__}; the "
                            f"order is {_ORDER}")


def _csv_header(path: Path) -> list[str] | None:
    """The column names of a diagnostics CSV, None when it is absent or empty."""
    if not path.exists():
        return None
    with open(path, newline="") as f:
        return next(csv.reader(f), None)


def _check_columns(path: Path, row: dict, columns: list[str]) -> None:
    """Raise a ``ValueError`` naming the columns of ``row`` that the CSV's header lacks
    and those it has that ``row`` lacks; nothing is written then."""
    new = [name for name in row if name not in columns]
    missing = [name for name in columns if name not in row]
    if new or missing:
        raise ValueError(
            f"step {row.get('step')}: the diagnostics columns differ from the header of "
            f"{path}: new {new}, missing {missing}; every step must give the same columns "
            "(each extractor the same keys, and a run continued from a checkpoint the "
            "extractors of the run that wrote the CSV), or write to another folder or name")


def _keep_rows_up_to(path: Path, step: int) -> None:
    """Drop the rows of a diagnostics CSV after ``step`` (rewritten atomically): a run
    continued from a checkpoint computes them again."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    column = rows[0].index("step") if "step" in rows[0] else 0

    def before(row) -> bool:
        # A row cut short by a kill while it was appended (the last one) is dropped,
        # also where what is left of its step number would pass for an earlier step.
        try:
            return len(row) == len(rows[0]) and int(float(row[column])) <= step
        except ValueError:
            return False

    kept = [rows[0]] + [r for r in rows[1:] if before(r)]
    if len(kept) < len(rows):
        buffer = _io.StringIO()
        csv.writer(buffer, lineterminator="\r\n").writerows(kept)
        io.atomic_write(path, buffer.getvalue().encode())


def _check_run_agrees(comm, t_end, max_steps, progress_every, checkpoint_every,
                      checkpoint_path) -> None:
    """:func:`_check_run_arguments` on every rank, and the arguments that decide how
    many steps and checkpoints the ranks make the same on every rank, with one
    ``allgather``: a t_end computed on each rank (or wrong on one) had the ranks run
    different numbers of steps, and the others waited for ever in the next one."""
    own = _attempt(lambda: _check_run_arguments(t_end, max_steps, progress_every,
                                                checkpoint_every, checkpoint_path))[1]
    decides = None if own is not None else {
        # As Python numbers: numpy 2's repr tells np.float64(0.3) from 0.3.
        name: repr(value) for name, value in (
            ("t_end", float(t_end)), ("max_steps", None if max_steps is None else int(max_steps)),
            ("checkpoint_every", int(checkpoint_every)),
            ("checkpoint_path", None if checkpoint_path is None else os.fspath(checkpoint_path)))}
    outcomes = comm.allgather((_portable(own), decides))
    _raise_first(comm, [outcome[0] for outcome in outcomes], own)
    differs = _first_difference([outcome[1] for outcome in outcomes])
    if differs:
        name, ranks, other, value = differs
        raise ValueError(f"Simulation.run: {name} differs between ranks: {other} on rank(s) "
                         f"{ranks} and {value} on rank 0; call run with the same arguments "
                         f"on every rank")


def _check_run_arguments(t_end, max_steps, progress_every, checkpoint_every,
                         checkpoint_path) -> None:
    """Raise a ``ValueError`` naming the argument of :meth:`Simulation.run` that is wrong."""
    if not (isinstance(t_end, (int, float, np.integer, np.floating)) and not math.isnan(t_end)):
        raise ValueError(f"Simulation.run: t_end must be a number, got {t_end!r}")
    if max_steps is not None and not _is_count(max_steps):
        raise ValueError(f"Simulation.run: max_steps must be None or an integer >= 0, got {max_steps!r}")
    if math.isinf(t_end) and t_end > 0 and max_steps is None:
        raise ValueError("Simulation.run: t_end = inf needs max_steps (the run would never end)")
    for name, value in (("progress_every", progress_every), ("checkpoint_every", checkpoint_every)):
        if not _is_count(value):
            raise ValueError(f"Simulation.run: {name} must be an integer >= 0, got {value!r}")
    if checkpoint_every and checkpoint_path is None:
        # Otherwise the checkpoints the user asked for would silently not be written.
        raise ValueError(f"Simulation.run: checkpoint_every={checkpoint_every} needs a checkpoint_path")
    # The first checkpoint is written after a step at the earliest: a bad path must
    # not wait for it.
    if checkpoint_path is not None and not isinstance(checkpoint_path, (str, os.PathLike)):
        raise ValueError(f"Simulation.run: checkpoint_path must be a str or a path, got "
                         f"{checkpoint_path!r} ({type(checkpoint_path).__name__})")
    if checkpoint_path is not None and not os.fspath(checkpoint_path):
        raise ValueError("Simulation.run: checkpoint_path is empty; give the file to write, "
                         "e.g. 'run.npz'")


def _prepare_checkpoint_file(path) -> None:
    """:func:`_check_checkpoint_file`, then remove the temporary files of ``path`` that
    a run killed while writing it left (each as large as a checkpoint)."""
    _check_checkpoint_file(path)
    io.remove_temporaries(Path(path).parent, Path(path).name)


def _check_checkpoint_file(path) -> None:
    """Raise when ``path`` is an existing folder (the rename into it failed after step 1)
    or lies inside a file (making its folder failed at the first checkpoint)."""
    if Path(path).is_dir():
        raise ValueError(f"Simulation.run: checkpoint_path {str(path)!r} is a folder; give the "
                         f"file to write, e.g. {str(Path(path) / 'run.npz')!r}")
    blocker = cli.file_in_the_way(Path(path))
    if blocker is not None:
        raise ValueError(f"Simulation.run: checkpoint_path {str(path)!r} lies inside "
                         f"{str(blocker)!r}, which is a file, not a folder")


def _nearest_distance(cloud: ParticleCloud, nodes: np.ndarray) -> np.ndarray:
    """h_i^min of Eq. (33): distance to the closest other node of the mesh (h elsewhere).

    ``nodes`` are the particles that are nodes of the mesh.
    """
    h_min = cloud.h.copy()
    if nodes.size > 1:
        distance, _ = scipy.spatial.cKDTree(cloud.x[nodes]).query(cloud.x[nodes], k=2)
        h_min[nodes] = distance[:, 1]
    return h_min


def _keep_wall_velocity(cloud: ParticleCloud, which: np.ndarray) -> None:
    """Cut the velocity of the wall particles ``which`` to its part along their wall
    normal, the part a slip wall prescribes: the tangential part is the slip the solve
    (or :func:`_held_slip_velocity`) gave them, which only holds for the step it was
    given for."""
    which = np.flatnonzero(which)
    if which.size:
        cloud.v[which] = normal_part(cloud.v[which], cloud.normal[which])


def _slip_state(cloud: ParticleCloud, shape):
    """The slip normals of this step (:func:`_slip_normals`) and the slip particles
    whose velocity is set from the water before it: ``(indices, velocities)`` of the
    held ones (:func:`_held_slip_velocity`) and of the newly wetted ones
    (:func:`_newly_wetted_slip_velocity`), or None. (None, None) without slip walls."""
    if not cloud.slip.any():
        return None, None
    normals = _slip_normals(cloud, shape)
    parts = [part for part in (_held_slip_velocity(cloud, shape, normals),
                               _newly_wetted_slip_velocity(cloud, shape, normals))
             if part is not None]
    if not parts:
        return normals, None
    return normals, (np.concatenate([i for i, _ in parts]), np.concatenate([u for _, u in parts]))


def _newly_wetted_slip_velocity(cloud: ParticleCloud, shape, normals):
    """The slip nodes the water wets anew and the velocity they start from.

    A slip particle out of the mesh keeps only the wall's velocity, along its normal
    (:func:`_keep_wall_velocity`). Wetted again, that rest was its v^n: the water that
    reached it met a node at rest along the wall, held back by the inertia of its
    patch. A block translating at 1 m/s over a slip floor without gravity (p = 0 is
    exact) had p_max 381 Pa at step 1 and v_x in [0.78, 1.19] U after 100 steps. Such
    a node, slipping this step and with no velocity along the wall, starts from its
    fluid neighbours' mean along it, as a held one does. (Any slipping node at rest
    along the wall is taken, every node of water at rest at step 1 too: its
    neighbours' mean is rest as well.)

    Returns:
        ``(indices, velocities)``, or None when there is no such node.
    """
    if normals is None:
        return None
    nodes = np.flatnonzero(shape.in_mesh & normals.any(axis=1))
    v = cloud.v[nodes]
    along = v - normal_part(v, cloud.normal[nodes])
    # Cut to the normal, the velocity along the wall is rounding of |v| at most.
    nodes = nodes[np.linalg.norm(along, axis=1) <= 1e-12 * np.linalg.norm(v, axis=1)]
    if nodes.size == 0:
        return None
    return nodes, _wetting_water_velocity(cloud, shape.cells, nodes)


def _wetting_water_velocity(cloud: ParticleCloud, cells: np.ndarray, nodes: np.ndarray):
    """At the wall particles ``nodes``, the mean velocity along the wall of the fluid
    particles that share a cell with each (zero for none), and their own across it."""
    is_node = np.zeros(cloud.n, dtype=bool)
    is_node[nodes] = True
    wall, water = waterline.wetting_pairs(cells, is_node, cloud.kind == Kind.FLUID)
    total = np.zeros((cloud.n, cloud.gdim))
    np.add.at(total, wall, cloud.v[water])
    count = np.bincount(wall, minlength=cloud.n)[nodes]
    mean = total[nodes] / np.maximum(count, 1)[:, None]
    normal = cloud.normal[nodes]
    return mean - normal_part(mean, normal) + normal_part(cloud.v[nodes], normal)


def _held_slip_velocity(cloud: ParticleCloud, shape, normals):
    """The slip particles of this step's mesh held for the step and the velocity they
    are held at.

    A slip node is held (prescribed, not solved) where slipping has no meaning this step
    (:func:`_slip_normals`): dry, wetted only by the free surface (above the waterline
    or under a film one particle thick), where it holds an extrapolated pressure, not a
    solved one; or where the alpha shape cuts across the wall, whose pressure would push
    it along the wall. Left to slip, a dry node's velocity along the wall was driven by
    that pressure alone, and it pumped the contact line: a sloshing slip tank (0.6 x
    0.4 m, 0.18 m deep, h = 0.012 m) gained energy every period, 93.5 to 99.1 J in
    4.6 s. Held at rest, it is a no-slip point on a frictionless wall: a dry one at
    the ends of water sliding on a slip incline took 3.5 % of its momentum in 20 steps;
    cut nodes at a 3-D tank's edge, with a block of water passing them at 1 m/s 2 h from
    the side walls, made p_max 952 Pa in 20 steps (exact: 0). It moves with
    the water that wets it: the mean velocity of its fluid neighbours, along the wall
    (the node's own, the wall's normal velocity, across it).

    Args:
        normals: this step's slip normals, zero rows where not slipping (None: none).

    Returns:
        ``(indices, velocities)``, or None when there is no held slip particle.
    """
    held = shape.in_mesh & cloud.slip & (cloud.kind != Kind.FLUID)
    if normals is not None:
        held &= ~normals.any(axis=1)
    held = np.flatnonzero(held)
    if held.size == 0 or shape.cells.size == 0:
        return None
    return held, _wetting_water_velocity(cloud, shape.cells, held)


def _slip_normals(cloud: ParticleCloud, shape):
    """Normals of the slip particles free to slip this step, zero rows elsewhere.

    A wall node slips along its wall. Where the alpha shape cuts across the wall
    instead (a boundary facet of wall nodes that does not lie on the wall, as at a
    corner, whose all-wall cell is dropped), the pressure on that cut would push the
    node along the wall: such nodes are held for the step.

    So are the dry ones, wetted only by the free surface (above the waterline, in the
    contact cells of :mod:`~pfem_dolfinx.waterline`): their pressure is held, not
    solved, and a slip velocity solved there has no water to belong to. Held nodes
    move with the water that wets them (:func:`_held_slip_velocity`).
    """
    normals = np.zeros_like(cloud.normal)
    slipping, slip_normal = slip_normals(cloud)
    normals[slipping] = slip_normal
    facets = shape.boundary_facets
    facets = facets[(cloud.kind[facets] != Kind.FLUID).all(axis=1)]
    if facets.size:
        unit = facet_normals(cloud.x, facets)
        unit /= np.linalg.norm(unit, axis=1)[:, None]
        for k in range(facets.shape[1]):
            nodes = facets[:, k]
            across = ~on_the_wall(unit, normals[nodes])
            normals[nodes[across & cloud.slip[nodes]]] = 0.0
    dry = np.asarray(shape.atmospheric, dtype=np.int64)
    normals[dry[cloud.kind[dry] != Kind.FLUID]] = 0.0
    return normals if normals.any() else None


def _cloud_digest(cloud: ParticleCloud) -> str:
    digest = hashlib.sha1()
    for name, array in cloud.as_dict().items():
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def _check_same_on_every_rank(digests: list) -> None:
    """Raise on every rank when the replicated cloud differs between ranks (given every
    rank's digest of it).

    Rank 0 triangulates its copy and every rank hands its share of the coordinates
    to dolfinx, so clouds that differ (a jitter drawn without a fixed seed) would give
    a mesh of mixed coordinates, not an error.
    """
    differ = [rank for rank, d in enumerate(digests) if d != digests[0]]
    if differ:
        raise ValueError(
            f"the particle cloud on rank(s) {differ} differs from rank 0's: every rank must "
            "build the same cloud (e.g. give the jitter a fixed seed), or build it on rank 0 "
            "and broadcast it")


def _down(gravity):
    """The direction of gravity for the below-every-wall test, None without gravity
    (the test then takes minus the last axis)."""
    g = np.asarray(gravity, dtype=float)
    return g if g.any() else None


def _check_nothing_behind_walls(cloud: ParticleCloud, gravity) -> None:
    """Raise when the starting cloud has fluid inside or behind a wall.

    During a run such particles are counted as escaped and removed (a splash through a
    wall's gap); in the cloud a run starts from they are a set-up mistake, and removing
    them would silently take water the user asked for.
    """
    behind = behind_wall(cloud, down=_down(gravity))
    remedy = "move them to the fluid side of the walls or leave them out"
    turned = _walls_turned_away(cloud, behind, gravity) if behind.any() else []
    away = f"the normals of wall body {', '.join(str(b) for b in turned)} point away from this fluid"
    if turned and cloud.gdim == 3:
        remedy = (f"{away}: turn them round (ParticleCloud.normal points into the fluid; "
                  "geometry.tank makes them so)")
    elif turned:
        # A polyline walked the wrong way has its normals pointing away from the fluid
        # (and its extra layers laid on the fluid's side): the error said only that the
        # fluid was behind a wall.
        remedy = (f"{away} (and its extra layers lie on the fluid's side): walk its "
                  "geometry.wall polyline the other way, with the fluid on the left of travel "
                  "(a tank down its left wall, along the floor, up its right wall; a closed "
                  "obstacle clockwise, a closed container counter-clockwise)")
    _refuse_fluid(cloud, behind, "inside or behind a wall or below every wall (on the side "
                  "its normals do not point to)", remedy)


def _check_walls_face_some_fluid(cloud: ParticleCloud) -> None:
    """Warn about a wall body that every fluid particle lies behind.

    The fluid is judged against the nearest particle of that body with a normal, however
    far: an obstacle walked counter-clockwise, away from the water at the start, passed
    every check, and when the surge reached it its water was removed as escaped (84 %
    of it in a helper's run, while the progress line's drift, which counts the escaped
    water back, said -0.5 %). A warning, not an error: a container the water reaches
    later (a second tank it pours into) has all of it behind its walls too.
    """
    fluid = np.flatnonzero(cloud.kind == Kind.FLUID)
    surface = surface_particles(cloud)
    if fluid.size == 0 or surface.size == 0:
        return
    for body in np.unique(cloud.body[surface]):
        own = surface[cloud.body[surface] == body]
        _, k = scipy.spatial.cKDTree(cloud.x[own]).query(cloud.x[fluid])
        wall = own[k]
        side = np.einsum("ij,ij->i", cloud.x[fluid] - cloud.x[wall], cloud.normal[wall])
        if (side < -0.25 * cloud.h[wall]).all():
            warnings.warn(
                f"all {fluid.size} fluid particles lie behind wall body {int(body)}: its "
                "normals point away from the water. If it is an obstacle, walk its "
                "geometry.wall polyline clockwise (the fluid on the left of travel; a "
                "closed container counter-clockwise), or the water that reaches it is "
                "removed as escaped; if it is a container the water reaches later, this "
                "is expected", TurnedWallWarning, stacklevel=7)


def _walls_turned_away(cloud: ParticleCloud, behind: np.ndarray, gravity) -> list[int]:
    """The wall bodies whose normals, turned round, would leave no fluid particle behind
    them (where the starting fluid is behind them): walls walked the wrong way.

    Water truly inside an obstacle is not one: turned round, the obstacle's normals put
    the water around it behind it instead."""
    _, under = surface_depth(cloud)
    judged = under[behind & (under >= 0)]
    turned = []
    for body in np.unique(cloud.body[judged]):
        flipped = cloud.copy()
        own = (cloud.kind == Kind.WALL) & (cloud.body == body)
        flipped.normal[own] *= -1.0
        depth = surface_depth(flipped)
        still = behind_wall(flipped, down=_down(gravity), depth=depth)
        # Judged behind this body's particles; -1 (in front of every wall particle,
        # below every wall) is no one's: taken as particle 0, it was this body's when
        # the wall came first in the cloud, and a drop below every wall then hid it.
        judged_here = (depth[1] >= 0) & (cloud.body[np.maximum(depth[1], 0)] == body)
        if not still[judged_here].any() and still.sum() < behind.sum():
            turned.append(int(body))
    return turned


def _check_nothing_beside_every_wall(cloud: ParticleCloud, gravity) -> None:
    """Raise when fluid starts beside every wall, where it would fall past them all.

    The walls' extent across gravity (every direction without gravity), widened by
    two of their spacings, holds the fluid of any container; above it is open, so
    water may start over the tank and fall in. Fluid outside it is a set-up mistake
    (a wrong unit or offset), which the run would only find once that water had
    fallen below the lowest wall and was removed as escaped.
    """
    _refuse_fluid(cloud, beside_every_wall(cloud, gravity), "beside every wall",
                  "across gravity they lie beyond the walls' extent, so they would fall past "
                  "them all; check their units and offset")


def _check_nothing_against_walls(cloud: ParticleCloud, remesh: RemeshSettings) -> None:
    """Raise when fluid starts nearer a wall than the cloud's health lets it stay.

    The first step would remove it, and with it the water the user placed there: a box
    of fluid started a quarter spacing off the floor lost 11 of its 36 particles, 4.5 %
    of its volume. Asked of :func:`cloud_health.removals` itself, with the merging of
    fluid pairs off, so that the rule is the one the step applies.
    """
    walls_only = replace(remesh, remove_distance=0.0)
    near = np.zeros(cloud.n, dtype=bool)
    near[cloud_health.removals(cloud, walls_only, np.zeros(cloud.n, dtype=bool))] = True
    wall_distance = remesh.cloud_health(cloud.gdim)[1]
    _refuse_fluid(cloud, near, f"closer to a wall than wall_distance = {wall_distance:g} h",
                  "the first step would remove them with their water; start the fluid at "
                  "least that far from the walls (a lattice h from them, as geometry.box "
                  "and geometry.tank make it)")


# Above this share of the fluid in no cell of the first alpha shape, the set-up is said.
SPRAY_FRACTION = 0.5


def _warn_if_spray(cloud: ParticleCloud, in_no_cell: np.ndarray, alpha: float) -> None:
    """Warn when most of the fluid starts in no cell of the alpha shape, spaced as its h.

    An alpha the settings allow can be too small for the cloud: on a square lattice of
    spacing h every cell's circumradius is h / sqrt(2), so with alpha 0.5-0.70 the
    alpha shape kept almost none and the column fell as loose particles with p = 0,
    without a word (a helper's audit: 89 of 100 isolated, the volume 8.6 % off in 5
    steps). A spray is a state a run may start from, hence a warning; a fluid spaced
    wider than 2 alpha h is said by the spacing check instead (its own words).
    """
    fluid = cloud.kind == Kind.FLUID
    total = int(fluid.sum())
    alone = int((fluid & in_no_cell).sum())
    if total <= cloud.gdim + 1 or alone <= SPRAY_FRACTION * total:
        return
    if _spacing_ratio(cloud, np.flatnonzero(fluid)) > 2.0 * alpha:
        return
    warnings.warn(
        f"{alone} of the {total} fluid particles are in no cell of the first alpha shape "
        f"(alpha = {alpha:g}): they start as spray, flying with p = 0. On a square "
        f"lattice of spacing h a cell's circumradius is h / sqrt(2), so alpha must be "
        f"above 0.71 there (the paper uses 1.2-1.5; RemeshSettings(alpha=1.4))",
        SparseFluidWarning, stacklevel=4)


def _spacing_ratio(cloud: ParticleCloud, fluid: np.ndarray) -> float:
    """The median over the ``fluid`` particles of their nearest distance (to any
    particle) in units of their h: 1 for a lattice at spacing h."""
    distance = scipy.spatial.cKDTree(cloud.x).query(cloud.x[fluid], k=2)[0][:, 1]
    return float(np.median(distance / cloud.h[fluid]))


def _check_spacing_is_h(cloud: ParticleCloud, remesh: RemeshSettings) -> None:
    """Raise when the fluid's spacing is far from its h (a unit slip, h of another cloud).

    h sets every distance of the method. Ten times too large, the first step merges
    the fluid away and says only that no fluid is left: an error. Ten times too small,
    no simplex passes the alpha shape and the water falls as loose particles with
    p = 0: a warning, as a spray of droplets is a state a run may start from. The
    bounds are wide, for gross mistakes only: the median nearest distance within
    [remove_distance / 2, 2 alpha] times h (a lattice at spacing h gives 1). Below
    ``DENSE_FLUID_RATIO`` but within them, a warning too.
    """
    fluid = np.flatnonzero(cloud.kind == Kind.FLUID)
    if fluid.size <= cloud.gdim:      # a droplet of a few particles has no spacing to judge
        return
    ratio = _spacing_ratio(cloud, fluid)
    low, high = 0.5 * remesh.cloud_health(cloud.gdim)[0], 2.0 * remesh.alpha
    # "below" / "above" in words: 0.0996 printed to 3 digits read "0.1 ..., outside
    # [0.1, 2.8]" (a helper's audit).
    side = f"below {low:g}" if ratio < low else f"above {high:g}"
    measured = (f"the fluid particles' median nearest distance is {ratio:.4g} times their h "
                f"(h = {np.median(cloud.h[fluid]):.4g})")
    said = (f"{measured}, {side} (the bounds are [{low:g}, {high:g}]): "
            "h is the particle spacing (geometry.box(..., h) makes both)")
    if ratio < low:
        raise ValueError(said + "; with this h the first step would merge most of them")
    if ratio < DENSE_FLUID_RATIO:
        warnings.warn(f"{measured}, below {DENSE_FLUID_RATIO:g}: the cloud is denser than h "
                      "says (nodes of a second-order mesh, or h of another cloud); the alpha shape, the "
                      "merging and the insertion all measure in h, and water at rest does "
                      "not stay at rest", DenseFluidWarning, stacklevel=7)
    if ratio > high:
        warnings.warn(said + "; with this h no cell passes the alpha shape and the fluid "
                      "flies as spray", SparseFluidWarning, stacklevel=7)   # as CoarseWallWarning


# Walls spaced more than this many fluid h apart are said. At twice the fluid's h a
# collapsing column's volume changed by up to 0.56 % in one remesh against 0.19-0.39 %
# with walls at its h (900 particles, h = 0.01 m, 150-450 steps; largest drift 0.27 %
# against 0.22 %), and by 8.5 % once in a 91-particle one (1.4 % with walls at h).
_COARSE_WALL = 1.5


def _check_walls_as_fine_as_fluid(cloud: ParticleCloud, remesh: RemeshSettings) -> None:
    """Warn when the wall particles are much farther apart than the fluid's h.

    The fluid meets a wall through cells on the wall's facets: on facets 2 h long they
    are larger, and the water's volume jumps as they come and go (the same with the
    walls' h attribute at the fluid's h, so it is the spacing; walls made at 2 h also
    have the alpha shape pass their cells up to 2.3 h, by the nodes' mean h). Finer
    walls are fine. With the wall
    refinement the walls carry the spacing and the fluid by them has
    ``wall_refinement`` times theirs, by design: the bound is that much wider (fluid
    started at h / 2 in a tank at h with 0.5 was told to make the walls at h / 2, which
    would halve the refined spacing; its volume moved by 0.8 % in 40 steps).
    """
    walls = np.flatnonzero(cloud.kind == Kind.WALL)
    fluid = cloud.kind == Kind.FLUID
    if walls.size < 2 or not fluid.any():
        return
    spacing = float(np.median(_nearest_distance(cloud, walls)[walls]))
    h = float(np.median(cloud.h[fluid]))
    if spacing > _COARSE_WALL * h / remesh.wall_refinement:
        warnings.warn(
            f"the wall particles are {spacing:.4g} apart (median nearest distance), "
            f"{spacing / h:.3g} times the fluid's h = {h:.4g}: the cells between water "
            "and wall are then larger, and the volume jumps as they come and go (at "
            "twice h by up to 3 times as much a remesh as with walls at h); make the "
            "walls with the fluid's h (geometry.tank(size, h))",
            # The caller of Simulation(...): past _check_cloud, the lambda, _attempt,
            # _check_set_up and __init__ (4 named _attempt's line in simulation.py).
            CoarseWallWarning, stacklevel=7)


def _refuse_fluid(cloud: ParticleCloud, mask: np.ndarray, where: str, remedy: str) -> None:
    """A ``ValueError`` with the count of the particles ``mask`` flags and the first one."""
    flagged = np.flatnonzero(mask)
    if flagged.size:
        first = flagged[0]
        raise ValueError(
            f"{flagged.size} fluid particle(s) start {where}, e.g. particle {first} at "
            f"{np.round(cloud.x[first], 6).tolist()}: {remedy}")


def _pressure_references(cloud: ParticleCloud, shape, up) -> np.ndarray:
    """The nodes where p = 0: the atmospheric ones, and one in each piece without any.

    A piece of the mesh with no free surface (water shut in by walls, or a particle
    that got between the two layers of a wall) has its pressure fixed only up to a
    constant, and the pressure matrix is singular there: CG and GMRES break down. Its
    highest node is taken as the reference.
    """
    cells = shape.cells
    if cells.size == 0:
        return shape.atmospheric
    k = cells.shape[1]
    graph = scipy.sparse.csr_matrix(
        (np.ones(cells.size - len(cells)), (np.repeat(cells[:, 0], k - 1), cells[:, 1:].ravel())),
        shape=(cloud.n, cloud.n))
    piece = scipy.sparse.csgraph.connected_components(graph, directed=False)[1]
    bare = np.setdiff1d(piece[cells[:, 0]], piece[shape.atmospheric])
    if bare.size == 0:
        return shape.atmospheric
    nodes = np.unique(cells)
    nodes = nodes[np.isin(piece[nodes], bare)]
    height = cloud.x[nodes] @ (np.zeros(cloud.gdim) if up is None else up)
    order = np.lexsort((-height, piece[nodes]))          # by piece, highest first
    sorted_piece = piece[nodes][order]
    highest = nodes[order[np.r_[True, sorted_piece[1:] != sorted_piece[:-1]]]]
    return np.union1d(shape.atmospheric, highest)
