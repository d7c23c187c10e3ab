"""ArmParams: the packaged table, validation at construction and load, consistency report, and
the pytree under vmap and grad."""

from __future__ import annotations

import re
import tomllib
from importlib import resources

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rcm_jax
from rcm_jax.core.params import inertia_from_vector, load_params, make_params


def _toml_text():
    return resources.files("rcm_jax.data").joinpath("lwr4plus.toml").read_text()


@pytest.fixture
def fields(params):
    """All ArmParams fields of the table as float64 NumPy arrays (mutable copies)."""
    return {f: np.array(getattr(params, f), np.float64) for f in params.__dataclass_fields__}


def test_lwr4plus_equals_packaged_toml(params):
    doc = tomllib.loads(_toml_text())
    dh, dyn, lim, world = doc["dh"], doc["dynamics"], doc["limits"], doc["world"]
    expected = {
        "a": dh["a"],
        "alpha": dh["alpha"],
        "d": dh["d"],
        "flange_length": dh["flange_length"],
        "tool_length": dh["tool_length"],
        "mass": dyn["mass"],
        "com": dyn["com"],
        "inertia": inertia_from_vector(dyn["inertia"]),
        "viscous_friction": dyn["viscous_friction"],
        "q_min": lim["q_min"],
        "q_max": lim["q_max"],
        "qd_max": lim["qd_max"],
        "tau_max": lim["tau_max"],
        "T_world_base": world["T_world_base"],
        "gravity_world": world["gravity"],
    }
    for name, value in expected.items():  # x64: the TOML's digits, exactly
        np.testing.assert_array_equal(getattr(params, name), np.asarray(value), err_msg=name)
    # spot values from the thesis's tables 2.1-2.3 and eq. 5.8
    assert float(params.mass[0]) == 4.1948152162
    assert float(params.d[2]) == 0.4 and float(params.d[4]) == 0.39 and float(params.d[6]) == 0
    assert float(params.inertia[1, 2, 1]) == float(params.inertia[1, 1, 2]) == -0.0009141575
    assert float(params.tool_offset) == pytest.approx(0.308, abs=1e-15)
    assert float(params.T_world_base[2, 3]) == 0.3105
    np.testing.assert_array_equal(params.gravity_base, [0.0, 0.0, -9.81])  # R = diag(-1,-1,1)
    assert params.mass.dtype == jnp.float64


@pytest.mark.float32
def test_lwr4plus_is_float32_by_default():
    p = rcm_jax.lwr4plus()
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(p))
    assert float(p.mass[0]) == pytest.approx(4.1948152162, rel=1e-7)  # float32 rounding


def test_inertia_consistency_flags_links_1_2_3_5_6_7(params):
    report = rcm_jax.inertia_consistency(params)
    assert [r.link for r in report] == list(range(1, 8))
    assert {r.link for r in report if not r.consistent} == {1, 2, 3, 5, 6, 7}
    # As the TOML says: 1, 5, 6 negative eigenvalues, 7 (slightly) negative/semi-definite,
    # 2 and 3 positive definite but violating the triangle inequality.
    assert {r.link for r in report if not r.positive_definite} == {1, 5, 6, 7}
    assert {r.link for r in report if not r.triangle_inequality} == {1, 2, 3, 5, 6, 7}
    eig4 = np.linalg.eigvalsh(np.asarray(params.inertia[3]))
    np.testing.assert_allclose(report[3].eigenvalues, eig4, rtol=1e-12)


def test_inertia_consistency_accepts_a_solid_box(params):
    # A uniform box 0.1 x 0.2 x 0.3 m of 2 kg: principal moments m(b^2+c^2)/12 ... consistent.
    m, (x, y, z) = 2.0, (0.1, 0.2, 0.3)
    box = np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) * m / 12
    p = params.replace(inertia=jnp.broadcast_to(box, (7, 3, 3)))
    assert all(r.consistent for r in rcm_jax.inertia_consistency(p))
    rcm_jax.require_consistent(p, "test")  # no error


def test_require_consistent_names_consumer_and_links(params):
    with pytest.raises(ValueError, match="my consumer") as err:
        rcm_jax.require_consistent(params, "my consumer")
    msg = str(err.value)
    assert all(f"link {i}:" in msg for i in (1, 2, 3, 5, 6, 7)) and "link 4:" not in msg


def test_make_params_roundtrip(fields, params):
    p = make_params(**fields)
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("field", "mutate", "pattern"),
    [
        ("com", lambda v: v[:, :2], r"ArmParams\.com: expected shape \(7, 3\), got \(7, 2\)"),
        ("inertia", lambda v: _set(v, (2, 1, 1), np.nan), r"ArmParams\.inertia: non-finite"),
        ("mass", lambda v: _set(v, 2, -1.0), r"ArmParams\.mass: link 3 has mass -1\.0"),
        ("mass", lambda v: _set(v, 6, 0.0), r"ArmParams\.mass: link 7"),
        ("q_min", lambda v: _set(v, 3, 2.5), r"q_min/q_max: joint 4 has q_min >= q_max"),
        ("inertia", lambda v: _set(v, (4, 0, 1), 1.0), r"ArmParams\.inertia: link 5 .*symmetric"),
        ("viscous_friction", lambda v: _set(v, 1, -0.1), r"viscous_friction: joint 2"),
        ("T_world_base", lambda v: v * np.r_[2, 1, 1, 1][:, None], r"T_world_base"),
        ("gravity_world", lambda v: _set(v, 0, np.inf), r"ArmParams\.gravity_world: non-finite"),
    ],
)
def test_make_params_rejects_bad_fields(fields, field, mutate, pattern):
    fields[field] = mutate(fields[field])
    with pytest.raises(ValueError, match=pattern):
        make_params(**fields)


def _set(v, index, value):
    v = v.copy()
    v[index] = value
    return v


def test_make_params_rejects_missing_and_unknown_fields(fields):
    with pytest.raises(ValueError, match="missing fields.*'mass'"):
        make_params(**{k: v for k, v in fields.items() if k != "mass"})
    with pytest.raises(ValueError, match="unknown fields.*'masses'"):
        make_params(**fields, masses=fields["mass"])


def _toml_without(section=None, key=None):
    out, current = [], None
    for line in _toml_text().splitlines():
        stripped = line.strip()
        header = re.match(r"\[(\w+)\]", line)  # a table header starts the line
        if header:
            current = header.group(1)
        if section is not None and current == section:
            continue
        if key is not None and current == key[0] and stripped.split("=")[0].strip() == key[1]:
            continue
        out.append(line)
    return "\n".join(out) + "\n"


def test_load_params_missing_section_names_key(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(_toml_without(section="dynamics"))
    with pytest.raises(ValueError, match=r"arm\.toml: missing key 'dynamics'"):
        load_params(path)


def test_load_params_missing_key_and_bad_toml(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(_toml_without(key=("dh", "tool_length")))
    with pytest.raises(ValueError, match="missing key 'tool_length'"):
        load_params(path)
    path.write_text("[dh\na = 1\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_params(path)
    bad = _toml_text().replace("mass = [4.1948152162,", "mass = [-4.1948152162,")
    path.write_text(bad)
    with pytest.raises(ValueError, match="mass: link 1"):
        load_params(path)


def test_load_params_of_a_copy_equals_packaged(tmp_path, params):
    path = tmp_path / "copy.toml"
    path.write_text(_toml_text())
    p = load_params(path)
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)


def test_replace_returns_new_params(params):
    p2 = params.replace(mass=params.mass * 2)
    assert p2 is not params
    np.testing.assert_array_equal(params.mass, rcm_jax.lwr4plus().mass)  # original unchanged
    np.testing.assert_array_equal(p2.mass, 2 * params.mass)
    assert len(jax.tree_util.tree_leaves(params)) == 15  # every field is a traced leaf


def test_vmap_over_batch_of_masses(params, rng):
    q, qd, qdd = (jnp.asarray(x) for x in rng.uniform(-1, 1, (3, 7)))
    masses = jnp.asarray(params.mass) * jnp.asarray(rng.uniform(0.5, 1.5, (4, 7)))

    def tau(m):
        return rcm_jax.rnea(params.replace(mass=m), q, qd, qdd)

    batched = jax.vmap(tau)(masses)
    # also with the whole ArmParams pytree batched (every leaf with a leading axis of 4)
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 4), params).replace(mass=masses)
    batched_tree = jax.vmap(rcm_jax.rnea, in_axes=(0, None, None, None))(stacked, q, qd, qdd)
    for k in range(4):
        one = tau(masses[k])
        np.testing.assert_allclose(batched[k], one, rtol=0, atol=1e-12)  # same ops, batched
        np.testing.assert_allclose(batched_tree[k], one, rtol=0, atol=1e-12)
    assert np.abs(np.asarray(batched[0] - batched[1])).max() > 0.1  # masses do matter


def test_grad_wrt_mass_of_a_torque(params, rng):
    """tau is linear in the masses (com and inertia fixed), so d tau_j / d m_i is rnea of a chain
    with unit mass on link i only and no rotational inertia: an exact oracle; and central
    differences (exact for a linear function up to round-off)."""
    q, qd, qdd = (jnp.asarray(x) for x in rng.uniform(-1, 1, (3, 7)))
    j = 1  # shoulder torque

    def torque(m):
        return rcm_jax.rnea(params.replace(mass=m), q, qd, qdd)[j]

    grad = np.asarray(jax.grad(torque)(params.mass))
    no_inertia = params.replace(inertia=jnp.zeros((7, 3, 3)))
    oracle = np.array([rcm_jax.rnea(no_inertia.replace(mass=e), q, qd, qdd)[j] for e in jnp.eye(7)])
    np.testing.assert_allclose(grad, oracle, rtol=0, atol=1e-12)
    h = 1e-4
    fd = [(torque(params.mass + h * e) - torque(params.mass - h * e)) / (2 * h) for e in np.eye(7)]
    np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-9)  # round-off 1e-14 N*m / h
    assert np.abs(grad).max() > 0.1
