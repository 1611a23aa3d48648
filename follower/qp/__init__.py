"""The mid-level optimizer: joint rates from a desired body twist, within every limit.

One concept, four modules:

- ``reference``: the mathematics in numpy (``QpBuilder`` builds an inspectable ``QpProblem``,
  ``ClarabelQp`` solves it), kept as the reference the tests compare the kernels against;
- ``active_set``: the exact solver of the box least squares, compiled, certified by its KKT
  conditions;
- ``clarabel_box``: the Clarabel adapter, the reference solver of the box problem and the
  fallback of the active set;
- ``compiled``: what the cycle runs (``CompiledQp``): the reference's build, solve and
  shaping as two compiled kernel calls on arrays allocated once.
"""

from follower.qp.reference import (
    CLOSED_FORM,
    ClarabelQp,
    QpBuilder,
    QpProblem,
    QpResult,
    build_problem,
    speed_scale,
    twist_weights,
)

__all__ = [
    "CLOSED_FORM",
    "ClarabelQp",
    "QpBuilder",
    "QpProblem",
    "QpResult",
    "build_problem",
    "speed_scale",
    "twist_weights",
]
