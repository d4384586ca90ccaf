"""The supervisor: execution quality, reference libraries and recovery (plain modules, no gRPC)."""

from services.supervisor.quality import QualityConfig, QualityMonitor, QualitySample
from services.supervisor.recovery import (
    ExecutionMode,
    NominalHistory,
    Pose,
    RecoveryConfig,
    RecoveryTarget,
    Rollback,
    RollbackConfig,
    reached,
    select_target,
    servo_action,
)
from services.supervisor.references import (
    LibraryFormatError,
    LibraryMismatchError,
    ReferenceLibrary,
    Trajectory,
    library_filename,
)

__all__ = [
    "ExecutionMode",
    "LibraryFormatError",
    "LibraryMismatchError",
    "NominalHistory",
    "Pose",
    "QualityConfig",
    "QualityMonitor",
    "QualitySample",
    "RecoveryConfig",
    "RecoveryTarget",
    "ReferenceLibrary",
    "Rollback",
    "RollbackConfig",
    "Trajectory",
    "library_filename",
    "reached",
    "select_target",
    "servo_action",
]
