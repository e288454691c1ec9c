import numpy as np
import scipy.sparse as sp

from fem.assembly import assemble_matrix, assemble_vector, element_dofs, pattern
from fem.problem import box_mesh


def test_fixed_pattern_assembly_equals_coo_reference():
    mesh = box_mesh((3, 2, 2))
    rng = np.random.default_rng(0)
    blocks = rng.standard_normal((mesh.n_tets, 12, 12))
    pat = pattern(mesh.T, mesh.n_nodes)
    A = assemble_matrix(pat, blocks)
    d = element_dofs(mesh.T)
    ref = sp.coo_matrix((blocks.ravel(), (np.repeat(d, 12, 1).ravel(), np.tile(d, (1, 12)).ravel())),
                        shape=A.shape).tocsr()
    assert abs(ref).max() > 1
    assert abs(A - ref).max() < 1e-12
    assert A.nnz == ref.nnz and A.has_sorted_indices
    # the pattern is reusable: a second assembly writes new values on the same structure
    B = assemble_matrix(pat, 2 * blocks)
    assert np.array_equal(B.indices, A.indices) and abs(B - 2 * ref).max() < 1e-12


def test_vector_assembly():
    mesh = box_mesh((2, 2, 1))
    blocks = np.random.default_rng(1).standard_normal((mesh.n_tets, 4, 3))
    v = assemble_vector(mesh.T, blocks, mesh.n_nodes)
    ref = np.zeros((mesh.n_nodes, 3))
    np.add.at(ref, mesh.T, blocks)
    assert np.abs(ref).max() > 0.1 and np.abs(v - ref.ravel()).max() < 1e-12


def test_fused_serial_and_parallel_hessian_paths_agree():
    from fem.materials import InvertibleNeoHookean, stiffness
    from fem.potentials import Elastic
    mesh = box_mesh((3, 3, 2))
    el = Elastic(mesh.X, mesh.T, InvertibleNeoHookean.from_youngs(1.0, 0.3))
    x = mesh.X + 0.2 * np.random.default_rng(2).standard_normal(mesh.X.shape)
    F = el.deformation_gradients(x.ravel())
    mu, h1, h2 = el.material.stiffness_parameters(F)
    e, pat = el.elements, el.pattern
    fused = pat.matrix(stiffness.assemble_hessian(F, e.gradients, e.volumes, mu, h1, h2, True, e.T,
                                                  pat.indptr, pat.block_slot, pat.nnz))
    blocks = assemble_matrix(pat, stiffness.element_hessians(F, e.gradients, e.volumes, mu, h1, h2, True))
    assert abs(blocks).max() > 1e-2 and abs(fused - blocks).max() < 1e-12 * abs(blocks).max()
