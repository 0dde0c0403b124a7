"""The slow-fast closed loop: a planner (RoboFlow4D) and an executor (a policy) acting on an environment."""
