"""The model's contact surface: named face-group pairs, or the whole surface on request."""
from types import SimpleNamespace

import numpy as np

from fem.problem import box_mesh
from pipelines.model_physics import REST_GAP_DHATS, contact_surface, whole_surface


def _scene(**contact):
    return SimpleNamespace(contact=SimpleNamespace(**contact))


def test_whole_surface_key_builds_the_whole_surface_with_edge_edge_pairs():
    m = box_mesh((4, 2, 2), (0.4, 0.2, 0.2))
    named = [(np.arange(4), np.arange(10, 14))]
    assert not whole_surface(_scene())                             # the key is optional, default off
    S = contact_surface(_scene(), m, named, 1e-3)
    assert not S.whole and not S.edge_edge
    S = contact_surface(_scene(whole_surface=True), m, named, 1e-3)
    assert S.whole and S.edge_edge and S.rest is not None
    assert REST_GAP_DHATS >= 1
