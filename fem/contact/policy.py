"""The contact policy: penalty rounds while interpenetrating, then the barrier."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .barrier import BarrierContact
from .penalty import PenetrationPenalty
from .surface import ContactStats, ContactSurface


@dataclass(frozen=True)
class ContactSettings:
    """Self-contact controls.

    dhat : barrier activation distance (m), e.g. 1 % of the mean edge length.
    stiffness : barrier kappa (J/m^4); see :func:`barrier_stiffness`.
    penalty_stiffness : k (N/m) of the interpenetration penalty.
    depth : how deep below the other part a vertex still counts as inside (m).
    max_rounds : penalty stiffening rounds (x4 each) before giving up.
    penalty_ccd : cap the penalty phase's steps by CCD for the vertices not yet inside, so it
        makes no new intersection. Off, a vertex pushed through a face is caught (and pushed
        back) by the next round instead, which is faster where capped steps shrink to nothing
        (skinned armpit poses; see ``pipelines.model_physics.contact_settings``).
    """
    dhat: float
    stiffness: float
    penalty_stiffness: float
    depth: float
    max_rounds: int = 6
    penalty_ccd: bool = True

    def __post_init__(self):
        for name in ("dhat", "stiffness", "penalty_stiffness", "depth"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"contact {name} must be finite and > 0, got {v}")
        if self.depth <= self.dhat:
            raise ValueError(f"contact depth ({self.depth}) must exceed dhat ({self.dhat}): "
                             "use a few mean edge lengths")


class SelfContact:
    """The contact policy: barrier when apart, penalty while interpenetrating.

    Parameters
    ----------
    surface : ContactSurface
    settings : ContactSettings
    """

    def __init__(self, surface: ContactSurface, settings: ContactSettings):
        self.surface, self.settings = surface, settings
        self.barrier = BarrierContact(surface, settings.dhat, settings.stiffness)

    def penalty_at(self, x, stiffness: float | None = None) -> PenetrationPenalty:
        """The penetration penalty with pairs frozen at x (3n,)."""
        s = self.settings
        return PenetrationPenalty(self.surface, stiffness or s.penalty_stiffness, s.depth, s.dhat, x,
                                  ccd=s.penalty_ccd)

    def penetrating(self, x) -> bool:
        """True when some vertex of a group is inside the other part."""
        return len(self.surface.penetration(np.asarray(x, float).reshape(-1, 3), self.settings.depth)[0]) > 0

    def stats(self, x) -> ContactStats:
        return self.barrier.stats(x, self.settings.depth)



def solve_with_contact(potential, x0, contact: SelfContact, fixed=None, settings=None, wrap=None):
    """Minimise ``potential`` + contact from a start that may interpenetrate (quasistatic or one
    backward-Euler step).

    While ``x`` interpenetrates, Newton runs on ``potential + penalty`` (pairs frozen at the
    round's start, stiffness x4 per round, up to ``max_rounds``); once apart, on
    ``potential + barrier`` with the CCD-capped line search.

    Parameters
    ----------
    potential : Potential (elastic + pins + loads, or the incremental potential).
    x0 : (3n,) float64 start; fixed dofs hold their targets.
    contact : SelfContact
    fixed : (3n,) bool or None.
    settings : fem.newton.NewtonSettings or None.
    wrap : optional callable applied to each contact term before it enters the sum (timing).

    Returns
    -------
    result : fem.newton.SolveResult of the barrier phase (iterations include the penalty phase).
    stats : ContactStats at the solution.

    Raises
    ------
    fem.newton.NewtonError when a phase does not converge, PenetrationError when the penalty
    cannot separate the parts (or, for the whole surface, the start still intersects itself).
    """
    from fem.newton import NewtonSettings, newton
    from fem.potentials import Sum
    settings = settings or NewtonSettings()
    wrap = wrap or (lambda p: p)
    x = np.array(x0, dtype=np.float64).ravel()
    iters = 0
    whole = contact.surface.whole
    # the whole surface's inside test is vertex-based and local: an edge through a face that no
    # vertex followed (or one in a concave nook) shows only as an edge-triangle crossing
    crossings = lambda x: len(contact.surface.intersections(x.reshape(-1, 3))) if whole else 0
    for k in range(contact.settings.max_rounds):
        if not (contact.penetrating(x) or crossings(x)):
            break
        pen = contact.penalty_at(x, contact.settings.penalty_stiffness * 4.0 ** k)
        # this phase only has to separate the parts: the barrier phase converges tightly
        r = newton(Sum([potential, wrap(pen)]), x, fixed, replace(settings, tol=max(settings.tol, 1e-3)))
        x, iters = r.x, iters + r.stats.iterations
    else:
        if contact.penetrating(x):
            st = contact.stats(x)
            raise PenetrationError(f"{st.penetrating} vertices still interpenetrate (deepest "
                                   f"{st.max_penetration:.3g} m) after {contact.settings.max_rounds} penalty "
                                   "rounds: raise penalty_stiffness or depth, or start from a less extreme pose")
    if crossings(x):
        raise PenetrationError(f"the start intersects itself ({crossings(x)} surface edges cross a triangle) "
                               f"after {contact.settings.max_rounds} penalty rounds, where no vertex reads as "
                               "inside: start from a less extreme pose or sub-step the motion")
    r = newton(Sum([potential, wrap(contact.barrier)]), x, fixed, settings)
    r.stats.iterations += iters
    return r, contact.stats(r.x)


class PenetrationError(RuntimeError):
    """Contact groups that stay interpenetrated after the penalty rounds."""
