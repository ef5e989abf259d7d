"""The particle cloud: the only state that lives from one PFEM time step to the next.

Every node of the method is a material particle (Section 2 of Oñate et al. 2008). The
cloud is a structure of numpy arrays; meshes, spaces and matrices are rebuilt from it
every step. It is replicated on every MPI rank, and every change to it is made the same
way on every rank, so the ranks never disagree about a particle.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

__all__ = ["Kind", "ParticleCloud"]


class Kind(IntEnum):
    """What a particle is made of."""

    FLUID = 0
    WALL = 1
    RIGID = 2
    BED = 3


_FIELDS = ("x", "v", "p", "kind", "body", "h", "mass", "work", "normal", "slip", "material")

# How far from 1 the length of a wall normal may be: normals are made by the geometry
# functions or the user, and a silently rescaled wrong normal would prescribe a wrong
# slip direction, so a bad one is an error rather than normalised here.
_UNIT_TOLERANCE = 1e-6


def _integers(name: str, value, dtype=np.int32) -> np.ndarray:
    """``value`` as integers of ``dtype``; a float that is not a whole number is refused,
    not rounded, and a value ``dtype`` cannot hold is refused, not wrapped round (a
    body id of 2**32 became 0, merged with the tank's body 0)."""
    value = np.asarray(value)
    whole = value.dtype.kind in "iu" or (value.dtype.kind == "f" and np.isfinite(value).all()
                                         and (value == np.round(value)).all())
    if not whole:
        raise ValueError(f"{name} must be integers, got {value.dtype} values "
                         f"{np.ravel(value)[:5].tolist()}")
    limits = np.iinfo(dtype)
    outside = np.flatnonzero((np.ravel(value) < limits.min) | (np.ravel(value) > limits.max))
    if outside.size:
        i = int(outside[0])
        raise ValueError(f"{name} must be in [{limits.min}, {limits.max}] (it is kept as "
                         f"{np.dtype(dtype).name}), got {np.ravel(value)[i]} at entry {i}")
    return value.astype(dtype)


def _check_kinds(kind: np.ndarray) -> None:
    known = np.isin(kind, [k.value for k in Kind])
    if not np.all(known):
        raise ValueError(f"unknown particle kind {np.ravel(kind)[~np.ravel(known)][0]}; "
                         "use pfem_dolfinx.Kind")


def _kinds(value) -> np.ndarray:
    """``value`` as kinds: integers that name a :class:`Kind` (256 wrapped round to
    FLUID in int8, 1.5 was cut to WALL)."""
    kind = _integers("kind", value, np.int64)
    _check_kinds(kind)
    return kind.astype(np.int8)


def _reals(name: str, value) -> np.ndarray:
    """``value`` as float64, or a ``ValueError`` naming the field: a string was a numpy
    conversion error, None a NaN, a bool is not a number here."""
    array = np.asarray(value)
    if array.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be real numbers, got {array.dtype} values "
                         f"{np.ravel(array)[:5].tolist()}")
    return array.astype(np.float64, copy=False)


def _flags(value) -> np.ndarray:
    """``value`` as bools: True or False (or 1 and 0), not any number (0.5 was True)."""
    array = np.asarray(value)
    if array.dtype.kind != "b" and not (array.dtype.kind in "iuf" and np.isin(array, (0, 1)).all()):
        raise ValueError(f"slip must be True or False, got {array.dtype} values "
                         f"{np.ravel(array)[:5].tolist()}")
    return array.astype(np.bool_, copy=False)


# Each field as its array: its values converted and checked, whatever its shape.
_TYPED = {name: (lambda value, name=name: _reals(name, value))
          for name in ("x", "v", "p", "h", "mass", "work", "normal")}
_TYPED.update(kind=_kinds, body=lambda value: _integers("body", value),
              material=lambda value: _integers("material", value), slip=_flags)
_VECTORS = ("x", "v", "normal")
_ZERO_BY_DEFAULT = ("v", "p", "mass", "work", "normal")


def _finite(name: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array)
    if bad.any():
        rows = np.unique(np.nonzero(bad)[0])
        raise ValueError(
            f"{name} has {rows.size} non-finite (NaN or infinite) entries, "
            f"first at particle(s) {rows[:5].tolist()}"
        )


def _check_values(name: str, array: np.ndarray) -> None:
    """Raise a ``ValueError`` naming the first bad entry of one field (its shape and
    type are right); what needs two fields, slip and normal, is :meth:`ParticleCloud.check`'s."""
    if array.dtype.kind == "f":
        _finite(name, array)
    if name == "h" and array.size and not (array > 0).all():
        bad = np.nonzero(~(array > 0))[0]
        raise ValueError(f"h must be positive, got {array[bad[0]]} at particle {bad[0]}")
    if name == "kind":
        _check_kinds(array)
    if name == "mass" and (array < 0).any():
        raise ValueError("mass must be non-negative")
    if name == "material" and (array < 0).any():
        i = int(np.flatnonzero(array < 0)[0])
        raise ValueError(f"material must be >= 0, got {array[i]} at particle {i}")
    if name == "normal":
        length = np.linalg.norm(array, axis=1)
        bad = array.any(axis=1) & (np.abs(length - 1.0) > _UNIT_TOLERANCE)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"normal of particle {i} has length {length[i]:.9g}; a normal must be zero "
                f"(unknown) or of unit length (within {_UNIT_TOLERANCE:g})"
            )


class ParticleCloud:
    """Positions and state of every particle, as numpy arrays of one length.

    Args:
        x: ``(n, gdim)`` positions, gdim 2 or 3.
        h: particle spacing, a scalar or one value per particle; the alpha shape measures
            simplices against it, so it must be positive.
        v: ``(n, gdim)`` velocities (zero by default).
        p: ``(n,)`` pressures (zero by default).
        kind: :class:`Kind` per particle, or one kind for all (fluid by default).
        body: body (or wall) id per particle, -1 for none; particles of one wall or one
            body share an id so that a simplex made only of them can be recognised.
            ``kind``, ``body`` and ``material`` must be whole numbers that their int8
            and int32 arrays hold: a fraction, a NaN or an overflow is refused.
        mass: ``(n,)`` masses (zero by default; the solver that knows the density sets them).
        work: ``(n,)`` accumulated frictional work (for erosion, Eq. 34).
        normal: ``(n, gdim)`` unit normal of the wall surface at a wall particle,
            pointing into the fluid side; zero for other particles and where unknown
            (zero by default). Layers behind the first carry the normal of the surface.
        slip: ``(n,)`` bool, True where the wall is a slip wall (only the normal velocity
            is prescribed), False for no-slip (the default); only wall and body
            particles with a nonzero normal may slip.
        material: which fluid a fluid particle is, an integer >= 0 per particle or one
            for all (0 by default): ``FluidSettings.fluids[material]`` gives its density
            and viscosity. Walls and bodies carry the field but the solver ignores it.

    Assigning a field converts and checks it as the constructor does: ``cloud.v = 0.0``
    (or one row, ``cloud.v = [1.0, 0.0]``) is every particle's, a wrong shape, type or
    a NaN is a ``ValueError`` that names the field, and ``x`` takes one position per
    particle only (``add``, ``remove`` and ``subset`` change their number).
    """

    __slots__ = _FIELDS

    def __init__(self, x, h, v=None, p=None, kind=Kind.FLUID, body=-1, mass=None, work=None,
                 normal=None, slip=False, material=0):
        x = np.array(_reals("x", x), dtype=np.float64, ndmin=2)
        if x.ndim != 2 or x.shape[1] not in (2, 3):
            raise ValueError(f"x must have shape (n, 2) or (n, 3), got {x.shape}")
        _check_values("x", x)
        object.__setattr__(self, "x", x)
        given = dict(v=v, p=p, h=h, mass=mass, work=work, kind=kind, body=body,
                     normal=normal, slip=slip, material=material)
        for name, value in given.items():
            if value is None and name in _ZERO_BY_DEFAULT:
                value = 0.0
            # Copied: the cloud never shares an array with its caller.
            setattr(self, name, np.array(value))
        # Each field was shaped and checked as it was set; what is left needs two of them.
        self._check_normals()

    def __setattr__(self, name, value):
        """A field is always an array of its own shape and type: a scalar (or one row of
        a vector field) is given to every particle, as ``cloud.v[:] = 0.0`` would; a
        wrong shape or type is a ``ValueError`` naming the field (``cloud.v = 0.0``
        stored a float, which failed later as an ``AttributeError``)."""
        if name in _TYPED:
            value = self._field(name, value)
        object.__setattr__(self, name, value)

    def _field(self, name: str, value) -> np.ndarray:
        """``value`` as field ``name`` of this cloud, converted, shaped and checked."""
        n, gdim = self.x.shape
        shape = (n, gdim) if name in _VECTORS else (n,)
        array = _TYPED[name](value)
        if array.shape != shape:
            if name == "x":     # a position for all would stack every particle on one point
                raise ValueError(f"x has shape {array.shape}, expected {shape}: one position "
                                 f"per particle (add, remove and subset change their number)")
            try:
                array = np.broadcast_to(array, shape).copy()
            except ValueError:
                every = "one value or one row" if name in _VECTORS else "one value"
                raise ValueError(f"{name} has shape {array.shape}, expected {shape} like x "
                                 f"(or {every} for every particle)") from None
        _check_values(name, array)
        return array

    def __getstate__(self):
        return {name: getattr(self, name) for name in _FIELDS}

    def __setstate__(self, state):
        # Unpickled as it was pickled (a broadcast or a copy from another rank): the
        # fields one by one would be checked against an x not yet set.
        for name, value in state.items():
            object.__setattr__(self, name, value)

    def check(self) -> None:
        """Raise a ``ValueError`` naming the first bad entry (what the constructor and
        the field assignments check, again).

        Also for a cloud whose arrays were changed in place after it was made, e.g.
        ``cloud.v[:] = ...``: :class:`~pfem_dolfinx.simulation.Simulation` checks its
        cloud with it, so that a NaN velocity stops the set-up, not a pressure solve.
        """
        if self.x.ndim != 2 or self.x.shape[1] not in (2, 3):
            raise ValueError(f"x must have shape (n, 2) or (n, 3), got {self.x.shape}")
        n, gdim = self.x.shape
        _check_values("x", self.x)
        for name in ("v", "normal"):
            if getattr(self, name).shape != (n, gdim):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {(n, gdim)} like x")
        for name in ("p", "h", "mass", "work", "kind", "body", "slip", "material"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected ({n},) like x")
        for name in ("v", "p", "h", "mass", "work", "kind", "material", "normal"):
            _check_values(name, getattr(self, name))
        self._check_normals()

    def _check_normals(self) -> None:
        unknown = ~self.normal.any(axis=1)
        orphan = self.slip & unknown
        if orphan.any():
            i = int(np.flatnonzero(orphan)[0])
            raise ValueError(
                f"slip is set on particle {i}, which has no normal: a slip wall "
                f"prescribes the normal velocity, so it needs the normal"
            )
        fluid = self.slip & (self.kind == Kind.FLUID)
        if fluid.any():
            # The solve prescribes a slip particle's normal velocity: fluid with the
            # flag was held in the air, and nothing said so.
            i = int(np.flatnonzero(fluid)[0])
            raise ValueError(
                f"slip is set on fluid particle {i}: only wall and body particles slip; "
                f"clear it with cloud.slip[cloud.kind == Kind.FLUID] = False"
            )

    # -- sizes -------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of particles."""
        return self.x.shape[0]

    @property
    def gdim(self) -> int:
        """Geometric dimension, 2 or 3."""
        return self.x.shape[1]

    def __len__(self) -> int:
        return self.n

    def __repr__(self) -> str:
        counts = {k.name.lower(): int((self.kind == k).sum()) for k in Kind}
        return f"ParticleCloud(n={self.n}, gdim={self.gdim}, {counts})"

    def of_kind(self, kind: Kind) -> np.ndarray:
        """Indices of the particles of one kind."""
        return np.flatnonzero(self.kind == kind)

    # -- changing the cloud --------------------------------------------------------------
    def copy(self) -> "ParticleCloud":
        return self.subset(np.arange(self.n))

    def subset(self, indices) -> "ParticleCloud":
        """A new cloud of the given particles, in the given order."""
        indices = np.asarray(indices)
        new = object.__new__(ParticleCloud)
        for name in _FIELDS:
            object.__setattr__(new, name, getattr(self, name)[indices].copy())
        return new

    def add(self, other: "ParticleCloud") -> np.ndarray:
        """Append the particles of ``other``; returns their new indices."""
        if other.gdim != self.gdim:
            raise ValueError(f"cannot add {other.gdim}-D particles to a {self.gdim}-D cloud")
        start = self.n
        for name in _FIELDS:   # the particle count changes: every field at once
            object.__setattr__(self, name, np.concatenate([getattr(self, name), getattr(other, name)]))
        return np.arange(start, self.n)

    def remove(self, indices) -> np.ndarray:
        """Remove particles (indices or a boolean mask); returns old-to-new index map (-1 removed)."""
        keep = np.ones(self.n, dtype=bool)
        keep[np.asarray(indices)] = False
        for name in _FIELDS:
            object.__setattr__(self, name, getattr(self, name)[keep])
        old_to_new = np.full(keep.size, -1, dtype=np.int64)
        old_to_new[keep] = np.arange(int(keep.sum()))
        return old_to_new

    def relabel(self, indices, kind: Kind, body: int | None = None,
                material: int | None = None) -> None:
        """Change the kind (and body id, material) of particles, e.g. a bed node that
        erodes into fluid.

        A particle that becomes fluid loses its wall normal and slip flag: it is no
        longer on a wall surface.
        """
        kind = Kind(kind)
        if material is not None:
            material = int(_integers("material", material))
            if material < 0:
                raise ValueError(f"material must be >= 0, got {material}")
            self.material[np.asarray(indices)] = material
        self.kind[np.asarray(indices)] = kind.value
        if kind == Kind.FLUID:
            self.normal[np.asarray(indices)] = 0.0
            self.slip[np.asarray(indices)] = False
        if body is not None:
            self.body[np.asarray(indices)] = _integers("body", body)

    @staticmethod
    def concatenate(clouds) -> "ParticleCloud":
        """One cloud from several (fluid block, walls, bodies...), in the order given."""
        clouds = list(clouds)
        if not clouds:
            raise ValueError("concatenate needs at least one cloud")
        result = clouds[0].copy()
        for other in clouds[1:]:
            result.add(other)
        return result

    def as_dict(self) -> dict[str, np.ndarray]:
        """The arrays by name (for output and checkpoints)."""
        return {name: getattr(self, name) for name in _FIELDS}

    @classmethod
    def from_dict(cls, data) -> "ParticleCloud":
        """Inverse of :meth:`as_dict`; fields missing from older checkpoints get their defaults."""
        optional = {name: data[name] for name in ("normal", "slip", "material") if name in data}
        return cls(
            data["x"], data["h"], v=data["v"], p=data["p"], kind=data["kind"],
            body=data["body"], mass=data["mass"], work=data["work"], **optional,
        )
