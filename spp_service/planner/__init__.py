"""The on-line planner: R-subspaces (Section 2.1) and the reactive step (Section 2.3)."""
