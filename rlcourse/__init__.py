"""rlcourse: the update rules, agents, environments, plots and grading helpers of the course.

Importing the package registers the course's own Gymnasium environments.
"""

from rlcourse import envs as _envs  # noqa: F401  (registers MaximizationBias-v0 and ArmReach-v0)

__version__ = "0.1.0"
