"""PRC, the predictive reconfiguration controller (DESIGN.md section 5): a CasADi MPC per drone.

- `problem.py`: the NLP, declared once per size (variables, parameters, cost terms).
- `solver.py`: the solver variants, compiled and cached at first use; warm start.
- `controller.py`: `PrcController.decide(Observation) -> Decision` and `PrcParams`.
- `reference.py`: the same problem in plain numpy + SciPy SLSQP (benchmark baseline).
"""

from companion.control.prc.controller import PrcController, PrcParams

__all__ = ["PrcController", "PrcParams"]
