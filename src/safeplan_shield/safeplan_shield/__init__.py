"""safeplan_shield: the safety shield of Hsu, Huang and Ha (Algorithms 1 and 2). No rclpy here."""
from .actions import DiscreteActions, GridActions
from .buffer import SafetyBuffer, is_dangerous, is_recovery
from .clustering import CLUSTER_RULES, RecoveryClusters, n_clusters_for
from .persistence import BufferFileError
from .shield import Reason, SafetyShield, ShieldConfig, ShieldDecision

__all__ = ["BufferFileError", "CLUSTER_RULES", "DiscreteActions", "GridActions", "Reason", "RecoveryClusters",
           "SafetyBuffer", "SafetyShield", "ShieldConfig", "ShieldDecision", "is_dangerous", "is_recovery",
           "n_clusters_for"]
