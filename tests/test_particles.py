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


_NAMES = ("x", "v", "p", "kind", "body", "h", "mass", "work", "normal", "slip", "material")


@pytest.mark.parametrize("name, value, expected", [
    ("v", 0.0, np.zeros((3, 2))),
    ("v", [1.0, -2.0], [[1.0, -2.0]] * 3),          # one row for every particle
    ("p", 5, [5.0] * 3),
    ("h", 0.2, [0.2] * 3),
    ("mass", 2.0, [2.0] * 3),
    ("work", np.float32(1.5), [1.5] * 3),
    ("kind", Kind.WALL, [Kind.WALL] * 3),
    ("kind", 1.0, [Kind.WALL] * 3),
    ("body", 4, [4] * 3),
    ("material", 2, [2] * 3),
    ("slip", False, [False] * 3),
    ("normal", [0.0, 1.0], [[0.0, 1.0]] * 3),
])
def test_a_scalar_assigned_to_a_field_is_every_particles(name, value, expected):
    # Before: cloud.v = 0.0 stored a float, and check() or copy() failed on it with
    # "'float' object has no attribute 'shape'".
    cloud = ParticleCloud([[0, 0], [1, 0], [2, 0]], 0.1)
    dtype = getattr(cloud, name).dtype
    setattr(cloud, name, value)
    array = getattr(cloud, name)
    assert isinstance(array, np.ndarray) and array.dtype == dtype
    assert np.array_equal(array, expected)
    cloud.check()
    assert np.array_equal(getattr(cloud.copy(), name), expected)


@pytest.mark.parametrize("name", _NAMES)
@pytest.mark.parametrize("value, message", [
    ("a", "must be (real numbers|integers|True or False), got <U1 values \\['a'\\]"),
    (None, "must be (real numbers|integers|True or False), got object values \\[None\\]"),
    (np.zeros(5), r"has shape \(5,\), expected \(3,( 2)?\)"),
])
def test_a_field_of_the_wrong_type_or_shape_is_refused_by_name(name, value, message):
    cloud = ParticleCloud([[0, 0], [1, 0], [2, 0]], 0.1)
    before = getattr(cloud, name).copy()
    with pytest.raises(ValueError, match=f"^{name} {message}"):
        setattr(cloud, name, value)
    assert np.array_equal(getattr(cloud, name), before)        # left as it was


@pytest.mark.parametrize("name, value, message", [
    ("x", 1.0, r"x has shape \(\), expected \(3, 2\): one position per particle"),
    ("x", np.zeros((4, 2)), r"x has shape \(4, 2\), expected \(3, 2\)"),
    ("x", [[0, 0], [1, np.nan], [2, 0]], r"x has 1 non-finite .* particle\(s\) \[1\]"),
    ("v", np.nan, r"v has 3 non-finite"),
    ("v", [[0, 0], [np.inf, 0], [0, 0]], r"v has 1 non-finite .* particle\(s\) \[1\]"),
    ("v", np.zeros((3, 3)), r"v has shape \(3, 3\), expected \(3, 2\) like x \(or one value or one row"),
    ("p", True, "p must be real numbers, got bool"),
    ("h", 0.0, "h must be positive, got 0.0 at particle 0"),
    ("mass", -1.0, "mass must be non-negative"),
    ("kind", 1.5, "kind must be integers"),
    ("kind", 9, "unknown particle kind 9"),
    ("body", 2**40, "body must be in"),
    ("material", -1, "material must be >= 0"),
    ("slip", 0.5, r"slip must be True or False, got float64 values \[0.5\]"),
    ("normal", 1.0, "normal of particle 0 has length 1.41421356"),
])
def test_a_bad_value_assigned_to_a_field_is_refused(name, value, message):
    cloud = ParticleCloud([[0, 0], [1, 0], [2, 0]], 0.1)
    with pytest.raises(ValueError, match=message):
        setattr(cloud, name, value)


def test_a_cloud_travels_between_ranks_and_copies_as_it_was():
    import copy
    import pickle

    cloud = ParticleCloud([[0, 0], [1, 0], [2, 0]], 0.1, kind=Kind.WALL, normal=[0.0, 1.0], slip=True)
    for other in (pickle.loads(pickle.dumps(cloud)), copy.deepcopy(cloud)):
        for name in _NAMES:
            assert np.array_equal(getattr(other, name), getattr(cloud, name)), name
    v = np.ones((3, 2))
    made = ParticleCloud([[0, 0], [1, 0], [2, 0]], 0.1, v=v)
    v[0] = 5.0
    assert made.v[0].tolist() == [1.0, 1.0]             # the constructor copies
