import numpy as np
import pytest

from fem.materials import InvertedElementError, InvertibleNeoHookean, NeoHookean
from fem.materials.svd import rotation_svd

E1 = dict(mu=1.0 / 2.6, lam=0.3 / (1.3 * 0.4))  # E = 1, nu = 0.3 (NOTES §6)


def random_F(n, spread, seed):
    rng = np.random.default_rng(seed)
    return np.eye(3) + spread * rng.standard_normal((n, 3, 3))


def fd_check(material, F, eps=1e-6):
    P = material.gradient(F)
    C = material.hessian(F, project=False)
    assert np.abs(P).max() > 1e-8 and np.abs(C).max() > 1e-8     # non-trivial
    errP = errC = 0.0
    for k in range(3):
        for l in range(3):
            dF = np.zeros((3, 3))
            dF[k, l] = eps
            e_fd = (material.energy(F + dF) - material.energy(F - dF)) / (2 * eps)
            P_fd = (material.gradient(F + dF) - material.gradient(F - dF)) / (2 * eps)
            errP = max(errP, np.abs(e_fd - P[:, k, l]).max() / (1 + np.abs(P).max()))
            errC = max(errC, np.abs(P_fd - C[:, :, :, k, l]).max() / (1 + np.abs(C).max()))
    return errP, errC


def test_invertible_fd_including_inverted_elements():
    m = InvertibleNeoHookean(**E1, compression_threshold=0.3)
    F = random_F(300, 0.7, 0)
    J = np.linalg.det(F)
    assert (J < 0).sum() > 20 and ((J > 0) & (J < 0.3)).sum() > 5    # all three regimes present
    errP, errC = fd_check(m, F)
    assert errP < 1e-7 and errC < 1e-6


def test_plain_fd_on_positive_J():
    m = NeoHookean(**E1)
    F = random_F(300, 0.25, 1)
    F = F[np.linalg.det(F) > 0.2]
    errP, errC = fd_check(m, F)
    assert errP < 1e-7 and errC < 1e-6


def test_projected_stiffness_symmetric_psd_and_exact_when_definite():
    m = InvertibleNeoHookean(**E1)
    F = random_F(400, 0.6, 2)
    C = m.hessian(F).reshape(-1, 9, 9)
    assert np.abs(C - C.transpose(0, 2, 1)).max() < 1e-12
    w = np.linalg.eigvalsh(C)
    assert w.min() > -1e-12 * np.abs(w).max()
    raw = m.hessian(F, project=False).reshape(-1, 9, 9)
    w_raw = np.linalg.eigvalsh(raw)
    assert (w_raw.min(axis=1) < -1e-3).sum() > 10                  # projection had work to do
    pd = w_raw.min(axis=1) > 0
    assert pd.sum() > 5 and np.abs(C[pd] - raw[pd]).max() < 1e-10   # and leaves PD blocks alone


@pytest.mark.parametrize("gap", [0.0, 1e-14, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2])
@pytest.mark.parametrize("pair", ["12", "23", "opposite"])
def test_stiffness_robust_for_nearly_equal_singular_values(gap, pair):
    """sigma_i ~ sigma_j: the generic quotient and its limit must agree with the closed form."""
    m = InvertibleNeoHookean(**E1)
    s = {"12": [1.3, 1.3 + gap, 0.7], "23": [1.4, 0.9, 0.9 + gap], "opposite": [1.2, 0.6, -0.6 - gap]}[pair]
    R = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    F = (R @ np.diag(s) @ R.T)[None]
    C = m.hessian(F, project=False)
    # reference: FD of the (SVD-free) stress
    eps = 1e-6
    ref = np.empty_like(C)
    for k in range(3):
        for l in range(3):
            dF = np.zeros((3, 3))
            dF[k, l] = eps
            ref[:, :, :, k, l] = (m.gradient(F + dF) - m.gradient(F - dF)) / (2 * eps)
    assert np.isfinite(C).all()
    assert np.abs(C - ref).max() < 1e-6 * (1 + np.abs(ref).max())


def test_rotation_svd_signs_and_reconstruction():
    F = random_F(500, 1.0, 4)
    F[:5] = np.diag([1.0, 1.0, 1.0])             # repeated values
    F[5] = np.diag([2.0, 0.0, 0.0])              # rank one
    F[6] = 0.0
    U, s, V = rotation_svd(F)
    assert np.abs(np.einsum("mij,mj,mkj->mik", U, s, V) - F).max() < 1e-12
    assert np.abs(np.linalg.det(U) - 1).max() < 1e-12 and np.abs(np.linalg.det(V) - 1).max() < 1e-12
    J = np.linalg.det(F)
    assert (np.sign(s[J < 0, 2]) < 0).all() and (s[:, :2] >= 0).all()
    assert np.abs(np.abs(s) - np.linalg.svd(F, compute_uv=False)).max() < 1e-12


def test_frame_invariance_of_energy():
    m = InvertibleNeoHookean(**E1)
    F = random_F(100, 0.7, 5)
    Q = np.linalg.qr(np.random.default_rng(6).standard_normal((3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))
    e = m.energy(F)
    assert np.abs(e).max() > 1e-3
    assert np.abs(m.energy(Q @ F) - e).max() < 1e-12
    assert np.abs(m.energy(F @ Q) - e).max() < 1e-12   # isotropy
    assert np.abs(m.energy(np.repeat(Q[None], 3, axis=0))).max() < 1e-14
    assert np.abs(m.gradient(np.repeat(Q[None], 3, axis=0))).max() < 1e-14


@pytest.mark.parametrize("cls", [NeoHookean, InvertibleNeoHookean])
def test_closed_form_stresses_of_notes_section_6(cls):
    m = cls.from_youngs(1.0, 0.3)
    assert np.isclose(m.mu, 0.38461538461, rtol=1e-10) and np.isclose(m.lam, 0.57692307692, rtol=1e-10)
    P = m.gradient(np.diag([2.0, 1.0, 1.0])[None])[0]
    assert np.isclose(P[0, 0], 0.77686938, atol=1e-8) and np.isclose(P[1, 1], 0.39989260, atol=1e-8)
    P = m.gradient(np.diag([2.0, 0.79807754, 0.79807754])[None])[0]
    assert np.isclose(P[0, 0], 0.64674466, atol=1e-7) and abs(P[1, 1]) < 1e-7
    gamma = 0.37
    F = np.eye(3)[None].copy()
    F[0, 0, 1] = gamma
    P = m.gradient(F)[0]
    assert np.isclose(P[0, 1], m.mu * gamma, rtol=1e-12)


def test_plain_model_fails_clearly_on_inverted_elements_and_invertible_does_not():
    F = np.diag([1.0, 1.0, -0.5])[None]
    plain = NeoHookean(**E1)
    assert np.isinf(plain.energy(F)).all()
    with pytest.raises(InvertedElementError, match="InvertibleNeoHookean"):
        plain.gradient(F)
    with pytest.raises(InvertedElementError):
        plain.hessian(F)
    inv = InvertibleNeoHookean(**E1)
    assert np.isfinite(inv.energy(F)).all() and np.isfinite(inv.hessian(F)).all()
    assert inv.gradient(F)[0, 2, 2] < 0    # pushes the inverted axis back out


@pytest.mark.parametrize("mu,lam", [(0.0, 1.0), (-1.0, 1.0), (1.0, 0.0), (1.0, -2.0), (np.nan, 1.0)])
def test_non_positive_lame_parameters_are_errors(mu, lam):
    for cls in (NeoHookean, InvertibleNeoHookean):
        with pytest.raises(ValueError, match="must be a finite number > 0"):
            cls(mu, lam)
    with pytest.raises(ValueError, match="Poisson"):
        InvertibleNeoHookean.from_youngs(1.0, 0.5)


@pytest.mark.parametrize("cls", [NeoHookean, InvertibleNeoHookean])
def test_energy_keeps_relative_precision_at_small_strain(cls):
    mp = pytest.importorskip("mpmath")
    mp.mp.dps = 50
    m = cls.from_youngs(3e4, 0.45)
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 3, 3))
    A[0] = np.diag([1.0, 1.0, 1.0])                    # pure dilation
    A[1] = A[1] - A[1].T                               # infinitesimal rotation: energy O(eps^4)
    F = np.eye(3) + 1e-8 * A
    e = m.energy(F)
    for k in range(len(F)):
        Fk = mp.matrix(F[k].tolist())                  # the float64 F exactly, in 50 digits
        J = mp.det(Fk)
        ref = (mp.mpf(m.mu) / 2 * (sum(Fk[i, j] ** 2 for i in range(3) for j in range(3)) - 3)
               - mp.mpf(m.mu) * mp.log(J) + mp.mpf(m.lam) / 2 * mp.log(J) ** 2)
        assert ref > 0
        assert abs(e[k] - float(ref)) <= 1e-12 * float(ref), (k, e[k], float(ref))
