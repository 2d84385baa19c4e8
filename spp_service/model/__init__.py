"""Robot and cell model: kinematics, collision geometry, cells, scenes (pure)."""
