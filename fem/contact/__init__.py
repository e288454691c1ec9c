"""Surface self-contact between named face groups, or of the whole surface.

Two potentials share one :class:`ContactSurface` (a closed surface ``F`` plus
the pairs of face groups that may touch, e.g. arm skin against torso skin, or
``pairs=None``: every vertex-triangle and edge-edge pair of the surface that
shares no vertex and is not adjacent at rest):

- :class:`BarrierContact` — IPC's log barrier (Li et al. 2020)
  ``b(s) = -kappa (s - s_hat)^2 ln(s / s_hat)``, ``s`` the squared unsigned
  point-triangle distance, ``s_hat = d_hat^2``, summed over every vertex of one
  group against every triangle of the other (both ways) with ``s < s_hat``,
  plus (``edge_edge``) every edge pair with the mollified edge-edge term.
  Exact gradient and PSD-projected Hessian; ``max_step`` is a conservative
  additive CCD (Li et al. 2021) so a line search never crosses a surface. It
  needs an intersection-free start.
- :class:`PenetrationPenalty` — resolves a start that interpenetrates (a
  skinned extreme pose does): a vertex of one group is *inside* the other part
  when its closest point on the other group lies within ``depth``, the vertex
  is behind it (angle-weighted pseudo-normal, Baerentzen & Aanaes 2005), the
  two surfaces face each other and that closest feature is not on the group's
  rim (passing round a rim flips the sign without crossing anything). Each such vertex keeps that triangle for the
  whole solve (pairs frozen at the solve's start) and gets
  ``k/2 (offset - phi)^2`` in its signed distance ``phi`` to the triangle's
  plane while ``phi < offset``: smooth, finite everywhere, exact gradient,
  Gauss-Newton Hessian (PSD).
- :class:`SelfContact` / :func:`solve_with_contact` — the policy: penalty
  rounds (stiffened x4) while anything interpenetrates, then the barrier from
  the separated state. The same function serves a quasistatic solve and one
  backward-Euler step (``fem.dynamics``).

Modules: ``surface`` (the surface and its queries), ``broadphase`` (k-d tree sphere pairs, ipctk's LBVH),
``intersection`` (segment-triangle crossings),
``ccd`` (additive CCD, point-triangle and edge-edge), ``barrier``, ``penalty``, ``policy``
(``SelfContact``, ``solve_with_contact``), ``scatter`` (assembly).

Why own code and not python-fcl or ipctk (``bench/contact_compare.py`` compares them): all find
the same near pairs, but ipctk and fcl search *all* pairs of the surface, which then need
filtering to the named groups (for the whole surface that is the query, and ipctk's LBVH is
its broad phase when ipctk imports: ``bench/contact_broadphase.py``); the barrier matches
ipctk per primitive pair (tests). ipctk needs an intersection-free start and cannot resolve a
skinned interpenetration; fcl reports intersecting triangles but no depths. Edge-edge pairs are on for the whole surface and optional
for named groups (off by default there, which keeps their point-triangle numbers); without them
an edge-edge crossing is not seen. The penalty phase is vertex-based for both.
"""
from .barrier import BarrierContact, barrier_stiffness
from .ccd import additive_ccd, additive_ccd_times, swept_pairs
from .penalty import PenetrationPenalty
from .policy import ContactSettings, PenetrationError, SelfContact, solve_with_contact
from .surface import ContactRegionError, ContactStats, ContactSurface, EdgePairs, Pairs, face_normals

__all__ = ["BarrierContact", "barrier_stiffness", "additive_ccd", "additive_ccd_times", "swept_pairs",
           "PenetrationPenalty", "ContactSettings", "PenetrationError", "SelfContact", "solve_with_contact",
           "ContactRegionError", "ContactStats", "ContactSurface", "EdgePairs", "Pairs", "face_normals"]
