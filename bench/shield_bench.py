"""Shield benchmark (issue 2): latency, rebuild time, inertia and memory; see safeplan_shield.core.benchmark."""
import sys

from safeplan_shield.core.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
