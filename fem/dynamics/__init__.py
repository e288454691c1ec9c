"""Backward-Euler (or BDF2) dynamics as an incremental potential, plus symplectic Euler for comparison.

``inertia`` (Inertia, lumped_mass), ``step`` (one step, contact rounds), ``simulate`` (frames,
sub-step policy, Trajectory), ``compare`` (symplectic_euler, backward_euler, highest_frequency).

One step of size h minimises (the same Newton as the quasistatic solve)::

    E(x) = 1/(2 h^2) |x - x~|_M^2 + Psi(x) + contact(x),   x~ = x_n + h v_n + h^2 g

then ``v_{n+1} = (x_{n+1} - x_n) / h``; ``DynamicsSettings.integrator = "bdf2"`` minimises the
same form with h' = 2h/3 and the two-step predictor (``step.backward_euler_step``), second order
at the cost of a step. Kinematic nodes (bone-pinned and cap)
are fixed dofs placed on the animation, interpolated linearly inside a frame.
A frame is split into sub-steps when its kinematic motion exceeds
``motion_fraction`` of the mean edge length, and split further (doubling)
when Newton fails (never for a round-off stall, which a smaller step does not cure);
past ``max_substeps`` the frame is reported by number.
``DynamicsSettings.preset``: 'main' (the inertial predictor) or 'fast' (also a start guided by
the skinned motion, PARDISO analyses kept across contact patterns): the same steps solved to
the same tolerance from better starts.
On the linear oscillator backward Euler scales the energy by exactly
1 / (1 + w^2 h^2) per step and is stable for every h; symplectic Euler needs
w h < 2 (NOTES section 2).
"""
from .compare import backward_euler, highest_frequency, symplectic_euler
from .inertia import Inertia, check_dt, lumped_mass
from .simulate import DynamicsSettings, FrameStats, MotionError, Trajectory, simulate
from .step import backward_euler_step

__all__ = ["simulate", "DynamicsSettings", "FrameStats", "Trajectory", "MotionError", "Inertia",
           "lumped_mass", "check_dt", "backward_euler_step", "backward_euler", "symplectic_euler",
           "highest_frequency"]
