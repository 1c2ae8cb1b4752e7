"""PFC: predictive formation control without reconfiguration, the thesis' comparison method [66].

After Soria et al. 2021 ("Predictive control of aerial swarms in cluttered environments"):
the PRC's MPC (`prc/`) with `reconfigure=False`, so the formation reference is always the
full shape (kappa 1) and no drone ever goes single file. It is the PRC controller class,
not a copy: the same NLP, the same compiled solver (cached by problem size and solver
variant, so a PFC swarm loads the library a PRC run built, and `swarm-sil run` pre-builds
it the same way), the same fallbacks.

`PfcParams` is `PrcParams` minus the parameters that only the reconfiguration reads (the
mode filter, the single-file gap, the width's DBSCAN, the blocking-wall test): passing one
is an error, not a silently ignored key.
"""

from __future__ import annotations

from typing import Any

from pydantic import create_model

from companion.control.prc import PrcController, PrcParams
from companion.control.types import ControllerSetup
from companion.settings import Strict

RECONFIGURATION_ONLY = frozenset(
    {
        "reconfigure",
        "d_ref",
        "lam",
        "exit_band",
        "exit_hold_s",
        "kappa_rise_rate",
        "dbscan_eps",
        "dbscan_min_samples",
        "block_range",
        "block_corridor",
    }
)


class _PfcBase(Strict):
    def prc_params(self) -> PrcParams:
        """The PRC parameters PFC runs with: these, defaults for the rest, reconfiguration off."""
        return PrcParams(**self.model_dump(), reconfigure=False)


# Derived from PrcParams, so a PRC parameter added later is a PFC one too unless listed above. Any:
# mypy checks a **dict's values against every keyword create_model has, __config__ and __base__ too.
_FIELDS: dict[str, Any] = {
    k: (f.annotation, f) for k, f in PrcParams.model_fields.items() if k not in RECONFIGURATION_ONLY
}
PfcParams: Any = create_model(
    "PfcParams",
    __base__=_PfcBase,
    __doc__="PFC tuning: the PRC's (see PrcParams) without the reconfiguration's.",
    **_FIELDS,
)


def PfcController(setup: ControllerSetup, params: Any = None) -> PrcController:  # noqa: N802 (a factory, used as a class)
    """A PRC controller with reconfiguration off, named "pfc" in its logs and metrics."""
    ctrl = PrcController(setup, (params or PfcParams()).prc_params())
    ctrl.name = "pfc"
    return ctrl
