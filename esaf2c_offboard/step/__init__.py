"""One control step for a vehicle: the typed step record, the failsafe reasons, the checks and the pipeline (pure)."""

from esaf2c_offboard.step.checks import missed_deadlines, outside_fence, runaway
from esaf2c_offboard.step.pipeline import MODE_CONFIRM_S, StepPipeline
from esaf2c_offboard.step.record import ZERO, Failsafe, FailsafeReason, StepRecord, Vec3

__all__ = ["MODE_CONFIRM_S", "ZERO", "Failsafe", "FailsafeReason", "StepPipeline", "StepRecord", "Vec3",
           "missed_deadlines", "outside_fence", "runaway"]
