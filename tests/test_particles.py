import numpy as np
import pytest

from pfem_dolfinx import Kind, ParticleCloud


def test_fields_have_defaults_and_lengths():
    cloud = ParticleCloud(np.zeros((4, 2)) + np.arange(4)[:, None], 0.1)
    assert cloud.n == 4 and cloud.gdim == 2
    assert cloud.v.shape == (4, 2) and cloud.p.shape == (4,)
    assert (cloud.kind == Kind.FLUID).all() and (cloud.body == -1).all()
    assert np.allclose(cloud.h, 0.1)


def test_add_remove_relabel_keep_arrays_aligned():
    a = ParticleCloud(np.random.default_rng(0).random((5, 3)), 0.1)
    b = ParticleCloud(np.random.default_rng(1).random((3, 3)), 0.2, kind=Kind.WALL, body=7)
    new = a.add(b)
    assert new.tolist() == [5, 6, 7] and a.n == 8
    assert (a.kind[5:] == Kind.WALL).all() and (a.body[5:] == 7).all()
    x_kept = a.x[[0, 2, 3, 4, 6, 7]]
    old_to_new = a.remove([1, 5])
    assert a.n == 6 and np.array_equal(a.x, x_kept)
    assert old_to_new.tolist() == [0, -1, 1, 2, 3, -1, 4, 5]
    a.relabel([4], Kind.FLUID, body=-1)
    assert a.kind[4] == Kind.FLUID and a.body[4] == -1
    for name, array in a.as_dict().items():
        assert len(array) == a.n, name


def test_round_trip_through_dict():
    a = ParticleCloud(np.random.default_rng(0).random((6, 2)), 0.05, p=np.arange(6.0))
    b = ParticleCloud.from_dict(a.as_dict())
    for name, array in a.as_dict().items():
        assert np.array_equal(array, getattr(b, name))


@pytest.mark.parametrize("kwargs, message", [
    (dict(x=[[0, 0], [np.nan, 1]], h=0.1), "non-finite"),
    (dict(x=[[0, 0], [np.inf, 1]], h=0.1), "non-finite"),
    (dict(x=[[0, 0], [1, 1]], h=0.0), "h must be positive"),
    (dict(x=[[0, 0], [1, 1]], h=[0.1, -1]), "h must be positive"),
    (dict(x=[[0, 0], [1, 1]], h=[0.1, 0.1, 0.1]), "h has shape"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, v=np.zeros((3, 2))), "v has shape"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, p=np.zeros(5)), "p has shape"),
    (dict(x=[[0], [1]], h=0.1), "shape \\(n, 2\\) or \\(n, 3\\)"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, kind=9), "unknown particle kind"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, normal=[[0, 0], [0.5, 0]]),
     "normal of particle 1 has length 0.5.*zero \\(unknown\\) or of unit length"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, normal=[[1, 1e-2], [0, 0]]), "normal of particle 0"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, normal=[[np.nan, 0], [0, 1]]), "normal has 1 non-finite"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, normal=np.zeros((2, 3))), "normal has shape"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, normal=[[0, 1], [0, 0]], slip=[True, True]),
     "slip is set on particle 1, which has no normal"),
    (dict(x=[[0, 0], [1, 1]], h=0.1, slip=[True, False, False]), "slip has shape"),
])
def test_bad_input_names_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ParticleCloud(**kwargs)


def test_normal_and_slip_default_to_unknown_and_no_slip():
    cloud = ParticleCloud(np.zeros((3, 3)) + np.arange(3)[:, None], 0.1)
    assert cloud.normal.shape == (3, 3) and not cloud.normal.any()
    assert cloud.slip.dtype == bool and not cloud.slip.any()


def test_normal_and_slip_follow_the_particles():
    normal = [[0, 1], [1, 0], [0, 0]]
    a = ParticleCloud([[0, 0], [1, 0], [2, 0]], 0.1, kind=Kind.WALL, normal=normal,
                      slip=[True, False, False])
    b = ParticleCloud.concatenate([ParticleCloud([[5, 5]], 0.1), a])
    assert b.normal.tolist() == [[0, 0]] + normal and b.slip.tolist() == [False, True, False, False]
    c = b.copy()
    c.normal[1] = [1, 0]
    assert b.normal[1].tolist() == [0, 1]                    # copies, not views
    b.remove([0, 2])
    assert b.normal.tolist() == [[0, 1], [0, 0]] and b.slip.tolist() == [True, False]
    b.relabel([0], Kind.FLUID)                               # fluid is on no wall
    assert not b.normal[0].any() and not b.slip[0]


def test_round_trip_with_normals_and_old_checkpoints_without_them(tmp_path):
    a = ParticleCloud([[0, 0], [1, 0]], 0.1, kind=Kind.WALL, normal=[[0, 1], [0.6, 0.8]],
                      slip=[False, True])
    path = tmp_path / "cloud.npz"
    np.savez(path, **a.as_dict())
    with np.load(path) as data:
        b = ParticleCloud.from_dict(data)
    assert np.array_equal(b.normal, a.normal) and b.slip.tolist() == [False, True]
    old = {name: array for name, array in a.as_dict().items() if name not in ("normal", "slip")}
    np.savez(path, **old)
    with np.load(path) as data:
        c = ParticleCloud.from_dict(data)
    assert c.normal.shape == (2, 2) and not c.normal.any() and not c.slip.any()
    assert np.array_equal(c.x, a.x)


@pytest.mark.parametrize("field, value, message", [
    ("kind", 1.5, r"kind must be integers, got float64 values \[1.5\]"),
    ("kind", [0, 2.7], r"kind must be integers, got float64 values \[0.0, 2.7\]"),
    ("kind", np.nan, "kind must be integers"),
    ("kind", 256, "unknown particle kind 256"),
    ("kind", "WALL", "kind must be integers"),
    ("body", 2**32, r"body must be in \[-2147483648, 2147483647\] .*got 4294967296"),
    ("body", np.nan, "body must be integers"),
    ("body", [0, 0.5], "body must be integers"),
    ("material", 2**32, r"material must be in \[-2147483648, 2147483647\]"),
    ("material", 1e30, r"material must be in"),
])
def test_integer_fields_are_refused_not_cut_or_wrapped(field, value, message):
    # Before: kind 1.5 became WALL, kind 256 FLUID (int8 wrapped round), body 2**32 the
    # tank's body 0, body NaN -2147483648.
    with pytest.raises(ValueError, match=message):
        ParticleCloud([[0.0, 0.0], [1.0, 1.0]], 0.1, **{field: value})
    whole = ParticleCloud([[0.0, 0.0], [1.0, 1.0]], 0.1, kind=[1.0, 2], body=2**31 - 1)
    assert whole.kind.tolist() == [Kind.WALL, Kind.RIGID] and whole.body.tolist() == [2**31 - 1] * 2
    with pytest.raises(ValueError, match="body must be in"):
        whole.relabel([0], Kind.WALL, body=2**40)


def test_fluid_particles_do_not_slip():
    # Slip prescribes the normal velocity of a wall: fluid with it hung in the air.
    with pytest.raises(ValueError, match="slip is set on fluid particle 1: only wall and body"):
        ParticleCloud([[0, 0], [1, 1]], 0.1, kind=[Kind.WALL, Kind.FLUID],
                      normal=[[0, 1], [0, 1]], slip=True)
    cloud = ParticleCloud([[0, 0], [1, 1]], 0.1, kind=Kind.WALL, normal=[[0, 1], [0, 1]], slip=True)
    cloud.kind[0] = Kind.FLUID          # changed in place: the check the Simulation runs
    with pytest.raises(ValueError, match="slip is set on fluid particle 0"):
        cloud.check()
