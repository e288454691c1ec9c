"""The fem objects of a scene model: elastic term, pin springs, contact, masses.

Built once per process (``model_physics``); ``internal_potential`` is the potential every
quasistatic and dynamic solve starts from.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def material(spec):
    """The fem material of a ``tetmesh.scene.MaterialSpec``."""
    from fem.materials import InvertibleNeoHookean, NeoHookean
    if spec.model == "neohookean":
        return NeoHookean(mu=spec.mu, lam=spec.lam)
    return InvertibleNeoHookean(mu=spec.mu, lam=spec.lam, compression_threshold=spec.compression_threshold)


@dataclass(frozen=True, eq=False)
class ModelPhysics:
    """The fem pieces of one model: elastic term, pins, contact, masses, edge length."""
    elastic: object
    pins: object | None
    contact: object | None
    mass: np.ndarray
    mean_edge: float
    fixed: np.ndarray          # (3N,) bool kinematic dofs
    pairs: object | None = None  # ContactSurface of the named pairs (the contact's own unless whole surface)


_CACHE: dict = {}


def contact_settings(scene, mesh, mean_edge: float):
    """Contact controls from ``[contact]``; zeros mean "derive from the mesh and material"."""
    from fem.contact import ContactSettings, barrier_stiffness
    c, E = scene.contact, scene.material.youngs
    dhat = c.dhat or 0.01 * mean_edge
    # an element-scale force E h^2 at a quarter of d_hat (fem.contact.barrier_stiffness)
    kappa = c.stiffness or barrier_stiffness(E * mean_edge**2, dhat)
    # no CCD in the penalty phase: on skinned armpit poses it held the steps near zero
    # (fem.contact.ContactSettings.penalty_ccd)
    return ContactSettings(dhat=dhat, stiffness=kappa, penalty_stiffness=E * mean_edge,
                           depth=3.0 * mean_edge, penalty_ccd=False)


# whole surface: 2-ring neighbours closer than this many d_hat at rest never count (sliver and
# creased rest triangles, which any strain would push into the barrier; README, benchmarks)
REST_GAP_DHATS = 5.0


def whole_surface(scene) -> bool:
    """``[contact] whole_surface``: self-contact of the whole region surface (default false)."""
    return bool(getattr(scene.contact, "whole_surface", False))


def contact_surface(scene, mesh, contact_faces, dhat: float):
    """The model's ContactSurface: the named face-group pairs, or with ``whole_surface`` every
    vertex-triangle and edge-edge pair of the region surface (the named pairs then add nothing)."""
    from fem.contact import ContactSurface
    if whole_surface(scene):
        return ContactSurface(mesh.F, None, rest=mesh.X, rest_gap=REST_GAP_DHATS * dhat)
    return ContactSurface(mesh.F, contact_faces)


def model_physics(model) -> ModelPhysics:
    """The model's ``ModelPhysics``, built once per process (the last model is cached)."""
    key = (id(model), model.key, model.scene.digest())
    if key in _CACHE:
        return _CACHE[key]
    from fem.contact import ContactSurface, SelfContact
    from fem.dynamics import lumped_mass
    from fem.potentials import Elastic, PinSprings
    scene, mesh = model.scene, model.mesh
    h = mesh.mean_edge_length()
    elastic = Elastic(mesh.X, mesh.T, material(scene.material))
    pins = None
    if len(model.spring_nodes):
        pins = PinSprings(model.spring_nodes, mesh.X[model.spring_nodes], scene.pins.stiffness, mesh.n_nodes)
    contact = pairs = None
    if whole_surface(scene) or len(model.contact_faces):
        settings = contact_settings(scene, mesh, h)
        contact = SelfContact(contact_surface(scene, mesh, model.contact_faces, settings.dhat), settings)
        # the named pairs alone: what the pose filter and the motion check turn apart
        pairs = (contact.surface if not whole_surface(scene) else
                 ContactSurface(mesh.F, model.contact_faces) if len(model.contact_faces) else None)
    fixed = np.repeat(np.asarray(model.kinematic, bool), 3)
    _CACHE.clear()
    _CACHE[key] = ModelPhysics(elastic, pins, contact, lumped_mass(mesh.X, mesh.T, scene.material.density),
                               h, fixed, pairs)
    return _CACHE[key]


def skin_penetration(model, thetas: np.ndarray, batch: int = 256) -> np.ndarray:
    """(P,) deepest interpenetration (m) of the named contact parts in the skinned pose, per pose
    (0 where they are apart or the model names no contact pairs). With ``whole_surface`` too,
    only the named pairs count: the pose filter and the motion check turn those apart, and the
    skin's own folds elsewhere are the solve's to separate."""
    thetas = np.asarray(thetas, np.float64)
    out = np.zeros(len(thetas))
    ph = model_physics(model)
    if ph.pairs is None:
        return out
    surf, depth = ph.pairs, ph.contact.settings.depth
    for s in range(0, len(thetas), batch):      # a loop over poses; each pose is vectorised
        for i, x in enumerate(model.skin(thetas[s:s + batch]), start=s):
            _, d = surf.penetration(x, depth)
            out[i] = d.max() if len(d) else 0.0
    return out


def internal_potential(ph: ModelPhysics, x_skin: np.ndarray, spring_nodes: np.ndarray, gravity: float = 0.0):
    """Elastic + pin springs (+ gravity along -z for the quasistatic solve:
    the dynamics add it through the incremental potential instead, and both
    ground truths must sag under the same load)."""
    from fem.potentials import Gravity, Sum
    terms = [ph.elastic]
    if ph.pins is not None:
        terms.append(ph.pins.with_targets(x_skin[spring_nodes]))
    if gravity:
        terms.append(Gravity(ph.mass, (0.0, 0.0, -float(gravity))))
    return Sum(terms)
