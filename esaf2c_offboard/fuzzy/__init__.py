"""Interval type-2 fuzzy core: trapezoidal sets (eqs. 3-4), the 9-rule TSK base (Table 1, eq. 7),
centre-of-sets type reduction (eqs. 8-10) and a vectorised batch path. Pure computation."""

from __future__ import annotations

from .batch import (
    batch_type_reduce,
    batch_y_left,
    batch_y_right,
)
from .reduce import METHODS, type_reduce
from .rules import (
    N_PARAMS,
    N_RULES,
    RULE_LABELS,
    T_NORMS,
    RuleBase,
    consequents,
    it2_evaluate,
    reduce_eiasc,
)
from .sets import IT2Trapezoid, Partition

__all__ = [
                    "METHODS",
                    "N_PARAMS",
                    "N_RULES",
                    "RULE_LABELS",
                    "T_NORMS",
                    "IT2Trapezoid",
                    "Partition",
                    "RuleBase",
                    "batch_type_reduce",
                    "batch_y_left",
                    "batch_y_right",
                    "consequents",
                    "it2_evaluate",
                    "reduce_eiasc",
                    "type_reduce",
]
