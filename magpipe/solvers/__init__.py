"""Trajectory solvers behind one interface: nls, glsdc, ekf, ukf.

Adding a solver is one module with a :class:`magpipe.solvers.base.Solver` subclass
and one line in :data:`magpipe.solvers.base.REGISTRY`.
"""
