"""Time stepping: one step of the closed loop, by a method.

* :mod:`~khop.stepping.methods`: the method protocol, forward Euler and the implicit method.
* :mod:`~khop.stepping.kernels`: the fused Euler step (numba) and its numpy twin.
* :mod:`~khop.stepping.lasso` and :mod:`~khop.stepping.implicit`: the exact
  per-target l1 steps.
* :mod:`~khop.stepping.channel`, :mod:`~khop.stepping.disturbance` and
  :mod:`~khop.stepping.perturbed`: a modelled channel and disturbances, wrapping a method.
"""
