"""Simulation pieces shared by the pouring and scooping environments.

Use these to build a PyBullet world for a skill: a private DIRECT (or GUI) client with
a table (:mod:`envs.sim.world`), objects loaded from their convex pieces
(:mod:`envs.sim.loading`), a constraint carrier that moves a body without ever
teleporting it (:mod:`envs.sim.carrier`), pose interpolation (:mod:`envs.sim.poses`),
the normalised-action <-> metric-``psi`` mapping (:mod:`envs.sim.psi`), the depth
camera that gives partial clouds (:mod:`envs.sim.camera`) and RGB rendering
(:mod:`envs.sim.render`). :mod:`envs.sim.skill_env` holds the Gymnasium base class
that both environments derive from.
"""

from __future__ import annotations
