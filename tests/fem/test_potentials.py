import numpy as np
import pytest
import scipy.sparse.linalg as spla

from fem.materials import InvertibleNeoHookean
from fem.potentials import Elastic, Gravity, PinSprings, Sum, Traction, lumped_masses
from fem.problem import box_mesh

MAT = InvertibleNeoHookean.from_youngs(1.0, 0.3, compression_threshold=0.3)


def deformed(mesh, spread, seed):
    rng = np.random.default_rng(seed)
    return (mesh.X + spread * rng.standard_normal(mesh.X.shape)).ravel()


def fd_gradient_hessian(pot, x, eps=1e-6, n_dirs=6, seed=0):
    rng = np.random.default_rng(seed)
    g, H = pot.gradient(x), pot.hessian(x)
    assert np.linalg.norm(g) > 1e-8 and abs(H).max() > 1e-8
    eg = eh = 0.0
    for _ in range(n_dirs):
        d = rng.standard_normal(x.shape)
        de = (pot.energy(x + eps * d) - pot.energy(x - eps * d)) / (2 * eps)
        dg = (pot.gradient(x + eps * d) - pot.gradient(x - eps * d)) / (2 * eps)
        eg = max(eg, abs(de - g @ d) / (1 + abs(g @ d)))
        eh = max(eh, np.abs(dg - H @ d).max() / (1 + np.abs(H @ d).max()))
    return eg, eh


def test_elastic_fd_with_inverted_elements():
    mesh = box_mesh((3, 2, 2))
    pot = Elastic(mesh.X, mesh.T, MAT, project=False)
    x = deformed(mesh, 0.25, 0)
    J = np.linalg.det(pot.deformation_gradients(x))
    assert (J < 0).sum() >= 3, "the check must include inverted elements"
    eg, eh = fd_gradient_hessian(pot, x)
    assert eg < 1e-7 and eh < 1e-6


def test_elastic_projected_hessian_symmetric_psd():
    mesh = box_mesh((3, 2, 2))
    pot = Elastic(mesh.X, mesh.T, MAT)
    x = deformed(mesh, 0.25, 1)
    H = pot.hessian(x)
    assert abs(H - H.T).max() < 1e-12 * abs(H).max()
    w = np.linalg.eigvalsh(H.toarray())
    assert w.min() > -1e-10 * w.max()
    w_raw = np.linalg.eigvalsh(pot.hessian(x, project=False).toarray())
    assert w_raw.min() < -1e-3 * w_raw.max()        # this deformation needs the projection


def test_translation_and_rotation_invariance():
    mesh = box_mesh((2, 2, 2))
    pot = Elastic(mesh.X, mesh.T, MAT)
    x = deformed(mesh, 0.2, 2)
    Q = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))
    y = (x.reshape(-1, 3) @ Q.T + [1.0, -2.0, 3.0]).ravel()
    e, g = pot.energy(x), pot.gradient(x)
    assert e > 1e-3
    assert abs(pot.energy(y) - e) < 1e-12 * e
    assert np.abs(pot.gradient(y).reshape(-1, 3) - g.reshape(-1, 3) @ Q.T).max() < 1e-12
    rigid = (mesh.X @ Q.T + 5.0).ravel()
    assert abs(pot.energy(rigid)) < 1e-13 and np.abs(pot.gradient(rigid)).max() < 1e-13
    # a rigid motion has zero net force and torque for any deformation
    f = g.reshape(-1, 3)
    assert np.abs(f.sum(axis=0)).max() < 1e-12
    assert np.abs(np.cross(x.reshape(-1, 3), f).sum(axis=0)).max() < 1e-12


def test_pins_gravity_traction_triads():
    mesh = box_mesh((2, 2, 2))
    x = deformed(mesh, 0.1, 4)
    rng = np.random.default_rng(5)
    nodes = np.array([0, 3, 7])
    pins = PinSprings(nodes, rng.standard_normal((3, 3)), [10.0, 20.0, 30.0])
    grav = Gravity(lumped_masses(mesh.X, mesh.T, 2.0), [0, 0, -9.81])
    top = mesh.F[(mesh.X[mesh.F][:, :, 2] > 1 - 1e-9).all(axis=1)]
    trac = Traction(mesh.X, top, [0.0, 1.0, -2.0])
    total = Sum([Elastic(mesh.X, mesh.T, MAT, project=False), pins, grav, trac])
    eg, eh = fd_gradient_hessian(total, x)
    assert eg < 1e-7 and eh < 1e-6
    assert np.isclose(-grav.gradient(x).reshape(-1, 3)[:, 2].sum(), -2.0 * 9.81, rtol=1e-12)  # total weight
    assert np.allclose(-trac.gradient(x).reshape(-1, 3).sum(axis=0), [0, 1.0, -2.0], rtol=1e-12)
    assert np.isclose(pins.energy(x), 0.5 * np.sum([10, 20, 30] * ((x.reshape(-1, 3)[nodes] - pins.targets) ** 2).sum(1)))
    moved = pins.with_targets(x.reshape(-1, 3)[nodes])
    assert moved.energy(x) == 0 and pins.energy(x) > 0


def test_pin_targets_reject_nan():
    pins = PinSprings([0, 1], np.zeros((2, 3)), 1.0)
    bad = np.zeros((2, 3))
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pins.targets = bad
    with pytest.raises(ValueError, match="NaN"):
        pins.with_targets(bad)
    with pytest.raises(ValueError, match="NaN"):
        PinSprings([0, 1], bad, 1.0)


def test_sum_max_step_is_min_over_members():
    class Capped:
        def __init__(self, a):
            self.a = a
        energy = staticmethod(lambda x: 0.0)
        gradient = staticmethod(lambda x: np.zeros_like(x))
        hessian = staticmethod(lambda x: None)

        def max_step(self, x, dx):
            return self.a

    s = Sum([Gravity(np.ones(2), [0, 0, 1]), Capped(0.7), Capped(0.3)])
    assert s.max_step(np.zeros(6), np.ones(6)) == 0.3
    assert Sum([Gravity(np.ones(2), [0, 0, 1])]).max_step(np.zeros(6), np.ones(6)) == 1.0


def test_rest_state_elastic_hessian_nullspace_is_rigid():
    mesh = box_mesh((2, 2, 2))
    H = Elastic(mesh.X, mesh.T, MAT).hessian(mesh.X.ravel())
    w = spla.eigsh(H, k=8, sigma=-1e-3, which="LM", return_eigenvectors=False)
    w = np.sort(w)
    assert np.abs(w[:6]).max() < 1e-10 and w[6] > 1e-3
