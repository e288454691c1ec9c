import json

import numpy as np
import pytest

from tetmesh.mesh import TetMesh
from tetmesh.quality import dihedral_angles, format_quality, quality, radius_edge_ratios, write_quality

REGULAR = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)  # edge 2*sqrt(2)
if np.linalg.det(REGULAR[1:] - REGULAR[0]) < 0:
    REGULAR = REGULAR[[0, 2, 1, 3]]
CORNER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)


def one_tet(X, T=((0, 1, 2, 3),)):
    return TetMesh(X, np.array(T), np.zeros((0, 3), int), 0)


def test_regular_tet():
    q = quality(one_tet(REGULAR))
    assert q["min_dihedral_deg"] == pytest.approx(70.528779, abs=1e-5)
    assert q["max_dihedral_deg"] == pytest.approx(70.528779, abs=1e-5)
    assert q["radius_edge_max"] == pytest.approx(np.sqrt(6) / 4, rel=1e-12)
    assert q["volume_min"] == pytest.approx((2 * np.sqrt(2)) ** 3 / (6 * np.sqrt(2)), rel=1e-12)
    assert q["inverted"] == 0 and q["tets"] == 1 and q["nodes"] == 4


def test_corner_tet():
    d = np.sort(dihedral_angles(CORNER, np.array([[0, 1, 2, 3]]))[0])
    a = np.degrees(np.arccos(1 / np.sqrt(3)))  # slanted face against a coordinate face
    np.testing.assert_allclose(d, [a, a, a, 90, 90, 90], atol=1e-9)
    # circumcentre (1/2, 1/2, 1/2): R = sqrt(3)/2, shortest edge 1
    assert radius_edge_ratios(CORNER, np.array([[0, 1, 2, 3]]))[0] == pytest.approx(np.sqrt(3) / 2)


def test_inverted_counted_and_scale_invariant():
    q = quality(one_tet(CORNER, [(0, 1, 2, 3), (0, 2, 1, 3)]))
    assert q["inverted"] == 1 and q["volume_min"] == pytest.approx(-1 / 6)
    q2 = quality(one_tet(1e-3 * CORNER))
    assert q2["radius_edge_max"] == pytest.approx(np.sqrt(3) / 2)
    assert q2["volume_max"] == pytest.approx(1e-9 / 6)


def test_format_and_json(tmp_path):
    q = quality(one_tet(REGULAR))
    text = format_quality(q)
    assert "70.53" in text and "dihedral min" in text and "0.6124" in text
    p = write_quality(tmp_path / "quality.json", q)
    assert json.loads(p.read_text()) == q
