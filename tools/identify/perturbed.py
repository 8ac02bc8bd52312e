"""The perturbed truth the identification tools share: the emulated rig's plant differs from
the shipped configuration by h0 x1.3, h2 x0.7, A_s +3 degC, M_s -2 degC and k_s x0.9
(docs/IDENTIFY.md), while the run and the fit start from the shipped figures.

:data:`PERTURBED` is the change as ``Config.replace`` takes it, from the shipped defaults:
``config.Config().replace(**PERTURBED)`` is the truth.
"""

from __future__ import annotations

from typing import Any

from sma_hil import config

_SHIPPED = config.Config()

#: The perturbed truth, as configuration changes (table -> key -> value, in the key's unit).
PERTURBED: dict[str, dict[str, Any]] = {
    "heat": {"h0_W_per_m2_C": _SHIPPED.heat.h0_W_per_m2_C * 1.3,
             "h2_W_per_m2_C3": _SHIPPED.heat.h2_W_per_m2_C3 * 0.7},
    "wire": {"A_s_C": _SHIPPED.wire.A_s_C + 3.0, "M_s_C": _SHIPPED.wire.M_s_C - 2.0},
    "arm": {"k_s_N_m_per_rad": _SHIPPED.arm.k_s_N_m_per_rad * 0.9}}
