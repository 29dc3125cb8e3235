"""safeplan_shield: the safety shield of Hsu, Huang and Ha (Algorithms 1 and 2). No rclpy here."""
from .core.actions import DiscreteActions, GridActions
from .core.buffer import SafetyBuffer, is_dangerous, is_recovery
from .core.clustering import CLUSTER_RULES, RecoveryClusters, n_clusters_for
from .core.persistence import BufferFileError
from .core.shield import Reason, SafetyShield, ShieldConfig, ShieldDecision

__all__ = ["BufferFileError", "CLUSTER_RULES", "DiscreteActions", "GridActions", "Reason", "RecoveryClusters",
           "SafetyBuffer", "SafetyShield", "ShieldConfig", "ShieldDecision", "is_dangerous", "is_recovery",
           "n_clusters_for"]
